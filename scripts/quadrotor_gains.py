"""The learning-free laws' gains on the rigid-body quadrotor: does the validation set
choose stiffer ones?

On the quadrotor the relay laws make their critically damped gains for the outer velocity
loop's time constant ``tau = 1 / k_vel`` (0.5-0.56 s), soft gains (k_p 1, k_v 2 /s), and
every law holds 0.22-0.29 m, a steady lag behind the leader (``docs/design.md``, "Not
covered"). The candidate rule: the gains of ``tau_gain = f tau`` (``f < 1`` stiffer), with
the velocity loop's own ``tau`` still in the command ``v_i + tau a_i``; ``f = 1`` is the law
as shipped. Each candidate flies ``--controller`` on the extension's quadrotor family
(``valx-03``, ``-07``, ``-11``, ``-15``, ``-19``, ``-23``; 10 episodes, the validation seed);
the pick is the lowest mean e_f (a tie within 0.1 mm goes to the first listed, the larger
``f`` in the default order; ``rate_limit_gains.report_pick``).

    python scripts/quadrotor_gains.py [--controller relay-reach] [--candidates 1,0.7,0.5,0.35]
    python scripts/quadrotor_gains.py --cells [--candidates 1,F] [--seed 0]

``--cells`` flies the candidates on the robustness matrix's quadrotor cells instead (the
``dynamics`` axis and the combined quadrotor case; evaluation data: judge a pick there,
never choose one).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from rate_limit_gains import report_pick  # scripts/ is on the path when run as a script

from resform.control.classical import CLASSICAL
from resform.control.laws import critical_gains
from resform.evaluation.compare import VALIDATION_SEED
from resform.evaluation.robustness import build_cells
from resform.evaluation.rollout import run_episodes
from resform.simulation.core import velocity_time_constant
from resform.simulation.scenario import VALIDATION_EXTENSION, load_scenario, validate_scenario_dict

QUADROTOR_FAMILY = VALIDATION_EXTENSION[3::4]  # valx-03, -07, ..., -23


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controller", default="relay-reach", help="a law of the relay family")
    ap.add_argument("--candidates", default="1,0.7,0.5,0.35", help="values of f")
    ap.add_argument("--seed", type=int, default=None,
                    help="evaluation seed (default: the validation seed; 0 with --cells)")
    ap.add_argument("--cells", action="store_true",
                    help="the matrix's quadrotor cells instead of the validation family")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cands = [float(f) for f in args.candidates.split(",")]
    if args.cells:
        seed = 0 if args.seed is None else args.seed
        cases = [(c.name, validate_scenario_dict(c.scenario, name=c.scenario["name"]))
                 for c in build_cells(["dynamics", "combined"])]
        cases = [(n, sc) for n, sc in cases if sc.dynamics.model == "quadrotor"]
    else:
        seed = VALIDATION_SEED if args.seed is None else args.seed
        cases = [(name, load_scenario(name)) for name in QUADROTOR_FAMILY]
    args.seed = seed
    table = np.zeros((len(cases), len(cands), 2))
    for i, (name, scen) in enumerate(cases):
        assert scen.dynamics.model == "quadrotor", name
        tau = velocity_time_constant(scen)
        for j, f in enumerate(cands):
            ctrl = CLASSICAL[args.controller](scen, *critical_gains(f * tau))
            s = run_episodes(scen, ctrl, args.controller, episodes=10, seed=args.seed).summary()
            table[i, j] = s["formation_error"], s["collision_rate"]
        print(f"{name:36s} {scen.dynamics.preset:9s} " + "  ".join(
            f"f={f:g}: {table[i, j, 0]:.4f} (cr {table[i, j, 1]:.3f})"
            for j, f in enumerate(cands)), flush=True)
    pick = report_pick(table, cands, "f", width=47)
    print(f"pick: f = {pick:g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
