"""Finding policy files on disk, without torch.

Shipped policies live in the package (``resform/policies/<name>/``); a user's policy is a
policy directory, a training run (its ``final/`` policy, else its newest checkpoint) or a
file. The flight runtime resolves policies through this module so that it runs without
torch installed; loading the weights (``resform.learning.policies``) needs torch.
"""

from __future__ import annotations

import hashlib
import re
from importlib import resources
from pathlib import Path

#: The paper's three learned columns, then issue 14's general policy (trained on train-dr).
SHIPPED = ("gat", "ppo", "sac", "gat-dr", "gat-relay")
_STEP = re.compile(r"step_[0-9]+")  # a checkpoint directory's name


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, truncated, corrupt or not a resform checkpoint."""


def shipped_dir() -> Path:
    return Path(str(resources.files("resform"))) / "policies"


def shipped_policy_names() -> list[str]:
    root = shipped_dir()
    return [n for n in SHIPPED if (root / n / "policy.safetensors").is_file()]


def list_checkpoints(root: Path) -> list[Path]:
    """Complete checkpoint directories under ``root``, oldest first."""
    if not root.is_dir():
        return []
    dirs = [d for d in root.iterdir() if d.is_dir() and _STEP.fullmatch(d.name)
            and (d / "policy.safetensors").is_file()]  # not a copy such as step_N.bak
    return sorted(dirs, key=lambda d: int(d.name.split("_")[1]))


def latest_checkpoint(root: Path) -> Path:
    """The checkpoint ``latest`` names, or the newest complete one."""
    ptr = root / "latest"
    if ptr.is_file():
        cand = root / ptr.read_text().strip()
        if (cand / "policy.safetensors").is_file():
            return cand
    ckpts = list_checkpoints(root)
    if not ckpts:
        raise CheckpointError(f"{root}: no checkpoint found")
    return ckpts[-1]


def resolve_policy_file(name_or_dir: str | Path) -> Path:
    """A shipped name (gat | ppo | sac), a policy directory, a run directory or a file."""
    p = Path(name_or_dir)
    if str(name_or_dir) in SHIPPED and not p.exists():
        f = shipped_dir() / str(name_or_dir) / "policy.safetensors"
        if not f.is_file():
            raise CheckpointError(f"shipped policy '{name_or_dir}' is not installed ({f})")
        return f
    if p.is_file():
        return p
    for cand in (p / "policy.safetensors", p / "final" / "policy.safetensors"):
        if cand.is_file():
            return cand
    if (p / "checkpoints").is_dir():
        return latest_checkpoint(p / "checkpoints") / "policy.safetensors"
    raise CheckpointError(f"{p}: no policy found (expected policy.safetensors, final/ or "
                          "checkpoints/)")


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file (names an ONNX export after the weights it came from)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
