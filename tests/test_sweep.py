"""resform sweep (local and on Ray, resumed after a SIGKILL) and resform table --ray."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_checkpoint import TINY

from resform.cli import main

FIELDS = {"trial", "overrides", "seed", "run_dir", "final_training_error", "status"}
SMALL = ["--set", "n_envs=2", "--set", "horizon=8", "--set", "batch_size=16",
         "--set", "hidden=16", "--set", "sim=eager", "--quiet"]  # 48 agent-steps an update


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return str(p)


def _sweep_args(out: Path, scenario: str, *extra: str) -> list[str]:
    return ["sweep", "--out", str(out), "--set", f"scenario={scenario}", *SMALL, *extra]


def _summary(out: Path) -> list[dict]:
    return json.loads((out / "summary.json").read_text())


def _updates(run: Path) -> list[int]:
    with (run / "train_log.csv").open() as fh:
        return [int(r["update"]) for r in csv.DictReader(fh)]


def test_nothing_imports_ray_without_the_option():
    code = ("import sys; import resform.cli, resform.learning.sweep, resform.evaluation.table, "
            "resform.ray_support; resform.cli.build_parser(); "
            "assert 'ray' not in sys.modules, sorted(m for m in sys.modules if 'ray' in m)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_local_sweep_grid_summary_and_kept_trials(tiny, tmp_path, capsys):
    out = tmp_path / "sw"
    args = _sweep_args(out, tiny, "--seeds", "0,1", "--steps", "96",
                       "--grid", "lr=0.0003,0.001")
    assert main(args) == 0
    rows = _summary(out)
    assert [r["trial"] for r in rows] == ["seed0__lr=0.0003", "seed1__lr=0.0003",
                                          "seed0__lr=0.001", "seed1__lr=0.001"]
    for r in rows:
        assert set(r) >= FIELDS and r["status"] == "done"
        assert isinstance(r["final_training_error"], float)
        run = Path(r["run_dir"])
        assert run.parent == (out / "trials").resolve()
        cfg = json.loads((run / "config.json").read_text())
        assert cfg["seed"] == r["seed"] and cfg["lr"] == r["overrides"]["lr"]
        assert cfg["total_steps"] == 96 and cfg["n_envs"] == 2 and cfg["scenario"] == tiny
        assert (run / "final" / "policy.safetensors").is_file()
    mtimes = [os.stat(Path(r["run_dir"]) / "final" / "policy.safetensors").st_mtime_ns
              for r in rows]
    assert main(args) == 0  # the same command again: every trial kept, none retrained
    assert mtimes == [os.stat(Path(r["run_dir"]) / "final" / "policy.safetensors").st_mtime_ns
                      for r in _summary(out)]
    capsys.readouterr()

    # a typo in a grid key, or a bad value at one grid point: exit 2, nothing created
    bad = tmp_path / "bad"
    assert main(_sweep_args(bad, tiny, "--grid", "lrr=0.1,0.2")) == 2
    assert "config field 'lrr'" in capsys.readouterr().err
    assert main(_sweep_args(bad, tiny, "--grid", "lr=0.001,-1")) == 2
    assert "config field 'lr'" in capsys.readouterr().err
    assert main(_sweep_args(bad, tiny, "--grid", "seed=1,2")) == 2
    assert "--seeds" in capsys.readouterr().err
    assert not bad.exists()

    # a trial whose run directory holds another run fails; the other trial still runs
    other = tmp_path / "other"
    shutil.copytree(rows[0]["run_dir"], other / "trials" / "seed1")
    assert main(_sweep_args(other, tiny, "--seeds", "0,1", "--steps", "96")) == 1
    got = {r["trial"]: r for r in _summary(other)}
    assert got["seed0"]["status"] == "done"
    assert got["seed1"]["status"] == "failed" and "holds another run" in got["seed1"]["error"]
    assert got["seed1"]["final_training_error"] is None
    assert "trial seed1: failed" in capsys.readouterr().err


def test_ray_sweep_three_seeds(ray_local, tiny, tmp_path):
    out = tmp_path / "sw"
    assert main(_sweep_args(out, tiny, "--steps", "96", "--ray", "local")) == 0
    rows = _summary(out)
    assert [(r["trial"], r["seed"], r["status"]) for r in rows] == [
        ("seed0", 0, "done"), ("seed1", 1, "done"), ("seed2", 2, "done")]
    for r in rows:
        assert r["overrides"] == {} and isinstance(r["final_training_error"], float)
        assert _updates(Path(r["run_dir"])) == [1, 2]
    assert ray_local.is_initialized()  # the caller's connection is used and left open


def _session_pids(sid: int) -> list[int]:
    """The processes of session ``sid`` (the killed driver's Ray services)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[3]) == sid:
            pids.append(int(d.name))
    return pids


def test_ray_sweep_resumes_after_sigkill(ray_local, tiny, tmp_path):
    out = tmp_path / "sw"
    # 40 updates, a checkpoint every 4; 3 trials on 2 CPUs, so seed2 starts after one ends
    args = _sweep_args(out, tiny, "--steps", str(48 * 40), "--ray", "local")
    proc = subprocess.Popen([sys.executable, "-m", "resform.cli", *args],
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    trials = out / "trials"
    done: list[Path] = []
    started: list[Path] = []
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            runs = sorted(trials.glob("seed*")) if trials.is_dir() else []
            done = [r for r in runs if (r / "final" / "policy.safetensors").is_file()]
            started = [r for r in runs if r not in done and list(r.glob("checkpoints/step_*"))]
            if done and started:
                break
            time.sleep(0.05)
        assert done and started, (proc.poll(), proc.stderr.read() if proc.poll() else "")
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
        for _ in range(50):  # Ray's services of that driver that outlive it
            pids = _session_pids(proc.pid)
            if not pids:
                break
            for pid in pids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            time.sleep(0.1)
    kept = {r: os.stat(r / "final" / "policy.safetensors").st_mtime_ns for r in done}
    before = {r: {c.name for c in r.glob("checkpoints/step_*")} for r in started}

    assert main(args) == 0  # the same command again
    rows = _summary(out)
    assert [r["status"] for r in rows] == ["done"] * 3
    for r, mtime in kept.items():
        assert os.stat(r / "final" / "policy.safetensors").st_mtime_ns == mtime
    for r, cks in before.items():
        assert (r / "final" / "policy.safetensors").is_file()
        assert cks <= {c.name for c in r.glob("checkpoints/step_*")}  # resumed, not restarted
        assert _updates(r) == list(range(1, 41))  # no duplicated update rows


def test_table_on_ray_equals_local(ray_local, tmp_path):
    import torch

    from resform.ray_support import ray_map

    # Ray's workers start with OMP_NUM_THREADS=1; the tasks run with the driver's threads
    assert ray_map(torch.get_num_threads, [()]) == [torch.get_num_threads()]
    common = ["table", "--controllers", "displacement,gat", "--missions", "circle,square",
              "--episodes", "2", "--no-figures", "--quiet"]
    assert main([*common, "--out", str(tmp_path / "local")]) == 0
    assert main([*common, "--out", str(tmp_path / "ray"), "--ray", "local"]) == 0
    local = json.loads((tmp_path / "local" / "table.json").read_text())
    on_ray = json.loads((tmp_path / "ray" / "table.json").read_text())
    assert local == on_ray
    assert (tmp_path / "local" / "table.md").read_text() == (
        tmp_path / "ray" / "table.md").read_text()
