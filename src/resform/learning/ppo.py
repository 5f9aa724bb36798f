"""PPO for the shared follower policy, every training detail in this one file.

A "step" is one follower decision (ML-Agents counts agent-steps): one decision of B
environments with F followers gives B x F steps. A decision's action is held for
``decision_period`` simulator steps (ML-Agents' DecisionRequester, default period 5: the
policy runs at 10 Hz over the 50 Hz simulator), and the rewards of those steps add up to
the decision's reward. Episodes are ``T_max`` simulator steps. Per update:

1. **Rollout.** ``horizon`` simulator steps of ``n_envs`` environments under the current
   Gaussian policy (``a = mean + std * eps``; the simulator clips ``a`` to [-1, 1]).
2. **Advantages.** GAE(gamma, lambda) per follower trace. A trace is cut at the rollout's
   end and at an episode's time limit, and bootstrapped with ``V(next observation)`` there
   (the final observation before the reset, for a time limit); only a true terminal would
   be bootstrapped with 0 (our episodes have none). Returns = advantages + values.
   Advantages are normalised over the whole buffer.
3. **Update.** ``epochs`` passes in random minibatches of ``batch_size``: clipped
   surrogate, value loss clipped with the same epsilon (mean of the elementwise max, as
   ML-Agents), ``loss = policy + value_coef * value - beta * entropy``, one Adam over
   actor and critic, gradient-norm clip.
4. **Schedules.** lr -> 1e-10, clip epsilon -> 0.1, beta -> 1e-5, linearly in the
   fraction of ``total_steps`` done (ML-Agents' linear schedule).

The log-probability of a 4-d action is the sum over dimensions (a joint ratio; ML-Agents
takes per-dimension ratios, a quirk we do not copy).
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from resform.learning.checkpoint import (
    CheckpointError,
    atomic_write_text,
    flatten_optimizer,
    latest_checkpoint,
    list_checkpoints,
    load_resume_file,
    restore_optimizer,
    save_checkpoint,
)
from resform.learning.config import PPOConfig, config_from_dict, config_to_dict, net_options
from resform.learning.networks import LINK_FLAG, Actor, Critic
from resform.simulation.core import SimParams, SimState, StepOutput, link_truth, reset, step
from resform.simulation.observation import PolicyObservation
from resform.simulation.scenario import load_scenario

# ----------------------------------------------------------------------------- pure parts


def normalize_advantages(adv: torch.Tensor, attacked: torch.Tensor, mode: str) -> torch.Tensor:
    """Advantage normalisation. ``"batch"``: zero mean, unit std over the whole buffer
    (ML-Agents). ``"per-mode"`` (ours): the same, separately over the jammed decisions and
    the others. A jammed follower's returns swing 4-7x wider than a linked one's
    (measured, docs/design.md), so batch normalisation shrinks the normal mode's
    advantages by about 2x against the entropy bonus and lets the few jammed samples carry
    most of the gradient; per mode, each decision mode gets unit scale.

    Shapes: adv ``[N]``, attacked ``[N]`` bool. A mode with fewer than 2 samples is only
    centred.
    """
    if mode == "batch":
        return (adv - adv.mean()) / (adv.std() + 1e-8)
    if mode != "per-mode":
        raise ValueError(f"adv_norm must be 'batch' or 'per-mode', not {mode!r}")
    out = torch.empty_like(adv)
    for sel in (attacked, ~attacked):
        a = adv[sel]
        if a.numel() == 0:
            continue
        std = a.std() if a.numel() > 1 else a.new_ones(())
        out[sel] = (a - a.mean()) / (std + 1e-8)
    return out


def set_projected_grads(params: list[torch.nn.Parameter],
                        losses: list[torch.Tensor]) -> None:
    """``p.grad`` = g_0 + g_1 with g_1 projected off g_0 where they conflict (PCGrad, one
    way): ``losses`` = [linked part, jammed part] of the minibatch loss (each weighted by
    its share, so they sum to the usual loss). The jammed decisions then cannot push the
    parameters against what the linked decisions ask for. A part with no samples (a NaN
    mean) counts as zero."""
    grads = []
    for loss in losses:
        if not torch.isfinite(loss):
            grads.append(torch.zeros(sum(p.numel() for p in params)))
            continue
        g = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
        grads.append(torch.cat([torch.zeros(p.numel()) if x is None else x.reshape(-1)
                                for x, p in zip(g, params, strict=True)]))
    g0, g1 = grads
    dot = torch.dot(g0, g1)
    if dot < 0:
        g1 = g1 - dot / g0.dot(g0).clamp_min(1e-20) * g0
    total = g0 + g1
    k = 0
    for p in params:
        n = p.numel()
        p.grad = total[k:k + n].view_as(p).clone()
        k += n


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor,
                terminals: torch.Tensor, cuts: torch.Tensor, gamma: float,
                lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a rollout.

    Args:
        rewards, values: ``[T, n]`` r_t and V(s_t).
        next_values: ``[T, n]`` V(s_{t+1}) of the observation that followed step t (before
            any reset), the bootstrap for time limits and for the rollout's end.
        terminals: ``[T, n]`` bool, s_{t+1} is a true terminal (bootstrap with 0).
        cuts: ``[T, n]`` bool, the trace ends after step t (terminal or time limit); the
            last row is always treated as a cut (end of the rollout).

    Returns:
        advantages, returns ``[T, n]``.
    """
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    not_term = (~terminals).to(rewards.dtype)
    cont = (~cuts).to(rewards.dtype)
    for t in range(T - 1, -1, -1):
        delta = rewards[t] + gamma * next_values[t] * not_term[t] - values[t]
        carry = cont[t] if t < T - 1 else torch.zeros_like(last)
        last = delta + gamma * lam * carry * last
        adv[t] = last
    return adv, adv + values


@dataclass
class PPOLoss:
    total: torch.Tensor
    policy: torch.Tensor
    value: torch.Tensor
    entropy: torch.Tensor
    approx_kl: torch.Tensor
    clip_frac: torch.Tensor


def ppo_loss(new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor,
             values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor,
             entropy: torch.Tensor, clip_eps: float, beta: float,
             value_coef: float) -> PPOLoss:
    """Clipped surrogate + clipped value loss - entropy bonus (all inputs ``[n]``)."""
    log_ratio = new_logp - old_logp
    ratio = torch.exp(log_ratio)
    surr = torch.min(ratio * adv, torch.clamp(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv)
    policy = -surr.mean()
    v_clip = old_values + torch.clamp(values - old_values, -clip_eps, clip_eps)
    value = torch.max((values - returns) ** 2, (v_clip - returns) ** 2).mean()
    ent = entropy.mean()
    total = policy + value_coef * value - beta * ent
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_frac = ((ratio - 1.0).abs() > clip_eps).float().mean()
    return PPOLoss(total, policy, value, ent, approx_kl, clip_frac)


def linear_decay(initial: float, minimum: float, fraction: float, schedule: str) -> float:
    """ML-Agents' linear schedule: ``initial`` at 0 down to ``minimum`` at fraction 1."""
    if schedule == "constant":
        return initial
    return max(minimum, initial - (initial - minimum) * min(max(fraction, 0.0), 1.0))


def capped_log_std(log_std: torch.Tensor, init_log_std: float, std_final: float,
                   fraction: float) -> torch.Tensor:
    """The exploration schedule of ``PPOConfig.std_final`` (ours): ``log_std`` bounded above
    by the log of a cap that falls linearly from ``exp(init_log_std)`` at fraction 0 to
    ``std_final`` at fraction 1; unchanged when ``std_final <= 0``. Where the cap binds,
    the learned parameter gets no gradient (it is the cap that acts)."""
    if std_final <= 0.0:
        return log_std
    cap = linear_decay(math.exp(init_log_std), std_final, fraction, "linear")
    return torch.clamp(log_std, max=math.log(cap))


def gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Joint log-density of a diagonal Gaussian, summed over the last dim."""
    var = torch.exp(2 * log_std)
    return (-((a - mean) ** 2) / (2 * var) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    return (log_std + 0.5 * math.log(2 * math.pi * math.e)).sum(-1)


# ----------------------------------------------------------------------------- training


def rollout_state_tensors(out: StepOutput, ep_return: torch.Tensor, ep_error: torch.Tensor,
                          ep_attacked: torch.Tensor) -> dict[str, torch.Tensor]:
    """The simulator state, current observation and episode accumulators of a trainer, as
    named tensors for ``resume.safetensors`` (shared by PPO and SAC)."""
    t = {f"sim.{k}": v for k, v in out.state._asdict().items()}
    t.update({f"obs.{k}": v for k, v in out.obs._asdict().items()})
    t.update({"ep.return": ep_return, "ep.error": ep_error, "ep.attacked": ep_attacked})
    return t


def restore_rollout_state(resume: dict[str, torch.Tensor]
                          ) -> tuple[StepOutput, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inverse of :func:`rollout_state_tensors`. Measurements, reward and metrics of the last
    step are not needed to continue a rollout and are left empty."""
    state = SimState(**{k: resume[f"sim.{k}"] for k in SimState._fields})
    obs = PolicyObservation(**{k: resume[f"obs.{k}"] for k in PolicyObservation._fields})
    out = StepOutput(state, None, obs, None, None, {})  # type: ignore[arg-type]
    return out, resume["ep.return"], resume["ep.error"], resume["ep.attacked"]


def checkpoint_updates(n_updates: int, n_checkpoints: int) -> set[int]:
    """Update counts (1-based) after which a checkpoint is written: evenly spaced, last one
    at the end."""
    k = max(1, min(n_checkpoints, n_updates))
    return {max(1, round(i * n_updates / k)) for i in range(1, k + 1)}


@dataclass
class Trainer:
    """All mutable training state; :meth:`state_tensors` / :meth:`load_state` round-trip it."""

    cfg: PPOConfig
    params: SimParams
    actor: Actor
    critic: Critic
    opt: torch.optim.Adam
    sim_gen: torch.Generator
    sample_gen: torch.Generator
    out: StepOutput | None = None
    update: int = 0
    ep_return: torch.Tensor | None = None  # [B, F] running sums of reward
    ep_error: torch.Tensor | None = None  # [B, F] running sums of formation error
    ep_attacked: torch.Tensor | None = None
    ep_len: int = 0
    last_episode: dict | None = None

    @property
    def n_followers(self) -> int:
        return self.params.scenario.n_followers

    @property
    def update_size(self) -> int:
        return self.cfg.n_envs * self.n_followers * self.cfg.horizon

    @property
    def n_updates(self) -> int:
        return math.ceil(self.cfg.total_steps / self.update_size)

    @property
    def steps_done(self) -> int:
        return self.update * self.update_size

    def exploration_log_std(self) -> torch.Tensor:
        """The policy's log-std now: the learned one under the ``std_final`` cap. Constant
        within an iteration (``steps_done`` moves after the update), so the rollout's and
        the update's log-probabilities use the same value."""
        frac = self.steps_done / max(self.cfg.total_steps, 1)
        return capped_log_std(self.actor.log_std, self.cfg.init_log_std, self.cfg.std_final,
                              frac)

    # -- environment -----------------------------------------------------------------

    def attack_scale(self) -> float:
        """Curriculum factor on the attackers' target probability: 0 before the fraction
        ``attack_start`` of training, then a linear ramp to 1 over ``attack_ramp`` (a step
        when it is 0); 1 throughout when both are 0."""
        frac = self.steps_done / max(self.cfg.total_steps, 1)
        start, ramp = self.cfg.attack_start, self.cfg.attack_ramp
        if frac < start:
            return 0.0
        if ramp <= 0.0:
            return 1.0
        return min(1.0, (frac - start) / ramp)

    def _reset_envs(self) -> None:
        self.out = reset(self.params, self.cfg.n_envs, self.sim_gen,
                         attack_scale=self.attack_scale())
        B, F = self.cfg.n_envs, self.n_followers
        self.ep_return = torch.zeros(B, F)
        self.ep_error = torch.zeros(B, F)
        self.ep_attacked = torch.zeros(B, F)
        self.ep_len = 0

    def _values(self, obs: PolicyObservation) -> torch.Tensor:
        return self.critic(obs.self_obs, obs.nbr_obs, obs.nbr_mask)

    @torch.no_grad()
    def collect(self) -> dict[str, torch.Tensor]:
        """One rollout of ``horizon`` steps; tensors ``[H, B*F, ...]``."""
        cfg = self.cfg
        if self.out is None:
            self._reset_envs()
        H, B, F = cfg.horizon, cfg.n_envs, self.n_followers
        n = B * F
        M = self.params.scenario.n_max
        buf = {
            "self_obs": torch.zeros(H, n, self.out.obs.self_obs.shape[-1]),
            "nbr_obs": torch.zeros(H, n, M, self.out.obs.nbr_obs.shape[-1]),
            "nbr_mask": torch.zeros(H, n, M, dtype=torch.bool),
            "action": torch.zeros(H, n, 4),
            "logp": torch.zeros(H, n),
            "value": torch.zeros(H, n),
            "next_value": torch.zeros(H, n),
            "reward": torch.zeros(H, n),
            "terminal": torch.zeros(H, n, dtype=torch.bool),
            "cut": torch.zeros(H, n, dtype=torch.bool),
            "error": torch.zeros(H, n),
            "attacked": torch.zeros(H, n, dtype=torch.bool),
        }
        if cfg.aux_coef > 0:  # privileged targets of the link estimator (link_truth)
            buf["aux_self"] = torch.zeros_like(buf["self_obs"])
            buf["aux_nbr"] = torch.zeros_like(buf["nbr_obs"])
            buf["aux_mask"] = torch.zeros_like(buf["nbr_mask"])
        log_std = self.exploration_log_std()
        std = log_std.exp()
        value = self._values(self.out.obs)
        dp = cfg.decision_period
        for t in range(H):
            obs = self.out.obs
            mean = self.actor(obs.self_obs, obs.nbr_obs, obs.nbr_mask)
            eps = torch.randn(mean.shape, generator=self.sample_gen)
            action = mean + std * eps
            buf["self_obs"][t] = obs.self_obs.reshape(n, -1)
            buf["nbr_obs"][t] = obs.nbr_obs.reshape(n, M, -1)
            buf["nbr_mask"][t] = obs.nbr_mask.reshape(n, M)
            buf["action"][t] = action.reshape(n, 4)
            buf["logp"][t] = gaussian_log_prob(mean, log_std, action).reshape(n)
            buf["value"][t] = value.reshape(n)
            if cfg.aux_coef > 0:
                truth = link_truth(self.params, self.out.state, self.out.meas)
                buf["aux_self"][t] = truth.self_obs.reshape(n, -1)
                buf["aux_nbr"][t] = truth.nbr_obs.reshape(n, M, -1)
                buf["aux_mask"][t] = truth.nbr_mask.reshape(n, M)
            # The action is held for decision_period simulator steps (ML-Agents'
            # DecisionRequester); the rewards in between add up to this decision's reward.
            r_sum = torch.zeros(B, F)
            for _ in range(dp):
                self.out = step(self.params, self.out.state, action)
                r = self.out.reward
                err = self.out.metrics["formation_error"]
                att = self.out.metrics["attacked"]
                r_sum += r
                buf["error"][t] += err.reshape(n) / dp
                buf["attacked"][t] |= att.reshape(n)
                self.ep_return += r
                self.ep_error += err
                self.ep_attacked += att.float()
                self.ep_len += 1
                if bool(self.out.done.any()):
                    break
            buf["reward"][t] = r_sum.reshape(n)
            next_value = self._values(self.out.obs)  # V of the observation after decision t
            buf["next_value"][t] = next_value.reshape(n)
            if bool(self.out.done.any()):  # fixed-length episodes end together
                buf["cut"][t] = True
                self.last_episode = {
                    "episode_return": float(self.ep_return.mean()),
                    "episode_formation_error": float((self.ep_error / self.ep_len).mean()),
                    "episode_attacked_fraction": float((self.ep_attacked / self.ep_len).mean()),
                }
                self._reset_envs()
                next_value = self._values(self.out.obs)
            value = next_value
        if cfg.normalize:  # ML-Agents updates its normaliser with each batch of experience
            for net in (self.actor.net, self.critic.net):
                net.update_normalizer(buf["self_obs"], buf["nbr_obs"], buf["nbr_mask"])
        return buf

    def update_policy(self, buf: dict[str, torch.Tensor]) -> dict[str, float]:
        cfg = self.cfg
        frac = self.steps_done / max(cfg.total_steps, 1)
        lr = linear_decay(cfg.lr, 1e-10, frac, cfg.lr_schedule)
        clip = linear_decay(cfg.clip_eps, 0.1, frac, cfg.lr_schedule)
        beta = linear_decay(cfg.entropy_beta, 1e-5, frac, cfg.lr_schedule)
        for g in self.opt.param_groups:
            g["lr"] = lr * g.get("lr_scale", 1.0)
        adv, ret = compute_gae(buf["reward"], buf["value"], buf["next_value"], buf["terminal"],
                               buf["cut"], cfg.gamma, cfg.gae_lambda)
        flat = {k: v.reshape(-1, *v.shape[2:]) for k, v in buf.items()}
        adv = adv.reshape(-1)
        ret = ret.reshape(-1)
        adv = normalize_advantages(adv, flat["attacked"], cfg.adv_norm)
        N = adv.shape[0]
        stats: dict[str, list[float]] = {k: [] for k in
                                         ("policy", "value", "entropy", "approx_kl", "clip_frac")}
        aux_losses: list[float] = []
        params = list(self.actor.parameters()) + list(self.critic.parameters())
        for _ in range(cfg.epochs):
            perm = torch.randperm(N, generator=self.sample_gen)
            for s in range(0, N - cfg.batch_size + 1, cfg.batch_size):
                idx = perm[s:s + cfg.batch_size]
                so, nb, mk = flat["self_obs"][idx], flat["nbr_obs"][idx], flat["nbr_mask"][idx]
                mean = self.actor(so, nb, mk)
                log_std = self.exploration_log_std()
                logp = gaussian_log_prob(mean, log_std, flat["action"][idx])
                ent = gaussian_entropy(log_std).expand(idx.shape[0])
                val = self.critic(so, nb, mk)
                adv_b = adv[idx]
                if not cfg.jammed_policy_loss:  # surrogate from linked decisions only
                    linked = so[:, LINK_FLAG] != 0
                    adv_b = adv_b * linked / linked.float().mean().clamp_min(1e-8)
                loss = ppo_loss(logp, flat["logp"][idx], adv_b, val, flat["value"][idx],
                                ret[idx], ent, clip, beta, cfg.value_coef)
                self.opt.zero_grad(set_to_none=True)
                if cfg.aux_coef > 0:  # the link estimators of actor and critic
                    a_so, a_nb, a_mk = (flat["aux_self"][idx], flat["aux_nbr"][idx],
                                        flat["aux_mask"][idx])
                    if cfg.aux_data == "jammed":  # link flag down at the decision
                        sel = so[:, LINK_FLAG] == 0
                        a_so, a_nb, a_mk = a_so[sel], a_nb[sel], a_mk[sel]
                    aux = (self.actor.net.link_estimate_loss(a_so, a_nb, a_mk)
                           + self.critic.net.link_estimate_loss(a_so, a_nb, a_mk))
                    (cfg.aux_coef * aux).backward()  # its own graph; adds to the PPO grads
                    aux_losses.append(float(aux.detach()))
                if cfg.mode_grad == "project":
                    jammed = flat["attacked"][idx]
                    set_projected_grads(params, [
                        ppo_loss(logp[m], flat["logp"][idx][m], adv[idx][m], val[m],
                                 flat["value"][idx][m], ret[idx][m], ent[m], clip, beta,
                                 cfg.value_coef).total * (m.sum() / m.numel())
                        for m in (~jammed, jammed)])
                else:
                    loss.total.backward()
                if cfg.max_grad_norm > 0:
                    torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                self.opt.step()
                for k in stats:
                    stats[k].append(float(getattr(loss, k).detach()))
        out = {f"loss_{k}" if k in ("policy", "value") else k: sum(v) / max(len(v), 1)
               for k, v in stats.items()}
        out["loss_aux"] = sum(aux_losses) / len(aux_losses) if aux_losses else float("nan")
        out.update(lr=lr, clip_eps=clip, beta=beta,
                   std=float(self.exploration_log_std().detach().exp().mean()))
        return out

    # -- persistence -----------------------------------------------------------------

    def policy_tensors(self) -> dict[str, torch.Tensor]:
        d = {f"actor.{k}": v for k, v in self.actor.state_dict().items()}
        d.update({f"critic.{k}": v for k, v in self.critic.state_dict().items()})
        return d

    def policy_meta(self) -> dict[str, str]:
        return {"algo": "ppo", "encoder": self.cfg.encoder,
                "n_max": str(self.params.scenario.n_max), "hidden": str(self.cfg.hidden),
                "encoder_dim": str(self.cfg.encoder_dim), "fuse": self.cfg.fuse,
                "decision_period": str(self.cfg.decision_period),
                "normalize": str(int(self.cfg.normalize)),
                "v_max": str(self.params.scenario.dynamics.v_max),
                "yaw_rate_max": str(self.params.scenario.dynamics.yaw_rate_max),
                "steps": str(self.steps_done)}

    def resume_tensors(self) -> tuple[dict[str, torch.Tensor], dict]:
        opt_t, opt_info = flatten_optimizer(self.opt)
        t: dict[str, torch.Tensor] = dict(opt_t)
        t["rng.sim"] = self.sim_gen.get_state()
        t["rng.sample"] = self.sample_gen.get_state()
        assert self.out is not None
        t.update(rollout_state_tensors(self.out, self.ep_return, self.ep_error,
                                       self.ep_attacked))
        info = {"update": self.update, "ep_len": self.ep_len, "optimizer": opt_info,
                "last_episode": self.last_episode}
        return t, info

    def load_state(self, policy: dict[str, torch.Tensor], resume: dict[str, torch.Tensor],
                   info: dict) -> None:
        self.actor.load_state_dict({k[6:]: v for k, v in policy.items()
                                    if k.startswith("actor.")})
        self.critic.load_state_dict({k[7:]: v for k, v in policy.items()
                                     if k.startswith("critic.")})
        restore_optimizer(self.opt, resume, info["optimizer"])
        self.sim_gen.set_state(resume["rng.sim"])
        self.sample_gen.set_state(resume["rng.sample"])
        self.out, self.ep_return, self.ep_error, self.ep_attacked = restore_rollout_state(resume)
        self.ep_len = int(info["ep_len"])
        self.update = int(info["update"])
        self.last_episode = info.get("last_episode")


def build_trainer(cfg: PPOConfig) -> Trainer:
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    if cfg.aux_coef > 0 and cfg.fuse == "concat":
        raise ValueError("aux_coef > 0 trains the fill readout: it needs a fill or "
                         "estimate fuse")
    if cfg.aux_data not in ("all", "jammed"):
        raise ValueError(f"aux_data must be 'all' or 'jammed', not {cfg.aux_data!r}")
    if not (cfg.std_final == 0.0 or 0.0 < cfg.std_final <= math.exp(cfg.init_log_std)):
        raise ValueError(f"std_final must be 0 (off) or in (0, exp(init_log_std)], "
                         f"not {cfg.std_final}")
    if cfg.aux_coef > 0 and cfg.mode_grad != "sum":
        raise ValueError("aux_coef > 0 needs mode_grad = 'sum' (project sets the gradients)")
    scen = load_scenario(cfg.scenario)
    params = SimParams.from_scenario(scen)
    torch.manual_seed(cfg.seed)
    net = net_options(cfg)
    actor = Actor(cfg.encoder, scen.n_max, cfg.hidden, cfg.init_log_std, cfg.normalize, **net)
    critic = Critic(cfg.critic_encoder or cfg.encoder, scen.n_max, cfg.hidden, cfg.normalize,
                    **net)
    params_all = list(actor.parameters()) + list(critic.parameters())
    if cfg.encoder_lr_scale == 1.0:
        opt = torch.optim.Adam(params_all, lr=cfg.lr)
    else:  # the encoders' parameters in a second group with a scaled learning rate
        enc = {id(p) for p in (*actor.net.encoder.parameters(), *critic.net.encoder.parameters())}
        opt = torch.optim.Adam(
            [{"params": [p for p in params_all if id(p) not in enc], "lr_scale": 1.0},
             {"params": [p for p in params_all if id(p) in enc],
              "lr_scale": cfg.encoder_lr_scale}], lr=cfg.lr)
    return Trainer(cfg, params, actor, critic, opt,
                   torch.Generator().manual_seed(cfg.seed),
                   torch.Generator().manual_seed(cfg.seed + 1_000_003))


LOG_FIELDS = ["update", "steps", "wall_s", "samples_per_s", "mean_step_reward",
              "formation_error", "attacked_fraction", "episode_return",
              "episode_formation_error", "episode_attacked_fraction", "loss_policy",
              "loss_value", "entropy", "approx_kl", "clip_frac", "lr", "clip_eps", "beta", "std",
              "loss_aux"]


def train_ppo(cfg: PPOConfig, out_dir: str | Path, resume: bool = False,
              stop_after: int | None = None, progress: bool = True,
              on_update: Callable[[dict], None] | None = None) -> Trainer:
    """Train (or continue training) into ``out_dir``.

    ``out_dir`` receives ``config.json`` (the resolved config), ``train_log.csv``,
    ``checkpoints/step_*/`` and ``final/`` (the last policy). With ``resume`` the run
    continues from the newest readable checkpoint with the saved config (``cfg`` may only
    change ``total_steps``). ``stop_after`` stops (with a checkpoint) once that many
    agent-steps are done, as a kill would, leaving a resumable run.
    """
    out = Path(out_dir)
    ck_root = out / "checkpoints"
    if resume:
        saved = json.loads((out / "config.json").read_text())
        saved_cfg = config_from_dict(PPOConfig, saved)
        saved_cfg.total_steps = cfg.total_steps if cfg.total_steps else saved_cfg.total_steps
        cfg = saved_cfg
    else:
        if list_checkpoints(ck_root):
            raise FileExistsError(f"{out}: already holds a training run; use --resume to "
                                  "continue it or choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "config.json", json.dumps(config_to_dict(cfg), indent=1))
    tr = build_trainer(cfg)
    if resume:
        _resume_from_latest(tr, ck_root)
    log_path = out / "train_log.csv"
    _truncate_log(log_path, tr.update)
    writer = _tensorboard(out)
    ck_at = checkpoint_updates(tr.n_updates, cfg.checkpoints)
    bar = tqdm(total=tr.n_updates * tr.update_size, initial=tr.steps_done, unit="step",
               unit_scale=True, disable=not progress, desc=f"ppo-{cfg.encoder}")
    t_start = time.perf_counter()
    steps_at_start = tr.steps_done
    while tr.update < tr.n_updates:
        buf = tr.collect()
        stats = tr.update_policy(buf)
        tr.update += 1
        wall = time.perf_counter() - t_start
        row = {
            "update": tr.update, "steps": tr.steps_done, "wall_s": round(wall, 3),
            "samples_per_s": round((tr.steps_done - steps_at_start) / max(wall, 1e-9), 1),
            "mean_step_reward": float(buf["reward"].mean()),
            "formation_error": float(buf["error"].mean()),
            "attacked_fraction": float(buf["attacked"].float().mean()),
            **(tr.last_episode or {"episode_return": float("nan"),
                                   "episode_formation_error": float("nan"),
                                   "episode_attacked_fraction": float("nan")}),
            **stats,
        }
        if tr.update % cfg.log_every == 0 or tr.update == tr.n_updates:
            _append_log(log_path, row)
            if writer is not None:
                for k, v in row.items():
                    if k not in ("update", "steps"):
                        writer.add_scalar(k, v, tr.steps_done)
        bar.update(tr.update_size)
        bar.set_postfix(ret=f"{row['episode_return']:.3f}", e_f=f"{row['formation_error']:.3f}",
                        att=f"{row['attacked_fraction']:.2f}")
        if on_update is not None:
            on_update(row)
        stopping = stop_after is not None and tr.steps_done >= stop_after
        if tr.update in ck_at or stopping:
            _write_checkpoint(tr, ck_root)
        if stopping:
            break
    bar.close()
    if writer is not None:
        writer.close()
    if tr.update >= tr.n_updates:
        save_checkpoint(out, "final", tr.policy_tensors(), tr.policy_meta())
    return tr


def _write_checkpoint(tr: Trainer, root: Path) -> None:
    res_t, res_info = tr.resume_tensors()
    save_checkpoint(root, f"step_{tr.steps_done:09d}", tr.policy_tensors(), tr.policy_meta(),
                    res_t, res_info)


def _resume_from_latest(tr, root: Path) -> None:
    """Load the newest readable checkpoint into ``tr`` (a PPO or SAC trainer)."""
    from resform.learning.checkpoint import load_policy_file

    try:
        first = latest_checkpoint(root)
    except CheckpointError as exc:
        raise CheckpointError(f"cannot resume: {exc}") from exc
    candidates = [first] + [c for c in reversed(list_checkpoints(root)) if c != first]
    errors = []
    for ck in candidates:
        try:
            pol, _ = load_policy_file(ck / "policy.safetensors")
            res, info = load_resume_file(ck / "resume.safetensors")
            tr.load_state(pol, res, info)
            if ck != first:
                print(f"resume: {first.name} unreadable, resumed from {ck.name}")
            return
        except CheckpointError as exc:
            errors.append(str(exc))
    raise CheckpointError("cannot resume, no readable checkpoint: " + "; ".join(errors))


def _truncate_log(path: Path, update: int, fields: list[str] = LOG_FIELDS) -> None:
    """Drop log rows written after the checkpoint we resume from (a killed run's tail)."""
    if not path.is_file():
        return
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    keep = [r for r in rows if int(r["update"]) <= update]
    if len(keep) != len(rows) or update == 0:
        with path.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields)
            w.writeheader()
            w.writerows(keep)


def _append_log(path: Path, row: dict, fields: list[str] = LOG_FIELDS) -> None:
    new = not path.is_file()
    with path.open("a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tb"))
