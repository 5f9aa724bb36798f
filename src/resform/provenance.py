"""Where a result came from: the code commit of this checkout."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path


def git_commit() -> str:
    """The checkout's commit (with ``+dirty`` for local changes to tracked files), or
    ``unknown`` outside a git checkout (an installed wheel)."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, text=True,
                             capture_output=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=here, text=True, capture_output=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return sha + ("+dirty" if dirty.strip() else "")


def write_provenance(out: Path, started: float | None = None) -> None:
    """``out/provenance.json``: the commit that produced ``out`` and when it started
    (``started``: a ``time.time()``, default now); shipped ``meta.json`` files quote it."""
    from resform.learning.checkpoint import atomic_write_text

    stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started))
    atomic_write_text(Path(out) / "provenance.json",
                      json.dumps({"commit": git_commit(), "started": stamp}, indent=1))
