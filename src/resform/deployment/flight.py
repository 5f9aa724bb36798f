"""The formation flight runtime behind ``resform fly``: motion capture in, rc commands out.

One fixed-rate loop (``rates.control_hz``, 30 Hz by default) on the centre computer, as in
the paper's real flight (section IV.E). Each tick:

1. read the latest poses from a :class:`~resform.deployment.mocap.PoseSource` (OptiTrack over
   NatNet, or a simulated source); a pose is *usable* when it is valid and younger than
   ``limits.mocap_timeout``;
2. estimate velocities: per drone a finite difference between consecutive distinct mocap
   samples, low-passed with time constant ``control.velocity_filter_tau`` (reset after a
   gap or an invalid pose); or, with ``policy.velocity = "command"``, the last command;
3. safety checks (:class:`~resform.deployment.safety.SafetyMonitor`): stale/invalid poses,
   geofence, link liveness, battery, user requests;
4. the leader's tracking law ``v_1 = v*_1(t) + k_p (p*_1(t) - p_1)`` along the configured
   path ``p*_1(t) = p_hover + f(t) - f(0)`` (``resform.simulation.trajectories``);
5. the followers' observation with THE training code -- ``under_attack`` (virtual jammers),
   ``measure`` and ``policy_observation`` from ``resform.simulation.observation`` on batch-1
   NumPy arrays (that code is array-API generic; flying needs no torch), the configured
   formation (``offsets_all``, leader row 0), ``comm_range``
   and ``n_max = min(N - 1, policy n_max)``, the neighbour buffer zero-padded (masked) to the
   ONNX model's ``n_max`` -- and the policy via onnxruntime (one batch of all followers);
   ``action[:3] * v_max`` (the training ``v_max`` from the ONNX metadata) is the world
   velocity command; the policy's yaw channel is not flown (heading hold instead);
6. per-axis clip to ``limits.v_max``, heading hold ``yaw_rate = -yaw_kp wrap(yaw - yaw_0)``,
   world -> FLU body frame with each drone's yaw, ``DroneLink.send_velocity_body``;
7. one log record (``resform.deployment.flight_log``).

Phases: ``connect`` (mocap, links), ``preflight`` (battery floor, every pose valid and in
the geofence), ``takeoff`` (all at once, blocking calls in worker threads while the loop
keeps monitoring), ``hover`` (position hold at the take-off spot, ``limits.takeoff_height``
above the floor, for ``hover_settle_s``), ``mission`` (``mission.duration`` s of formation
flight), ``land`` (all, in worker threads; a drone also counts as down when the mocap sees it
on the floor and still). ``dry_run`` runs every phase's computation -- poses, observations,
policy, safety, logging -- as if the drones flew, but creates no drone link and sends
nothing (no ``command``, no take-off, no ``rc``).

Use :func:`fly` (or :class:`FlightRuntime` to reach the running flight from another thread,
e.g. :meth:`FlightRuntime.request_land`).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import array_api_compat.numpy as xnp
import numpy as np

from resform.deployment.flight_config import FlightConfig
from resform.deployment.flight_log import FlightLogWriter
from resform.deployment.links import DroneLink, LinkError
from resform.deployment.mocap import MocapError, PoseProvider, PoseSource
from resform.deployment.safety import (
    DroneStatus,
    SafetyEvent,
    SafetyMonitor,
    clip_velocity,
    world_to_body,
    wrap_angle,
)
from resform.simulation.observation import (
    follower_self_mask,
    measure,
    policy_observation,
    under_attack,
)

__all__ = [
    "CalibrationResult",
    "FlightError",
    "FlightResult",
    "FlightRuntime",
    "FormationController",
    "LeaderReference",
    "OnnxPolicy",
    "VelocityEstimator",
    "calibrate_rc",
    "fly",
    "make_pose_source",
    "resolve_policy_onnx",
]

logger = logging.getLogger(__name__)

#: a drone whose pose may not be used is placed this far away for the observation, so it is
#: nobody's neighbour (distinct per drone, so they are not each other's either)
_FAR = 1.0e4


class FlightError(RuntimeError):
    """The flight could not be set up (policy, mocap or link configuration)."""


class _Abort(Exception):
    """Internal: stop before take-off (connect / preflight failure)."""


# --------------------------------------------------------------------------------------------
# policy
# --------------------------------------------------------------------------------------------


def _onnx_matches(path: Path, weights_sha256: str) -> bool:
    """``path`` is an export of the weights with this SHA-256 (its metadata says so)."""
    import onnx

    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception:  # noqa: BLE001 - a corrupt side file is simply not a match
        return False
    meta = {p.key: p.value for p in model.metadata_props}
    return meta.get("weights_sha256") == weights_sha256


def resolve_policy_onnx(source: str | Path, cache_dir: str | Path | None = None) -> Path:
    """An ``.onnx`` file for ``source``: the file itself; the ``policy.onnx`` beside the
    weights of a shipped name / policy directory / run when it was exported from exactly
    those weights (the shipped policies carry one, so flying them needs no torch); else an
    export (needs torch), cached by the weights' SHA-256 under ``cache_dir`` (default
    ``$XDG_CACHE_HOME/resform/onnx`` or ``~/.cache/resform/onnx``)."""
    from resform.learning.locate import file_sha256, resolve_policy_file

    src = Path(str(source)).expanduser()
    if src.suffix == ".onnx":
        if not src.is_file():
            raise FlightError(f"policy '{source}': no such .onnx file")
        return src
    try:
        weights = resolve_policy_file(str(source))
    except RuntimeError as exc:  # CheckpointError
        raise FlightError(f"policy '{source}': {exc}") from exc
    sha = file_sha256(weights)
    beside = weights.parent / "policy.onnx"
    if beside.is_file() and _onnx_matches(beside, sha):
        return beside
    if cache_dir is None:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        cache_dir = Path(base) / "resform" / "onnx"
    cache = Path(cache_dir).expanduser()
    out = cache / f"{Path(str(source)).name or 'policy'}-{sha[:16]}.onnx"
    if out.is_file():
        return out
    try:
        from resform.deployment.export import export_onnx
    except ImportError as exc:
        raise FlightError(
            f"policy '{source}' has no policy.onnx exported from its weights, and exporting "
            f"one needs torch ({exc}); run 'resform export --policy {source} --out FILE' "
            "where torch is installed and fly with policy.source = FILE") from exc

    cache.mkdir(parents=True, exist_ok=True)
    tmp = cache / f".{out.name}.{os.getpid()}.tmp.onnx"
    export_onnx(weights.parent, tmp)
    os.replace(tmp, out)
    return out


class OnnxPolicy:
    """The exported actor under onnxruntime (single-threaded by default): ``(self_obs [B, 10],
    nbr_obs [B, n_max, 6], nbr_mask [B, n_max]) -> action [B, 4]`` in [-1, 1]."""

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        self.path = Path(path)
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        inputs = {i.name: i for i in self.session.get_inputs()}
        missing = {"self_obs", "nbr_obs", "nbr_mask"} - set(inputs)
        if missing:
            raise FlightError(f"{path}: not a resform policy ONNX (inputs {sorted(inputs)})")
        shape_n = inputs["nbr_obs"].shape[1]
        self.n_max = int(self.metadata.get("n_max", shape_n if isinstance(shape_n, int) else 6))
        self.v_max = float(self.metadata.get("v_max", "3.0"))
        self.yaw_rate_max = float(self.metadata.get("yaw_rate_max", "1.5"))
        self.decision_period = int(self.metadata.get("decision_period", "1"))
        self.output = self.session.get_outputs()[0].name

    def __call__(self, self_obs: np.ndarray, nbr_obs: np.ndarray,
                 nbr_mask: np.ndarray) -> np.ndarray:
        return self.session.run([self.output], {
            "self_obs": np.ascontiguousarray(self_obs, dtype=np.float32),
            "nbr_obs": np.ascontiguousarray(nbr_obs, dtype=np.float32),
            "nbr_mask": np.ascontiguousarray(nbr_mask, dtype=bool)})[0]


# --------------------------------------------------------------------------------------------
# estimation, reference, control (no I/O)
# --------------------------------------------------------------------------------------------


class VelocityEstimator:
    """Per-drone filtered finite difference of mocap positions.

    A new sample (a new timestamp) gives ``raw = (p - p_prev) / dt``; the estimate follows it
    with a first-order low-pass ``v += (1 - exp(-dt / tau)) (raw - v)``. After a gap longer
    than ``max_gap`` or :meth:`invalidate` (a NaN pose) the next sample restarts the
    difference and the estimate is zero until then.
    """

    def __init__(self, n: int, tau: float, max_gap: float) -> None:
        self.tau = float(tau)
        self.max_gap = float(max_gap)
        self.vel = np.zeros((n, 3))
        self._prev = np.full((n, 3), np.nan)
        self._prev_t = np.full(n, np.nan)

    def update(self, i: int, pos: np.ndarray, t: float) -> None:
        pt = self._prev_t[i]
        if pt == t:
            return
        if not np.isfinite(pos).all():
            self.invalidate(i)
            return
        if np.isnan(pt) or t - pt > self.max_gap or t < pt:
            self.vel[i] = 0.0
        else:
            dt = t - pt
            raw = (pos - self._prev[i]) / dt
            alpha = 1.0 if self.tau <= 0 else 1.0 - math.exp(-dt / self.tau)
            self.vel[i] += alpha * (raw - self.vel[i])
        self._prev[i] = pos
        self._prev_t[i] = t

    def invalidate(self, i: int) -> None:
        self.vel[i] = 0.0
        self._prev_t[i] = np.nan


class LeaderReference:
    """``p*_1(t) = origin + f(t) - f(0)`` with its exact velocity and acceleration, tabulated
    once (every ``dt`` s, linear interpolation; the simulator's closed form evaluated with
    NumPy, :func:`~resform.simulation.trajectories.evaluate_numpy`). ``origin``
    may be set later (the leader's hover position at the start of the mission); beyond the
    table's end (``duration`` + 1 s) the reference stays at its last value."""

    def __init__(self, trajectory: Any, origin: np.ndarray, duration: float,
                 dt: float = 0.002) -> None:
        from resform.simulation.trajectories import evaluate_numpy

        self.dt = dt
        t = np.arange(0.0, duration + 1.0 + dt, dt, dtype=np.float64)
        pos, vel, acc = evaluate_numpy(trajectory, t)
        self._table = np.concatenate([pos - pos[:1], vel, acc], axis=-1)
        self.origin = np.asarray(origin, dtype=float)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = min(max(t, 0.0), (len(self._table) - 1) * self.dt) / self.dt
        k = min(int(x), len(self._table) - 2)
        w = x - k
        row = (1.0 - w) * self._table[k] + w * self._table[k + 1]
        return self.origin + row[:3], row[3:6], row[6:9]


@dataclass
class FormationOutput:
    """One tick's formation computation. ``cmd`` ``[N, 3]`` world velocity (limited);
    ``attacked``/``link_up`` ``[F]``; ``action`` ``[F, 4]`` raw policy output; observation
    arrays as fed to the ONNX model."""

    cmd: np.ndarray
    attacked: np.ndarray
    link_up: np.ndarray
    action: np.ndarray
    self_obs: np.ndarray
    nbr_obs: np.ndarray
    nbr_mask: np.ndarray


class FormationController:
    """Leader law + followers' policy for one tick, from arrays (no I/O, no safety state).

    ``step(pos, vel, usable, ref_p, ref_v, ref_a)``: ``pos``/``vel`` ``[N, 3]`` ENU (leader
    row 0, followers by order), ``usable`` ``[N]`` bool (an unusable drone is nobody's
    neighbour). The observation is built by ``resform.simulation.observation`` (batch 1).
    """

    def __init__(self, cfg: FlightConfig, policy: OnnxPolicy) -> None:
        self.cfg = cfg
        self.policy = policy
        n = cfg.n_drones
        self.n = n
        self.f = n - 1
        self.n_meas = min(n - 1, policy.n_max)
        # NumPy arrays through the simulator's array-API observation code (no torch).
        self.offsets_all = np.asarray(cfg.offsets_all, dtype=np.float32)
        self.self_mask = follower_self_mask(self.f, xp=xnp)
        fnames = [d.name for d in cfg.followers]
        self.att_pos = np.asarray([[a.position for a in cfg.attackers]],
                                  dtype=np.float32).reshape(1, len(cfg.attackers), 3)
        self.att_range = np.asarray([a.range for a in cfg.attackers], dtype=np.float32)
        self.att_targets = np.asarray(
            [[a.targets is None or nm in a.targets for nm in fnames] for a in cfg.attackers],
            dtype=bool).reshape(len(cfg.attackers), self.f)
        self.v_max = np.asarray(cfg.limits.v_max, dtype=float)
        self.kp = cfg.control.leader_kp
        self._nbr = np.zeros((self.f, policy.n_max, 6), dtype=np.float32)
        self._mask = np.zeros((self.f, policy.n_max), dtype=bool)
        self._far = _FAR * (1.0 + np.arange(n))[:, None] * np.array([1.0, 0.0, 0.0])
        self._held: np.ndarray | None = None
        self._calls = 0
        self.warm_up()

    def warm_up(self, ticks: int = 3) -> None:
        """Run the tick's code a few times on a formation at rest: the first onnxruntime
        calls are slow (lazy initialisation) and must not stall the first tick
        of a mission."""
        pos = np.asarray(self.cfg.offsets_all, dtype=float) + np.array([0.0, 0.0, 1.0])
        usable = np.ones(self.n, dtype=bool)
        z = np.zeros(3)
        for _ in range(ticks):
            self.step(pos, np.zeros_like(pos), usable, pos[0], z, z)
        self._held = None
        self._calls = 0

    def attacked(self, pos: np.ndarray) -> np.ndarray:
        """``[F]`` bool: follower jammed by a virtual attacker (on its measured position)."""
        if self.f == 0:
            return np.zeros((0,), dtype=bool)
        p = np.nan_to_num(pos[1:], nan=_FAR).astype(np.float32)[None]
        return under_attack(p, self.att_pos, self.att_range, self.att_targets)[0]

    def leader_command(self, p1: np.ndarray, ref_p: np.ndarray, ref_v: np.ndarray
                       ) -> np.ndarray:
        return clip_velocity(ref_v + self.kp * (ref_p - p1), self.v_max)

    def step(self, pos: np.ndarray, vel: np.ndarray, usable: np.ndarray, ref_p: np.ndarray,
             ref_v: np.ndarray, ref_a: np.ndarray) -> FormationOutput:
        if self.f == 0:  # the leader alone (a first flight)
            cmd = self.leader_command(pos[0], ref_p, ref_v)[None]
            e = np.zeros((0,), dtype=bool)
            return FormationOutput(cmd, e, e, np.zeros((0, 4), np.float32),
                                   np.zeros((0, 10), np.float32), self._nbr.copy(),
                                   self._mask.copy())
        pos_obs = np.where(usable[:, None], pos, self._far)
        pos_obs = np.nan_to_num(pos_obs, nan=_FAR)
        vel_obs = np.where(usable[:, None], np.nan_to_num(vel), 0.0)
        pos_t = pos_obs.astype(np.float32)[None]
        vel_t = vel_obs.astype(np.float32)[None]
        acc_t = np.asarray(ref_a, dtype=np.float32)[None]
        attacked_t = under_attack(pos_t[:, 1:], self.att_pos, self.att_range, self.att_targets)
        link_up = ~attacked_t
        meas = measure(pos_t, vel_t, acc_t, link_up, self.offsets_all, self.cfg.comm_range,
                       self.n_meas, self_mask=self.self_mask)
        obs = policy_observation(meas, dual_mode=self.cfg.policy.dual_mode)
        self_obs = obs.self_obs[0]
        self._nbr[:, :self.n_meas] = obs.nbr_obs[0]
        self._mask[:, :self.n_meas] = obs.nbr_mask[0]
        hold = self.cfg.policy.hold_ticks
        if self._held is None or self._calls % hold == 0:
            self._held = self.policy(self_obs, self._nbr, self._mask)
        self._calls += 1
        action = self._held
        cmd = np.zeros((self.n, 3))
        cmd[0] = self.leader_command(pos[0], ref_p, ref_v)
        cmd[1:] = clip_velocity(action[:, :3].astype(float) * self.policy.v_max, self.v_max)
        return FormationOutput(cmd, attacked_t[0], link_up[0], action,
                               self_obs, self._nbr.copy(), self._mask.copy())


# --------------------------------------------------------------------------------------------
# runtime
# --------------------------------------------------------------------------------------------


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
    "simulated"``), ``policy`` (an :class:`OnnxPolicy`).
    """

    def __init__(self, cfg: FlightConfig, *, dry_run: bool = False,
                 duration: float | None = None, pose_source: PoseSource | None = None,
                 links: Mapping[str, DroneLink] | None = None, swarm: Any = None,
                 pose_providers: Mapping[str, PoseProvider] | None = None,
                 policy: OnnxPolicy | None = None, log_path: str | Path | None = None,
                 install_signal_handlers: bool = False, read_stdin: bool = False,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if duration is not None:
            if not duration > 0:
                raise ValueError(f"--duration must be > 0, got {duration}")
            cfg = cfg.with_(duration=float(duration))
        self.cfg = cfg
        self.dry_run = dry_run
        self.clock = clock
        self.names = cfg.names
        self.n = cfg.n_drones
        self._install_signals = install_signal_handlers
        self._read_stdin = read_stdin
        self._given_source = pose_source
        self._given_links = dict(links) if links is not None else None
        self._given_swarm = swarm
        self._providers = dict(pose_providers) if pose_providers is not None else None
        if policy is None:
            policy = OnnxPolicy(resolve_policy_onnx(cfg.policy.source, cfg.policy.onnx_cache))
        self.policy = policy
        self.controller = FormationController(cfg, policy)
        self.log_path = Path(log_path) if log_path is not None else self._default_log_path()
        self.safety = SafetyMonitor(self.names, cfg.limits, on_event=self._on_event)
        self.links: dict[str, DroneLink] = {}
        #: (drone index, link) of links that take the optional pose hooks (a Crazyflie)
        self._pose_links: list[tuple[int, Any]] = []
        self.fakes: dict[str, Any] = {}
        self.mocap: PoseSource | None = None
        self._owned: list[Callable[[], None]] = []
        self._log: FlightLogWriter | None = None
        self._phases: list[tuple[float, str]] = []
        self.phase = "init"
        self._workers: dict[int, threading.Thread] = {}
        self._takeoff_ok: dict[int, bool] = {}
        # per-drone state
        n = self.n
        self.estimator = VelocityEstimator(n, cfg.control.velocity_filter_tau,
                                           max_gap=max(cfg.limits.mocap_timeout, 0.05))
        self.pos = np.full((n, 3), np.nan)
        self.yaw = np.zeros(n)
        self.usable = np.zeros(n, dtype=bool)
        self._last_good_t = np.full(n, -math.inf)
        self._invalid_since: list[float | None] = [None] * n
        self._last_pose_t = np.full(n, np.nan)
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
        self.safety.request_land_all(self.clock(), reason, "requested")

    def request_emergency(self, reason: str = "user_emergency") -> None:
        """Motors off on every drone now (thread-safe, non-blocking)."""
        self.safety.request_emergency(self.clock(), reason)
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
        self._on_event(SafetyEvent(self.clock(), kind, None if drone is None
                                   else self.names[drone], "none", detail))

    def _set_phase(self, phase: str) -> None:
        t = self.clock()
        self.phase = phase
        self._phases.append((t, phase))
        logger.info("phase %s (t=%.3f)", phase, t)
        if self._log is not None:
            self._log.phase(t, phase)

    def _make_fakes(self) -> None:
        from resform.deployment.fake_tello import FakeTello

        swarm = self._swarm()
        for d in self.cfg.drones:
            gain = d.rc_gain or self.cfg.tello.rc_gain
            fake = FakeTello(d.ip, d.port, state_port=swarm.state_address[1],
                             initial_pose=d.start or (0.0, 0.0, 0.0, 0.0),
                             max_speed=100.0 / gain, takeoff_duration=1.0, land_speed=1.0,
                             name=f"fake-{d.name}").start()
            self.fakes[d.name] = fake
            self._owned.append(fake.stop)

    def _swarm(self) -> Any:
        if self._given_swarm is None:
            from resform.deployment.tello import TelloSwarmSocket

            t = self.cfg.tello
            local = "127.0.0.1" if all(d.link == "fake_tello" for d in self.cfg.drones) \
                else t.local_address
            self._given_swarm = TelloSwarmSocket(local, t.command_port, t.state_port)
            self._owned.append(self._given_swarm.close)
        return self._given_swarm

    def _make_links(self) -> None:
        if self._given_links is not None:
            missing = [nm for nm in self.names if nm not in self._given_links]
            if missing:
                raise FlightError(f"no link given for {missing}")
            self.links = {nm: self._given_links[nm] for nm in self.names}
            self._pose_links = _pose_hook_links(self.links, self.names)
            return
        swarm = None  # the Tellos' shared socket, opened for the first Tello
        t = self.cfg.tello
        lim = self.cfg.limits
        for d in self.cfg.drones:
            if d.link == "crazyflie":
                from resform.deployment.crazyflie import CrazyflieLink

                link: DroneLink = CrazyflieLink(
                    str(d.uri), takeoff_height=lim.takeoff_height, v_max=lim.v_max,
                    yaw_rate_max=lim.yaw_rate_max, name=d.name)
                self.links[d.name] = link
                self._owned.append(link.close)
                continue
            if swarm is None:
                swarm = self._swarm()
            ip, port = self.fakes[d.name].address if d.name in self.fakes else (d.ip, d.port)
            link = swarm.link(ip, port, rc_gain=d.rc_gain or t.rc_gain,
                              yaw_gain=d.yaw_gain or t.yaw_gain,
                              vz_gain=d.vz_gain if d.vz_gain is not None else t.vz_gain,
                              command_timeout=t.command_timeout, motion_timeout=t.motion_timeout,
                              retries=t.retries, alive_timeout=t.alive_timeout, name=d.name)
            self.links[d.name] = link
            self._owned.append(link.close)
        self._pose_links = _pose_hook_links(self.links, self.names)

    def _make_mocap(self) -> None:
        if self._given_source is not None:  # started here (idempotent), never stopped here
            self.mocap = self._given_source
            self.mocap.start()
            return
        providers = self._providers
        if providers is None and self.fakes:
            providers = {d.rigid_body: self.fakes[d.name] for d in self.cfg.drones}
        self.mocap = make_pose_source(self.cfg, providers)
        self.mocap.start()
        self._owned.append(self.mocap.stop)

    # -- the flight ------------------------------------------------------------------------------

    def run(self) -> FlightResult:
        self._log = FlightLogWriter(self.log_path)
        c = self.cfg
        self._log.header(
            name=c.name, t0=self.clock(), dry_run=self.dry_run, drones=self.names,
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
                    t_end = self.clock() + c.limits.hover_settle_s
                    self._loop("hover", lambda: self.clock() >= t_end)
                if not self._stopping():
                    self._set_phase("mission")
                    self._enter_mission()
                    self._loop("mission", lambda: self.mission_time >= c.duration)
            except _Abort as exc:
                reason = f"aborted:{exc}"
            except KeyboardInterrupt:  # no SIGINT handler installed: still land everyone
                self.safety.request_land_all(self.clock(), "keyboard_interrupt")
            except Exception as exc:  # noqa: BLE001 - never crash with drones in the air
                reason = f"error:{type(exc).__name__}"
                self._on_event(SafetyEvent(self.clock(), "runtime_error", None, "land_all",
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
                    self.safety.request_land_all(self.clock(), "mission_complete"
                                                 if reason == "completed" else "shutdown")
                if any(s in (DroneStatus.LANDING,) for s in self.safety.status):
                    self._set_phase("land")
                    t_end = self.clock() + c.limits.land_timeout
                    self._loop("land", lambda: self._all_down() or self.clock() >= t_end)
                    if not self._all_down():
                        self._info("land_timeout", None, "not every drone reported down")
            except Exception as exc:  # noqa: BLE001
                logger.exception("error while landing")
                self._on_event(SafetyEvent(self.clock(), "runtime_error", None, "land_all",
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
        for fn in reversed(self._owned):
            try:
                fn()
            except Exception:  # noqa: BLE001
                logger.exception("closing %s", fn)
        self._owned.clear()

    def _stopping(self) -> bool:
        return self.safety.landing_all or self.safety.emergency

    # -- phases ----------------------------------------------------------------------------------

    def _connect(self) -> None:
        if any(d.link == "fake_tello" for d in self.cfg.drones) and self._given_links is None:
            self._make_fakes()
        try:
            self._make_mocap()
            assert self.mocap is not None
            self.mocap.wait_for([d.rigid_body for d in self.cfg.drones],
                                timeout=self.cfg.mocap.connect_timeout, require_valid=False)
        except MocapError as exc:
            self._on_event(SafetyEvent(self.clock(), "mocap_connect_failed", None, "abort",
                                       str(exc)))
            raise _Abort("mocap_connect_failed") from exc
        if self.dry_run:
            return
        self._make_links()
        for nm, link in self.links.items():
            try:
                link.connect(timeout=self.cfg.limits.connect_timeout)
            except LinkError as exc:
                self._on_event(SafetyEvent(self.clock(), "connect_failed", nm, "abort",
                                           str(exc)))
                raise _Abort("connect_failed") from exc

    def _preflight(self) -> None:
        now = self.clock()
        if not self.dry_run:
            battery = [self.links[nm].battery() for nm in self.names]
            self._info("battery", None, ", ".join(f"{nm} {b}%" for nm, b in
                                                  zip(self.names, battery, strict=True)))
            if not self.safety.preflight_battery(self.clock(), battery):
                raise _Abort("battery")
        self._read_poses(self.clock())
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
            self.safety.event(self.clock(), "takeoff_failed", i, "land_all", str(exc))
            self.safety.request_land_all(self.clock(), "takeoff_failed", self.names[i])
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
            self._on_event(SafetyEvent(self.clock(), "land_failed", self.names[i], "none",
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
        next_t = self.clock()
        while True:
            self._handle_sigints()
            if self.safety.emergency:
                self._emergency_links()
                return
            if phase != "land" and self._stopping():
                return
            if done():
                return
            start = self.clock()
            try:
                self._tick(phase, start)
            except Exception as exc:  # noqa: BLE001 - the loop never dies; land instead
                logger.exception("tick failed")
                if not self.safety.landing_all:
                    self.safety.request_land_all(self.clock(), "runtime_error", repr(exc))
                    self._hold_all_links()
                    self._dispatch_landings()
                if phase != "land":
                    return
            next_t += period
            now = self.clock()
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
        poses = self.mocap.latest()
        timeout = self.cfg.limits.mocap_timeout
        faults: list[tuple[str, float] | None] = []
        for i, d in enumerate(self.cfg.drones):
            p = poses.get(d.rigid_body)
            if p is not None and p.valid:
                self._invalid_since[i] = None
                if now - p.timestamp <= timeout:
                    self.pos[i] = p.position
                    self.yaw[i] = p.yaw
                    self._last_good_t[i] = p.timestamp
                    self.usable[i] = True
                    self.estimator.update(i, np.asarray(p.position, dtype=float),
                                          p.timestamp)
                    faults.append(None)
                    continue
                observed = p.timestamp + timeout
                self.usable[i] = False
                faults.append(("mocap_lost", observed))
                continue
            self.usable[i] = False
            self.estimator.invalidate(i)
            if p is None:
                faults.append(("mocap_lost", self._last_good_t[i] + timeout
                               if math.isfinite(self._last_good_t[i]) else now))
                continue
            if self._invalid_since[i] is None:
                self._invalid_since[i] = p.timestamp
            faults.append(("pose_invalid", self._invalid_since[i]))
        return faults

    def _tick(self, phase: str, now: float) -> None:
        c = self.cfg
        lim = c.limits
        n = self.n
        t_start = time.perf_counter()
        faults = self._read_poses(now)
        safety = self.safety
        safety.check_poses(now, faults)
        safety.check_geofence(now, self.pos, self.usable,
                              observed_at=[self._last_good_t[i] for i in range(n)])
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
            cmd[:] = out.cmd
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
        body = world_to_body(cmd, self.yaw)

        # -- send --
        #: seconds from reading the poses to the commands being ready (benchmarks)
        self.tick_compute_s = time.perf_counter() - t_start
        for i, link in self._pose_links:  # Crazyflies: this tick's yaw, fresh mocap position
            link.set_yaw(float(self.yaw[i]))
            if self.usable[i]:
                link.send_external_position(*(float(v) for v in self.pos[i]))
        sent: list[list[float] | None] = [None] * n
        for i, nm in enumerate(self.names):
            if modes[i] == "none":
                continue
            b = [float(body[i, 0]), float(body[i, 1]), float(body[i, 2]), float(yaw_rate[i])]
            sent[i] = b
            if self.dry_run:
                continue
            try:
                self.links[nm].send_velocity_body(*b)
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


def _pose_hook_links(links: Mapping[str, Any], names: list[str]) -> list[tuple[int, Any]]:
    """The links whose class overrides :class:`DroneLink`'s no-op pose hooks."""
    out = []
    for i, nm in enumerate(names):
        cls = type(links[nm])
        if any(getattr(cls, h, None) not in (None, getattr(DroneLink, h))
               for h in ("set_yaw", "send_external_position")):
            out.append((i, links[nm]))
    return out


def make_pose_source(cfg: FlightConfig,
                     providers: Mapping[str, PoseProvider] | None = None) -> PoseSource:
    """The (not yet started) pose source of ``cfg.mocap``: a NatNet client, or a simulated
    source over ``providers`` (rigid-body name -> provider, e.g. fake drones)."""
    m = cfg.mocap
    if m.kind == "natnet":
        from resform.deployment.mocap import NatNetPoseSource

        ids = [d.rigid_body_id for d in cfg.drones]
        bodies = ({d.rigid_body: d.rigid_body_id for d in cfg.drones}
                  if all(i is not None for i in ids) else None)
        return NatNetPoseSource(m.server, m.command_port, local_address=m.local_address,
                                bodies=bodies, axes=m.axes, scale=m.scale,  # type: ignore
                                connect_timeout=m.connect_timeout,
                                backend=m.backend)  # type: ignore[arg-type]
    from resform.deployment.mocap import SimulatedPoseSource

    if providers is None:
        raise FlightError("mocap.kind = 'simulated' needs fake_tello drones (or pose providers "
                          "handed to the runtime)")
    return SimulatedPoseSource(providers, rate_hz=m.rate_hz,
                               position_noise_std=m.position_noise_std, seed=0)


def fly(cfg: FlightConfig, **kwargs: Any) -> FlightResult:
    """Run one flight (see :class:`FlightRuntime` for the keyword arguments)."""
    return FlightRuntime(cfg, **kwargs).run()


# --------------------------------------------------------------------------------------------
# rc gain calibration
# --------------------------------------------------------------------------------------------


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
    its duration. A stale or invalid pose, or a pose outside the geofence, lands the drone
    at once and raises :class:`FlightError`. Leave at least ``max(steps)/100 * v_rc100 *
    step_s`` metres of room along the axis (about 0.75 m for rc 50 at 1 m/s per 100 rc
    for 1.5 s).
    """
    from resform.deployment.safety import inside_geofence

    if axis not in _RC_AXIS:
        raise ValueError(f"axis must be one of {sorted(_RC_AXIS)}, got {axis!r}")
    if not steps or any(not 0 < abs(r) <= 100 for r in steps):
        raise ValueError(f"rc steps must be in 1..100, got {steps}")
    d = next((x for x in cfg.drones if x.name == drone), None)
    if d is None:
        raise ValueError(f"no drone named {drone!r} in the config ({cfg.names})")
    lim, t = cfg.limits, cfg.tello
    owned: list[Callable[[], None]] = []
    try:
        if link is None:
            if swarm is None:
                from resform.deployment.tello import TelloSwarmSocket

                swarm = TelloSwarmSocket(t.local_address, t.command_port, t.state_port)
                owned.append(swarm.close)
            link = swarm.link(d.ip, d.port, rc_gain=d.rc_gain or t.rc_gain,
                              yaw_gain=d.yaw_gain or t.yaw_gain,
                              command_timeout=t.command_timeout,
                              motion_timeout=t.motion_timeout, retries=t.retries,
                              alive_timeout=t.alive_timeout, name=d.name)
            owned.append(link.close)
        if pose_source is None:
            pose_source = make_pose_source(cfg, pose_providers)
            owned.append(pose_source.stop)
        pose_source.start()
        pose_source.wait_for([d.rigid_body], timeout=cfg.mocap.connect_timeout)
        link.connect(timeout=lim.connect_timeout)
        bat = link.battery()
        if bat is None or bat < lim.battery_min:
            raise FlightError(f"{drone}: battery {bat}% below battery_min {lim.battery_min}%")
        period = 1.0 / rate_hz

        def pose() -> tuple[np.ndarray, float, float]:
            p = pose_source.latest().get(d.rigid_body)
            now = time.monotonic()
            if p is None or not p.is_fresh(lim.mocap_timeout, now) or not inside_geofence(
                    p.position, lim.geofence_low, lim.geofence_high):
                link.land()
                raise FlightError(f"{drone}: pose lost, invalid or outside the geofence "
                                  f"({p}); landed")
            return np.asarray(p.position, dtype=float), p.yaw, p.timestamp

        p0, yaw0, _ = pose()
        target = np.array([p0[0], p0[1], p0[2] + lim.takeoff_height])
        link.takeoff()

        def hold(seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                p, yaw, _ = pose()
                v = clip_velocity(cfg.control.hold_kp * (target - p), lim.v_max)
                b = world_to_body(v[None], np.array([yaw]))[0]
                link.send_velocity_body(b[0], b[1], b[2], 0.0)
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
            assert mid is not None
            dt = last[2] - mid[2]
            v_world = (last[0] - mid[0]) / max(dt, 1e-3)
            return float(world_to_body(v_world[None], np.array([mid[1]]))[0,
                                                                          _BODY_AXIS[axis]])

        hold(settle_s)
        samples: list[tuple[int, float]] = []
        for r in steps:
            samples.append((int(r), step(r)))
            hold(1.0)
            samples.append((-int(r), step(-r)))
            hold(1.0)
        link.land()
    finally:
        for fn in reversed(owned):
            with contextlib.suppress(Exception):
                fn()
    rc = np.array([s[0] for s in samples], dtype=float)
    sp = np.array([s[1] for s in samples])
    k = float(rc @ sp / (rc @ rc))  # m/s per rc unit
    if not k > 0:
        raise FlightError(f"{drone}: the drone did not move with the rc steps ({samples})")
    resid = float(np.sqrt(np.mean((sp - k * rc) ** 2)))
    return CalibrationResult(drone, axis, samples, 1.0 / k, resid)
