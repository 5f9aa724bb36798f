"""The paper's classical formation controllers (section IV.B, "Baselines").

All three are acceleration-level laws (the paper's u_i is a thrust, eq. pos_dyn). Our
followers take velocity commands tracked by a first-order loop, p'' = (v_cmd - v) / tau,
so a desired acceleration ``a`` is realised exactly (until a limit is hit) by commanding
``v_cmd = v + tau * a``. Each controller sees only :class:`Measurements`: under attack
the leader link (relative position, velocity, acceleration) is zero, exactly as for the
learned policy, and the range-sensed neighbours are what remains.

Shared by all three, as the paper adds to every baseline (eq. controller3): a damping /
velocity-consensus term ``-k_v (v_i - v_1)`` and the leader's acceleration feed-forward
``p''_1``, both taken from the leader link (so both vanish when it is jammed).

* ``displacement``: eq. controller3, ``a = p''_1 - k_v (v_i - v_1) - k_p (p_1i - p*_1i)``.
* ``distance``: ``a = k_p sum_j (||p_j - p_i|| - d*_ij) (p_j - p_i)/||p_j - p_i||`` over the
  reference set (the leader over the link, plus sensed neighbours).
* ``angle``: for every pair (j, k) of the reference set,
  ``a += k_p (theta*_jik - theta_jik) (u_ij + u_ik)`` with unit vectors u. The paper prints
  ``(theta - theta*)``, which drives the angle away from its target (moving towards the
  bisector opens the angle); we use the stabilising sign. theta* comes from the formation
  table (theta*_123 = 1.107 rad for the paper's F2, as printed).

Gains: k_p = 6.0, k_v = 0.5 (the paper's).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import torch
from array_api_compat import array_namespace

from resform.control import laws
from resform.control.laws import KP, KV
from resform.simulation import memory
from resform.simulation.core import ACTION_DIM, velocity_time_constant
from resform.simulation.observation import Measurements, PolicyObservation
from resform.simulation.scenario import Scenario

Array = Any

#: m/s: behind a command rate limit R (``actuation.rate_limit``, m/s^2 per axis) the relay
#: laws' critically damped gains are made for a time constant of at least RATE_LIMIT_SLEW / R,
#: the time the limiter takes to slew that change of velocity; chosen on the rate-limit
#: validation set from {0, 0.25, 0.5, 1} (``scripts/rate_limit_gains.py``; docs/design.md,
#: "The rate limit")
RATE_LIMIT_SLEW = 0.5

#: on the rigid-body quadrotor the relay laws' gains are made for this fraction of its
#: outer velocity loop's time constant ``1 / k_vel``: critically damped for the loop itself
#: (k_p 1 /s^2, k_v 2 /s) they left a steady lag of 0.22-0.29 m; chosen on the extension's
#: quadrotor family from {1, 0.7, 0.5, 0.35}, then {0.35, 0.25, 0.18, 0.12}
#: (``scripts/quadrotor_gains.py``; docs/design.md, "Stiffer gains on the quadrotor")
QUADROTOR_GAIN_FACTOR = 0.35


def law_time_constant(scenario: Scenario, slew: float = RATE_LIMIT_SLEW,
                      quadrotor_factor: float = QUADROTOR_GAIN_FACTOR) -> float:
    """The time constant (s) the relay laws' critical gains are made for: the velocity
    loop's ``tau`` (on the quadrotor ``quadrotor_factor / k_vel``, stiffer than its loop),
    and at least ``slew / R`` under a declared command rate limit ``R``. Critically damped
    on the point mass's own ``tau`` (both poles at ``-1 / (2 tau)``), the law oscillates and
    diverges behind a limiter it cannot out-slew (2.1 m at 2 m/s^2 on the paper's Circle).
    The command keeps the loop's own ``tau``: ``v_i + tau a_i``."""
    tau = velocity_time_constant(scenario)
    if scenario.dynamics.model == "quadrotor":
        tau *= quadrotor_factor
    limit = scenario.actuation.rate_limit
    return tau if limit is None or slew <= 0 else max(tau, slew / limit)


class AccelerationController(ABC):
    """Base: turns a desired acceleration into the normalised action of the simulator."""

    name = "base"

    def __init__(self, scenario: Scenario, kp: float = KP, kv: float = KV) -> None:
        self.kp, self.kv = kp, kv
        self.tau = velocity_time_constant(scenario)  # to invert the velocity loop
        self.v_max = scenario.dynamics.v_max

    @abstractmethod
    def acceleration(self, meas: Measurements) -> torch.Tensor:
        """Desired acceleration ``[B, F, 3]`` (m/s^2)."""

    def __call__(self, meas: Measurements, obs: PolicyObservation | None = None) -> torch.Tensor:
        """Action ``[B, F, 4]``: normalised velocity command and zero yaw rate."""
        a = self.acceleration(meas)
        v_cmd = meas.ego_vel + self.tau * a
        act = torch.zeros(*a.shape[:-1], ACTION_DIM, dtype=a.dtype, device=a.device)
        act[..., :3] = (v_cmd / self.v_max).clamp(-1.0, 1.0)
        return act

    def leader_terms(self, meas: Measurements) -> torch.Tensor:
        """``p''_1 - k_v (v_i - v_1)`` with leader data from the (possibly jammed) link."""
        return meas.leader_acc - self.kv * (meas.ego_vel - meas.leader_vel)

    def displacement_law(self, meas: Measurements) -> torch.Tensor:
        """Eq. controller3 on the link's data as given (blanked when jammed)."""
        return laws.displacement_acceleration(meas, self.kp, self.kv)


def reference_set(meas: Measurements) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The agents a follower can use: the leader over the link (slot 0, if up) and its sensed
    neighbours (slots 1..M; the leader is dropped there when the link already gives it).

    Returns:
        rel ``[B, F, M+1, 3]`` measured p_j - p_i; desired ``[B, F, M+1, 3]`` p*_j - p*_i;
        mask ``[B, F, M+1]`` bool.
    """
    link = meas.link_up
    lead_rel = -meas.leader_rel  # p_1 - p_i (zero when jammed)
    lead_des = -meas.offsets.expand_as(lead_rel)  # p*_1 - p*_i = -p*_1i
    nbr_mask = meas.nbr_mask & ~((meas.nbr_index == 0) & link.unsqueeze(-1))
    rel = torch.cat([lead_rel.unsqueeze(2), meas.nbr_rel], dim=2)
    des = torch.cat([lead_des.unsqueeze(2), meas.nbr_offset], dim=2)
    mask = torch.cat([link.unsqueeze(-1), nbr_mask], dim=-1)
    return rel, des, mask


def _unit(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return v / n.clamp_min(1e-6), n.squeeze(-1)


class DisplacementController(AccelerationController):
    """Eq. controller3: leader-follower displacement control with relative positions."""

    name = "displacement"

    def acceleration(self, meas: Measurements) -> torch.Tensor:
        return self.displacement_law(meas)


class DistanceController(AccelerationController):
    """Distance-based control (Baillieul and Suri) over the reference set."""

    name = "distance"

    def acceleration(self, meas: Measurements) -> torch.Tensor:
        rel, des, mask = reference_set(meas)
        u, dist = _unit(rel)
        d_star = torch.linalg.vector_norm(des, dim=-1)
        w = (dist - d_star) * mask.to(rel.dtype)
        return self.leader_terms(meas) + self.kp * (w.unsqueeze(-1) * u).sum(dim=2)


class AngleController(AccelerationController):
    """Angle-based control over every pair of the reference set."""

    name = "angle"

    def acceleration(self, meas: Measurements) -> torch.Tensor:
        rel, des, mask = reference_set(meas)
        u, _ = _unit(rel)
        u_des, _ = _unit(des)
        cos = (u.unsqueeze(3) * u.unsqueeze(2)).sum(-1).clamp(-1.0, 1.0)  # [B, F, R, R]
        cos_des = (u_des.unsqueeze(3) * u_des.unsqueeze(2)).sum(-1).clamp(-1.0, 1.0)
        theta, theta_des = torch.arccos(cos * 0.999999), torch.arccos(cos_des * 0.999999)
        R = rel.shape[2]
        upper = torch.triu(torch.ones(R, R, dtype=torch.bool, device=rel.device), 1)
        pair = mask.unsqueeze(3) & mask.unsqueeze(2) & upper
        g = (theta_des - theta) * pair.to(rel.dtype)  # [B, F, R, R]
        # sum over pairs (j, k) of g_jk (u_j + u_k)
        term = (g.unsqueeze(-1) * (u.unsqueeze(3) + u.unsqueeze(2))).sum(dim=(2, 3))
        return self.leader_terms(meas) + self.kp * term


def neighbour_slot_error(meas: Measurements) -> tuple[Array, Array]:
    """The neighbours' view of each follower's slot error, ``e_nbr`` ``[B, F, 3]``: the
    mean over the sensed neighbours j of ``(p_i - p_j) - (p*_1i - p*_1j) = nbr_offset -
    nbr_rel`` (each j assumed in its slot; zero where none), and where it exists
    ``[B, F]`` bool. Array API (the spoofing check runs it on NumPy too)."""
    xp = array_namespace(meas.ego_vel)
    w = xp.astype(meas.nbr_mask, meas.ego_vel.dtype)[..., None]  # [B, F, M, 1]
    n = xp.sum(w, axis=-2)
    est = xp.sum(w * (meas.nbr_offset - meas.nbr_rel), axis=-2) / xp.clip(n, min=1.0)
    return est, xp.any(meas.nbr_mask, axis=-1)


class NeighbourDisplacementController(AccelerationController):
    """The displacement law with a learning-free estimate of the blanked leader data.

    Linked: exactly :class:`DisplacementController`. Jammed: each sensed neighbour j gives
    an estimate of the follower's slot error by assuming j holds its own slot,
    ``e_ij = (p_i - p_j) - (p*_1i - p*_1j) = nbr_offset - nbr_rel`` (exact when j is the
    leader); the follower averages them, takes the neighbours' mean velocity for the
    leader's and zero for its acceleration, and applies the same law. With no neighbour
    it coasts (zero acceleration: it holds its velocity).
    """

    name = "nbr-displacement"

    def acceleration(self, meas: Measurements) -> torch.Tensor:
        linked = self.displacement_law(meas)
        err, has = neighbour_slot_error(meas)
        w = meas.nbr_mask.to(meas.ego_vel.dtype).unsqueeze(-1)  # [B, F, M, 1]
        nbr_vel = (w * meas.nbr_vel).sum(dim=2) / w.sum(dim=2).clamp_min(1.0)
        jammed = -self.kv * (meas.ego_vel - nbr_vel) - self.kp * err
        jammed = torch.where(has.unsqueeze(-1), jammed, torch.zeros_like(jammed))  # alone
        return torch.where(meas.link_up.unsqueeze(-1), linked, jammed)


class PredictiveDisplacementController(AccelerationController):
    """The displacement law on leader data dead-reckoned through a jamming (memory, no
    learning).

    Linked: exactly :class:`DisplacementController`; the link sample is remembered.
    Jammed: the law acts on the remembered leader data, carried forward one control step
    ``dt`` per call with the constant-turn-rate model of :mod:`resform.simulation.memory`
    (relative position, leader velocity, and the centripetal acceleration ``omega x v_1``
    of the turn). A follower that has had no link sample yet has nothing to carry: it
    applies the law to the blanked data, exactly :class:`DisplacementController` (whose
    pull towards the offset flies it out of a jammer's range, where it gets a sample). The
    memory is per (environment, follower); :meth:`reset` clears it (a new batch of
    episodes). The law and its memory are :class:`resform.control.laws.MemoryLaw`, which
    the flight runtime flies on NumPy.
    """

    name = "pred-displacement"

    def __init__(self, scenario: Scenario, kp: float = KP, kv: float = KV) -> None:
        super().__init__(scenario, kp, kv)
        self.dt = scenario.dt
        self.law = laws.MemoryLaw(self.name, self.tau, self.dt, kp=self.kp, kv=self.kv,
                                  comm_range=scenario.comm_range)  # a keeping law's reach

    @property
    def memory(self) -> memory.LeaderMemory | None:
        return self.law.memory

    def reset(self) -> None:
        self.law.reset()

    def acceleration(self, meas: Measurements) -> torch.Tensor:
        return self.law.acceleration(meas)


class RelayDisplacementController(PredictiveDisplacementController):
    """``pred-displacement`` with leader estimates relayed between followers
    (:func:`resform.simulation.memory.relay`).

    Linked: exactly :class:`DisplacementController`. Jammed: the law on the freshest leader
    estimate among its own dead-reckoned memory, a sensed leader, and what its sensed
    neighbours send over the inter-follower messages, up to ``memory.RELAY_HOPS`` hops
    away. With no message getting through (an attacker with ``jam_messages``, or no
    neighbour) it is ``pred-displacement`` but for a leader it senses by range, which it
    takes as exact. Needs the message link the jammer may cut; neighbour sensing itself is
    never jammed.
    """

    name = "relay-displacement"


class RelayReferenceController(RelayDisplacementController):
    """``relay-displacement`` with critically damped gains (ours, issue 14): ``k_v = 1 /
    tau``, ``k_p = 1 / (4 tau^2)`` (10 /s and 25 /s^2 for the point mass), which make the
    command the velocity-reference law ``v_cmd = v_1 + tau a_1 - e_i / (4 tau)`` of
    :func:`resform.learning.networks.reference_action`: the ego velocity cancels, and the
    slot error obeys ``e'' + e' / tau + e / (4 tau^2) = 0`` (both poles at ``-1 / (2
    tau)``) where the paper's gains (k_p 6, k_v 0.5) give a damping ratio of 0.1. The
    learning-free partner of ``PPOConfig.residual_law = "reference"``. The gains are those
    of :func:`law_time_constant`: slower behind a declared command rate limit, stiffer on
    the rigid-body quadrotor; the command is then no longer free of the ego velocity.
    """

    name = "relay-reference"

    def __init__(self, scenario: Scenario, kp: float | None = None,
                 kv: float | None = None) -> None:
        kp0, kv0 = laws.critical_gains(law_time_constant(scenario))
        super().__init__(scenario, kp0 if kp is None else kp, kv0 if kv is None else kv)


class RelaySensedController(RelayReferenceController):
    """``relay-reference`` whose relay trusts the range-sensed leader over the link (ours,
    issue 14's spoofing item): :func:`resform.simulation.memory.relay` with ``trust =
    "sensed"``. A spoofer forges the link's radio data, not the geometry a follower senses,
    so a follower that senses the leader takes its relative position and velocity from the
    sensing, and passes them on over the messages; a linked follower flies on a chain from
    a range-sensed leader when one reaches it this step, else on its link. Without spoofing
    the chain and the link agree, so it is ``relay-reference``; under spoofing it flies the
    truth wherever a chain of sensed followers reaches the leader (a follower with none
    flies its forged link, as ``relay-reference`` does).

    ``suspected`` ``[B, F]`` (the detection metrics): the linked followers whose link
    differs from the estimate they fly on by more than ``spoofing.SPOOF_THRESHOLD``.
    """

    name = "relay-sensed"

    def __init__(self, scenario: Scenario, kp: float | None = None,
                 kv: float | None = None) -> None:
        super().__init__(scenario, kp, kv)
        from resform.control.spoofing import SPOOF_THRESHOLD  # spoofing imports this module

        self.threshold = SPOOF_THRESHOLD
        self.suspected: torch.Tensor | None = None

    def reset(self) -> None:
        super().reset()
        self.suspected = None

    def acceleration(self, meas: Measurements) -> torch.Tensor:
        acc = self.law.acceleration(meas)
        self.suspected = memory.contradicted(self.law.memory, meas, self.threshold)
        return acc


class RelayAheadController(RelaySensedController):
    """``relay-sensed`` flown on the state it predicts for the step its command acts (ours,
    issue 14's delays): a Smith predictor over the scenario's measurement delay plus its
    command delay (``sensing.delay + actuation.delay`` steps), with the follower's own
    velocity loop under the commands it gave, and the leader's turn rate and the
    along-track part of its acceleration (:func:`resform.control.laws.predict_ahead`).
    The memory, the relay and the spoofing flags stay those of the measurement, as
    ``relay-sensed``'s. With neither delay it is
    ``relay-sensed``, exactly. The prediction is the point mass's velocity loop: with the
    rigid-body model it is approximate (its attitude lag is not in it), and a command rate
    limit (``actuation.rate_limit``) is not modelled.
    """

    name = "relay-ahead"

    def __init__(self, scenario: Scenario, kp: float | None = None,
                 kv: float | None = None) -> None:
        super().__init__(scenario, kp, kv)
        self.law = laws.MemoryLaw(self.name, self.tau, self.dt, kp=self.kp, kv=self.kv,
                                  ahead_steps=scenario.sensing.delay + scenario.actuation.delay,
                                  v_max=self.v_max, accel_max=scenario.dynamics.accel_max,
                                  comm_range=scenario.comm_range)  # a keeping law's reach

    def _command(self, meas: Measurements) -> torch.Tensor:
        v_cmd = self.law.velocity_command(meas)
        self.suspected = memory.contradicted(self.law.memory, meas, self.threshold)
        return v_cmd

    def acceleration(self, meas: Measurements) -> torch.Tensor:
        """The acceleration its command asks of the velocity loop from the measured
        velocity, ``(v_cmd - v_i) / tau`` (the law acts on the predicted velocity, so this
        is not the law's own acceleration); one step of the memory, as every call."""
        return (self._command(meas) - meas.ego_vel) / self.tau

    def __call__(self, meas: Measurements, obs: PolicyObservation | None = None) -> torch.Tensor:
        v_cmd = self._command(meas)  # as given, not rebuilt from the acceleration
        act = torch.zeros(*v_cmd.shape[:-1], ACTION_DIM, dtype=v_cmd.dtype,
                          device=v_cmd.device)
        act[..., :3] = (v_cmd / self.v_max).clamp(-1.0, 1.0)
        return act


class RelayKeepController(RelayAheadController):
    """``relay-ahead`` whose jammed follower keeps its nearest sensed neighbour within
    ``d_c - laws.KEEP_MARGIN`` (ours, issue 14): the target slot moves towards that
    neighbour just enough (:func:`resform.control.laws.keep_neighbour_target`). A follower
    whose only neighbour sits at the edge of the sensing range then keeps the relay that
    feeds its estimate, where on its exact slot it loses it whenever the neighbour drifts a
    millimetre out. Everywhere else (linked, leader sensed, no neighbour, or a slot well
    inside the range) it is ``relay-ahead``, command for command.
    """

    name = "relay-keep"  # RelayAheadController builds the law by this name


class RelayReachController(RelayAheadController):
    """``relay-ahead`` whose jammed follower keeps the formation's nearest other slot (the
    leader's included) within ``d_c - laws.KEEP_MARGIN`` (ours, issue 14;
    :func:`resform.control.laws.reach_slot_target`): from the geometry every follower
    knows, so it acts from the first jammed step and needs no sensed neighbour. A
    formation whose every slot has another within reach is never moved: there it is
    ``relay-ahead``, command for command.
    """

    name = "relay-reach"  # RelayAheadController builds the law by this name


class RelayJudgeController(RelayAheadController):
    """``relay-reach`` whose jammed follower moves towards the nearest other slot only where
    the move is cheaper than its memory's expected error (ours, issue 14;
    :func:`resform.control.laws.judged_target`): the drift of the memory's model, measured
    against the link while it was up (:func:`resform.control.laws.probe_drift`), times the
    memory's age, against the move's length. A follower that never checked its model
    moves, as ``relay-reach``; one whose model held keeps its slot, as ``relay-ahead``.
    """

    name = "relay-judge"  # RelayAheadController builds the law by this name


CLASSICAL = {
    "displacement": DisplacementController,
    "distance": DistanceController,
    "angle": AngleController,
    "nbr-displacement": NeighbourDisplacementController,
    "pred-displacement": PredictiveDisplacementController,
    "relay-displacement": RelayDisplacementController,
    "relay-reference": RelayReferenceController,
    "relay-sensed": RelaySensedController,
    "relay-ahead": RelayAheadController,
    "relay-keep": RelayKeepController,
    "relay-reach": RelayReachController,
    "relay-judge": RelayJudgeController,
}


class AheadController:
    """``ahead-<name>``: controller ``name``, whose backbone is ``relay-sensed``'s law, flown
    with ``relay-ahead``'s law in its place (ours, issue 14's delays;
    :class:`resform.control.laws.AheadBackbone`): the learned correction of a residual
    policy on ``memory_source = "relay-sensed-law"`` (the shipped ``gat-dr``) kept, its law
    predicted through the scenario's measurement and command delays (``sensing.delay +
    actuation.delay`` steps), as ``relay-ahead`` predicts. With neither delay it is
    ``name``, to float rounding. It reports ``name``'s spoofing flags.
    """

    def __init__(self, inner: Any, scenario: Scenario) -> None:
        self.inner = inner
        self.name = f"ahead-{getattr(inner, 'name', 'policy')}"
        self.backbone = laws.AheadBackbone(
            velocity_time_constant(scenario), scenario.dt,
            scenario.sensing.delay + scenario.actuation.delay, scenario.dynamics.v_max,
            scenario.dynamics.accel_max)
        if hasattr(inner, "suspected"):
            self.suspected: torch.Tensor | None = None

    def reset(self) -> None:
        if hasattr(self.inner, "reset"):
            self.inner.reset()
        self.backbone.reset()

    def __call__(self, meas: Measurements, obs: PolicyObservation | None = None) -> torch.Tensor:
        act = self.backbone(self.inner(meas, obs), meas)
        if hasattr(self, "suspected"):
            self.suspected = self.inner.suspected
        return act
