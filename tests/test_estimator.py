"""The supervised link estimator and ``est-displacement``: config checks, a fit that learns,
save / load, bad files, and the controller's law on known estimates."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import to_toml

from resform.control.classical import DisplacementController
from resform.evaluation.controllers import make_controller
from resform.learning.config import ConfigError
from resform.learning.estimator import (
    ESTIMATOR_FILE,
    EstimatorDisplacementController,
    estimator_config,
    load_estimator,
    train_estimator,
)
from resform.learning.locate import CheckpointError
from resform.simulation.core import Simulator
from resform.simulation.observation import policy_observation
from resform.simulation.scenario import load_scenario, scenario_to_dict


@pytest.fixture(scope="module")
def short_train(tmp_path_factory):
    """``train-tilt30`` with 120-step episodes (the data, not the laps, matter here)."""
    d = scenario_to_dict(load_scenario("train-tilt30"))
    d["episode_steps"] = 120
    path = tmp_path_factory.mktemp("scen") / "short.toml"
    path.write_text(to_toml(d))
    return str(path)


@pytest.fixture(scope="module")
def tiny(short_train, tmp_path_factory):
    out = tmp_path_factory.mktemp("est") / "run"
    cfg = estimator_config({"scenario": short_train, "n_envs": 8, "episodes": 1, "epochs": 6,
                            "batch_size": 256, "holdout": 0.25})
    return out, train_estimator(cfg, out, progress=False)


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="'n_envs'"):
        estimator_config({"n_envs": 1})
    with pytest.raises(ConfigError, match="'lr'"):
        estimator_config({"lr": float("nan")})
    with pytest.raises(ConfigError, match="'bogus'"):
        estimator_config({"bogus": 1})


def test_the_fit_learns_and_is_saved(tiny):
    out, meta = tiny
    assert meta["train_loss"][-1] < 0.6 * meta["train_loss"][0], meta["train_loss"]
    assert meta["holdout_loss"] is not None and meta["samples"] > 1000
    net, loaded = load_estimator(out)
    assert loaded["train_loss"] == meta["train_loss"] and not net.training
    prov = json.loads((out / "provenance.json").read_text())  # the code that fitted it
    assert prov["commit"] and prov["started"].endswith("Z")
    with pytest.raises(FileExistsError):  # nothing already saved is overwritten
        train_estimator(estimator_config(meta["config"]), out, progress=False)


def test_bad_files_are_a_clear_error(tiny, tmp_path):
    with pytest.raises(CheckpointError, match="no estimator.safetensors"):
        load_estimator(tmp_path)
    data = (tiny[0] / ESTIMATOR_FILE).read_bytes()
    (tmp_path / ESTIMATOR_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError):
        load_estimator(tmp_path)


def _jammed_step(scen, seed=0):
    sim = Simulator(scen, seed=seed)
    out = sim.reset(4)
    for _ in range(30):
        out = sim.step(out.state, torch.zeros(4, scen.n_followers, 4))
    return out


def test_linked_is_the_displacement_law_and_jammed_acts_on_the_estimate(tiny):
    scen = load_scenario("circle")
    ctrl = EstimatorDisplacementController(scen, tiny[0])
    out = _jammed_step(scen)
    meas, obs = out.meas, out.obs
    assert (~meas.link_up).any() and meas.link_up.any()
    a = ctrl.acceleration(meas)
    disp = DisplacementController(scen).acceleration(meas)
    up = meas.link_up
    torch.testing.assert_close(a[up], disp[up])
    # a known estimate: readout weights zero, bias the normalised value of chosen fields
    net = ctrl.net
    want = torch.tensor([0.1, -0.2, 0.05, 1.0, 0.5, 0.0])
    with torch.no_grad():
        net.link_readout.weight.zero_()
        net.link_readout.bias.copy_((want - ctrl._mean) / ctrl._std)
    est = ctrl.estimate(obs)
    jam = ~up & meas.nbr_mask.any(-1)
    torch.testing.assert_close(est[jam], want.expand_as(est[jam]))
    a = ctrl.acceleration(meas)
    law = -ctrl.kv * (meas.ego_vel - want[3:]) - ctrl.kp * want[:3]
    torch.testing.assert_close(a[jam], law[jam])
    alone = ~up & ~meas.nbr_mask.any(-1)
    assert torch.equal(a[alone], torch.zeros_like(a[alone]))


def test_make_controller_runs_it_on_any_swarm(tiny):
    from resform.simulation.scenario import validate_scenario_dict

    d = scenario_to_dict(load_scenario("circle"))
    d["formation"] = {"shape": {"kind": "ring", "n": 10, "spacing": 0.5}}
    d["episode_steps"] = 20
    scen = validate_scenario_dict(d)
    ctrl = make_controller("est-displacement", scen, tiny[0])
    sim = Simulator(scen, seed=1)
    out = sim.reset(2)
    for _ in range(20):
        act = ctrl(out.meas, out.obs)
        assert act.shape == (2, 10, 4) and torch.isfinite(act).all()
        out = sim.step(out.state, act)
    # the observation argument is optional (built from the measurements)
    torch.testing.assert_close(ctrl(out.meas), ctrl(out.meas, policy_observation(out.meas)))


def test_cli_train_estimator(short_train, tmp_path, capsys):
    from resform.cli import main

    out = tmp_path / "est"
    args = ["train-estimator", "--out", str(out), "--scenario", short_train, "--quiet",
            "--set", "n_envs=4", "--set", "episodes=1", "--set", "epochs=1"]
    assert main(args) == 0
    assert (out / ESTIMATOR_FILE).is_file() and "held-out" in capsys.readouterr().out
    assert main(args) == 2  # the run exists: refused, nothing overwritten
    assert main(["train-estimator", "--out", str(tmp_path / "x"), "--set", "epochs=0"]) == 2
    assert "'epochs'" in capsys.readouterr().err
