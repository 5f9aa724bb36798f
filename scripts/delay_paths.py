"""``relay-ahead`` against ``relay-sensed`` under a command delay, on every path of the
seven missions (their jammers removed) and the ``paper-flight`` cell.

    python scripts/delay_paths.py [--delay 5] [--episodes 4] [--seed 0] [--turn-only]

The robustness matrix's delay cells are all on the Circle, the one path a constant turn
describes exactly; this prints the same comparison where the leader speeds up, brakes and
reverses (lines, a square, a figure-eight, a lemniscate). Nothing here is tuned: the
predictor has no parameter. Prints e_f (m) per path and law, and the share of the delay's
cost that the prediction removes (the undelayed ``relay-sensed`` as the floor).
``--turn-only`` drops the along-track part of the leader's acceleration from the
prediction (``laws.tangential`` set to zero): the predictor as it was before 2026-12-24.
"""

from __future__ import annotations

import argparse
import copy

import torch

from resform.control.classical import CLASSICAL
from resform.evaluation.robustness import build_cells
from resform.evaluation.rollout import run_episodes
from resform.simulation.scenario import (
    BUILTIN_MISSIONS,
    load_scenario,
    scenario_to_dict,
    validate_scenario_dict,
)


def _ef(d: dict, name: str, law: str, episodes: int, seed: int) -> float:
    scen = validate_scenario_dict(d, name=name)
    return run_episodes(scen, CLASSICAL[law](scen), law, episodes, seed=seed).summary()[
        "formation_error"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--delay", type=int, default=5, help="command delay (steps of dt)")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--turn-only", action="store_true",
                    help="predict the leader's turn only, not its speeding up or braking")
    args = ap.parse_args()
    if args.turn_only:
        from resform.control import laws

        laws.tangential = lambda vel, acc: torch.zeros_like(vel)
    torch.set_num_threads(1)
    bases = {m: scenario_to_dict(load_scenario(m)) for m in BUILTIN_MISSIONS}
    bases["paper-flight"] = next(c for c in build_cells(["combined"])
                                 if c.value == "paper-flight").scenario
    print(f"| path (no jammer) | relay-sensed, no delay | relay-sensed, {args.delay}-step "
          "command delay | relay-ahead | share of the delay's cost removed |")
    print("| --- | --- | --- | --- | --- |")
    for name, base in bases.items():
        d = copy.deepcopy(base)
        d["attackers"] = []
        floor = _ef(d, name, "relay-sensed", args.episodes, args.seed)
        d["actuation"] = {**d.get("actuation", {}), "delay": args.delay}
        plain = _ef(d, name, "relay-sensed", args.episodes, args.seed)
        ahead = _ef(d, name, "relay-ahead", args.episodes, args.seed)
        share = (plain - ahead) / (plain - floor) if plain > floor else float("nan")
        print(f"| {name} | {floor:.4f} | {plain:.4f} | {ahead:.4f} | {100 * share:.0f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
