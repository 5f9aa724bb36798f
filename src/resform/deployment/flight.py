"""The formation flight runtime behind ``resform fly``: the state machine that turns motion
capture into drone commands, phase by phase, at a fixed rate.

One fixed-rate loop (``rates.control_hz``, 30 Hz by default) on the centre computer, as in
the paper's real flight (section IV.E). Each tick:

1. read the latest poses from the :class:`~resform.deployment.pose.PoseSource` (OptiTrack
   over NatNet, or a simulated source) into a
   :class:`~resform.deployment.formation.PoseTracker` (usable: valid and younger than
   ``limits.mocap_timeout``; velocity estimate);
2. safety checks (:class:`~resform.deployment.safety.SafetyMonitor`): stale/invalid poses,
   geofence, link liveness, battery, user requests;
3. the world velocity commands: position hold in ``hover``, the
   :class:`~resform.deployment.formation.FormationController` (leader law + followers'
   policy) in ``mission``; per-axis clip to ``limits.v_max``; heading hold
   ``yaw_rate = -yaw_kp wrap(yaw - yaw_0)``;
4. to every drone whose pose is usable its mocap pose
   (:meth:`~resform.deployment.links.DroneLink.send_mocap_pose`), then to every commanded
   drone its world velocity, yaw rate and mocap heading
   (:meth:`~resform.deployment.links.DroneLink.send_velocity_world`; each link converts to
   its own frame);
5. one log record (``resform.deployment.flight_log``).

Phases: ``connect`` (mocap, links; built by :class:`~resform.deployment.hardware.Hardware`),
``preflight`` (battery floor, every pose valid and in the geofence), ``takeoff`` (all at
once, blocking calls in worker threads while the loop keeps monitoring), ``hover`` (position
hold at the take-off spot, ``limits.takeoff_height`` above the floor, for
``hover_settle_s``), ``mission`` (``mission.duration`` s of formation flight), ``land``
(all, in worker threads; a drone also counts as down when the mocap sees it on the floor and
still). ``dry_run`` runs every phase's computation -- poses, observations, policy, safety,
logging -- as if the drones flew, but creates no drone link and sends nothing (no
``command``, no take-off, no ``rc``).

Time is ``time.monotonic()`` throughout: the pose stamps of both sources, the links'
liveness and the loop's sleep use it, so the runtime takes no clock of its own.

Use :func:`fly` (or :class:`FlightRuntime` to reach the running flight from another thread,
e.g. :meth:`FlightRuntime.request_land`).
"""

from __future__ import annotations

import contextlib
import logging
import math
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from resform.deployment.errors import FlightError
from resform.deployment.flight_config import FlightConfig, checked_duration
from resform.deployment.flight_log import FlightLogWriter
from resform.deployment.formation import FormationController, LeaderReference, PoseTracker
from resform.deployment.hardware import Hardware
from resform.deployment.links import DroneLink, LinkError
from resform.deployment.policy import LawPolicy, OnnxPolicy, load_flight_policy
from resform.deployment.pose import MocapError, PoseProvider, PoseSource, world_to_body, wrap_angle
from resform.deployment.safety import DroneStatus, SafetyEvent, SafetyMonitor, clip_velocity

__all__ = ["FlightError", "FlightResult", "FlightRuntime", "fly"]

logger = logging.getLogger(__name__)


class _Abort(Exception):
    """Internal: stop before take-off (connect / preflight failure)."""


@dataclass
class FlightResult:
    """How a flight ended. ``reason``: completed | landed:<kind> | emergency:<kind> |
    aborted:<kind> | error:<type>. ``formation_error``: per follower name, ``mean`` and
    ``max`` over the mission ticks (m)."""

    reason: str
    log_path: Path
    events: list[SafetyEvent] = field(default_factory=list)
    phases: list[tuple[float, str]] = field(default_factory=list)
    ticks: int = 0
    overruns: int = 0
    mission_time: float = 0.0
    formation_error: dict[str, dict[str, float]] = field(default_factory=dict)
    status: list[str] = field(default_factory=list)


class FlightRuntime:
    """One flight. See the module docstring; ``run()`` blocks until every drone is down.

    Hardware can be injected (tests): ``pose_source`` (started and stopped by the runtime
    unless it is already running), ``links`` (name -> :class:`DroneLink`, not closed by the
    runtime), ``swarm`` (a shared ``TelloSwarmSocket`` for links built from the config, not
    closed), ``pose_providers`` (rigid-body name -> provider, for ``mocap.kind =
    "simulated"``), ``policy`` (an :class:`OnnxPolicy` or a :class:`LawPolicy`; by default
    the one ``cfg.policy.source`` names).
    """

    def __init__(self, cfg: FlightConfig, *, dry_run: bool = False,
                 duration: float | None = None, pose_source: PoseSource | None = None,
                 links: Mapping[str, DroneLink] | None = None, swarm: Any = None,
                 pose_providers: Mapping[str, PoseProvider] | None = None,
                 policy: OnnxPolicy | LawPolicy | None = None, log_path: str | Path | None = None,
                 install_signal_handlers: bool = False, read_stdin: bool = False) -> None:
        if duration is not None:  # the rule of mission.duration
            cfg = cfg.with_(duration=checked_duration(duration))
        self.cfg = cfg
        self.dry_run = dry_run
        self.names = cfg.names
        self.n = cfg.n_drones
        self._install_signals = install_signal_handlers
        self._read_stdin = read_stdin
        self._given_source = pose_source
        self._given_links = dict(links) if links is not None else None
        self.hardware = Hardware(cfg, swarm=swarm, pose_providers=pose_providers)
        if policy is None:
            policy = load_flight_policy(cfg)
        self.policy = policy
        self.controller = FormationController(cfg, policy)
        self.log_path = Path(log_path) if log_path is not None else self._default_log_path()
        self.safety = SafetyMonitor(self.names, cfg.limits, on_event=self._on_event)
        self.links: dict[str, DroneLink] = {}
        self.fakes = self.hardware.fakes
        self.mocap: PoseSource | None = None
        self._log: FlightLogWriter | None = None
        self._phases: list[tuple[float, str]] = []
        self.phase = "init"
        self._workers: dict[int, threading.Thread] = {}
        self._takeoff_ok: dict[int, bool] = {}
        # per-drone state
        n = self.n
        self.poses = PoseTracker([d.rigid_body for d in cfg.drones], cfg.limits.mocap_timeout,
                                 cfg.control.velocity_filter_tau)
        # the tracker's arrays (updated in place), under the names the tick reads
        self.estimator = self.poses.estimator
        self.pos, self.yaw, self.usable = self.poses.pos, self.poses.yaw, self.poses.usable
        self.ground_z = np.zeros(n)
        self.yaw_hold = np.zeros(n)
        self.hold_target = np.full((n, 3), np.nan)
        self._offsets = np.asarray(cfg.offsets_all, dtype=float)[1:]
        self.last_cmd = np.zeros((n, 3))
        self._still_since: list[float | None] = [None] * n
        # tabulated now, not at mission start
        self.reference = LeaderReference(cfg.trajectory, np.zeros(3), cfg.duration)
        self.mission_time = 0.0
        self._last_tick_t: float | None = None
        self._next_battery = 0.0
        self.ticks = 0
        self.overruns = 0
        self.tick_compute_s = math.nan
        self._sigints = 0  # Ctrl-C count (the signal handler only counts)
        self._sigint_level = 0  # acted on: 1 land requested, 2 emergency requested
        self._send_failed: set[int] = set()
        self._err_sum = np.zeros(n - 1)
        self._err_max = np.zeros(n - 1)
        self._err_n = np.zeros(n - 1)

    # -- public control --------------------------------------------------------------------------

    def request_land(self, reason: str = "user_land") -> None:
        """Land every drone (thread-safe; acted on at the next tick)."""
        self.safety.request_land_all(time.monotonic(), reason, "requested")

    def request_emergency(self, reason: str = "user_emergency") -> None:
        """Motors off on every drone now (thread-safe, non-blocking)."""
        self.safety.request_emergency(time.monotonic(), reason)
        self._emergency_links()

    # -- setup -----------------------------------------------------------------------------------

    def _default_log_path(self) -> Path:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        p = Path(self.cfg.log.format(name=self.cfg.name, time=stamp))
        k = 1
        base = p
        while p.exists():
            p = base.with_name(f"{base.stem}-{k}{base.suffix}")
            k += 1
        return p

    def _on_event(self, ev: SafetyEvent) -> None:
        level = logging.INFO if ev.action in ("none", "resume") else logging.WARNING
        logger.log(level, "safety %s %s -> %s (%s)", ev.kind, ev.drone or "all", ev.action,
                   ev.detail)
        if self._log is not None:
            self._log.event(ev.as_dict())

    def _info(self, kind: str, drone: int | None, detail: str = "") -> None:
        """A logged, non-safety event (landed, takeoff done, ...)."""
        self._on_event(SafetyEvent(time.monotonic(), kind, None if drone is None
                                   else self.names[drone], "none", detail))

    def _set_phase(self, phase: str) -> None:
        t = time.monotonic()
        self.phase = phase
        self._phases.append((t, phase))
        logger.info("phase %s (t=%.3f)", phase, t)
        if self._log is not None:
            self._log.phase(t, phase)

    def _make_links(self) -> None:
        if self._given_links is not None:
            missing = [nm for nm in self.names if nm not in self._given_links]
            if missing:
                raise FlightError(f"no link given for {missing}")
            self.links = {nm: self._given_links[nm] for nm in self.names}
            return
        self.links = {d.name: self.hardware.link(d) for d in self.cfg.drones}

    def _make_mocap(self) -> None:
        if self._given_source is not None:  # started here (idempotent), never stopped here
            self.mocap = self._given_source
            self.mocap.start()
            return
        self.mocap = self.hardware.pose_source()

    # -- the flight ------------------------------------------------------------------------------

    def run(self) -> FlightResult:
        self._log = FlightLogWriter(self.log_path)
        c = self.cfg
        self._log.header(
            name=c.name, t0=time.monotonic(), dry_run=self.dry_run, drones=self.names,
            roles=[d.role for d in c.drones], rigid_bodies=[d.rigid_body for d in c.drones],
            offsets_all=[list(o) for o in c.offsets_all],
            attackers=[{"position": list(a.position), "range": a.range,
                        "targets": None if a.targets is None else list(a.targets)}
                       for a in c.attackers],
            control_hz=c.control.control_hz, duration=c.duration,
            limits={k: getattr(c.limits, k) for k in c.limits.__dataclass_fields__},
            policy={"path": str(self.policy.path), "metadata": self.policy.metadata},
            config=c.raw)
        reason = "completed"
        old_handler = None
        stdin_thread = None
        try:
            if self._install_signals and threading.current_thread() is threading.main_thread():
                old_handler = signal.signal(signal.SIGINT, self._sigint)
            if self._read_stdin:
                stdin_thread = threading.Thread(target=self._stdin_loop, name="flight-keys",
                                                daemon=True)
                stdin_thread.start()
            try:
                self._set_phase("connect")
                self._connect()
                self._set_phase("preflight")
                self._preflight()
                if self.dry_run:
                    for i in range(self.n):
                        self.safety.set_status(i, DroneStatus.FLYING)
                    self._info("takeoff_skipped", None, "dry run: nothing is sent")
                else:
                    self._set_phase("takeoff")
                    self._start_takeoff()
                    self._loop("takeoff", self._takeoff_done)
                if not self._stopping():
                    self._set_phase("hover")
                    self._enter_hover()
                    t_end = time.monotonic() + c.limits.hover_settle_s
                    self._loop("hover", lambda: time.monotonic() >= t_end)
                if not self._stopping():
                    self._set_phase("mission")
                    self._enter_mission()
                    self._loop("mission", lambda: self.mission_time >= c.duration)
            except _Abort as exc:
                reason = f"aborted:{exc}"
            except KeyboardInterrupt:  # no SIGINT handler installed: still land everyone
                self.safety.request_land_all(time.monotonic(), "keyboard_interrupt")
            except Exception as exc:  # noqa: BLE001 - never crash with drones in the air
                reason = f"error:{type(exc).__name__}"
                self._on_event(SafetyEvent(time.monotonic(), "runtime_error", None, "land_all",
                                           "".join(traceback.format_exception_only(exc))
                                           .strip()))
                logger.exception("flight runtime error")
            if self.safety.emergency:
                reason = f"emergency:{self.safety.emergency_reason}"
            elif self.safety.landing_all and reason == "completed":
                reason = f"landed:{self.safety.land_all_reason}"
            try:
                if not self.safety.emergency and any(self.safety.airborne(i)
                                                     for i in range(self.n)):
                    self.safety.request_land_all(time.monotonic(), "mission_complete"
                                                 if reason == "completed" else "shutdown")
                if any(s in (DroneStatus.LANDING,) for s in self.safety.status):
                    self._set_phase("land")
                    t_end = time.monotonic() + c.limits.land_timeout
                    self._loop("land", lambda: self._all_down() or time.monotonic() >= t_end)
                    if not self._all_down():
                        self._info("land_timeout", None, "not every drone reported down")
            except Exception as exc:  # noqa: BLE001
                logger.exception("error while landing")
                self._on_event(SafetyEvent(time.monotonic(), "runtime_error", None, "land_all",
                                           repr(exc)))
                self._land_everything_blocking()
        finally:
            if old_handler is not None:
                signal.signal(signal.SIGINT, old_handler)
            self._set_phase("done")
            result = self._result(reason)
            self._log.summary(reason=reason, ticks=self.ticks, overruns=self.overruns,
                              mission_time=self.mission_time,
                              formation_error=result.formation_error, status=result.status)
            self._close()
            self._log.close()
        return result

    def _result(self, reason: str) -> FlightResult:
        fe = {}
        for k, d in enumerate(self.cfg.followers):
            if self._err_n[k] > 0:
                fe[d.name] = {"mean": float(self._err_sum[k] / self._err_n[k]),
                              "max": float(self._err_max[k])}
        return FlightResult(reason, self.log_path, list(self.safety.events), list(self._phases),
                            self.ticks, self.overruns, self.mission_time, fe,
                            [s.value for s in self.safety.status])

    def _close(self) -> None:
        self.hardware.close()

    def _stopping(self) -> bool:
        return self.safety.landing_all or self.safety.emergency

    # -- phases ----------------------------------------------------------------------------------

    def _connect(self) -> None:
        if self._given_links is None:
            self.hardware.start_fakes(self.cfg.drones)
        try:
            self._make_mocap()
            assert self.mocap is not None
            self.mocap.wait_for([d.rigid_body for d in self.cfg.drones],
                                timeout=self.cfg.mocap.connect_timeout, require_valid=False)
        except MocapError as exc:
            self._on_event(SafetyEvent(time.monotonic(), "mocap_connect_failed", None, "abort",
                                       str(exc)))
            raise _Abort("mocap_connect_failed") from exc
        if self.dry_run:
            return
        self._make_links()
        for nm, link in self.links.items():
            try:
                link.connect(timeout=self.cfg.limits.connect_timeout)
            except LinkError as exc:
                self._on_event(SafetyEvent(time.monotonic(), "connect_failed", nm, "abort",
                                           str(exc)))
                raise _Abort("connect_failed") from exc

    def _preflight(self) -> None:
        now = time.monotonic()
        if not self.dry_run:
            battery = [self.links[nm].battery(query=True) for nm in self.names]
            self._info("battery", None, ", ".join(f"{nm} {b}%" for nm, b in
                                                  zip(self.names, battery, strict=True)))
            if not self.safety.preflight_battery(time.monotonic(), battery):
                raise _Abort("battery")
        self._read_poses(time.monotonic())
        bad = [self.names[i] for i in range(self.n) if not self.usable[i]]
        if bad:
            self._on_event(SafetyEvent(now, "preflight_pose", None, "abort",
                                       f"no valid pose for {bad}"))
            raise _Abort("preflight_pose")
        lim = self.cfg.limits
        for i in range(self.n):
            p = self.pos[i]
            if not (np.all(p >= lim.geofence_low) and np.all(p <= lim.geofence_high)):
                self._on_event(SafetyEvent(now, "preflight_geofence", self.names[i], "abort",
                                           f"at {np.round(p, 2).tolist()}"))
                raise _Abort("preflight_geofence")
        self.ground_z = self.pos[:, 2].copy()
        self.yaw_hold = self.yaw.copy()

    def _start_takeoff(self) -> None:
        for i in range(self.n):
            self.safety.set_status(i, DroneStatus.TAKING_OFF)
            th = threading.Thread(target=self._takeoff_worker, args=(i,),
                                  name=f"takeoff-{self.names[i]}", daemon=True)
            self._workers[i] = th
            th.start()

    def _takeoff_worker(self, i: int) -> None:
        try:
            self.links[self.names[i]].takeoff()
        except LinkError as exc:
            self._takeoff_ok[i] = False
            self.safety.event(time.monotonic(), "takeoff_failed", i, "land_all", str(exc))
            self.safety.request_land_all(time.monotonic(), "takeoff_failed", self.names[i])
            return
        if self.safety.status[i] == DroneStatus.TAKING_OFF:
            self.safety.set_status(i, DroneStatus.FLYING)
        self._takeoff_ok[i] = True
        self._info("takeoff_done", i)

    def _takeoff_done(self) -> bool:
        return len(self._takeoff_ok) == self.n

    def _enter_hover(self) -> None:
        for i in range(self.n):
            p = self.pos[i]
            self.hold_target[i] = (p[0], p[1], self.ground_z[i] + self.cfg.limits.takeoff_height)

    def _enter_mission(self) -> None:
        self.reference.origin = self.hold_target[0].copy()
        self.mission_time = 0.0
        self._last_tick_t = None

    def _all_down(self) -> bool:
        return all(s in (DroneStatus.LANDED, DroneStatus.GROUND, DroneStatus.EMERGENCY)
                   for s in self.safety.status)

    # -- workers ---------------------------------------------------------------------------------

    def _dispatch_landings(self) -> None:
        for i in self.safety.pop_land_requests():
            if self.dry_run:
                self.safety.landed(i)
                self._info("landed", i, "dry run")
                continue
            th = threading.Thread(target=self._land_worker, args=(i,),
                                  name=f"land-{self.names[i]}", daemon=True)
            th.start()

    def _land_worker(self, i: int) -> None:
        link = self.links[self.names[i]]
        try:
            link.land()
        except LinkError as exc:
            self._on_event(SafetyEvent(time.monotonic(), "land_failed", self.names[i], "none",
                                       str(exc)))
            return
        if self.safety.status[i] == DroneStatus.LANDING:
            self.safety.landed(i)
            self._info("landed", i, "land acknowledged")

    def _land_everything_blocking(self) -> None:
        for i, nm in enumerate(self.names):
            if nm in self.links and self.safety.status[i] not in (DroneStatus.LANDED,
                                                                  DroneStatus.GROUND):
                with contextlib.suppress(Exception):
                    self.links[nm].land()

    def _emergency_links(self) -> None:
        for link in self.links.values():
            with contextlib.suppress(Exception):
                link.emergency()

    def _sigint(self, signum: int, frame: Any) -> None:
        """First Ctrl-C: land all; a second one: emergency (motors off).

        Only counts: Python runs a handler in the main thread between two bytecodes, possibly
        while that thread holds a lock (the flight log's, mid-record), so acting here could
        deadlock on it. The control loop acts on the count before its next tick
        (:meth:`_handle_sigints`, within one control period)."""
        self._sigints += 1

    def _handle_sigints(self) -> None:
        """Act on the Ctrl-C count once per level: 1 lands all, 2 is the emergency."""
        n = self._sigints
        if n >= 2 and self._sigint_level < 2:
            self._sigint_level = 2
            self.request_emergency("sigint_twice")
        elif n == 1 and self._sigint_level < 1:
            self._sigint_level = 1
            self.request_land("sigint")

    def _stdin_loop(self) -> None:
        print("flight: type 'l' + Enter to land all, 'e' + Enter for EMERGENCY (motors off)",
              file=sys.stderr)
        for line in sys.stdin:
            key = line.strip().lower()
            if key == "l":
                self.request_land("user_land")
            elif key == "e":
                self.request_emergency("user_emergency")
            if self.phase == "done":
                return

    # -- the loop --------------------------------------------------------------------------------

    def _loop(self, phase: str, done: Callable[[], bool]) -> None:
        period = 1.0 / self.cfg.control.control_hz
        next_t = time.monotonic()
        while True:
            self._handle_sigints()
            if self.safety.emergency:
                self._emergency_links()
                return
            if phase != "land" and self._stopping():
                return
            if done():
                return
            start = time.monotonic()
            try:
                self._tick(phase, start)
            except Exception as exc:  # noqa: BLE001 - the loop never dies; land instead
                logger.exception("tick failed")
                if not self.safety.landing_all:
                    self.safety.request_land_all(time.monotonic(), "runtime_error", repr(exc))
                    self._hold_all_links()
                    self._dispatch_landings()
                if phase != "land":
                    return
            next_t += period
            now = time.monotonic()
            if now > next_t:
                self.overruns += 1
                next_t = now
            else:
                time.sleep(next_t - now)

    def _hold_all_links(self) -> None:
        for i, nm in enumerate(self.names):
            if nm in self.links and self.safety.airborne(i):
                with contextlib.suppress(Exception):
                    self.links[nm].hold()

    def _read_poses(self, now: float) -> list[tuple[str, float] | None]:
        """Update pos/yaw/usable/velocity from the pose source; return per-drone faults."""
        assert self.mocap is not None
        return self.poses.update(self.mocap.latest(), now)

    def _tick(self, phase: str, now: float) -> None:
        c = self.cfg
        lim = c.limits
        n = self.n
        t_start = time.perf_counter()
        faults = self._read_poses(now)
        safety = self.safety
        safety.check_poses(now, faults)
        safety.check_geofence(now, self.pos, self.usable,
                              observed_at=list(self.poses.last_good_t))
        if not self.dry_run:
            alive: list[bool | None] = [
                self.links[nm].is_alive() if safety.airborne(i) else None
                for i, nm in enumerate(self.names)]
            safety.check_links(now, alive)
            if now >= self._next_battery:
                self._next_battery = now + 1.0
                safety.check_battery(now, [self.links[nm].battery(query=False)
                                           if safety.airborne(i) else None
                                           for i, nm in enumerate(self.names)])
        self._detect_landed(now)
        self._dispatch_landings()
        if safety.emergency:
            self._emergency_links()
            return

        # -- commands (world frame) --
        vel = self.estimator.vel if c.policy.velocity == "mocap" else self.last_cmd
        modes = [safety.command_mode(i) for i in range(n)]
        cmd = np.zeros((n, 3))
        ref_p = None
        out = None
        if phase == "hover":
            for i in range(n):
                if modes[i] == "fly":
                    cmd[i] = c.control.hold_kp * (self.hold_target[i] - self.pos[i])
        elif phase == "mission":
            paused = safety.formation_paused
            if self._last_tick_t is not None and not paused:
                self.mission_time += now - self._last_tick_t
            self._last_tick_t = now
            ref_p, ref_v, ref_a = self.reference(self.mission_time)
            out = self.controller.step(self.pos, vel, self.usable, ref_p, ref_v, ref_a)
            cmd[:] = out.cmd  # a non-finite action is already a zero command here
            broken = ~np.isfinite(out.action[:, :3]).all(axis=1)
            if broken.any():  # a diverged policy cannot hold a formation: land everyone
                safety.request_land_all(
                    now, "policy_output", "non-finite policy action for "
                    + ", ".join(self.names[1 + i] for i in np.flatnonzero(broken)))
            if paused:
                modes = ["hold" if m == "fly" else m for m in modes]
        elif phase in ("takeoff", "land"):
            modes = ["hold" if m == "fly" else m for m in modes]
        cmd = clip_velocity(cmd, lim.v_max)
        flying = np.array([m == "fly" for m in modes])
        dyaw = wrap_angle(np.nan_to_num(self.yaw - self.yaw_hold))
        yaw_rate = np.where(flying, np.clip(-c.control.yaw_kp * dyaw, -lim.yaw_rate_max,
                                            lim.yaw_rate_max), 0.0)
        cmd[~flying] = 0.0
        # logged: the command in each drone's FLU body frame at its mocap heading
        body = world_to_body(cmd, self.yaw)

        # -- send --
        #: seconds from reading the poses to the commands being ready (benchmarks)
        self.tick_compute_s = time.perf_counter() - t_start
        sent: list[list[float] | None] = [None] * n
        for i, nm in enumerate(self.names):
            if not self.dry_run and self.usable[i]:
                self.links[nm].send_mocap_pose(tuple(self.pos[i].tolist()), float(self.yaw[i]))
            if modes[i] == "none":
                continue
            sent[i] = [float(body[i, 0]), float(body[i, 1]), float(body[i, 2]),
                       float(yaw_rate[i])]
            if self.dry_run:
                continue
            try:
                self.links[nm].send_velocity_world(tuple(cmd[i].tolist()), float(yaw_rate[i]),
                                                   float(self.yaw[i]))
            except LinkError as exc:
                if i not in self._send_failed:
                    self._send_failed.add(i)
                    self._on_event(SafetyEvent(now, "send_failed", nm, "none", str(exc)))
        self.last_cmd = cmd

        # -- log --
        err = np.linalg.norm(self.pos[1:] - self.pos[0] - self._offsets, axis=1)
        err = np.where(self.usable[1:] & self.usable[0], err, np.nan)
        if phase == "mission":
            ok = np.isfinite(err)
            self._err_sum[ok] += err[ok]
            self._err_n[ok] += 1
            self._err_max[ok] = np.maximum(self._err_max[ok], err[ok])
        attacked = out.attacked if out is not None else self.controller.attacked(self.pos)
        assert self._log is not None
        self._log.tick(
            t=now, phase=phase, mt=self.mission_time if phase == "mission" else None,
            pos=self.pos, yaw=self.yaw, fresh=self.usable, vel=vel, cmd=cmd, body=sent,
            mode=modes, status=[s.value for s in safety.status],
            link_up=~attacked, attacked=attacked, err=err, ref=ref_p)
        self.ticks += 1

    def _detect_landed(self, now: float) -> None:
        """A landing drone seen on the floor (within 10 cm of its take-off z) and still
        (< 0.1 m/s) for 0.5 s counts as down, even if its ``land`` was never answered."""
        for i in range(self.n):
            if self.safety.status[i] != DroneStatus.LANDING or not self.usable[i]:
                self._still_since[i] = None
                continue
            low = self.pos[i, 2] - self.ground_z[i] < 0.1
            still = float(np.linalg.norm(self.estimator.vel[i])) < 0.1
            if low and still:
                if self._still_since[i] is None:
                    self._still_since[i] = now
                elif now - self._still_since[i] >= 0.5:
                    self.safety.landed(i)
                    self._info("landed", i, "seen on the floor by the mocap")
            else:
                self._still_since[i] = None



def fly(cfg: FlightConfig, **kwargs: Any) -> FlightResult:
    """Run one flight (see :class:`FlightRuntime` for the keyword arguments)."""
    return FlightRuntime(cfg, **kwargs).run()

