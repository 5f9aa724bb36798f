"""A batched rigid-body quadrotor with a cascaded controller (``docs/dynamics.md``).

The alternative to the point-mass plant of :mod:`resform.simulation.core`: the same
commands (a world-frame velocity command and a yaw rate, or a desired acceleration), but
the attitude is a state, the thrust acts along the body z axis only, the motors lag, and
the attitude and rate loops are real P loops with limits. Pure functions of a
:class:`QuadState`; every leading dimension (``[B, N]`` in the simulator) is a batch
dimension, no Python loop over drones; one fixed Python loop over the sub-steps.

Frames and conventions (as the rest of the project):
    World ENU (x east, y north, z up), gravity ``-g e_z``. Attitude: unit quaternion
    ``q = (w, x, y, z)`` rotating body vectors into the world (``v_world = R(q) v_body``);
    body FLU (x forward/nose, y left, z up, thrust along ``+z_b``). Angular velocity
    ``omega`` is in the body frame. Yaw is the heading of the nose, ZYX convention,
    ``psi = atan2(R10, R00)``, counter-clockwise (seen from above) positive, 0 along +x.

Plant (per drone, ``T`` collective thrust, ``tau`` body torque, ``J = diag(Jx, Jy, Jz)``,
``D = diag(dx, dy, dz)`` body-frame linear drag):

    p' = v
    m v' = T R e_z - m g e_z - R D R^T v
    q' = 1/2 q (x) (0, omega)
    J omega' = tau - omega x (J omega)
    T' = (T_cmd - T) / tau_m,   tau' = (tau_cmd - tau) / tau_m     (first-order motors)

with ``T_cmd in [thrust_min, thrust_max]`` and ``|tau_cmd_i| <= torque_max_i`` (so the
lagged ``T`` and ``tau`` stay within the same bounds).

Controller (two public layers):

1. :func:`velocity_loop`: ``a_des = clip_norm(k_vel (v_cmd - v), accel_max)``, the
   point-mass model's law with ``k_vel = 1 / tau``.
2. :func:`step`: from a desired acceleration (the follower's velocity loop or the
   leader's own tracking law) to the next state, ``substeps`` sub-steps of ``dt``; in each
   the inner loops run on the current state:

       f_des  = m (a_des + g e_z) + R D R^T v        thrust vector (drag feed-forward)
                then horizontal part clipped to |f_xy| <= f_z tan(tilt_max)
       T_cmd  = clip(f_des . R e_z, thrust_min, thrust_max)
       q_des  = attitude with body z along f_des and yaw psi_ref
       q_e    = conj(q) (x) q_des (shortest: w_e >= 0)
       w_des  = clip(2 k_att * vec(q_e) + psi_ref' R^T e_z, +-rate_max)
       tau_cmd= clip(J k_rate (w_des - omega) + omega x J omega, +-torque_max)

   ``psi_ref`` (the heading setpoint) is a state: it integrates the yaw-rate command,
   as PX4 does in velocity mode, held within ``rate_max_z / k_att_z`` of the heading
   (no wind-up when the command outruns the drone).

Integration of one sub-step ``h = dt / substeps`` (semi-implicit): motors exactly
(``x += (1 - exp(-h / tau_m)) (u - x)``); then ``omega`` by the implicit midpoint rule
(two fixed-point iterations), which keeps the torque-free ``omega x J omega`` term from
creating energy; then ``q <- q (x) exp(h omega_mid / 2)`` renormalised; then
``v <- v + h a`` with the new attitude, and ``p <- p + h (v_old + v_new) / 2`` (exact for a
constant acceleration over the sub-step, so free fall conserves energy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import torch

Vec3 = tuple[float, float, float]

GRAVITY = 9.81


class QuadState(NamedTuple):
    """Quadrotor state, any leading (batch) dims ``[...]`` (``[B, N]`` in the simulator).

    Shapes:
        pos ``[..., 3]`` (m, world), vel ``[..., 3]`` (m/s, world),
        quat ``[..., 4]`` (w, x, y, z; body -> world, unit),
        omega ``[..., 3]`` (rad/s, body), thrust ``[...]`` (N, motor state),
        torque ``[..., 3]`` (N m, body, motor state), yaw_ref ``[...]`` (rad, heading
        setpoint, wrapped to [-pi, pi)).
    """

    pos: torch.Tensor
    vel: torch.Tensor
    quat: torch.Tensor
    omega: torch.Tensor
    thrust: torch.Tensor
    torque: torch.Tensor
    yaw_ref: torch.Tensor


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical parameters, limits and controller gains of one drone type (SI units).

    Presets: :func:`preset` (``"crazyflie"``, ``"tello"``; sources in ``docs/dynamics.md``).
    Frozen and hashable, so ``torch.compile`` treats it as a constant.

    Physical: ``mass`` (kg); ``inertia`` diagonal (Jx, Jy, Jz) (kg m^2); ``thrust_min``,
    ``thrust_max`` collective thrust (N); ``torque_max`` per body axis (N m);
    ``motor_tau`` first-order motor time constant (s), on the collective thrust and the
    three torques alike (the same lag on each rotor thrust, through the linear mixer);
    ``drag`` body-frame linear drag coefficients (N s/m): F = -R diag(drag) R^T v.
    Controller: ``rate_max`` body-rate setpoint limit (rad/s); ``tilt_max`` (rad);
    ``accel_max`` norm limit of the velocity loop's acceleration (m/s^2); ``k_vel``
    velocity gain (1/s); ``k_att`` attitude gains (1/s); ``k_rate`` rate gains (1/s);
    ``substeps`` integration sub-steps per simulator step; ``gravity`` (m/s^2).
    """

    name: str
    mass: float
    inertia: Vec3
    thrust_min: float
    thrust_max: float
    torque_max: Vec3
    motor_tau: float
    drag: Vec3
    rate_max: Vec3
    tilt_max: float
    k_vel: float
    k_att: Vec3
    k_rate: Vec3
    accel_max: float = 8.0
    substeps: int = 8
    gravity: float = GRAVITY

    def __post_init__(self) -> None:
        positive = {"mass": self.mass, "motor_tau": self.motor_tau, "k_vel": self.k_vel,
                    "accel_max": self.accel_max, "gravity": self.gravity,
                    "tilt_max": self.tilt_max}
        for key, value in positive.items():
            if not value > 0.0:
                raise ValueError(f"QuadrotorParams.{key} must be > 0, got {value!r}")
        for key in ("inertia", "rate_max", "k_att", "k_rate"):
            if len(getattr(self, key)) != 3 or not all(v > 0 for v in getattr(self, key)):
                raise ValueError(f"QuadrotorParams.{key} must be 3 positive numbers")
        for key in ("torque_max", "drag"):
            if len(getattr(self, key)) != 3 or not all(v >= 0 for v in getattr(self, key)):
                raise ValueError(f"QuadrotorParams.{key} must be 3 numbers >= 0")
        if not 0.0 <= self.thrust_min <= self.thrust_max:
            raise ValueError("QuadrotorParams: need 0 <= thrust_min <= thrust_max")
        if not self.tilt_max < math.pi / 2:
            raise ValueError("QuadrotorParams.tilt_max must be < pi/2")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError("QuadrotorParams.substeps must be an int >= 1")

    @property
    def hover_thrust(self) -> float:
        """m g (N)."""
        return self.mass * self.gravity

    @property
    def thrust_to_weight(self) -> float:
        return self.thrust_max / self.hover_thrust

    @property
    def yaw_lead_max(self) -> float:
        """The most the heading setpoint leads the heading (rad): ``rate_max_z / k_att_z``."""
        return self.rate_max[2] / self.k_att[2]


# --- presets ---------------------------------------------------------------------------

def _crazyflie() -> QuadrotorParams:
    # Crazyflie 2.x; sources and derivations in docs/dynamics.md ("Presets").
    m, g = 0.027, GRAVITY
    f_hover = m * g / 4.0  # per rotor
    arm = 0.046  # centre to motor (92 mm motor-to-motor diagonal)
    kappa = 0.005964552  # yaw torque per unit rotor thrust (m), Förster 2015
    dxy = 2.0 * (arm / math.sqrt(2.0)) * f_hover  # roll/pitch torque keeping hover thrust
    dz = 4.0 * kappa * f_hover
    sum_omega = 7450.0  # rad/s, sum of the rotor speeds at hover (Förster's maps)
    return QuadrotorParams(
        name="crazyflie", mass=m, inertia=(16.6e-6, 16.6e-6, 29.3e-6),
        thrust_min=0.0, thrust_max=2.25 * m * g, torque_max=(dxy, dxy, dz),
        motor_tau=0.025, drag=(9.1785e-7 * sum_omega, 9.1785e-7 * sum_omega,
                               10.311e-7 * sum_omega),
        rate_max=(6.0, 6.0, 3.0), tilt_max=math.radians(45.0),
        # roll/pitch rate gain 0.5 / motor_tau: the rate loop with the motor lag at damping
        # 1/sqrt(2), ~3x the attitude gain, so the tilt does not overshoot tilt_max
        k_vel=2.0, k_att=(6.0, 6.0, 3.0), k_rate=(20.0, 20.0, 10.0))


def _tello() -> QuadrotorParams:
    # Ryze Tello / Tello EDU / RoboMaster TT: mass from the spec sheet, the rest scaled
    # from the Crazyflie (docs/dynamics.md says which numbers are estimates).
    cf = _crazyflie()
    m, g = 0.087, GRAVITY
    s_m = m / cf.mass  # mass ratio
    s_l = 1.2  # length ratio (arm ~55 mm against 46 mm)
    f_hover = m * g / 4.0
    arm = 0.055
    kappa = cf.torque_max[2] / (4.0 * cf.mass * g / 4.0) * s_l  # torque/thrust ~ prop size
    dxy = 2.0 * (arm / math.sqrt(2.0)) * f_hover
    dz = 4.0 * kappa * f_hover
    return QuadrotorParams(
        name="tello", mass=m, inertia=tuple(j * s_m * s_l ** 2 for j in cf.inertia),
        thrust_min=0.0, thrust_max=2.0 * m * g, torque_max=(dxy, dxy, dz),
        motor_tau=0.03, drag=tuple(d * s_m for d in cf.drag),
        rate_max=(5.0, 5.0, 3.0), tilt_max=math.radians(35.0),
        k_vel=1.8, k_att=(5.0, 5.0, 3.0), k_rate=(16.7, 16.7, 8.3))  # 0.5 / motor_tau


PRESETS = ("crazyflie", "tello")


def preset(name: str) -> QuadrotorParams:
    """The parameters of a drone type: ``"crazyflie"`` (Crazyflie 2.x, 27 g) or
    ``"tello"`` (Ryze Tello class, 87 g). Sources: ``docs/dynamics.md``."""
    if name == "crazyflie":
        return _crazyflie()
    if name == "tello":
        return _tello()
    raise ValueError(f"quadrotor preset: unknown {name!r}, expected one of {PRESETS}")


#: The controller never asks for a vertical thrust component below this fraction of m g.
_FZ_FLOOR = 0.05


def feasible_accel(params: QuadrotorParams) -> float:
    """The largest acceleration norm reachable in every direction (m/s^2), the distance
    from ``a = 0`` to the edge of the reachable set: up, ``T_max / m - g`` (thrust limit);
    the tilt limit makes the reachable accelerations a cone of half-angle ``tilt_max``
    around ``+z`` with its apex at ``-g e_z``, at distance ``g sin(tilt_max)`` (reached
    ``tilt_max`` below the horizontal: sideways alone allows ``g tan(tilt_max)``); down,
    ``g - max(thrust_min / m, 0.05 g)`` (the controller's floor on the vertical thrust)."""
    g = params.gravity
    return min(params.thrust_max / params.mass - g, g * math.sin(params.tilt_max),
               g - max(params.thrust_min / params.mass, _FZ_FLOOR * g))


def for_point_mass(params: QuadrotorParams, accel_max: float,
                   tau: float | None = None) -> QuadrotorParams:
    """``params`` with the point-mass model's limits (scenario ``[dynamics]``).

    ``accel_max`` becomes the velocity loop's norm limit; it must be reachable in every
    direction (:func:`feasible_accel`), else ``ValueError``. ``tau`` (optional): the
    point-mass time constant, mapped to ``k_vel = 1 / tau``; by default the preset's
    ``k_vel`` is kept, because the point-mass value (tau = 0.1 s, k_vel = 10 /s) is faster
    than these inner loops allow (``docs/dynamics.md``: the cascade rings above
    ``k_vel`` ~ 3 /s). ``v_max`` and ``yaw_rate_max`` have no counterpart here: they stay
    command clips (``core.follower_command``); keep ``yaw_rate_max <= rate_max[2]``.
    """
    reach = feasible_accel(params)
    if not 0.0 < accel_max <= reach:
        raise ValueError(f"for_point_mass: accel_max {accel_max} is not reachable by "
                         f"{params.name} (at most {reach:.2f} m/s^2 in every direction)")
    k_vel = params.k_vel if tau is None else 1.0 / tau
    return replace(params, accel_max=accel_max, k_vel=k_vel)


# --- quaternion helpers ----------------------------------------------------------------

def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a (x) b``. Shapes: ``[..., 4]`` (w, x, y, z), broadcast."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (the inverse of a unit quaternion). Shapes: ``[..., 4]``."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``R`` (body -> world) of a unit quaternion.

    Shapes: ``q [..., 4]`` -> ``[..., 3, 3]``; column j is body axis j in the world.
    """
    w, x, y, z = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [torch.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], dim=-1),
            torch.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], dim=-1),
            torch.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], dim=-1)]
    return torch.stack(rows, dim=-2)


def quat_from_euler(roll: torch.Tensor, pitch: torch.Tensor,
                    yaw: torch.Tensor) -> torch.Tensor:
    """``q = q_z(yaw) (x) q_y(pitch) (x) q_x(roll)`` (ZYX, ``R = Rz Ry Rx``).

    Shapes: each angle ``[...]`` (broadcast) -> ``[..., 4]``.
    """
    cr, sr = torch.cos(0.5 * roll), torch.sin(0.5 * roll)
    cp, sp = torch.cos(0.5 * pitch), torch.sin(0.5 * pitch)
    cy, sy = torch.cos(0.5 * yaw), torch.sin(0.5 * yaw)
    return torch.stack([cy * cp * cr + sy * sp * sr,
                        cy * cp * sr - sy * sp * cr,
                        cy * sp * cr + sy * cp * sr,
                        sy * cp * cr - cy * sp * sr], dim=-1)


def yaw_of(quat: torch.Tensor) -> torch.Tensor:
    """Heading (ZYX yaw) ``atan2(R10, R00)`` in (-pi, pi]: the nose's direction in the
    horizontal plane, counter-clockwise from +x. Shapes: ``[..., 4]`` -> ``[...]``."""
    w, x, y, z = quat.unbind(-1)
    return torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def tilt_of(quat: torch.Tensor) -> torch.Tensor:
    """Angle between body z and world z (rad), ``acos(R22)``. Shapes: ``[..., 4]`` ->
    ``[...]``."""
    _, x, y, _ = quat.unbind(-1)
    return torch.acos((1.0 - 2.0 * (x * x + y * y)).clamp(-1.0, 1.0))


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # torch.linalg.cross broadcasts too, but this spelled-out form fuses under inductor.
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=-1)


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def _clip_norm(a: torch.Tensor, max_norm: float) -> torch.Tensor:
    n = torch.linalg.vector_norm(a, dim=-1, keepdim=True)
    return a * torch.clamp(max_norm / n.clamp_min(1e-9), max=1.0)


# --- state constructors ----------------------------------------------------------------

def hover_state(params: QuadrotorParams, pos: torch.Tensor,
                yaw: torch.Tensor | None = None) -> QuadState:
    """At rest, level, heading ``yaw``, motors at hover thrust ``m g`` and zero torque.

    Shapes: ``pos [..., 3]``; ``yaw [...]`` (default 0) -> a :class:`QuadState` with the
    same leading dims, dtype and device as ``pos``.
    """
    lead = pos.shape[:-1]
    if yaw is None:
        yaw = pos.new_zeros(lead)
    yaw = yaw.to(pos.dtype).expand(lead)
    zero = torch.zeros_like(yaw)
    return QuadState(
        pos=pos.clone(), vel=torch.zeros_like(pos), quat=quat_from_euler(zero, zero, yaw),
        omega=torch.zeros_like(pos), thrust=torch.full_like(yaw, params.hover_thrust),
        torque=torch.zeros_like(pos), yaw_ref=_wrap(yaw))


# --- controller ------------------------------------------------------------------------

def velocity_loop(params: QuadrotorParams, v_cmd: torch.Tensor,
                  vel: torch.Tensor) -> torch.Tensor:
    """Desired acceleration of the velocity loop, as the point-mass model:

        a_des = clip_norm(k_vel (v_cmd - v), accel_max)

    Shapes: ``v_cmd``, ``vel`` ``[..., 3]`` (m/s, world) -> ``[..., 3]`` (m/s^2, world,
    the acceleration beyond hover: gravity is compensated by :func:`step`).
    """
    return _clip_norm(params.k_vel * (v_cmd - vel), params.accel_max)


def _desired_attitude(z_des: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Unit quaternion with body z along ``z_des`` (unit, z_des_z > 0) and ZYX yaw
    ``yaw`` exactly: with ``z' = Rz(-yaw) z_des = (sin(th) cos(ph), -sin(ph), cos(th)
    cos(ph))``, pitch ``th = atan2(z'_x, z'_z)`` and roll ``ph = atan2(-z'_y, |z'_xz|)``."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    zx = c * z_des[..., 0] + s * z_des[..., 1]
    zy = -s * z_des[..., 0] + c * z_des[..., 1]
    zz = z_des[..., 2]
    pitch = torch.atan2(zx, zz)
    roll = torch.atan2(-zy, torch.sqrt(zx * zx + zz * zz))
    return quat_from_euler(roll, pitch, yaw)


def _controller(params: QuadrotorParams, state: QuadState, acc_des: torch.Tensor,
                yaw_rate_cmd: torch.Tensor, rot: torch.Tensor, k: dict[str, torch.Tensor]
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Collective thrust and torque commands (before the motor lag), clipped."""
    m, g = params.mass, params.gravity
    body_v = (rot.transpose(-1, -2) @ state.vel.unsqueeze(-1)).squeeze(-1)
    drag_world = (rot @ (k["drag"] * body_v).unsqueeze(-1)).squeeze(-1)
    # Thrust vector: gravity, the commanded acceleration and the drag the airframe will
    # meet (a feed-forward that does what a real velocity loop's integral term does).
    f = m * acc_des + drag_world
    fz = (f[..., 2] + m * g).clamp_min(_FZ_FLOOR * m * g)  # never ask for downward thrust
    fxy = f[..., :2]
    n_xy = torch.linalg.vector_norm(fxy, dim=-1)
    # Tilt limit: keep the vertical component (altitude first), shorten the horizontal.
    scale = torch.clamp(fz * math.tan(params.tilt_max) / n_xy.clamp_min(1e-12), max=1.0)
    f = torch.cat([fxy * scale.unsqueeze(-1), fz.unsqueeze(-1)], dim=-1)
    z_body = rot[..., :, 2]
    thrust_cmd = (f * z_body).sum(-1).clamp(params.thrust_min, params.thrust_max)

    z_des = f / torch.linalg.vector_norm(f, dim=-1, keepdim=True)
    q_des = _desired_attitude(z_des, state.yaw_ref)
    q_err = quat_mul(quat_conj(state.quat), q_des)  # body-frame error rotation
    sign = torch.where(q_err[..., :1] < 0, -1.0, 1.0).to(q_err.dtype)  # shortest way
    # Yaw-rate feed-forward: the world z rate expressed in the body (third row of R).
    rate_des = (2.0 * k["k_att"] * sign * q_err[..., 1:]
                + yaw_rate_cmd.unsqueeze(-1) * rot[..., 2, :])
    rate_des = torch.maximum(torch.minimum(rate_des, k["rate_max"]), -k["rate_max"])

    j_omega = k["inertia"] * state.omega
    torque_cmd = k["inertia"] * k["k_rate"] * (rate_des - state.omega) + _cross(state.omega,
                                                                                 j_omega)
    torque_cmd = torch.maximum(torch.minimum(torque_cmd, k["torque_max"]), -k["torque_max"])
    return thrust_cmd, torque_cmd


def _constants(params: QuadrotorParams, like: torch.Tensor) -> dict[str, torch.Tensor]:
    return {key: like.new_tensor(getattr(params, key))
            for key in ("inertia", "drag", "rate_max", "torque_max", "k_att", "k_rate")}


def _substep(params: QuadrotorParams, state: QuadState, acc_des: torch.Tensor,
             yaw_rate_cmd: torch.Tensor, h: float, k: dict[str, torch.Tensor]) -> QuadState:
    m, g = params.mass, params.gravity
    rot = quat_to_rotmat(state.quat)
    thrust_cmd, torque_cmd = _controller(params, state, acc_des, yaw_rate_cmd, rot, k)

    # Motors: exact first-order update, so the state stays inside the command's bounds.
    alpha = -math.expm1(-h / params.motor_tau)
    thrust = state.thrust + alpha * (thrust_cmd - state.thrust)
    torque = state.torque + alpha * (torque_cmd - state.torque)

    # Euler's equations by the implicit midpoint rule (fixed-point iterations from an
    # explicit predictor): it conserves the rotational energy of omega x J omega.
    inertia = k["inertia"]
    omega0 = state.omega
    omega1 = omega0 + h * (torque - _cross(omega0, inertia * omega0)) / inertia
    for _ in range(2):
        mid = 0.5 * (omega0 + omega1)
        omega1 = omega0 + h * (torque - _cross(mid, inertia * mid)) / inertia
    mid = 0.5 * (omega0 + omega1)

    # q <- q (x) exp(h mid / 2): exact for a constant body rate over the sub-step.
    half = 0.5 * h * torch.linalg.vector_norm(mid, dim=-1, keepdim=True)
    # sin(half) / |mid| = (h / 2) sinc(half / pi), smooth at mid = 0 (no branch).
    dq = torch.cat([torch.cos(half), (0.5 * h) * torch.sinc(half / math.pi) * mid], dim=-1)
    quat = quat_mul(state.quat, dq)
    quat = quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)

    # Translation with the new attitude and thrust (semi-implicit), trapezoid position.
    rot1 = quat_to_rotmat(quat)
    body_v = (rot1.transpose(-1, -2) @ state.vel.unsqueeze(-1)).squeeze(-1)
    drag = (rot1 @ (k["drag"] * body_v).unsqueeze(-1)).squeeze(-1)
    acc = (thrust / m).unsqueeze(-1) * rot1[..., :, 2] - drag / m
    acc = acc - acc.new_tensor([0.0, 0.0, g])
    vel = state.vel + h * acc
    pos = state.pos + (0.5 * h) * (state.vel + vel)
    # Heading setpoint: the integrated command, held within rate_max_z / k_att_z of the
    # heading (where the yaw P term saturates the yaw rate) so that it cannot wind up when
    # the command outruns the drone; large heading errors would also tilt it past tilt_max.
    yaw = yaw_of(quat)
    lead = _wrap(state.yaw_ref + h * yaw_rate_cmd - yaw)
    yaw_ref = _wrap(yaw + lead.clamp(-params.yaw_lead_max, params.yaw_lead_max))
    return QuadState(pos, vel, quat, omega1, thrust, torque, yaw_ref)


def step(params: QuadrotorParams, state: QuadState, acc_des: torch.Tensor,
         yaw_rate_cmd: torch.Tensor, dt: float) -> QuadState:
    """Advance by ``dt`` (s) in ``params.substeps`` sub-steps, holding the commands.

    Args:
        acc_des: desired acceleration beyond hover (world, m/s^2), from
            :func:`velocity_loop` or a tracking law; not clipped here (both of the
            project's laws clip it to ``accel_max``), but the thrust vector is limited by
            ``tilt_max`` and the thrust by ``[thrust_min, thrust_max]``.
        yaw_rate_cmd: heading-rate command (rad/s, counter-clockwise), clipped to
            ``+-rate_max[2]`` and integrated into ``state.yaw_ref``.
        dt: the simulator step (0.02 s); a Python float.

    Shapes:
        ``acc_des [..., 3]``, ``yaw_rate_cmd [...]``, ``state`` fields as
        :class:`QuadState` with the same leading dims -> a :class:`QuadState`.
    """
    h = float(dt) / params.substeps
    k = _constants(params, state.pos)
    # Clipped to the yaw-rate limit: beyond it the clipped yaw feed-forward would leave its
    # roll and pitch parts, which then tilt the drone.
    yaw_rate_cmd = yaw_rate_cmd.to(state.pos.dtype).clamp(-params.rate_max[2],
                                                          params.rate_max[2])
    for _ in range(params.substeps):  # fixed count: unrolled by torch.compile
        state = _substep(params, state, acc_des, yaw_rate_cmd, h, k)
    return state


def step_velocity(params: QuadrotorParams, state: QuadState, v_cmd: torch.Tensor,
                  yaw_rate_cmd: torch.Tensor, dt: float) -> QuadState:
    """:func:`velocity_loop` (evaluated once, at the step's start, as a 50 Hz outer
    loop) then :func:`step`. Shapes: ``v_cmd [..., 3]``, ``yaw_rate_cmd [...]``."""
    return step(params, state, velocity_loop(params, v_cmd, state.vel), yaw_rate_cmd, dt)


def energy(params: QuadrotorParams, state: QuadState) -> tuple[torch.Tensor, torch.Tensor]:
    """Mechanical energy ``0.5 m |v|^2 + m g z`` and rotational kinetic energy
    ``0.5 omega . J omega`` (J). Shapes: ``[...]`` each."""
    inertia = state.omega.new_tensor(params.inertia)
    e_lin = 0.5 * params.mass * (state.vel * state.vel).sum(-1) + (
        params.mass * params.gravity * state.pos[..., 2])
    e_rot = 0.5 * (inertia * state.omega * state.omega).sum(-1)
    return e_lin, e_rot
