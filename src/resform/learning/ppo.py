"""PPO for the shared follower policy: every training detail in this one file.

A "step" is one follower decision (ML-Agents counts agent-steps): one decision of B
environments with F followers gives B x F steps. A decision's action is held for
``decision_period`` simulator steps (ML-Agents' DecisionRequester, default period 5: the
policy runs at 10 Hz over the 50 Hz simulator), and the rewards of those steps add up to
the decision's reward. Episodes are ``T_max`` simulator steps and end only at that time
limit (no true terminal state). One iteration (:meth:`Trainer.collect`, then
:meth:`Trainer.update_policy`):

1. **Rollout.** ``horizon`` decisions of ``n_envs`` environments under the current
   Gaussian policy ``a = mean + sigma * eps`` (the simulator clips ``a`` to [-1, 1]),
   stepped by the compiled simulator (``sim``; the eager one is the reference), the
   networks under ``torch.inference_mode``. Each environment is re-spawned when its own
   episode ends; with ``stagger`` the first episodes end at random decisions, so the
   environments are spread over the episode's phases. The
   std is the learned one under the exploration cap (``std_final``, ours):
   ``log sigma = min(log_std, log cap(f))``, the cap falling linearly from
   ``exp(init_log_std)`` to ``std_final`` in the fraction f of ``total_steps`` done; it is
   fixed within an iteration, so rollout and update use the same sigma. With ``aux_coef``
   the rollout also stores the privileged link fields (``link_truth``). The observation
   normalisers are updated from the buffer at its end (ML-Agents).
2. **Advantages.** GAE(gamma, lambda) per follower trace. A trace is cut at the rollout's
   end and at an episode's time limit, and bootstrapped with ``V(next observation)``
   there (the final observation before the reset). Returns = advantages + values.
   Advantages are normalised over the whole buffer.
3. **Update.** ``epochs`` passes in random minibatches of ``batch_size``; each minibatch
   minimises one loss with one ``backward`` and one Adam step over actor and critic,
   after a global gradient-norm clip::

       loss = L_clip + value_coef * L_value - beta * H(sigma)
              + aux_coef * (L_link(actor) + L_link(critic))

   ``L_clip``: the clipped surrogate ``-mean(min(r A, clip(r, 1 -+ eps) A))`` with the
   joint ratio ``r`` of the 4-d action (summed log-probabilities; ML-Agents' per-dimension
   ratios are a quirk we do not copy). ``L_value``: the value loss clipped with the same
   eps (mean of the elementwise max, as ML-Agents). ``H``: the Gaussian entropy at the
   capped sigma (inert while the cap binds: the cap has no gradient). ``L_link`` (ours,
   ``fuse = "estimate"`` only): the link readout's squared error against the privileged
   link fields, every follower's sample treated as jammed
   (:meth:`EncodedMLP.link_estimate_loss`).
4. **Schedules.** lr -> 1e-10, clip eps -> 0.1, beta -> 1e-5, linearly in the fraction of
   ``total_steps`` done (ML-Agents' linear schedule).

Every decision counts alike in the update. A decision is *jammed* when the link flag of
the observation it was taken on is down (``o1[LINK_FLAG] == 0``): that is the only attack
information the policy has, and the ``estimate`` fuse switches on it. The log's
``jammed_fraction`` counts those decisions (``episode_attacked_fraction`` is the simulator's
``attacked`` metric over the episode's steps, as in ``resform eval``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from resform.allocator import tune_malloc
from resform.learning.checkpoint import flatten_optimizer, restore_optimizer
from resform.learning.config import ConfigError, PPOConfig
from resform.learning.networks import LINK_FLAG, Actor, Critic, scenario_law_constants
from resform.learning.policies import fit_neighbour_buffer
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
from resform.simulation import memory as leader_memory
from resform.simulation.core import (
    SimParams,
    StepOutput,
    link_truth,
    make_step_fn,
    reset,
    reset_where,
    velocity_time_constant,
)
from resform.simulation.observation import PolicyObservation
from resform.simulation.scenario import Scenario, load_training_pool

# ----------------------------------------------------------------------------- pure parts


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor,
                cuts: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a rollout of time-limited episodes (no true
    terminal: every cut is bootstrapped with the value of the observation that followed).

    Args:
        rewards, values: ``[T, n]`` r_t and V(s_t).
        next_values: ``[T, n]`` V(s_{t+1}) of the observation that followed step t (before
            any reset), the bootstrap for time limits and for the rollout's end.
        cuts: ``[T, n]`` bool, the trace ends after step t (a time limit); the last row is
            always treated as a cut (end of the rollout).

    Returns:
        advantages, returns ``[T, n]``.
    """
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    cont = (~cuts).to(rewards.dtype)
    for t in range(T - 1, -1, -1):
        delta = rewards[t] + gamma * next_values[t] - values[t]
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


#: A training pool's ``n_envs`` is the count for a swarm of this many followers (the
#: paper's): a member with F followers runs ``round(n_envs x 6 / F)`` environments, so that
#: every update holds about ``n_envs x 6 x horizon`` agent-steps, whatever the swarm.
POOL_REFERENCE_FOLLOWERS = 6
#: The fields of :class:`Trainer` that belong to the active member of a training pool.
MEMBER_FIELDS = ("params", "step_fn", "n_envs", "out", "ep_return", "ep_error",
                 "ep_attacked", "ep_len", "ep_limit", "memory", "memory_acc")


@dataclass
class PoolMember:
    """One scenario of a training pool and its environments' rollout state: while it is
    the active member these live in the :class:`Trainer` fields of the same names."""

    params: SimParams
    step_fn: Callable
    n_envs: int
    out: StepOutput | None = None
    ep_return: torch.Tensor | None = None
    ep_error: torch.Tensor | None = None
    ep_attacked: torch.Tensor | None = None
    ep_len: torch.Tensor | None = None
    ep_limit: torch.Tensor | None = None
    memory: leader_memory.LeaderMemory | None = None
    memory_acc: torch.Tensor | None = None


def pool_envs(n_envs: int, scen: Scenario) -> int:
    """Environments of a pool member (``POOL_REFERENCE_FOLLOWERS``)."""
    return max(1, round(n_envs * POOL_REFERENCE_FOLLOWERS / scen.n_followers))


@dataclass
class Trainer:
    """All mutable training state; :meth:`state_tensors` / :meth:`load_state` round-trip it.

    A *training pool* (``cfg.scenario`` naming several scenarios,
    :func:`resform.simulation.scenario.load_training_pool`) trains on its members in turn,
    one per update (update ``u`` collects on member ``u mod len(pool)``); each member keeps
    its own environments and rollout state (:class:`PoolMember`) between its turns, and its
    neighbour buffers are fitted to the pool's largest ``n_max``. With one scenario,
    ``pool`` is empty and everything is as it always was.
    """

    cfg: PPOConfig
    params: SimParams
    actor: Actor
    critic: Critic
    opt: torch.optim.Adam
    sim_gen: torch.Generator
    sample_gen: torch.Generator
    step_fn: Callable  # the simulator step of cfg.sim (make_step_fn)
    out: StepOutput | None = None
    update: int = 0
    ep_return: torch.Tensor | None = None  # [B, F] running sums of reward
    ep_error: torch.Tensor | None = None  # [B, F] running sums of formation error
    ep_attacked: torch.Tensor | None = None
    ep_len: torch.Tensor | None = None  # [B] simulator steps of each env's episode so far
    ep_limit: torch.Tensor | None = None  # [B] the step at which each env's episode ends
    last_episode: dict | None = None
    memory: leader_memory.LeaderMemory | None = None  # cfg.memory: [B, F] leader memory
    memory_acc: torch.Tensor | None = None  # cfg.leader_acc: [B, F, 3] (memory.acceleration)
    n_envs: int = 0  # environments (of the active member): cfg.n_envs without a pool
    n_max: int = 0  # the neighbour buffer the networks take (the pool's largest)
    pool: list[PoolMember] = field(default_factory=list)  # empty: one scenario
    member: int = 0  # the active member of the pool

    @property
    def n_followers(self) -> int:
        return self.params.scenario.n_followers

    @property
    def update_size(self) -> int:
        """Agent-steps of the next update (the active member's)."""
        return self.n_envs * self.n_followers * self.cfg.horizon

    def _sizes(self) -> list[int]:
        if not self.pool:
            return [self.update_size]
        return [m.n_envs * m.params.scenario.n_followers * self.cfg.horizon for m in self.pool]

    def steps_after(self, updates: int) -> int:
        """Agent-steps done after ``updates`` updates."""
        sizes = self._sizes()
        full, part = divmod(updates, len(sizes))
        return full * sum(sizes) + sum(sizes[:part])

    @property
    def n_updates(self) -> int:
        sizes = self._sizes()
        full = max(0, self.cfg.total_steps // sum(sizes) - 1)
        u = full * len(sizes)
        while self.steps_after(u) < self.cfg.total_steps:
            u += 1
        return u

    @property
    def steps_done(self) -> int:
        return self.steps_after(self.update)

    def _store_member(self) -> None:
        for f in MEMBER_FIELDS:
            setattr(self.pool[self.member], f, getattr(self, f))

    def _load_member(self, k: int) -> None:
        for f in MEMBER_FIELDS:
            setattr(self, f, getattr(self.pool[k], f))
        self.member = k

    def _activate(self, k: int) -> None:
        """Make pool member ``k`` the active one (its state into the trainer's fields)."""
        if self.pool and k != self.member:
            self._store_member()
            self._load_member(k)

    def law_constants(self) -> torch.Tensor | None:
        """The residual law's constants for the active member's drones with
        ``cfg.law_per_scenario`` (:func:`~resform.learning.networks.scenario_law_constants`), else
        ``None``: the actor's saved ones (the first member's)."""
        return scenario_law_constants(self.params.scenario) if self.cfg.law_per_scenario else None

    def _fit(self, nbr: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return fit_neighbour_buffer(nbr, mask, self.n_max)

    def exploration_log_std(self) -> torch.Tensor:
        """The policy's log-std now: the learned one under the ``std_final`` cap. Constant
        within an iteration (``steps_done`` moves after the update), so the rollout's and
        the update's log-probabilities use the same value."""
        frac = self.steps_done / max(self.cfg.total_steps, 1)
        log_std = capped_log_std(self.actor.log_std, self.cfg.init_log_std, self.cfg.std_final,
                                 frac)
        if self.cfg.residual_noise:  # in the units of the bounded correction
            log_std = log_std + math.log(self.cfg.residual)
        return log_std

    # -- environment -----------------------------------------------------------------

    def _reset_envs(self) -> None:
        """Spawn every environment. With ``stagger`` each one's first episode ends at a
        random decision (a time limit, bootstrapped as any), so that afterwards the
        environments are spread over the episode's phases instead of all at the same step:
        a rollout of ``horizon`` decisions then holds every phase, not one slice of it."""
        cfg = self.cfg
        self.out = reset(self.params, self.n_envs, self.sim_gen)
        B, F = self.n_envs, self.n_followers
        self.ep_return = torch.zeros(B, F)
        self.ep_error = torch.zeros(B, F)
        self.ep_attacked = torch.zeros(B, F)
        self.ep_len = torch.zeros(B, dtype=torch.long)
        T = self.params.scenario.episode_steps
        self.ep_limit = torch.full((B,), T, dtype=torch.long)
        if cfg.stagger:
            dp = cfg.decision_period
            decisions = torch.randint(1, -(-T // dp) + 1, (B,), generator=self.sim_gen)
            self.ep_limit = torch.clamp(decisions * dp, max=T)
        self.memory = None
        self.memory_acc = None
        self._remember()

    def _remember(self, fresh: torch.Tensor | None = None) -> None:
        """With ``cfg.memory``: take this step's measurements into the leader memory, once
        per simulator step (the dead-reckoning integrates over ``dt``). ``fresh`` ``[B]``:
        only those (re-spawned) environments start a new memory from their first
        measurements; the others keep theirs untouched. With ``cfg.leader_acc`` also the
        leader acceleration it knows now (kept: a resumed rollout has no measurements)."""
        if not self.cfg.memory:
            return
        dt, src = self.params.scenario.dt, self.cfg.memory_source
        if fresh is None:
            self.memory = leader_memory.remember(self.memory, self.out.meas, dt, src)
        else:
            assert self.memory is not None
            new = leader_memory.remember(None, self.out.meas, dt, src)
            self.memory = leader_memory.select_rows(fresh, new, self.memory)
        if self.cfg.leader_acc:
            self.memory_acc = leader_memory.acceleration(self.memory, self.out.meas, src)

    def _obs(self) -> PolicyObservation:
        """The policy's observation now: the simulator's, with the leader memory's columns
        appended to o1 when ``cfg.memory`` (``[B, F, 17]``), and the leader acceleration's
        after them when ``cfg.leader_acc`` (``[B, F, 20]``)."""
        obs = self.out.obs
        nbr, mask = self._fit(obs.nbr_obs, obs.nbr_mask)
        return obs._replace(self_obs=self._self_obs(), nbr_obs=nbr, nbr_mask=mask)

    def _self_obs(self) -> torch.Tensor:
        """o1 of :meth:`_obs` alone (what ``law_refresh`` reads between decisions)."""
        self_obs = self.out.obs.self_obs
        if not self.cfg.memory:
            return self_obs
        return leader_memory.with_memory(self_obs, self.memory, self.params.offsets_all[1:],
                                         self.memory_acc, self.cfg.memory_source)

    def _end_episodes(self, done: torch.Tensor) -> None:
        """Log the finished episodes of the envs ``done`` ``[B]`` and re-spawn those envs."""
        n = self.ep_len[done].unsqueeze(-1).to(self.ep_error.dtype)  # [k, 1]
        self.last_episode = {
            "episode_return": float(self.ep_return[done].mean()),
            "episode_formation_error": float((self.ep_error[done] / n).mean()),
            "episode_attacked_fraction": float((self.ep_attacked[done] / n).mean()),
        }
        self.out = reset_where(self.params, self.out, done, self.sim_gen)
        self._remember(fresh=done)
        for acc in (self.ep_return, self.ep_error, self.ep_attacked):
            acc[done] = 0.0
        self.ep_len[done] = 0
        self.ep_limit[done] = self.params.scenario.episode_steps

    def _values(self, obs: PolicyObservation) -> torch.Tensor:
        return self.critic(obs.self_obs, obs.nbr_obs, obs.nbr_mask)

    @torch.no_grad()
    def collect(self) -> dict[str, torch.Tensor]:
        """One rollout of ``horizon`` decisions of every env; tensors ``[H, B*F, ...]``.

        The networks run under ``torch.inference_mode`` (no autograd bookkeeping); the
        simulator steps through ``self.step_fn`` (the compiled step by default)."""
        cfg = self.cfg
        if self.pool:
            self._activate(self.update % len(self.pool))
        if self.out is None:
            self._reset_envs()
        H, B, F = cfg.horizon, self.n_envs, self.n_followers
        n = B * F
        M = self.n_max
        buf = {
            "self_obs": torch.zeros(H, n, self._obs().self_obs.shape[-1]),
            "nbr_obs": torch.zeros(H, n, M, self.out.obs.nbr_obs.shape[-1]),
            "nbr_mask": torch.zeros(H, n, M, dtype=torch.bool),
            "action": torch.zeros(H, n, 4),
            "logp": torch.zeros(H, n),
            "value": torch.zeros(H, n),
            "next_value": torch.zeros(H, n),
            "reward": torch.zeros(H, n),
            "cut": torch.zeros(H, n, dtype=torch.bool),
            "error": torch.zeros(H, n),
        }
        if cfg.aux_coef > 0:  # privileged targets of the link estimator (link_truth)
            buf["aux_self"] = torch.zeros_like(buf["self_obs"])
            buf["aux_nbr"] = torch.zeros_like(buf["nbr_obs"])
            buf["aux_mask"] = torch.zeros_like(buf["nbr_mask"])
        log_std = self.exploration_log_std()
        std = log_std.exp()
        law = self.law_constants()
        with torch.inference_mode():
            value = self._values(self._obs())
        dp = cfg.decision_period
        for t in range(H):
            obs = self._obs()
            with torch.inference_mode():
                mean = self.actor(obs.self_obs, obs.nbr_obs, obs.nbr_mask, law)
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
                aux_self = truth.self_obs
                if cfg.memory:  # the memory as observed (its age tells jammed rows apart)
                    aux_self = torch.cat([aux_self, obs.self_obs[..., truth.self_obs.shape[-1]:]],
                                         dim=-1)
                buf["aux_self"][t] = aux_self.reshape(n, -1)
                aux_nbr, aux_mask = self._fit(truth.nbr_obs, truth.nbr_mask)
                buf["aux_nbr"][t] = aux_nbr.reshape(n, M, -1)
                buf["aux_mask"][t] = aux_mask.reshape(n, M)
            # The action is held for decision_period simulator steps (ML-Agents'
            # DecisionRequester); the rewards in between add up to this decision's reward.
            # With law_refresh its law part follows each step's measurements (a fixed part
            # of the environment: the sampled action and its log-probability are unchanged).
            if cfg.law_refresh:
                with torch.inference_mode():
                    law0 = self.actor.law_on_observation(obs.self_obs, law)
            r_sum = torch.zeros(B, F)
            for k in range(dp):
                executed = action
                if cfg.law_refresh and k > 0:
                    with torch.inference_mode():
                        executed = action + self.actor.law_on_observation(
                            self._self_obs(), law) - law0
                self.out = self.step_fn(self.params, self.out.state, executed)
                self._remember()
                r = self.out.reward
                err = self.out.metrics["formation_error"]
                if self.cfg.reward_error == "linear":  # -e^2 / T -> -e / T, the rest kept
                    r = r + (err * err - err) / float(self.params.scenario.episode_steps)
                r_sum += r
                buf["error"][t] += err.reshape(n) / dp
                self.ep_return += r
                self.ep_error += err
                self.ep_attacked += self.out.metrics["attacked"].float()
                self.ep_len += 1
                done = self.out.done | (self.ep_len >= self.ep_limit)
                if bool(done.any()):  # a time limit ends this decision early
                    break
            buf["reward"][t] = r_sum.reshape(n)
            with torch.inference_mode():  # V of the observation after decision t
                next_value = self._values(self._obs())
            buf["next_value"][t] = next_value.reshape(n)
            if bool(done.any()):
                buf["cut"][t] = done.repeat_interleave(F)
                self._end_episodes(done)
                with torch.inference_mode():  # the re-spawned envs' first values
                    obs = self._obs()
                    next_value = next_value.clone()
                    next_value[done] = self.critic(obs.self_obs[done], obs.nbr_obs[done],
                                                   obs.nbr_mask[done])
            value = next_value
        if cfg.normalize:  # ML-Agents updates its normaliser with each batch of experience
            for net in (self.actor.net, self.critic.net):
                net.update_normalizer(buf["self_obs"], buf["nbr_obs"], buf["nbr_mask"])
        return buf

    def update_policy(self, buf: dict[str, torch.Tensor]) -> dict[str, float]:
        """Steps 2-4 of the module docstring on one rollout buffer; returns the mean losses
        and the schedules' values."""
        cfg = self.cfg
        frac = self.steps_done / max(cfg.total_steps, 1)
        lr = linear_decay(cfg.lr, 1e-10, frac, cfg.lr_schedule)
        clip = linear_decay(cfg.clip_eps, 0.1, frac, cfg.lr_schedule)
        beta = linear_decay(cfg.entropy_beta, 1e-5, frac, cfg.lr_schedule)
        for g in self.opt.param_groups:
            g["lr"] = lr
        law = self.law_constants()  # the member the buffer was collected on is still active
        adv, ret = compute_gae(buf["reward"], buf["value"], buf["next_value"], buf["cut"],
                               cfg.gamma, cfg.gae_lambda)
        flat = {k: v.reshape(-1, *v.shape[2:]) for k, v in buf.items()}
        adv = adv.reshape(-1)
        flat["adv"] = (adv - adv.mean()) / (adv.std() + 1e-8)
        flat["ret"] = ret.reshape(-1)
        keys = ["self_obs", "nbr_obs", "nbr_mask", "action", "logp", "value", "adv", "ret"]
        if cfg.aux_coef > 0:
            keys += ["aux_self", "aux_nbr", "aux_mask"]
        N = flat["adv"].shape[0]
        stats: dict[str, list[float]] = {k: [] for k in ("policy", "value", "entropy",
                                                         "approx_kl", "clip_frac", "aux")}
        params = list(self.actor.parameters()) + list(self.critic.parameters())
        for _ in range(cfg.epochs):
            perm = torch.randperm(N, generator=self.sample_gen)
            for s in range(0, N - cfg.batch_size + 1, cfg.batch_size):
                b = {k: flat[k][perm[s:s + cfg.batch_size]] for k in keys}
                obs = (b["self_obs"], b["nbr_obs"], b["nbr_mask"])
                mean = self.actor(*obs, law)
                log_std = self.exploration_log_std()
                logp = gaussian_log_prob(mean, log_std, b["action"])
                ent = gaussian_entropy(log_std).expand(logp.shape[0])
                loss = ppo_loss(logp, b["logp"], b["adv"], self.critic(*obs), b["value"],
                                b["ret"], ent, clip, beta, cfg.value_coef)
                total = loss.total
                if cfg.aux_coef > 0:  # the link readouts of actor and critic
                    truth = (b["aux_self"], b["aux_nbr"], b["aux_mask"])
                    aux = (self.actor.net.link_estimate_loss(*truth)
                           + self.critic.net.link_estimate_loss(*truth))
                    total = total + cfg.aux_coef * aux
                    stats["aux"].append(float(aux.detach()))
                self.opt.zero_grad(set_to_none=True)
                total.backward()
                if cfg.max_grad_norm > 0:
                    torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                self.opt.step()
                for k in ("policy", "value", "entropy", "approx_kl", "clip_frac"):
                    stats[k].append(float(getattr(loss, k).detach()))
        names = {"policy": "loss_policy", "value": "loss_value", "aux": "loss_aux"}
        out = {names.get(k, k): sum(v) / len(v) if v else None  # None: no such loss here
               for k, v in stats.items()}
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
                "n_max": str(self.n_max), "hidden": str(self.cfg.hidden),
                "fuse": self.cfg.fuse, "memory": str(int(self.cfg.memory)),
                "memory_fuse": self.cfg.memory_fuse, "memory_source": self.cfg.memory_source,
                "leader_acc": str(int(self.cfg.leader_acc)),
                "residual": str(self.cfg.residual), "residual_law": self.cfg.residual_law,
                "residual_source": self.cfg.residual_source,
                "correction": self.cfg.correction,
                "correction_age": str(self.cfg.correction_age),
                "law_refresh": str(int(self.cfg.law_refresh)),
                "law_per_scenario": str(int(self.cfg.law_per_scenario)),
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
        info = {"update": self.update, "optimizer": opt_info, "last_episode": self.last_episode}
        if not self.pool:
            t.update(self._rollout_tensors())
            return t, info
        # a pool: every member that has run so far, each under its own prefix
        self._store_member()
        started = [k for k, m in enumerate(self.pool) if m.out is not None]
        active = self.member
        for k in started:
            self._load_member(k)
            t.update({f"pool{k}.{name}": v for name, v in self._rollout_tensors().items()})
        self._load_member(active)
        info["pool_started"] = started
        return t, info

    def _rollout_tensors(self) -> dict[str, torch.Tensor]:
        """The active environments' rollout state (of the active pool member)."""
        assert self.out is not None
        t = rollout_state_tensors(self.out, self.ep_return, self.ep_error, self.ep_attacked)
        t["ep.len"], t["ep.limit"] = self.ep_len, self.ep_limit
        if self.memory is not None:
            t.update({f"memory.{k}": v for k, v in self.memory._asdict().items()})
        if self.memory_acc is not None:
            t["memory_acc"] = self.memory_acc.clone()  # relay-law: it is memory.acc itself
        return t

    def load_state(self, policy: dict[str, torch.Tensor], resume: dict[str, torch.Tensor],
                   info: dict) -> None:
        self.actor.load_state_dict({k[6:]: v for k, v in policy.items()
                                    if k.startswith("actor.")})
        self.critic.load_state_dict({k[7:]: v for k, v in policy.items()
                                     if k.startswith("critic.")})
        restore_optimizer(self.opt, resume, info["optimizer"])
        self.sim_gen.set_state(resume["rng.sim"])
        self.sample_gen.set_state(resume["rng.sample"])
        self.update = int(info["update"])
        self.last_episode = info.get("last_episode")
        if not self.pool:
            self._restore_rollout(resume, info)
            return
        if "pool_started" not in info:
            raise ValueError("resume file: no pool state (a run saved with one scenario, "
                             "resumed with a pool)")
        for k in info["pool_started"]:
            prefix = f"pool{k}."
            self._load_member(k)
            self._restore_rollout({n[len(prefix):]: v for n, v in resume.items()
                                   if n.startswith(prefix)}, info)
            self._store_member()
        self._load_member(self.update % len(self.pool))

    def _restore_rollout(self, resume: dict[str, torch.Tensor], info: dict) -> None:
        """Inverse of :meth:`_rollout_tensors`, into the active member."""
        self.out, self.ep_return, self.ep_error, self.ep_attacked = restore_rollout_state(
            resume, self.params)
        B = self.ep_return.shape[0]
        T = self.params.scenario.episode_steps
        # checkpoints written before staggered episodes hold one step count for all envs
        self.ep_len = (resume["ep.len"].clone() if "ep.len" in resume else
                       torch.full((B,), int(info["ep_len"]), dtype=torch.long))
        self.ep_limit = (resume["ep.limit"].clone() if "ep.limit" in resume else
                         torch.full((B,), T, dtype=torch.long))
        if self.cfg.memory:
            if "memory.acc" not in resume and "memory.rel" in resume:
                # saved before the field existed; it is rewritten before it is read (at
                # the next step's memory update)
                resume = {**resume, "memory.acc": torch.zeros_like(resume["memory.rel"])}
            missing = [k for k in leader_memory.LeaderMemory._fields if f"memory.{k}" not in resume]
            if missing:
                raise ValueError(f"resume file: missing leader-memory fields {missing} "
                                 "(a run saved without memory = true)")
            self.memory = leader_memory.LeaderMemory(
                **{k: resume[f"memory.{k}"].clone() for k in leader_memory.LeaderMemory._fields})
        if self.cfg.leader_acc:
            if "memory_acc" not in resume:
                raise ValueError("resume file: no leader acceleration (a run saved without "
                                 "leader_acc = true)")
            self.memory_acc = resume["memory_acc"].clone()


def build_trainer(cfg: PPOConfig) -> Trainer:
    """A fresh trainer for ``cfg`` (networks seeded with ``cfg.seed``)."""
    tune_malloc()  # fewer page faults in rollout and update (resform.allocator)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    scenarios = load_training_pool(cfg.scenario)
    scen = scenarios[0]
    n_envs = [cfg.n_envs] if len(scenarios) == 1 else [pool_envs(cfg.n_envs, sc)
                                                          for sc in scenarios]
    update_size = min(b * sc.n_followers * cfg.horizon
                      for b, sc in zip(n_envs, scenarios, strict=True))
    n_max = max(sc.n_max for sc in scenarios)
    if cfg.batch_size > update_size:
        raise ConfigError(f"config field 'batch_size': {cfg.batch_size} is larger than the "
                          f"rollout buffer (n_envs x followers x horizon = {update_size}); "
                          "no minibatch would be drawn")
    torch.manual_seed(cfg.seed)
    # the residual law's constants are the first member's (a pool's drone models may differ)
    actor = Actor(cfg.encoder, n_max, cfg.hidden, cfg.init_log_std, cfg.normalize,
                  residual=cfg.residual, residual_law=cfg.residual_law,
                  residual_source=cfg.residual_source, correction=cfg.correction,
                  correction_age=cfg.correction_age,
                  tau=velocity_time_constant(scen),
                  v_max=scen.dynamics.v_max, fuse=cfg.fuse, memory=cfg.memory,
                  memory_fuse=cfg.memory_fuse, leader_acc=cfg.leader_acc)
    critic = Critic(cfg.encoder, n_max, cfg.hidden, cfg.normalize, fuse=cfg.fuse,
                    memory=cfg.memory, memory_fuse=cfg.memory_fuse, leader_acc=cfg.leader_acc)
    opt = torch.optim.Adam(list(actor.parameters()) + list(critic.parameters()), lr=cfg.lr)
    members = []
    for b, sc in zip(n_envs, scenarios, strict=True):
        params = SimParams.from_scenario(sc)
        members.append(PoolMember(params, make_step_fn(params, cfg.sim), b))
    first = members[0]
    return Trainer(cfg, first.params, actor, critic, opt,
                   torch.Generator().manual_seed(cfg.seed),
                   torch.Generator().manual_seed(cfg.seed + 1_000_003),
                   first.step_fn, n_envs=first.n_envs, n_max=n_max,
                   pool=members if len(members) > 1 else [])


LOG_FIELDS = ["update", "steps", "wall_s", "samples_per_s", "mean_step_reward",
              "formation_error", "jammed_fraction", "episode_return",
              "episode_formation_error", "episode_attacked_fraction", "loss_policy",
              "loss_value", "entropy", "approx_kl", "clip_frac", "lr", "clip_eps", "beta", "std",
              "loss_aux"]


def train_ppo(cfg: PPOConfig, out_dir: str | Path, resume: bool = False,
              stop_after: int | None = None, progress: bool = True,
              on_update: Callable[[dict], None] | None = None) -> Trainer:
    """Train into the run directory ``out_dir`` (layout: :mod:`resform.learning.runs`).

    A new run writes ``config.json``; with ``resume`` the run continues exactly from its
    newest readable checkpoint and ``cfg`` must be the run's config
    (``resform.learning.train.resume_run`` reads it, and may change ``total_steps``).
    ``stop_after`` stops (with a checkpoint) once that many agent-steps are done, as a kill
    would, leaving a resumable run.
    """
    out = Path(out_dir)
    tr = build_trainer(cfg)  # the scenario and the buffer are checked before out is made
    if resume:
        tr = resume_from_latest(tr, out, rebuild=lambda: build_trainer(cfg))
    else:
        start_run(out, cfg)
    log = RunLog(out, LOG_FIELDS, tr.update)
    ck_at = checkpoint_updates(tr.n_updates, cfg.checkpoints)
    bar = tqdm(total=tr.steps_after(tr.n_updates), initial=tr.steps_done, unit="step",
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
            "jammed_fraction": float((buf["self_obs"][..., LINK_FLAG] == 0).float().mean()),
            **(tr.last_episode or NO_EPISODE_YET),
            **stats,
        }
        log.check(row)  # every update: a diverged state is never checkpointed
        if tr.update % cfg.log_every == 0 or tr.update == tr.n_updates:
            log.write(row)
        bar.update(tr.update_size)
        bar.set_postfix(ret=fmt_metric(row["episode_return"]), e_f=f"{row['formation_error']:.3f}",
                        jam=f"{row['jammed_fraction']:.2f}")
        if on_update is not None:
            on_update(row)
        stopping = stop_after is not None and tr.steps_done >= stop_after
        if tr.update in ck_at or stopping:
            write_checkpoint(tr, out)
        if stopping:
            break
    bar.close()
    log.close()
    if tr.update >= tr.n_updates:
        write_final(tr, out)
    return tr
