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
``relay-reference`` (the relay with critically damped gains) and ``relay-sensed``
(``relay-reference`` whose relay trusts a range-sensed leader over the link: spoofing).

Shapes: B environments (1 in flight), F followers; every array ``[B, F, 3]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from array_api_compat import array_namespace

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


@dataclass(frozen=True)
class LawSpec:
    """One learning-free law: its memory (``None``, ``"own"`` or ``"relay"``, as
    :data:`resform.simulation.memory.MEMORY_SOURCES`), whether its gains are the
    critically damped ones (else the paper's), and what its relay trusts first
    (:data:`resform.simulation.memory.TRUSTS`)."""

    memory: str | None
    critical: bool = False
    trust: str = "link"


#: The laws :class:`MemoryLaw` runs (``resform fly`` with ``policy.source`` one of them).
LAWS: dict[str, LawSpec] = {
    "displacement": LawSpec(None),
    "pred-displacement": LawSpec("own"),
    "relay-displacement": LawSpec("relay"),
    "relay-reference": LawSpec("relay", critical=True),
    "relay-sensed": LawSpec("relay", critical=True, trust="sensed"),
}


class MemoryLaw:
    """A law of :data:`LAWS` with the leader memory it carries from call to call.

    ``tau``: the followers' velocity-loop time constant (s), which turns the acceleration
    into a velocity command and sets the critically damped gains; ``dt``: the control
    period (s), over which the memory is dead-reckoned per call. ``kp``/``kv`` override the
    gains. :meth:`reset` forgets the memory (a new batch of episodes, a new flight).
    """

    def __init__(self, name: str, tau: float, dt: float, kp: float | None = None,
                 kv: float | None = None) -> None:
        if name not in LAWS:
            raise ValueError(f"unknown law {name!r} (known: {', '.join(LAWS)})")
        if not tau > 0 or not dt > 0:
            raise ValueError(f"law {name}: tau and dt must be positive (tau {tau!r}, dt {dt!r})")
        self.name, self.spec = name, LAWS[name]
        self.tau, self.dt = float(tau), float(dt)
        kp0, kv0 = critical_gains(self.tau) if self.spec.critical else (KP, KV)
        self.kp = kp0 if kp is None else float(kp)
        self.kv = kv0 if kv is None else float(kv)
        self.memory: memory.LeaderMemory | None = None

    def reset(self) -> None:
        self.memory = None

    def acceleration(self, meas: Measurements) -> Array:
        """Desired acceleration ``[B, F, 3]`` (m/s^2); updates the memory by one ``dt``."""
        if self.spec.memory is None:
            return displacement_acceleration(meas, self.kp, self.kv)
        mem = memory.update(self.memory, meas, self.dt)
        acc = None
        if self.spec.memory == "relay":
            mem = memory.relay(mem, meas, trust=self.spec.trust)
            acc = mem.acc
        self.memory = mem
        return acceleration_on_memory(meas, mem, self.kp, self.kv, acc,
                                      linked_on_link=self.spec.trust == "link")

    def velocity_command(self, meas: Measurements) -> Array:
        """``v_i + tau a_i`` ``[B, F, 3]`` (m/s, not limited)."""
        return meas.ego_vel + self.tau * self.acceleration(meas)
