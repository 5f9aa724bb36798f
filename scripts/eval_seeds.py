"""Evaluate training runs (one per seed) on the seven missions: e_f and cr per run, and the
mean with a 95 % t-interval over the runs.

    .venv/bin/python scripts/eval_seeds.py --runs runs/a_seed0,runs/a_seed1,runs/a_seed2 \
        [--missions circle,...] [--episodes 10] [--seed 0] [--json out.json]

The interval is ``mean +- t(0.975, n - 1) * sd / sqrt(n)`` over the runs (the training
seeds); with one run there is none.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from resform.evaluation.rollout import run_episodes
from resform.learning.policies import load_policy_controller
from resform.simulation.scenario import BUILTIN_MISSIONS, load_scenario

T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
        9: 2.262, 10: 2.228}


def interval(values: list[float]) -> tuple[float, float]:
    """Mean and the half-width of its 95 % t-interval (nan with one value)."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, float("nan")
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return mean, T975.get(n - 1, 1.96) * sd / math.sqrt(n)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", required=True, help="comma-separated run or policy directories")
    ap.add_argument("--missions", default=",".join(BUILTIN_MISSIONS))
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed")
    ap.add_argument("--json")
    args = ap.parse_args()
    runs = args.runs.split(",")
    table: dict[str, dict] = {}
    for m in args.missions.split(","):
        scen = load_scenario(m)
        rows = []
        for run in runs:
            ctrl = load_policy_controller("policy", scen, run)
            s = run_episodes(scen, ctrl, "policy", args.episodes, args.seed).summary()
            rows.append({"run": run, "formation_error": s["formation_error"],
                         "collision_rate": s["collision_rate"]})
        mean, half = interval([r["formation_error"] for r in rows])
        table[m] = {"runs": rows, "formation_error_mean": mean, "formation_error_ci95": half}
        per = " / ".join(f"{r['formation_error']:.3f}" for r in rows)
        crs = " / ".join(f"{r['collision_rate']:.4f}" for r in rows)
        print(f"{m:18s} e_f {per}   mean {mean:.3f} +- {half:.3f}   cr {crs}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(table, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
