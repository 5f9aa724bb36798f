"""The displacement law and the learning-free controllers that carry a leader memory, in the
array API: one implementation for the simulator (torch, :mod:`resform.control.classical`)
and the flight runtime (NumPy, no torch, :mod:`resform.deployment.formation`), as
:mod:`resform.simulation.observation` and :mod:`resform.simulation.memory` are.

The law (eq. controller3 of the paper), on the leader data a follower has::

    a_i = a_1 - k_v (v_i - v_1) - k_p (r_i - p*_1i)        r_i = p_i - p_1

turned into the velocity command of a first-order velocity loop with time constant
``tau`` (``p'' = (v_cmd - v) / tau``): ``v_cmd = v_i + tau a_i``. With the critically
damped gains :func:`critical_gains` the command is the velocity-reference law ``v_cmd =
v_1 + tau a_1 - e_i / (4 tau)``, which no longer depends on the follower's own velocity.

:class:`MemoryLaw` is one of :data:`LAWS` with its per-follower memory: ``displacement``
(no memory, the blanked link data while jammed), ``pred-displacement`` (dead-reckoned
memory), ``relay-displacement`` (memory plus estimates relayed by neighbours),
``relay-reference`` (the relay with critically damped gains), ``relay-sensed``
(``relay-reference`` whose relay trusts a range-sensed leader over the link: spoofing)
``relay-ahead`` (``relay-sensed`` flown on the state it predicts for the step its
command acts, through a measurement and a command delay: :func:`predict_ahead`) and
``relay-keep`` (``relay-ahead`` whose jammed follower keeps its nearest sensed neighbour
in range: :func:`keep_neighbour_target`), ``relay-reach`` (the same for the
formation's nearest slot, from the geometry alone: :func:`reach_slot_target`) and
``relay-judge`` (``relay-reach`` that reaches only when its memory's measured drift
costs more than the move: :func:`probe_drift`, :func:`judged_target`).

Shapes: B environments (1 in flight), F followers; every array ``[B, F, 3]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from array_api_compat import array_namespace, device

from resform.simulation import memory
from resform.simulation.observation import Measurements

Array = Any

#: The paper's gains (section IV.B): k_p (1/s^2) and k_v (1/s).
KP = 6.0
KV = 0.5


def critical_gains(tau: float) -> tuple[float, float]:
    """``(k_p, k_v) = (1 / (4 tau^2), 1 / tau)``: with them the slot error obeys ``e'' + e' /
    tau + e / (4 tau^2) = 0`` through the velocity loop, both poles at ``-1 / (2 tau)``."""
    if not tau > 0:
        raise ValueError(f"the velocity loop's time constant must be positive, not {tau!r}")
    return 1.0 / (4.0 * tau * tau), 1.0 / tau


def displacement_acceleration(meas: Measurements, kp: float, kv: float) -> Array:
    """Eq. controller3 on the link's data as given (blanked, so zero, where jammed)."""
    return (meas.leader_acc - kv * (meas.ego_vel - meas.leader_vel)
            - kp * (meas.leader_rel - meas.offsets))


def acceleration_on_memory(meas: Measurements, mem: memory.LeaderMemory, kp: float,
                           kv: float, leader_acc: Array | None = None,
                           linked_on_link: bool = True) -> Array:
    """The law on the remembered leader data where jammed with a memory (acceleration
    ``leader_acc``, by default the remembered turn's centripetal one); on what the link
    gives where linked, or jammed before any sample (the blanked data, whose pull towards
    the offset flies a follower out of a jammer's range, where it gets a sample).
    ``linked_on_link = False``: linked followers fly on the memory too (after
    :func:`memory.relay` with ``trust = "sensed"`` it holds the trusted estimate, which
    equals the link sample unless a range-sensed leader contradicts it)."""
    xp = array_namespace(meas.ego_vel)
    acc = memory.centripetal(mem) if leader_acc is None else leader_acc
    law = acc - kv * (meas.ego_vel - mem.vel) - kp * (mem.rel - meas.offsets)
    use_link = ~mem.known if not linked_on_link else meas.link_up | ~mem.known
    use_link = use_link[..., None]
    return xp.where(use_link, displacement_acceleration(meas, kp, kv), law)


def _clip_norm(x: Array, limit: float) -> Array:
    xp = array_namespace(x)
    n = xp.linalg.vector_norm(x, axis=-1, keepdims=True)
    return x * xp.clip(limit / xp.clip(n, min=1e-12), max=1.0)


def tangential(vel: Array, acc: Array) -> Array:
    """The part of the leader's acceleration ``acc`` that its turn rate
    (:func:`resform.simulation.memory.turn_rate`) does not explain: ``(a . v) v / |v|^2``,
    along its velocity, or all of it where ``|v|`` is below the turn model's
    ``MIN_TURN_SPEED`` (there the turn rate is zero). Zero on a circle flown at constant
    speed, all of the acceleration on a line. Shapes ``[..., 3]``."""
    xp = array_namespace(vel)
    v2 = xp.sum(vel * vel, axis=-1, keepdims=True)
    floor = memory.MIN_TURN_SPEED ** 2
    along = xp.sum(acc * vel, axis=-1, keepdims=True) / xp.clip(v2, min=floor) * vel
    return xp.where(v2 > floor, along, acc)


def predict_ahead(mem: memory.LeaderMemory, ego_vel: Array, commands: list[Array],
                  tau: float, accel_max: float, dt: float) -> tuple[memory.LeaderMemory, Array]:
    """The leader estimate and the follower's own velocity ``len(commands)`` steps after
    the measurement they come from (a Smith predictor, ours, issue 14's delays).

    A measurement ``D`` steps old and a command that acts ``K`` steps after it is given
    leave ``H = D + K`` steps between what the law sees and when its command acts. Over
    them the follower's own velocity follows its velocity loop under the commands it gave
    (known exactly: ``commands``, the last ``H`` velocity commands, oldest first), as the
    simulator's point mass does: ``v <- v + clip_|.|((u - v) / tau, accel_max) dt``. The
    leader turns at the estimate's turn rate (``mem.vel`` and ``mem.acc`` rotated by
    ``omega dt`` per step, the constant-turn-rate model of :mod:`resform.simulation.memory`)
    and speeds up or brakes with the part of its acceleration along its velocity, which a
    turn does not explain (:func:`tangential`; all of it below the turn model's 0.1 m/s):
    ``v_1 <- R(omega dt) v_1 + a_t dt``. The relative position integrates both,
    semi-implicitly like the simulator: ``r <- r + (v_i - v_1) dt``. With no command
    (``H = 0``) it returns its inputs.

    Shapes: ``mem`` fields and ``ego_vel`` ``[B, F, 3]``; each command ``[B, F, 3]``.
    Returns the predicted memory (``rel``, ``vel``, ``acc`` moved; ``ego_vel`` the
    predicted own velocity) and that velocity.
    """
    if not commands:
        return mem, ego_vel
    xp = array_namespace(ego_vel)
    w = mem.omega
    rate = xp.linalg.vector_norm(w, axis=-1, keepdims=True)
    k = w / xp.clip(rate, min=1e-9)
    c, s = xp.cos(rate * dt), xp.sin(rate * dt)
    rel, vel, acc, v = mem.rel, mem.vel, mem.acc, ego_vel
    for u in commands:
        v = v + _clip_norm((u - v) / tau, accel_max) * dt
        # a_t acts over the step that ends at v_1: project on the step's mid velocity (on
        # a circle a is normal to it, not to v_1, whose last step turned it by omega dt)
        speed_up = tangential(vel - 0.5 * dt * acc, acc)
        vel = vel * c + memory.cross(k, vel) * s + speed_up * dt  # Rodrigues: omega _|_ v_1
        acc = acc * c + memory.cross(k, acc) * s
        rel = rel + (v - vel) * dt
    return mem._replace(rel=rel, vel=vel, acc=acc, ego_vel=v), v


#: m: ``relay-keep`` keeps its neighbour this far inside the sensing range d_c (four
#: standard deviations of the paper rig's 5 mm motion-capture noise; not fitted).
KEEP_MARGIN = 0.02


def _within_reach(anchor: Array, own: Array, keep_range: float, acts: Array) -> Array:
    """``anchor + q min(1, keep_range / |q|)``, ``q = own - anchor``, where ``acts``; else
    ``own``: the nearest point to the slot ``own`` within ``keep_range`` of ``anchor``.
    Shapes: ``anchor``, ``own`` ``[B, F, 3]``; ``acts`` ``[B, F]``."""
    xp = array_namespace(own)
    q = own - anchor
    n = xp.linalg.vector_norm(q, axis=-1, keepdims=True)
    target = anchor + q * xp.clip(keep_range / xp.clip(n, min=1e-12), max=1.0)
    return xp.where(acts[..., None], target, own)


def _sees_leader(meas: Measurements) -> Array:
    """``[B, F]``: the followers with the leader in their neighbour buffer."""
    xp = array_namespace(meas.nbr_mask)
    return xp.any(meas.nbr_mask & (meas.nbr_index == 0), axis=-1)


def keep_neighbour_target(meas: Measurements, mem: memory.LeaderMemory,
                          keep_range: float) -> Array:
    """The slots a jammed follower flies to so that it keeps its nearest sensed neighbour
    within ``keep_range`` (ours, issue 14: the mechanism the learned ``gat-dr`` found).

    A follower with neither a link nor the leader in sensing range gets its leader
    estimate relayed by a sensed neighbour; if it flies exactly on a slot at the edge of
    the sensing range, that neighbour drops in and out of range and the relay with it.
    For such a follower (link down, no leader sensed, an estimate known, a follower
    neighbour sensed), with ``n = r_i + (p_j - p_i)`` its nearest sensed neighbour j's
    position relative to the estimated leader, the target slot is ``n + q min(1,
    keep_range / |q|)``, ``q = p*_1i - n``: its own slot where that is within
    ``keep_range`` of j, else the nearest point to it that is. Every other follower keeps
    its slot ``p*_1i``.

    Shapes: ``mem.rel`` ``[B, F, 3]``; ``meas.nbr_rel`` ``[B, F, M, 3]``; returns ``[B, F,
    3]``.
    """
    xp = array_namespace(mem.rel)
    B, F, M = meas.nbr_mask.shape
    follower = meas.nbr_mask & (meas.nbr_index > 0)
    dist = xp.where(follower, xp.linalg.vector_norm(meas.nbr_rel, axis=-1),
                    xp.full_like(meas.nbr_rel[..., 0], math.inf))
    nearest = xp.argmin(dist, axis=-1)[..., None]  # [B, F, 1]
    rel_ij = xp.take_along_axis(meas.nbr_rel, xp.broadcast_to(nearest[..., None], (B, F, 1, 3)),
                                axis=2)[:, :, 0, :]
    acts = xp.any(follower, axis=-1) & ~meas.link_up & ~_sees_leader(meas) & mem.known
    return _within_reach(mem.rel + rel_ij, meas.offsets + xp.zeros_like(mem.rel), keep_range,
                         acts)


def reach_slot_target(meas: Measurements, mem: memory.LeaderMemory,
                      keep_range: float) -> Array:
    """The slots a jammed follower flies to so that the nearest other slot of the formation
    stays within ``keep_range`` of it (ours, issue 14): whoever holds that slot (or the
    leader, whose slot is the origin) is then in sensing range and relays the estimate.

    From the formation alone (``meas.offsets``: every follower's slot ``p*_1i``): for
    follower i with ``s`` the nearest other slot, leader included, the target is ``s + q
    min(1, keep_range / |q|)``, ``q = p*_1i - s``. It applies to a follower with its link
    down, an estimate known and the leader not sensed; every other follower keeps its
    slot. A formation whose every slot has another within ``keep_range`` is never moved.

    Shapes: ``meas.offsets`` ``[F, 3]`` (or ``[B, F, 3]``); ``mem.rel`` ``[B, F, 3]``;
    returns ``[B, F, 3]``.
    """
    xp = array_namespace(mem.rel)
    own = meas.offsets + xp.zeros_like(mem.rel)  # [B, F, 3]
    B, F, _ = own.shape
    slots = xp.concat([xp.zeros_like(own[:, :1]), own], axis=1)  # [B, N, 3], leader first
    gap = xp.linalg.vector_norm(own[:, :, None, :] - slots[:, None, :, :], axis=-1)  # [B, F, N]
    dev = device(own)
    me = (xp.arange(1, F + 1, device=dev)[:, None]
          == xp.arange(F + 1, device=dev)[None, :])  # [F, N]: own slot
    gap = xp.where(me, xp.full_like(gap, math.inf), gap)
    nearest = xp.argmin(gap, axis=-1)[..., None]  # [B, F, 1]
    s = xp.take_along_axis(slots[:, None, :, :], xp.broadcast_to(nearest[..., None],
                                                                 (B, F, 1, 3)), axis=2)[:, :, 0]
    return _within_reach(s, own, keep_range, ~meas.link_up & ~_sees_leader(meas) & mem.known)


#: What a keeping law keeps within reach of its jammed followers -> their target slots.
KEEPS = {"neighbour": keep_neighbour_target, "slot": reach_slot_target}

#: s: ``relay-judge``'s probe checks its model against the link once this old (a round
#: number chosen before any run, docs/design.md "relay-judge"; not fitted).
JUDGE_HORIZON = 1.0


def _where_rows(take: Array, a: memory.LeaderMemory, b: memory.LeaderMemory
                ) -> memory.LeaderMemory:
    """Per follower, ``a`` where ``take`` ``[B, F]`` is True, else ``b``."""
    xp = array_namespace(take)
    return memory.LeaderMemory(*(xp.where(take if x.ndim == 2 else take[..., None], x, y)
                                 for x, y in zip(a, b, strict=True)))


def probe_drift(probe: memory.LeaderMemory | None, rho: Array | None, meas: Measurements,
                dt: float, horizon: float = JUDGE_HORIZON
                ) -> tuple[memory.LeaderMemory, Array]:
    """How fast the memory's constant-turn-rate model drifts from this leader, measured on
    the link (ours, issue 14: ``relay-judge``'s evidence).

    The probe is a second memory, dead-reckoned like the law's but refreshed from the link
    only when it is at least ``horizon`` seconds old (or knows nothing yet). At each such
    refresh, ``|r_link - r_probe| / age`` is a drift rate (m/s) of the model over that
    age; ``rho`` keeps the largest seen, ``-1`` where none has been measured yet. A step
    function of its state: ``(probe, rho)`` in, the next ``(probe, rho)`` out (``None``
    for a new flight or batch). It checks the raw link, which a spoofer can forge: a forgery
    that jumps makes ``rho`` larger, so the follower moves sooner (it never moves less).

    Shapes: ``rho`` ``[B, F]``; the probe's fields as :class:`memory.LeaderMemory`'s.
    """
    xp = array_namespace(meas.ego_vel)
    if rho is None or rho.shape != meas.link_up.shape:
        probe, rho = None, xp.full_like(meas.link_up, -1.0, dtype=meas.ego_vel.dtype)
    carried = memory.update(probe, meas._replace(link_up=xp.zeros_like(meas.link_up)), dt)
    due = meas.link_up & carried.known & (carried.age >= horizon - 0.5 * dt)
    rate = (xp.linalg.vector_norm(meas.leader_rel - carried.rel, axis=-1)
            / xp.clip(carried.age, min=dt))
    rho = xp.where(due, xp.maximum(rho, rate), rho)
    take = meas.link_up & (due | ~carried.known)
    return _where_rows(take, memory.update(probe, meas, dt), carried), rho


def judged_target(meas: Measurements, mem: memory.LeaderMemory, rho: Array,
                  keep_range: float, lead: float = 0.0) -> Array:
    """``relay-judge``'s slots: :func:`reach_slot_target`'s where its move is cheaper than
    the memory's expected error, ``shift < rho * (age + lead)`` (``shift`` the move's
    length, m; ``rho`` from :func:`probe_drift`; ``age`` the estimate's, s, which after a
    relay is the relayed estimate's; ``lead`` the time the law predicts ahead, s), or where
    ``rho`` is unknown (``< 0``: a model never checked is not trusted); elsewhere each
    follower's own slot. A move that regains a relay refreshes the estimate, so its age
    falls and the follower may return to its slot until the age grows again.
    Shapes as :func:`reach_slot_target`; ``rho`` ``[B, F]``."""
    xp = array_namespace(mem.rel)
    own = meas.offsets + xp.zeros_like(mem.rel)
    reach = reach_slot_target(meas, mem, keep_range)
    shift = xp.linalg.vector_norm(reach - own, axis=-1)
    acts = (rho < 0) | (rho * (mem.age + lead) > shift)
    return xp.where(acts[..., None], reach, own)


@dataclass(frozen=True)
class LawSpec:
    """One learning-free law: its memory (``None``, ``"own"`` or ``"relay"``, as
    :data:`resform.simulation.memory.MEMORY_SOURCES`), whether its gains are the
    critically damped ones (else the paper's), and what its relay trusts first
    (:data:`resform.simulation.memory.TRUSTS`); ``ahead``: whether it flies on the state
    predicted for the step its command acts (:func:`predict_ahead`); ``keep``: what a
    jammed follower keeps within reach, if anything (:data:`KEEPS`: its nearest sensed
    ``"neighbour"`` or the formation's nearest ``"slot"``); ``judge``: the ``"slot"`` move
    made only where the memory's measured drift costs more (:func:`judged_target`)."""

    memory: str | None
    critical: bool = False
    trust: str = "link"
    ahead: bool = False
    keep: str | None = None
    judge: bool = False


#: The laws :class:`MemoryLaw` runs (``resform fly`` with ``policy.source`` one of them).
LAWS: dict[str, LawSpec] = {
    "displacement": LawSpec(None),
    "pred-displacement": LawSpec("own"),
    "relay-displacement": LawSpec("relay"),
    "relay-reference": LawSpec("relay", critical=True),
    "relay-sensed": LawSpec("relay", critical=True, trust="sensed"),
    "relay-ahead": LawSpec("relay", critical=True, trust="sensed", ahead=True),
    "relay-keep": LawSpec("relay", critical=True, trust="sensed", ahead=True, keep="neighbour"),
    "relay-reach": LawSpec("relay", critical=True, trust="sensed", ahead=True, keep="slot"),
    "relay-judge": LawSpec("relay", critical=True, trust="sensed", ahead=True, keep="slot",
                           judge=True),
}


class MemoryLaw:
    """A law of :data:`LAWS` with the leader memory it carries from call to call.

    ``tau``: the followers' velocity-loop time constant (s), which turns the acceleration
    into a velocity command and sets the critically damped gains; ``dt``: the control
    period (s), over which the memory is dead-reckoned per call. ``kp``/``kv`` override the
    gains. :meth:`reset` forgets the memory (a new batch of episodes, a new flight).

    A law with ``spec.ahead`` predicts ``ahead_steps`` steps (the measurement delay plus the
    command delay, in control steps) past each measurement (:func:`predict_ahead`), with
    the commands it gave, each limited to ``v_max`` per axis as the drones limit them, and
    the velocity loop's ``accel_max``; it needs :meth:`velocity_command` (its own
    velocity is the predicted one, not the measured). ``ahead_steps = 0``: the law
    without prediction, exactly.

    A law with ``spec.keep`` needs ``comm_range``, the neighbour sensing range d_c (m): its
    jammed followers keep their nearest sensed neighbour (:func:`keep_neighbour_target`)
    or the formation's nearest slot (:func:`reach_slot_target`) within ``comm_range -
    KEEP_MARGIN``; with ``spec.judge`` only where :func:`judged_target` says the move pays.
    """

    def __init__(self, name: str, tau: float, dt: float, kp: float | None = None,
                 kv: float | None = None, ahead_steps: int = 0,
                 v_max: float = math.inf, accel_max: float = math.inf,
                 comm_range: float | None = None) -> None:
        if name not in LAWS:
            raise ValueError(f"unknown law {name!r} (known: {', '.join(LAWS)})")
        if not tau > 0 or not dt > 0:
            raise ValueError(f"law {name}: tau and dt must be positive (tau {tau!r}, dt {dt!r})")
        self.name, self.spec = name, LAWS[name]
        self.tau, self.dt = float(tau), float(dt)
        kp0, kv0 = critical_gains(self.tau) if self.spec.critical else (KP, KV)
        self.kp = kp0 if kp is None else float(kp)
        self.kv = kv0 if kv is None else float(kv)
        if ahead_steps < 0 or (ahead_steps and not self.spec.ahead):
            raise ValueError(f"law {name}: ahead_steps must be 0"
                             f"{' or more' if self.spec.ahead else ''}, not {ahead_steps!r}")
        self.ahead_steps, self.v_max, self.accel_max = int(ahead_steps), v_max, accel_max
        self.keep_range: float | None = None
        if self.spec.keep is not None:
            if comm_range is None or not KEEP_MARGIN < comm_range < math.inf:
                raise ValueError(f"law {name}: comm_range (the sensing range d_c, m) must be "
                                 f"finite and above {KEEP_MARGIN} m, not {comm_range!r}")
            self.keep_range = float(comm_range) - KEEP_MARGIN
        if self.spec.judge and self.spec.keep != "slot":
            raise ValueError(f"law {name}: a judged move is a slot move (keep = 'slot'), "
                             f"not keep = {self.spec.keep!r}")
        self.memory: memory.LeaderMemory | None = None
        self.commands: list[Array] = []  # the last ahead_steps commands, oldest first
        self.probe: memory.LeaderMemory | None = None  # relay-judge's evidence
        self.drift: Array | None = None

    def reset(self) -> None:
        self.memory = None
        self.commands = []
        self.probe = self.drift = None

    def _law(self, meas: Measurements) -> tuple[Array, Array]:
        """``(a_i, v_i)``: the desired acceleration and the own velocity it is for."""
        if self.spec.memory is None:
            return displacement_acceleration(meas, self.kp, self.kv), meas.ego_vel
        if self.spec.judge:  # on the link as measured, before any relay or prediction
            self.probe, self.drift = probe_drift(self.probe, self.drift, meas, self.dt)
        mem = memory.update(self.memory, meas, self.dt)
        acc = None
        if self.spec.memory == "relay":
            mem = memory.relay(mem, meas, trust=self.spec.trust)
            acc = mem.acc
        self.memory = mem
        ego = meas.ego_vel
        if self.ahead_steps:
            if len(self.commands) != self.ahead_steps or \
                    self.commands[0].shape != ego.shape:  # a new flight or batch
                xp = array_namespace(ego)
                self.commands = [xp.zeros_like(ego) for _ in range(self.ahead_steps)]
            mem, ego = predict_ahead(mem, ego, self.commands, self.tau, self.accel_max,
                                     self.dt)
            acc = mem.acc
            meas = meas._replace(ego_vel=ego)
        if self.spec.judge:
            meas = meas._replace(offsets=judged_target(meas, mem, self.drift, self.keep_range,
                                                       lead=self.ahead_steps * self.dt))
        elif self.spec.keep is not None:
            meas = meas._replace(offsets=KEEPS[self.spec.keep](meas, mem, self.keep_range))
        return acceleration_on_memory(meas, mem, self.kp, self.kv, acc,
                                      linked_on_link=self.spec.trust == "link"), ego

    def acceleration(self, meas: Measurements) -> Array:
        """Desired acceleration ``[B, F, 3]`` (m/s^2); updates the memory by one ``dt``.
        Not for a law that predicts ahead (its command needs the predicted velocity)."""
        if self.ahead_steps:
            raise RuntimeError(f"law {self.name} predicts {self.ahead_steps} steps ahead: "
                               "call velocity_command")
        return self._law(meas)[0]

    def velocity_command(self, meas: Measurements) -> Array:
        """``v_i + tau a_i`` ``[B, F, 3]`` (m/s, not limited; a law that predicts ahead
        remembers it limited to ``v_max`` per axis, as the drones will fly it)."""
        a, ego = self._law(meas)
        cmd = ego + self.tau * a
        if self.ahead_steps:
            xp = array_namespace(cmd)
            self.commands = [*self.commands[1:], xp.clip(cmd, min=-self.v_max, max=self.v_max)]
        return cmd


class AheadBackbone:
    """Fly a policy whose backbone is ``relay-sensed``'s law on ``relay-ahead``'s instead:
    the Smith predictor of :func:`predict_ahead` given to a learned correction.

    A residual policy on ``memory_source = "relay-sensed-law"`` (the shipped ``gat-dr``)
    acts ``clip(law + correction)``, its law ``relay-sensed``'s on exactly that law's
    inputs (to about 1e-5). :meth:`__call__` takes that action and returns ::

        clip(action - sensed / v_max + ahead / v_max, -1, 1)    (xyz; yaw untouched)

    with ``sensed`` and ``ahead`` the two laws' velocity commands on the same measurements,
    each clipped to ``v_max`` per axis as the policy's law is: the correction stays, the
    law part is predicted ``ahead_steps`` steps past the measurement. ``relay-ahead``
    remembers the command actually flown (the correction included) for its prediction.
    With ``ahead_steps = 0`` the two laws are the same law, so the action is returned as
    it was, to float rounding.

    ``tau``, ``dt``: the law's time constant and the control period (s), the policy's own;
    ``v_max``: the speed that scales the action (m/s per axis); ``accel_max``: the velocity
    loop's acceleration limit the prediction assumes.

    Shapes: ``action`` ``[B, F, 4]`` in [-1, 1], measurements of ``B`` x ``F`` followers.
    """

    def __init__(self, tau: float, dt: float, ahead_steps: int, v_max: float,
                 accel_max: float = math.inf) -> None:
        if not 0 < v_max < math.inf:
            raise ValueError(f"AheadBackbone: v_max must be positive and finite, not {v_max!r}")
        self.v_max = float(v_max)
        self.sensed = MemoryLaw("relay-sensed", tau, dt)
        self.ahead = MemoryLaw("relay-ahead", tau, dt, ahead_steps=ahead_steps,
                               v_max=self.v_max, accel_max=accel_max)

    @property
    def ahead_steps(self) -> int:
        return self.ahead.ahead_steps

    def reset(self) -> None:
        self.sensed.reset()
        self.ahead.reset()

    def __call__(self, action: Array, meas: Measurements) -> Array:
        """The action with its law part predicted ahead; call once per control step (both
        laws dead-reckon their memories by ``dt``)."""
        xp = array_namespace(action)
        v = self.v_max
        sensed = xp.clip(self.sensed.velocity_command(meas) / v, min=-1.0, max=1.0)
        ahead = xp.clip(self.ahead.velocity_command(meas) / v, min=-1.0, max=1.0)
        xyz = xp.clip(action[..., :3] - xp.astype(sensed, action.dtype)
                      + xp.astype(ahead, action.dtype), min=-1.0, max=1.0)
        if self.ahead.ahead_steps:  # predict with the command flown, not the law's alone
            self.ahead.commands[-1] = xp.astype(xyz, self.ahead.commands[-1].dtype) * v
        return xp.concat([xyz, action[..., 3:]], axis=-1)
