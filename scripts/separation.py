"""A separation term on any controller: does keeping apart from sensed neighbours cut the
collisions the laws still have, at no cost in formation error?

The measurement behind ``sep-<name>``. The term itself lives in
:mod:`resform.control.separation` (its docstring has the equation and the constants;
``docs/design.md``, "Separation"). Each line compares the controller alone with the
controller plus the push.

Without ``--ahead`` the push is made from the neighbour positions as measured (the first
measurement). ``--ahead`` is what ``sep-<name>`` does: the neighbours are first predicted
to when the push acts, through the scenario's declared measurement and command delays.
``--horizon T`` pushes from each neighbour's closest approach within the next ``T`` s
(``Separated(..., horizon=T)``; 0, the script's default, is the push before the horizon;
``sep-<name>`` takes ``resform.control.separation.HORIZON``, 0.3 s).

    python scripts/separation.py validation [--controller relay-reach] [--ahead] [--horizon T]
    python scripts/separation.py cells [--controller relay-reach] [--axes a,b,...] [--ahead]
        [--horizon T] [--seed S]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from resform.control.separation import Separated
from resform.evaluation.compare import VALIDATION_SEED
from resform.evaluation.controllers import make_controller
from resform.evaluation.robustness import AXIS_NAMES, build_cells
from resform.evaluation.rollout import run_episodes
from resform.simulation.scenario import (
    VALIDATION_EXTENSION,
    VALIDATION_SCENARIOS,
    load_scenario,
    validate_scenario_dict,
)


def _run(scen, name: str, seed: int, separated: bool, ahead: bool = False,
         horizon: float = 0.0) -> tuple[float, float]:
    ctrl = make_controller(name, scen, None)
    if separated:
        ctrl = Separated(ctrl, scen, ahead=ahead, horizon=horizon)
    s = run_episodes(scen, ctrl, name, episodes=10, seed=seed).summary()
    return float(s["formation_error"]), float(s["collision_rate"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("part", choices=("validation", "cells"))
    ap.add_argument("--controller", default="relay-reach")
    ap.add_argument("--axes", default=",".join(AXIS_NAMES))
    ap.add_argument("--ahead", action="store_true",
                    help="predict the neighbours through the declared delays first")
    ap.add_argument("--seed", type=int, default=None,
                    help="evaluation seed (default: the validation seed, or 0 for the cells)")
    ap.add_argument("--horizon", type=float, default=0.0,
                    help="s: push from each neighbour's closest approach within this time")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.part == "validation":
        seed = VALIDATION_SEED if args.seed is None else args.seed
        cases = [(v, load_scenario(v), seed)
                 for v in (*VALIDATION_SCENARIOS, *VALIDATION_EXTENSION)]
    else:
        seed = 0 if args.seed is None else args.seed
        cases = [(c.name, validate_scenario_dict(c.scenario, name=c.scenario["name"]), seed)
                 for c in build_cells(args.axes.split(","))]
    rows = []
    for name, scen, seed in cases:
        plain = _run(scen, args.controller, seed, False)
        sep = _run(scen, args.controller, seed, True, args.ahead, args.horizon)
        rows.append((plain, sep))
        print(f"{name:36s} {args.controller} {plain[0]:.4f} (cr {plain[1]:.3f})  separated"
              f"{' ahead' if args.ahead else ''}"
              f"{f' horizon {args.horizon:g}' if args.horizon else ''} "
              f"{sep[0]:.4f} (cr {sep[1]:.3f})", flush=True)
    p, s = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    print(f"mean over {len(rows)}: {args.controller} e_f {p[:, 0].mean():.4f} cr "
          f"{p[:, 1].mean():.4f}  separated e_f {s[:, 0].mean():.4f} cr {s[:, 1].mean():.4f}")
    print(f"cr <= 0.005 in {int((p[:, 1] <= 0.005).sum())} plain, "
          f"{int((s[:, 1] <= 0.005).sum())} separated, of {len(rows)}")


if __name__ == "__main__":
    main()
