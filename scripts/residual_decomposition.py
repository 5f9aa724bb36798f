"""Where a residual policy's formation error comes from: the policy as trained, with its
law refreshed between decisions (``PPOConfig.law_refresh``), with its learned correction
zeroed, and both; beside the learning-free law it is built on.

    python scripts/residual_decomposition.py [--policy gat-dr] [--backbone relay-reference]
        [--scenarios val-00,...] [--seed 500] [--episodes 10]

By default on the comparison protocol's validation set at its seed (the data a design may
be selected on); ``--scenarios circle-no-attack,... --seed 1000`` reads the missions, for
the record only. Prints e_f (m) per scenario and row, and each row's mean.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from resform.evaluation.compare import EPISODES, VALIDATION_SCENARIOS, VALIDATION_SEED
from resform.evaluation.controllers import make_controller
from resform.evaluation.rollout import run_episodes
from resform.simulation.scenario import load_scenario

ROWS = ("as trained", "law refresh", "zero correction", "zero correction + refresh")


def _controller(policy: str, scen, row: str):  # noqa: ANN001, ANN202
    ctl = make_controller(policy, scen)
    if row == "backbone":
        return ctl
    actor = ctl.actor
    if "refresh" in row:
        ctl.law_refresh = True
    if "zero" in row:
        net = actor.net
        inner = net.forward

        def zeroed(*a, **k):  # noqa: ANN002, ANN003, ANN202 - the net's own signature
            out = inner(*a, **k)
            return (torch.zeros_like(out[0]), out[1]) if isinstance(out, tuple) else out * 0
        net.forward = zeroed
    return ctl


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="gat-dr")
    ap.add_argument("--backbone", default="relay-reference")
    ap.add_argument("--scenarios", default=",".join(VALIDATION_SCENARIOS))
    ap.add_argument("--seed", type=int, default=VALIDATION_SEED)
    ap.add_argument("--episodes", type=int, default=EPISODES)
    args = ap.parse_args()
    torch.set_num_threads(1)
    names = args.scenarios.split(",")
    table: dict[str, list[float]] = {}
    for row in (*ROWS, "backbone"):
        for name in names:
            scen = load_scenario(name)
            who = args.backbone if row == "backbone" else args.policy
            ctl = _controller(who, scen, row)
            s = run_episodes(scen, ctl, who, episodes=args.episodes, seed=args.seed).summary()
            table.setdefault(row, []).append(s["formation_error"])
            print(f"{row:26s} {name:20s} e_f {s['formation_error']:.4f} "
                  f"cr {s['collision_rate']:.4f}", flush=True)
    print(f"\n| row | {' | '.join(names)} | mean |")
    print(f"| --- |{' --- |' * (len(names) + 1)}")
    for row, errs in table.items():
        label = f"{args.backbone} (backbone)" if row == "backbone" else f"{args.policy}, {row}"
        print(f"| {label} | {' | '.join(f'{e:.3f}' for e in errs)} | {np.mean(errs):.3f} |")


if __name__ == "__main__":
    main()
