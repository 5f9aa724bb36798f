"""A training run directory, shared by the PPO and SAC trainers.

Layout (``docs/cli.md``)::

    RUN/config.json            the checked config, its ``algo`` included
    RUN/train_log.csv          one row per logged update
    RUN/tb/                    the same rows for TensorBoard (when it is installed)
    RUN/checkpoints/step_N/    policy.safetensors + resume.safetensors (exact resume)
    RUN/final/                 the last policy

A trainer (``ppo.Trainer``, ``sac.SACTrainer``) provides ``steps_done``,
``policy_tensors()``, ``policy_meta()``, ``resume_tensors()`` and ``load_state()``; this
module does the rest: the config file, the log, and writing and finding checkpoints.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import torch

from resform.learning.checkpoint import (
    CheckpointError,
    atomic_write_text,
    latest_checkpoint,
    list_checkpoints,
    load_policy_file,
    load_resume_file,
    save_checkpoint,
)
from resform.learning.config import ConfigError, TrainConfig, config_to_dict, saved_config_from_dict
from resform.provenance import write_provenance
from resform.simulation.core import SimParams, SimState, StepOutput, reset
from resform.simulation.observation import PolicyObservation


class RunTrainer(Protocol):
    steps_done: int

    def policy_tensors(self) -> dict[str, torch.Tensor]: ...

    def policy_meta(self) -> dict[str, str]: ...

    def resume_tensors(self) -> tuple[dict[str, torch.Tensor], dict]: ...

    def load_state(self, policy: dict[str, torch.Tensor], resume: dict[str, torch.Tensor],
                   info: dict) -> None: ...


def load_run_config(run: str | Path) -> TrainConfig:
    """The checked config of a run directory: the one place ``config.json`` is read."""
    path = Path(run) / "config.json"
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{run}: not a training run (no config.json)") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from None
    try:
        return saved_config_from_dict(raw)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def start_run(out: Path, cfg: TrainConfig) -> None:
    """Create a new run directory with its ``config.json``; refuse one that holds a run."""
    if list_checkpoints(out / "checkpoints"):
        raise FileExistsError(f"{out}: already holds a training run; use --resume to "
                              "continue it or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.json", json.dumps(config_to_dict(cfg), indent=1))
    write_provenance(out)  # the code that trains the run


def checkpoint_updates(n_updates: int, n_checkpoints: int) -> set[int]:
    """Update counts (1-based) after which a checkpoint is written: evenly spaced, last one
    at the end."""
    k = max(1, min(n_checkpoints, n_updates))
    return {max(1, round(i * n_updates / k)) for i in range(1, k + 1)}


def write_checkpoint(tr: RunTrainer, out: Path) -> None:
    res_t, res_info = tr.resume_tensors()
    save_checkpoint(out / "checkpoints", f"step_{tr.steps_done:09d}", tr.policy_tensors(),
                    tr.policy_meta(), res_t, res_info)


def write_final(tr: RunTrainer, out: Path) -> None:
    save_checkpoint(out, "final", tr.policy_tensors(), tr.policy_meta())


def resume_from_latest(tr: RunTrainer, out: Path,
                       rebuild: Callable[[], RunTrainer] | None = None) -> RunTrainer:
    """Load the newest readable checkpoint of the run ``out`` into ``tr`` and return the
    trainer; an unreadable newest one (a kill mid-write, a truncated file) or one that
    does not match the run (a missing entry, another network's weights copied in) falls
    back to the one before. A checkpoint that failed half-way through loading has touched
    ``tr``, so each further one loads into a fresh trainer from ``rebuild`` (the run's
    builder; without it, into ``tr`` again)."""
    root = out / "checkpoints"
    try:
        first = latest_checkpoint(root)
    except CheckpointError as exc:
        raise CheckpointError(f"cannot resume: {exc}") from exc
    candidates = [first] + [c for c in reversed(list_checkpoints(root)) if c != first]
    errors = []
    for ck in candidates:
        try:
            pol, _ = load_policy_file(ck / "policy.safetensors")
            res, info = load_resume_file(ck / "resume.safetensors")
        except CheckpointError as exc:  # unreadable: tr untouched
            errors.append(str(exc))
            continue
        try:
            tr.load_state(pol, res, info)
        except (KeyError, ValueError, RuntimeError) as exc:  # readable, not this run's state
            # (a missing entry, another network's shapes: load_state_dict's RuntimeError)
            errors.append(f"{ck}: does not match this run ({type(exc).__name__}: {exc})")
            if rebuild is not None:
                tr = rebuild()
            continue
        if ck != first:
            print(f"resume: {first.name} unreadable or inconsistent, resumed from {ck.name}")
        return tr
    raise CheckpointError("cannot resume, no readable checkpoint: " + "; ".join(errors))


def _update_of(row: dict[str, Any]) -> int | None:
    try:
        return int(row.get("update") or "")
    except ValueError:
        return None


class RunLog:
    """``train_log.csv`` (and TensorBoard scalars when ``torch.utils.tensorboard`` imports).

    Opening it for a resumed run drops the rows written after the checkpoint it resumes
    from (a killed run's tail), so the log has no duplicated update.
    """

    def __init__(self, out: Path, fields: list[str], resumed_update: int) -> None:
        self.path = out / "train_log.csv"
        self.fields = fields
        self._truncate(resumed_update)
        self._tb = _tensorboard(out)

    def _truncate(self, update: int) -> None:
        if not self.path.is_file():
            return
        text = self.path.read_text(errors="replace")
        torn = bool(text) and not text.endswith("\n")  # a kill mid-row: the last is partial
        rows = list(csv.DictReader(io.StringIO(text, newline="")))
        if torn and rows:
            rows.pop()
        # a row with missing cells or an update that is not a number is a torn tail too
        # (NUL bytes from a disk that filled up): dropped with the rows after the checkpoint
        keep = [r for r in rows if None not in r.values() and _update_of(r) is not None
                and _update_of(r) <= update]
        if len(keep) != len(rows) or torn or update == 0:
            buf = io.StringIO(newline="")  # columns of older versions drop
            w = csv.DictWriter(buf, fieldnames=self.fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(keep)
            atomic_write_text(self.path, buf.getvalue())  # the old log or the new, never half

    def check(self, row: dict[str, Any]) -> None:
        """:class:`NonFiniteMetricError` for a NaN or infinite metric in ``row``. The
        trainers check every update's row, logged or not, before its checkpoint, so that a
        diverged state never becomes the run's last checkpoint."""
        bad = [k for k, v in row.items() if isinstance(v, float) and not math.isfinite(v)]
        if bad:
            raise NonFiniteMetricError(
                f"{self.path}: {', '.join(f'{k} = {row[k]}' for k in bad)} at update "
                f"{row.get('update')} (steps {row.get('steps')}): the run diverged; nothing "
                "was logged for it, and its last checkpoint is kept")

    def write(self, row: dict[str, Any]) -> None:
        """Append one row. ``None`` is a metric that does not exist yet or here (no episode
        has finished; no auxiliary loss): an empty cell, no TensorBoard scalar. A NaN or an
        infinity is a diverged run: :class:`NonFiniteMetricError` naming the field, before
        anything is written (the last checkpoint stays the run's state)."""
        self.check(row)
        new = not self.path.is_file()
        with self.path.open("a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)
        if self._tb is not None:
            for k, v in row.items():
                if k not in ("update", "steps") and v is not None:
                    self._tb.add_scalar(k, v, row["steps"])

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def _tensorboard(out: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tb"))


def fmt_metric(value: float | None) -> str:
    """A log value for a progress bar: ``-`` for a metric that does not exist yet."""
    return "-" if value is None else f"{value:.3f}"


class NonFiniteMetricError(ValueError):
    """A training metric came out NaN or infinite (:meth:`RunLog.write`)."""


#: The episode columns of a log row before the first episode has finished (empty cells).
NO_EPISODE_YET: dict[str, float | None] = {"episode_return": None,
                                           "episode_formation_error": None,
                                           "episode_attacked_fraction": None}


def rollout_state_tensors(out: StepOutput, ep_return: torch.Tensor, ep_error: torch.Tensor,
                          ep_attacked: torch.Tensor) -> dict[str, torch.Tensor]:
    """The simulator state, current observation and episode accumulators of a trainer, as
    named tensors for ``resume.safetensors``."""
    t = {f"sim.{k}": v for k, v in out.state._asdict().items()}
    t.update({f"obs.{k}": v for k, v in out.obs._asdict().items()})
    t.update({"ep.return": ep_return, "ep.error": ep_error, "ep.attacked": ep_attacked})
    return t


def restore_rollout_state(resume: dict[str, torch.Tensor], params: SimParams | None = None
                          ) -> tuple[StepOutput, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inverse of :func:`rollout_state_tensors`. Measurements, reward and metrics of the last
    step are not needed to continue a rollout and are left empty.

    A file written before the threat, sensing and actuation state existed lacks those
    fields; with ``params`` they are taken from a fresh reset (for a scenario that uses
    none of those mechanisms they are empty tensors, so the resume is exact), without it
    that is a ``ValueError`` naming them."""
    missing = [k for k in SimState._fields if f"sim.{k}" not in resume]
    fields = {k: resume[f"sim.{k}"] for k in SimState._fields if k not in missing}
    if missing:
        if params is None or "pos" in missing:
            raise ValueError(f"resume file: missing simulator fields {missing}")
        fresh = reset(params, fields["pos"].shape[0], torch.Generator().manual_seed(0)).state
        fields.update({k: getattr(fresh, k) for k in missing})
    state = SimState(**fields)
    obs = PolicyObservation(**{k: resume[f"obs.{k}"] for k in PolicyObservation._fields})
    out = StepOutput(state, None, obs, None, None, {})  # type: ignore[arg-type]
    return out, resume["ep.return"], resume["ep.error"], resume["ep.attacked"]
