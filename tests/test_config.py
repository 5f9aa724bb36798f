"""Typed training configs: every bad value is caught when the config is built, with the field,
the value and what is allowed; saved configs name their trainer; legacy runs still load."""

from __future__ import annotations

import json

import pytest

from resform.cli import main
from resform.learning.config import (
    PRE_LEAN_COMMIT,
    ConfigError,
    PPOConfig,
    SACConfig,
    config_from_dict,
    config_to_dict,
    saved_config_from_dict,
)
from resform.learning.retrain import shipped_configs
from resform.learning.runs import load_run_config


@pytest.mark.parametrize("field, value, says", [
    ("encoder", "gatt", "'gat', 'gat-sigmoid', 'entity' or 'flatten'"),
    ("fuse", "concatt", "'concat' or 'estimate'"),
    ("lr_schedule", "cosine", "'linear' or 'constant'"),
    ("total_steps", True, "valid integer"),  # a bool is not an int
    ("normalize", 1, "valid boolean"),  # nor an int a bool
    ("n_envs", 2.0, "valid integer"),
    ("lr", float("nan"), "finite number"),
    ("gamma", 1.5, "less than or equal to 1"),
    ("n_envs", 0, "greater than or equal to 1"),
    ("nope", 1, "unknown field"),
])
def test_bad_field_names_the_field_value_and_allowed(field, value, says):
    with pytest.raises(ConfigError) as err:
        config_from_dict(PPOConfig, {field: value})
    msg = str(err.value)
    assert f"'{field}'" in msg and says in msg
    if field != "nope":
        assert repr(value) in msg


def test_cross_field_rules():
    with pytest.raises(ConfigError, match="aux_coef.*estimate"):
        config_from_dict(PPOConfig, {"aux_coef": 1.0})
    with pytest.raises(ConfigError, match="std_final"):
        config_from_dict(PPOConfig, {"std_final": 0.5})
    ok = config_from_dict(PPOConfig, {"fuse": "estimate", "aux_coef": 1.0, "std_final": 0.05})
    assert ok.aux_coef == 1.0 and isinstance(ok.lr, float)
    assert config_from_dict(PPOConfig, {"lr": 1}).lr == 1.0  # an int is a float


def test_removed_options_point_at_the_commit_that_has_them():
    for bad in ({"mode_grad": "project"}, {"fuse": "fill"}, {"encoder": "gat-linear"}):
        with pytest.raises(ConfigError, match=PRE_LEAN_COMMIT):
            config_from_dict(PPOConfig, bad)


def _upgrade_script():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "upgrade_run_config.py"
    spec = importlib.util.spec_from_file_location("upgrade_run_config", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_pre_lean_runs_are_upgraded_and_nothing_is_lost(tmp_path):
    """A run saved before the lean core: the removed options at their no-op values are
    dropped (the original kept); one that used a removed option is left untouched."""
    up = _upgrade_script()
    old = {"encoder": "mlp", "mode_grad": "sum", "adv_norm": "batch", "encoder_dim": 0,
           "jammed_policy_loss": True, "critic_encoder": ""}
    with pytest.raises(ConfigError, match="unknown field"):
        saved_config_from_dict(old)
    run = tmp_path / "old"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(old))
    assert up.main([str(run)]) == 0
    # fields added since (sim, stagger) take the values of the code that wrote the run
    assert load_run_config(run) == PPOConfig(encoder="flatten", sim="eager", stagger=False)
    assert json.loads((run / "config.json.pre-lean").read_text()) == old
    used = tmp_path / "used"
    used.mkdir()
    (used / "config.json").write_text(json.dumps({"attack_ramp": 0.5}))
    assert up.main([str(used)]) == 2
    assert json.loads((used / "config.json").read_text()) == {"attack_ramp": 0.5}
    with pytest.raises(ValueError, match="jammed_policy_loss"):  # 1 is not True
        up.upgrade({"jammed_policy_loss": 1})


def test_shipped_runs_configs_load_as_the_shipped_recipe():
    """The configs recorded in the shipped meta.json files (written before the lean core)
    are the recipes of ``shipped_configs`` today."""
    from resform.learning.locate import shipped_dir

    for name, want in shipped_configs().items():
        meta = json.loads((shipped_dir() / name / "meta.json").read_text())
        runs = meta.get("runs") or [  # a policy shipped by resform compare: its pick
            {"seed": meta["weights_from_seed"], "config": meta["run_config"]}]
        for run in runs:
            got = saved_config_from_dict(run["config"])
            # the rollout's layout (envs x horizon, simulator, staggering) may differ from
            # today's defaults when the weights predate them; everything else is the recipe
            layout = {k: getattr(want, k) for k in ("n_envs", "horizon", "sim", "stagger")
                      if k in type(want).model_fields}
            assert got.replace(**layout) == want.replace(seed=run["seed"]), name


def test_saved_config_names_its_trainer(tmp_path):
    assert saved_config_from_dict(config_to_dict(SACConfig())) == SACConfig()
    assert saved_config_from_dict({"tau": 0.01}) == SACConfig(tau=0.01, sim="eager",
                                                              normalize=False)
    assert saved_config_from_dict({}) == PPOConfig(sim="eager", stagger=False)
    with pytest.raises(ConfigError, match="algo"):
        saved_config_from_dict({"algo": "dqn"})
    (tmp_path / "config.json").write_text(json.dumps({"algo": "sac", "encoder": "gatt"}))
    with pytest.raises(ConfigError, match="config.json.*encoder.*gatt"):
        load_run_config(tmp_path)
    (tmp_path / "config.json").write_text("{truncated")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_run_config(tmp_path)


def test_cli_typo_is_exit_2_before_any_work(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--set", "encoder=gatt", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "'encoder'" in err and "'gatt'" in err and "'flatten'" in err
    assert main(["train", "--set", "normalize=1", "--out", str(out), "--quiet"]) == 2
    assert "'normalize'" in capsys.readouterr().err
    assert main(["train", "--set", "n-envs=0", "--out", str(out), "--quiet"]) == 2
    assert "'n_envs'" in capsys.readouterr().err
    assert main(["train", "--set", "seed=18446744073709551615", "--out", str(out)]) == 2
    assert "'seed'" in capsys.readouterr().err
    # the scenario and the buffer are checked before the run directory is made
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\nnonsense = 1\n")
    assert main(["train", "--scenario", str(bad), "--out", str(out), "--quiet"]) == 2
    assert "nonsense" in capsys.readouterr().err
    assert main(["train", "--scenario", "nosuch", "--out", str(out), "--quiet"]) == 2
    assert main(["train", "--set", "batch_size=999999", "--set", "sim=eager", "--out",
                 str(out), "--quiet"]) == 2
    assert "'batch_size'" in capsys.readouterr().err
    assert not out.exists()  # nothing was created


def test_cli_resume_reads_a_checked_config(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"algo": "ppo", "epochs": "3"}))
    assert main(["train", "--resume", str(run), "--quiet"]) == 2
    assert "'epochs'" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "--set", "lr=0.1", "--quiet"]) == 2
    assert "only --steps" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "--algo", "sac", "--quiet"]) == 2
    assert "--algo" in capsys.readouterr().err


def test_batch_larger_than_the_buffer_is_refused():
    from resform.learning.ppo import build_trainer

    with pytest.raises(ConfigError, match="batch_size"):
        build_trainer(PPOConfig(scenario="circle", n_envs=1, horizon=8, batch_size=1024))
