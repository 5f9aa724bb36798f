"""How much of its bound a residual policy's learned correction uses on jammed followers:
per scenario, the mean ``|tanh(net)|`` of the correction's velocity part over the jammed
rows of every decision, and the fraction above 0.9 (at its bound, where tanh's gradient is
gone).

    python scripts/correction_saturation.py [--policy gat-dr] [--scenarios val-00,...]
        [--seed 500] [--episodes 4] [--steps 400]

By default on the comparison protocol's validation set at its seed. A policy dir (a run's
``final/``) works as ``--policy NAME=DIR``.
"""

from __future__ import annotations

import argparse

import torch

from resform.evaluation.compare import VALIDATION_SCENARIOS, VALIDATION_SEED
from resform.learning.policies import load_policy_controller
from resform.simulation.core import Simulator
from resform.simulation.scenario import load_scenario


def saturation(name: str, policy_dir: str | None, scenario: str, seed: int, episodes: int,
               steps: int) -> tuple[float, float, int]:
    """(mean |tanh|, fraction > 0.9, jammed row-decisions) of one scenario."""
    scen = load_scenario(scenario)
    ctl = load_policy_controller(name, scen, policy_dir)
    net = ctl.actor.net
    inner, seen = net.forward, []

    def spy(*a, **k):  # noqa: ANN002, ANN003, ANN202 - the net's own signature
        out = inner(*a, **k)
        seen.append(out)
        return out

    net.forward = spy
    sim = Simulator(scen, seed=seed)
    out = sim.reset(episodes)
    ctl.reset()
    total, above, n = 0.0, 0, 0
    for _ in range(min(steps, scen.episode_steps)):
        action = ctl(out.meas, out.obs)
        if seen:
            raw = seen.pop()
            raw = raw[0] if isinstance(raw, tuple) else raw  # (out, link) with fuse estimate
            corr = torch.tanh(raw)[..., :3][~out.meas.link_up]
            total += float(corr.abs().sum())
            above += int((corr.abs() > 0.9).sum())
            n += corr.numel()
        out = sim.step(out.state, action)
    return (total / n if n else float("nan")), (above / n if n else float("nan")), n // 3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", default="gat-dr", help="a shipped name, or NAME=DIR")
    ap.add_argument("--scenarios", default=",".join(VALIDATION_SCENARIOS))
    ap.add_argument("--seed", type=int, default=VALIDATION_SEED)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--steps", type=int, default=400)
    args = ap.parse_args()
    torch.set_num_threads(1)
    name, _, pdir = args.policy.partition("=")
    print("| scenario | mean abs tanh | fraction > 0.9 | jammed row-decisions |")
    print("| --- | --- | --- | --- |")
    for scen in args.scenarios.split(","):
        with torch.no_grad():
            m, f, n = saturation(name, pdir or None, scen, args.seed, args.episodes, args.steps)
        print(f"| {scen} | {m:.3f} | {f:.2f} | {n} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
