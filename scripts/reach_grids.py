"""``relay-reach`` and ``relay-judge`` against ``relay-ahead`` on grids whose every slot is
isolated (spacing above d_c = 0.8 m), on a path the memory predicts exactly (the Circle)
and one it does not (the Z-direction's reversing line), with the jammer on F2 or on every
follower in range.

    python scripts/reach_grids.py [--episodes 10] [--seed 3000]

The matrix's ``neighbour-edge`` axis isolates one slot; this isolates all six, so every
jammed follower moves towards another. Prints e_f (m) and cr per case. Nothing is tuned.
"""

from __future__ import annotations

import argparse
import copy

import torch

from resform.control.classical import CLASSICAL
from resform.evaluation.rollout import run_episodes
from resform.simulation.scenario import load_scenario, scenario_to_dict, validate_scenario_dict

LAWS = ("relay-ahead", "relay-reach", "relay-judge")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=3000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| path | grid spacing (m) | jammed | " + " | ".join(LAWS) + " |")
    print("| --- | --- | --- |" + " --- |" * len(LAWS))
    for mission in ("circle", "z-direction"):
        base = scenario_to_dict(load_scenario(mission))
        for spacing in (0.9, 1.2):
            for targets in ([0], "all"):
                d = copy.deepcopy(base)
                d["formation"] = {"shape": {"kind": "grid", "n": 6, "spacing": spacing}}
                d["attackers"][0]["targets"] = targets
                scen = validate_scenario_dict(d, name=f"{mission}-grid-{spacing}")
                cols = []
                for law in LAWS:
                    s = run_episodes(scen, CLASSICAL[law](scen), law, args.episodes,
                                     seed=args.seed).summary()
                    cols.append(f"{s['formation_error']:.4f} (cr {s['collision_rate']:.4f})")
                who = "F2" if targets == [0] else "all in range"
                print(f"| {mission} | {spacing} | {who} | " + " | ".join(cols) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
