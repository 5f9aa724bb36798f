"""The main job: the paper's table and figures from the shipped policies (or retrained ones).

``resform reproduce --out DIR`` evaluates every controller of the paper's Table II on the
seven missions, writes the table (ours beside the paper's) and all the paper's figures,
including the training reward curves drawn from the training logs that ship with each
policy (mean +- std over seeds), and checks the GAT targets of the project. A NaN or
infinite metric stops it with :class:`~resform.evaluation.rollout.MetricError` (raised by
:func:`~resform.evaluation.table.evaluate_grid` as soon as the pair is evaluated) before any
file is written.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np

from resform.evaluation.controllers import DISPLAY, available_controllers
from resform.evaluation.table import evaluate_grid, paper_table, write_figures, write_table
from resform.simulation.scenario import BUILTIN_MISSIONS

ATTACKED = tuple(m for m in BUILTIN_MISSIONS if m != "circle-no-attack")
PAPER_COLUMNS = ("distance", "displacement", "angle", "ppo", "sac", "gat")


def read_reward_curve(log: Path) -> tuple[np.ndarray, np.ndarray]:
    """(agent-steps, last completed episode's mean return) from a ``train_log.csv``."""
    steps, ret = [], []
    with log.open() as fh:
        for row in csv.DictReader(fh):
            try:
                r = float(row["episode_return"])
            except (KeyError, ValueError):
                continue
            if np.isfinite(r):
                steps.append(float(row["steps"]))
                ret.append(r)
    return np.asarray(steps), np.asarray(ret)


def reward_curves(policy_dirs: dict[str, Path]) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """Every ``train_log*.csv`` beside each policy, one curve per seed."""
    curves: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for name, d in policy_dirs.items():
        for log in sorted(Path(d).glob("train_log*.csv")):
            s, r = read_reward_curve(log)
            if len(s):
                curves.setdefault(DISPLAY.get(name, name), []).append((s, r))
    return curves


def shipped_seed_stats(controllers: list[str]) -> dict[str, dict]:
    """Each shipped controller's ``seed_mean_ci95`` (its meta.json, from resform compare)."""
    from resform.learning.policies import shipped_dir

    out = {}
    for c in controllers:
        meta = shipped_dir() / c / "meta.json"
        if meta.is_file():
            m = json.loads(meta.read_text())
            if "seed_mean_ci95" in m:
                out[c] = {"missions": m["seed_mean_ci95"],
                          "evaluation_seed": m["evaluation_seed"], "seeds": m["seeds"]}
    return out


def check_targets(table: dict) -> list[str]:
    """The project's bar for the shipped GAT (issue: GAT policy), as readable lines; the
    GAT is compared with the paper's other controllers (the table's extra columns are
    not the paper's)."""
    res, paper = table["results"], table["paper"]
    lines = []
    if not all("gat" in res[m] for m in res):
        return ["GAT not evaluated: no targets checked"]
    for m in res:
        g = res[m]["gat"]
        ok_ef = g["formation_error"] <= paper[m]["gat"][0]
        cr_cap = max(paper[m]["gat"][1], 0.005)
        ok_cr = g["collision_rate"] <= cr_cap
        others = {c: s["formation_error"] for c, s in res[m].items()
                  if c != "gat" and c in PAPER_COLUMNS}
        best_other = min(others, key=others.get) if others else None
        ok_best = m not in ATTACKED or best_other is None or (
            g["formation_error"] < others[best_other])
        lines.append(
            f"{m}: GAT e_f {g['formation_error']:.4f} vs paper {paper[m]['gat'][0]:.4f} "
            f"[{'ok' if ok_ef else 'MISSED'}]; cr {g['collision_rate']:.4f} <= {cr_cap:.4f} "
            f"[{'ok' if ok_cr else 'MISSED'}]"
            + (f"; best other {best_other} {others[best_other]:.4f} "
               f"[{'ok' if ok_best else 'MISSED'}]" if m in ATTACKED and best_other else ""))
    return lines


def reproduce(out: Path, episodes: int = 10, seed: int = 0, progress: bool = True,
              policy_dirs: dict[str, Path] | None = None, ray: bool = False) -> str:
    """Run the whole job into ``out``; return the markdown table. ``ray``: the (controller,
    mission) pairs run as Ray tasks of the connected Ray instance (identical results)."""
    from resform.evaluation import figures
    from resform.learning.policies import shipped_dir

    t0 = time.perf_counter()
    controllers = available_controllers()
    # beyond the paper: the displacement law on a learned link estimator (when one ships)
    # and on the neighbours' estimate, without learning (issue 13)
    if (shipped_dir() / "est-displacement" / "estimator.safetensors").is_file():
        controllers.append("est-displacement")
    controllers.append("nbr-displacement")
    if policy_dirs:
        controllers += [c for c in policy_dirs if c not in controllers]
    rollouts = evaluate_grid(controllers, BUILTIN_MISSIONS, episodes, seed,
                             policy_dirs=policy_dirs, progress=progress, ray=ray)
    md = write_table(rollouts, out, seed_stats=shipped_seed_stats(
        [c for c in controllers if not (policy_dirs and c in policy_dirs)]))
    write_figures(rollouts, out / "figures")
    dirs = {n: shipped_dir() / n for n in ("gat", "ppo", "sac")}
    dirs.update(policy_dirs or {})
    curves = reward_curves(dirs)
    if curves:
        figures.plot_reward_curves(curves, out / "figures" / "reward_curves.png",
                                   "Training reward (mean +- std over seeds)")
    table = json.loads((out / "table.json").read_text())
    lines = check_targets(table)
    (out / "targets.txt").write_text("\n".join(lines) + "\n")
    paper_table()  # validates the packaged paper numbers
    md += "\nTargets (shipped GAT):\n" + "\n".join(f"- {x}" for x in lines) + "\n"
    md += f"\nWall time: {time.perf_counter() - t0:.1f} s\n"
    return md
