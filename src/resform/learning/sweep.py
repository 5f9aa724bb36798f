"""Sweeps: every seed x grid point is a trial, each a ``resform train`` run directory.

Layout::

    DIR/trials/NAME/   a run directory (resform.learning.runs), NAME e.g.
                       ``seed0__lr=0.0003__std_final=0.05`` (the seed, then the grid point)
    DIR/summary.json   one row per trial: trial, overrides (its grid point), seed, run_dir,
                       final_training_error (resform.learning.retrain; null until done or
                       when not finite), status (pending | running | done | failed), and
                       error for a failed trial

Every trial's config is built and checked (and its scenario loaded) before any trial
starts. The run directories are the sweep's only state, so running the same command again
(after a SIGKILL of the driver, or a failed trial) resumes it: a trial whose run has
``final/policy.safetensors`` is kept; one with a checkpoint continues from its newest
readable checkpoint (``resume_run``); any other starts. A run directory that holds another
config (``threads`` aside) is a failed trial, left untouched.

The local runner (no ``--ray``) runs the trials one after the other in this process and
imports no Ray; ``--ray`` runs them as Ray Tune trials (``resform.learning.sweep_ray``).
"""

from __future__ import annotations

import itertools
import json
import math
import re
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from resform.learning.checkpoint import atomic_write_text, list_checkpoints
from resform.learning.config import CONFIGS, TrainConfig, config_from_dict, config_to_dict
from resform.learning.retrain import final_training_error
from resform.learning.runs import load_run_config

STATUSES = ("pending", "running", "done", "failed")
#: Fields a grid may not vary: the seeds have their own option, the trainer is ``--algo``.
_NOT_GRID = {"seed": "--seeds", "algo": "--algo"}


@dataclass(frozen=True)
class Trial:
    """One run of a sweep; ``config`` is the checked config as a plain dict."""

    name: str
    seed: int
    overrides: dict[str, Any]
    config: dict[str, Any]
    run_dir: str

    def build_config(self) -> TrainConfig:
        return config_from_dict(CONFIGS[self.config["algo"]], self.config)


def parse_value(v: str) -> Any:
    """A ``--set`` / ``--grid`` value: JSON when it parses (numbers, bools), else a string."""
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def parse_pairs(pairs: Iterable[str] | None, option: str = "--set") -> dict[str, Any]:
    """``KEY=VALUE`` pairs (``-`` in a key reads as ``_``)."""
    out: dict[str, Any] = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise ValueError(f"{option} expects key=value, got {pair!r}")
        k, v = pair.split("=", 1)
        out[k.strip().replace("-", "_")] = v
    return out


def parse_grid(pairs: Iterable[str] | None) -> dict[str, list[Any]]:
    """``--grid KEY=V1,V2`` options: key -> values (each parsed like ``--set``)."""
    grid: dict[str, list[Any]] = {}
    for pair in pairs or []:
        (k, vs), = parse_pairs([pair], "--grid").items()
        if k in grid:
            raise ValueError(f"--grid {k}: given twice")
        if k in _NOT_GRID:
            raise ValueError(f"--grid {k}: use {_NOT_GRID[k]} for that")
        values = [parse_value(v) for v in vs.split(",")]
        if "" in vs.split(","):
            raise ValueError(f"--grid {k}: empty value in {vs!r}")
        if len({json.dumps(v) for v in values}) != len(values):
            raise ValueError(f"--grid {k}: a value is given twice in {vs!r}")
        grid[k] = values
    return grid


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",")]
    except ValueError:
        raise ValueError(f"--seeds expects comma-separated integers, got {text!r}") from None
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds: a seed is given twice in {text!r}")
    return seeds


def _name_part(v: Any) -> str:
    text = v if isinstance(v, str) else json.dumps(v)
    return re.sub(r"[^A-Za-z0-9._+-]", "_", text)


def trial_name(seed: int, overrides: dict[str, Any]) -> str:
    """``seed0__lr=0.0003__std_final=0.05``: the seed, then the grid point in --grid order."""
    return "__".join([f"seed{seed}"] + [f"{k}={_name_part(v)}" for k, v in overrides.items()])


def plan_trials(out: str | Path, algo: str, base: dict[str, Any], seeds: Sequence[int],
                grid: dict[str, list[Any]]) -> list[Trial]:
    """Every grid point x seed as a :class:`Trial`, each config built and checked (an
    invalid one raises ``ConfigError`` naming the field, before anything is created)."""
    if algo not in CONFIGS:
        raise ValueError(f"--algo: must be one of {', '.join(CONFIGS)}, got {algo!r}")
    if not seeds:
        raise ValueError("--seeds: at least one seed")
    for k in grid:
        if k in base:
            raise ValueError(f"--grid {k}: also given by --set or an option; give it once")
    root = Path(out).resolve() / "trials"
    trials: list[Trial] = []
    for point in itertools.product(*grid.values()):
        overrides = dict(zip(grid, point, strict=True))
        for seed in seeds:
            try:
                cfg = config_from_dict(CONFIGS[algo], {**base, **overrides, "seed": seed})
            except ValueError as exc:
                where = ", ".join(f"{k}={v!r}" for k, v in overrides.items())
                raise type(exc)(f"{exc}" + (f" (grid point {where})" if where else "")) from None
            name = trial_name(seed, overrides)
            trials.append(Trial(name, seed, overrides, config_to_dict(cfg), str(root / name)))
    names = [t.name for t in trials]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ValueError(f"--grid: two grid points make the same trial name {dup!r}")
    return trials


def preflight(trials: Sequence[Trial]) -> None:
    """Build each distinct config's trainer once (its scenario loaded, its buffer checked),
    so that a bad value is exit 2 before any trial starts."""
    from resform.learning.ppo import build_trainer
    from resform.learning.sac import build_sac_trainer

    seen: set[str] = set()
    for t in trials:
        key = json.dumps({**t.config, "seed": 0}, sort_keys=True)
        if key in seen:
            continue
        seen.add(key)
        cfg = t.build_config()
        (build_trainer if cfg.algo == "ppo" else build_sac_trainer)(cfg)  # type: ignore[arg-type]


def _config_difference(run: Path, cfg: TrainConfig) -> str | None:
    saved = load_run_config(run).model_dump()
    want = cfg.model_dump()
    diff = [k for k in want if k != "threads" and saved.get(k) != want[k]]
    if not diff:
        return None
    return (f"{run} holds another run (config.json differs in " + ", ".join(
        f"{k}: {saved.get(k)!r} there, {want[k]!r} here" for k in diff[:3])
        + "); use another --out or remove that directory")


def is_done(run: Path) -> bool:
    return (run / "final" / "policy.safetensors").is_file()


def summary_row(trial: Trial, status: str, error: str | None = None) -> dict[str, Any]:
    """The trial's ``summary.json`` row; ``final_training_error`` from its log when done."""
    assert status in STATUSES
    fte = None
    log = Path(trial.run_dir) / "train_log.csv"
    if status == "done" and log.is_file():
        value = final_training_error(log)
        fte = value if math.isfinite(value) else None
    row = {"trial": trial.name, "overrides": trial.overrides, "seed": trial.seed,
           "run_dir": trial.run_dir, "final_training_error": fte, "status": status}
    if error is not None:
        row["error"] = error
    return row


def initial_row(trial: Trial) -> dict[str, Any]:
    """Done (a finished run with this config) or pending, from the run directory alone."""
    run = Path(trial.run_dir)
    try:
        if is_done(run) and _config_difference(run, trial.build_config()) is None:
            return summary_row(trial, "done")
    except (ValueError, FileNotFoundError):
        pass
    return summary_row(trial, "pending")


def run_trial(trial: Trial, progress: bool = False) -> dict[str, Any]:
    """Finish ``trial`` in its run directory (keep, resume or start it) and return its
    summary row; an error is a ``failed`` row, never an exception."""
    from resform.learning.train import resume_run, train

    run = Path(trial.run_dir)
    try:
        cfg = trial.build_config()
        if (run / "config.json").is_file():
            diff = _config_difference(run, cfg)
            if diff:
                return summary_row(trial, "failed", diff)
        if not is_done(run):
            if list_checkpoints(run / "checkpoints"):
                resume_run(run, progress=progress)
            else:
                train(cfg, run, progress=progress)
        return summary_row(trial, "done")
    except Exception as exc:  # one failed trial must not lose the others
        return summary_row(trial, "failed", f"{type(exc).__name__}: {exc}")


class Summary:
    """``DIR/summary.json``, rewritten atomically whenever a trial's row changes."""

    def __init__(self, out: str | Path, trials: Sequence[Trial]) -> None:
        self.path = Path(out) / "summary.json"
        self.order = [t.name for t in trials]
        self.rows = {t.name: initial_row(t) for t in trials}
        self.write()

    def update(self, row: dict[str, Any]) -> None:
        self.rows[row["trial"]] = row
        self.write()

    def write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path, json.dumps([self.rows[n] for n in self.order], indent=1,
                                                allow_nan=False))


def run_local(trials: Sequence[Trial], on_row: Callable[[dict[str, Any]], None],
              progress: bool = True) -> None:
    """The trials one after the other in this process (no Ray)."""
    for t in trials:
        on_row(summary_row(t, "running"))
        on_row(run_trial(t, progress=progress))


def run_sweep(out: str | Path, trials: Sequence[Trial], ray_address: str | None = None,
              progress: bool = True, only: Collection[str] | None = None
              ) -> list[dict[str, Any]]:
    """Run the unfinished ``trials`` (all checked by :func:`plan_trials`), or only those
    named in ``only`` (the summary still lists them all); returns the summary rows (also in
    ``out/summary.json``)."""
    summary = Summary(out, trials)
    todo = [t for t in trials if summary.rows[t.name]["status"] != "done"
            and (only is None or t.name in only)]
    if todo and ray_address is None:
        run_local(todo, summary.update, progress=progress)
    elif todo:
        from resform.learning.sweep_ray import run_tune

        run_tune(out, todo, summary.update, ray_address)
    return [summary.rows[n] for n in summary.order]


def sweep_exit_code(rows: Sequence[dict[str, Any]]) -> tuple[int, list[str]]:
    """0 when every trial is done with a finite ``final_training_error``; else 1 and why."""
    problems = []
    for r in rows:
        if r["status"] != "done":
            problems.append(f"trial {r['trial']}: {r['status']}"
                            + (f" ({r['error']})" if r.get("error") else ""))
        elif r["final_training_error"] is None:
            problems.append(f"trial {r['trial']}: no finished episode in the last 10% of its "
                            "training log (final_training_error is null)")
    return (1 if problems else 0), problems
