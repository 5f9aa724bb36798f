"""Soft actor-critic for the paper's SAC column (attention-free by default).

Per simulator step of ``n_envs`` environments (``n_envs x F`` agent-steps) the transitions
go into a FIFO replay buffer; after ``warmup_steps`` of uniform random actions, one
gradient update is made per ``steps_per_update`` agent-steps (fractional credit carries
over). Each update: twin Q critics with target copies (Polyak ``tau``), the reparameterised
Gaussian actor (the same :class:`Actor` as PPO: tanh mean, state-independent log-std, so
evaluation and export are shared), and a learned entropy coefficient starting at
``init_entcoef`` with target entropy ``-|A|``. With ``normalize`` (ours, on by
default since issue 13) the actor's and the critics' observation inputs are normalised by
PPO's running normaliser, updated with every new experience. Time-limit ends are bootstrapped
(no terminal flag); the simulator clips actions to [-1, 1] and the critics see the
clipped action.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from resform.allocator import tune_malloc
from resform.learning.checkpoint import flatten_optimizer, restore_optimizer
from resform.learning.config import SACConfig
from resform.learning.networks import LINK_FLAG, Actor, QCritic
from resform.learning.ppo import gaussian_entropy, gaussian_log_prob, linear_decay
from resform.learning.runs import (
    NO_EPISODE_YET,
    RunLog,
    checkpoint_updates,
    fmt_metric,
    restore_rollout_state,
    resume_from_latest,
    rollout_state_tensors,
    start_run,
    write_checkpoint,
    write_final,
)
from resform.simulation.core import SimParams, StepOutput, make_step_fn, reset
from resform.simulation.observation import PolicyObservation
from resform.simulation.scenario import load_scenario

SAC_LOG_FIELDS = ["update", "steps", "wall_s", "samples_per_s", "mean_step_reward",
                  "formation_error", "jammed_fraction", "episode_return",
                  "episode_formation_error", "episode_attacked_fraction", "loss_q", "loss_pi",
                  "alpha", "entropy", "lr", "grad_updates"]

_KEYS = ("self_obs", "nbr_obs", "nbr_mask", "action", "reward", "next_self_obs",
         "next_nbr_obs", "next_nbr_mask")


@dataclass
class SACTrainer:
    cfg: SACConfig
    params: SimParams
    actor: Actor
    q1: QCritic
    q2: QCritic
    q1_t: QCritic
    q2_t: QCritic
    log_alpha: torch.Tensor
    opt_pi: torch.optim.Adam
    opt_q: torch.optim.Adam
    opt_a: torch.optim.Adam
    sim_gen: torch.Generator
    sample_gen: torch.Generator
    buffer: dict[str, torch.Tensor]
    step_fn: Callable  # the simulator step of cfg.sim (make_step_fn)
    size: int = 0
    ptr: int = 0
    sim_steps: int = 0
    grad_updates: int = 0
    credit: float = 0.0
    out: StepOutput | None = None
    ep_return: torch.Tensor | None = None
    ep_error: torch.Tensor | None = None
    ep_attacked: torch.Tensor | None = None
    ep_len: int = 0
    last_episode: dict | None = None

    @property
    def agents(self) -> int:
        return self.cfg.n_envs * self.params.scenario.n_followers

    @property
    def steps_done(self) -> int:
        return self.sim_steps * self.agents

    @property
    def update(self) -> int:  # the run loop's unit is one decision of every env
        return self.sim_steps

    def _reset_envs(self) -> None:
        self.out = reset(self.params, self.cfg.n_envs, self.sim_gen)
        B, F = self.cfg.n_envs, self.params.scenario.n_followers
        self.ep_return, self.ep_error = torch.zeros(B, F), torch.zeros(B, F)
        self.ep_attacked = torch.zeros(B, F)
        self.ep_len = 0

    def _store(self, obs: PolicyObservation, action: torch.Tensor, reward: torch.Tensor,
               nxt: PolicyObservation) -> None:
        n = self.agents
        M = self.params.scenario.n_max
        rows = {
            "self_obs": obs.self_obs.reshape(n, -1), "nbr_obs": obs.nbr_obs.reshape(n, M, -1),
            "nbr_mask": obs.nbr_mask.reshape(n, M), "action": action.reshape(n, -1),
            "reward": reward.reshape(n), "next_self_obs": nxt.self_obs.reshape(n, -1),
            "next_nbr_obs": nxt.nbr_obs.reshape(n, M, -1),
            "next_nbr_mask": nxt.nbr_mask.reshape(n, M),
        }
        cap = self.cfg.buffer_size
        idx = (self.ptr + torch.arange(n)) % cap
        for k, v in rows.items():
            self.buffer[k][idx] = v
        self.ptr = int((self.ptr + n) % cap)
        self.size = min(cap, self.size + n)

    @torch.no_grad()
    def env_step(self) -> dict[str, float]:
        if self.out is None:
            self._reset_envs()
        obs = self.out.obs
        if self.cfg.normalize:  # ML-Agents' normaliser: updated with each new experience;
            # the target critics keep the same statistics as their online critics
            for net in (self.actor.net, self.q1, self.q2, self.q1_t, self.q2_t):
                net.update_normalizer(obs.self_obs, obs.nbr_obs, obs.nbr_mask)
        if self.steps_done < self.cfg.warmup_steps:
            action = torch.rand(obs.self_obs.shape[:-1] + (4,), generator=self.sample_gen) * 2 - 1
        else:
            mean = self.actor(obs.self_obs, obs.nbr_obs, obs.nbr_mask)
            eps = torch.randn(mean.shape, generator=self.sample_gen)
            action = (mean + self.actor.log_std.exp() * eps).clamp(-1.0, 1.0)
        r_sum = torch.zeros_like(self.ep_return)
        for _ in range(self.cfg.decision_period):  # hold the action, sum the rewards
            self.out = self.step_fn(self.params, self.out.state, action)
            m = self.out.metrics
            r_sum += self.out.reward
            self.ep_return += self.out.reward
            self.ep_error += m["formation_error"]
            self.ep_attacked += m["attacked"].float()
            self.ep_len += 1
            if bool(self.out.done.any()):
                break
        self._store(obs, action, r_sum, self.out.obs)
        self.sim_steps += 1
        stats = {"mean_step_reward": float(r_sum.mean()),
                 "formation_error": float(m["formation_error"].mean()),
                 "jammed_fraction": float((obs.self_obs[..., LINK_FLAG] == 0).float().mean())}
        if bool(self.out.done.any()):
            self.last_episode = {
                "episode_return": float(self.ep_return.mean()),
                "episode_formation_error": float((self.ep_error / self.ep_len).mean()),
                "episode_attacked_fraction": float((self.ep_attacked / self.ep_len).mean()),
            }
            self._reset_envs()
        return stats

    def learn(self) -> dict[str, float]:
        """Gradient updates owed for the agent-steps just collected."""
        cfg = self.cfg
        if self.steps_done < cfg.warmup_steps:
            return {}
        self.credit += self.agents / cfg.steps_per_update
        frac = self.steps_done / max(cfg.total_steps, 1)
        lr = linear_decay(cfg.lr, 1e-10, frac, "linear")
        for opt in (self.opt_pi, self.opt_q, self.opt_a):
            for g in opt.param_groups:
                g["lr"] = lr
        out: dict[str, float] = {"lr": lr}
        target_ent = -4.0
        while self.credit >= 1.0:
            self.credit -= 1.0
            idx = torch.randint(self.size, (cfg.batch_size,), generator=self.sample_gen)
            b = {k: v[idx] for k, v in self.buffer.items()}
            alpha = self.log_alpha.exp().detach()
            with torch.no_grad():
                nm = self.actor(b["next_self_obs"], b["next_nbr_obs"], b["next_nbr_mask"])
                eps = torch.randn(nm.shape, generator=self.sample_gen)
                na = nm + self.actor.log_std.exp() * eps
                nlogp = gaussian_log_prob(nm, self.actor.log_std, na)
                na = na.clamp(-1.0, 1.0)
                nxt = (b["next_self_obs"], b["next_nbr_obs"], b["next_nbr_mask"], na)
                q_t = torch.min(self.q1_t(*nxt), self.q2_t(*nxt)) - alpha * nlogp
                target = b["reward"] + cfg.gamma * q_t
            cur = (b["self_obs"], b["nbr_obs"], b["nbr_mask"], b["action"])
            loss_q = ((self.q1(*cur) - target) ** 2).mean() + ((self.q2(*cur) - target) ** 2
                                                               ).mean()
            self.opt_q.zero_grad(set_to_none=True)
            loss_q.backward()
            self.opt_q.step()

            mean = self.actor(b["self_obs"], b["nbr_obs"], b["nbr_mask"])
            eps = torch.randn(mean.shape, generator=self.sample_gen)
            a = mean + self.actor.log_std.exp() * eps
            logp = gaussian_log_prob(mean, self.actor.log_std, a)
            ac = a.clamp(-1.0, 1.0)
            pi_in = (b["self_obs"], b["nbr_obs"], b["nbr_mask"], ac)
            q_pi = torch.min(self.q1(*pi_in), self.q2(*pi_in))
            loss_pi = (alpha * logp - q_pi).mean()
            self.opt_pi.zero_grad(set_to_none=True)
            loss_pi.backward()
            self.opt_pi.step()

            loss_a = -(self.log_alpha * (logp.detach() + target_ent)).mean()
            self.opt_a.zero_grad(set_to_none=True)
            loss_a.backward()
            self.opt_a.step()
            with torch.no_grad():
                for net, tgt in ((self.q1, self.q1_t), (self.q2, self.q2_t)):
                    for p, pt in zip(net.parameters(), tgt.parameters(), strict=True):
                        pt.mul_(1.0 - cfg.tau).add_(p, alpha=cfg.tau)
            self.grad_updates += 1
            out.update(loss_q=float(loss_q.detach()), loss_pi=float(loss_pi.detach()),
                       alpha=float(alpha), entropy=float(gaussian_entropy(
                           self.actor.log_std.detach())))
        out["grad_updates"] = self.grad_updates
        return out

    # -- persistence (same protocol as the PPO trainer) --------------------------------

    def policy_tensors(self) -> dict[str, torch.Tensor]:
        d = {f"actor.{k}": v for k, v in self.actor.state_dict().items()}
        for name in ("q1", "q2", "q1_t", "q2_t"):
            d.update({f"{name}.{k}": v for k, v in getattr(self, name).state_dict().items()})
        return d

    def policy_meta(self) -> dict[str, str]:
        return {"algo": "sac", "encoder": self.cfg.encoder,
                "n_max": str(self.params.scenario.n_max), "hidden": str(self.cfg.hidden),
                "decision_period": str(self.cfg.decision_period),
                "normalize": str(int(self.cfg.normalize)),
                "v_max": str(self.params.scenario.dynamics.v_max),
                "yaw_rate_max": str(self.params.scenario.dynamics.yaw_rate_max),
                "steps": str(self.steps_done)}

    def resume_tensors(self) -> tuple[dict[str, torch.Tensor], dict]:
        t: dict[str, torch.Tensor] = {}
        info: dict = {}
        for name in ("opt_pi", "opt_q", "opt_a"):
            ot, oi = flatten_optimizer(getattr(self, name))
            t.update({f"{name}.{k}": v for k, v in ot.items()})
            info[name] = oi
        t["log_alpha"] = self.log_alpha.detach()
        t["rng.sim"], t["rng.sample"] = self.sim_gen.get_state(), self.sample_gen.get_state()
        t.update({f"buf.{k}": v for k, v in self.buffer.items()})
        assert self.out is not None
        t.update(rollout_state_tensors(self.out, self.ep_return, self.ep_error,
                                       self.ep_attacked))
        info.update(size=self.size, ptr=self.ptr, sim_steps=self.sim_steps,
                    grad_updates=self.grad_updates, credit=self.credit, ep_len=self.ep_len,
                    last_episode=self.last_episode)
        return t, info

    def load_state(self, policy: dict[str, torch.Tensor], resume: dict[str, torch.Tensor],
                   info: dict) -> None:
        for name in ("actor", "q1", "q2", "q1_t", "q2_t"):
            pre = name + "."
            getattr(self, name).load_state_dict(
                {k[len(pre):]: v for k, v in policy.items() if k.startswith(pre)})
        for name in ("opt_pi", "opt_q", "opt_a"):
            pre = name + "."
            restore_optimizer(getattr(self, name),
                              {k[len(pre):]: v for k, v in resume.items() if k.startswith(pre)},
                              info[name])
        with torch.no_grad():
            self.log_alpha.copy_(resume["log_alpha"])
        self.sim_gen.set_state(resume["rng.sim"])
        self.sample_gen.set_state(resume["rng.sample"])
        self.buffer = {k: resume[f"buf.{k}"].clone() for k in _KEYS}
        self.out, self.ep_return, self.ep_error, self.ep_attacked = restore_rollout_state(
            resume, self.params)
        for k in ("size", "ptr", "sim_steps", "grad_updates", "ep_len"):
            setattr(self, k, int(info[k]))
        self.credit = float(info["credit"])
        self.last_episode = info.get("last_episode")


def build_sac_trainer(cfg: SACConfig) -> SACTrainer:
    tune_malloc()  # fewer page faults in rollout and update (resform.allocator)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    scen = load_scenario(cfg.scenario)
    params = SimParams.from_scenario(scen)
    torch.manual_seed(cfg.seed)
    M = scen.n_max
    actor = Actor(cfg.encoder, M, cfg.hidden, normalize=cfg.normalize)
    q1, q2, q1_t, q2_t = (QCritic(cfg.encoder, M, cfg.hidden, cfg.normalize) for _ in range(4))
    q1_t.load_state_dict(q1.state_dict())
    q2_t.load_state_dict(q2.state_dict())
    for p in list(q1_t.parameters()) + list(q2_t.parameters()):
        p.requires_grad_(False)
    log_alpha = torch.tensor(math.log(cfg.init_entcoef), requires_grad=True)
    cap = cfg.buffer_size
    buffer = {
        "self_obs": torch.zeros(cap, 10), "nbr_obs": torch.zeros(cap, M, 6),
        "nbr_mask": torch.zeros(cap, M, dtype=torch.bool), "action": torch.zeros(cap, 4),
        "reward": torch.zeros(cap), "next_self_obs": torch.zeros(cap, 10),
        "next_nbr_obs": torch.zeros(cap, M, 6),
        "next_nbr_mask": torch.zeros(cap, M, dtype=torch.bool),
    }
    return SACTrainer(
        cfg, params, actor, q1, q2, q1_t, q2_t, log_alpha,
        torch.optim.Adam(actor.parameters(), lr=cfg.lr),
        torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=cfg.lr),
        torch.optim.Adam([log_alpha], lr=cfg.lr),
        torch.Generator().manual_seed(cfg.seed), torch.Generator().manual_seed(cfg.seed + 7),
        buffer, make_step_fn(params, cfg.sim))


def train_sac(cfg: SACConfig, out_dir: str | Path, resume: bool = False,
              stop_after: int | None = None, progress: bool = True) -> SACTrainer:
    """Train SAC into ``out_dir`` (same layout and resume semantics as
    :func:`resform.learning.ppo.train_ppo`)."""
    out = Path(out_dir)
    tr = build_sac_trainer(cfg)  # the scenario is checked before out is made
    if resume:
        tr = resume_from_latest(tr, out, rebuild=lambda: build_sac_trainer(cfg))
    else:
        start_run(out, cfg)
    n_sim = math.ceil(cfg.total_steps / tr.agents)
    log = RunLog(out, SAC_LOG_FIELDS, tr.sim_steps)
    ck_at = checkpoint_updates(n_sim, cfg.checkpoints)
    bar = tqdm(total=n_sim * tr.agents, initial=tr.steps_done, unit="step", unit_scale=True,
               disable=not progress, desc=f"sac-{cfg.encoder}")
    t0 = time.perf_counter()
    start = tr.steps_done
    while tr.sim_steps < n_sim:
        stats = tr.env_step()
        stats.update(tr.learn())
        # every step, logged or not: a diverged state is never checkpointed
        log.check({"update": tr.sim_steps, "steps": tr.steps_done, **stats})
        bar.update(tr.agents)
        if tr.sim_steps % cfg.log_every == 0 or tr.sim_steps == n_sim:
            wall = time.perf_counter() - t0
            row = {"update": tr.sim_steps, "steps": tr.steps_done, "wall_s": round(wall, 3),
                   "samples_per_s": round((tr.steps_done - start) / max(wall, 1e-9), 1),
                   **(tr.last_episode or NO_EPISODE_YET), **stats}
            log.write(row)
            bar.set_postfix(ret=fmt_metric(row["episode_return"]),
                            e_f=f"{row['formation_error']:.3f}")
        stopping = stop_after is not None and tr.steps_done >= stop_after
        if tr.sim_steps in ck_at or stopping:
            write_checkpoint(tr, out)
        if stopping:
            break
    bar.close()
    log.close()
    if tr.sim_steps >= n_sim:
        write_final(tr, out)
    return tr
