"""The learning-free laws' gains under a command rate limit: which slowing rule does the
validation set choose?

Every law of the relay family flies the critically damped gains of its velocity loop's
time constant ``tau`` (``resform.control.laws.critical_gains``: both poles at
``-1 / (2 tau)``). Behind a rate limiter (``actuation.rate_limit`` R, m/s^2 per axis) that
loop oscillates and diverges (``docs/design.md``, "Why every law fails at the 2 m/s^2 rate
limit"). The candidate rule: the gains of ``tau_law = max(tau, c / R)``, ``c`` in m/s (the
velocity change the limiter takes ``c / R`` s to slew; ``law_time_constant``); ``c = 0`` is
the law before the rule (the package's ``RATE_LIMIT_SLEW`` is the pick, 0.5 m/s).
Each candidate flies ``--controller`` on the rate-limit validation set ``valr-00`` ...
``valr-05`` (10 episodes, the validation seed); the pick is the lowest mean e_f (a tie
within 0.1 mm goes to the smaller ``c``).

    python scripts/rate_limit_gains.py [--controller relay-reach] [--candidates 0,0.25,0.5,1]
        [--scenarios valr-00,...] [--seed S]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from resform.control.classical import CLASSICAL, law_time_constant
from resform.control.laws import critical_gains
from resform.evaluation.compare import VALIDATION_SEED
from resform.evaluation.rollout import run_episodes
from resform.simulation.scenario import VALIDATION_RATE_LIMIT, load_scenario


def run(scen, controller: str, c: float, seed: int) -> tuple[float, float]:  # noqa: ANN001
    kp, kv = critical_gains(law_time_constant(scen, c))
    ctrl = CLASSICAL[controller](scen, kp, kv)
    s = run_episodes(scen, ctrl, controller, episodes=10, seed=seed).summary()
    return float(s["formation_error"]), float(s["collision_rate"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controller", default="relay-reach", help="a law of the relay family")
    ap.add_argument("--candidates", default="0,0.25,0.5,1", help="values of c (m/s)")
    ap.add_argument("--scenarios", default=",".join(VALIDATION_RATE_LIMIT))
    ap.add_argument("--seed", type=int, default=VALIDATION_SEED)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cands = [float(c) for c in args.candidates.split(",")]
    names = args.scenarios.split(",")
    table = np.zeros((len(names), len(cands), 2))
    for i, name in enumerate(names):
        scen = load_scenario(name)
        for j, c in enumerate(cands):
            table[i, j] = run(scen, args.controller, c, args.seed)
        print(f"{name:8s} R {scen.actuation.rate_limit}  " + "  ".join(
            f"c={c:g}: {table[i, j, 0]:.4f} (cr {table[i, j, 1]:.3f})"
            for j, c in enumerate(cands)), flush=True)
    pick = report_pick(table, cands, "c", width=8)
    print(f"pick: c = {pick:g} m/s")
    return 0


def report_pick(table: np.ndarray, cands: list[float], symbol: str, width: int) -> float:
    """Print the mean e_f (cr) of each candidate over ``table`` ``[scenarios, candidates,
    (e_f, cr)]`` and return the pick: the lowest mean e_f, a tie within 0.1 mm to the first
    candidate listed. Exits without a pick on a non-finite mean."""
    mean = table.mean(axis=0)
    if not np.isfinite(mean).all():
        raise SystemExit("a non-finite mean: nothing chosen")
    print(f"{'mean':{width}s}" + "  ".join(
        f"{symbol}={c:g}: {mean[j, 0]:.4f} (cr {mean[j, 1]:.4f})" for j, c in enumerate(cands)))
    best = min(mean[:, 0])
    return next(c for j, c in enumerate(cands) if mean[j, 0] <= best + 1e-4)


if __name__ == "__main__":
    raise SystemExit(main())
