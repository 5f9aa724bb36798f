"""The leader's trajectory pool, in the ENU frame, time ``t`` in seconds.

Every trajectory is a closed-form position ``f(t)``; velocity and acceleration are its
exact derivatives, computed by forward-mode automatic differentiation of that closed
form (``torch.func.jvp``), so they are analytic (not finite differences) and cannot
drift from the position formula. The reference handed to the leader is shifted so that
it starts at the leader's spawn point: ``p*_1(t) = p_1(0) + f(t) - f(0)`` (no jump at
t = 0).

| type | formula (ENU) | parameters (defaults) |
| --- | --- | --- |
| ``circle`` | [x, y] = r [cos wt, sin wt] | radius 2.0 m, omega 1.0 rad/s |
| ``line_x/y/z`` | s = L/2 (1 - cos(2 pi t / P)) along x / y / z | length 4.0 m, period 8.0 s |
| ``square`` | side after side, each with s = u - sin(2 pi u)/(2 pi) | side 3.0 m, side_time 3.0 s |
| ``figure_eight`` | [x, y] = a [sin wt, cos(wt/2)] | scale 1.2, omega 1.0 rad/s |
| ``lemniscate`` | x = a c/(1+s^2), y = a c s/(1+s^2), z = a c; c, s = cos, sin(wt) | a 1.2, w 1 |
| ``hover`` | constant | none |

Every type also takes ``tilt`` (degrees, default 0) and ``tilt_axis`` (degrees, default 0):
the shape rotated by ``tilt`` about the horizontal axis at azimuth ``tilt_axis`` from +x, so
that, e.g., a circle can be flown in a vertical plane.

The square's per-side profile has zero velocity at each corner, so the leader's
acceleration stays bounded (a constant-speed square has infinite corner acceleration).

The parameters, their defaults and their bounds are declared once, in
:mod:`resform.simulation.schema` (one table model per type), and read by both the scenario
and the flight-config loaders; :data:`TRAJECTORY_PARAMS` is derived from it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

from array_api_compat import array_namespace

from resform.simulation.scenario import Trajectory
from resform.simulation.schema import TILT_PARAMS, TRAJECTORY_PARAMS

__all__ = ["TILT_PARAMS", "TRAJECTORY_PARAMS", "evaluate", "evaluate_numpy", "position_function",
           "reference_table", "tilt_matrix"]

PositionFn = Callable[[Any], Any]

# The square's corners and side directions (unit side, scaled by the side length).
_CORNERS = ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0))
_DIRS = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))


def tilt_matrix(tilt_deg: float, axis_deg: float) -> list[list[float]]:
    """Rotation by ``tilt_deg`` about the unit axis ``(cos a, sin a, 0)`` (Rodrigues)."""
    th, az = math.radians(tilt_deg), math.radians(axis_deg)
    ux, uy = math.cos(az), math.sin(az)
    c, s, k = math.cos(th), math.sin(th), 1.0 - math.cos(th)
    return [[c + ux * ux * k, ux * uy * k, uy * s],
            [ux * uy * k, c + uy * uy * k, -ux * s],
            [-uy * s, ux * s, c]]


def position_function(traj: Trajectory) -> PositionFn:
    """The closed form ``f(t)``: ``t`` of shape ``[T]`` (seconds) -> ``[T, 3]`` (metres).

    Written against the array API (``array_api_compat``): ``t`` may be a torch tensor (the
    simulator, differentiated by :func:`evaluate`) or a NumPy array (the flight runtime,
    see :func:`evaluate_numpy`); the result is of the same kind. A ``tilt`` parameter
    rotates the shape (:data:`TILT_PARAMS`).
    """
    base = _shape_function(traj)
    tilt = traj.params.get("tilt", 0.0)
    if not tilt:
        return base
    rot_t = [list(r) for r in zip(*tilt_matrix(tilt, traj.params.get("tilt_axis", 0.0)),
                                 strict=True)]  # R^T: rows of f(t) times R^T = (R f)^T

    def tilted(t: Any) -> Any:
        xp = array_namespace(t)
        return xp.matmul(base(t), xp.asarray(rot_t, dtype=t.dtype, device=t.device))

    return tilted


def _shape_function(traj: Trajectory) -> PositionFn:
    p = traj.params

    def stack(t: Any, x: Any, y: Any, z: Any) -> Any:
        xp = array_namespace(t)
        return xp.stack([x, y, z], axis=-1)

    if traj.type == "circle":
        r, w = p["radius"], p["omega"]

        def circle(t: Any) -> Any:
            xp = array_namespace(t)
            return stack(t, r * xp.cos(w * t), r * xp.sin(w * t), 0.0 * t)

        return circle
    if traj.type in ("line_x", "line_y", "line_z"):
        length, period = p["length"], p["period"]
        axis = "xyz".index(traj.type[-1])

        def line(t: Any) -> Any:
            xp = array_namespace(t)
            s = 0.5 * length * (1.0 - xp.cos(2.0 * math.pi * t / period))
            comps = [0.0 * t, 0.0 * t, 0.0 * t]
            comps[axis] = s
            return stack(t, *comps)

        return line
    if traj.type == "square":
        side, side_time = p["side"], p["side_time"]

        def square(t: Any) -> Any:
            xp = array_namespace(t)
            u = t / side_time
            whole = xp.floor(u)  # piecewise constant: no derivative flows through it
            k = xp.astype(whole, xp.int64) % 4
            frac = u - whole
            s = frac - xp.sin(2.0 * math.pi * frac) / (2.0 * math.pi)
            corners = xp.asarray(_CORNERS, dtype=t.dtype, device=t.device) * side
            dirs = xp.asarray(_DIRS, dtype=t.dtype, device=t.device)
            ck, dk = xp.take(corners, k, axis=0), xp.take(dirs, k, axis=0)
            xy = ck + side * s[..., None] * dk
            return stack(t, xy[..., 0], xy[..., 1], 0.0 * t)

        return square
    if traj.type == "figure_eight":
        a, w = p["scale"], p["omega"]

        def figure_eight(t: Any) -> Any:
            xp = array_namespace(t)
            return stack(t, a * xp.sin(w * t), a * xp.cos(0.5 * w * t), 0.0 * t)

        return figure_eight
    if traj.type == "lemniscate":
        a, w = p["scale"], p["omega"]

        def lemniscate(t: Any) -> Any:
            xp = array_namespace(t)
            c, s = xp.cos(w * t), xp.sin(w * t)
            d = 1.0 + s * s
            return stack(t, a * c / d, a * c * s / d, a * c)

        return lemniscate
    if traj.type == "hover":
        return lambda t: stack(t, 0.0 * t, 0.0 * t, 0.0 * t)
    raise ValueError(f"unknown trajectory type {traj.type!r}")


def evaluate_numpy(traj: Trajectory, t: Any, h: float = 1e-3) -> tuple[Any, Any, Any]:
    """Position, velocity and acceleration from NumPy alone (no torch): the same closed
    form as :func:`evaluate`, derivatives by central differences of step ``h`` in float64
    (errors below 1e-5 m/s and 1e-3 m/s^2 for the pool's trajectories, the latter at the
    square's corners where the jerk jumps; tested against :func:`evaluate`). Used by the
    flight runtime, which must run without torch.

    Shapes: t ``[T]`` seconds. Returns three ``[T, 3]`` float64 arrays.
    """
    import numpy as np  # noqa: PLC0415

    f = position_function(traj)
    t = np.asarray(t, dtype=np.float64)
    p0, p_plus, p_minus = f(t), f(t + h), f(t - h)
    return p0, (p_plus - p_minus) / (2.0 * h), (p_plus - 2.0 * p0 + p_minus) / (h * h)


def evaluate(traj: Trajectory, t: Any) -> tuple[Any, Any, Any]:
    """Position, velocity and acceleration of ``f`` at times ``t``.

    Shapes:
        t: ``[T]`` float64 or float32 seconds. Returns three ``[T, 3]`` tensors.
    """
    import torch  # noqa: PLC0415 - the simulator's path; the flight runtime has its own
    from torch.func import jvp  # noqa: PLC0415

    f = position_function(traj)
    ones = torch.ones_like(t)

    def vel_fn(tt: Any) -> Any:
        return jvp(f, (tt,), (ones,))[1]

    pos, vel = jvp(f, (t,), (ones,))
    acc = jvp(vel_fn, (t,), (ones,))[1]
    return pos, vel, acc


def reference_table(trajs: tuple[Trajectory, ...], dt: float, steps: int) -> Any:
    """Precomputed, zero-based references for every trajectory at every step.

    The simulator gathers from this table instead of evaluating trig per step, which keeps
    the hot loop short whatever the trajectory type.

    Returns:
        ``[K, steps + 1, 9]`` float32 torch tensor: ``f(t) - f(0)``, ``f'(t)``, ``f''(t)``
        at ``t = k dt``. A table is computed once per process and copied after that: the
        forward-mode derivatives take about 25 ms per trajectory, and a training pool of
        dozens of trajectories is built again for every trainer and evaluation.
    """
    import torch  # noqa: PLC0415

    key = (tuple((tr.type, json.dumps(tr.params, sort_keys=True)) for tr in trajs), dt, steps)
    if key not in _TABLES:
        t = torch.arange(steps + 1, dtype=torch.float64) * dt
        rows = []
        for traj in trajs:
            pos, vel, acc = evaluate(traj, t)
            rows.append(torch.cat([pos - pos[:1], vel, acc], dim=-1))
        if len(_TABLES) >= 64:  # a bounded cache: drop the oldest table
            _TABLES.pop(next(iter(_TABLES)))
        _TABLES[key] = torch.stack(rows).to(torch.float32)
    return _TABLES[key].clone()


_TABLES: dict[tuple, Any] = {}
