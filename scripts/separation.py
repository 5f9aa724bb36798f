"""A separation term on any controller: does keeping apart from sensed neighbours cut the
collisions the laws still have, at no cost in formation error?

A measurement, not a controller of the package (``docs/design.md``, "Separation"). Each
follower adds to its controller's velocity command a push away from every drone it senses
(its neighbour buffer, the leader included) closer than ``d_safe = 2 x
collision_distance``::

    v_sep_i = K * sum_j max(0, d_safe - |r_ij|) / d_safe * (-r_ij / |r_ij|)

with ``K = 2 m/s`` (1 m/s at the collision distance itself); the sum is clipped to ``K``
in norm, the command to ``v_max`` per axis. Neighbour sensing is never jammed or spoofed,
so the term works in every mode. Both constants are fixed here, not fitted. A law that
remembers its commands (the predicting laws) remembers its own, without the push.

``--ahead``: the neighbours' positions are first predicted to when the push acts, through
the scenario's declared measurement and command delays (``H = D + K`` steps), at their
measured relative velocity: ``r_ij + (v_j - v_i) H dt`` (the push on stale positions made
collisions under a sensing delay; ``docs/design.md``, "Separation").

    python scripts/separation.py validation [--controller relay-reach] [--ahead]
    python scripts/separation.py cells [--controller relay-reach] [--axes a,b,...] [--ahead]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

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

#: m/s: the push at zero distance; half of it at the collision distance (d_safe / 2).
K_SEP = 2.0


def separation_velocity(nbr_rel: torch.Tensor, nbr_mask: torch.Tensor, d_safe: float,
                        gain: float = K_SEP) -> torch.Tensor:
    """``[B, F, 3]`` push (m/s) away from the sensed drones closer than ``d_safe``.

    Shapes: ``nbr_rel`` ``[B, F, M, 3]`` (p_j - p_i), ``nbr_mask`` ``[B, F, M]``."""
    dist = torch.linalg.vector_norm(nbr_rel, dim=-1, keepdim=True).clamp(min=1e-6)
    weight = ((d_safe - dist) / d_safe).clamp(min=0.0) * nbr_mask[..., None]
    push = -(weight * nbr_rel / dist).sum(dim=-2) * gain
    norm = torch.linalg.vector_norm(push, dim=-1, keepdim=True)
    return push * (gain / norm.clamp(min=gain))


class Separated:
    """``inner`` with :func:`separation_velocity` added to its velocity command."""

    def __init__(self, inner, scenario, ahead: bool = False) -> None:
        self.inner = inner
        self.d_safe = 2.0 * scenario.collision_distance
        self.v_max = scenario.dynamics.v_max
        steps = scenario.sensing.delay + scenario.actuation.delay if ahead else 0
        self.lead = steps * scenario.dt  # s from the measurement to the push acting

    def reset(self) -> None:
        if hasattr(self.inner, "reset"):
            self.inner.reset()

    def __call__(self, meas, obs=None):
        act = self.inner(meas, obs).clone()
        rel = meas.nbr_rel + (meas.nbr_vel - meas.ego_vel[..., None, :]) * self.lead
        push = separation_velocity(rel, meas.nbr_mask, self.d_safe)
        act[..., :3] = (act[..., :3] + push / self.v_max).clamp(-1.0, 1.0)
        return act


def _run(scen, name: str, seed: int, separated: bool, ahead: bool = False
         ) -> tuple[float, float]:
    ctrl = make_controller(name, scen, None)
    if separated:
        ctrl = Separated(ctrl, scen, ahead)
    s = run_episodes(scen, ctrl, name, episodes=10, seed=seed).summary()
    return float(s["formation_error"]), float(s["collision_rate"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("part", choices=("validation", "cells"))
    ap.add_argument("--controller", default="relay-reach")
    ap.add_argument("--axes", default=",".join(AXIS_NAMES))
    ap.add_argument("--ahead", action="store_true",
                    help="predict the neighbours through the declared delays first")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.part == "validation":
        cases = [(v, load_scenario(v), VALIDATION_SEED)
                 for v in (*VALIDATION_SCENARIOS, *VALIDATION_EXTENSION)]
    else:
        cases = [(c.name, validate_scenario_dict(c.scenario, name=c.scenario["name"]), 0)
                 for c in build_cells(args.axes.split(","))]
    rows = []
    for name, scen, seed in cases:
        plain = _run(scen, args.controller, seed, False)
        sep = _run(scen, args.controller, seed, True, args.ahead)
        rows.append((plain, sep))
        print(f"{name:36s} {args.controller} {plain[0]:.4f} (cr {plain[1]:.3f})  separated"
              f"{' ahead' if args.ahead else ''} "
              f"{sep[0]:.4f} (cr {sep[1]:.3f})", flush=True)
    p, s = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    print(f"mean over {len(rows)}: {args.controller} e_f {p[:, 0].mean():.4f} cr "
          f"{p[:, 1].mean():.4f}  separated e_f {s[:, 0].mean():.4f} cr {s[:, 1].mean():.4f}")
    print(f"cr <= 0.005 in {int((p[:, 1] <= 0.005).sum())} plain, "
          f"{int((s[:, 1] <= 0.005).sum())} separated, of {len(rows)}")


if __name__ == "__main__":
    main()
