"""Start or resume a training run with the trainer its config names (``algo``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from resform.learning.config import PPOConfig, SACConfig, TrainConfig
from resform.learning.ppo import train_ppo
from resform.learning.runs import load_run_config
from resform.learning.sac import train_sac


def train(cfg: TrainConfig, out: str | Path, *, resume: bool = False,
          stop_after: int | None = None, progress: bool = True) -> Any:
    """Run ``cfg``'s trainer into ``out`` (see :func:`resform.learning.ppo.train_ppo`)."""
    if isinstance(cfg, PPOConfig):
        return train_ppo(cfg, out, resume=resume, stop_after=stop_after, progress=progress)
    if isinstance(cfg, SACConfig):
        return train_sac(cfg, out, resume=resume, stop_after=stop_after, progress=progress)
    raise TypeError(f"not a training config: {type(cfg).__name__}")


def resume_run(out: str | Path, *, total_steps: int | None = None,
               stop_after: int | None = None, progress: bool = True) -> Any:
    """Continue the run in ``out`` exactly, with its saved config (``total_steps`` may
    extend or shorten it)."""
    cfg = load_run_config(out)
    if total_steps is not None:
        cfg = cfg.replace(total_steps=total_steps)
    return train(cfg, out, resume=True, stop_after=stop_after, progress=progress)
