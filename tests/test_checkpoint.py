"""Checkpoints: round trip, exact resume (2N == N + resumed N), truncated/foreign files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from resform.learning.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    list_checkpoints,
    load_policy_file,
    save_checkpoint,
)
from resform.learning.config import PPOConfig, SACConfig
from resform.learning.policies import load_actor
from resform.learning.ppo import train_ppo
from resform.learning.sac import train_sac
from resform.learning.train import resume_run

TINY = """
name = "tiny"
episode_steps = 20
[formation]
offsets = [[-0.5, 1.0, 0.0], [0.0, 1.0, 0.0], [0.5, 1.0, 0.0]]
[leader]
trajectories = [{ type = "circle" }, { type = "line_x" }]
spawn = { kind = "ball", center = [0.0, 0.0, 1.0], radius = 0.5 }
[followers]
spawn = { kind = "ball", radius = 0.5 }
[[attackers]]
position = [0.0, 0.5, 1.0]
range = 1.0
targets = "all"
jitter = [0.5, 0.5, 0.5]
"""


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return str(p)


def _ppo_cfg(scenario: str, steps: int, **extra) -> PPOConfig:
    # update = 2 envs x 3 followers x 16 steps = 96 agent-steps
    return PPOConfig(scenario=scenario, encoder="gat", total_steps=steps, n_envs=2, horizon=16,
                     sim="eager",
                     batch_size=32, epochs=2, hidden=32, checkpoints=3, seed=3, **extra)


def _weights(run) -> dict[str, torch.Tensor]:
    return load_policy_file(run / "final" / "policy.safetensors")[0]


def test_round_trip(tmp_path):
    t = {"actor.w": torch.randn(3, 4), "actor.b": torch.arange(5)}
    save_checkpoint(tmp_path, "step_000000001", t, {"encoder": "gat"})
    got, meta = load_policy_file(tmp_path / "step_000000001" / "policy.safetensors")
    assert meta["encoder"] == "gat" and all(torch.equal(t[k], got[k]) for k in t)
    assert latest_checkpoint(tmp_path).name == "step_000000001"


def test_exact_resume_ppo(tiny, tmp_path):
    full = tmp_path / "full"
    part = tmp_path / "part"
    train_ppo(_ppo_cfg(tiny, 96 * 4), full, progress=False)
    train_ppo(_ppo_cfg(tiny, 96 * 4), part, stop_after=96 * 2, progress=False)
    assert not (part / "final").exists()
    resume_run(part, progress=False)
    a, b = _weights(full), _weights(part)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # the log of the resumed run has no duplicated rows
    rows = (part / "train_log.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 4
    assert json.loads((part / "config.json").read_text())["total_steps"] == 96 * 4


def test_exact_resume_with_the_link_estimator(tiny, tmp_path):
    """The shipped GAT's options (``estimate`` + auxiliary loss + the exploration cap):
    after a resume the privileged targets are measured from the saved state (no step output
    at hand) and the cap from the restored update count, and the run still equals the
    uninterrupted one."""
    extra = {"fuse": "estimate", "aux_coef": 1.0, "std_final": 0.05}
    full, part = tmp_path / "full", tmp_path / "part"
    train_ppo(_ppo_cfg(tiny, 96 * 3, **extra), full, progress=False)
    train_ppo(_ppo_cfg(tiny, 96 * 3, **extra), part, stop_after=96, progress=False)
    resume_run(part, progress=False)
    a, b = _weights(full), _weights(part)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_exact_resume_sac(tiny, tmp_path):
    cfg = {"scenario": tiny, "n_envs": 2, "sim": "eager", "batch_size": 16, "buffer_size": 64,
           "hidden": 16,
           "warmup_steps": 12, "steps_per_update": 4.0, "checkpoints": 2, "log_every": 2}
    train_sac(SACConfig(total_steps=6 * 10, **cfg), tmp_path / "full", progress=False)
    train_sac(SACConfig(total_steps=6 * 10, **cfg), tmp_path / "part", stop_after=30,
              progress=False)
    resume_run(tmp_path / "part", progress=False)
    a, b = _weights(tmp_path / "full"), _weights(tmp_path / "part")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_sac_normalises_like_ppo(tiny, tmp_path):
    """SAC's actor and all four critics share one set of running statistics, fitted to the
    observations seen (issue 13: the same mechanism as PPO), and the saved policy loads with
    its normaliser; ``normalize = False`` keeps the old, identity inputs."""
    from resform.learning.sac import build_sac_trainer

    cfg = SACConfig(scenario=tiny, n_envs=2, sim="eager", batch_size=16, buffer_size=64,
                    hidden=16, warmup_steps=12, steps_per_update=4.0, total_steps=60)
    tr = build_sac_trainer(cfg)
    for _ in range(5):
        tr.env_step()
        tr.learn()
    norms = [tr.actor.net.norm_self] + [getattr(tr, n).norm_self
                                        for n in ("q1", "q2", "q1_t", "q2_t")]
    assert float(norms[0].count) == 5 * 2 * 3  # 5 decisions of 2 envs x 3 followers
    assert all(torch.equal(n.mean, norms[0].mean) and torch.equal(n.var, norms[0].var)
               for n in norms)
    assert float(norms[0].var[0]) != 1.0  # fitted: no longer the identity
    train_sac(cfg, tmp_path / "r", progress=False)
    actor, meta = load_actor(tmp_path / "r")
    assert meta["normalize"] == "1" and actor.net.normalize and float(actor.net.norm_self.count)
    off = build_sac_trainer(cfg.replace(normalize=False))
    off.env_step()
    assert float(off.q1.norm_self.count) == 0 and not off.q1.normalize


def test_refuses_to_overwrite_a_run(tiny, tmp_path):
    train_ppo(_ppo_cfg(tiny, 96), tmp_path / "r", progress=False)
    with pytest.raises(FileExistsError):
        train_ppo(_ppo_cfg(tiny, 96), tmp_path / "r", progress=False)


def test_truncated_and_foreign_files_rejected(tiny, tmp_path):
    run = tmp_path / "r"
    train_ppo(_ppo_cfg(tiny, 96 * 3), run, progress=False)
    f = run / "final" / "policy.safetensors"
    data = f.read_bytes()
    bad = tmp_path / "trunc.safetensors"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_policy_file(bad)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x80\x04K\x01.")  # a pickle, not safetensors
    with pytest.raises(CheckpointError):
        load_policy_file(junk)
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"x": torch.zeros(2)}, str(foreign))
    with pytest.raises(CheckpointError, match="not a resform checkpoint"):
        load_policy_file(foreign)
    with pytest.raises(CheckpointError):
        load_actor(foreign)
    # a corrupt newest checkpoint: resume falls back to the previous one, nothing is lost
    ckpts = list_checkpoints(run / "checkpoints")
    newest = ckpts[-1] / "resume.safetensors"
    newest.write_bytes(newest.read_bytes()[:100])
    before = {p.name for p in ckpts}
    resume_run(run, progress=False)
    assert before <= {p.name for p in list_checkpoints(run / "checkpoints")}


def test_sigkill_leaves_no_corrupt_checkpoint(tiny, tmp_path):
    run = tmp_path / "killed"
    code = (
        "import sys\n"
        "from resform.learning.config import PPOConfig\n"
        "from resform.learning.ppo import train_ppo\n"
        f"cfg = PPOConfig(scenario={tiny!r}, total_steps=96 * 400, n_envs=2, horizon=16, "
        "sim='eager', "
        "batch_size=32, epochs=1, hidden=32, checkpoints=400)\n"
        f"train_ppo(cfg, {str(run)!r}, progress=False)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 60
    while time.time() < deadline and len(list_checkpoints(run / "checkpoints")) < 3:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    ckpts = list_checkpoints(run / "checkpoints")
    assert len(ckpts) >= 3
    for ck in ckpts:  # every complete-looking checkpoint loads
        load_policy_file(ck / "policy.safetensors")
    resume_run(run, stop_after=0, progress=False)


def test_train_log_has_no_non_finite_cell(tiny, tmp_path):
    """A metric that does not exist yet (no finished episode) or here (no auxiliary loss)
    is an empty cell, never ``nan``; a diverged metric stops the run, naming the field,
    before anything is written."""
    import csv
    import math

    from resform.learning.runs import NO_EPISODE_YET, NonFiniteMetricError, RunLog

    run = tmp_path / "run"
    train_ppo(_ppo_cfg(tiny, 192), run)  # 2 updates, no auxiliary loss
    rows = list(csv.DictReader((run / "train_log.csv").open()))
    assert rows and all(r["loss_aux"] == "" for r in rows)
    for r in rows:
        for k, v in r.items():
            assert v == "" or math.isfinite(float(v)), (k, v)
    (tmp_path / "other").mkdir()
    log = RunLog(tmp_path / "other", ["update", "steps", "loss_policy", "episode_return"], 0)
    log.write({"update": 1, "steps": 96, "loss_policy": 0.5, **NO_EPISODE_YET})
    with pytest.raises(NonFiniteMetricError, match="loss_policy = nan at update 2"):
        log.write({"update": 2, "steps": 192, "loss_policy": float("nan")})
    lines = (tmp_path / "other" / "train_log.csv").read_text().splitlines()
    assert lines == ["update,steps,loss_policy,episode_return", "1,96,0.5,"]


def test_an_inconsistent_or_stray_checkpoint_falls_back_and_nan_weights_are_refused(
        tiny, tmp_path, capsys):
    """Known answers for checkpoints that read but do not fit: a newest checkpoint whose
    resume file lacks the optimiser (a policy file copied over it) is skipped like a
    truncated one, and the resumed run equals an uninterrupted one; a stray copy
    ``step_N.bak`` is not a checkpoint; an actor with a NaN weight is refused by name
    (export and evaluation load it through ``load_actor``)."""
    from safetensors.torch import save_file

    full, part = tmp_path / "full", tmp_path / "part"
    train_ppo(_ppo_cfg(tiny, 96 * 4), full, progress=False)
    train_ppo(_ppo_cfg(tiny, 96 * 4), part, stop_after=96 * 3, progress=False)
    ckpts = list_checkpoints(part / "checkpoints")
    assert len(ckpts) >= 2
    import shutil

    shutil.copytree(ckpts[0], ckpts[0].with_name(ckpts[0].name + ".bak"))
    assert list_checkpoints(part / "checkpoints") == ckpts
    newest = ckpts[-1]
    shutil.copy(newest / "policy.safetensors", newest / "resume.safetensors")
    resume_run(part, progress=False)
    assert "unreadable or inconsistent, resumed from" in capsys.readouterr().out
    a, b = _weights(full), _weights(part)
    assert all(torch.equal(a[k], b[k]) for k in a)

    tensors, meta = load_policy_file(full / "final" / "policy.safetensors")
    key = next(k for k in tensors if k.startswith("actor.") and tensors[k].is_floating_point())
    tensors[key] = torch.full_like(tensors[key], float("nan"))
    bad = tmp_path / "nan" / "policy.safetensors"
    bad.parent.mkdir()
    save_file(tensors, str(bad), metadata=meta)
    with pytest.raises(CheckpointError, match=f"non-finite values in the actor's {key[6:]}"):
        load_actor(bad.parent)


def test_a_torn_log_tail_is_dropped_on_resume(tiny, tmp_path):
    """A kill mid-write (or a full disk) can leave a partial row or NUL bytes at the end of
    ``train_log.csv``: the resumed run drops them with the rows after its checkpoint, and
    its log is the uninterrupted run's, row for row but the wall-clock columns."""
    full, part = tmp_path / "full", tmp_path / "part"
    train_ppo(_ppo_cfg(tiny, 96 * 4), full, progress=False)
    train_ppo(_ppo_cfg(tiny, 96 * 4), part, stop_after=96 * 2, progress=False)
    with (part / "train_log.csv").open("a") as fh:
        fh.write("3,288,0.1\n")  # a row cut short, then NUL bytes in the next one
        fh.write("\x00" * 64)
    resume_run(part, progress=False)
    import csv

    def rows(run):  # noqa: ANN001, ANN202
        with (run / "train_log.csv").open(newline="") as fh:
            return [(r["update"], r["steps"], r["loss_policy"]) for r in csv.DictReader(fh)]
    assert rows(part) == rows(full)
    # a row cut after its first digit, whose update is below the checkpoint's: still torn
    again = tmp_path / "again"
    train_ppo(_ppo_cfg(tiny, 96 * 4), again, stop_after=96 * 2, progress=False)
    with (again / "train_log.csv").open("a") as fh:
        fh.write("1")
    resume_run(again, progress=False)
    assert rows(again) == rows(full)
