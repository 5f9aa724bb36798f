"""The batched formation simulator: ``reset`` and ``step`` as plain functions of state.

B environments x N drones are tensor axes; no Python loop over drones or pairs runs in
``step``. Agent 0 is the scripted leader, agents 1..F the followers that take actions.

Dynamics (``docs/dynamics.md``): the paper's position dynamics m p'' + m g = f with the
attitude loop assumed ideal. The leader's thrust comes from the paper's tracking law
(eq. "controller3", first line), p''_1 = p''*_1 - k_v (v_1 - v*_1) - k_p (p_1 - p*_1);
a follower's thrust comes from an inner loop that tracks its velocity command,
p''_i = (v_cmd - v_i) / tau. Both accelerations are clipped in norm to ``accel_max``.
Integration is semi-implicit Euler with step ``dt``. With ``dynamics.model = "quadrotor"``
the same desired accelerations (the leader's law, the followers' velocity loop with gain
``k_vel``) drive the rigid body of :mod:`resform.simulation.quadrotor` instead (attitude,
motor lag, cascaded loops; its state in ``SimState.body``), and the leader acceleration the
followers measure is the one it really had.

Threats and imperfections (``docs/scenarios.md``): :mod:`resform.simulation.threats`
decides each follower's leader link (jammed, lost, spoofed) after every transition; the
measurements may be delayed and noisy (``[sensing]``), the actions delayed and
rate-limited (``[actuation]``). A mechanism the scenario does not use costs nothing: it is
skipped when the step is traced, and its state fields are empty.

Episodes have a fixed length and no early termination; ``done`` is a time-limit truncation
(bootstrap it, do not zero it). Environments reset together by :func:`reset` are at the
same step; :func:`reset_where` re-spawns some of them only (trainers stagger episodes).

Speed: :func:`step` is the eager reference. :func:`make_step_fn` (or
``Simulator(..., compiled=True)``) returns a drop-in step with the same outputs, optionally
``torch.compile``-d as one graph (``benchmarks/sim_throughput.py`` measures both).
"""

from __future__ import annotations

import types
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from resform.simulation import quadrotor, rng, threats
from resform.simulation.observation import (
    Measurements,
    PolicyObservation,
    follower_self_mask,
    measure,
    noisy,
    pairwise_distance,
    policy_observation,
)
from resform.simulation.scenario import Scenario, SpawnRegion
from resform.simulation.threats import ThreatParams
from resform.simulation.trajectories import reference_table

ACTION_DIM = 4  # velocity command (3, normalised to [-1, 1] per axis) + yaw rate (1)


class SimState(NamedTuple):
    """Simulator state. Shapes: pos, vel ``[B, N, 3]``; yaw ``[B, N]``; step ``[B]`` long;
    traj ``[B]`` long (index into the scenario's trajectory list); origin ``[B, 3]``
    (the leader's spawn, where its reference starts); attacker_pos ``[B, A, 3]`` (now;
    moving attackers move); leader_acc ``[B, 3]`` (last applied leader acceleration);
    attacker_targets ``[B, A, F]`` bool (whom each attacker can attack in this episode).

    The later mechanisms' state; each is empty (a zero-size axis) when the scenario does
    not use the mechanism: key ``[B]`` int64, attacker_on ``[B, A]``, link_bad ``[B, F]``
    (:class:`~resform.simulation.threats.ThreatState`); past ``[B, D + 1, N, 6]`` the
    last D + 1 states' positions and velocities, newest first, and past_leader_acc
    ``[B, D + 1, 3]`` (sensing delay D); cmd_queue ``[B, K, F, 4]`` the actions not yet
    applied, newest first (command delay K); last_cmd ``[B, F, 3]`` the last applied
    velocity command (rate limit); body ``[B, N, Q]`` the quadrotor's attitude, body
    rates and motor state (``dynamics.model = "quadrotor"``)."""

    pos: torch.Tensor
    vel: torch.Tensor
    yaw: torch.Tensor
    step: torch.Tensor
    traj: torch.Tensor
    origin: torch.Tensor
    attacker_pos: torch.Tensor
    leader_acc: torch.Tensor
    attacker_targets: torch.Tensor
    key: torch.Tensor
    attacker_on: torch.Tensor
    link_bad: torch.Tensor
    past: torch.Tensor
    past_leader_acc: torch.Tensor
    cmd_queue: torch.Tensor
    last_cmd: torch.Tensor
    body: torch.Tensor


class StepOutput(NamedTuple):
    """What one ``step`` (or ``reset``) returns.

    Shapes: reward ``[B, F]``; done ``[B]`` bool (time limit); metrics: see :func:`step`.
    """

    state: SimState
    meas: Measurements
    obs: PolicyObservation
    reward: torch.Tensor
    done: torch.Tensor
    metrics: dict[str, torch.Tensor]


@dataclass(frozen=True)
class SimParams:
    """Device tensors derived once from a :class:`Scenario`."""

    scenario: Scenario
    offsets_all: torch.Tensor  # [N, 3], row 0 zeros
    ref_table: torch.Tensor  # [K, T + 1, 9]
    attacker_base: torch.Tensor  # [A, 3]
    attacker_jitter: torch.Tensor  # [A, 3]
    attacker_range: torch.Tensor  # [A]
    attacker_targets: torch.Tensor  # [A, F] bool
    attacker_target_prob: torch.Tensor  # [A] probability a listed target is jammable
    pair_upper: torch.Tensor  # [N, N] bool, i < j
    device: torch.device
    threats: ThreatParams | None = field(default=None, compare=False)
    # The rigid-body model's parameters (``dynamics.model = "quadrotor"``), else None.
    quad: quadrotor.QuadrotorParams | None = field(default=None, compare=False)
    # Cached constant masks (built in __post_init__ when not given), so that no step
    # rebuilds them: not_self [N, N] bool (i != j); follower_self [F, N] bool (j == i + 1).
    not_self: torch.Tensor | None = field(default=None, compare=False)
    follower_self: torch.Tensor | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        N = self.offsets_all.shape[0]
        dev = self.offsets_all.device
        if self.not_self is None:
            object.__setattr__(self, "not_self",
                               ~torch.eye(N, dtype=torch.bool, device=dev))
        if self.follower_self is None:
            object.__setattr__(self, "follower_self", follower_self_mask(N - 1, dev))
        if self.threats is None:
            object.__setattr__(self, "threats", ThreatParams.from_scenario(self.scenario, dev))
        if self.quad is None and self.scenario.dynamics.model == "quadrotor":
            object.__setattr__(self, "quad", quadrotor_params(self.scenario))

    @staticmethod
    def from_scenario(scen: Scenario, device: str | torch.device = "cpu") -> SimParams:
        dev = torch.device(device)
        F = scen.n_followers
        N = F + 1
        offsets_all = torch.zeros(N, 3)
        offsets_all[1:] = torch.tensor(scen.offsets)
        A = len(scen.attackers)
        targets = torch.zeros(A, F, dtype=torch.bool)
        for a, att in enumerate(scen.attackers):
            if att.targets is None:
                targets[a] = True
            else:
                targets[a, list(att.targets)] = True
        return SimParams(
            scenario=scen,
            offsets_all=offsets_all.to(dev),
            ref_table=reference_table(scen.trajectories, scen.dt, scen.episode_steps).to(dev),
            attacker_base=torch.tensor([a.position for a in scen.attackers],
                                       dtype=torch.float32).reshape(A, 3).to(dev),
            attacker_jitter=torch.tensor([a.jitter for a in scen.attackers],
                                         dtype=torch.float32).reshape(A, 3).to(dev),
            attacker_range=torch.tensor([a.range for a in scen.attackers],
                                        dtype=torch.float32).reshape(A).to(dev),
            attacker_targets=targets.to(dev),
            attacker_target_prob=torch.tensor([a.target_probability for a in scen.attackers],
                                              dtype=torch.float32).reshape(A).to(dev),
            pair_upper=torch.triu(torch.ones(N, N, dtype=torch.bool), diagonal=1).to(dev),
            device=dev,
        )


def quadrotor_params(scen: Scenario) -> quadrotor.QuadrotorParams:
    """The rigid-body parameters of ``dynamics.preset`` with the scenario's acceleration
    limit, lowered to what the airframe reaches in every direction
    (:func:`~resform.simulation.quadrotor.feasible_accel`); the preset's velocity gain is
    kept (``docs/dynamics.md``)."""
    qp = quadrotor.preset(scen.dynamics.preset)
    return quadrotor.for_point_mass(qp, min(scen.dynamics.accel_max,
                                            quadrotor.feasible_accel(qp)))


def velocity_time_constant(scen: Scenario) -> float:
    """The time constant (s) of the followers' velocity loop: ``dynamics.tau`` for the
    point mass, ``1 / k_vel`` of the rigid body's outer loop (its attitude lag comes on
    top). Controllers that turn a desired acceleration into a velocity command use it."""
    if scen.dynamics.model == "quadrotor":
        return 1.0 / quadrotor_params(scen).k_vel
    return scen.dynamics.tau


# body [B, N, 12]: quat (w, x, y, z) | omega (3, body) | thrust | torque (3) | yaw_ref
BODY_DIM = 12


def _unpack_body(state: SimState) -> quadrotor.QuadState:
    b = state.body
    return quadrotor.QuadState(state.pos, state.vel, b[..., 0:4], b[..., 4:7], b[..., 7],
                               b[..., 8:11], b[..., 11])


def _pack_body(q: quadrotor.QuadState) -> torch.Tensor:
    return torch.cat([q.quat, q.omega, q.thrust[..., None], q.torque, q.yaw_ref[..., None]],
                     dim=-1)


def _sample_ball(n: int, radius: float, gen: torch.Generator) -> torch.Tensor:
    """``n`` points uniform in the ball of ``radius`` (direction x radius U^(1/3))."""
    d = torch.randn(n, 3, generator=gen)
    d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-12)
    r = radius * torch.rand(n, 1, generator=gen) ** (1.0 / 3.0)
    return d * r


def _sample_region(region: SpawnRegion, n: int, gen: torch.Generator) -> torch.Tensor:
    if region.kind == "box":
        lo, hi = torch.tensor(region.low), torch.tensor(region.high)
        return lo + (hi - lo) * torch.rand(n, 3, generator=gen)
    return torch.tensor(region.center) + _sample_ball(n, region.radius, gen)


def leader_reference(params: SimParams, state: SimState) -> tuple[torch.Tensor, ...]:
    """The leader's desired position, velocity and acceleration now, each ``[B, 3]``."""
    T = params.ref_table.shape[1] - 1
    ref = params.ref_table[state.traj, state.step.clamp(max=T)]  # [B, 9]
    return state.origin + ref[:, 0:3], ref[:, 3:6], ref[:, 6:9]


def reset(params: SimParams, batch: int, gen: torch.Generator,
          traj: torch.Tensor | None = None) -> StepOutput:
    """Spawn ``batch`` environments.

    Randomness comes only from ``gen`` (CPU generator), so equal seeds give equal episodes.
    ``traj`` optionally fixes each environment's trajectory index ``[B]``; by default one is
    drawn uniformly from the scenario's list per environment.
    """
    scen = params.scenario
    F, N, A = scen.n_followers, scen.n_agents, len(scen.attackers)
    leader = _sample_region(scen.leader_spawn, batch, gen)  # [B, 3]
    if scen.follower_spawn.kind == "box":
        foll = _sample_region(scen.follower_spawn, batch * F, gen).reshape(batch, F, 3)
    else:  # ball around each follower's slot at the leader's start
        foll = (leader.unsqueeze(1) + params.offsets_all[1:].cpu()
                + _sample_region(scen.follower_spawn, batch * F, gen).reshape(batch, F, 3))
    pos = torch.cat([leader.unsqueeze(1), foll], dim=1)
    if traj is None:
        traj = torch.randint(len(scen.trajectories), (batch,), generator=gen)
    jitter = (2.0 * torch.rand(batch, A, 3, generator=gen) - 1.0)
    dev = params.device
    draw = torch.rand(batch, A, F, generator=gen).to(dev)
    prob = params.attacker_target_prob.reshape(A, 1)
    targets = params.attacker_targets & (draw < prob)
    noisy = bool(scen.sensing.position_noise or scen.sensing.velocity_noise)
    ts = threats.initial_state(params.threats, batch, F, gen, dev, need_key=noisy)
    vel = torch.zeros(batch, N, 3, device=dev)
    state = SimState(
        pos=pos.to(dev),
        vel=vel,
        yaw=torch.zeros(batch, N, device=dev),
        step=torch.zeros(batch, dtype=torch.long, device=dev),
        traj=traj.to(dev),
        origin=leader.to(dev),
        attacker_pos=(params.attacker_base + jitter.to(dev) * params.attacker_jitter),
        leader_acc=torch.zeros(batch, 3, device=dev),
        attacker_targets=targets,
        key=ts.key, attacker_on=ts.attacker_on, link_bad=ts.link_bad,
        past=torch.zeros(batch, 0, N, 6, device=dev),
        past_leader_acc=torch.zeros(batch, 0, 3, device=dev),
        cmd_queue=torch.zeros(batch, scen.actuation.delay, F, ACTION_DIM, device=dev),
        last_cmd=torch.zeros(batch, F if scen.actuation.rate_limit else 0, 3, device=dev),
        body=torch.zeros(batch, N, 0, device=dev),
    )
    if params.quad is not None:  # level, at rest, motors at hover thrust
        state = state._replace(body=_pack_body(quadrotor.hover_state(params.quad, state.pos,
                                                                     state.yaw)))
    _, _, acc_ref = leader_reference(params, state)
    state = state._replace(leader_acc=acc_ref)
    D = scen.sensing.delay
    if D:  # the history starts as D + 1 copies of the spawn
        kin = torch.cat([state.pos, state.vel], dim=-1)
        state = state._replace(past=kin[:, None].expand(batch, D + 1, N, 6).clone(),
                               past_leader_acc=acc_ref[:, None].expand(batch, D + 1, 3).clone())
    meas, obs, reward, metrics = _observe(params, state, torch.zeros(batch, F, 3, device=dev))
    return StepOutput(state, meas, obs, torch.zeros_like(reward),
                      torch.zeros(batch, dtype=torch.bool, device=dev), metrics)


def reset_where(params: SimParams, out: StepOutput, done: torch.Tensor,
                gen: torch.Generator) -> StepOutput:
    """Re-spawn the environments where ``done`` ``[B]`` is True and keep the others: a
    per-environment reset, for a trainer whose environments' episodes are out of step.

    The fresh environments are drawn by ``reset(params, k, gen)`` (k = how many are done), so
    with every environment done this is exactly ``reset(params, B, gen)``. The output's
    state, measurements and observation are the merged ones; ``reward`` and ``metrics`` of
    a re-spawned environment are those of its fresh start, and ``done`` is False there.
    """
    B = done.shape[0]
    k = int(done.sum())
    if k == B:
        return reset(params, B, gen)
    if k == 0:
        return out
    fresh = reset(params, k, gen)
    idx = done.nonzero().squeeze(-1)

    def merge(old: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
        return old.index_copy(0, idx, new)

    def merge_tuple(old: NamedTuple, new: NamedTuple, skip: tuple[str, ...] = ()) -> NamedTuple:
        return type(old)(**{f: getattr(old, f) if f in skip else merge(getattr(old, f),
                                                                          getattr(new, f))
                            for f in old._fields})

    return StepOutput(
        merge_tuple(out.state, fresh.state),
        merge_tuple(out.meas, fresh.meas, skip=("offsets",)),  # offsets: [F, 3], not batched
        merge_tuple(out.obs, fresh.obs),
        merge(out.reward, fresh.reward), merge(out.done, fresh.done),
        {name: merge(v, fresh.metrics[name]) for name, v in out.metrics.items()})


def _clip_norm(a: torch.Tensor, max_norm: float) -> torch.Tensor:
    n = torch.linalg.vector_norm(a, dim=-1, keepdim=True)
    return a * torch.clamp(max_norm / n.clamp_min(1e-9), max=1.0)


def follower_command(params: SimParams, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised action ``[B, F, 4]`` in [-1, 1] -> velocity command (m/s) ``[B, F, 3]`` and
    yaw rate (rad/s) ``[B, F]``. Values outside [-1, 1] are clipped (ML-Agents style)."""
    dyn = params.scenario.dynamics
    a = action.clamp(-1.0, 1.0)
    return a[..., :3] * dyn.v_max, a[..., 3] * dyn.yaw_rate_max


def _observe(params: SimParams, state: SimState, follower_acc: torch.Tensor,
             select: str = "sort"):
    """Measurements, observation, reward and metrics of ``state`` (after a transition)."""
    scen = params.scenario
    tp = params.threats
    pos = state.pos
    dist = pairwise_distance(pos)
    ts = threats.ThreatState(state.key, state.attacker_on, state.link_bad)
    link = threats.link_state(tp, ts, pos[:, 1:], state.attacker_pos, params.attacker_range,
                              state.attacker_targets, state.step, scen.dt)
    pos_m, vel_m, acc_m, dist_m = _sensed(params, state, dist)
    meas = measure(pos_m, vel_m, acc_m, link.link_up, params.offsets_all, scen.comm_range,
                   scen.n_max, dist=dist_m, self_mask=params.follower_self, select=select)
    meas = meas._replace(messages_ok=~link.messages_cut)
    if tp.spoof:
        meas = _spoof(params, state, meas, link, pos_m[:, 0])
    obs = policy_observation(meas)

    # Formation error of eq. formationobj: e_i = p_i - p_1 - p*_1i (true state, not sensed).
    err_vec = pos[:, 1:] - pos[:, :1] - params.offsets_all[1:]
    err = torch.linalg.vector_norm(err_vec, dim=-1)  # [B, F]
    close = dist < scen.collision_distance
    pair_hits = close & params.pair_upper  # each unordered pair once
    collisions = pair_hits.sum(dim=(1, 2))  # [B]
    agent_hit = (close & params.not_self).any(dim=-1)
    c_i = agent_hit[:, 1:].to(pos.dtype)
    # Eq. "reward": power cost on the thrust beyond hover (p'' = f/m - g), normalised.
    u_norm = torch.linalg.vector_norm(follower_acc, dim=-1) / scen.dynamics.accel_max
    reward = -(err * err + scen.reward_lambda1 * u_norm + scen.reward_lambda2 * c_i) / float(
        scen.episode_steps)
    p_ref, _, _ = leader_reference(params, state)
    metrics = {
        "formation_error": err,
        "collisions": collisions,
        "attacked": ~link.link_up,
        "spoofed": link.spoofed,
        "messages_cut": link.messages_cut,
        "leader_error": torch.linalg.vector_norm(pos[:, 0] - p_ref, dim=-1),
    }
    return meas, obs, reward, metrics


def _sensed(params: SimParams, state: SimState, dist: torch.Tensor):
    """The positions, velocities, leader acceleration and distances the followers measure:
    the state of ``sensing.delay`` steps ago, plus Gaussian noise (``[sensing]``). With
    neither, the true ones (and the distances already computed)."""
    sens = params.scenario.sensing
    pos, vel, acc = state.pos, state.vel, state.leader_acc
    if sens.delay:
        old = state.past[:, sens.delay]
        pos, vel, acc = old[..., 0:3], old[..., 3:6], state.past_leader_acc[:, sens.delay]
    if sens.position_noise:
        pos = noisy(pos, rng.normal(state.key, state.step, pos.shape[1:], "position_noise"),
                    sens.position_noise)
    if sens.velocity_noise:
        vel = noisy(vel, rng.normal(state.key, state.step, vel.shape[1:], "velocity_noise"),
                    sens.velocity_noise)
    exact = not (sens.delay or sens.position_noise)
    return pos, vel, acc, dist if exact else None


def _spoof(params: SimParams, state: SimState, meas: Measurements,
           link: threats.LinkState, leader_pos_m: torch.Tensor) -> Measurements:
    """The leader data a spoofed follower receives instead of the true (sensed) one: biased,
    or replayed from the leader's reference of ``replay_delay`` earlier; flag still up."""
    rel = meas.leader_rel - link.fake_position_bias
    lvel = meas.leader_vel + link.fake_velocity_bias
    lacc = meas.leader_acc
    if params.threats.replay:
        T = params.ref_table.shape[1] - 1
        rep = link.replay_step >= 0  # [B, F]
        ref = params.ref_table[state.traj[:, None], link.replay_step.clamp(0, T)]  # [B, F, 9]
        p_i = meas.leader_rel + leader_pos_m[:, None]  # p_i as sensed (link up where spoofed)
        r3 = rep[..., None]
        rel = torch.where(r3, p_i - state.origin[:, None] - ref[..., 0:3]
                          - link.fake_position_bias, rel)
        lvel = torch.where(r3, ref[..., 3:6] + link.fake_velocity_bias, lvel)
        lacc = torch.where(r3, ref[..., 6:9], lacc)
    return meas._replace(leader_rel=rel, leader_vel=lvel, leader_acc=lacc)


def link_truth(params: SimParams, state: SimState,
               meas: Measurements | None = None) -> PolicyObservation:
    """What every follower would observe with the leader link up and the neighbour buffer
    always filled: ``self_obs`` holds the true slot error and leader velocity, ``nbr_obs`` /
    ``nbr_mask`` every sensed neighbour, whatever the attack and the dual mode.

    Privileged training data (ours): the targets of the link estimator's auxiliary loss
    (``PPOConfig.aux_coef``); never an input of a policy. Shapes as the observation:
    ``[B, F, 10]``, ``[B, F, N_max, 6]``, ``[B, F, N_max]``.

    ``meas``: the measurements of ``state`` when at hand (a step's output): the neighbours
    do not depend on the link, so only the link fields are restored instead of measuring
    again (same values).
    """
    scen = params.scenario
    B, F = state.pos.shape[0], scen.n_followers
    up = torch.ones(B, F, dtype=torch.bool, device=state.pos.device)
    if meas is not None:
        return policy_observation(meas._replace(
            link_up=up, leader_rel=state.pos[:, 1:] - state.pos[:, :1],
            leader_vel=state.vel[:, :1].expand(B, F, 3)), dual_mode=False)
    meas = measure(state.pos, state.vel, state.leader_acc, up, params.offsets_all,
                   scen.comm_range, scen.n_max, self_mask=params.follower_self)
    return policy_observation(meas, dual_mode=False)


def step(params: SimParams, state: SimState, action: torch.Tensor) -> StepOutput:
    """Advance every environment by ``dt`` (the eager reference; see :func:`make_step_fn`).

    Args:
        action: ``[B, F, 4]`` normalised follower actions (see :func:`follower_command`).

    Returns:
        :class:`StepOutput` whose ``metrics`` holds, for the new state:
        ``formation_error`` ``[B, F]`` (m), ``collisions`` ``[B]`` (pairs closer than the
        collision distance), ``attacked`` ``[B, F]`` bool, ``leader_error`` ``[B]`` (m).
    """
    return _step_impl(params, state, action, "sort")


def _step_impl(params: SimParams, state: SimState, action: torch.Tensor,
               select: str) -> StepOutput:
    scen = params.scenario
    dyn = scen.dynamics
    dt = scen.dt
    p_ref, v_ref, a_ref = leader_reference(params, state)
    lp, lv = state.pos[:, 0], state.vel[:, 0]
    qp = params.quad
    accel_max = dyn.accel_max if qp is None else qp.accel_max
    leader_acc = _clip_norm(a_ref - scen.leader_kv * (lv - v_ref) - scen.leader_kp * (lp - p_ref),
                            accel_max)
    applied, cmd_queue = action, state.cmd_queue
    if scen.actuation.delay:  # the oldest queued action acts now; this one waits
        applied = cmd_queue[:, -1]
        cmd_queue = torch.cat([action[:, None], cmd_queue[:, :-1]], dim=1)
    v_cmd, yaw_rate = follower_command(params, applied)
    last_cmd = state.last_cmd
    if scen.actuation.rate_limit:  # per axis, at most rate_limit x dt per step
        dv = scen.actuation.rate_limit * dt
        v_cmd = last_cmd + (v_cmd - last_cmd).clamp(-dv, dv)
        last_cmd = v_cmd
    body = state.body
    if qp is None:  # point mass: the velocity loop's acceleration acts at once
        foll_acc = _clip_norm((v_cmd - state.vel[:, 1:]) / dyn.tau, dyn.accel_max)
        acc = torch.cat([leader_acc.unsqueeze(1), foll_acc], dim=1)
        vel = state.vel + acc * dt
        pos = state.pos + vel * dt
        yaw_f = torch.remainder(state.yaw[:, 1:] + yaw_rate * dt + torch.pi,
                                2 * torch.pi) - torch.pi
        yaw = torch.cat([state.yaw[:, :1], yaw_f], dim=1)
    else:  # rigid body: the same desired accelerations go through attitude and motors
        foll_acc = quadrotor.velocity_loop(qp, v_cmd, state.vel[:, 1:])
        acc_des = torch.cat([leader_acc.unsqueeze(1), foll_acc], dim=1)
        rates = torch.cat([torch.zeros_like(yaw_rate[:, :1]), yaw_rate], dim=1)
        q1 = quadrotor.step(qp, _unpack_body(state), acc_des, rates, dt)
        pos, vel, yaw, body = q1.pos, q1.vel, quadrotor.yaw_of(q1.quat), _pack_body(q1)
        leader_acc = (vel[:, 0] - state.vel[:, 0]) / dt  # what the leader really did
    tp = params.threats
    step_new = state.step + 1
    ts = threats.advance(tp, threats.ThreatState(state.key, state.attacker_on, state.link_bad),
                         step_new)
    past, past_acc = state.past, state.past_leader_acc
    if scen.sensing.delay:  # newest first; the oldest falls out
        past = torch.cat([torch.cat([pos, vel], dim=-1)[:, None], past[:, :-1]], dim=1)
        past_acc = torch.cat([leader_acc[:, None], past_acc[:, :-1]], dim=1)
    new = SimState(pos, vel, yaw, step_new, state.traj, state.origin,
                   threats.move_attackers(tp, state.attacker_pos, state.step), leader_acc,
                   state.attacker_targets, ts.key, ts.attacker_on, ts.link_bad, past, past_acc,
                   cmd_queue, last_cmd, body)
    meas, obs, reward, metrics = _observe(params, new, foll_acc, select)
    done = new.step >= scen.episode_steps
    return StepOutput(new, meas, obs, reward, done, metrics)


class Simulator:
    """Convenience wrapper: holds :class:`SimParams` and a seeded generator.

    ``sim.reset(B)`` / ``sim.step(state, action)`` call the plain functions above. With
    ``compiled`` (``True``, ``"compiled"`` or ``"auto"``) ``sim.step`` goes through
    :func:`make_step_fn` instead (``torch.compile``; same outputs); the default keeps the
    eager reference :func:`step`.
    """

    def __init__(self, scenario: Scenario, device: str | torch.device = "cpu",
                 seed: int | None = None, compiled: bool | str = False) -> None:
        self.params = SimParams.from_scenario(scenario, device)
        self.scenario = scenario
        self.gen = torch.Generator().manual_seed(scenario.seed if seed is None else seed)
        self._step = make_step_fn(self.params, compiled) if compiled else step

    def reset(self, batch: int, traj: torch.Tensor | None = None) -> StepOutput:
        return reset(self.params, batch, self.gen, traj)

    def step(self, state: SimState, action: torch.Tensor) -> StepOutput:
        return self._step(self.params, state, action)


STEP_MODES = ("eager", "compiled", "auto")


def make_step_fn(params: SimParams, compiled: bool | str = False, *,
                 select: str | None = None, dynamic: bool | None = False,
                 options: dict | None = None
                 ) -> Callable[[SimParams, SimState, torch.Tensor], StepOutput]:
    """An opt-in fast :func:`step`: same signature ``fn(params, state, action)``, same outputs.

    Args:
        params: the parameters the function is specialised to (calling it with other
            params raises ``ValueError``).
        compiled: ``False`` / ``"eager"``: the step run eagerly under ``torch.no_grad``;
            ``True`` / ``"compiled"``: ``torch.compile`` (inductor) of the whole step as one
            graph, compiled at the first call with each new batch size (10-30 s on a
            2-core CPU, a few seconds from inductor's on-disk cache; at most 8 batch sizes
            per function); a failure raises. ``"auto"``: compiled, falling back to eager
            with a warning when compilation fails.
        select: neighbour selection (:func:`~resform.simulation.observation.select_nearest`);
            default ``"network"`` when compiled (it fuses), ``"sort"`` (as :func:`step`) in eager.
        dynamic, options: passed to ``torch.compile``. ``dynamic=False`` (default):
            specialised to each batch size, measured ~30% faster than a shape-generic graph;
            default options on a CPU: ``{"cpp.simdlen": 1}`` (scalar loops, measured ~2x
            faster than inductor's 16-lane vectors over these trailing dims of 3, 6, 7).

    Outputs match :func:`step` to float32 rounding (compiled kernels may round a distance
    differently in the last bit, so a neighbour at exactly ``comm_range``, or two at equal
    distances, could come out differently). Outputs are ordinary tensors (no_grad, not
    inference tensors). The returned function carries ``.mode`` (``"eager"`` or
    ``"compiled"``; ``"auto"`` until the first call decides).
    """
    mode = {False: "eager", True: "compiled"}.get(compiled, compiled)  # type: ignore[call-overload]
    if mode not in STEP_MODES:
        raise ValueError(f"make_step_fn: compiled must be a bool or one of {STEP_MODES}, "
                         f"got {compiled!r}")
    sel = select or ("sort" if mode == "eager" else "network")

    def pure(state: SimState, action: torch.Tensor) -> StepOutput:
        return _step_impl(params, state, action, sel)

    impl: Callable[[SimState, torch.Tensor], StepOutput] = pure
    if mode != "eager":
        # A private code object per instance: dynamo caches compiled graphs per code
        # object, so instances (one per scenario, say) do not share a recompile budget.
        own = types.FunctionType(pure.__code__.replace(), pure.__globals__, "sim_step",
                                 pure.__defaults__, pure.__closure__)
        if options is None and params.device.type == "cpu":
            # Scalar C++ loops: the trailing dims here are 3, 6, 7, and inductor's masked
            # 16-lane vectors over them are slower than plain code (measured ~2x).
            options = {"cpp.simdlen": 1}
        impl = torch.compile(own, dynamic=dynamic, fullgraph=True, options=options)
        # array_api_compat's type checks are lru_cache-wrapped pure functions of the type;
        # dynamo traces through them (correct here) and says so once: not for the user.
        warnings.filterwarnings("ignore", message="Dynamo detected a call to a "
                                "`functools.lru_cache`", category=UserWarning)
    fallback = mode == "auto"

    def fast_step(p: SimParams, state: SimState, action: torch.Tensor) -> StepOutput:
        nonlocal impl, fallback
        if p is not params:
            raise ValueError("make_step_fn: this step function was built for other SimParams")
        with torch.no_grad():
            if not fallback:
                return impl(state, action)
            try:
                out = impl(state, action)
            except Exception as exc:  # noqa: BLE001 - any compiler failure
                out = pure(state, action)  # bad inputs raise here, and compiled stays on
                warnings.warn(f"make_step_fn: torch.compile failed ({exc!r}); using eager",
                              RuntimeWarning, stacklevel=2)
                impl, fallback = pure, False
                fast_step.mode = "eager"  # type: ignore[attr-defined]
                return out
            fast_step.mode = "compiled"  # type: ignore[attr-defined]
            return out

    fast_step.mode = mode  # type: ignore[attr-defined]
    return fast_step
