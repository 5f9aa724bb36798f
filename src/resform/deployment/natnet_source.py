"""OptiTrack Motive's NatNet stream as a :class:`~resform.deployment.pose.PoseSource`.

:class:`NatNetPoseSource` is the runtime's one NatNet client: a small unicast client of the
wire subset in :mod:`resform.deployment.natnet_wire`. One UDP socket bound to
``local_address`` sends the commands (NAT_CONNECT, repeated until NAT_SERVERINFO comes;
NAT_REQUEST_MODELDEF; a NAT_KEEPALIVE every 0.5 s; NAT_DISCONNECT on stop); Motive answers,
and streams frames, to that socket's address. A receiver thread parses each frame, converts
every rigid body to ENU (:func:`~resform.deployment.pose.mocap_to_enu`) and stamps it with
its receive time (``time.monotonic()``).

Why not the PyPI ``natnet`` package: its own receive threads die on the first malformed
packet, it binds its data socket to the wildcard address, and reaching its sockets needs its
name-mangled private attributes. The tests use it, where it is installed, only as a second
client that cross-checks the fake server (``tests/test_mocap.py``).
"""

from __future__ import annotations

import contextlib
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from resform.deployment import natnet_wire as wire
from resform.deployment.natnet_wire import (
    MalformedPacket,
    RawRigidBody,
    ServerInfo,
    command_packet,
    parse_frame_rigid_bodies,
    parse_model_definitions,
    parse_server_info,
    split_packet,
)
from resform.deployment.pose import (
    AxisConvention,
    MocapError,
    Pose,
    PoseSource,
    axes_matrix,
    is_valid_pose,
    rotate_pose,
)

__all__ = ["NatNetPoseSource"]

FrameCallback = Callable[[int, list[RawRigidBody]], None]
ModelCallback = Callable[[dict[int, str]], None]


class _Transport:
    """NatNet unicast client subset: one UDP socket for commands, replies and frame data."""

    def __init__(self, server: tuple[str, int], local_address: str, on_frame: FrameCallback,
                 on_model: ModelCallback, keepalive_interval: float = 0.5) -> None:
        self.server = server
        self.local_address = local_address
        self.on_frame = on_frame
        self.on_model = on_model
        self.malformed = 0
        self.server_info: ServerInfo | None = None
        self.keepalive_interval = keepalive_interval
        self.keepalive_interval = keepalive_interval
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._server_ip = ""

    def _send(self, msg: int, text: str = "") -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.sendto(command_packet(msg, text), (self._server_ip, self.server[1]))

    def open(self, timeout: float) -> None:
        try:
            self._server_ip = socket.gethostbyname(self.server[0])
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        except OSError as e:
            raise MocapError(f"cannot resolve/create socket for {self.server}: {e}") from e
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind((self.local_address, 0))
            sock.setblocking(False)
        except OSError as e:
            sock.close()
            raise MocapError(f"cannot bind local address {self.local_address!r}: {e}") from e
        self._sock = sock
        deadline = time.monotonic() + timeout
        next_ping = 0.0
        while self.server_info is None:
            now = time.monotonic()
            if now >= deadline:
                self.close()
                raise MocapError(f"no NatNet server answered at {self.server[0]}:{self.server[1]}"
                                 f" within {timeout:.2f}s (is Motive streaming, unicast?)")
            if now >= next_ping:  # UDP: re-send the connect request a few times
                self._send(wire.NAT_CONNECT, "Ping")
                next_ping = now + 0.25
            self._poll(min(deadline, next_ping) - now)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="NatNetReceiver", daemon=True)
        self._thread.start()

    def request_model(self) -> None:
        self._send(wire.NAT_REQUEST_MODELDEF)

    def _poll(self, timeout: float) -> None:
        sock = self._sock
        if sock is None:
            return
        try:
            ready, _, _ = select.select([sock], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            return
        if not ready:
            return
        for _ in range(256):  # drain what is queued (bounded, so stop() stays responsive)
            try:
                data, addr = sock.recvfrom(wire.MAX_PACKET + 64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable surfaced on some platforms
                return
            if addr[0] == self._server_ip:
                self._handle(data)

    def _handle(self, data: bytes) -> None:
        try:
            msg, payload = split_packet(data)
            if msg == wire.NAT_SERVERINFO:
                info = parse_server_info(payload)
                if self.server_info is None:
                    self.server_info = info
            elif self.server_info is None:
                return
            elif msg == wire.NAT_FRAMEOFDATA:
                frame_number, bodies = parse_frame_rigid_bodies(
                    payload, self.server_info.natnet_version)
                self.on_frame(frame_number, bodies)
            elif msg == wire.NAT_MODELDEF:
                self.on_model(parse_model_definitions(payload, self.server_info.natnet_version))
        except (MalformedPacket, struct.error, ValueError, IndexError):
            self.malformed += 1

    def _run(self) -> None:
        next_keepalive = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_keepalive:
                self._send(wire.NAT_KEEPALIVE)
                next_keepalive = now + self.keepalive_interval
            self._poll(min(0.05, next_keepalive - now))

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        if self._sock is not None:
            self._send(wire.NAT_DISCONNECT)
            self._sock.close()
            self._sock = None



@dataclass
class _Stats:
    frames: int = 0
    last_frame_time: float | None = None
    last_frame_number: int = -1
    unknown_ids: set[int] = field(default_factory=set)


class NatNetPoseSource(PoseSource):
    """Rigid-body poses from an OptiTrack Motive NatNet server (unicast), converted to ENU.

    Parameters
    ----------
    server_address, command_port:
        Motive's address and command port (default 1510).
    local_address:
        This machine's address on the mocap network (the socket binds to it).
    bodies:
        Optional ``name -> rigid-body id``. If given, only these bodies are reported, under
        these names. Otherwise names come from Motive's model definitions; an id not described
        (yet) is reported as ``"rigid_body_<id>"`` until a description names it.
    axes, scale:
        Mocap-frame convention and unit scale, see :func:`~resform.deployment.pose.mocap_to_enu`.
    connect_timeout:
        Seconds :meth:`start` waits for wire.NAT_SERVERINFO before raising :class:`MocapError`.
    model_timeout:
        Seconds :meth:`start` waits for the model definitions (only when ``bodies`` is None;
        not an error if they do not come: they are re-requested while unknown ids appear).
    """

    def __init__(self, server_address: str = "127.0.0.1", command_port: int = 1510, *,
                 local_address: str = "127.0.0.1", bodies: Mapping[str, int] | None = None,
                 axes: AxisConvention | np.ndarray = "yup", scale: float = 1.0,
                 connect_timeout: float = 2.0, model_timeout: float = 1.0,
                 frame_id: str = "enu") -> None:
        if bodies is not None and len(set(bodies.values())) != len(bodies):
            raise ValueError("two body names map to the same rigid-body id")
        self.server = (server_address, int(command_port))
        self.local_address = local_address
        self._configured = {int(i): n for n, i in bodies.items()} if bodies is not None else None
        self._R = axes_matrix(axes)
        self.scale = float(scale)
        self.connect_timeout = float(connect_timeout)
        self.model_timeout = float(model_timeout)
        self.frame_id = frame_id
        self._lock = threading.Lock()
        self._poses: dict[str, Pose] = {}
        self._model_names: dict[int, str] = {}
        self._model_event = threading.Event()
        self._stats = _Stats()
        self._last_model_request = 0.0
        self._transport: _Transport | None = None

    # -- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        if self._transport is not None:
            return
        transport = _Transport(self.server, self.local_address, self._on_frame, self._on_model)
        transport.open(self.connect_timeout)  # raises MocapError
        self._transport = transport
        self._model_event.clear()
        self._last_model_request = time.monotonic()
        transport.request_model()
        if self._configured is None and self.model_timeout > 0:
            self._model_event.wait(self.model_timeout)

    def stop(self) -> None:
        transport, self._transport = self._transport, None
        if transport is not None:
            transport.close()

    @property
    def running(self) -> bool:
        return self._transport is not None

    # -- data ----------------------------------------------------------------------------------

    def latest(self) -> dict[str, Pose]:
        with self._lock:
            return dict(self._poses)

    @property
    def server_info(self) -> ServerInfo | None:
        return None if self._transport is None else self._transport.server_info

    @property
    def malformed_packets(self) -> int:
        return 0 if self._transport is None else self._transport.malformed

    @property
    def frames_received(self) -> int:
        return self._stats.frames

    @property
    def last_frame_time(self) -> float | None:
        """Monotonic receive time of the last frame of data (any body), None before one."""
        return self._stats.last_frame_time

    @property
    def body_names(self) -> dict[int, str]:
        """Current ``id -> name`` map (configured, else from the model definitions)."""
        with self._lock:
            return dict(self._configured if self._configured is not None else self._model_names)

    def _name_for(self, body_id: int) -> str | None:
        if self._configured is not None:
            return self._configured.get(body_id)
        name = self._model_names.get(body_id)
        if name is None:
            self._stats.unknown_ids.add(body_id)
            return f"rigid_body_{body_id}"
        return name

    def _on_model(self, names: dict[int, str]) -> None:
        with self._lock:
            self._model_names.update(names)
            for body_id, name in names.items():
                if body_id in self._stats.unknown_ids:
                    self._stats.unknown_ids.discard(body_id)
                    fallback = f"rigid_body_{body_id}"
                    if fallback != name:
                        self._poses.pop(fallback, None)
        self._model_event.set()

    def _on_frame(self, frame_number: int, bodies: list[RawRigidBody]) -> None:
        now = time.monotonic()
        request_model = False
        with self._lock:
            for rb in bodies:
                name = self._name_for(rb.body_id)
                if name is None:
                    continue
                pos, quat = rotate_pose(self._R, rb.position, rb.quaternion, self.scale)
                valid = rb.tracking_valid is not False and is_valid_pose(pos, quat)
                if valid:
                    quat = quat / np.linalg.norm(quat)
                self._poses[name] = Pose(name, pos, quat, now, self.frame_id, valid, frame_number)
            self._stats.frames += 1
            self._stats.last_frame_time = now
            self._stats.last_frame_number = frame_number
            if self._stats.unknown_ids and now - self._last_model_request > 1.0:
                self._last_model_request = now
                request_model = True
        if request_model and self._transport is not None:
            self._transport.request_model()
