"""Checkpoints: safetensors only (no pickle), atomic directory writes, clear errors.

A checkpoint is a directory ``checkpoints/step_<agent-steps>/`` holding

* ``policy.safetensors``: the actor's (and critic's) weights, with metadata
  (format version, algorithm, encoder, n_max) in the safetensors header;
* ``resume.safetensors``: everything else needed to continue exactly (optimiser moments,
  random generator states, the simulator's state mid-episode), with counters as JSON in
  its metadata.

Writes go to a temporary sibling directory, are fsync'ed, and are renamed into place
(atomic on POSIX); ``latest`` is replaced atomically too. A SIGKILL at any moment leaves
either the previous checkpoint or the new one, never a half-written one. Loading never
unpickles: a truncated or foreign file raises :class:`CheckpointError`.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save_file

from resform.learning.locate import (  # noqa: F401 - re-exported
    CheckpointError,
    latest_checkpoint,
    list_checkpoints,
)

FORMAT = "resform-checkpoint-1"


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _save(tensors: dict[str, torch.Tensor], path: Path, meta: dict[str, str]) -> None:
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(path),
              metadata=meta)
    with path.open("rb") as fh:
        os.fsync(fh.fileno())


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so readers see the old or the new file, never a mix."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_checkpoint(root: Path, name: str, policy: dict[str, torch.Tensor],
                    policy_meta: dict[str, str], resume: dict[str, torch.Tensor] | None = None,
                    resume_meta: dict | None = None) -> Path:
    """Atomically write ``root/name/`` and point ``root/latest`` at it."""
    root.mkdir(parents=True, exist_ok=True)
    final = root / name
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".{name}.tmp-"))
    try:
        _save(policy, tmp / "policy.safetensors", {"format": FORMAT, **policy_meta})
        if resume is not None:
            _save(resume, tmp / "resume.safetensors",
                  {"format": FORMAT, "state": json.dumps(resume_meta or {})})
        _fsync_dir(tmp)
        if final.exists():  # re-saving the same step (e.g. after a resume): replace it
            old = root / f".{name}.old-{os.getpid()}"
            final.rename(old)
            tmp.rename(final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(final)
        _fsync_dir(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    atomic_write_text(root / "latest", name + "\n")
    return final


def _load(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(
            f"{path}: not a readable safetensors file (truncated or corrupt?): {exc}") from exc
    if meta.get("format") != FORMAT:
        raise CheckpointError(
            f"{path}: not a resform checkpoint (format {meta.get('format')!r}, "
            f"expected {FORMAT!r})")
    return tensors, meta


def load_policy_file(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Weights and metadata of a ``policy.safetensors`` file."""
    return _load(Path(path))


def load_resume_file(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, meta = _load(Path(path))
    try:
        state = json.loads(meta.get("state", "{}"))
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: resume metadata is not valid JSON") from exc
    return tensors, state


def flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """An optimiser's state as named tensors plus JSON-able hyper-parameters."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"opt.{pid}.{k}"] = v
            else:
                scalars.setdefault(str(pid), {})[k] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def restore_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor],
                      info: dict) -> None:
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        if key.startswith("opt."):
            _, pid, k = key.split(".", 2)
            state.setdefault(int(pid), {})[k] = v
    for pid, d in info.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(d)
    opt.load_state_dict({"state": state, "param_groups": info["param_groups"]})
