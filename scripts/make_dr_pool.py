"""Write the randomised training scenarios of the ``train-dr`` pool (issue 14).

    .venv/bin/python scripts/make_dr_pool.py --count 16 --seed 1 \
        --out src/resform/simulation/scenarios/train-dr

The validation set's generator (``make_validation_set.py``: its formations, trajectory
shapes and threats, and its exclusions of the seven missions' geometry), drawn with
another seed and wider: 3-12 followers, leader speeds 0.5-2.8 m/s (v_max is 3), two more
threats (whole-swarm jamming in random bursts, and none), and on top, per scenario,
measurement noise and delays (every second scenario) and the Tello quadrotor model
(every third). Scenario k takes the formation kind, the trajectory type and the threat in
turn from fixed cycles (16 scenarios: every trajectory type and threat at least twice)
and draws the rest from ``random.Random(seed)``. The draws are written into the files.
"""

from __future__ import annotations

import argparse
import random

from make_validation_set import THREATS, _r, _threat, draw_geometry, head_lines, write_set

DR_THREATS = (*THREATS, "bursts-all", "none")


def _dr_threat(rng: random.Random, kind: str, n: int, centre: tuple[float, float, float]
               ) -> str:
    if kind == "none":
        return ""
    if kind == "bursts-all":
        return ('[[attackers]]\nposition = [0.0, 0.0, 0.0]\nrange = 1000.0\ntargets = "all"\n'
                f"bursts = {{ mean_on = {_r(rng.uniform(1.0, 4.0))}, "
                f"mean_off = {_r(rng.uniform(2.0, 6.0))} }}\n")
    return _threat(rng, kind, n, centre)


def scenario_text(index: int, rng: random.Random) -> str:
    kind, n, spacing, traj, centre = draw_geometry(rng, index, max_followers=12,
                                                   speeds=(0.5, 2.8))
    threat = DR_THREATS[index % len(DR_THREATS)]
    attack = _dr_threat(rng, threat, n, centre).rstrip("\n")
    noisy = index % 2 == 1
    quad = index % 3 == 2
    lines = head_lines(
        f"# Randomised training scenario {index} (scripts/make_dr_pool.py): {kind} of {n}, "
        f"{threat}{', noisy' if noisy else ''}{', quadrotor' if quad else ''}.",
        f"dr-{index:02d}", f"train-dr: {kind} of {n} followers, {threat}", 2000 + index,
        kind, n, spacing, traj, centre)
    if attack:
        lines += ["", attack]
    if noisy:
        lines += ["", "[sensing]", f"position_noise = {_r(rng.uniform(0.0, 0.03), 3)}",
                  f"velocity_noise = {_r(rng.uniform(0.0, 0.1), 3)}",
                  f"delay = {rng.randint(0, 3)}", "", "[actuation]",
                  f"delay = {rng.randint(0, 2)}"]
    if quad:
        lines += ["", "[dynamics]", 'model = "quadrotor"', 'preset = "tello"']
    return "\n".join(lines) + "\n"


def dr_pool(count: int, seed: int) -> dict[str, str]:
    """``{file name: TOML text}`` of the pool's randomised scenarios."""
    rng = random.Random(seed)
    return {f"dr-{k:02d}.toml": scenario_text(k, rng) for k in range(count)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=16, help="scenarios to write")
    ap.add_argument("--seed", type=int, default=1, help="seed of the draws")
    ap.add_argument("--out", required=True, help="directory to write dr-XX.toml into")
    a = ap.parse_args()
    write_set(dr_pool(a.count, a.seed), a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
