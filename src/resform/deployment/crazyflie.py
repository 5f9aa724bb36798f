"""Bitcraze Crazyflie link over Bitcraze's ``cflib`` (radio, USB, UDP or TCP URI).

``cflib`` is an optional dependency (``pip install cflib``). It is imported lazily, in
:meth:`CrazyflieLink.connect`; without it ``connect`` raises :class:`CrazyflieError` (a
:class:`~resform.deployment.links.LinkError`) that says so. Tests inject a ``cflib``-like
object instead (``CrazyflieLink(uri, cflib=fake)``): anything with the attributes used here,
``crtp.init_drivers()``, ``crazyflie.Crazyflie(rw_cache=...)``,
``crazyflie.syncCrazyflie.SyncCrazyflie(uri, cf=...)`` and ``crazyflie.log.LogConfig``.

Calls
-----
* ``connect``: ``crtp.init_drivers()`` (once per process), ``SyncCrazyflie.open_link()``,
  ``param.set_value('commander.enHighLevel', '1')`` (deprecated and ignored by firmware from
  2023 on, where the high-level commander is always on; a missing parameter is not an error)
  and, with ``use_extpos``, ``stabilizer.estimator = 2`` (the Kalman filter: the only
  estimator that fuses an external position). One log block (``log_period_ms``, 100 ms)
  carries ``pm.vbat``; ``connect`` returns once its first packet came,
  so :meth:`battery` is known for the pre-flight check. All of it runs in a worker thread
  bounded by ``timeout``.
* ``takeoff``: with ``use_extpos``, wait for a fresh forwarded mocap pose, seed the Kalman
  filter with it (``kalman.initialX/Y/Z``, ``kalman.initialYaw``), reset it
  (``kalman.resetEstimation`` 1 then 0) and let it settle for ``estimator_settle_s``; then
  ``high_level_commander.takeoff(z_ground + takeoff_height, takeoff_duration)`` (heading
  kept where cflib supports ``yaw=None``) and wait ``takeoff_duration``. The high-level
  commander then holds the hover until the first velocity set-point.
* ``send_velocity_world``: ``commander.send_velocity_world_setpoint(vx, vy, vz, yawrate)``
  (world m/s, deg/s), see "Frames" below. Set-points are dropped (not queued) while a
  take-off or landing runs (the low-level commander would override the high-level one) and
  after an emergency. cflib's send can wait (its radio driver's queue holds one packet and a
  full queue blocks for up to 2 s), so set-points and positions go through a one-slot
  mailbox (the latest value wins) to a sender thread, and the control loop never waits on
  the radio; :meth:`CrazyflieLink.flush` waits until the mailbox is sent (tests). A
  set-point that the sender sends just after a landing or an emergency began is followed by
  a fresh ``send_notify_setpoint_stop`` or ``send_stop_setpoint``, so the last word is
  always the landing's or the emergency's.
* ``land``: ``commander.send_notify_setpoint_stop()`` (hand control back to the high-level
  commander), ``high_level_commander.land(z_ground, land_duration)``, wait, then
  ``high_level_commander.stop()`` (motors off). ``z_ground`` is the forwarded z at take-off
  (0.0 without ``use_extpos``).
* ``emergency``: ``commander.send_stop_setpoint()`` (motors off at once) and
  ``high_level_commander.stop()`` (so the high-level commander cannot take over again when
  the low-level set-point times out); never blocks, never raises.
* :meth:`battery`: ``pm.vbat`` mapped linearly for a 1-cell LiPo, 3.0 V -> 0 %, 4.2 V -> 100
  %, clipped (:func:`vbat_to_percent`). The voltage sags under load, so in flight the
  percentage reads lower than at rest: ``limits.battery_land`` (10 % ~ 3.12 V) is a
  reasonable landing voltage for a flying Crazyflie.
* :meth:`is_alive`: a log packet arrived within ``alive_timeout``.
* Keep-alive: the sender re-sends a zero-velocity set-point every ``keepalive_interval``
  once the last velocity set-point is older than ``velocity_timeout``: the firmware levels
  the drone after 0.5-1 s without set-points (depending on its version) and stops the
  motors after 2 s, so a stalled control loop would otherwise drop it.

Frames
------
The runtime sends every link a world (mocap ENU) velocity, and the Crazyflie's velocity
set-point is a world-frame one: the link sends it as it is (clipped), and the heading that
comes with it, which a body-frame vehicle needs, is not used. The Crazyflie's world frame is
the mocap's because its estimator fuses the mocap position and starts from the mocap heading
(below).

Yaw rate: ours is rad/s, counter-clockwise positive. cflib's ``yawrate`` is deg/s; releases
from 2025 on (their commander module defines ``TYPE_VELOCITY_WORLD_LEGACY``) take it
counter-clockwise positive for every firmware, older releases pass it to a firmware decoder
that negates it (clockwise positive). ``yaw_rate_sign = "auto"`` picks +1 or -1 from that
attribute; pass +1.0 or -1.0 to override.

Limits clip each world component (``v_max`` per axis) and the yaw rate (``yaw_rate_max``).

External position
-----------------
A Crazyflie without a positioning deck has no position estimate, and its velocity
controller needs one: the runtime forwards each drone's fresh motion-capture pose every tick
(:meth:`CrazyflieLink.send_mocap_pose`); the link sends its position
(``cf.extpos.send_extpos``). Only the position, not the orientation (the runtime has the yaw
only, and a quaternion with roll = pitch = 0 would be fused as a wrong attitude); the
filter's heading is aligned with the mocap at take-off through ``kalman.initialYaw``, the
forwarded yaw, instead.

Not done
--------
No arming request (a Crazyflie 2.x is auto-armed by default; a Crazyflie Brushless must be
armed first, e.g. with cfclient), no deck checks, no ``send_extpose``. Written against the
cflib 0.1.x API and tested only against an in-process fake, never on hardware.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from resform.deployment.links import URI_SCHEMES, DroneLink, LinkError, is_crazyflie_uri

__all__ = [
    "URI_SCHEMES",
    "VBAT_EMPTY",
    "VBAT_FULL",
    "CrazyflieError",
    "CrazyflieLink",
    "load_cflib",
    "vbat_to_percent",
]

logger = logging.getLogger(__name__)

#: 1-cell LiPo voltages mapped to 0 % and 100 % by :func:`vbat_to_percent`
VBAT_EMPTY = 3.0
VBAT_FULL = 4.2

_INSTALL = "pip install cflib"
_DRIVERS_LOCK = threading.Lock()
_DRIVERS_READY: list[Any] = []  # cflib modules whose drivers are initialised (strong refs)


class CrazyflieError(LinkError):
    """A Crazyflie link failed (no cflib, no answer, a failed call, a closed link)."""


def vbat_to_percent(volts: float | None) -> int | None:
    """Battery percent of a 1-cell LiPo: linear from 3.0 V (0 %) to 4.2 V (100 %), clipped.

    ``None`` (or a non-finite voltage) gives ``None``.
    """
    if volts is None:
        return None
    v = float(volts)
    if not math.isfinite(v):
        return None
    frac = (v - VBAT_EMPTY) / (VBAT_FULL - VBAT_EMPTY)
    return int(round(100.0 * min(max(frac, 0.0), 1.0)))


def load_cflib() -> Any:
    """Import cflib and the submodules this link uses; :class:`CrazyflieError` if missing."""
    try:
        import cflib
        import cflib.crazyflie
        import cflib.crazyflie.commander
        import cflib.crazyflie.log
        import cflib.crazyflie.syncCrazyflie
        import cflib.crtp
    except ImportError as exc:
        raise CrazyflieError(
            f"link = \"crazyflie\" needs Bitcraze's cflib, which is not installed ({exc}); "
            f"install it with '{_INSTALL}'") from exc
    return cflib


def _default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return str(Path(base) / "resform" / "cflib")


def _clip(v: float, limit: float) -> float:
    return min(max(v, -limit), limit)


class CrazyflieLink(DroneLink):
    """:class:`DroneLink` to one Crazyflie through cflib (see the module docstring).

    Parameters
    ----------
    uri:
        cflib URI, e.g. ``radio://0/80/2M/E7E7E7E7E7`` (one of :data:`URI_SCHEMES`).
    takeoff_height:
        Metres above the take-off spot (``limits.takeoff_height``).
    takeoff_duration, land_duration:
        Seconds the high-level commander takes; ``None``: ``max(1, height / 0.4 m/s)``.
    v_max, yaw_rate_max:
        Clip of the world velocity per axis (m/s) and of the yaw rate (rad/s).
    alive_timeout:
        :meth:`is_alive` is True while a log packet arrived this recently (s).
    name:
        For logs and errors (default ``crazyflie@URI``).
    cflib:
        A cflib-like module object (tests); ``None`` imports the real one at connect.
    rw_cache:
        cflib's TOC cache directory (``"auto"``: ``$XDG_CACHE_HOME/resform/cflib``; ``None``:
        no cache, every connect downloads the TOCs, which can take seconds over the radio).
    log_period_ms:
        Period of the ``pm.vbat`` log block.
    use_extpos:
        Forward the mocap position (:meth:`send_mocap_pose`), use the Kalman filter
        and seed it before take-off. ``False``: the Crazyflie has its own positioning (a
        Lighthouse or Loco deck, the Flow deck).
    extpos_timeout:
        How long :meth:`takeoff` waits for a forwarded position; a position older than this
        does not count as fresh.
    estimator_settle_s:
        Pause after the Kalman reset, before the take-off (positions keep flowing).
    yaw_rate_sign:
        ``"auto"`` (from the cflib version, see the module docstring), ``1.0`` or ``-1.0``.
    velocity_timeout, keepalive_interval:
        Keep-alive: re-send a zero set-point every ``keepalive_interval`` s once the last
        velocity set-point is older than ``velocity_timeout`` s (``None``: no keep-alive).
    clock:
        Monotonic clock (tests).
    """

    def __init__(
        self,
        uri: str,
        *,
        takeoff_height: float = 1.0,
        takeoff_duration: float | None = None,
        land_duration: float | None = None,
        v_max: Sequence[float] = (1.0, 1.0, 0.6),
        yaw_rate_max: float = 0.6,
        alive_timeout: float = 0.5,
        name: str | None = None,
        cflib: Any = None,
        rw_cache: str | None = "auto",
        log_period_ms: int = 100,
        use_extpos: bool = True,
        extpos_timeout: float = 2.0,
        estimator_settle_s: float = 1.0,
        yaw_rate_sign: str | float = "auto",
        velocity_timeout: float | None = 0.3,
        keepalive_interval: float = 0.1,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not is_crazyflie_uri(uri):
            raise ValueError(f"not a Crazyflie URI (expected {', '.join(URI_SCHEMES)}...): "
                             f"{uri!r}")
        if not takeoff_height > 0:
            raise ValueError(f"takeoff_height must be > 0, got {takeoff_height}")
        if len(v_max) != 3 or not all(v > 0 for v in v_max):
            raise ValueError(f"v_max must be three positive speeds, got {v_max}")
        if yaw_rate_sign not in ("auto", 1.0, -1.0):
            raise ValueError(f"yaw_rate_sign must be 'auto', 1.0 or -1.0, got {yaw_rate_sign!r}")
        self.uri = uri
        self.name = name or f"crazyflie@{uri}"
        self.takeoff_height = float(takeoff_height)
        default_duration = max(1.0, self.takeoff_height / 0.4)
        self.takeoff_duration = float(takeoff_duration or default_duration)
        self.land_duration = float(land_duration or default_duration)
        self.v_max = tuple(float(v) for v in v_max)
        self.yaw_rate_max = float(yaw_rate_max)
        self.alive_timeout = float(alive_timeout)
        self.rw_cache = _default_cache_dir() if rw_cache == "auto" else rw_cache
        self.log_period_ms = int(log_period_ms)
        self.use_extpos = bool(use_extpos)
        self.extpos_timeout = float(extpos_timeout)
        self.estimator_settle_s = float(estimator_settle_s)
        self.velocity_timeout = velocity_timeout
        self.keepalive_interval = float(keepalive_interval)
        self.clock = clock
        self._given_cflib = cflib
        self._yaw_rate_option = yaw_rate_sign
        #: +1 or -1 between our yaw rate (CCW) and cflib's ``yawrate`` (set at connect)
        self.yaw_rate_sign = 1.0 if yaw_rate_sign == "auto" else float(yaw_rate_sign)

        self._cond = threading.Condition()
        self._state = "new"  # connected | taking_off | hovering | velocity | landing |
        #                      landed | emergency | closed
        self._scf: Any = None
        self._cf: Any = None
        self._log_conf: Any = None
        self._first_log = threading.Event()
        self._last_log = -math.inf
        self._vbat: float | None = None
        self._extpos: tuple[float, float, float] | None = None
        self._extpos_yaw = 0.0  # rad, the heading of the last forwarded pose
        self._extpos_t = -math.inf
        self._ground_z = 0.0
        self._last_setpoint = -math.inf
        self._dropped_warned = False
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._sender: threading.Thread | None = None
        self._out_setpoint: tuple[float, float, float, float] | None = None  # mailbox
        self._out_extpos: tuple[float, float, float] | None = None  # mailbox
        self._queued = 0  # mailbox puts ...
        self._done = 0  # ... and how many of them the sender has handled
        self._send_errors = 0
        #: velocity set-points sent (runtime's and keep-alive's), for logs and tests
        self.setpoints_sent = 0
        #: external positions forwarded
        self.extpos_sent = 0

    # -- properties ---------------------------------------------------------------------------

    @property
    def state(self) -> str:
        """``new``, ``connected``, ``taking_off``, ``hovering`` (high-level hold after
        take-off), ``velocity``, ``landing``, ``landed``, ``emergency`` or ``closed``."""
        return self._state

    @property
    def cf(self) -> Any:
        """The cflib ``Crazyflie`` object (``None`` before :meth:`connect`)."""
        return self._cf

    # -- DroneLink ----------------------------------------------------------------------------

    def connect(self, timeout: float = 5.0) -> None:
        """Open the link, set the parameters, start the log block and wait for its first
        packet, all within ``timeout`` seconds (else :class:`CrazyflieError`)."""
        with self._cond:
            if self._state == "closed":
                raise CrazyflieError(f"{self.name} is closed")
            if self._state != "new":
                return
        mod = self._given_cflib if self._given_cflib is not None else load_cflib()
        self._init_drivers(mod)
        if self._yaw_rate_option == "auto":
            commander = getattr(getattr(mod, "crazyflie", None), "commander", None)
            self.yaw_rate_sign = 1.0 if hasattr(commander, "TYPE_VELOCITY_WORLD_LEGACY") \
                else -1.0
        if self.rw_cache is not None:
            with contextlib.suppress(OSError):
                Path(self.rw_cache).mkdir(parents=True, exist_ok=True)
        try:
            cf = mod.crazyflie.Crazyflie(rw_cache=self.rw_cache)
            scf = mod.crazyflie.syncCrazyflie.SyncCrazyflie(self.uri, cf=cf)
        except Exception as exc:  # noqa: BLE001 - cflib raises plain Exceptions
            raise CrazyflieError(f"{self.name}: cannot create the cflib link: {exc}") from exc

        outcome: dict[str, Any] = {}
        abandoned = threading.Event()
        self._first_log.clear()

        def work() -> None:
            try:
                self._open_and_setup(mod, scf, outcome, abandoned)
                outcome["error"] = None
            except BaseException as exc:  # noqa: BLE001 - reported to connect()
                outcome["error"] = exc
            if abandoned.is_set() or outcome["error"] is not None:
                self._release(scf, outcome.get("conf"))

        worker = threading.Thread(target=work, name=f"{self.name}-connect", daemon=True)
        worker.start()
        worker.join(max(float(timeout), 0.0))
        if worker.is_alive():
            abandoned.set()
            raise CrazyflieError(f"{self.name}: no answer from {self.uri} within {timeout} s "
                                 "(radio, channel and address right? the Crazyflie on?)")
        err = outcome.get("error")
        if err is not None:
            raise CrazyflieError(f"{self.name}: connecting {self.uri} failed: {err}") from err
        with self._cond:
            closed = self._state == "closed"  # closed while connecting
            if not closed:
                self._scf, self._cf, self._log_conf = scf, scf.cf, outcome.get("conf")
                self._state = "connected"
                self._cond.notify_all()
        if closed:
            self._release(scf, outcome.get("conf"))
            raise CrazyflieError(f"{self.name} is closed")
        self._sender = threading.Thread(target=self._send_loop, daemon=True,
                                        name=f"{self.name}-send")
        self._sender.start()
        logger.info("%s connected (yaw rate sign %+g)", self.name, self.yaw_rate_sign)

    def takeoff(self) -> None:
        """Seed and reset the estimator (``use_extpos``), then the high-level take-off to
        ``takeoff_height`` above the take-off spot; returns when its duration has passed."""
        cf = self._require("taking_off", ("connected", "landed"))
        try:
            if self.use_extpos:
                pos = self._wait_for_extpos()
                if pos is None:
                    raise CrazyflieError(
                        f"{self.name}: no external position forwarded within "
                        f"{self.extpos_timeout} s (send_mocap_pose); a Crazyflie "
                        "without a positioning deck needs the mocap position to fly")
                yaw = self._extpos_yaw
                self._ground_z = pos[2]
                params = (("kalman.initialX", pos[0]), ("kalman.initialY", pos[1]),
                          ("kalman.initialZ", pos[2]),
                          ("kalman.initialYaw", yaw))
                for key, value in params:
                    cf.param.set_value(key, f"{value:.4f}")
                cf.param.set_value("kalman.resetEstimation", "1")
                self._wait_while("taking_off", 0.1)
                cf.param.set_value("kalman.resetEstimation", "0")
                if not self._wait_while("taking_off", self.estimator_settle_s):
                    raise CrazyflieError(f"{self.name}: take-off interrupted ({self._state})")
            target = self._ground_z + self.takeoff_height
            hlc = cf.high_level_commander
            try:
                hlc.takeoff(target, self.takeoff_duration, yaw=None)  # keep the heading
            except TypeError:  # cflib without the yaw argument keeps the heading anyway
                hlc.takeoff(target, self.takeoff_duration)
            if not self._wait_while("taking_off", self.takeoff_duration):
                raise CrazyflieError(f"{self.name}: take-off interrupted ({self._state})")
        except CrazyflieError:
            self._fail_takeoff()
            raise
        except Exception as exc:  # noqa: BLE001 - cflib raises plain Exceptions
            self._fail_takeoff()
            raise CrazyflieError(f"{self.name}: take-off failed: {exc}") from exc
        with self._cond:
            if self._state == "taking_off":
                self._state = "hovering"
                self._cond.notify_all()
        logger.info("%s took off to z = %.2f", self.name, target)

    def land(self) -> None:
        """Hand back to the high-level commander, land at the take-off height, stop the
        motors; returns when the landing's duration has passed."""
        with self._cond:
            st = self._state
            if st in ("connected", "landed"):
                return  # on the ground already
            if st == "landing":  # someone else is landing it: wait for that
                if not self._cond.wait_for(lambda: self._state != "landing",
                                           self.land_duration + 2.0):
                    raise CrazyflieError(f"{self.name}: landing did not finish")
                if self._state != "landed":
                    raise CrazyflieError(f"{self.name}: landing ended in {self._state}")
                return
            if st not in ("taking_off", "hovering", "velocity"):
                raise CrazyflieError(f"{self.name}: cannot land in state {st}")
            self._state = "landing"
            self._cond.notify_all()
            cf = self._cf
        try:
            cf.commander.send_notify_setpoint_stop()
            cf.high_level_commander.land(self._ground_z, self.land_duration)
        except Exception as exc:  # noqa: BLE001
            raise CrazyflieError(f"{self.name}: land failed: {exc}") from exc
        if not self._wait_while("landing", self.land_duration):
            if self._state == "closed":  # e.g. the mocap saw it down: let the landing run
                logger.info("%s closed while landing; the high-level commander finishes it "
                            "(its planner stops the motors at the end)", self.name)
                return
            raise CrazyflieError(f"{self.name}: landing interrupted ({self._state})")
        with contextlib.suppress(Exception):
            cf.high_level_commander.stop()
        with self._cond:
            if self._state == "landing":
                self._state = "landed"
                self._cond.notify_all()
        logger.info("%s landed", self.name)

    def emergency(self) -> None:
        """Stop set-point (motors off) and high-level stop; never blocks on the control
        loop, never raises. The state changes first, so no set-point follows the stop."""
        if self._cond.acquire(timeout=0.2):
            try:
                if self._state != "closed":
                    self._state = "emergency"
                self._out_setpoint = None
                self._cond.notify_all()
            finally:
                self._cond.release()
        elif self._state != "closed":  # pragma: no cover - a wedged lock: set it anyway
            self._state = "emergency"
        cf = self._cf
        if cf is not None:
            try:
                cf.commander.send_stop_setpoint()
            except Exception as exc:  # noqa: BLE001
                logger.error("%s: emergency stop set-point failed: %s", self.name, exc)
            with contextlib.suppress(Exception):
                cf.high_level_commander.stop()
        logger.warning("%s -> emergency stop", self.name)

    def send_velocity_world(self, v_enu: Sequence[float], yaw_rate: float, yaw: float) -> None:
        """World m/s (ENU, the set-point's own frame: ``yaw`` is not needed) and rad/s (+CCW)
        -> cflib m/s and deg/s, clipped, into the sender's mailbox; dropped while a take-off
        or landing runs and after an emergency. Never blocks; raises only when closed."""
        with self._cond:
            st = self._state
            if st == "closed":
                raise CrazyflieError(f"{self.name} is closed")
            if st not in ("hovering", "velocity"):
                if st in ("taking_off", "landing") and not self._dropped_warned:
                    self._dropped_warned = True
                    logger.info("%s: velocity set-points dropped while %s", self.name, st)
                return
            vals = [float(v) for v in (*v_enu, yaw_rate)]
            if not all(math.isfinite(v) for v in vals):  # hover rather than fly a NaN
                vals = [0.0, 0.0, 0.0, 0.0]
            vx, vy, vz = (_clip(v, lim) for v, lim in zip(vals[:3], self.v_max, strict=True))
            rate = _clip(vals[3], self.yaw_rate_max)
            self._state = "velocity"
            self._last_setpoint = self.clock()
            self._out_setpoint = (vx, vy, vz, self.yaw_rate_sign * math.degrees(rate))
            self._queued += 1
        self._wake.set()

    def battery(self, query: bool) -> int | None:
        """Percent from the last logged ``pm.vbat`` (:func:`vbat_to_percent`), ``None`` when
        none arrived within ``alive_timeout``. ``query`` is accepted for symmetry with the
        Tello link; the value always comes from the log stream (never blocks)."""
        with self._cond:
            if self.clock() - self._last_log > self.alive_timeout:
                return None
            return vbat_to_percent(self._vbat)

    def is_alive(self) -> bool:
        """True while a log packet arrived within ``alive_timeout``."""
        with self._cond:
            if self._state in ("new", "closed"):
                return False
            return self.clock() - self._last_log <= self.alive_timeout

    def close(self) -> None:
        """Stop the keep-alive and the log block, close the cflib link (idempotent). Does not
        land: a Crazyflie in velocity mode levels and stops its motors about 2 s later."""
        with self._cond:
            if self._state == "closed":
                return
            self._state = "closed"
            self._cond.notify_all()
            scf = self._scf
        self._stop.set()
        self._wake.set()
        if self._sender is not None and threading.current_thread() is not self._sender:
            self._sender.join(timeout=3.0)
        if scf is not None:
            closer = threading.Thread(target=self._release, args=(scf, self._log_conf),
                                      daemon=True, name=f"{self.name}-close")
            closer.start()
            closer.join(timeout=3.0)
        logger.info("%s closed (%d set-points, %d positions sent)", self.name,
                    self.setpoints_sent, self.extpos_sent)

    def send_mocap_pose(self, position: Sequence[float], yaw: float) -> None:
        """Forward a motion-capture position (m, ENU) to the Crazyflie's estimator
        (``cf.extpos.send_extpos``) and keep the heading for the take-off's
        ``kalman.initialYaw``. Fire-and-forget; ignored unless ``use_extpos``; sent only
        while connected; never raises."""
        if not self.use_extpos:
            return
        p = (float(position[0]), float(position[1]), float(position[2]))
        if not all(math.isfinite(v) for v in (*p, float(yaw))):
            return
        with self._cond:
            self._extpos = p
            self._extpos_yaw = float(yaw)
            self._extpos_t = self.clock()
            self._cond.notify_all()
            if self._cf is None or self._state in ("new", "closed"):
                return
            self._out_extpos = p
            self._queued += 1
        self._wake.set()

    def flush(self, timeout: float = 1.0) -> bool:
        """Wait until the sender has handled everything put in its mailbox so far (tests,
        diagnostics); True if it did within ``timeout``."""
        with self._cond:
            target = self._queued
            return self._cond.wait_for(lambda: self._done >= target or self._sender is None
                                       or self._state == "closed", timeout)

    # -- internals ----------------------------------------------------------------------------

    @staticmethod
    def _init_drivers(mod: Any) -> None:
        """``crtp.init_drivers()`` once per cflib module (it appends drivers on every call)."""
        with _DRIVERS_LOCK:
            if any(m is mod for m in _DRIVERS_READY):
                return
            try:
                mod.crtp.init_drivers()
            except Exception as exc:  # noqa: BLE001
                raise CrazyflieError(f"cflib.crtp.init_drivers() failed: {exc}") from exc
            _DRIVERS_READY.append(mod)

    def _open_and_setup(self, mod: Any, scf: Any, out: dict[str, Any],
                        abandoned: threading.Event) -> None:
        scf.open_link()
        cf = scf.cf
        wait_params = getattr(scf, "wait_for_params", None)
        if callable(wait_params):
            wait_params()
        try:
            cf.param.set_value("commander.enHighLevel", "1")
        except Exception as exc:  # noqa: BLE001 - gone from newer firmware (always on)
            logger.debug("%s: commander.enHighLevel not set (%s)", self.name, exc)
        if self.use_extpos:
            cf.param.set_value("stabilizer.estimator", "2")
        conf = mod.crazyflie.log.LogConfig(name="resform", period_in_ms=self.log_period_ms)
        conf.add_variable("pm.vbat", "float")
        cf.log.add_config(conf)
        conf.data_received_cb.add_callback(self._on_log)
        conf.error_cb.add_callback(self._on_log_error)
        out["conf"] = conf
        conf.start()
        while not self._first_log.wait(0.05):  # connect() gives up after its timeout
            if abandoned.is_set() or self._state == "closed":
                raise CrazyflieError("no log packet")

    @staticmethod
    def _release(scf: Any, conf: Any) -> None:
        if conf is not None:
            with contextlib.suppress(Exception):
                conf.stop()
        with contextlib.suppress(Exception):
            scf.close_link()

    def _on_log(self, timestamp: Any, data: dict, logconf: Any) -> None:
        """cflib's log callback (its receive thread)."""
        with self._cond:
            self._last_log = self.clock()
            vbat = data.get("pm.vbat")
            if vbat is not None:
                self._vbat = float(vbat)
        self._first_log.set()

    def _on_log_error(self, logconf: Any, msg: str) -> None:
        logger.error("%s: log block error: %s", self.name, msg)

    def _send_error(self, what: str, exc: Exception) -> None:
        self._send_errors += 1
        if self._send_errors <= 3 or self._send_errors % 100 == 0:
            logger.warning("%s: %s failed (%d so far): %s", self.name, what, self._send_errors,
                           exc)

    def _require(self, new_state: str, allowed: tuple[str, ...]) -> Any:
        with self._cond:
            if self._state not in allowed:
                raise CrazyflieError(f"{self.name}: cannot {new_state.replace('_', ' ')} in "
                                     f"state {self._state}")
            self._state = new_state
            self._dropped_warned = False
            self._cond.notify_all()
            return self._cf

    def _fail_takeoff(self) -> None:
        with self._cond:
            if self._state == "taking_off":  # not interrupted by land/emergency/close
                self._state = "connected"
                self._cond.notify_all()

    def _wait_while(self, state: str, seconds: float) -> bool:
        """Wait ``seconds`` unless the state leaves ``state``; True if it stayed."""
        end = time.monotonic() + max(seconds, 0.0)
        with self._cond:
            while self._state == state:
                left = end - time.monotonic()
                if left <= 0:
                    return True
                self._cond.wait(left)
            return False

    def _wait_for_extpos(self) -> tuple[float, float, float] | None:
        def fresh() -> bool:
            return self._extpos is not None and \
                self.clock() - self._extpos_t <= self.extpos_timeout
        end = time.monotonic() + self.extpos_timeout
        with self._cond:
            while not fresh() and self._state == "taking_off":
                left = end - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.05))
            return self._extpos if fresh() and self._state == "taking_off" else None

    def _send_loop(self) -> None:
        """The sender: mailbox -> cflib, plus the keep-alive (see the module docstring)."""
        while not self._stop.is_set():
            self._wake.wait(self.keepalive_interval)
            self._wake.clear()
            with self._cond:
                if self._state == "closed":
                    return
                cf, seq = self._cf, self._queued
                pos, self._out_extpos = self._out_extpos, None
                sp, self._out_setpoint = self._out_setpoint, None
                if self._state != "velocity":
                    sp = None
                elif sp is None and self.velocity_timeout is not None and \
                        self.clock() - self._last_setpoint > self.velocity_timeout:
                    sp = (0.0, 0.0, 0.0, 0.0)  # keep-alive: hover
            if pos is not None:
                try:
                    cf.extpos.send_extpos(*pos)
                    self.extpos_sent += 1
                except Exception as exc:  # noqa: BLE001 - fire-and-forget
                    self._send_error("send_extpos", exc)
            if sp is not None:
                try:
                    cf.commander.send_velocity_world_setpoint(*sp)
                    self.setpoints_sent += 1
                except Exception as exc:  # noqa: BLE001
                    self._send_error("velocity set-point", exc)
                # a landing or an emergency that began meanwhile gets the last word
                state = self._state
                with contextlib.suppress(Exception):
                    if state == "emergency":
                        cf.commander.send_stop_setpoint()
                    elif state == "landing":
                        cf.commander.send_notify_setpoint_stop()
            with self._cond:
                self._done = max(self._done, seq)
                self._cond.notify_all()
