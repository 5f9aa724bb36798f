"""Write the validation scenarios: the set that selection (recipes, seeds, pools) is scored on.

    .venv/bin/python scripts/make_validation_set.py --count 12 --seed 0 \
        --out src/resform/simulation/scenarios/validation

Scenario k takes the formation kind, the trajectory type and the threat in turn from fixed
cycles (so 12 scenarios hold each trajectory type and each threat twice, paired
differently), and draws the rest from ``random.Random(seed)`` in a fixed order: 3-10
followers, spacing 0.5-0.7 m, the trajectory's size and speed (0.8-2.5 m/s) and an
orientation tilted up to 60 deg about a random horizontal axis (lines stay axis-aligned),
a spawn, and the threat's position and strength. Threats: the paper's kind of jammer on one
follower, a whole-swarm jammer, a moving one, a duty-cycled one, Bernoulli link loss, a
spoofer. The seven evaluation missions and
their geometry are excluded by construction: no lemniscate, no circle of radius 2 m at
1 rad/s, no 6-follower grid, no jammer at [0, 4, -1], no leader spawn at [0, 4, 0]
(``tests/test_validation_set.py`` checks it, and that the shipped files are what this
script writes). The draws are written into the files, so a scenario needs no random state.

The extension (issue 14), the off-paper cases the twelve lack, where the learning-free laws
differ from each other:

    .venv/bin/python scripts/make_validation_set.py --extension --count 8 --seed 1 \
        --out src/resform/simulation/scenarios/validation

``valx-00`` ... ``valx-07``: the same geometry draws, and in turn a formation at the edge
of sensing (spacing 0.7-1.0 m around d_c = 0.8 m), a measurement delay, a command delay
(2-10 steps) and the quadrotor (Tello, then Crazyflie), each twice: once with a jammer on
one follower, once (the edge family excepted) jamming every follower in range.
"""

from __future__ import annotations

import argparse
import math
import random
from pathlib import Path

KINDS = ("grid", "wedge", "line", "ring", "column")
TRAJECTORIES = ("circle", "line_x", "line_y", "line_z", "square", "figure_eight")
THREATS = ("dos-one", "dos-all", "moving", "duty", "loss", "spoof")
EXTENSION_FAMILIES = ("edge", "sensing-delay", "command-delay", "quadrotor")


def _r(x: float, nd: int = 2) -> float:
    return round(x, nd)


def _trajectory(rng: random.Random, kind: str, speeds: tuple[float, float] = (0.8, 2.5)
                ) -> str:
    speed = rng.uniform(*speeds)  # m/s, roughly
    if kind == "circle":
        radius = rng.uniform(1.2, 3.0)
        if abs(radius - 2.0) < 0.1:  # never the missions' circle
            radius += 0.3
        body = f'type = "circle", radius = {_r(radius)}, omega = {_r(speed / radius)}'
    elif kind.startswith("line"):
        length = rng.uniform(2.0, 5.0)
        body = f'type = "{kind}", length = {_r(length)}, period = {_r(2 * length / speed)}'
    elif kind == "square":
        side = rng.uniform(2.0, 4.0)
        body = f'type = "square", side = {_r(side)}, side_time = {_r(side / speed)}'
    else:
        scale = rng.uniform(0.8, 1.6)
        body = f'type = "figure_eight", scale = {_r(scale)}, omega = {_r(speed / (2 * scale))}'
    tilt = math.degrees(math.acos(1.0 - rng.random() * (1.0 - math.cos(math.radians(60)))))
    if kind in ("line_x", "line_y", "line_z"):
        return "{ " + body + " }"
    return "{ " + body + f", tilt = {_r(tilt, 1)}, tilt_axis = {_r(rng.random() * 360, 1)} }}"


def _threat(rng: random.Random, kind: str, n: int, centre: tuple[float, float, float]
            ) -> str:
    x, y, z = (_r(c + rng.uniform(-1.5, 1.5)) for c in centre)
    pos = f"[{x}, {y}, {_r(z - rng.uniform(0.5, 1.5))}]"
    rng_m = _r(rng.uniform(1.5, 3.0))
    if kind == "loss":
        return f'[link_loss]\nmodel = "bernoulli"\np = {_r(rng.uniform(0.1, 0.5))}\n'
    head = f"[[attackers]]\nposition = {pos}\nrange = {rng_m}\n"
    if kind == "dos-one":
        return head + f"targets = [{rng.randrange(n)}]\n"
    if kind == "dos-all":
        return head + 'targets = "all"\n'
    if kind == "moving":
        return head + ('targets = "all"\ntrajectory = { type = "circle", radius = '
                       f'{_r(rng.uniform(0.5, 1.5))}, omega = {_r(rng.uniform(0.2, 1.0))} }}\n')
    if kind == "duty":
        return head + (f'targets = "all"\nduty = {{ period = {_r(rng.uniform(1.0, 4.0))}, '
                       f'on = {_r(rng.uniform(0.2, 0.8))} }}\n')
    bias = [_r(rng.uniform(-0.5, 0.5)) for _ in range(2)] + [0.0]
    return head + f'kind = "spoof"\ntargets = "all"\nbias = {bias}\n'


def draw_geometry(rng: random.Random, index: int, max_followers: int = 10,
                  speeds: tuple[float, float] = (0.8, 2.5),
                  spacings: tuple[float, float] = (0.5, 0.7)
                  ) -> tuple[str, int, float, str, tuple[float, float, float]]:
    """Scenario ``index``'s formation kind (cycled), follower count, spacing, leader
    trajectory (type cycled) and leader spawn centre, drawn in this fixed order."""
    kind = KINDS[index % len(KINDS)]
    n = rng.randint(3, max_followers)
    if kind == "grid" and n == 6:
        n = 7  # never the missions' formation
    spacing = _r(rng.uniform(*spacings))
    traj = _trajectory(rng, TRAJECTORIES[index % len(TRAJECTORIES)], speeds)
    centre = (_r(rng.uniform(-2.0, 2.0)), _r(rng.uniform(-2.0, 2.0)), _r(rng.uniform(0.5, 1.5)))
    return kind, n, spacing, traj, centre


def head_lines(comment: str, name: str, description: str, seed: int, kind: str, n: int,
               spacing: float, traj: str, centre: tuple[float, float, float]) -> list[str]:
    """The TOML lines of a generated scenario up to its threat."""
    return [
        comment,
        f'name = "{name}"',
        f'description = "{description}"',
        f"seed = {seed}",
        f"n_max = {min(6, n)}",
        "",
        "[formation]",
        f'shape = {{ kind = "{kind}", n = {n}, spacing = {spacing} }}',
        "",
        "[leader]",
        f"trajectory = {traj}",
        f'spawn = {{ kind = "ball", center = [{centre[0]}, {centre[1]}, {centre[2]}], '
        "radius = 0.3 }",
    ]


def scenario_text(index: int, rng: random.Random) -> str:
    # Types, threats and kinds cycle (each trajectory and threat type twice in 12, in
    # different pairings); sizes, speeds, orientations and positions are drawn.
    kind, n, spacing, traj, centre = draw_geometry(rng, index)
    threat = THREATS[(index + index // len(THREATS)) % len(THREATS)]
    lines = head_lines(
        f"# Validation scenario {index} (scripts/make_validation_set.py): {kind} of {n}, "
        f"{threat}.", f"val-{index:02d}", f"validation: {kind} of {n} followers, {threat}",
        1000 + index, kind, n, spacing, traj, centre)
    lines += ["", _threat(rng, threat, n, centre).rstrip("\n")]
    return "\n".join(lines) + "\n"


def extension_text(index: int, rng: random.Random) -> str:
    # The off-paper families the base set lacks, each twice (cycled): a formation at the
    # edge of sensing (spacing 0.7-1.0 m around d_c = 0.8 m, so a jammed follower may have
    # no neighbour to relay from), a measurement delay, a command delay (2-10 steps each)
    # and the quadrotor (Tello, then Crazyflie); the second of each pair jams the whole
    # swarm in range, the first one follower.
    family = EXTENSION_FAMILIES[index % len(EXTENSION_FAMILIES)]
    second = index >= len(EXTENSION_FAMILIES)
    spacings = (0.7, 1.0) if family == "edge" else (0.5, 0.7)
    kind, n, spacing, traj, centre = draw_geometry(rng, index, spacings=spacings)
    threat = "dos-all" if second and family != "edge" else "dos-one"
    what = {"edge": f"{spacing} m apart", "sensing-delay": "sensing delay",
            "command-delay": "command delay",
            "quadrotor": "crazyflie" if second else "tello"}[family]
    lines = head_lines(
        f"# Validation extension {index} (scripts/make_validation_set.py --extension): "
        f"{kind} of {n}, {family}, {threat}.", f"valx-{index:02d}",
        f"validation extension: {kind} of {n} followers, {what}, {threat}",
        2000 + index, kind, n, spacing, traj, centre)
    lines += ["", _threat(rng, threat, n, centre).rstrip("\n")]
    if family == "sensing-delay":
        lines += ["", "[sensing]", f"delay = {rng.randint(2, 10)}"]
    elif family == "command-delay":
        lines += ["", "[actuation]", f"delay = {rng.randint(2, 10)}"]
    elif family == "quadrotor":
        lines += ["", "[dynamics]", 'model = "quadrotor"',
                  f'preset = "{"crazyflie" if second else "tello"}"']
    return "\n".join(lines) + "\n"


def write_set(files: dict[str, str], out: str) -> None:
    """Write ``{file name: text}`` into the directory ``out`` (made if missing)."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (folder / name).write_text(text)
    print(f"{len(files)} scenarios -> {folder}")


def validation_set(count: int, seed: int) -> dict[str, str]:
    """``{file name: TOML text}`` of the whole set."""
    rng = random.Random(seed)
    return {f"val-{k:02d}.toml": scenario_text(k, rng) for k in range(count)}


def extension_set(count: int, seed: int) -> dict[str, str]:
    """``{file name: TOML text}`` of the extension (``valx-XX``)."""
    rng = random.Random(seed)
    return {f"valx-{k:02d}.toml": extension_text(k, rng) for k in range(count)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=12, help="scenarios to write")
    ap.add_argument("--seed", type=int, default=0, help="seed of the draws")
    ap.add_argument("--out", required=True, help="directory to write the files into")
    ap.add_argument("--extension", action="store_true",
                    help="write the off-paper extension valx-XX (edge of sensing, delays, "
                         "quadrotor) instead of val-XX")
    a = ap.parse_args()
    make = extension_set if a.extension else validation_set
    write_set(make(a.count, a.seed), a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
