"""Always-on flight safety: limits, fault detection and the safe action for each fault.

The flight runtime (``resform.deployment.flight``) calls :class:`SafetyMonitor` once per
control tick with what it observed (pose freshness, positions, link liveness) and asks it,
per drone, whether to fly the controller's command, hold (zero velocity) or nothing (the
drone is landing or down). Every decision is a :class:`SafetyEvent` with a timestamp, logged
by the runtime. The rules (``docs/flight.md``, "Safety"):

* a pose older than ``mocap_timeout`` (stale) or invalid (NaN, untracked): that drone
  hovers (zero velocity); for the leader every drone holds; it flies on when poses return;
* the same fault lasting ``hover_then_land_after``: that drone lands (the leader: all land);
* a pose outside the geofence box: that drone hovers and lands at once (the leader: all);
* ``link.is_alive()`` False for ``link_timeout``: every drone holds, and all land after
  ``hover_then_land_after``;
* battery below ``battery_min`` before take-off: no take-off; below ``battery_land`` in
  flight: all land;
* a land request (SIGINT, ``l`` + Enter, the end of the mission, a runtime error): all land;
* an emergency request (``e`` + Enter, a second SIGINT): motors off at once on every drone.

The monitor decides at the tick on which the fault is observable, so the safe action leaves
within one control period (33 ms at 30 Hz) of it; ``tests/test_flight.py`` checks < 200 ms.

Pure helpers: :func:`clip_velocity`, :func:`inside_geofence` (the frame helpers
``world_to_body`` and ``wrap_angle`` live in :mod:`resform.deployment.pose`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from resform.deployment.flight_config import LimitsConfig

__all__ = [
    "DroneStatus",
    "SafetyEvent",
    "SafetyMonitor",
    "clip_velocity",
    "inside_geofence",
]


# --------------------------------------------------------------------------------------------
# pure helpers
# --------------------------------------------------------------------------------------------


def clip_velocity(v: np.ndarray, v_max: Sequence[float]) -> np.ndarray:
    """Per-axis clip of ``[..., 3]`` velocities to ``|v_a| <= v_max[a]``; NaN/inf -> 0."""
    v = np.nan_to_num(np.asarray(v, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
    lim = np.asarray(v_max, dtype=float)
    return np.clip(v, -lim, lim)


def inside_geofence(p: np.ndarray, low: Sequence[float], high: Sequence[float]) -> np.ndarray:
    """``[..., 3] -> [...]`` bool: inside the closed box [low, high]; a NaN is outside."""
    p = np.asarray(p, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.all((p >= np.asarray(low)) & (p <= np.asarray(high)), axis=-1)


# --------------------------------------------------------------------------------------------
# monitor
# --------------------------------------------------------------------------------------------


class DroneStatus(StrEnum):
    GROUND = "ground"
    TAKING_OFF = "taking_off"
    FLYING = "flying"
    HOLD = "hold"
    LANDING = "landing"
    LANDED = "landed"
    EMERGENCY = "emergency"


AIRBORNE = (DroneStatus.TAKING_OFF, DroneStatus.FLYING, DroneStatus.HOLD)


@dataclass(frozen=True)
class SafetyEvent:
    """One safety decision. ``t``: monotonic time the decision was taken (the action is sent
    in the same tick); ``observed_at``: when the fault became observable (its threshold was
    crossed), if known; ``action``: hold | hold_all | land | land_all | resume | emergency |
    abort | none."""

    t: float
    kind: str
    drone: str | None
    action: str
    detail: str = ""
    observed_at: float | None = None

    def as_dict(self) -> dict:
        return {"t": self.t, "kind": self.kind, "drone": self.drone, "action": self.action,
                "detail": self.detail, "observed_at": self.observed_at}


class SafetyMonitor:
    """Per-drone status machine and the global hold / land / emergency state.

    ``names[leader]`` is the leader. ``on_event`` is called with every :class:`SafetyEvent`
    (the runtime logs it). Request methods (:meth:`request_land_all`,
    :meth:`request_emergency`) are thread-safe; the ``check_*`` methods are called from the
    control loop.
    """

    def __init__(self, names: Sequence[str], limits: LimitsConfig, *, leader: int = 0,
                 on_event: Callable[[SafetyEvent], None] | None = None) -> None:
        self.names = list(names)
        self.limits = limits
        self.leader = leader
        self._on_event = on_event
        self._lock = threading.RLock()
        n = len(self.names)
        self.status = [DroneStatus.GROUND] * n
        self._hold_since: list[float | None] = [None] * n
        self._hold_reason: list[str | None] = [None] * n
        self._link_dead_since: list[float | None] = [None] * n
        self._link_lost = [False] * n
        self._pending_land: list[int] = []
        self.hold_all_since: float | None = None
        self.hold_all_reason: str | None = None
        self.land_all_reason: str | None = None
        self.emergency_reason: str | None = None
        self.events: list[SafetyEvent] = []

    # -- events --------------------------------------------------------------------------------

    def event(self, t: float, kind: str, drone: int | None, action: str, detail: str = "",
               observed_at: float | None = None) -> SafetyEvent:
        ev = SafetyEvent(t, kind, None if drone is None else self.names[drone], action, detail,
                         observed_at)
        self.events.append(ev)
        if self._on_event is not None:
            self._on_event(ev)
        return ev

    # -- status ---------------------------------------------------------------------------------

    def set_status(self, i: int, status: DroneStatus) -> None:
        with self._lock:
            self.status[i] = status

    def airborne(self, i: int) -> bool:
        return self.status[i] in AIRBORNE

    @property
    def emergency(self) -> bool:
        return self.emergency_reason is not None

    @property
    def landing_all(self) -> bool:
        return self.land_all_reason is not None

    @property
    def formation_paused(self) -> bool:
        """True when followers must not fly the formation: a global hold, or the leader is
        not flying (holding for a fault, landing, down)."""
        return (self.hold_all_since is not None
                or self.status[self.leader] != DroneStatus.FLYING)

    def command_mode(self, i: int) -> str:
        """``"fly"`` (send the controller's command), ``"hold"`` (send zero velocity) or
        ``"none"`` (send nothing: on the ground, taking off, landing, down)."""
        st = self.status[i]
        if st == DroneStatus.FLYING:
            return "hold" if self.hold_all_since is not None else "fly"
        if st == DroneStatus.HOLD:
            return "hold"
        return "none"

    def pop_land_requests(self) -> list[int]:
        """Drones to send ``land`` now (each returned once)."""
        with self._lock:
            out, self._pending_land = self._pending_land, []
            return out

    # -- actions --------------------------------------------------------------------------------

    def _land(self, i: int) -> None:
        if self.status[i] in AIRBORNE:
            self.status[i] = DroneStatus.LANDING
            self._pending_land.append(i)

    def request_land_all(self, now: float, kind: str, detail: str = "",
                         observed_at: float | None = None) -> None:
        """Land every airborne drone (idempotent; the first reason is kept)."""
        with self._lock:
            if self.emergency:
                return
            first = self.land_all_reason is None
            if first:
                self.land_all_reason = kind
            if first or any(s in AIRBORNE for s in self.status):
                self.event(now, kind, None, "land_all", detail, observed_at)
            for i in range(len(self.names)):
                self._land(i)

    def request_emergency(self, now: float, kind: str = "emergency", detail: str = "") -> None:
        with self._lock:
            if self.emergency_reason is None:
                self.emergency_reason = kind
                self.event(now, kind, None, "emergency", detail)
            for i in range(len(self.names)):
                self.status[i] = DroneStatus.EMERGENCY
            self._pending_land.clear()

    def landed(self, i: int) -> None:
        with self._lock:
            if self.status[i] != DroneStatus.EMERGENCY:
                self.status[i] = DroneStatus.LANDED

    # -- checks (control loop) ------------------------------------------------------------------

    def check_poses(self, now: float, faults: Sequence[tuple[str, float] | None]) -> None:
        """``faults[i]``: None for a fresh valid pose, else ``(kind, observed_at)`` with kind
        ``"mocap_lost"`` (stale) or ``"pose_invalid"``."""
        lim = self.limits
        with self._lock:
            for i, fault in enumerate(faults):
                st = self.status[i]
                if st not in (DroneStatus.FLYING, DroneStatus.HOLD):
                    continue
                if fault is not None:
                    kind, observed = fault
                    if st == DroneStatus.FLYING:
                        self.status[i] = DroneStatus.HOLD
                        self._hold_since[i] = now
                        self._hold_reason[i] = kind
                        who = "every drone holds (leader)" if i == self.leader else "hover"
                        self.event(now, kind, i, "hold", who, observed)
                    elif now - (self._hold_since[i] or now) >= lim.hover_then_land_after:
                        self.event(now, "hold_timeout", i,
                                    "land_all" if i == self.leader else "land",
                                    f"{self._hold_reason[i]} for "
                                    f"{now - (self._hold_since[i] or now):.2f} s",
                                    (self._hold_since[i] or now) + lim.hover_then_land_after)
                        if i == self.leader:
                            self.request_land_all(now, "leader_lost", "the leader is landing")
                        else:
                            self._land(i)
                elif st == DroneStatus.HOLD and self._hold_reason[i] in ("mocap_lost",
                                                                        "pose_invalid"):
                    self.status[i] = DroneStatus.FLYING
                    self.event(now, "mocap_recovered", i, "resume",
                                f"after {now - (self._hold_since[i] or now):.2f} s")
                    self._hold_since[i] = self._hold_reason[i] = None

    def check_geofence(self, now: float, pos: np.ndarray, usable: np.ndarray,
                       observed_at: Sequence[float] | None = None) -> None:
        lim = self.limits
        inside = inside_geofence(pos, lim.geofence_low, lim.geofence_high)
        with self._lock:
            for i in range(len(self.names)):
                if not usable[i] or inside[i] or self.status[i] not in AIRBORNE:
                    continue
                p = ", ".join(f"{v:.2f}" for v in pos[i])
                obs = None if observed_at is None else observed_at[i]
                if i == self.leader:
                    self.event(now, "geofence", i, "land_all", f"leader at [{p}]", obs)
                    self.request_land_all(now, "leader_lost", "the leader left the geofence")
                else:
                    self.event(now, "geofence", i, "land", f"at [{p}]", obs)
                    self._land(i)

    def check_links(self, now: float, alive: Sequence[bool | None]) -> None:
        """``alive[i]``: ``link.is_alive()``, None when not checked (dry run, on the ground)."""
        lim = self.limits
        with self._lock:
            for i, a in enumerate(alive):
                if a is None or a:
                    self._link_dead_since[i] = None
                    continue
                if self._link_dead_since[i] is None:
                    self._link_dead_since[i] = now
                dead_for = now - self._link_dead_since[i]
                if not self._link_lost[i] and dead_for > lim.link_timeout \
                        and self.status[i] in AIRBORNE:
                    self._link_lost[i] = True
                    observed = self._link_dead_since[i] + lim.link_timeout
                    if self.hold_all_since is None and not self.landing_all:
                        self.hold_all_since = now
                        self.hold_all_reason = f"link_lost:{self.names[i]}"
                    self.event(now, "link_lost", i, "hold_all",
                                f"no answer for {dead_for:.2f} s", observed)
            if (self.hold_all_since is not None and not self.landing_all
                    and now - self.hold_all_since >= lim.hover_then_land_after):
                self.request_land_all(now, "hold_timeout", f"{self.hold_all_reason}, held "
                                      f"{now - self.hold_all_since:.2f} s",
                                      self.hold_all_since + lim.hover_then_land_after)

    def check_battery(self, now: float, battery: Sequence[int | None]) -> None:
        with self._lock:
            for i, b in enumerate(battery):
                if b is not None and b < self.limits.battery_land and self.airborne(i) \
                        and not self.landing_all:
                    self.event(now, "battery_low", i, "land_all",
                                f"{b}% < {self.limits.battery_land}%")
                    self.request_land_all(now, "battery_low", f"{self.names[i]} at {b}%")

    def preflight_battery(self, now: float, battery: Sequence[int | None]) -> bool:
        """True when every drone's battery is known and >= ``battery_min``."""
        ok = True
        for i, b in enumerate(battery):
            if b is None:
                self.event(now, "battery_unknown", i, "abort", "battery could not be read")
                ok = False
            elif b < self.limits.battery_min:
                self.event(now, "battery_low_preflight", i, "abort",
                            f"{b}% < battery_min {self.limits.battery_min}%")
                ok = False
        return ok
