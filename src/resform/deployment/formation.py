"""The formation logic of one control tick, from arrays to world velocity commands: no I/O,
no clocks, no safety state, so each part is unit-tested alone (``tests/test_flight.py``).

* :class:`PoseTracker`: the latest usable pose of each drone (valid and younger than
  ``limits.mocap_timeout``) and, for the others, the fault the safety monitor acts on;
* :class:`VelocityEstimator`: per drone a finite difference between consecutive distinct
  mocap samples, low-passed with time constant ``control.velocity_filter_tau`` (reset after a
  gap or an invalid pose);
* :class:`LeaderReference`: the leader's path ``p*_1(t) = p_hover + f(t) - f(0)``
  (``resform.simulation.trajectories``) with its velocity and acceleration, tabulated;
* :class:`FormationController`: the leader's tracking law
  ``v_1 = v*_1(t) + k_p (p*_1(t) - p_1)`` and the followers' observation with THE training
  code -- ``under_attack`` (virtual jammers), ``measure`` and ``policy_observation`` from
  ``resform.simulation.observation`` on batch-1 NumPy arrays (that code is array-API
  generic; flying needs no torch), the configured formation (``offsets_all``, leader row 0),
  ``comm_range`` and ``n_max = min(N - 1, policy n_max)`` -- so any swarm flies any policy:
  with more drones in range than the model's ``n_max`` the nearest ``n_max`` are kept (what
  ``resform.learning.policies.fit_neighbour_buffer`` does in simulation), with fewer other
  drones the buffer is zero-padded (masked) to the ONNX model's ``n_max``, the input of a
  neighbourhood with fewer drones in range -- then the policy (one batch of all followers);
  ``action[:3] * v_max`` (the training ``v_max`` from the ONNX metadata) is the world
  velocity command, clipped per axis to ``limits.v_max``. The policy's yaw channel is not
  flown (the runtime holds each heading instead). With a learning-free law
  (:class:`~resform.deployment.policy.LawPolicy`, ``policy.source = "relay-reference"``,
  ...) the same measurements go to the law every tick instead, and its velocity command,
  clipped the same way, is flown. An ONNX policy flying ``relay-sensed``'s law plus a
  learned correction (:func:`flies_relay_sensed_law`: the shipped ``gat-dr``) with
  ``control.law_latency > 0`` has that law swapped for ``relay-ahead``'s, predicting
  ``round(law_latency x control_hz)`` ticks ahead
  (:class:`~resform.control.laws.AheadBackbone`), as ``ahead-gat-dr`` in simulation.
  ``policy.source = "sep-<name>"`` flies ``name`` with the separation push of
  :mod:`resform.control.separation` added to each follower's command (the simulator's
  ``sep-<name>``): away from the sensed drones closer than twice the collision distance,
  predicted ``control.law_latency`` ahead and then to their closest approach within
  ``separation.HORIZON`` (0.3 s), then clipped to ``limits.v_max`` again; a
  policy's or law's remembered commands stay its own, without the push.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import array_api_compat.numpy as xnp
import numpy as np

from resform.control.laws import AheadBackbone
from resform.control.separation import HORIZON, separated_command
from resform.deployment.errors import FlightError
from resform.deployment.flight_config import FlightConfig
from resform.deployment.policy import LawPolicy, OnnxPolicy, separation_source
from resform.deployment.pose import Pose
from resform.deployment.safety import clip_velocity
from resform.simulation import memory as leader_memory
from resform.simulation import schema
from resform.simulation.observation import (
    follower_self_mask,
    measure,
    policy_observation,
    under_attack,
)

logger = logging.getLogger(__name__)

__all__ = [
    "FormationController",
    "FormationOutput",
    "LeaderReference",
    "PoseTracker",
    "VelocityEstimator",
]

#: a drone whose pose may not be used is placed this far away for the observation, so it is
#: nobody's neighbour (distinct per drone, so they are not each other's either)
_FAR = 1.0e4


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


#: one drone's pose fault: ``(kind, observed_at)``, kind ``"mocap_lost"`` or ``"pose_invalid"``
PoseFault = tuple[str, float] | None


class PoseTracker:
    """Each drone's last usable pose (``pos`` ``[N, 3]``, ``yaw`` ``[N]``, ``usable`` ``[N]``,
    updated in place), its velocity estimate, and the fault of each pose that is not usable.

    A pose is usable when it is valid and no older than ``mocap_timeout``. :meth:`update`
    returns per drone ``None`` or ``(kind, observed_at)``: ``"mocap_lost"`` (stale or
    missing; observable ``mocap_timeout`` after the last good sample) or ``"pose_invalid"``
    (observable since the first invalid sample), as
    :meth:`~resform.deployment.safety.SafetyMonitor.check_poses` takes them.
    """

    def __init__(self, bodies: Sequence[str], mocap_timeout: float, velocity_tau: float) -> None:
        n = len(bodies)
        self.bodies = list(bodies)
        self.timeout = float(mocap_timeout)
        self.estimator = VelocityEstimator(n, velocity_tau, max_gap=max(self.timeout, 0.05))
        self.pos = np.full((n, 3), np.nan)
        self.yaw = np.zeros(n)
        self.usable = np.zeros(n, dtype=bool)
        #: receive time of each drone's last usable pose (-inf before one)
        self.last_good_t = np.full(n, -math.inf)
        self._invalid_since: list[float | None] = [None] * n

    def update(self, poses: Mapping[str, Pose], now: float) -> list[PoseFault]:
        timeout = self.timeout
        faults: list[PoseFault] = []
        for i, body in enumerate(self.bodies):
            p = poses.get(body)
            if p is not None and p.valid:
                self._invalid_since[i] = None
                if now - p.timestamp <= timeout:
                    self.pos[i] = p.position
                    self.yaw[i] = p.yaw
                    self.last_good_t[i] = p.timestamp
                    self.usable[i] = True
                    self.estimator.update(i, np.asarray(p.position, dtype=float),
                                          p.timestamp)
                    faults.append(None)
                    continue
                self.usable[i] = False
                faults.append(("mocap_lost", p.timestamp + timeout))
                continue
            self.usable[i] = False
            self.estimator.invalidate(i)
            if p is None:
                faults.append(("mocap_lost", self.last_good_t[i] + timeout
                               if math.isfinite(self.last_good_t[i]) else now))
                continue
            if self._invalid_since[i] is None:
                self._invalid_since[i] = p.timestamp
            faults.append(("pose_invalid", self._invalid_since[i]))
        return faults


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
    """One tick's formation computation. ``cmd`` ``[N, 3]`` world velocity (limited, the
    separation push of ``sep-<name>`` included); ``attacked``/``link_up`` ``[F]``;
    ``action`` ``[F, 4]`` raw policy output (a law's: its command over ``limits.v_max``),
    without the push; observation arrays as fed to the ONNX model."""

    cmd: np.ndarray
    attacked: np.ndarray
    link_up: np.ndarray
    action: np.ndarray
    self_obs: np.ndarray
    nbr_obs: np.ndarray
    nbr_mask: np.ndarray


def flies_relay_sensed_law(metadata: Mapping[str, str]) -> bool:
    """Whether an exported policy's action is ``relay-sensed``'s law plus a learned
    correction (its ONNX metadata: a residual actor on the velocity-reference law fed
    ``relay-sensed``'s inputs, refreshed every tick, with a ``law`` input), which
    ``control.law_latency`` may then predict ahead."""
    return (metadata.get("memory_source") == "relay-sensed-law"
            and metadata.get("residual_law") == "reference"
            and metadata.get("residual_source") == "memory"
            and metadata.get("law_refresh") == "1" and metadata.get("law_input") == "1")


class FormationController:
    """Leader law + followers' policy for one tick, from arrays (no I/O, no safety state).

    ``step(pos, vel, usable, ref_p, ref_v, ref_a)``: ``pos``/``vel`` ``[N, 3]`` ENU (leader
    row 0, followers by order), ``usable`` ``[N]`` bool (an unusable drone is nobody's
    neighbour). The observation is built by ``resform.simulation.observation`` (batch 1).
    """

    def __init__(self, cfg: FlightConfig, policy: OnnxPolicy | LawPolicy) -> None:
        self.cfg = cfg
        self.policy = policy
        self.law = policy if isinstance(policy, LawPolicy) else None
        meta = getattr(policy, "metadata", {})
        if meta.get("law_refresh", "0") == "1" and cfg.policy.hold_ticks > 1:
            # its law part must follow every tick; with hold_ticks = 1 the whole policy does
            raise FlightError(f"policy {meta.get('source', '')!r} refreshes its law between "
                              "decisions (law_refresh), which the runtime does by running it "
                              f"every tick: set policy.hold_ticks = 1, not "
                              f"{cfg.policy.hold_ticks}")
        n = cfg.n_drones
        self.n = n
        self.f = n - 1
        # measure() keeps the nearest n_meas in range: a swarm larger than the model's
        # buffer is cut to it; a smaller one leaves masked zero rows after n_meas.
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
        # A policy with leader memory: the runtime carries each follower's memory from tick
        # to tick (dead-reckoned over the tick period), as the simulator's controller does.
        self.memory: leader_memory.LeaderMemory | None = None
        self.dt = 1.0 / cfg.control.control_hz
        # sep-<name>: the push's lead is the rig's latency, as the simulator's is its delays
        self.separation_lead: float | None = (
            cfg.control.law_latency if separation_source(cfg.policy.source)[1] else None)
        self.d_safe = 2.0 * schema.COLLISION_DISTANCE
        # relay-sensed's law in the policy's action, predicted through the rig's latency
        self.ahead: AheadBackbone | None = None
        ticks = round(cfg.control.law_latency * cfg.control.control_hz)
        if self.law is None and ticks > 0:
            if flies_relay_sensed_law(meta):  # the law's tau: the one the ONNX is fed
                tau = float(policy.law[0]) if getattr(policy, "law", None) is not None \
                    else cfg.control.law_tau
                self.ahead = AheadBackbone(tau, self.dt, ticks, policy.v_max)
            else:
                logger.warning(
                    "control.law_latency = %s is ignored: policy %s does not fly "
                    "relay-sensed's law (an ONNX exported before 2026-12-24 lacks the "
                    "metadata that says so: re-export it)", cfg.control.law_latency,
                    meta.get("source", getattr(policy, "path", "")))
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
        self.memory = None
        if self.law is not None:
            self.law.reset()
        if self.ahead is not None:
            self.ahead.reset()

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
                                   np.zeros((0, getattr(self.policy, "self_dim", 10)), np.float32),
                                   self._nbr.copy(),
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
        if self.law is not None:
            return self._law_step(pos, ref_p, ref_v, meas, obs, attacked_t[0], link_up[0])
        self_obs = obs.self_obs
        if getattr(self.policy, "memory", False):
            self.memory, self_obs = leader_memory.observe(
                self.memory, meas, self_obs, self.dt,
                getattr(self.policy, "memory_source", "own"),
                getattr(self.policy, "leader_acc", False))
        self_obs = self_obs[0]
        self._nbr[:, :self.n_meas] = obs.nbr_obs[0]
        self._mask[:, :self.n_meas] = obs.nbr_mask[0]
        hold = self.cfg.policy.hold_ticks
        if self._held is None or self._calls % hold == 0:
            self._held = self.policy(self_obs, self._nbr, self._mask)
        self._calls += 1
        action = self._held
        if self.ahead is not None:  # every tick: a law_refresh policy is held for one
            action = self.ahead(action[None].astype(np.float32), meas)[0]
        cmd = np.zeros((self.n, 3))
        cmd[0] = self.leader_command(pos[0], ref_p, ref_v)
        cmd[1:] = clip_velocity(action[:, :3].astype(float) * self.policy.v_max, self.v_max)
        if self.ahead is not None:  # predict with what is flown, the runtime's limits
            # included (ahead is only made with ticks > 0; a drone held or landing is not
            # modelled)
            last = self.ahead.ahead.commands[-1]
            self.ahead.ahead.commands[-1] = cmd[1:][None].astype(last.dtype)
        self._separate(cmd, meas)
        return FormationOutput(cmd, attacked_t[0], link_up[0], action,
                               self_obs, self._nbr.copy(), self._mask.copy())

    def _separate(self, cmd: np.ndarray, meas: Any) -> None:
        """``sep-<name>``: add the separation push to the followers' rows of ``cmd`` (in
        place), clipped to ``limits.v_max``; nothing otherwise."""
        if self.separation_lead is not None:
            cmd[1:] = separated_command(cmd[None, 1:], meas, self.d_safe,
                                        self.separation_lead, self.v_max, HORIZON)[0]

    def _law_step(self, pos: np.ndarray, ref_p: np.ndarray, ref_v: np.ndarray, meas: Any,
                  obs: Any, attacked: np.ndarray, link_up: np.ndarray) -> FormationOutput:
        """The tick of a learning-free law: its velocity command on this tick's
        measurements (every tick; the law carries its own memory)."""
        assert self.law is not None
        cmd = np.zeros((self.n, 3))
        cmd[0] = self.leader_command(pos[0], ref_p, ref_v)
        cmd[1:] = clip_velocity(np.asarray(self.law.velocity_command(meas)[0], dtype=float),
                                self.v_max)
        action = np.zeros((self.f, 4), np.float32)
        action[:, :3] = cmd[1:] / self.v_max  # the law's, in [-1, 1] of the runtime's limits
        self._separate(cmd, meas)  # flown, not in the action (as an ONNX policy's)
        self._nbr[:, :self.n_meas] = obs.nbr_obs[0]
        self._mask[:, :self.n_meas] = obs.nbr_mask[0]
        return FormationOutput(cmd, attacked, link_up, action, obs.self_obs[0],
                               self._nbr.copy(), self._mask.copy())
