"""A fake DJI Tello on loopback, speaking the SDK 2.0 subset the runtime uses.

:class:`FakeTello` binds one UDP socket to ``address:port`` (e.g. ``127.0.0.2:8889``; port 0
picks a free one) and runs one thread that answers commands, simulates a simple kinematic drone
and pushes a state string at ``state_rate`` Hz to ``state_port`` of whoever sent ``command``.

Supported: ``command``, ``takeoff`` (climbs ``takeoff_height`` in ``takeoff_duration``, answers
``ok`` when done), ``land`` (descends, answers when down), ``emergency`` (motors off at once),
``rc a b c d`` (no answer; body velocity ``rc/100 * max_speed`` with a first-order lag of time
constant ``velocity_tau``, yaw rate ``-d/100 * max_yaw_rate``), ``battery?``, ``streamon``,
``streamoff``. Anything else answers ``error``. Before ``command`` the fake ignores everything,
like the real drone. Without any datagram for ``auto_land_timeout`` seconds (15 s on the real
drone) a flying fake lands by itself.

Dynamics: ``dynamics = "kinematic"`` (default) is the first-order velocity lag above;
``dynamics = "quadrotor"`` flies the simulator's rigid-body model instead
(:mod:`resform.simulation.quadrotor`, ``preset`` ``"tello"`` by default; needs torch): the rc
command becomes a world velocity and yaw-rate command of its cascaded controller, the
attitude is a state and the state string reports the real pitch and roll. Take-off and
landing stay kinematic; the rigid body starts level, at hover, when take-off ends. The fake
integrates it with 2 sub-steps per 20 ms physics step instead of the simulator's 8
(a 1 m/s step response differs by at most 0.01 m/s), to keep the GIL free for the runtime.

Its pose lives in a world ENU frame (x east, y north, z up, yaw counter-clockwise from +x), so
a fake motion-capture system can read :meth:`FakeTello.pose` directly.

Fault injection (plain attributes, may be changed while running):

* ``silent``: ignore every datagram and send nothing (radio loss);
* ``malformed``: every reply and state packet is garbage (non-UTF-8, empty, unprintable, text);
* ``reply_delay``: seconds added to every reply; replies still leave in order, like the real one;
* ``drop_probability``: each incoming datagram, reply and state packet is lost with this chance.

``command_delay`` (s, default 0; a constructor argument): an ``rc`` command acts this long
after it arrives (the drone's own command latency: radio, firmware, motors), each in the
order received. It is what ``relay-ahead``'s ``control.law_latency`` predicts through.
"""

from __future__ import annotations

import collections
import logging
import math
import random
import selectors
import socket
import threading
import time
from types import TracebackType

__all__ = ["FakeTello"]

logger = logging.getLogger(__name__)

_GARBAGE = (b"\xff\xfe\xfa\x80", b"", b"\x00\x01\x02ok", b"w\xc3(t?", b"zzz garbage")

Pose = tuple[float, float, float, float]


class FakeTello:
    """Simulated Tello answering on ``address:port``; see the module docstring."""

    def __init__(
        self,
        address: str = "127.0.0.2",
        port: int = 8889,
        *,
        state_port: int = 8890,
        state_rate: float = 10.0,
        initial_pose: Pose = (0.0, 0.0, 0.0, 0.0),
        max_speed: float = 1.0,
        max_yaw_rate: float = math.radians(100.0),
        velocity_tau: float = 0.15,
        takeoff_height: float = 0.8,
        takeoff_duration: float = 1.5,
        land_speed: float = 0.8,
        auto_land_timeout: float = 15.0,
        battery: int = 87,
        physics_rate: float = 50.0,
        seed: int | None = 0,
        name: str | None = None,
        dynamics: str = "kinematic",
        preset: str = "tello",
        command_delay: float = 0.0,
    ) -> None:
        if dynamics not in ("kinematic", "quadrotor"):
            raise ValueError(f"FakeTello: dynamics must be 'kinematic' or 'quadrotor', "
                             f"got {dynamics!r}")
        self.dynamics = dynamics
        self._quad_params = None
        self._quad = None  # the rigid body's state while flying (dynamics = "quadrotor")
        if dynamics == "quadrotor":
            from dataclasses import replace

            from resform.simulation import quadrotor

            self._quad_params = replace(quadrotor.preset(preset), substeps=2)
        self.state_port = int(state_port)
        self.state_rate = float(state_rate)
        self.max_speed = float(max_speed)
        self.max_yaw_rate = float(max_yaw_rate)
        self.velocity_tau = float(velocity_tau)
        if not 0.0 <= command_delay < 10.0:
            raise ValueError(f"FakeTello: command_delay must be in [0, 10) s, "
                             f"got {command_delay!r}")
        self.command_delay = float(command_delay)
        self._rc_queue: collections.deque = collections.deque()  # (due time, rc values)
        self.takeoff_height = float(takeoff_height)
        self.takeoff_duration = float(takeoff_duration)
        self.land_speed = float(land_speed)
        self.auto_land_timeout = float(auto_land_timeout)
        self.battery = int(battery)
        self._dt = 1.0 / float(physics_rate)

        # fault-injection knobs
        self.silent = False
        self.malformed = False
        self.reply_delay = 0.0
        self.drop_probability = 0.0

        self._lock = threading.Lock()
        # one generator per stream, so drops do not depend on how the streams interleave
        self._rng_in = random.Random(seed)
        self._rng_reply = random.Random(None if seed is None else seed + 1)
        self._rng_state = random.Random(None if seed is None else seed + 2)
        x, y, z, yaw = (float(v) for v in initial_pose)
        self._ground = z
        self._pos = [x, y, z]
        self._yaw = yaw
        self._vel_body = [0.0, 0.0, 0.0]  # forward, left, up (m/s)
        self._yaw_rate = 0.0  # rad/s, +CCW
        self._rc = (0, 0, 0, 0)
        self._phase = "landed"  # landed | takeoff | flying | landing
        self._takeoff_requester: tuple[str, int] | None = None
        self._land_requester: tuple[str, int] | None = None
        self._sdk_mode = False
        self._client: tuple[str, int] | None = None  # where the last command came from
        self._last_rx = time.monotonic()
        self._motor_time = 0.0
        self._attitude = (0.0, 0.0)  # pitch, roll (rad) of the rigid body
        self._replies: collections.deque[tuple[float, bytes, tuple[str, int]]] = collections.deque()
        self._last_due = 0.0
        self._garbage_i = 0
        self._received: collections.deque[str] = collections.deque(maxlen=10_000)
        #: the largest tilt (rad) the rigid body reached (0 when kinematic)
        self.max_tilt = 0.0
        #: times the fake landed by itself after ``auto_land_timeout``
        self.auto_landings = 0

        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((address, int(port)))
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self.name = name or f"fake-tello@{self.address[0]}:{self.address[1]}"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._stopped = False

    # -- public API ---------------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        """The bound (ip, port) the fake answers from."""
        return self._sock.getsockname()

    def pose(self) -> Pose:
        """World ENU pose ``(x, y, z, yaw)`` in m and rad (yaw CCW from +x)."""
        with self._lock:
            return (self._pos[0], self._pos[1], self._pos[2], self._yaw)

    @property
    def flying(self) -> bool:
        """Motors on (taking off, flying or landing)."""
        with self._lock:
            return self._phase != "landed"

    @property
    def phase(self) -> str:
        with self._lock:
            return self._phase

    @property
    def sdk_mode(self) -> bool:
        with self._lock:
            return self._sdk_mode

    @property
    def rc(self) -> tuple[int, int, int, int]:
        """Last ``rc`` values received."""
        with self._lock:
            return self._rc

    def received(self) -> list[str]:
        """Copy of the command texts processed, oldest first (the last 10 000)."""
        with self._lock:
            return list(self._received)

    def start(self) -> FakeTello:
        """Start the server thread (once)."""
        if self._thread is not None or self._stopped:
            raise RuntimeError(f"{self.name} already started or stopped")
        with self._lock:
            self._last_rx = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()
        logger.info("%s started", self.name)
        return self

    def stop(self) -> None:
        """Stop the thread and close the socket (idempotent)."""
        if self._stopped:
            return
        self._stopped = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._sock.close()
        logger.info("%s stopped", self.name)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> FakeTello:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- server loop --------------------------------------------------------------------------

    def _run(self) -> None:
        selector = selectors.DefaultSelector()
        selector.register(self._sock, selectors.EVENT_READ)
        next_step = time.monotonic()
        next_state = next_step
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                with self._lock:
                    due = self._replies[0][0] if self._replies else math.inf
                wait = max(0.0, min(next_step, due) - now)
                for _ in selector.select(timeout=wait):
                    self._receive()
                now = time.monotonic()
                if now >= next_step:
                    self._step(self._dt)
                    next_step += self._dt
                    if next_step < now:  # fell behind (loaded CPU): do not try to catch up
                        next_step = now + self._dt
                if now >= next_state:
                    self._send_state()
                    next_state = max(next_state + 1.0 / self.state_rate, now)
                self._flush_replies(now)
        except Exception:  # pragma: no cover - a fake must never die silently
            logger.exception("%s crashed", self.name)
        finally:
            selector.close()

    def _sendto(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            self._sock.sendto(data, addr)
        except OSError as exc:
            logger.debug("%s: sendto %s failed: %s", self.name, addr, exc)

    def _lost(self, rng: random.Random) -> bool:
        return self.drop_probability > 0 and rng.random() < self.drop_probability

    def _receive(self) -> None:
        try:
            data, src = self._sock.recvfrom(2048)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            logger.debug("%s: recvfrom failed: %s", self.name, exc)
            return
        if self.silent or self._lost(self._rng_in):
            return
        try:
            text = data.decode("utf-8").strip()
        except UnicodeDecodeError:
            text = ""
        with self._lock:
            if not self._sdk_mode and text != "command":
                return  # the real Tello ignores everything before SDK mode
            self._last_rx = time.monotonic()
            self._client = src
            self._received.append(text)
            reply = self._handle_locked(text, src)
        if reply is not None:
            self._queue_reply(reply, src)

    def _handle_locked(self, text: str, src: tuple[str, int]) -> str | None:
        parts = text.split()
        cmd = parts[0] if parts else ""
        if cmd == "command" and len(parts) == 1:
            self._sdk_mode = True
            return "ok"
        if cmd == "rc":
            try:
                values = tuple(max(-100, min(100, int(p))) for p in parts[1:])
            except ValueError:
                values = ()
            if len(values) == 4:
                if self.command_delay > 0.0:
                    self._rc_queue.append((time.monotonic() + self.command_delay, values))
                else:
                    self._rc = values  # type: ignore[assignment]
            return None  # rc is never answered
        if len(parts) != 1:
            return "error"
        if cmd == "takeoff":
            if self._phase != "landed" or self.battery < 10:
                return "error"
            self._phase = "takeoff"
            self._takeoff_requester = src
            self._rc = (0, 0, 0, 0)
            self._rc_queue.clear()
            return None  # answered when the climb is done
        if cmd == "land":
            if self._phase == "landed":
                return "ok"
            self._phase = "landing"
            self._land_requester = src
            return None  # answered when down
        if cmd == "emergency":
            self._motors_off_locked()
            return "ok"
        if cmd == "battery?":
            return str(self.battery)
        if cmd in ("streamon", "streamoff"):
            return "ok"
        return "error"

    def _queue_reply(self, reply: str, dest: tuple[str, int]) -> None:
        with self._lock:
            due = max(time.monotonic() + max(0.0, self.reply_delay), self._last_due)
            self._last_due = due
            self._replies.append((due, reply.encode("utf-8"), dest))

    def _garbage(self) -> bytes:
        self._garbage_i = (self._garbage_i + 1) % len(_GARBAGE)
        return _GARBAGE[self._garbage_i]

    def _flush_replies(self, now: float) -> None:
        out: list[tuple[bytes, tuple[str, int]]] = []
        with self._lock:
            while self._replies and self._replies[0][0] <= now:
                _, data, dest = self._replies.popleft()
                if self.silent or self._lost(self._rng_reply):
                    continue
                out.append((self._garbage() if self.malformed else data, dest))
        for data, dest in out:
            self._sendto(data, dest)

    # -- simulation ---------------------------------------------------------------------------

    def _motors_off_locked(self) -> None:
        self._quad = None
        self._attitude = (0.0, 0.0)
        self._phase = "landed"
        self._pos[2] = self._ground
        self._vel_body = [0.0, 0.0, 0.0]
        self._yaw_rate = 0.0
        self._rc = (0, 0, 0, 0)
        self._rc_queue.clear()

    def _step(self, dt: float) -> None:
        pending: list[tuple[str, tuple[str, int]]] = []
        with self._lock:
            now = time.monotonic()
            while self._rc_queue and self._rc_queue[0][0] <= now:  # delayed rc commands due
                self._rc = self._rc_queue.popleft()[1]
            if self._phase != "landed":
                self._motor_time += dt
            if self._phase == "flying" and now - self._last_rx > self.auto_land_timeout:
                logger.warning("%s: no command for %.1fs, landing", self.name, now - self._last_rx)
                self._phase = "landing"
                self._land_requester = None
                self.auto_landings += 1
            if self._phase == "takeoff":
                rate = self.takeoff_height / max(self.takeoff_duration, 1e-3)
                self._pos[2] = min(self._pos[2] + rate * dt, self._ground + self.takeoff_height)
                if self._pos[2] >= self._ground + self.takeoff_height - 1e-9:
                    self._phase = "flying"
                    if self._takeoff_requester is not None:
                        pending.append(("ok", self._takeoff_requester))
                    self._takeoff_requester = None
            elif self._phase == "landing":
                self._quad = None
                self._attitude = (0.0, 0.0)
                self._vel_body = [0.0, 0.0, 0.0]
                self._yaw_rate = 0.0
                self._pos[2] = max(self._pos[2] - self.land_speed * dt, self._ground)
                if self._pos[2] <= self._ground + 1e-9:
                    self._motors_off_locked()
                    if self._land_requester is not None:
                        pending.append(("ok", self._land_requester))
                    self._land_requester = None
            elif self._phase == "flying":
                a, b, c, d = self._rc
                target = (
                    b / 100.0 * self.max_speed,  # forward
                    -a / 100.0 * self.max_speed,  # left (rc a is +right)
                    c / 100.0 * self.max_speed,  # up
                )
                target_yaw_rate = -d / 100.0 * self.max_yaw_rate  # rc d is +clockwise
                if self._quad_params is not None:
                    self._rigid_body_step_locked(target, target_yaw_rate, dt)
                else:
                    self._kinematic_step_locked(target, target_yaw_rate, dt)
        for reply, dest in pending:
            self._queue_reply(reply, dest)

    def _kinematic_step_locked(self, target: tuple[float, float, float],
                               target_yaw_rate: float, dt: float) -> None:
        alpha = 1.0 - math.exp(-dt / max(self.velocity_tau, 1e-6))
        for i in range(3):
            self._vel_body[i] += alpha * (target[i] - self._vel_body[i])
        self._yaw_rate += alpha * (target_yaw_rate - self._yaw_rate)
        fwd, left, up = self._vel_body
        cy, sy = math.cos(self._yaw), math.sin(self._yaw)
        self._pos[0] += (fwd * cy - left * sy) * dt
        self._pos[1] += (fwd * sy + left * cy) * dt
        self._pos[2] = max(self._ground, self._pos[2] + up * dt)
        self._yaw = math.remainder(self._yaw + self._yaw_rate * dt, math.tau)

    def _rigid_body_step_locked(self, target: tuple[float, float, float],
                                target_yaw_rate: float, dt: float) -> None:
        import torch

        from resform.simulation import quadrotor

        qp = self._quad_params
        if self._quad is None:  # take-off just ended: level, at rest, at hover thrust
            self._quad = quadrotor.hover_state(
                qp, torch.tensor(self._pos, dtype=torch.float64),
                torch.tensor(self._yaw, dtype=torch.float64))
        fwd, left, up = target
        cy, sy = math.cos(self._yaw), math.sin(self._yaw)
        v_cmd = torch.tensor([fwd * cy - left * sy, fwd * sy + left * cy, up],
                             dtype=torch.float64)
        with torch.no_grad():
            q = quadrotor.step_velocity(qp, self._quad, v_cmd,
                                        torch.tensor(target_yaw_rate, dtype=torch.float64), dt)
        if q.pos[2] < self._ground:  # the floor: no sinking through it
            q = q._replace(pos=torch.cat([q.pos[:2], q.pos.new_tensor([self._ground])]),
                           vel=torch.cat([q.vel[:2], q.vel.new_zeros(1)]))
        self._quad = q
        self._pos = [float(v) for v in q.pos]
        self._yaw = float(quadrotor.yaw_of(q.quat))
        vx, vy, vz = (float(v) for v in q.vel)
        cy, sy = math.cos(self._yaw), math.sin(self._yaw)
        self._vel_body = [vx * cy + vy * sy, -vx * sy + vy * cy, vz]
        w, x, y, z = (float(v) for v in q.quat)
        roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
        self._attitude = (pitch, roll)
        self.max_tilt = max(self.max_tilt, float(quadrotor.tilt_of(q.quat)))

    def _state_string_locked(self) -> str:
        fwd, left, up = self._vel_body
        h = self._pos[2] - self._ground
        yaw_deg = -math.degrees(self._yaw)  # the Tello's yaw is clockwise-positive
        # ZYX Euler angles of the rigid body (0 when kinematic): pitch positive nose down,
        # roll positive right side up (about the FLU body axes); the SDK does not say
        pitch_deg = math.degrees(self._attitude[0])
        roll_deg = math.degrees(self._attitude[1])
        return (
            "mid:-1;x:0;y:0;z:0;mpry:0,0,0;"
            f"pitch:{round(pitch_deg)};roll:{round(roll_deg)};yaw:{round(yaw_deg)};"
            f"vgx:{round(fwd * 10)};vgy:{round(-left * 10)};vgz:{round(-up * 10)};"
            f"templ:60;temph:63;tof:{round(h * 100) + 10};h:{round(h * 100)};"
            f"bat:{self.battery};baro:{self._pos[2] + 100.0:.2f};time:{int(self._motor_time)};"
            "agx:0.00;agy:0.00;agz:-1000.00;\r\n"
        )

    def _send_state(self) -> None:
        with self._lock:
            if not self._sdk_mode or self._client is None or self.silent:
                return
            if self._lost(self._rng_state):
                return
            data = self._garbage() if self.malformed else self._state_string_locked().encode()
            dest = (self._client[0], self.state_port)
        self._sendto(data, dest)
