"""A simulated pose source: poses read from Python objects (fake drones, callables) at a fixed
rate, with Gaussian noise and injectable faults (:class:`Fault`: a dropout makes a body
stale, ``"nan"`` makes it invalid; see "Fault model" in :mod:`resform.deployment.pose`).

``mocap.kind = "simulated"`` flies on it (the ``fake_tello`` drones are its providers), and
the tests drive it sample by sample with a fake ``clock``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np

from resform.deployment.pose import (
    Pose,
    PoseProvider,
    PoseSource,
    is_valid_pose,
    quaternion_from_yaw,
    read_provider,
)
from resform.simulation.observation import noisy

__all__ = ["Fault", "SimulatedPoseSource"]

FaultKind = Literal["dropout", "nan"]


@dataclass(frozen=True)
class Fault:
    """A simulated fault on ``body`` (None: every body) for ``start <= t < end``.

    ``t`` is seconds since the source started. ``"dropout"``: the body is not updated (its pose
    goes stale, or never appears). ``"nan"``: the body is updated with NaN values and
    ``valid=False``.
    """

    kind: FaultKind
    start: float
    end: float
    body: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("dropout", "nan"):
            raise ValueError(f"unknown fault kind {self.kind!r}")
        if not self.end >= self.start:
            raise ValueError("fault end must be >= start")

    def active(self, name: str, t: float) -> bool:
        return (self.body is None or self.body == name) and self.start <= t < self.end


class SimulatedPoseSource(PoseSource):
    """Poses read from providers (fake drones), optionally noisy and faulty.

    With ``rate_hz`` set, :meth:`start` runs a background thread sampling every body at that
    rate. With ``rate_hz=None`` (or before :meth:`start`), each :meth:`latest` call samples
    on demand. :meth:`sample` takes one sample explicitly (deterministic tests pass ``now``
    together with a fake ``clock``).

    Providers must be thread-safe if a background thread is used. A provider that raises is
    treated as a dropout for that sample.
    """

    def __init__(self, bodies: Mapping[str, PoseProvider], *, rate_hz: float | None = 120.0,
                 faults: Iterable[Fault] = (), position_noise_std: float = 0.0,
                 yaw_noise_std: float = 0.0, seed: int | None = None,
                 clock: Callable[[], float] = time.monotonic, frame_id: str = "enu") -> None:
        if rate_hz is not None and not rate_hz > 0:
            raise ValueError("rate_hz must be positive or None")
        self._bodies = dict(bodies)
        self.rate_hz = rate_hz
        self._faults: list[Fault] = list(faults)
        self.position_noise_std = float(position_noise_std)
        self.yaw_noise_std = float(yaw_noise_std)
        self._rng = np.random.default_rng(seed)
        self._clock = clock
        self.frame_id = frame_id
        self._lock = threading.Lock()
        self._poses: dict[str, Pose] = {}
        self._t0: float | None = None
        self._seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is not None:
            return
        self._t0 = self._clock()
        if self.rate_hz is None:
            return
        self._stop.clear()
        self.sample()
        self._thread = threading.Thread(target=self._run, name="SimulatedPoseSource",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _run(self) -> None:
        assert self.rate_hz is not None
        period = 1.0 / self.rate_hz
        next_t = time.monotonic() + period
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            self.sample()
            next_t += period
            now = time.monotonic()
            if next_t < now - period:  # fell behind (loaded machine): skip, don't burst
                next_t = now + period

    def sample(self, now: float | None = None) -> dict[str, Pose]:
        """Sample every body once at ``now`` (default ``clock()``), apply faults; return latest."""
        now = self._clock() if now is None else float(now)
        with self._lock:
            if self._t0 is None:
                self._t0 = now
            t = now - self._t0
            seq = self._seq
            self._seq += 1
            faults = list(self._faults)
        updates: dict[str, Pose] = {}
        for name, provider in self._bodies.items():
            active = {f.kind for f in faults if f.active(name, t)}
            if "dropout" in active:
                continue
            if "nan" in active:
                updates[name] = Pose(name, np.full(3, np.nan), np.full(4, np.nan), now,
                                     self.frame_id, False, seq)
                continue
            try:
                pos, quat = read_provider(provider)
            except Exception:  # noqa: BLE001 - a failing provider is a dropout, not a crash
                continue
            if self.position_noise_std > 0:  # the simulator's [sensing] noise, same function
                pos = noisy(pos, self._rng.standard_normal(3), self.position_noise_std)
            if self.yaw_noise_std > 0:
                dq = quaternion_from_yaw(self._rng.normal(0.0, self.yaw_noise_std))
                quat = _quat_mul(dq, quat)
            updates[name] = Pose(name, pos, quat, now, self.frame_id,
                                 is_valid_pose(pos, quat), seq)
        with self._lock:
            self._poses.update(updates)
            return dict(self._poses)

    def latest(self) -> dict[str, Pose]:
        if self._thread is None:
            return self.sample()
        with self._lock:
            return dict(self._poses)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of ``(x, y, z, w)`` quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])

