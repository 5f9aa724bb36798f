"""``resform compare``: the comparison protocol (issue 13), every variant trained and judged alike.

The protocol, all of it here:

1. **Variants** (``VARIANTS``): encoder ``gat`` / ``entity`` / ``flatten`` x head ``concat``
   (the paper's) / ``estimate`` + auxiliary loss (ours), all PPO on ``train-tilt30``, each
   with the same agent-step budget (``--steps``, default 3 M).
2. **Tuning** (``GRID``, chosen once for all variants before any run): learning rate x
   ``std_final``; every grid point x every seed (``--seeds``, default 0-4) is a
   ``resform sweep`` trial under ``DIR/<variant>/trials/`` (resumable: rerun the command).
3. **Selection on the validation set only**: each trial's final policy flies the twelve
   ``val-XX`` scenarios (``docs/scenarios.md``) at evaluation seed ``VALIDATION_SEED``; a
   variant's grid point is the one with the lowest mean over its seeds of the mean e_f.
4. **Evaluation on data nothing was tuned on**: the selected grid point's seeds fly the
   seven missions and the robustness matrix's quick cells at ``EVALUATION_SEED`` (used
   nowhere in training or selection).
5. **Report**: mean and 95 % confidence interval (Student t over training seeds) of e_f and
   cr per variant and mission or cell: ``DIR/compare.json``, ``DIR/compare.md``,
   ``DIR/figures/compare_missions.png`` and ``compare_robustness.png``. Two variants
   differ only where their intervals do not overlap; the report says which.

``--quick`` (CI): two variants, one grid point, two seeds, a few hundred agent-steps of
training on a tiny layout, two validation scenarios, two missions and two cells, one
episode each: it checks the machinery, and its numbers mean nothing.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from resform.evaluation.robustness import build_cells
from resform.simulation.scenario import (
    BUILTIN_MISSIONS,
    VALIDATION_SCENARIOS,
    load_scenario,
    validate_scenario_dict,
)

VARIANTS: dict[str, dict[str, Any]] = {
    "gat-concat": {"encoder": "gat", "fuse": "concat"},
    "gat-estimate": {"encoder": "gat", "fuse": "estimate", "aux_coef": 1.0},
    "entity-concat": {"encoder": "entity", "fuse": "concat"},
    "entity-estimate": {"encoder": "entity", "fuse": "estimate", "aux_coef": 1.0},
    "flatten-concat": {"encoder": "flatten", "fuse": "concat"},
    "flatten-estimate": {"encoder": "flatten", "fuse": "estimate", "aux_coef": 1.0},
}
#: The tuning grid, the same for every variant (written before any comparison run).
GRID: dict[str, list[Any]] = {"lr": [3e-4, 1e-3], "std_final": [0.05, 0.1]}
SEEDS = (0, 1, 2, 3, 4)
STEPS = 3_000_000
VALIDATION_SEED = 500
EVALUATION_SEED = 1000
EPISODES = 10


@dataclass(frozen=True)
class Protocol:
    """What one ``resform compare`` run does (the defaults are the protocol above)."""

    variants: tuple[str, ...] = tuple(VARIANTS)
    grid: dict[str, list[Any]] = field(default_factory=lambda: copy.deepcopy(GRID))
    seeds: tuple[int, ...] = SEEDS
    steps: int = STEPS
    base: dict[str, Any] = field(default_factory=dict)
    validation: tuple[str, ...] = VALIDATION_SCENARIOS
    missions: tuple[str, ...] = BUILTIN_MISSIONS
    cells: tuple[str, ...] | None = None  # robustness axes (None: every quick cell)
    episodes: int = EPISODES
    episode_steps: int | None = None  # shorten every evaluation episode (quick)

    def as_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def quick_protocol() -> Protocol:
    return Protocol(
        variants=("gat-estimate", "flatten-estimate"), grid={"lr": [3e-4]}, seeds=(0, 1),
        steps=96, base={"n_envs": 2, "horizon": 8, "batch_size": 16, "hidden": 16,
                        "sim": "eager"},
        validation=("val-00", "val-09"), missions=("circle-no-attack", "circle"),
        cells=("dos-all", "spoof-bias"), episodes=1, episode_steps=100)


# --- statistics --------------------------------------------------------------------------

#: Student t quantile t_{0.975, df} for df = 1..30 (a hand-written table: scipy is not a
#: dependency for one function); 1.96 beyond.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201,
         2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069,
         2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def mean_ci(values: Sequence[float]) -> dict[str, Any]:
    """Mean and the half-width of its 95 % Student-t interval over ``values`` (training
    seeds); ``ci95`` is ``None`` for a single value."""
    x = np.asarray(values, dtype=float)
    n = x.size
    if n == 0 or not np.isfinite(x).all():
        raise ValueError(f"mean_ci: need finite values, got {list(values)}")
    half = None
    if n > 1:
        t = _T975[n - 2] if n - 1 <= len(_T975) else 1.96
        half = float(t * x.std(ddof=1) / math.sqrt(n))
    return {"mean": float(x.mean()), "ci95": half, "n": int(n), "values": [float(v) for v in x]}


def overlap(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two intervals from :func:`mean_ci` overlap (a missing interval overlaps)."""
    if a["ci95"] is None or b["ci95"] is None:
        return True
    return not (a["mean"] + a["ci95"] < b["mean"] - b["ci95"]
                or b["mean"] + b["ci95"] < a["mean"] - a["ci95"])


# --- evaluation of one trained policy ----------------------------------------------------

def _scenario(source: str | dict, episode_steps: int | None):
    scen = (validate_scenario_dict(source, name=source["name"]) if isinstance(source, dict)
            else load_scenario(source))
    return scen.with_(episode_steps=episode_steps) if episode_steps else scen


def evaluate_policy(run_dir: str, scenarios: Sequence[str | dict], episodes: int, seed: int,
                    episode_steps: int | None = None) -> list[dict[str, float]]:
    """e_f and cr of the policy in ``run_dir`` on each scenario (one torch thread)."""
    import torch

    from resform.evaluation.controllers import make_controller
    from resform.evaluation.rollout import run_episodes

    torch.set_num_threads(1)
    out = []
    for src in scenarios:
        scen = _scenario(src, episode_steps)
        roll = run_episodes(scen, make_controller("policy", scen, run_dir), "policy",
                            episodes=episodes, seed=seed)
        s = roll.summary()
        out.append({"formation_error": s["formation_error"],
                    "collision_rate": s["collision_rate"]})
    return out


# --- the protocol --------------------------------------------------------------------------

def plan(out: Path, proto: Protocol) -> dict[str, list]:
    """Every variant's sweep trials (checked configs; nothing is created)."""
    from resform.learning import sweep

    unknown = [v for v in proto.variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"compare: unknown variant {unknown} (known: {', '.join(VARIANTS)})")
    return {v: sweep.plan_trials(out / v, "ppo",
                                 {**proto.base, **VARIANTS[v], "total_steps": proto.steps},
                                 list(proto.seeds), proto.grid) for v in proto.variants}


def _point(trial) -> str:
    return json.dumps(trial.overrides, sort_keys=True)


def run_compare(out: Path, proto: Protocol, ray_address: str | None = None,
                progress: bool = True) -> dict[str, Any]:
    """Train (or resume) every trial, select on the validation set, evaluate the
    selection, and write ``compare.json``, ``compare.md`` and the figures."""
    from resform.learning import sweep

    t0 = time.perf_counter()
    out = Path(out)
    trials = plan(out, proto)
    cells = build_cells(proto.cells, quick=True)
    for ts in trials.values():
        sweep.preflight(ts)
    report: dict[str, Any] = {"protocol": proto.as_dict(), "variants": {}}
    for v, ts in trials.items():
        rows = sweep.run_sweep(out / v, ts, ray_address=ray_address, progress=progress)
        failed = [r["trial"] for r in rows if r["status"] != "done"]
        if failed:
            raise RuntimeError(f"compare: variant {v}: trials not done: {failed} "
                               f"(rerun the command to resume them)")
        # selection: validation only
        by_point: dict[str, list[float]] = {}
        val_rows = {}
        for t in ts:
            res = evaluate_policy(t.run_dir, proto.validation, proto.episodes,
                                  VALIDATION_SEED, proto.episode_steps)
            val_rows[t.name] = [r["formation_error"] for r in res]
            by_point.setdefault(_point(t), []).append(float(np.mean(val_rows[t.name])))
        scores = {p: float(np.mean(s)) for p, s in by_point.items()}
        chosen = min(scores, key=scores.get)
        picked = [t for t in ts if _point(t) == chosen]
        # evaluation: the seven missions and the robustness cells, fresh seed
        missions: dict[str, list[dict]] = {m: [] for m in proto.missions}
        cell_res: dict[str, list[dict]] = {c.name: [] for c in cells}
        for t in picked:
            for m, r in zip(proto.missions, evaluate_policy(
                    t.run_dir, proto.missions, proto.episodes, EVALUATION_SEED,
                    proto.episode_steps), strict=True):
                missions[m].append(r)
            for c, r in zip(cells, evaluate_policy(
                    t.run_dir, [c.scenario for c in cells], proto.episodes, EVALUATION_SEED,
                    proto.episode_steps), strict=True):
                cell_res[c.name].append(r)

        def stats(results: dict[str, list[dict]]) -> dict[str, Any]:
            return {k: {"formation_error": mean_ci([r["formation_error"] for r in rs]),
                        "collision_rate": mean_ci([r["collision_rate"] for r in rs])}
                    for k, rs in results.items()}

        report["variants"][v] = {
            "config": VARIANTS[v], "validation_score": scores, "selected": json.loads(chosen),
            "validation_per_trial": val_rows, "seeds": [t.seed for t in picked],
            "missions": stats(missions), "robustness": stats(cell_res)}
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps(report, indent=1))
    write_markdown(report, out)
    write_figures(report, out)
    return report


_LABEL = {"missions": "mission", "robustness": "cell"}


def _cell(s: dict[str, Any]) -> str:
    ci = "" if s["ci95"] is None else f" +- {s['ci95']:.3f}"
    return f"{s['mean']:.3f}{ci}"


def write_markdown(report: dict[str, Any], out: Path) -> str:
    """``compare.md``: the selection, then e_f (mean +- 95 % CI) per variant and mission or
    cell, and for each pair of variants where their intervals do not overlap."""
    vs = report["variants"]
    names = list(vs)
    lines = ["# Comparison", "", f"Protocol: `{json.dumps(report['protocol'])}`", "",
             "## Selection (validation set only)", "",
             "| variant | selected grid point | validation mean e_f per grid point |",
             "| --- | --- | --- |"]
    for v in names:
        pts = "; ".join(f"{p}: {s:.3f}" for p, s in vs[v]["validation_score"].items())
        lines.append(f"| {v} | `{json.dumps(vs[v]['selected'])}` | {pts} |")
    for family in ("missions", "robustness"):
        keys = list(vs[names[0]][family]) if names else []
        lines += ["", f"## {family}: e_f (m), mean +- 95 % CI over training seeds", "",
                  f"| {_LABEL[family]} | " + " | ".join(names) + " |",
                  "| --- |" + " --- |" * len(names)]
        for k in keys:
            lines.append(f"| {k} | " + " | ".join(
                _cell(vs[v][family][k]["formation_error"]) for v in names) + " |")
        lines += ["", "Non-overlapping intervals (the only differences claimed):", ""]
        claims = []
        for k in keys:
            for i, a in enumerate(names):
                for b in names[i + 1:]:
                    sa, sb = (vs[a][family][k]["formation_error"],
                              vs[b][family][k]["formation_error"])
                    if not overlap(sa, sb):
                        lo, hi = (a, b) if sa["mean"] < sb["mean"] else (b, a)
                        claims.append(f"- {k}: {lo} < {hi}")
        lines += claims or ["- none"]
    text = "\n".join(lines) + "\n"
    (out / "compare.md").write_text(text)
    return text


def write_figures(report: dict[str, Any], out: Path) -> list[Path]:
    """One figure per family: every variant's mean and interval, per mission or cell."""
    from resform.evaluation.figures import _new_figure, _save

    vs = report["variants"]
    names = list(vs)
    made = []
    (out / "figures").mkdir(parents=True, exist_ok=True)
    for family in ("missions", "robustness"):
        keys = list(vs[names[0]][family]) if names else []
        fig = _new_figure((max(6.0, 0.6 * len(keys) * max(len(names), 1) / 2), 3.6))
        ax = fig.add_subplot()
        width = 0.8 / max(len(names), 1)
        for j, v in enumerate(names):
            st = [vs[v][family][k]["formation_error"] for k in keys]
            x = np.arange(len(keys)) + (j - (len(names) - 1) / 2) * width
            ax.errorbar(x, [s["mean"] for s in st],
                        yerr=[s["ci95"] or 0.0 for s in st], fmt="o", ms=3, capsize=2,
                        label=v)
        ax.set_xticks(np.arange(len(keys)), keys, rotation=30, fontsize=6, ha="right")
        ax.set_ylabel("formation error (m)")
        ax.set_title(f"{family}: mean and 95 % CI over training seeds", fontsize=8)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        made.append(_save(fig, out / "figures" / f"compare_{family}.png"))
    return made
