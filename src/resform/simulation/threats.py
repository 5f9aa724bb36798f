"""Attack models and link loss: what each follower's leader link carries at one step.

The paper's attacker is a static ground jammer (eq. "dos"): a follower it targets, within
its range, loses the leader link. Here an attacker may also move, act in a time window,
flicker (a fixed duty cycle or random bursts), spoof instead of jam, and cut the
followers' own messages; the leader link may also drop packets at random. Every
scenario field is in ``docs/scenarios.md`` ("Attack models").

Per step, for the state after the transition:

1. each attacker's position (moving ones follow their path) and whether it is on
   (window x duty cycle x burst state) -> ``active`` ``[B, A]``;
2. who is within range of an active attacker that targets them -> ``[B, F, A]``;
3. ``jammed``: in range of a DoS attacker; ``lost``: a packet dropped by the link-loss
   model; ``link_up = ~jammed & ~lost`` (the flag the follower sees);
4. ``spoofed``: link up and in range of a spoofing attacker: the link carries the
   leader's state plus the attackers' biases (summed), or, for a replay, the leader's
   reference state of ``replay_delay`` seconds earlier (the leader tracks its reference to
   within ``leader_error``); the flag stays up, the follower cannot tell;
5. ``messages_cut``: in range of an attacker with ``jam_messages`` (for controllers that
   use follower-to-follower messages; neighbour sensing is never jammed).

Nothing here runs unless the scenario asks for it: :class:`ThreatParams` records which
mechanisms are present, and the simulator skips the others at trace time, so a scenario
with only the paper's jammer runs the paper's computation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from resform.simulation import rng
from resform.simulation.scenario import Scenario
from resform.simulation.trajectories import reference_table


@dataclass(frozen=True)
class ThreatParams:
    """Device tensors of every attacker ``[A, ...]`` and of the link-loss model, with the
    flags of the mechanisms present (each ``False`` mechanism is skipped)."""

    moving: bool
    windowed: bool
    duty: bool
    bursts: bool
    spoof: bool
    replay: bool
    jam_messages: bool
    loss: str | None  # None, "bernoulli" or "gilbert-elliott"
    is_dos: torch.Tensor  # [A] bool
    is_spoof: torch.Tensor  # [A] bool
    cuts_messages: torch.Tensor  # [A] bool
    path_delta: torch.Tensor  # [T + 1, A, 3]: the move from step t to t + 1
    start_step: torch.Tensor  # [A] long, first active step
    stop_step: torch.Tensor  # [A] long, first inactive step
    duty_period: torch.Tensor  # [A] s
    duty_on: torch.Tensor  # [A] fraction of the period
    duty_phase: torch.Tensor  # [A] s
    p_switch_off: torch.Tensor  # [A] per step, on -> off (bursts)
    p_switch_on: torch.Tensor  # [A] per step, off -> on
    stationary_on: torch.Tensor  # [A] probability of starting on
    bias: torch.Tensor  # [A, 3] m
    bias_rate: torch.Tensor  # [A, 3] m/s from the start time
    velocity_bias: torch.Tensor  # [A, 3] m/s
    start_time: torch.Tensor  # [A] s
    replay_steps: torch.Tensor  # [A] long
    loss_good: float
    loss_bad: float
    p_enter_bad: float
    p_leave_bad: float

    @property
    def random(self) -> bool:
        """Whether a step draws random numbers (the environments then need keys)."""
        return self.bursts or self.loss is not None

    @staticmethod
    def from_scenario(scen: Scenario, device: torch.device) -> ThreatParams:
        atts, T, dt = scen.attackers, scen.episode_steps, scen.dt
        A = len(atts)

        def vec(get, dtype=torch.float32) -> torch.Tensor:
            return torch.tensor([get(a) for a in atts], dtype=dtype).to(device)

        def vec3(get) -> torch.Tensor:
            return vec(get).reshape(A, 3)

        delta = torch.zeros(T + 1, A, 3)
        for k, a in enumerate(atts):
            if a.trajectory is not None:
                path = reference_table((a.trajectory,), dt, T)[0, :, 0:3]  # [T + 1, 3]
                delta[:-1, k] = path[1:] - path[:-1]
        never = T + 1
        bursts = [a.bursts for a in atts]
        p_off = [dt / b.mean_on if b else 0.0 for b in bursts]
        p_on = [dt / b.mean_off if b else 1.0 for b in bursts]
        loss = scen.link_loss
        return ThreatParams(
            moving=any(a.trajectory is not None for a in atts),
            windowed=any(a.start > 0 or a.stop is not None for a in atts),
            duty=any(a.duty is not None for a in atts),
            bursts=any(b is not None for b in bursts),
            spoof=any(a.kind == "spoof" for a in atts),
            replay=any(a.replay_delay > 0 for a in atts),
            jam_messages=any(a.jam_messages for a in atts),
            loss=None if loss is None else loss.model,
            is_dos=vec(lambda a: a.kind == "dos", torch.bool),
            is_spoof=vec(lambda a: a.kind == "spoof", torch.bool),
            cuts_messages=vec(lambda a: a.jam_messages, torch.bool),
            path_delta=delta.to(device),
            start_step=vec(lambda a: round(a.start / dt), torch.long),
            stop_step=vec(lambda a: never if a.stop is None else round(a.stop / dt), torch.long),
            duty_period=vec(lambda a: a.duty.period if a.duty else 1.0),
            duty_on=vec(lambda a: a.duty.on if a.duty else 1.0),
            duty_phase=vec(lambda a: a.duty.phase if a.duty else 0.0),
            p_switch_off=torch.tensor(p_off, dtype=torch.float32).clamp(max=1.0).to(device),
            p_switch_on=torch.tensor(p_on, dtype=torch.float32).clamp(max=1.0).to(device),
            stationary_on=torch.tensor([1.0 if b is None else b.mean_on / (b.mean_on + b.mean_off)
                                        for b in bursts], dtype=torch.float32).to(device),
            bias=vec3(lambda a: a.bias),
            bias_rate=vec3(lambda a: a.bias_rate),
            velocity_bias=vec3(lambda a: a.velocity_bias),
            start_time=vec(lambda a: a.start),
            replay_steps=vec(lambda a: round(a.replay_delay / dt), torch.long),
            loss_good=loss.loss_good if loss else 0.0,
            loss_bad=loss.loss_bad if loss else 0.0,
            p_enter_bad=loss.p_enter_bad if loss else 0.0,
            p_leave_bad=loss.p_leave_bad if loss else 1.0,
        )


class ThreatState(NamedTuple):
    """The per-environment state of the random mechanisms (part of ``SimState``).

    Shapes: key ``[B]`` int64 (the environment's random stream, :mod:`rng`; zeros when
    nothing is random); attacker_on ``[B, A]`` bool (burst state; ``[B, 0]`` without
    bursts); link_bad ``[B, F]`` bool (Gilbert-Elliott state; ``[B, 0]`` otherwise)."""

    key: torch.Tensor
    attacker_on: torch.Tensor
    link_bad: torch.Tensor


def initial_state(tp: ThreatParams, batch: int, n_followers: int, gen: torch.Generator,
                  device: torch.device, need_key: bool = False) -> ThreatState:
    """Keys and the chains' first states, drawn from ``gen`` only when something is random
    here or ``need_key`` (sensing noise) asks for keys, so that a scenario without random
    mechanisms draws exactly what it drew before they existed."""
    A = tp.is_dos.shape[0]
    if not (tp.random or need_key):
        z = torch.zeros(batch, 0, dtype=torch.bool, device=device)
        return ThreatState(torch.zeros(batch, dtype=torch.long, device=device), z, z)
    key = rng.new_keys(batch, gen).to(device)
    on = torch.zeros(batch, 0, dtype=torch.bool, device=device)
    if not tp.random:
        return ThreatState(key, on, on)
    if tp.bursts:  # start in the chain's stationary distribution
        on = torch.rand(batch, A, generator=gen).to(device) < tp.stationary_on
    bad = torch.zeros(batch, 0, dtype=torch.bool, device=device)
    if tp.loss == "gilbert-elliott":
        pi_bad = tp.p_enter_bad / (tp.p_enter_bad + tp.p_leave_bad)
        bad = torch.rand(batch, n_followers, generator=gen).to(device) < pi_bad
    return ThreatState(key, on, bad)


class LinkState(NamedTuple):
    """The leader link of every follower at one step. Shapes ``[B, F]`` bool, except
    ``fake_*`` ``[B, F, 3]``: the spoofed leader data (position bias to subtract from
    ``p_i - p_1``, and the delivered velocity and acceleration offsets), zero elsewhere;
    ``replay_step`` ``[B, F]`` long: the step whose reference a replay delivers (-1: none).
    The three ``fake_*``/``replay_step`` fields are ``None`` when no attacker spoofs.
    """

    link_up: torch.Tensor
    jammed: torch.Tensor
    lost: torch.Tensor
    spoofed: torch.Tensor
    messages_cut: torch.Tensor
    fake_position_bias: torch.Tensor | None
    fake_velocity_bias: torch.Tensor | None
    replay_step: torch.Tensor | None


def move_attackers(tp: ThreatParams, attacker_pos: torch.Tensor,
                   step: torch.Tensor) -> torch.Tensor:
    """Attacker positions after the transition from ``step`` ``[B]``: ``[B, A, 3]``."""
    if not tp.moving:
        return attacker_pos
    T = tp.path_delta.shape[0] - 1
    return attacker_pos + tp.path_delta[step.clamp(max=T)]


def advance(tp: ThreatParams, ts: ThreatState, step: torch.Tensor) -> ThreatState:
    """The random chains after the transition to ``step`` ``[B]`` (the new step)."""
    if not tp.random:
        return ts
    on, bad = ts.attacker_on, ts.link_bad
    if tp.bursts:
        u = rng.uniform(ts.key, step, (on.shape[1],), "bursts")
        on = torch.where(on, u >= tp.p_switch_off, u < tp.p_switch_on)
    if tp.loss == "gilbert-elliott":
        u = rng.uniform(ts.key, step, (bad.shape[1],), "loss_state")
        bad = torch.where(bad, u >= tp.p_leave_bad, u < tp.p_enter_bad)
    return ThreatState(ts.key, on, bad)


def active(tp: ThreatParams, ts: ThreatState, step: torch.Tensor, dt: float) -> torch.Tensor | None:
    """``[B, A]`` bool: which attackers act at ``step`` ``[B]``; ``None``: all of them."""
    on = None

    def both(a: torch.Tensor | None, b: torch.Tensor) -> torch.Tensor:
        return b if a is None else a & b

    if tp.windowed:
        s = step[:, None]
        on = both(on, (s >= tp.start_step) & (s < tp.stop_step))
    if tp.duty:
        # + dt / 1000: a step that starts an on-phase exactly must not round to just
        # before it (float32 seconds); far below a step, so no other step moves
        t = step[:, None].to(torch.float32) * dt - tp.duty_phase + 1e-3 * dt
        on = both(on, torch.remainder(t, tp.duty_period) < tp.duty_on * tp.duty_period)
    if tp.bursts:
        on = both(on, ts.attacker_on)
    return on


def link_state(tp: ThreatParams, ts: ThreatState, follower_pos: torch.Tensor,
               attacker_pos: torch.Tensor, attacker_range: torch.Tensor,
               attacker_targets: torch.Tensor, step: torch.Tensor, dt: float) -> LinkState:
    """Every follower's leader link after the transition to ``step``.

    Shapes: follower_pos ``[B, F, 3]``; attacker_pos ``[B, A, 3]``; attacker_range ``[A]``;
    attacker_targets ``[B, A, F]`` bool; step ``[B]``.
    """
    B, F, _ = follower_pos.shape
    dev = follower_pos.device
    A = attacker_pos.shape[1]
    no = torch.zeros(B, F, dtype=torch.bool, device=dev)  # spoofed, lost, cut when absent
    hit = no[..., None][..., :0]  # [B, F, 0]
    if A:
        d = torch.linalg.vector_norm(follower_pos[:, :, None, :] - attacker_pos[:, None, :, :],
                                     dim=-1)
        hit = (d <= attacker_range) & attacker_targets.mT  # [B, F, A]
        on = active(tp, ts, step, dt)
        if on is not None:
            hit = hit & on[:, None, :]
    jammed = (hit & tp.is_dos).any(dim=-1) if tp.spoof else hit.any(dim=-1)  # A = 0: none
    lost = no
    if tp.loss is not None:
        u = rng.uniform(ts.key, step, (F,), "loss")
        p = tp.loss_good if tp.loss == "bernoulli" else torch.where(
            ts.link_bad, tp.loss_bad, tp.loss_good)
        lost = u < p
    link_up = ~jammed if tp.loss is None else ~jammed & ~lost
    spoofed, pos_bias, vel_bias, replay = no, None, None, None
    if tp.spoof:
        by = hit & tp.is_spoof & link_up[..., None]  # [B, F, A]
        spoofed = by.any(dim=-1)
        w = by.to(follower_pos.dtype)
        since = (step[:, None].to(torch.float32) * dt - tp.start_time).clamp_min(0.0)  # [B, A]
        bias_a = tp.bias + tp.bias_rate * since[..., None]  # [B, A, 3]
        pos_bias = torch.einsum("bfa,bac->bfc", w, bias_a)
        vel_bias = torch.einsum("bfa,ac->bfc", w, tp.velocity_bias)
        replay = torch.full((B, F), -1, dtype=torch.long, device=dev)
        if tp.replay:
            lag = (by.to(torch.long) * tp.replay_steps).amax(dim=-1)  # [B, F]
            replay = torch.where(lag > 0, (step[:, None] - lag).clamp_min(0), -1)
    cut = (hit & tp.cuts_messages).any(dim=-1) if tp.jam_messages else no
    return LinkState(link_up, jammed, lost, spoofed, cut, pos_bias, vel_bias, replay)
