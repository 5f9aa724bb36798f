"""Install a ``resform compare`` variant's pick as a shipped policy (issue 13's seed rule).

    .venv/bin/python scripts/ship_from_compare.py --compare DIR --variant gat-estimate \
        --name gat
    .venv/bin/python scripts/ship_from_compare.py --compare DIR --variant est-gat \
        --name est-displacement

The pick is ``compare.json``'s ``pick``: among the selected grid point's seeds, the one
with the lowest mean e_f over the validation set (``val-00`` .. ``val-11`` at the
validation seed). No evaluation mission takes part in the choice. Into
``src/resform/policies/<name>/`` go the pick's weights (and, for a policy, its ONNX
export), every seed's training log (the reward curves of ``resform reproduce``), and
``meta.json``: the variant, its config and grid point, the seed rule and its validation
scores, the code commit that trained each seed (the run's ``provenance.json``; for a run
that predates that file, the commit given by ``--trained-at``, marked as given), and the
variant's mean and 95 % interval over its seeds on each mission at the protocol's
evaluation seed, which ``resform reproduce`` prints beside the shipped value.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from resform.evaluation.compare import EVALUATION_SEED, VALIDATION_SEED
from resform.provenance import git_commit


def _commit(source: Path, given: str | None) -> dict[str, str]:
    prov = source / "provenance.json"
    if prov.is_file():
        return {"commit": json.loads(prov.read_text())["commit"], "from": "provenance.json"}
    if given is None:
        raise SystemExit(f"{source}: no provenance.json (a run older than that file); give "
                         "the commit that trained it with --trained-at")
    return {"commit": given, "from": "--trained-at (the run predates provenance.json)"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--compare", required=True, help="a resform compare --out directory")
    ap.add_argument("--variant", required=True, help="the variant whose pick is shipped")
    ap.add_argument("--name", required=True, help="shipped name: gat, ppo, sac, gat-dr, "
                    "gat-relay or est-displacement")
    ap.add_argument("--trained-at", help="commit of runs without provenance.json")
    args = ap.parse_args()
    report = json.loads((Path(args.compare) / "compare.json").read_text())
    if args.variant not in report["variants"]:
        raise SystemExit(f"{args.variant}: not in {args.compare}/compare.json "
                         f"(has {', '.join(report['variants'])})")
    v = report["variants"][args.variant]
    pick = Path(v["pick"]["source"])
    if not pick.is_dir():
        raise SystemExit(f"{pick}: the pick's run directory is gone (runs/ is not kept); "
                         f"retrain it with resform compare --out <that directory's compare "
                         f"dir> --variants {args.variant} --seeds {v['pick']['seed']} and the "
                         "same grid, then check that its validation score is the report's")
    sources = {s: pick.parent / name for s, name in zip(
        v["seeds"], v["validation_per_trial"], strict=True)}
    # seeds whose run directories did not survive (a report merged from an earlier
    # machine): their scores and figures are in the report, their logs are not
    lost = sorted(s for s, src in sources.items() if not src.is_dir())
    sources = {s: src for s, src in sources.items() if s not in lost}
    merged_commit = report.get("merged", {}).get(args.variant, {}).get("commit")
    dest = Path(__file__).resolve().parents[1] / "src" / "resform" / "policies" / args.name
    tmp = dest.with_name(dest.name + ".new")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    estimator = v["kind"] == "estimator"
    if estimator:
        shutil.copy2(pick / "estimator.safetensors", tmp / "estimator.safetensors")
    else:
        for f in ("policy.safetensors",):
            shutil.copy2(pick / "final" / f, tmp / f)
        for s, src in sources.items():
            shutil.copy2(src / "train_log.csv", tmp / f"train_log_seed{s}.csv")
    proto = report["protocol"]
    meta = {
        "name": args.name, "variant": args.variant, "kind": v["kind"],
        "command": "python scripts/ship_from_compare.py " + " ".join(sys.argv[1:]),
        "shipped_at_commit": git_commit(),
        "config": v["config"], "grid_point": v["selected"],
        "steps": proto["steps"] if v["kind"] == "rl" else None,  # a fit has no RL budget
        "weights_from_seed": v["pick"]["seed"],
        "seed_selection": ("resform compare's seed rule: the lowest mean formation error "
                           f"over the validation set {proto['validation'][0]} .. "
                           f"{proto['validation'][-1]} at evaluation seed "
                           f"{VALIDATION_SEED}; no evaluation mission takes part"),
        "validation_mean_formation_error": dict(zip(
            [str(s) for s in v["seeds"]], v["validation_per_trial"].values(), strict=True)),
        "trained_commit": {**{str(s): _commit(src, args.trained_at)
                              for s, src in sources.items()},
                           **{str(s): {"commit": merged_commit or args.trained_at,
                                       "from": "the report (the run directory is gone)"}
                              for s in lost}},
        "train_logs_missing": {"seeds": lost, "why": "their run directories did not "
                               "survive the machine they trained on"} if lost else None,
        "seeds": v["seeds"],
        "evaluation_seed": EVALUATION_SEED,
        "episodes": proto["episodes"],
        "seed_mean_ci95": {m: {k: {x: st[k][x] for x in ("mean", "ci95", "n", "values")}
                               for k in ("formation_error", "collision_rate")}
                           for m, st in v["missions"].items()},
    }
    if estimator:  # the estimator's own record (config, losses) beside the shipping one
        meta["estimator"] = json.loads((pick / "meta.json").read_text())
    else:  # the pick's whole training config
        meta["run_config"] = json.loads((pick / "config.json").read_text())
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    if not estimator:
        from resform.deployment.export import export_onnx

        # the flight runtime flies shipped policies from this file, without torch
        export_onnx(tmp, tmp / "policy.onnx")
    if dest.exists():
        shutil.rmtree(dest)
    tmp.rename(dest)
    print(f"{args.variant} seed {v['pick']['seed']} -> {dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
