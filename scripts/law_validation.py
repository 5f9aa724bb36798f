"""Score controllers on the validation set and its off-paper extension, and name the pick.

    .venv/bin/python scripts/law_validation.py \
        --controllers relay-reference,relay-sensed,relay-ahead,relay-keep,relay-reach,relay-judge \
        [--candidates a,b,...] [--episodes 10] [--seed 500] [--json OUT] [--merge JSON ...]

Each controller flies the twelve ``val-XX`` scenarios and the ``valx-XX`` extension (the
edge of sensing, delays, the quadrotor: ``scripts/make_validation_set.py --extension``)
at the comparison protocol's validation seed. It prints e_f per scenario, the mean over
each set and over both, and the pick: of the ``--candidates`` (default: every controller),
the one with the lowest mean e_f over both sets. No evaluation mission or robustness cell
takes part, so the pick can be judged on them afterwards. ``--merge`` adds the scores of
an earlier ``--json`` (same seed and episodes; two processes can split the controllers).
Any controller name ``resform eval`` takes works (learned ones need their policy).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence

from resform.evaluation.compare import VALIDATION_SEED
from resform.evaluation.controllers import make_controller
from resform.evaluation.rollout import run_episodes
from resform.simulation.scenario import (
    VALIDATION_EXTENSION,
    VALIDATION_SCENARIOS,
    load_scenario,
)

SETS = {"base": VALIDATION_SCENARIOS, "extension": VALIDATION_EXTENSION}


def score(controllers: Sequence[str], scenarios: Sequence[str], episodes: int, seed: int
          ) -> dict[str, dict[str, dict[str, float]]]:
    """``{controller: {scenario: {"formation_error", "collision_rate"}}}``."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for name in controllers:
        out[name] = {}
        for sc_name in scenarios:
            sc = load_scenario(sc_name)
            summary = run_episodes(sc, make_controller(name, sc), name, episodes=episodes,
                                   seed=seed).summary()
            out[name][sc_name] = {k: float(summary[k])
                                  for k in ("formation_error", "collision_rate")}
    return out


def means(scores: dict[str, dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """Mean e_f of each controller over each set and over both (``"all"``)."""
    res = {}
    for name, per in scores.items():
        res[name] = {s: sum(per[n]["formation_error"] for n in names) / len(names)
                     for s, names in {**SETS, "all": (*VALIDATION_SCENARIOS,
                                                      *VALIDATION_EXTENSION)}.items()}
    return res


def pick(mean: dict[str, dict[str, float]], candidates: Sequence[str] | None = None) -> str:
    """Of ``candidates`` (default: all), the controller with the lowest mean e_f over both
    sets; a tie goes to the first in ``candidates``' order."""
    names = list(candidates) if candidates else list(mean)
    return min(names, key=lambda n: mean[n]["all"])


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", required=True, help="comma-separated controller names")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=VALIDATION_SEED)
    ap.add_argument("--candidates", help="comma-separated controllers the pick is made among "
                    "(default: all of them)")
    ap.add_argument("--json", help="write the scores and means here")
    ap.add_argument("--merge", action="append", default=[],
                    help="an earlier --json whose controllers join these (repeatable)")
    a = ap.parse_args(argv)
    names = [c for c in a.controllers.split(",") if c]
    scenarios = (*VALIDATION_SCENARIOS, *VALIDATION_EXTENSION)
    scores = score(names, scenarios, a.episodes, a.seed)
    for path in a.merge:
        with open(path) as f:
            old = json.load(f)
        if (old["seed"], old["episodes"]) != (a.seed, a.episodes) or any(
                set(per) != set(scenarios) for per in old["scores"].values()):
            print(f"--merge {path}: another seed, episode count or scenario set",
                  file=sys.stderr)
            return 2
        scores.update({c: per for c, per in old["scores"].items() if c not in scores})
    names = list(scores)
    candidates = [c for c in a.candidates.split(",") if c] if a.candidates else names
    unknown = [c for c in candidates if c not in scores]
    if unknown:
        print(f"--candidates: not scored: {unknown}", file=sys.stderr)
        return 2
    bad = [(c, s) for c in scores for s, m in scores[c].items()
           if not all(math.isfinite(v) for v in m.values())]
    if bad:
        print(f"non-finite metric for {bad}", file=sys.stderr)
        return 1
    mean = means(scores)
    print("| scenario | " + " | ".join(names) + " |")
    print("| --- |" + " --- |" * len(names))
    for s in scenarios:
        print(f"| {s} | " + " | ".join(
            f"{scores[c][s]['formation_error']:.4f}"
            + (f" (cr {scores[c][s]['collision_rate']:.3f})"
               if scores[c][s]["collision_rate"] > 0 else "") for c in names) + " |")
    for s in ("base", "extension", "all"):
        print(f"| mean, {s} | " + " | ".join(f"{mean[c][s]:.4f}" for c in names) + " |")
    chosen = pick(mean, candidates)
    print(f"pick (lowest mean over all {len(scenarios)}, of {', '.join(candidates)}): {chosen}")
    if a.json:
        from resform.provenance import git_commit

        with open(a.json, "w") as f:
            json.dump({"seed": a.seed, "episodes": a.episodes, "commit": git_commit(),
                       "candidates": candidates, "scores": scores, "means": mean,
                       "pick": chosen}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
