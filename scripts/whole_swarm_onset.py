"""Where the whole-swarm jammer's formation error comes from: the first seconds, before any
follower has a link sample of the leader on its path, against the rest of the mission.

    python scripts/whole_swarm_onset.py [--controllers relay-sensed,gat-dr,...]
        [--ranges 2,3,4] [--starts 0,0.02,0.2,1] [--episodes 10] [--seed 0]

Each row is the robustness matrix's ``dos-all=R`` cell (the paper's Circle, the jammer on
every follower within R m) with the jammer's ``start`` moved to S seconds (``start = 0``
is the matrix's own cell). In the matrix's cell every follower of the paper's formation
spawns inside the jammer's range, so nobody in the swarm has ever had a leader sample when
the mission begins; a later start gives every follower that many seconds of link first.
Prints e_f (m) over the whole mission, over its first ``--split`` seconds and after them,
and cr, per controller; the single-jammed-follower cell ``dos-range=R`` (the same Circle,
the jammer on F2 only) is printed as the scale of issue 14's "at most 2x" figure.
Seed 0 and 10 episodes are the matrix's own (``resform robustness``).
"""

from __future__ import annotations

import argparse
import copy

import torch

from resform.evaluation.controllers import make_controller
from resform.evaluation.robustness import build_cells
from resform.evaluation.rollout import run_episodes
from resform.simulation.scenario import validate_scenario_dict


def _cell(axis: str, value: float) -> dict:
    for c in build_cells([axis]):
        if float(c.value) == value:
            return copy.deepcopy(c.scenario)
    raise SystemExit(f"the matrix has no cell {axis}={value:g}")


def _row(scenario: dict, controller: str, episodes: int, seed: int, split: float) -> dict:
    scen = validate_scenario_dict(scenario, name=scenario["name"])
    roll = run_episodes(scen, make_controller(controller, scen), controller,
                        episodes=episodes, seed=seed)
    ef = roll.formation_error  # [T, E, F]
    k = round(split / scen.dt)
    summ = roll.summary()  # raises on a non-finite metric
    return {"all": summ["formation_error"], "early": float(ef[:k].mean()),
            "late": float(ef[k:].mean()), "cr": summ["collision_rate"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controllers", default="relay-sensed,relay-reference,pred-displacement,"
                    "displacement,gat-dr", help="comma-separated controller names")
    ap.add_argument("--ranges", default="2,3,4", help="jammer ranges R (m) of dos-all=R")
    ap.add_argument("--starts", default="0,0.02,0.2,1",
                    help="jammer start times (s); 0 is the matrix's cell")
    ap.add_argument("--split", type=float, default=5.0, help="the early window (s)")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)  # the matrix's own setting: the same numbers as its rows
    ctls = args.controllers.split(",")
    print(f"e_f (m): whole mission / first {args.split:g} s / after; cr "
          f"({args.episodes} episodes, seed {args.seed})\n")
    print("| cell | jammer start (s) | " + " | ".join(ctls) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in ctls) + " |")
    for r in (float(x) for x in args.ranges.split(",")):
        base = _cell("dos-all", r)
        for s in (float(x) for x in args.starts.split(",")):
            d = copy.deepcopy(base)
            for att in d["attackers"]:
                att["start"] = s
            rows = [_row(d, c, args.episodes, args.seed, args.split) for c in ctls]
            cells = [f"{x['all']:.4f} / {x['early']:.4f} / {x['late']:.4f}; {x['cr']:.4f}"
                     for x in rows]
            print(f"| dos-all={r:g} | {s:g} | " + " | ".join(cells) + " |")
        one = [_row(_cell("dos-range", r), c, args.episodes, args.seed, args.split)
               for c in ctls]
        print(f"| dos-range={r:g} (F2 only) | 0 | " + " | ".join(
            f"{x['all']:.4f} / {x['early']:.4f} / {x['late']:.4f}; {x['cr']:.4f}"
            for x in one) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
