"""The NatNet wire format (the subset this package speaks): message ids, packet framing and
the parsers of server info, model definitions and frames of data (rigid bodies only).

NatNet 2.6-4.x: NAT_CONNECT / NAT_SERVERINFO, NAT_REQUEST_MODELDEF / NAT_MODELDEF rigid-body
descriptions, NAT_FRAMEOFDATA rigid bodies, NAT_KEEPALIVE, NAT_DISCONNECT. Every packet is a
little-endian ``(message id u16, payload size u16)`` header and its payload. Pure functions
on bytes, no sockets: the client (:mod:`resform.deployment.natnet_source`) and the fake
server (:mod:`resform.deployment.fake_natnet`) both build on it, and neither imports the
other. A packet that does not parse raises :class:`MalformedPacket` (a ``ValueError``).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

DATASET_MARKERSET = 0
DATASET_RIGIDBODY = 1
DATASET_SKELETON = 2

HEADER = struct.Struct("<HH")
MAX_PACKET = 65503
Version = tuple[int, ...]


class MalformedPacket(ValueError):
    """A NatNet packet that does not parse."""


class _Reader:
    """Bounds-checked little-endian reader over one packet payload."""

    def __init__(self, data: bytes | memoryview) -> None:
        self.data = memoryview(data)
        self.pos = 0

    @property
    def remaining(self) -> int:
        return len(self.data) - self.pos

    def unpack(self, st: struct.Struct) -> tuple[Any, ...]:
        if self.remaining < st.size:
            raise MalformedPacket(f"need {st.size} bytes at offset {self.pos}, "
                                  f"{self.remaining} left")
        vals = st.unpack_from(self.data, self.pos)
        self.pos += st.size
        return vals

    def u16(self) -> int:
        return self.unpack(_U16)[0]

    def u32(self) -> int:
        return self.unpack(_U32)[0]

    def count(self, min_item_size: int) -> int:
        n = self.u32()
        if n * max(1, min_item_size) > self.remaining:
            raise MalformedPacket(f"count {n} cannot fit in {self.remaining} bytes")
        return n

    def skip(self, n: int) -> None:
        if n < 0 or n > self.remaining:
            raise MalformedPacket(f"cannot skip {n} bytes, {self.remaining} left")
        self.pos += n

    def string(self) -> str:
        end = bytes(self.data[self.pos:]).find(b"\0")
        if end < 0:
            raise MalformedPacket("unterminated string")
        raw = bytes(self.data[self.pos:self.pos + end])
        self.pos += end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise MalformedPacket(f"bad string: {e}") from e


_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_F32 = struct.Struct("<f")
_VEC3 = struct.Struct("<3f")
_RB_HEAD = struct.Struct("<I3f4f")


def split_packet(data: bytes) -> tuple[int, memoryview]:
    """``(message_id, payload)``; :class:`MalformedPacket` if shorter than its header says."""
    if len(data) < HEADER.size:
        raise MalformedPacket(f"{len(data)}-byte datagram has no header")
    msg, nbytes = HEADER.unpack_from(data)
    payload = memoryview(data)[HEADER.size:]
    if nbytes > len(payload):
        raise MalformedPacket(f"header says {nbytes} payload bytes, got {len(payload)}")
    return msg, payload


@dataclass(frozen=True)
class ServerInfo:
    """Payload of NAT_SERVERINFO (sSender): application name and versions."""

    app_name: str
    app_version: Version
    natnet_version: Version


def parse_server_info(payload: bytes | memoryview) -> ServerInfo:
    r = _Reader(payload)
    if r.remaining < 264:
        raise MalformedPacket("server info shorter than 264 bytes")
    name = bytes(r.data[:256]).split(b"\0", 1)[0].decode("utf-8", "replace")
    app = tuple(r.data[256:260])
    nn = tuple(r.data[260:264])
    return ServerInfo(name, app, nn)


def _read_rigid_body_description(r: _Reader, v: Version) -> tuple[int, str | None]:
    name = r.string() if v >= (2, 0) else None
    body_id = r.u32()
    r.u32()  # parent id
    r.skip(12)  # offset from parent
    if v >= (4, 2):
        r.skip(16)  # orientation
    if v >= (3, 0):
        nm = r.count(16)
        r.skip(16 * nm)  # marker positions (3f) and active labels (u32)
        if v >= (4, 0):
            for _ in range(nm):
                r.string()
    return body_id, name


def parse_model_definitions(payload: bytes | memoryview, v: Version) -> dict[int, str]:
    """Rigid-body ``id -> name`` from a NAT_MODELDEF payload (other dataset types skipped).

    Before NatNet 4.1 datasets carry no size, so parsing stops at the first type this subset
    cannot skip (force plates, devices, cameras) and returns what it has.
    """
    r = _Reader(payload)
    names: dict[int, str] = {}
    for _ in range(r.count(4)):
        kind = r.u32()
        size = r.u32() if v >= (4, 1) else None
        start = r.pos
        if kind == DATASET_RIGIDBODY:
            body_id, name = _read_rigid_body_description(r, v)
            if name is not None:
                names[body_id] = name
        elif size is not None:
            pass
        elif kind == DATASET_MARKERSET:
            r.string()
            for _ in range(r.count(1)):
                r.string()
        elif kind == DATASET_SKELETON:
            r.string()
            r.u32()
            for _ in range(r.count(16)):
                _read_rigid_body_description(r, v)
        else:
            break
        if size is not None:
            r.pos = start
            r.skip(size)
    return names


@dataclass(frozen=True)
class RawRigidBody:
    """One rigid body as it came off the wire (mocap frame, unscaled)."""

    body_id: int
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    tracking_valid: bool | None


def parse_frame_rigid_bodies(payload: bytes | memoryview, v: Version
                             ) -> tuple[int, list[RawRigidBody]]:
    """``(frame_number, rigid bodies)`` of a NAT_FRAMEOFDATA payload; the rest is not parsed."""
    r = _Reader(payload)
    frame_number = r.u32()
    sized = v >= (4, 1)
    # marker sets
    n = r.count(5)
    if sized:
        r.skip(r.u32())
    else:
        for _ in range(n):
            r.string()
            r.skip(12 * r.count(12))
    # unlabeled ("legacy other") markers
    n = r.count(12)
    r.skip(r.u32() if sized else 12 * n)
    # rigid bodies
    n = r.count(_RB_HEAD.size)
    size = r.u32() if sized else None
    start = r.pos
    bodies = []
    for _ in range(n):
        body_id, x, y, z, qx, qy, qz, qw = r.unpack(_RB_HEAD)
        if v < (3, 0):
            nm = r.count(12)
            r.skip(12 * nm + (8 * nm if v >= (2, 0) else 0))
        if v >= (2, 0):
            r.skip(4)  # mean marker error
        valid = bool(r.u16() & 0x01) if v >= (2, 6) else None
        bodies.append(RawRigidBody(body_id, (x, y, z), (qx, qy, qz, qw), valid))
    if size is not None and r.pos - start != size:
        raise MalformedPacket(f"rigid-body section is {r.pos - start} bytes, header says {size}")
    return frame_number, bodies


def command_packet(msg: int, text: str = "") -> bytes:
    """A client command: header + null-terminated string (NAT_CONNECT carries "Ping")."""
    body = text.encode("utf-8") + b"\0"
    return HEADER.pack(msg, len(body)) + body

