"""Poses and frames: the world ENU frame, the :class:`Pose` record, the :class:`PoseSource`
interface every motion-capture source implements, and the frame conversions around them.

A :class:`PoseSource` delivers the latest rigid-body pose of every tracked drone as a
``dict[str, Pose]`` keyed by body name. The implementations live beside this module:
:class:`~resform.deployment.simulated_mocap.SimulatedPoseSource` (poses read from Python
objects, with injectable faults) and :class:`~resform.deployment.natnet_source.NatNetPoseSource`
(OptiTrack Motive's NatNet stream). Both read objects with a pose through
:func:`read_provider`, as does the fake NatNet server.

Frames
------
Every :class:`Pose` is in the *world ENU* frame: x east, y north, z up, metres, right-handed.
The quaternion is ``(x, y, z, w)`` and rotates body-frame vectors into the world frame; yaw is
the heading about +z, counter-clockwise from +x (:func:`yaw_from_quaternion`). A drone's body
frame is FLU (x forward, y left, z up); :func:`world_to_body` turns a world velocity into it.

OptiTrack streams in its own world frame, fixed by the ground-plane calibration. Its
default is **Y-up**: +y points up, x and z span the floor, and the frame is right-handed
(z = x cross y: towards the viewer when x points right and y up). The conventions here:

* ``"yup"`` (Motive's default, right-handed Y-up): ``(x, y, z)_opti -> (x, -z, y)_enu``.
  This is the proper rotation of +90 deg about x (matrix ``[[1, 0, 0], [0, 0, -1], [0, 1, 0]]``,
  det +1): up (opti +y) becomes ENU +z, opti +x stays +x, and opti +z (towards the viewer)
  becomes ENU -y. Any mapping that keeps handedness works; this one keeps Motive's x axis.
  Which compass direction ENU +x really is depends on how the calibration square was laid;
  if it matters, pass a custom rotation.
* ``"zup"``: Motive's streaming "Up Axis" was set to Z; the frame is used as is.
* a 3x3 rotation matrix (det +1) ``R`` with ``p_enu = R @ p_opti``.

The orientation is converted by conjugation, ``q_enu = q_R * q_opti * q_R^-1``, i.e. the body
frame is re-expressed with the same axis change as the world frame. For a unit quaternion this
rotates the vector part: ``(qx, qy, qz)_enu = R @ (qx, qy, qz)_opti`` and ``qw`` is unchanged.
So a rigid body created in Motive while the drone sat level, nose along opti +x, has yaw 0
(nose along ENU +x) and its yaw about opti +y becomes yaw about ENU +z, same sign.
Positions can be scaled (``scale=0.001`` if Motive streams millimetres).

Timestamps
----------
``Pose.timestamp`` is the *receive* time on this machine from :func:`time.monotonic` (for a
simulated source: its ``clock``), not the mocap's exposure time. It only advances when fresh
information about that body arrives, so ``pose.age()`` / ``pose.is_fresh(max_age)`` detect a
body that dropped out of the stream, a stream that stopped, or a dead link.

Fault model
-----------
A pose can be wrong in three observable ways and consumers must handle each:

1. **stale** -- no new data for the body (occluded and omitted from the frame, the stream
   stopped, network loss): the last pose stays in ``latest()`` with its old timestamp.
2. **invalid** -- data arrived but must not be flown on: OptiTrack reports the body untracked
   (``tracking_valid`` bit clear), or any position/quaternion value is NaN/inf, or the
   quaternion is zero. Such a pose has ``valid=False``; its timestamp does advance.
3. **malformed** -- a packet that cannot be parsed (truncated, wrong sizes, garbage). It is
   dropped whole (no partial update), counted in ``NatNetPoseSource.malformed_packets``, and
   the receiver keeps running.

:class:`SimulatedPoseSource` reproduces 1 and 2 (``Fault("dropout" | "nan")``) plus Gaussian
noise; ``resform.deployment.fake_natnet.FakeNatNetServer`` reproduces all three over the wire.

"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "AxisConvention",
    "MocapError",
    "Pose",
    "PoseProvider",
    "PoseSource",
    "SupportsPose",
    "axes_matrix",
    "enu_to_mocap",
    "is_valid_pose",
    "mocap_to_enu",
    "quaternion_from_yaw",
    "rotate_pose",
    "read_provider",
    "world_to_body",
    "wrap_angle",
    "yaw_from_quaternion",
]


class MocapError(RuntimeError):
    """A pose source could not be started or used (no server answered, bad config, ...)."""


# --------------------------------------------------------------------------------------------
# Pose and rotations
# --------------------------------------------------------------------------------------------


def quaternion_from_yaw(yaw: float) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` of a pure rotation by ``yaw`` rad about +z."""
    half = 0.5 * float(yaw)
    return np.array([0.0, 0.0, math.sin(half), math.cos(half)])


def yaw_from_quaternion(q: Sequence[float] | np.ndarray) -> float:
    """Heading (rad, in (-pi, pi]) of quaternion ``(x, y, z, w)`` about +z (ZYX Euler yaw).

    The quaternion need not be normalised. NaN for a non-finite or zero quaternion.
    """
    x, y, z, w = (float(v) for v in q)
    if not all(math.isfinite(v) for v in (x, y, z, w)) or (x * x + y * y + z * z + w * w) == 0:
        return math.nan
    return math.atan2(2.0 * (w * z + x * y), (w * w + x * x) - (y * y + z * z))


def _readonly(a: Any, n: int, what: str) -> np.ndarray:
    arr = np.array(a, dtype=float).reshape(-1)
    if arr.shape != (n,):
        raise ValueError(f"{what} must have {n} elements, got shape {np.shape(a)}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Pose:
    """One rigid body's pose.

    ``position`` (3,) metres and ``quaternion`` (4,) ``(x, y, z, w)`` are read-only float arrays
    in frame ``frame_id`` (``"enu"`` unless configured otherwise). ``timestamp`` is the monotonic
    receive time in seconds. ``valid`` is False when the source says the body is untracked or a
    value is non-finite. ``seq`` is the source's frame counter (NatNet frame number, or the
    simulated sample index), -1 if unknown. Poses compare by identity (``eq=False``).
    """

    name: str
    position: np.ndarray
    quaternion: np.ndarray
    timestamp: float
    frame_id: str = "enu"
    valid: bool = True
    seq: int = -1

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _readonly(self.position, 3, "position"))
        object.__setattr__(self, "quaternion", _readonly(self.quaternion, 4, "quaternion"))
        object.__setattr__(self, "timestamp", float(self.timestamp))
        object.__setattr__(self, "valid", bool(self.valid))

    @classmethod
    def from_yaw(cls, name: str, position: Sequence[float] | np.ndarray, yaw: float,
                 timestamp: float, frame_id: str = "enu", valid: bool = True,
                 seq: int = -1) -> Pose:
        """A pose whose orientation is a pure yaw rotation."""
        return cls(name, np.asarray(position, dtype=float), quaternion_from_yaw(yaw), timestamp,
                   frame_id, valid, seq)

    @property
    def yaw(self) -> float:
        """Heading about +z in rad (:func:`yaw_from_quaternion`); NaN if the quaternion is bad."""
        return yaw_from_quaternion(self.quaternion)

    def age(self, now: float | None = None) -> float:
        """Seconds since the pose was received (``now`` defaults to ``time.monotonic()``)."""
        return (time.monotonic() if now is None else now) - self.timestamp

    def is_fresh(self, max_age: float, now: float | None = None) -> bool:
        """Valid and no older than ``max_age`` seconds: safe to fly on."""
        return self.valid and self.age(now) <= max_age

    def __repr__(self) -> str:
        p = ", ".join(f"{v:.3f}" for v in self.position)
        return (f"Pose({self.name!r}, pos=[{p}], yaw={self.yaw:.3f}, t={self.timestamp:.3f}, "
                f"frame={self.frame_id!r}, valid={self.valid}, seq={self.seq})")


def is_valid_pose(position: np.ndarray, quaternion: np.ndarray) -> bool:
    """Finite position and quaternion, and a non-zero quaternion: safe to fly on."""
    return bool(np.all(np.isfinite(position)) and np.all(np.isfinite(quaternion))
                and float(np.dot(quaternion, quaternion)) > 1e-12)


AxisConvention = Literal["yup", "zup"]

_YUP_TO_ENU = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def axes_matrix(axes: AxisConvention | np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    """Rotation ``R`` (3x3, det +1) with ``p_enu = R @ p_mocap`` for an axis convention.

    ``"yup"``: ``(x, y, z) -> (x, -z, y)``; ``"zup"``: identity; or an explicit rotation matrix.
    Reflections are refused (they cannot be applied to a quaternion).
    """
    if isinstance(axes, str):
        if axes == "yup":
            return _YUP_TO_ENU.copy()
        if axes == "zup":
            return np.eye(3)
        raise ValueError(f"unknown axis convention {axes!r} (use 'yup', 'zup' or a 3x3 matrix)")
    r = np.asarray(axes, dtype=float)
    if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) \
            or not np.isclose(np.linalg.det(r), 1.0, atol=1e-6):
        raise ValueError("axes matrix must be a 3x3 rotation (orthonormal, det +1)")
    return r


def mocap_to_enu(position: Sequence[float] | np.ndarray, quaternion: Sequence[float] | np.ndarray,
                 axes: AxisConvention | np.ndarray = "yup", scale: float = 1.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Convert a mocap-frame ``(position, quaternion xyzw)`` to ENU (see the module docstring)."""
    return rotate_pose(axes_matrix(axes), position, quaternion, scale)


def enu_to_mocap(position: Sequence[float] | np.ndarray, quaternion: Sequence[float] | np.ndarray,
                 axes: AxisConvention | np.ndarray = "yup", scale: float = 1.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`mocap_to_enu` (used by the fake server)."""
    return rotate_pose(axes_matrix(axes).T, position, quaternion, 1.0 / scale)


def rotate_pose(r: np.ndarray, position: Sequence[float] | np.ndarray,
                quaternion: Sequence[float] | np.ndarray, scale: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """``(scale * r @ p, q conjugated by r)`` for an already validated rotation ``r``."""
    p = r @ np.asarray(position, dtype=float) * scale
    q = np.asarray(quaternion, dtype=float)
    return p, np.concatenate([r @ q[:3], q[3:4]])


# --------------------------------------------------------------------------------------------
# Interface
# --------------------------------------------------------------------------------------------


class PoseSource(ABC):
    """Something that tracks named rigid bodies. Thread-safe; usable as a context manager."""

    @abstractmethod
    def start(self) -> None:
        """Connect / begin sampling. Raises :class:`MocapError` if that is impossible."""

    @abstractmethod
    def stop(self) -> None:
        """Stop and release threads and sockets. Idempotent."""

    @abstractmethod
    def latest(self) -> dict[str, Pose]:
        """The most recent pose of every body seen so far (a new dict; poses are immutable)."""

    def wait_for(self, names: Iterable[str], timeout: float = 2.0, *, require_valid: bool = True,
                 poll: float = 0.005) -> dict[str, Pose]:
        """Wait until each body in ``names`` has a (valid) pose; :class:`MocapError` on timeout."""
        wanted = list(names)
        deadline = time.monotonic() + timeout
        while True:
            poses = self.latest()
            missing = [n for n in wanted
                       if n not in poses or (require_valid and not poses[n].valid)]
            if not missing:
                return poses
            if time.monotonic() >= deadline:
                raise MocapError(f"no {'valid ' if require_valid else ''}pose within {timeout}s "
                                 f"for {missing}")
            time.sleep(poll)

    def __enter__(self) -> PoseSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# --------------------------------------------------------------------------------------------
# What provides a pose (fake drones, callables)
# --------------------------------------------------------------------------------------------


@runtime_checkable
class SupportsPose(Protocol):
    """An object with ``.pose()`` returning ``(x, y, z, yaw)`` or ``(x, y, z, qx, qy, qz, qw)``."""

    def pose(self) -> Sequence[float]: ...


PoseProvider = SupportsPose | Callable[[], Sequence[float]]


def read_provider(provider: PoseProvider) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate a pose provider: ``(position (3,), quaternion xyzw (4,))`` in its own frame.

    The provider returns 4 values ``(x, y, z, yaw)`` or 7 values ``(x, y, z, qx, qy, qz, qw)``.
    """
    raw = provider.pose() if isinstance(provider, SupportsPose) else provider()
    v = np.asarray(raw, dtype=float).reshape(-1)
    if v.size == 4:
        return v[:3].copy(), quaternion_from_yaw(v[3])
    if v.size == 7:
        return v[:3].copy(), v[3:].copy()
    raise ValueError(f"pose provider returned {v.size} values; expected 4 (x, y, z, yaw) or 7")


# --------------------------------------------------------------------------------------------
# Velocity frames
# --------------------------------------------------------------------------------------------


def world_to_body(v_world: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World ENU velocities ``[N, 3]`` -> FLU body velocities for headings ``yaw`` ``[N]``.

    ``forward = cos(yaw) vx + sin(yaw) vy``, ``left = -sin(yaw) vx + cos(yaw) vy``,
    ``up = vz`` (the Tello's rc is a level-frame command, so roll/pitch do not enter).
    """
    v = np.asarray(v_world, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.empty_like(v)
    out[..., 0] = c * v[..., 0] + s * v[..., 1]
    out[..., 1] = -s * v[..., 0] + c * v[..., 1]
    out[..., 2] = v[..., 2]
    return out


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap an angle (rad) to [-pi, pi]."""
    if isinstance(a, np.ndarray):
        return np.remainder(a + np.pi, 2.0 * np.pi) - np.pi
    return math.remainder(float(a), math.tau)
