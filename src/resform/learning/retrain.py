"""Retrain the shipped policies: the one place their training configurations live.

``resform reproduce --train`` and ``scripts/make_shipped_policies.py`` both call
:func:`retrain_all`; a policy directory gets ``policy.safetensors`` (the final
weights of the seed :func:`select_seed` picks), one ``train_log_seed<k>.csv`` per seed (the
reward curves), and ``meta.json`` with the exact command, seeds, configs, wall times and
the selection.

Seed selection uses training data only (never the evaluation missions): the seed whose
logged episode formation error, averaged over the last 10 % of its training log, is
lowest. The same rule for every algorithm.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import time
from pathlib import Path

from resform.learning.config import ConfigError, PPOConfig, SACConfig, TrainConfig, config_to_dict
from resform.learning.runs import load_run_config
from resform.learning.train import train


def shipped_configs() -> dict[str, TrainConfig]:
    """The configurations of the shipped ``gat``, ``ppo`` (attention-free) and ``sac``."""
    # All three learn on the same scenario: the paper's pool plus randomly oriented copies
    # of it (train-tilt30, docs/scenarios.md), so that none of them meets vertical motion
    # first on the unseen 3D lemniscate. The GAT is the link estimator of docs/design.md at
    # the grid point resform compare's four-point grid selected on the validation set
    # (docs/design.md, "The tuning grid at last"), and the attention-free PPO at its own
    # selected point (lr 3e-4 as before, std_final 0.1).
    return {
        "gat": PPOConfig(encoder="gat", scenario="train-tilt30", fuse="estimate",
                         aux_coef=1.0, lr=1e-3, std_final=0.1),
        "ppo": PPOConfig(encoder="flatten", scenario="train-tilt30", std_final=0.1),
        # 10 updates of 1024 per 10 agent-steps cost ~5 ms per agent-step on 2 cores:
        # 3 M steps would take about 4 h per seed, so the SAC baseline trains 100 k.
        "sac": SACConfig(encoder="flatten", total_steps=100_000, scenario="train-tilt30",
                         normalize=False),
    }


def _complete_run_matches(run: Path, cfg: TrainConfig) -> bool:
    """A finished run with the same config (``threads`` aside) is reused, not retrained."""
    if not (run / "final" / "policy.safetensors").is_file() or not (run / "config.json").is_file():
        return False
    try:
        saved = load_run_config(run)
    except ConfigError:
        return False
    return saved.replace(threads=0) == cfg.replace(threads=0)


def train_one(cfg: TrainConfig, run: Path, progress: bool) -> float:
    if _complete_run_matches(run, cfg):
        log = run / "train_log.csv"
        rows = log.read_text().strip().splitlines()
        return float(rows[-1].split(",")[2]) if len(rows) > 1 else 0.0
    t0 = time.perf_counter()
    train(cfg, run, progress=progress)
    return time.perf_counter() - t0


def final_training_error(log: Path, tail: float = 0.1) -> float:
    """Mean ``episode_formation_error`` over the last ``tail`` fraction of a training log's
    rows (``inf`` when the log has no finished episode there)."""
    with open(log, newline="") as fh:
        rows = list(csv.DictReader(fh))
    vals = [float(r["episode_formation_error"]) for r in rows[-max(1, int(len(rows) * tail)):]
            if r.get("episode_formation_error") not in (None, "", "nan")]
    vals = [v for v in vals if math.isfinite(v)]
    return sum(vals) / len(vals) if vals else math.inf


def select_seed(logs: dict[int, Path]) -> int:
    """The seed with the lowest :func:`final_training_error` (ties: the lowest seed)."""
    return min(sorted(logs), key=lambda s: final_training_error(logs[s]))


def retrain_all(root: Path, seeds: int = 3, names: tuple[str, ...] = ("gat", "ppo", "sac"),
                progress: bool = True, command: str = "resform reproduce --train"
                ) -> dict[str, Path]:
    """Train every named policy for ``seeds`` seeds under ``root``; return policy dirs."""
    root = Path(root)
    out: dict[str, Path] = {}
    for name in names:
        base = shipped_configs()[name]
        pdir = root / name
        pdir.mkdir(parents=True, exist_ok=True)
        runs = []
        for seed in range(seeds):
            cfg = base.replace(seed=seed)
            run = root / "runs" / f"{name}_seed{seed}"
            wall = train_one(cfg, run, progress)
            shutil.copyfile(run / "train_log.csv", pdir / f"train_log_seed{seed}.csv")
            runs.append({"seed": seed, "run_dir": str(run), "wall_s": round(wall, 1),
                         "config": config_to_dict(cfg)})
        logs = {r["seed"]: Path(r["run_dir"]) / "train_log.csv" for r in runs}
        best = select_seed(logs)
        shutil.copyfile(root / "runs" / f"{name}_seed{best}" / "final" / "policy.safetensors",
                        pdir / "policy.safetensors")
        (pdir / "meta.json").write_text(json.dumps(
            {"name": name, "command": command, "weights_from_seed": best,
             "seed_selection": "lowest mean training episode formation error over the last "
                               "10% of the training log (training data only)",
             "final_training_error": {s: round(final_training_error(p), 4)
                                      for s, p in logs.items()},
             "runs": runs}, indent=1))
        out[name] = pdir
    return out
