"""Write a training scenario whose leader pool adds randomly oriented copies of each shape.

    .venv/bin/python scripts/make_tilted_pool.py --max-tilt 30 --copies 4 --seed 0 \
        --name train-tilt30 --out src/resform/simulation/scenarios/train-tilt30.toml

The base is the built-in ``train-tilt`` scenario (formation, spawns, attacker); its leader
pool is replaced by the paper's five planar shapes plus ``copies`` copies of each, every
copy rotated by a tilt drawn uniformly over the spherical cap of half-angle ``max_tilt``
(cos(tilt) uniform in [cos(max_tilt), 1]) about a horizontal axis of uniform azimuth. The
draws are listed in the written file, so the scenario itself needs no random state.
"""

from __future__ import annotations

import argparse
import math
import random
import re
from importlib import resources

SHAPES = (
    '{ type = "circle", radius = 2.0, omega = 1.0',
    '{ type = "line_x", length = 4.0, period = 8.0',
    '{ type = "line_y", length = 4.0, period = 8.0',
    '{ type = "square", side = 3.0, side_time = 3.0',
    '{ type = "figure_eight", scale = 1.2, omega = 1.0',
)


def tilted_pool(max_tilt: float, copies: int, seed: int) -> list[str]:
    """TOML inline tables: the planar shapes, then ``copies`` random orientations of each."""
    rng = random.Random(seed)
    rows = [s + " }," for s in SHAPES]
    lo = math.cos(math.radians(max_tilt))
    for shape in SHAPES:
        for _ in range(copies):
            tilt = math.degrees(math.acos(1.0 - rng.random() * (1.0 - lo)))
            rows.append(f"{shape}, tilt = {tilt:.1f}, tilt_axis = {rng.random() * 360.0:.1f} }},")
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-tilt", type=float, default=30.0, help="cap half-angle, degrees")
    ap.add_argument("--copies", type=int, default=4, help="tilted copies per shape")
    ap.add_argument("--seed", type=int, default=0, help="seed of the orientation draws")
    ap.add_argument("--name", default="train-tilt30", help="scenario name written")
    ap.add_argument("--out", required=True, help="TOML file to write")
    a = ap.parse_args()
    base = resources.files("resform.simulation").joinpath("scenarios/train-tilt.toml").read_text()
    pool = "trajectories = [\n  " + "\n  ".join(tilted_pool(a.max_tilt, a.copies, a.seed)) + "\n]"
    text = re.sub(r"trajectories = \[.*?\n\]", lambda _: pool, base, flags=re.S)
    text = re.sub(r'^name = ".*"$', f'name = "{a.name}"', text, flags=re.M)
    desc = (f"Training with randomly oriented paths: the paper's five planar shapes plus "
            f"{a.copies} copies of each, tilted out of the horizontal plane in orientations "
            f"drawn uniformly over the {a.max_tilt:g} degree cap (cos(tilt) uniform) about "
            f"random horizontal axes "
            f"(scripts/make_tilted_pool.py --max-tilt {a.max_tilt:g} --copies {a.copies} "
            f"--seed {a.seed}), so the policy meets vertical leader motion in every "
            f"direction (the unseen 3D lemniscate has 2.4 m of it).")
    text = re.sub(r'^description = ".*"$', lambda _: f'description = "{desc}"', text, flags=re.M)
    with open(a.out, "w") as fh:
        fh.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
