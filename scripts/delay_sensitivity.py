"""How wrong may ``relay-ahead``'s latency be? The law predicting H steps ahead on a
scenario whose true measurement (or command) delay is D steps, for several H.

    python scripts/delay_sensitivity.py [--axis sensing-delay] [--delay 5]
        [--ahead 0,2,3,4,5,6,7,8,10] [--episodes 10] [--seed 0]

The scenario is the robustness matrix's ``AXIS=D`` cell (the paper's Circle with that
delay); H = 0 is ``relay-sensed``, H = D is ``relay-ahead`` with the true delay. Nothing
here picks a value: in flight the latency is measured (``control.law_latency``), and this
prints what an error in that measurement costs. Prints e_f (m) and cr per H.
"""

from __future__ import annotations

import argparse

import torch

from resform.control.classical import RelayAheadController
from resform.control.laws import MemoryLaw
from resform.evaluation.robustness import build_cells
from resform.evaluation.rollout import run_episodes
from resform.simulation.scenario import validate_scenario_dict


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--axis", default="sensing-delay",
                    choices=("sensing-delay", "command-delay"))
    ap.add_argument("--delay", type=int, default=5, help="the cell's true delay D (steps)")
    ap.add_argument("--ahead", default="0,2,3,4,5,6,7,8,10",
                    help="comma-separated horizons H (steps) the law assumes")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)  # the matrix's own setting
    cells = [c for c in build_cells([args.axis]) if c.value == args.delay]
    if not cells:
        raise SystemExit(f"the matrix has no cell {args.axis}={args.delay}")
    scen = validate_scenario_dict(cells[0].scenario, name=cells[0].scenario["name"])
    print(f"{args.axis}={args.delay} ({args.episodes} episodes, seed {args.seed})\n")
    print("| H assumed (steps) | e_f (m) | cr |")
    print("| --- | --- | --- |")
    for h in (int(x) for x in args.ahead.split(",")):
        ctl = RelayAheadController(scen)
        ctl.law = MemoryLaw(ctl.name, ctl.tau, ctl.dt, kp=ctl.kp, kv=ctl.kv, ahead_steps=h,
                            v_max=ctl.v_max, accel_max=scen.dynamics.accel_max)
        summ = run_episodes(scen, ctl, ctl.name, episodes=args.episodes,
                            seed=args.seed).summary()  # raises on a non-finite metric
        mark = " (the true delay)" if h == args.delay else " (relay-sensed)" if h == 0 else ""
        print(f"| {h}{mark} | {summ['formation_error']:.4f} | {summ['collision_rate']:.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
