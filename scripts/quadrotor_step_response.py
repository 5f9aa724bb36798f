"""Step responses of the rigid-body quadrotor presets (``docs/dynamics.md``).

    python scripts/quadrotor_step_response.py [--plot docs/figures/quadrotor_steps.png]

From hover, each preset gets three steps, held for ``--duration`` seconds at the simulator
step ``--dt``: a 1 m/s world-x velocity command (``vx``), a 1 m/s climb command (``vz``)
and a 1 rad/s yaw-rate command (``yaw rate``, the measured signal is the world-z component
of the body rate, ``(R omega)_z``). The three run as one batch of three drones through
:func:`resform.simulation.quadrotor.step_velocity`. Printed per preset and step, as a
Markdown table (the one in ``docs/dynamics.md``):

* rise: the 10 % to 90 % rise time of the step (s), the crossings interpolated linearly
  between samples;
* t50: the time to 50 % (s), the delay a first-order fit would see;
* overshoot: ``(max - 1) / 1`` in percent (0 when the response never passes the command);
* settling: the time after which the response stays within 2 % of the command (s).

For comparison, the point-mass model's first-order loop with ``tau`` has rise
``tau ln 9``, t50 ``tau ln 2``, no overshoot and settling ``tau ln 50``.

Optional tables: ``--kvel`` the vx-step overshoot against the velocity gain ``k_vel``
(the inner loops unchanged); ``--substeps`` the largest velocity difference (m/s) of the
vx and vz steps and of a combined command (3, -2, 1) m/s with 1.5 rad/s of yaw rate, over
3 s, between ``substeps`` = 1, 2, 4, 8 and a 32-sub-step reference.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

import torch

from resform.simulation import quadrotor as quad

STEPS = ("vx", "vz", "yaw rate")
UNITS = {"vx": "m/s", "vz": "m/s", "yaw rate": "rad/s"}


def simulate(params: quad.QuadrotorParams, duration: float = 5.0,
             dt: float = 0.02) -> tuple[torch.Tensor, torch.Tensor]:
    """The three unit steps from hover, one drone each (float64).

    Returns ``t [T]`` (s, the time at the end of each step) and ``y [T, 3]``: world vx,
    world vz and the world-z body rate of drones 0, 1, 2 (commanded 1 m/s in x, 1 m/s in
    z, 1 rad/s of yaw rate).
    """
    n = int(round(duration / dt))
    state = quad.hover_state(params, torch.zeros(3, 3, dtype=torch.float64))
    v_cmd = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]],
                         dtype=torch.float64)
    yaw_rate = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    ys = []
    with torch.no_grad():
        for _ in range(n):
            state = quad.step_velocity(params, state, v_cmd, yaw_rate, dt)
            rate_world = (quad.quat_to_rotmat(state.quat) @ state.omega.unsqueeze(-1))[..., 2, 0]
            ys.append(torch.stack([state.vel[0, 0], state.vel[1, 2], rate_world[2]]))
    t = dt * torch.arange(1, n + 1, dtype=torch.float64)
    return t, torch.stack(ys)


def _crossing(t: list[float], y: list[float], level: float) -> float:
    """First time ``y`` reaches ``level`` (linear interpolation; the response starts at 0
    at time 0)."""
    t_prev, y_prev = 0.0, 0.0
    for ti, yi in zip(t, y, strict=True):
        if yi >= level:
            return t_prev + (level - y_prev) / (yi - y_prev) * (ti - t_prev)
        t_prev, y_prev = ti, yi
    return math.nan


def step_metrics(t: torch.Tensor, y: torch.Tensor, target: float = 1.0,
                 band: float = 0.02) -> dict[str, float]:
    """Rise (10-90 %), t50, overshoot (%) and settling (``band``) of one step response
    ``y [T]`` sampled at ``t [T]`` towards ``target`` from 0."""
    tl, yl = t.tolist(), (y / target).tolist()
    outside = [ti for ti, yi in zip(tl, yl, strict=True) if abs(yi - 1.0) > band]
    settle = 0.0 if not outside else outside[-1] + (tl[1] - tl[0])
    if outside and outside[-1] == tl[-1]:
        settle = math.nan  # not settled inside the window
    return {"rise": _crossing(tl, yl, 0.9) - _crossing(tl, yl, 0.1),
            "t50": _crossing(tl, yl, 0.5),
            "overshoot": max(0.0, 100.0 * (max(yl) - 1.0)),
            "settling": settle}


def table(duration: float, dt: float) -> tuple[list[dict], dict]:
    rows, traces = [], {}
    for name in quad.PRESETS:
        t, y = simulate(quad.preset(name), duration, dt)
        traces[name] = (t, y)
        for j, step in enumerate(STEPS):
            rows.append({"preset": name, "step": step, **step_metrics(t, y[:, j])})
    return rows, traces


KVELS = (1.0, 2.0, 2.5, 3.0, 4.0, 5.0, 10.0)


def kvel_table(dt: float) -> None:
    print()
    print("| preset | " + " | ".join(f"k_vel {k:g}" for k in KVELS) + " |")
    print("| --- |" + " --- |" * len(KVELS))
    for name in quad.PRESETS:
        cells = []
        for k_vel in KVELS:
            t, y = simulate(replace(quad.preset(name), k_vel=k_vel), 5.0, dt)
            cells.append(f"{step_metrics(t, y[:, 0])['overshoot']:.1f} %")
        print(f"| {name} | " + " | ".join(cells) + " |")


def _velocities(params: quad.QuadrotorParams, dt: float, steps: int) -> torch.Tensor:
    state = quad.hover_state(params, torch.zeros(3, 3, dtype=torch.float64))
    v_cmd = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [3.0, -2.0, 1.0]],
                         dtype=torch.float64)
    yaw_rate = torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64)
    out = []
    with torch.no_grad():
        for _ in range(steps):
            state = quad.step_velocity(params, state, v_cmd, yaw_rate, dt)
            out.append(state.vel)
    return torch.stack(out)  # [T, 3 drones, 3]


SUBSTEPS = (1, 2, 4, 8)


def substep_table(dt: float) -> None:
    print()
    print("| preset | command | " + " | ".join(f"{n} sub-steps" for n in SUBSTEPS) + " |")
    print("| --- | --- |" + " --- |" * len(SUBSTEPS))
    steps = int(round(3.0 / dt))
    for name in quad.PRESETS:
        ref = _velocities(replace(quad.preset(name), substeps=32), dt, steps)
        err = {n: (_velocities(replace(quad.preset(name), substeps=n), dt, steps) - ref)
               .abs().amax(dim=(0, 2)) for n in SUBSTEPS}
        for j, label in enumerate(("vx 1 m/s", "vz 1 m/s", "(3, -2, 1) m/s + yaw 1.5")):
            print(f"| {name} | {label} | "
                  + " | ".join(f"{float(err[n][j]):.1e}" for n in SUBSTEPS) + " |")


def plot(traces: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(STEPS), figsize=(12, 3.4))
    for name, (t, y) in traces.items():
        for j in range(len(STEPS)):
            axes[j].plot(t.numpy(), y[:, j].numpy(), label=name)
    for j, step in enumerate(STEPS):
        ax = axes[j]
        ax.axhline(1.0, color="k", lw=0.6, ls="--")
        ax.set_title(f"{step} step, 0 -> 1 {UNITS[step]}")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"{step} ({UNITS[step]})")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per step (5)")
    ap.add_argument("--dt", type=float, default=0.02, help="simulator step (0.02 s)")
    ap.add_argument("--plot", type=Path, default=None, help="write a PNG of the responses")
    ap.add_argument("--kvel", action="store_true", help="vx overshoot against k_vel")
    ap.add_argument("--substeps", action="store_true", help="sub-step convergence")
    args = ap.parse_args()
    rows, traces = table(args.duration, args.dt)
    print("| preset | step | rise 10-90 % (s) | t50 (s) | overshoot (%) | settling 2 % (s) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['preset']} | {r['step']} | {r['rise']:.3f} | {r['t50']:.3f} | "
              f"{r['overshoot']:.1f} | {r['settling']:.2f} |")
    if args.kvel:
        kvel_table(args.dt)
    if args.substeps:
        substep_table(args.dt)
    if args.plot is not None:
        plot(traces, args.plot)


if __name__ == "__main__":
    main()
