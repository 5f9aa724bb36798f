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
an earlier ``--json`` (same seed, episodes and scenario files, no controller twice; two
processes can split the controllers, and ``--controllers ""`` only joins). The JSON records
each controller's commit, read when its run started.
Any controller name ``resform eval`` takes works (learned ones need their policy).
"""

from __future__ import annotations

import argparse
import hashlib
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


def scenario_digest(scenarios: Sequence[str]) -> str:
    """A hash of the scenarios' files, so that a merge refuses a regenerated set."""
    from importlib import resources

    h = hashlib.sha256()
    folder = resources.files("resform.simulation").joinpath("scenarios/validation")
    for name in scenarios:
        h.update(name.encode() + b"\0" + folder.joinpath(f"{name}.toml").read_bytes())
    return h.hexdigest()[:16]


def main(argv: Sequence[str] | None = None) -> int:
    from resform.provenance import git_commit

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="",
                    help="comma-separated controller names to fly (may be empty with --merge)")
    ap.add_argument("--candidates", help="comma-separated controllers the pick is made among "
                    "(default: all of them)")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=VALIDATION_SEED)
    ap.add_argument("--json", help="write the scores and means here")
    ap.add_argument("--merge", action="append", default=[],
                    help="an earlier --json whose controllers join these (repeatable)")
    a = ap.parse_args(argv)
    commit = git_commit()  # the code that flies, read before the run
    scenarios = (*VALIDATION_SCENARIOS, *VALIDATION_EXTENSION)
    digest = scenario_digest(scenarios)
    olds = []
    for path in a.merge:  # checked before any flight, so a bad file costs nothing
        with open(path) as f:
            old = json.load(f)
        if (old["seed"], old["episodes"]) != (a.seed, a.episodes) or any(
                set(per) != set(scenarios) for per in old["scores"].values()) or (
                old.get("scenario_digest", digest) != digest):
            print(f"--merge {path}: another seed, episode count or scenario set",
                  file=sys.stderr)
            return 2
        olds.append(old)
    names = [c for c in a.controllers.split(",") if c]
    seen = list(names)
    for old in olds:
        twice = [c for c in old["scores"] if c in seen]
        if twice:
            print(f"--merge: {twice} scored twice", file=sys.stderr)
            return 2
        seen += list(old["scores"])
    if not seen:
        print("nothing to score: give --controllers or --merge", file=sys.stderr)
        return 2
    candidates = [c for c in (a.candidates or "").split(",") if c] or seen
    unknown = [c for c in candidates if c not in seen]
    if unknown:
        print(f"--candidates: not scored: {unknown}", file=sys.stderr)
        return 2
    scores = score(names, scenarios, a.episodes, a.seed)
    commits = {c: commit for c in names}
    for old in olds:
        scores.update(old["scores"])
        commits.update(old.get("commits") or {c: old["commit"] for c in old["scores"]})
    names = list(scores)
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
        with open(a.json, "w") as f:
            json.dump({"seed": a.seed, "episodes": a.episodes, "scenario_digest": digest,
                       "commits": commits, "candidates": candidates, "scores": scores,
                       "means": mean, "pick": chosen}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
