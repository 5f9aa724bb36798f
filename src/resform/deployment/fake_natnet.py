"""A fake OptiTrack Motive NatNet server for tests and dry runs (unicast, default 127.0.0.1).

:class:`FakeNatNetServer` speaks the NatNet wire protocol (3.x / 4.x encodings, selected by
``natnet_version``) well enough for
:class:`resform.deployment.natnet_source.NatNetPoseSource` and the ``natnet`` package's
client (a test-side cross-check). It imports the wire format and the frames, never the
client it tests:

* command channel (one UDP socket, ``command_port``; 0 picks a free port): NAT_CONNECT is
  answered with NAT_SERVERINFO and registers the sender as a client; NAT_REQUEST_MODELDEF
  with NAT_MODELDEF (a marker set per body plus a rigid-body description with name and id);
  NAT_REQUEST_FRAMEOFDATA with one frame; NAT_KEEPALIVE is accepted; NAT_DISCONNECT
  unregisters; NAT_REQUEST ("FrameRate", "UnitsToMillimeters") gets NAT_RESPONSE; anything
  else NAT_UNRECOGNIZED_REQUEST.
* data: NAT_FRAMEOFDATA packets at ``rate_hz``, sent unicast to each registered client at the
  address its NAT_CONNECT came from (Motive's unicast behaviour), carrying every body's pose.

Poses come from providers (a fake drone's ``.pose()`` or a callable) returning ENU
``(x, y, z, yaw)`` or ``(x, y, z, qx, qy, qz, qw)``; they are converted to the mocap frame
given by ``axes`` (default ``"yup"``, Motive's default, the inverse of ``mocap_to_enu``).

Fault knobs (thread-safe, callable while streaming; ``duration=None`` means until
:meth:`restore`):

* :meth:`drop` -- omit the body from frames (client side: the pose goes stale);
* :meth:`untrack` -- send the body with ``tracking_valid`` clear and a zero pose;
* :meth:`send_nan` -- send NaN position and quaternion with ``tracking_valid`` set;
* :meth:`pause` / :meth:`resume` -- stop streaming frames entirely (commands still answered);
* :meth:`send_malformed` -- send broken packets (truncated, bad sizes, garbage, ...) now.

``start()`` / ``stop()`` own one thread and one socket; ``stop()`` joins and closes them.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from typing import Literal

import numpy as np

from resform.deployment.natnet_wire import (
    DATASET_MARKERSET,
    DATASET_RIGIDBODY,
    HEADER,
    MAX_PACKET,
    NAT_CONNECT,
    NAT_DISCONNECT,
    NAT_FRAMEOFDATA,
    NAT_KEEPALIVE,
    NAT_MODELDEF,
    NAT_REQUEST,
    NAT_REQUEST_FRAMEOFDATA,
    NAT_REQUEST_MODELDEF,
    NAT_RESPONSE,
    NAT_SERVERINFO,
    NAT_UNRECOGNIZED_REQUEST,
)
from resform.deployment.pose import (
    AxisConvention,
    PoseProvider,
    axes_matrix,
    enu_to_mocap,
    read_provider,
)

__all__ = ["FakeNatNetServer", "MALFORMED_KINDS"]

MalformedKind = Literal["empty", "short_header", "bad_size", "truncated", "garbage",
                        "huge_count", "unknown_message", "bad_modeldef", "bad_section_size"]
MALFORMED_KINDS: tuple[MalformedKind, ...] = (
    "empty", "short_header", "bad_size", "truncated", "garbage", "huge_count",
    "unknown_message", "bad_modeldef", "bad_section_size")

_BodyFault = Literal["drop", "untrack", "nan"]


def _cstr(s: str) -> bytes:
    return s.encode("utf-8") + b"\0"


def _packet(msg: int, payload: bytes) -> bytes:
    return HEADER.pack(msg, len(payload)) + payload


class FakeNatNetServer:
    """Fake Motive: answers NatNet commands and streams rigid bodies (see module docstring).

    ``bodies`` maps names to providers; ``ids`` optionally maps names to rigid-body ids
    (default 1, 2, ... in order).
    """

    def __init__(self, bodies: Mapping[str, PoseProvider], *, ids: Mapping[str, int] | None = None,
                 host: str = "127.0.0.1", command_port: int = 0, rate_hz: float = 120.0,
                 natnet_version: Sequence[int] = (4, 1, 0, 0), axes: AxisConvention = "yup",
                 app_name: str = "FakeMotive", app_version: Sequence[int] = (3, 1, 0, 0),
                 seed: int = 0) -> None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be positive")
        self._bodies = dict(bodies)
        ids = dict(ids) if ids is not None else {n: i + 1 for i, n in enumerate(self._bodies)}
        if set(ids) != set(self._bodies) or len(set(ids.values())) != len(ids):
            raise ValueError("ids must give every body a distinct id")
        self.ids = ids
        self.host = host
        self._requested_port = int(command_port)
        self.rate_hz = float(rate_hz)
        v = tuple(int(x) for x in natnet_version)
        self.natnet_version = (v + (0, 0, 0, 0))[:4]
        self.axes = axes
        axes_matrix(axes)  # validate
        self.app_name = app_name
        self.app_version = (tuple(int(x) for x in app_version) + (0, 0, 0, 0))[:4]
        self._rng = np.random.default_rng(seed)

        self._lock = threading.Lock()
        self._faults: dict[str, tuple[_BodyFault, float]] = {}
        self._paused_until = 0.0
        self._clients: set[tuple[str, int]] = set()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self.frame_number = 0
        self.frames_sent = 0
        self.commands_received: dict[int, int] = {}

    # -- lifecycle ----------------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        """``(host, command_port)`` actually bound (valid after :meth:`start`)."""
        if self._sock is None:
            raise RuntimeError("server not started")
        host, port = self._sock.getsockname()[:2]
        return host, port

    @property
    def port(self) -> int:
        return self.address[1]

    @property
    def clients(self) -> list[tuple[str, int]]:
        with self._lock:
            return sorted(self._clients)

    @property
    def running(self) -> bool:
        return self._thread is not None

    def start(self) -> FakeNatNetServer:
        if self._thread is not None:
            return self
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            sock.bind((self.host, self._requested_port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._t0 = time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="FakeNatNetServer", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        with self._lock:
            self._clients.clear()

    def __enter__(self) -> FakeNatNetServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- faults --------------------------------------------------------------------------------

    def _set_fault(self, name: str, kind: _BodyFault, duration: float | None) -> None:
        if name not in self._bodies:
            raise KeyError(name)
        until = math.inf if duration is None else time.monotonic() + duration
        with self._lock:
            self._faults[name] = (kind, until)

    def drop(self, name: str, duration: float | None = None) -> None:
        """Leave ``name`` out of the frames (for ``duration`` s, or until :meth:`restore`)."""
        self._set_fault(name, "drop", duration)

    def untrack(self, name: str, duration: float | None = None) -> None:
        """Report ``name`` as untracked (tracking_valid clear, zero pose)."""
        self._set_fault(name, "untrack", duration)

    def send_nan(self, name: str, duration: float | None = None) -> None:
        """Report ``name`` with NaN position and quaternion (tracking_valid still set)."""
        self._set_fault(name, "nan", duration)

    def restore(self, name: str | None = None) -> None:
        """Clear the fault on ``name`` (None: every body fault and any pause)."""
        with self._lock:
            if name is None:
                self._faults.clear()
                self._paused_until = 0.0
            else:
                self._faults.pop(name, None)

    def pause(self, duration: float | None = None) -> None:
        """Stop streaming frames (for ``duration`` s, or until :meth:`resume`)."""
        with self._lock:
            self._paused_until = math.inf if duration is None else time.monotonic() + duration

    def resume(self) -> None:
        with self._lock:
            self._paused_until = 0.0

    def send_malformed(self, kinds: Iterable[MalformedKind] = MALFORMED_KINDS) -> int:
        """Send one broken packet of each kind to every client now; returns packets sent."""
        packets = [self._malformed_packet(k) for k in kinds]
        return self._send_all(packets)

    # -- encoding ------------------------------------------------------------------------------

    def server_info_payload(self) -> bytes:
        name = self.app_name.encode("utf-8")[:255].ljust(256, b"\0")
        return (name + bytes(self.app_version) + bytes(self.natnet_version)
                + struct.pack("<QHB4B", 1_000_000_000, 1511, 0, 0, 0, 0, 0))

    def model_def_payload(self) -> bytes:
        v = self.natnet_version
        datasets: list[tuple[int, bytes]] = []
        for name in self._bodies:
            datasets.append((DATASET_MARKERSET, _cstr(name) + struct.pack("<I", 0)))
        for name, body_id in self.ids.items():
            d = (_cstr(name) if v >= (2, 0) else b"") + struct.pack("<II3f", body_id, 0xFFFFFFFF,
                                                                    0.0, 0.0, 0.0)
            if v >= (4, 2):
                d += struct.pack("<4f", 0.0, 0.0, 0.0, 1.0)
            if v >= (3, 0):
                d += struct.pack("<I", 0)  # no rigid-body markers
            datasets.append((DATASET_RIGIDBODY, d))
        out = struct.pack("<I", len(datasets))
        for kind, d in datasets:
            out += struct.pack("<I", kind)
            if v >= (4, 1):
                out += struct.pack("<I", len(d))
            out += d
        return out

    def _body_states(self) -> list[tuple[int, tuple[float, ...], tuple[float, ...], bool]]:
        now = time.monotonic()
        with self._lock:
            for name in [n for n, (_, until) in self._faults.items() if now >= until]:
                del self._faults[name]
            faults = {n: k for n, (k, _) in self._faults.items()}
        out = []
        for name, provider in self._bodies.items():
            kind = faults.get(name)
            body_id = self.ids[name]
            if kind == "drop":
                continue
            if kind == "untrack":
                out.append((body_id, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), False))
                continue
            if kind == "nan":
                out.append((body_id, (math.nan,) * 3, (math.nan,) * 4, True))
                continue
            try:
                p_enu, q_enu = read_provider(provider)
            except Exception:  # noqa: BLE001 - a broken provider is an untracked body
                out.append((body_id, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), False))
                continue
            p, q = enu_to_mocap(p_enu, q_enu, self.axes)
            out.append((body_id, tuple(float(x) for x in p), tuple(float(x) for x in q), True))
        return out

    def frame_payload(self, bodies: Sequence[tuple[int, Sequence[float], Sequence[float], bool]]
                      | None = None, *, rigid_body_count: int | None = None,
                      rigid_section_size_delta: int = 0) -> bytes:
        """One NAT_FRAMEOFDATA payload (the ``*_count`` / ``*_delta`` knobs corrupt it)."""
        v = self.natnet_version
        sized = v >= (4, 1)
        if bodies is None:
            bodies = self._body_states()
        self.frame_number += 1

        def section(count: int, data: bytes, delta: int = 0) -> bytes:
            head = struct.pack("<I", count)
            if sized:
                head += struct.pack("<I", len(data) + delta)
            return head + data

        # marker sets: one "all" set holding each body's position as a marker
        ms = _cstr("all") + struct.pack("<I", len(bodies))
        ms += b"".join(struct.pack("<3f", *b[1]) for b in bodies)
        out = struct.pack("<I", self.frame_number)
        out += section(1, ms)
        out += section(0, b"")  # unlabeled / legacy markers
        rb = b""
        for body_id, p, q, tracked in bodies:
            rb += struct.pack("<I3f4f", body_id, *p, *q)
            if v < (3, 0):
                rb += struct.pack("<I", 0)
            if v >= (2, 0):
                rb += struct.pack("<f", 0.0002)  # mean marker error (m)
            if v >= (2, 6):
                rb += struct.pack("<H", 0x01 if tracked else 0x00)
        n_rb = len(bodies) if rigid_body_count is None else rigid_body_count
        out += section(n_rb, rb, rigid_section_size_delta)
        if v >= (2, 1):
            out += section(0, b"")  # skeletons
        if v >= (4, 1):
            out += section(0, b"")  # assets
        if v >= (2, 3):
            out += section(0, b"")  # labeled markers
        if v >= (2, 9):
            out += section(0, b"")  # force plates
        if v >= (2, 11):
            out += section(0, b"")  # devices
        t = time.monotonic() - self._t0
        out += struct.pack("<II", 0, 0)  # timecode, subframe
        out += struct.pack("<d" if v >= (2, 7) else "<f", t)
        if v >= (3, 0):
            ticks = time.monotonic_ns()
            out += struct.pack("<QQQ", ticks, ticks, ticks)
        if v >= (4, 1):
            out += struct.pack("<II", int(t), int((t % 1.0) * 2**32) & 0xFFFFFFFF)
        out += struct.pack("<HI", 0, 0)  # frame params, end-of-data tag
        return out

    def _malformed_packet(self, kind: MalformedKind) -> bytes:
        good = _packet(NAT_FRAMEOFDATA, self.frame_payload())
        if kind == "empty":
            return b""
        if kind == "short_header":
            return b"\x07\x00\x10"
        if kind == "bad_size":  # header claims more payload than sent
            return HEADER.pack(NAT_FRAMEOFDATA, len(good) - HEADER.size + 100) + good[4:]
        if kind == "truncated":  # cut inside the rigid bodies, header size made consistent
            cut = good[HEADER.size:len(good) // 2]
            return _packet(NAT_FRAMEOFDATA, cut)
        if kind == "garbage":
            return _packet(NAT_FRAMEOFDATA, b"\xff" * 48 + self._rng.bytes(16))
        if kind == "huge_count":
            return _packet(NAT_FRAMEOFDATA, self.frame_payload(rigid_body_count=1_000_000))
        if kind == "unknown_message":
            return _packet(999, b"hello\0")
        if kind == "bad_modeldef":
            return _packet(NAT_MODELDEF, struct.pack("<II", 3, DATASET_RIGIDBODY) + b"\x41" * 7)
        if kind == "bad_section_size":
            if self.natnet_version >= (4, 1):
                return _packet(NAT_FRAMEOFDATA, self.frame_payload(rigid_section_size_delta=8))
            return _packet(NAT_FRAMEOFDATA, self.frame_payload(rigid_body_count=2_000))
        raise ValueError(f"unknown malformed kind {kind!r}")

    # -- networking ----------------------------------------------------------------------------

    def _send_to(self, data: bytes, addr: tuple[str, int]) -> None:
        sock = self._sock
        if sock is None:
            return
        with contextlib.suppress(OSError):  # incl. BlockingIOError: a full buffer drops it
            sock.sendto(data, addr)

    def _send_all(self, packets: Sequence[bytes]) -> int:
        sent = 0
        for addr in self.clients:
            for pkt in packets:
                self._send_to(pkt, addr)
                sent += 1
        return sent

    def _handle_command(self, data: bytes, addr: tuple[str, int]) -> None:
        if len(data) < HEADER.size:
            return
        msg, _ = HEADER.unpack_from(data)
        self.commands_received[msg] = self.commands_received.get(msg, 0) + 1
        if msg == NAT_CONNECT:
            with self._lock:
                self._clients.add(addr)
            self._send_to(_packet(NAT_SERVERINFO, self.server_info_payload()), addr)
        elif msg == NAT_KEEPALIVE:
            pass
        elif msg == NAT_REQUEST_MODELDEF:
            self._send_to(_packet(NAT_MODELDEF, self.model_def_payload()), addr)
        elif msg == NAT_REQUEST_FRAMEOFDATA:
            self._send_to(_packet(NAT_FRAMEOFDATA, self.frame_payload()), addr)
        elif msg == NAT_DISCONNECT:
            with self._lock:
                self._clients.discard(addr)
        elif msg == NAT_REQUEST:
            text = data[HEADER.size:].split(b"\0", 1)[0].decode("utf-8", "replace")
            if text == "FrameRate":
                self._send_to(_packet(NAT_RESPONSE, struct.pack("<f", self.rate_hz)), addr)
            elif text == "UnitsToMillimeters":
                self._send_to(_packet(NAT_RESPONSE, struct.pack("<f", 1000.0)), addr)
            else:
                self._send_to(_packet(NAT_UNRECOGNIZED_REQUEST, b""), addr)
        else:
            self._send_to(_packet(NAT_UNRECOGNIZED_REQUEST, b""), addr)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_frame = time.monotonic() + period
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            timeout = max(0.0, min(0.05, next_frame - time.monotonic()))
            try:
                ready, _, _ = select.select([sock], [], [], timeout)
            except (OSError, ValueError):
                break
            if ready:
                for _ in range(64):
                    try:
                        data, addr = sock.recvfrom(MAX_PACKET)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break
                    self._handle_command(data, addr)
            now = time.monotonic()
            if now >= next_frame:
                next_frame += period
                if next_frame < now:  # fell behind: skip frames rather than burst
                    next_frame = now + period
                with self._lock:
                    paused = now < self._paused_until
                    have_clients = bool(self._clients)
                if not paused and have_clients:
                    self.frames_sent += self._send_all(
                        [_packet(NAT_FRAMEOFDATA, self.frame_payload())])
