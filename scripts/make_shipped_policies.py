"""Train the shipped policies with the project's own training code and install them.

    .venv/bin/python scripts/make_shipped_policies.py [--names gat,ppo,sac] [--seeds 3]

Runs go to runs/shipped/runs/<name>_seed<k>; the policy directories (weights of the seed
resform.learning.retrain.select_seed picks, every seed's train_log, meta.json with the
command and configs) are copied into src/resform/policies/<name>/, with the ONNX export
of the weights (policy.onnx).
Configurations: resform.learning.retrain.shipped_configs().
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import torch

from resform.deployment.export import export_onnx
from resform.evaluation.rollout import run_episodes
from resform.learning.policies import load_policy_controller
from resform.learning.retrain import retrain_all
from resform.simulation.scenario import BUILTIN_MISSIONS, load_scenario


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--names", default="gat,ppo,sac")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--root", default="runs/shipped")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    names = tuple(args.names.split(","))
    cmd = "python scripts/make_shipped_policies.py " + " ".join(sys.argv[1:])
    dirs = retrain_all(Path(args.root), seeds=args.seeds, names=names, progress=False,
                       command=cmd)
    dest_root = Path(__file__).resolve().parents[1] / "src" / "resform" / "policies"
    for name, d in dirs.items():
        meta = json.loads((d / "meta.json").read_text())
        final = {}
        for m in BUILTIN_MISSIONS:
            scen = load_scenario(m)
            ctrl = load_policy_controller(name, scen, d)
            s = run_episodes(scen, ctrl, name, episodes=10, seed=0).summary()
            final[m] = {"formation_error": s["formation_error"],
                        "collision_rate": s["collision_rate"]}
        meta["final_metrics_10_episodes_seed0"] = final
        (d / "meta.json").write_text(json.dumps(meta, indent=1))
        dest = dest_root / name
        if dest.exists():
            shutil.rmtree(dest)
        shutil.copytree(d, dest)
        # the flight runtime flies shipped policies from this file, without torch
        export_onnx(dest, dest / "policy.onnx")
        print(name, json.dumps(final))
    return 0


if __name__ == "__main__":
    sys.exit(main())
