"""The command line: eval's results.json contract, clear errors, train + resume."""

from __future__ import annotations

import json

from test_checkpoint import TINY

from resform.cli import main


def test_eval_writes_results_json(tmp_path, capsys):
    scen = tmp_path / "s.toml"
    scen.write_text(TINY)
    rc = main(["eval", "--controller", "displacement", "--scenario", str(scen), "--episodes",
               "3", "--seed", "1", "--out", str(tmp_path / "o"), "--quiet"])
    assert rc == 0
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    for key in ("controller", "mission", "episodes", "formation_error", "collision_rate",
                "attacked_fraction", "per_episode", "per_follower"):
        assert key in res
    assert res["episodes"] == 3 and len(res["per_episode"]) == 3
    assert len(res["per_follower"]["formation_error"]) == 3
    assert "formation_error" in capsys.readouterr().out


def test_bad_inputs_exit_2_with_message(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.replace("range = 1.0", "range = -1.0"))
    assert main(["eval", "--controller", "distance", "--scenario", str(bad), "--out",
                 str(tmp_path / "o")]) == 2
    assert "attackers[0].range" in capsys.readouterr().err
    assert main(["eval", "--controller", "nope", "--mission", "circle", "--out",
                 str(tmp_path / "o")]) == 2
    assert "unknown controller" in capsys.readouterr().err
    assert main(["eval", "--controller", "gat", "--mission", "circle", "--policy",
                 str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no policy found" in capsys.readouterr().err


def test_train_and_resume_via_cli(tmp_path):
    scen = tmp_path / "s.toml"
    scen.write_text(TINY)
    run = tmp_path / "run"
    common = ["--set", "n_envs=2", "--set", "horizon=8", "--set", "batch_size=16",
              "--set", "sim=eager",
              "--set", "hidden=16", "--quiet"]
    assert main(["train", "--algo", "ppo", "--encoder", "mlp", "--steps", "192", "--seed", "2",
                 "--scenario", str(scen), "--out", str(run), "--stop-after", "96", *common]) == 0
    cfg = json.loads((run / "config.json").read_text())
    # mlp is the old name of the flatten encoder; the trainer is recorded for --resume
    assert cfg["encoder"] == "flatten" and cfg["seed"] == 2 and cfg["n_envs"] == 2
    assert cfg["algo"] == "ppo"
    assert not (run / "final").exists()
    assert main(["train", "--resume", str(run), "--quiet"]) == 0
    assert (run / "final" / "policy.safetensors").is_file()
    assert main(["eval", "--controller", "ppo", "--policy", str(run), "--scenario", str(scen),
                 "--episodes", "2", "--out", str(tmp_path / "e"), "--quiet"]) == 0
