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

    .venv/bin/python scripts/make_validation_set.py --extension --count 24 --seed 1 \
        --out src/resform/simulation/scenarios/validation

``valx-00`` ... ``valx-23``: the same geometry draws, and four families crossed with the
six trajectory types: a formation at the edge of sensing (spacing 0.70-0.78 m, a relay
within reach, and 0.82-1.0 m, blind, in turn; d_c = 0.8 m), a measurement delay, a command
delay (2-10 steps) and the quadrotor (Tello and Crazyflie). Every jammer covers its target
at the start, or for "all" at least the nearest follower (its first version did not: two of
its eight scenarios carried no attack).

The rate-limit set (issue 14), for choosing the laws' gains under a command rate limit:

    .venv/bin/python scripts/make_validation_set.py --rate-limit --count 6 --seed 2 \
        --out src/resform/simulation/scenarios/validation

``valr-00`` ... ``valr-05``: the same geometry draws, the six trajectory types in turn, a
command rate limit drawn in 1-4 m/s^2 per axis (``actuation.rate_limit``), and a jammer on
one follower, then on every follower in range, in turn (covering its target, as above).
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
                  spacings: tuple[float, float] = (0.5, 0.7), traj_type: str | None = None
                  ) -> tuple[str, int, float, str, tuple[float, float, float]]:
    """Scenario ``index``'s formation kind (cycled), follower count, spacing, leader
    trajectory (type cycled, or ``traj_type``) and leader spawn centre, drawn in this
    fixed order."""
    kind = KINDS[index % len(KINDS)]
    n = rng.randint(3, max_followers)
    if kind == "grid" and n == 6:
        n = 7  # never the missions' formation
    spacing = _r(rng.uniform(*spacings))
    traj = _trajectory(rng, traj_type or TRAJECTORIES[index % len(TRAJECTORIES)], speeds)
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


def _nearest_slot(offsets, i: int) -> float:
    """Distance from slot ``i`` to the nearest other slot, the leader's (the origin) included."""
    others = [(0.0, 0.0, 0.0)] + [o for k, o in enumerate(offsets) if k != i]
    return min(math.dist(offsets[i], o) for o in others)


def _covering_threat(rng: random.Random, target: int | None, offsets,
                     centre: tuple[float, float, float]) -> str:
    """A jammer that covers its target at the start: within 0.5 m across and 0.3-0.8 m
    below the target's slot at the leader's spawn centre (the follower spawns within
    0.15 m of its slot, the leader within 0.3 m of the centre), range 1.5-3.0 m. With
    ``target = None`` it jams every follower in range and sits below the leader's start."""
    base = centre if target is None else tuple(c + o for c, o in zip(centre, offsets[target],
                                                                       strict=True))
    x, y = (_r(c + rng.uniform(-0.5, 0.5)) for c in base[:2])
    z = _r(base[2] - rng.uniform(0.3, 0.8))
    # the range drawn, raised where the worst corner of the two spawn balls would leave the
    # target (for "all": every follower) out of it; the placement alone allows 1.52 m
    slots = range(len(offsets)) if target is None else (target,)
    need = min(math.dist((x, y, z), [c + o for c, o in zip(centre, offsets[i], strict=True)])
               for i in slots) + 0.3 + 0.15
    reach = max(_r(rng.uniform(1.5, 3.0)), math.ceil(need * 100) / 100)
    head = f"[[attackers]]\nposition = [{x}, {y}, {z}]\nrange = {reach}\n"
    return head + ('targets = "all"\n' if target is None else f"targets = [{target}]\n")


def extension_text(index: int, rng: random.Random) -> str:
    # The off-paper families the base set lacks, in a full cross with the six trajectory
    # types (scenario k: family k mod 4, trajectory type k div 4), so no family is tied to
    # one kind of path: a formation at the edge of sensing (d_c = 0.8 m; spacing 0.70-0.78
    # m, where a jammed follower can still reach a relay, and 0.82-1.0 m, where it is
    # blind, in turn; a jammer on one follower), a measurement delay and a command delay
    # (2-10 steps), and the quadrotor (Tello, Tello, Crazyflie, Crazyflie, ...). Outside
    # the edge family one follower is jammed, then every follower in range, in turn. A
    # jammer covers its target at the start, or for "all" at least the nearest follower
    # (_covering_threat; the test checks it for the shipped files).
    from resform.simulation.formations import shape_offsets

    family = EXTENSION_FAMILIES[index % len(EXTENSION_FAMILIES)]
    rnd = index // len(EXTENSION_FAMILIES)
    blind = family == "edge" and rnd % 2 == 1
    spacings = ((0.82, 1.0) if blind else (0.70, 0.78)) if family == "edge" else (0.5, 0.7)
    kind, n, spacing, traj, centre = draw_geometry(
        rng, index, spacings=spacings, traj_type=TRAJECTORIES[rnd % len(TRAJECTORIES)])
    offsets = shape_offsets(kind, n, spacing)
    if family == "edge":
        # the target: a follower whose nearest slot is beyond d_c when blind, else within
        # relay-reach's d_c - 2 cm (a grid of 3 has one slot 1.12 spacings away)
        gaps = [_nearest_slot(offsets, i) for i in range(n)]
        pool = [i for i, g in enumerate(gaps) if (g > 0.8 if blind else g <= 0.78)]
        target: int | None = pool[rng.randrange(len(pool))]
    else:
        target = rng.randrange(n) if rnd % 2 == 0 else None
    threat = "dos-one" if target is not None else "dos-all"
    preset = "crazyflie" if (rnd // 2) % 2 == 1 else "tello"
    what = {"edge": f"{spacing} m apart ({'blind' if blind else 'a relay within reach'})",
            "sensing-delay": "sensing delay", "command-delay": "command delay",
            "quadrotor": preset}[family]
    lines = head_lines(
        f"# Validation extension {index} (scripts/make_validation_set.py --extension): "
        f"{kind} of {n}, {family}, {threat}.", f"valx-{index:02d}",
        f"validation extension: {kind} of {n} followers, {what}, {threat}",
        2000 + index, kind, n, spacing, traj, centre)
    lines += ["", _covering_threat(rng, target, offsets, centre).rstrip("\n")]
    if family == "sensing-delay":
        lines += ["", "[sensing]", f"delay = {rng.randint(2, 10)}"]
    elif family == "command-delay":
        lines += ["", "[actuation]", f"delay = {rng.randint(2, 10)}"]
    elif family == "quadrotor":
        lines += ["", "[dynamics]", 'model = "quadrotor"', f'preset = "{preset}"']
    return "\n".join(lines) + "\n"


def rate_limit_text(index: int, rng: random.Random) -> str:
    # The six trajectory types in turn (the kinds cycle with the index, as everywhere); a
    # limit on how fast the velocity command may change, drawn in 1-4 m/s^2, where the
    # paper-speed paths (0.8-2.5 m/s) need up to a few m/s^2 at their corners and turns.
    from resform.simulation.formations import shape_offsets

    kind, n, spacing, traj, centre = draw_geometry(
        rng, index, traj_type=TRAJECTORIES[index % len(TRAJECTORIES)])
    offsets = shape_offsets(kind, n, spacing)
    target = rng.randrange(n) if index % 2 == 0 else None
    threat = "dos-one" if target is not None else "dos-all"
    limit = _r(rng.uniform(1.0, 4.0))
    lines = head_lines(
        f"# Validation rate-limit scenario {index} (scripts/make_validation_set.py "
        f"--rate-limit): {kind} of {n}, {threat}, rate limit {limit} m/s^2.",
        f"valr-{index:02d}",
        f"validation rate limit: {kind} of {n} followers, {limit} m/s^2, {threat}",
        3000 + index, kind, n, spacing, traj, centre)
    lines += ["", _covering_threat(rng, target, offsets, centre).rstrip("\n")]
    lines += ["", "[actuation]", f"rate_limit = {limit}"]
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


def rate_limit_set(count: int, seed: int) -> dict[str, str]:
    """``{file name: TOML text}`` of the rate-limit set (``valr-XX``)."""
    rng = random.Random(seed)
    return {f"valr-{k:02d}.toml": rate_limit_text(k, rng) for k in range(count)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=12, help="scenarios to write")
    ap.add_argument("--seed", type=int, default=0, help="seed of the draws")
    ap.add_argument("--out", required=True, help="directory to write the files into")
    ap.add_argument("--extension", action="store_true",
                    help="write the off-paper extension valx-XX (edge of sensing, delays, "
                         "quadrotor) instead of val-XX")
    ap.add_argument("--rate-limit", action="store_true",
                    help="write the rate-limit set valr-XX instead of val-XX")
    a = ap.parse_args()
    make = (rate_limit_set if a.rate_limit else extension_set if a.extension
            else validation_set)
    write_set(make(a.count, a.seed), a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
