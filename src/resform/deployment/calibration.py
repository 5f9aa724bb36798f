"""``resform calibrate-rc``: measure one Tello's m/s per rc unit with the motion capture.

DJI does not document the speed of an rc unit, so the ``rc_gain`` of ``[tello]`` / ``[[drones]]``
is measured: :func:`calibrate_rc` flies constant ``rc`` steps and fits the gain. The drone's
link and the pose source come from :class:`~resform.deployment.hardware.Hardware`, exactly as
``resform fly`` builds them, and every control period runs the flight's
:class:`~resform.deployment.safety.SafetyMonitor` checks (poses, geofence, link, battery):
any safe action the monitor takes lands the drone and ends the calibration.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from resform.deployment.errors import FlightError
from resform.deployment.flight_config import FlightConfig
from resform.deployment.formation import PoseTracker
from resform.deployment.hardware import Hardware
from resform.deployment.pose import PoseProvider, PoseSource, world_to_body
from resform.deployment.safety import DroneStatus, SafetyMonitor, clip_velocity, inside_geofence

__all__ = ["CalibrationResult", "calibrate_rc"]

logger = logging.getLogger(__name__)


@dataclass
class CalibrationResult:
    """``samples``: (rc value, measured body-axis speed m/s) per step and direction;
    ``gain``: the least-squares rc units per m/s (through the origin); ``residual``: RMS of
    the fit (m/s)."""

    drone: str
    axis: str
    samples: list[tuple[int, float]]
    gain: float
    residual: float


_RC_AXIS = {"forward": (1, 1.0), "left": (0, -1.0), "up": (2, 1.0)}  # rc slot, sign
_BODY_AXIS = {"forward": 0, "left": 1, "up": 2}


def calibrate_rc(cfg: FlightConfig, drone: str, steps: list[int], *, step_s: float = 1.5,
                 axis: str = "forward", settle_s: float = 2.0, rate_hz: float = 30.0,
                 link: Any = None, swarm: Any = None, pose_source: PoseSource | None = None,
                 pose_providers: Mapping[str, PoseProvider] | None = None
                 ) -> CalibrationResult:
    """Fly one drone through constant ``rc`` steps and fit its m/s per rc unit.

    Connects the drone of ``cfg`` named ``drone`` and the mocap, checks the battery floor,
    takes off, holds its position for ``settle_s``, then for each value r in ``steps`` sends
    ``+r`` on ``axis`` for ``step_s`` seconds and ``-r`` for as long (back to the start),
    with a one-second position hold in between; the speed of each step is the mocap
    displacement along the drone's body axis over the second half of the step, divided by
    its duration. A safety event with an action (a stale or invalid pose, the geofence, a
    silent link, a low battery) lands the drone at once and raises :class:`FlightError`.
    Leave at least ``max(steps)/100 * v_rc100 * step_s`` metres of room along the axis
    (about 0.75 m for rc 50 at 1 m/s per 100 rc for 1.5 s).

    ``link``, ``swarm``, ``pose_source`` and ``pose_providers`` replace what the config
    would build (tests); what is built here is closed here.
    """
    if axis not in _RC_AXIS:
        raise ValueError(f"axis must be one of {sorted(_RC_AXIS)}, got {axis!r}")
    if not steps or any(not 0 < abs(r) <= 100 for r in steps):
        raise ValueError(f"rc steps must be in 1..100, got {steps}")
    # checked before anything connects or takes off
    if not 0.1 <= step_s <= 10.0:  # NaN fails too
        raise ValueError(f"--step-s (seconds per rc step) must be in 0.1..10, got {step_s!r}")
    if not 0.0 <= settle_s <= 60.0:
        raise ValueError(f"settle_s must be in 0..60 s, got {settle_s!r}")
    if not 1.0 <= rate_hz <= 1000.0:
        raise ValueError(f"rate_hz must be in 1..1000, got {rate_hz!r}")
    d = next((x for x in cfg.drones if x.name == drone), None)
    if d is None:
        raise ValueError(f"no drone named {drone!r} in the config ({cfg.names})")
    if link is None and d.link not in ("tello", "fake_tello"):
        raise ValueError(f"calibrate-rc measures a Tello's rc gain; {drone!r} is a {d.link}")
    lim = cfg.limits
    hardware = Hardware(cfg, swarm=swarm, pose_providers=pose_providers)
    try:
        if link is None:
            hardware.start_fakes([d])
            link = hardware.link(d)
        if pose_source is None:
            pose_source = hardware.pose_source()
        pose_source.start()
        pose_source.wait_for([d.rigid_body], timeout=cfg.mocap.connect_timeout)
        link.connect(timeout=lim.connect_timeout)
        samples = _fly_steps(cfg, d.name, d.rigid_body, link, pose_source, steps, step_s, axis,
                             settle_s, 1.0 / rate_hz)
    finally:
        hardware.close()
    rc = np.array([s[0] for s in samples], dtype=float)
    sp = np.array([s[1] for s in samples])
    k = float(rc @ sp / (rc @ rc))  # m/s per rc unit
    if not k > 0:
        raise FlightError(f"{drone}: the drone did not move with the rc steps ({samples})")
    resid = float(np.sqrt(np.mean((sp - k * rc) ** 2)))
    return CalibrationResult(drone, axis, samples, 1.0 / k, resid)


def _fly_steps(cfg: FlightConfig, drone: str, body: str, link: Any, source: PoseSource,
               steps: list[int], step_s: float, axis: str, settle_s: float, period: float
               ) -> list[tuple[int, float]]:
    """Take off, fly the steps under the safety monitor, land; the (rc, speed) samples."""
    lim = cfg.limits
    tracker = PoseTracker([body], lim.mocap_timeout, cfg.control.velocity_filter_tau)
    safety = SafetyMonitor([drone], lim, on_event=lambda ev: logger.warning(
        "safety %s %s -> %s (%s)", ev.kind, ev.drone, ev.action, ev.detail))
    now = time.monotonic()
    if not safety.preflight_battery(now, [link.battery(query=True)]):
        raise FlightError(f"{drone}: battery below battery_min {lim.battery_min}% (or "
                          f"unknown): {safety.events[-1].detail}")
    faults = tracker.update(source.latest(), now)
    if faults[0] is not None or not inside_geofence(tracker.pos[0], lim.geofence_low,
                                                    lim.geofence_high):
        raise FlightError(f"{drone}: no valid pose inside the geofence before take-off "
                          f"({faults[0] or tracker.pos[0].round(2).tolist()})")
    p0 = tracker.pos[0].copy()
    target = np.array([p0[0], p0[1], p0[2] + lim.takeoff_height])
    next_battery = 0.0

    def pose() -> tuple[np.ndarray, float, float]:
        """This period's pose, after the monitor's checks; a safe action lands and raises."""
        nonlocal next_battery
        now = time.monotonic()
        faults = tracker.update(source.latest(), now)
        safety.check_poses(now, faults)
        safety.check_geofence(now, tracker.pos, tracker.usable,
                              observed_at=list(tracker.last_good_t))
        safety.check_links(now, [link.is_alive()])
        if now >= next_battery:
            next_battery = now + 1.0
            safety.check_battery(now, [link.battery(query=False)])
        acted = [ev for ev in safety.events if ev.action != "none"]
        if acted:  # the caller lands the drone
            raise FlightError(f"{drone}: {acted[0].kind} -> {acted[0].action} "
                              f"({acted[0].detail}); landed")
        return tracker.pos[0].copy(), float(tracker.yaw[0]), float(tracker.last_good_t[0])

    try:  # a take-off that times out may have left the drone climbing: inside too
        link.takeoff()
        safety.set_status(0, DroneStatus.FLYING)
        samples = _steps_in_the_air(cfg, link, pose, target, steps, step_s, axis, settle_s,
                                    period)
    except BaseException:  # a safety event, an error, Ctrl-C: anything airborne lands
        try:
            link.land()
        except Exception:  # noqa: BLE001 - the first error is the one to raise
            logger.exception("%s: landing after the error failed too", drone)
        raise
    link.land()
    return samples


def _steps_in_the_air(cfg: FlightConfig, link: Any, pose: Any, target: np.ndarray,
                      steps: list[int], step_s: float, axis: str, settle_s: float,
                      period: float) -> list[tuple[int, float]]:
    """The hold, the rc steps and the holds between them, airborne (``pose()`` runs the
    safety checks each period); the (rc, speed) samples."""
    lim = cfg.limits

    def hold(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            p, yaw, _ = pose()
            v = clip_velocity(cfg.control.hold_kp * (target - p), lim.v_max)
            link.send_velocity_world(tuple(v.tolist()), 0.0, yaw)
            time.sleep(period)

    def step(rc: int) -> float:
        slot, sign = _RC_AXIS[axis]
        values = [0, 0, 0, 0]
        values[slot] = int(round(sign * rc))
        start = time.monotonic()
        mid: tuple[np.ndarray, float, float] | None = None
        last = pose()
        while time.monotonic() - start < step_s:
            link.send_rc(*values)
            last = pose()
            if mid is None and time.monotonic() - start >= step_s / 2:
                mid = last
            time.sleep(period)
        link.hold()
        if mid is None:  # a step shorter than one period: no second half to measure
            raise FlightError(f"rc step of {step_s} s is shorter than a control period")
        dt = last[2] - mid[2]
        v_world = (last[0] - mid[0]) / max(dt, 1e-3)
        return float(world_to_body(v_world[None], np.array([mid[1]]))[0, _BODY_AXIS[axis]])

    hold(settle_s)
    samples: list[tuple[int, float]] = []
    for r in steps:
        samples.append((int(r), step(r)))
        hold(1.0)
        samples.append((-int(r), step(-r)))
        hold(1.0)
    return samples
