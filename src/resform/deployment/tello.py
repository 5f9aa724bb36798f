"""DJI Tello / RoboMaster TT link: :class:`TelloLink`, one drone's :class:`DroneLink` over the
Tello SDK 2.0 text protocol (:mod:`resform.deployment.tello_protocol`), through a socket pair
shared by the swarm (:class:`~resform.deployment.tello_swarm.TelloSwarmSocket`).

Frames
------
The runtime sends world-frame velocities with the drone's mocap heading
(:meth:`TelloLink.send_velocity_world`); the Tello's ``rc`` is a level body-frame command, so
the link rotates the world velocity into the FLU body frame with that heading
(:func:`~resform.deployment.pose.world_to_body`) and converts to rc units
(:func:`~resform.deployment.tello_protocol.velocity_to_rc`). The Tello holds its position with
its own downward camera: the mocap pose (:meth:`TelloLink.send_mocap_pose`) is not used.

Late replies
------------
Replies carry no command id, so an ``ok`` that arrives after its command timed out looks exactly
like the answer to the next command. :class:`TelloLink` defends in layers:

1. one outstanding acknowledged command per drone (a per-link lock);
2. counting: after a command timed out, the link remembers how many replies may still come
   ("orphans": attempts sent minus datagrams already received for them) and, before sending the
   next command, waits up to ``late_reply_grace`` seconds for them and discards them (the Tello
   answers strictly in order, so they arrive before the next command's answer);
3. before every new command the reply queue is drained; whatever is in it is stale;
4. replies are checked against what the command can answer: an action accepts only ``ok`` or an
   error, a query (``...?``) rejects ``ok`` and must pass a validator (``battery?`` needs an
   integer 0..100). A mismatching reply is counted and ignored, not returned.

A reply arriving later than timeout + grace can still be mistaken for the next answer; layer 4
catches that whenever the two commands answer differently (action vs. query).

Malformed replies (non-UTF-8, empty, unprintable, unexpected text) never raise: they are
counted in :attr:`TelloLink.malformed_replies`, logged, and treated as no answer.

Keep-alive
----------
A Tello lands on its own after 15 s without any command. :class:`TelloLink` runs a small
watchdog thread after :meth:`TelloLink.connect`: it re-sends the current ``rc`` when nothing was
sent for ``keepalive_interval`` seconds, and sends ``rc 0 0 0 0`` (hover) when the runtime's last
non-zero velocity set-point is older than ``velocity_timeout`` (a stalled control loop must not
leave the drone flying at its last velocity).
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from resform.deployment.links import DroneLink, LinkError
from resform.deployment.pose import world_to_body
from resform.deployment.tello_protocol import (
    DEFAULT_RC_GAIN,
    DEFAULT_YAW_GAIN,
    ERROR_PREFIXES,
    RETRY_SAFE,
    TELLO_COMMAND_PORT,
    TELLO_STATE_PORT,
    Address,
    StateSample,
    decode_datagram,
    is_percent,
    normalise_ip,
    to_rc,
    velocity_to_rc,
)
from resform.deployment.tello_swarm import TelloSwarmSocket

__all__ = ["TelloError", "TelloLink", "TelloSwarmSocket", "TelloTimeout"]

logger = logging.getLogger(__name__)

_ABORT = b"\x00__resform_abort__"  # queue sentinel put by emergency(); never sent on the wire


class TelloError(LinkError):
    """A Tello answered with an error, or a command could not be completed."""

    def __init__(self, message: str, reply: str | None = None) -> None:
        super().__init__(message)
        #: the drone's reply text (e.g. ``"error Motor stop"``), ``None`` if there was none
        self.reply = reply


class TelloTimeout(TelloError, TimeoutError):
    """No valid reply arrived within the command timeout (after all retries)."""



class TelloLink(DroneLink):
    """:class:`DroneLink` to one Tello, optionally sharing a :class:`TelloSwarmSocket`.

    Parameters
    ----------
    ip, port:
        The drone's command address (port 8889 on real drones).
    swarm:
        Shared socket; when ``None`` the link creates (and on :meth:`close` closes) its own,
        bound to ``local_address:command_port`` with state on ``state_port``.
    rc_gain, yaw_gain, vz_gain:
        rc units per m/s (horizontal; vertical too unless ``vz_gain`` is given) and per rad/s.
        DJI does not document the m/s per rc unit: calibrate these per drone.
    command_timeout:
        Per-attempt reply timeout of ordinary acknowledged commands (s).
    motion_timeout:
        Reply timeout of ``takeoff`` / ``land`` (the Tello answers when the motion is done).
    retries:
        Extra attempts for retry-safe commands (``command``, ``land``, ``stream*``, queries).
    late_reply_grace:
        After a timeout, how long the next command waits for the timed-out reply to discard it.
    alive_timeout:
        :meth:`is_alive` is True if a valid reply or state packet arrived this recently (s).
    keepalive_interval:
        Re-send the current ``rc`` if nothing was sent for this long (``None``: off). Must be well
        below the Tello's 15 s auto-land timeout.
    velocity_timeout:
        Send ``rc 0 0 0 0`` if the last non-zero velocity set-point is older than this
        (``None``: off).
    """

    def __init__(
        self,
        ip: str,
        port: int = TELLO_COMMAND_PORT,
        *,
        swarm: TelloSwarmSocket | None = None,
        local_address: str = "0.0.0.0",
        command_port: int = 0,
        state_port: int | None = TELLO_STATE_PORT,
        rc_gain: float = DEFAULT_RC_GAIN,
        yaw_gain: float = DEFAULT_YAW_GAIN,
        vz_gain: float | None = None,
        command_timeout: float = 3.0,
        motion_timeout: float = 20.0,
        retries: int = 2,
        late_reply_grace: float = 1.0,
        alive_timeout: float = 1.0,
        keepalive_interval: float | None = 5.0,
        velocity_timeout: float | None = 0.5,
        name: str | None = None,
    ) -> None:
        self.address: Address = (normalise_ip(ip), int(port))
        self.name = name or f"tello@{self.address[0]}:{self.address[1]}"
        self.rc_gain = float(rc_gain)
        self.yaw_gain = float(yaw_gain)
        self.vz_gain = None if vz_gain is None else float(vz_gain)
        self.command_timeout = float(command_timeout)
        self.motion_timeout = float(motion_timeout)
        self.retries = int(retries)
        self.late_reply_grace = float(late_reply_grace)
        self.alive_timeout = float(alive_timeout)
        self.keepalive_interval = keepalive_interval
        self.velocity_timeout = velocity_timeout

        self._owns_swarm = swarm is None
        self._swarm = (
            TelloSwarmSocket(local_address, command_port, state_port) if swarm is None else swarm
        )
        try:
            self._queue = self._swarm.register(self.address)
        except Exception:
            if self._owns_swarm:
                self._swarm.close()
            raise

        self._cmd_lock = threading.Lock()  # one outstanding acknowledged command
        self._lock = threading.Lock()  # bookkeeping + every send
        self._rc: tuple[int, int, int, int] = (0, 0, 0, 0)
        self._last_send = 0.0
        self._last_setpoint = 0.0
        self._last_reply = -math.inf
        self._orphans = 0  # replies that may still arrive for timed-out commands
        self._late_until = 0.0
        self._in_flight = False
        self._connected = False
        self._closed = False
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None

        #: replies that were not UTF-8, empty, unprintable, or not a possible answer
        self.malformed_replies = 0
        #: replies discarded as belonging to an earlier (timed-out) command
        self.stale_replies = 0
        #: command attempts that got no valid reply in time
        self.timeouts = 0
        #: rc datagrams sent (set-points, holds and keep-alives)
        self.rc_sent = 0

    # -- properties ---------------------------------------------------------------------------

    @property
    def swarm(self) -> TelloSwarmSocket:
        return self._swarm

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def last_rc(self) -> tuple[int, int, int, int]:
        """The rc values most recently sent (they persist on the drone)."""
        with self._lock:
            return self._rc

    def stats(self) -> dict[str, int]:
        """Counters for logging and tests."""
        with self._lock:
            return {
                "malformed_replies": self.malformed_replies,
                "stale_replies": self.stale_replies,
                "timeouts": self.timeouts,
                "rc_sent": self.rc_sent,
            }

    # -- DroneLink ----------------------------------------------------------------------------

    def connect(self, timeout: float = 5.0) -> None:
        """Enter SDK mode (``command``), retrying about once per second until ``timeout``."""
        per_try = max(min(1.0, timeout), 1e-3)
        retries = max(0, math.ceil(timeout / per_try) - 1)
        self.command("command", timeout=per_try, retries=retries)
        self._connected = True
        self._start_watchdog()

    def takeoff(self) -> None:
        """Zero the rc sticks, then ``takeoff`` (answered when the climb is done; not retried)."""
        self.hold()
        self.command("takeoff", timeout=self.motion_timeout, retries=0)

    def land(self) -> None:
        """Zero the rc sticks, then ``land`` (retried on timeout)."""
        self.hold()
        self.command("land", timeout=self.motion_timeout)

    def emergency(self) -> None:
        """Send ``emergency`` twice, without waiting and without taking the command lock.

        Some firmware never answers ``emergency``; any ``ok`` that does come is treated as a
        late reply. A command waiting for its answer at this moment is aborted with
        :class:`TelloError` (its answer can no longer be told apart from emergency's).
        """
        now = time.monotonic()
        sent = 0
        with self._lock:
            self._rc = (0, 0, 0, 0)
            for _ in range(2):
                try:
                    self._swarm.send(b"emergency", self.address)
                    sent += 1
                except LinkError as exc:
                    logger.error("%s: emergency send failed: %s", self.name, exc)
            self._last_send = now
            self._orphans += sent + (1 if self._in_flight else 0)
            self._late_until = now + self.late_reply_grace
            in_flight = self._in_flight
        logger.warning("%s -> 'emergency' x%d (t=%.3f)", self.name, sent, now)
        if in_flight:
            with contextlib.suppress(queue.Full):
                self._queue.put_nowait((now, _ABORT))

    def send_velocity_world(self, v_enu: Sequence[float], yaw_rate: float, yaw: float) -> None:
        """World ENU m/s -> FLU body frame at heading ``yaw`` -> ``rc a b c d`` with the yaw
        rate (rad/s, +CCW); see :func:`velocity_to_rc`. A non-finite value hovers that axis."""
        body = world_to_body(np.asarray(v_enu, dtype=float)[None], np.array([yaw], dtype=float))
        forward, left, up = (float(v) for v in body[0])
        self.send_rc(*velocity_to_rc(forward, left, up, yaw_rate, self.rc_gain, self.yaw_gain,
                                     self.vz_gain))

    def send_mocap_pose(self, position: Sequence[float], yaw: float) -> None:
        """Ignored: the Tello holds its position with its own downward camera."""

    def send_rc(self, a: int, b: int, c: int, d: int) -> None:
        """Send raw ``rc a b c d`` (clipped to [-100, 100]); counts as a velocity set-point."""
        values = (to_rc(a), to_rc(b), to_rc(c), to_rc(d))
        with self._lock:
            if self._closed:
                raise LinkError(f"{self.name} is closed")
            self._last_setpoint = time.monotonic()
            self._send_rc_locked(values)

    def battery(self, query: bool) -> int | None:
        """Battery percent from a fresh state packet, else (if ``query``) from ``battery?``.

        Returns ``None`` when neither works; the query may block for up to
        ``command_timeout * (retries + 1)`` seconds.
        """
        sample = self.state()
        if sample is not None and time.monotonic() - sample.time <= self.alive_timeout:
            bat = sample.values.get("bat")
            if isinstance(bat, int) and 0 <= bat <= 100:
                return bat
        if not query:
            return None
        try:
            return int(self.command("battery?", expect=is_percent))
        except LinkError as exc:
            logger.warning("%s: battery? failed: %s", self.name, exc)
            return None

    def is_alive(self) -> bool:
        """True if a valid reply or state packet arrived within ``alive_timeout``.

        ``rc`` is never answered, so in flight this relies on the state stream; without a state
        socket call a query (e.g. :meth:`battery`) now and then.
        """
        last = self._last_reply
        sample = self.state()
        if sample is not None:
            last = max(last, sample.time)
        return time.monotonic() - last <= self.alive_timeout

    def close(self) -> None:
        """Stop the watchdog, send ``rc 0 0 0 0`` if connected, release the socket (idempotent).

        Does not land: the drone hovers and lands by itself after 15 s without commands.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        if self._watchdog is not None and threading.current_thread() is not self._watchdog:
            self._watchdog.join(timeout=2.0)
        if self._connected and not self._swarm.closed:
            with self._lock, contextlib.suppress(LinkError):
                self._send_rc_locked((0, 0, 0, 0))
        self._swarm.unregister(self.address)
        if self._owns_swarm:
            self._swarm.close()
        logger.info("%s closed (%s)", self.name, self.stats())

    # -- extras -------------------------------------------------------------------------------

    def state(self) -> StateSample | None:
        """Latest state packet from this drone's ip (``None`` if none yet / no state socket)."""
        return self._swarm.state(self.address[0])

    def command(
        self,
        text: str,
        timeout: float | None = None,
        retries: int | None = None,
        expect: Callable[[str], bool] | None = None,
    ) -> str:
        """Send an acknowledged SDK command and return its reply.

        Actions return ``"ok"``; queries (text ending in ``?``) return the value text.
        ``expect`` overrides the acceptance test for non-error replies. Raises
        :class:`TelloError` (with ``.reply``) on an error reply and :class:`TelloTimeout` when no
        acceptable reply arrives in ``timeout`` seconds per attempt. ``retries`` defaults to
        :attr:`retries` for retry-safe commands and 0 otherwise; a late reply of an earlier
        attempt of the *same* command is accepted as its answer.
        """
        text = text.strip()
        if not text or text.startswith("rc "):
            raise ValueError(f"not an acknowledged command: {text!r}")
        is_query = text.endswith("?")
        if retries is None:
            retries = self.retries if (is_query or text in RETRY_SAFE) else 0
        timeout = self.command_timeout if timeout is None else float(timeout)
        if expect is None:
            expect = (lambda r: r.lower() != "ok") if is_query else (lambda r: r.lower() == "ok")
        attempts = max(0, int(retries)) + 1
        with self._cmd_lock:
            if self._closed:
                raise LinkError(f"{self.name} is closed")
            self._settle_late_replies()
            with self._lock:
                self._in_flight = True
            answered = 0  # datagrams that arrived (valid or not) during this command
            try:
                for attempt in range(1, attempts + 1):
                    self._send_text(text, attempt)
                    reply, received = self._await_reply(text, timeout, expect)
                    answered += received
                    if reply is not None:
                        if reply.lower().startswith(ERROR_PREFIXES):
                            raise TelloError(f"{self.name}: {text!r} -> {reply!r}", reply)
                        return reply
                    with self._lock:
                        self.timeouts += 1
                    logger.warning(
                        "%s: no reply to %r within %.2fs (attempt %d/%d)",
                        self.name,
                        text,
                        timeout,
                        attempt,
                        attempts,
                    )
                with self._lock:
                    # each attempt may still be answered, unless garbage already answered it
                    self._orphans += max(0, attempts - answered)
                    self._late_until = time.monotonic() + self.late_reply_grace
                raise TelloTimeout(
                    f"{self.name}: no reply to {text!r} after {attempts} attempt(s) "
                    f"of {timeout:.2f}s"
                )
            finally:
                with self._lock:
                    self._in_flight = False

    # -- internals ----------------------------------------------------------------------------

    def _send_text(self, text: str, attempt: int = 1) -> None:
        with self._lock:
            now = time.monotonic()
            self._swarm.send(text.encode("ascii", errors="replace"), self.address)
            self._last_send = now
        logger.info("%s -> %r (attempt %d, t=%.3f)", self.name, text, attempt, now)

    def _send_rc_locked(self, values: tuple[int, int, int, int]) -> None:
        now = time.monotonic()
        a, b, c, d = values
        self._swarm.send(f"rc {a} {b} {c} {d}".encode("ascii"), self.address)
        self._rc = values
        self._last_send = now
        self.rc_sent += 1
        logger.debug("%s -> 'rc %d %d %d %d' (t=%.3f)", self.name, *values, now)

    def _decode_reply(self, raw: bytes, arrived: float) -> str | None:
        text = decode_datagram(raw)
        if text is None:
            with self._lock:
                self.malformed_replies += 1
            logger.warning("%s: malformed reply %r (t=%.3f), ignored", self.name, raw[:64], arrived)
        return text

    def _discard_stale(self, arrived: float, raw: bytes) -> None:
        if raw == _ABORT:
            return
        text = self._decode_reply(raw, arrived)
        with self._lock:
            self.stale_replies += 1
            self._orphans = max(0, self._orphans - 1)
            if text is not None:
                self._last_reply = max(self._last_reply, arrived)
        logger.info("%s: discarding stale reply %r (t=%.3f)", self.name, text or raw, arrived)

    def _settle_late_replies(self) -> None:
        """Wait (bounded) for replies of timed-out commands, discard them, then drain."""
        while True:
            with self._lock:
                orphans, until = self._orphans, self._late_until
            remaining = until - time.monotonic()
            if orphans <= 0 or remaining <= 0:
                break
            try:
                arrived, raw = self._queue.get(timeout=remaining)
            except queue.Empty:
                break
            self._discard_stale(arrived, raw)
        with self._lock:
            self._orphans = 0
        while True:
            try:
                arrived, raw = self._queue.get_nowait()
            except queue.Empty:
                break
            self._discard_stale(arrived, raw)

    def _await_reply(
        self, text: str, timeout: float, expect: Callable[[str], bool]
    ) -> tuple[str | None, int]:
        """(accepted reply or None on timeout, number of datagrams consumed)."""
        deadline = time.monotonic() + timeout
        received = 0
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None, received
            try:
                arrived, raw = self._queue.get(timeout=remaining)
            except queue.Empty:
                return None, received
            if raw == _ABORT:
                raise TelloError(f"{self.name}: {text!r} aborted by emergency")
            received += 1
            reply = self._decode_reply(raw, arrived)
            if reply is None:
                continue
            if reply.lower().startswith(ERROR_PREFIXES) or expect(reply):
                with self._lock:
                    self._last_reply = max(self._last_reply, arrived)
                logger.info("%s <- %r for %r (t=%.3f)", self.name, reply, text, arrived)
                return reply, received
            with self._lock:
                self.malformed_replies += 1
            logger.warning(
                "%s: unexpected reply %r to %r (t=%.3f), ignored", self.name, reply, text, arrived
            )

    def _start_watchdog(self) -> None:
        if self._watchdog is not None or self._closed:
            return
        periods = [p for p in (self.keepalive_interval, self.velocity_timeout) if p is not None]
        if not periods:
            return
        tick = max(0.01, min(0.1, min(periods) / 4))
        self._watchdog = threading.Thread(
            target=self._watchdog_loop, args=(tick,), name=f"{self.name}-watchdog", daemon=True
        )
        self._watchdog.start()

    def _watchdog_loop(self, tick: float) -> None:
        while not self._stop.wait(tick):
            try:
                with self._lock:
                    now = time.monotonic()
                    if (
                        self.velocity_timeout is not None
                        and self._rc != (0, 0, 0, 0)
                        and now - self._last_setpoint > self.velocity_timeout
                    ):
                        logger.warning(
                            "%s: no velocity set-point for %.2fs, holding (rc 0 0 0 0)",
                            self.name,
                            now - self._last_setpoint,
                        )
                        self._send_rc_locked((0, 0, 0, 0))
                    elif (
                        self.keepalive_interval is not None
                        and now - self._last_send >= self.keepalive_interval
                    ):
                        self._send_rc_locked(self._rc)
            except LinkError as exc:
                logger.error("%s: watchdog send failed: %s", self.name, exc)
                if self._swarm.closed:
                    return
