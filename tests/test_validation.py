"""One validator for every TOML file (``resform.simulation.schema``): scenario files and
flight configs reject the same bad values with the field's path, a valid file cannot make a
metric NaN or infinite, and ``eval`` / ``table`` / ``reproduce`` refuse to write one."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import torch

from resform.cli import main
from resform.control.classical import DisplacementController, DistanceController
from resform.deployment.flight_config import (
    FlightConfigError,
    flight_config_dict,
    load_flight_config,
    validate_flight_dict,
)
from resform.evaluation.rollout import MetricError, run_episodes
from resform.simulation.scenario import ScenarioError, load_scenario, validate_scenario_dict
from resform.simulation.schema import MAGNITUDE, TINY
from resform.simulation.trajectories import reference_table

GOOD = {"name": "x", "formation": {"offsets": [[0.0, 1.0, 0.0], [0.5, 1.0, 0.0]]},
        "leader": {"trajectory": {"type": "circle"}}}
NAN, INF = math.nan, math.inf


def _scenario_error(mutate) -> str:
    raw = copy.deepcopy(GOOD)
    mutate(raw)
    with pytest.raises(ScenarioError) as err:
        validate_scenario_dict(raw)
    return str(err.value)


def _flight_error(mutate) -> str:
    raw = flight_config_dict("paper_flight")
    mutate(raw)
    with pytest.raises(FlightConfigError) as err:
        validate_flight_dict(raw)
    return str(err.value)


def _write(tmp_path, text: str, name: str = "bad.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


SQUARE_0 = """name = "sq"
[formation]
offsets = [[0.0, 1.0, 0.0]]
[leader]
trajectories = [{ type = "circle" }, { type = "square", side_time = 0 }]
"""


# ------------------------------------------------------------------------------ side_time = 0


def test_side_time_zero_rejected_by_both_loaders(tmp_path) -> None:
    """``side_time = 0`` divided by zero (the square's ``t / side_time``): the scenario file
    ran and wrote ``formation_error: NaN`` with exit 0. Both loaders now name the field."""
    with pytest.raises(ScenarioError) as err:
        load_scenario(_write(tmp_path, SQUARE_0, "circle.toml"))
    assert str(err.value) == ("circle.toml: scenario field 'leader.trajectories[1].side_time': "
                              "must be > 0 (at least 1e-06), got 0")
    msg = _flight_error(lambda r: r["leader"].update(trajectory={"type": "square",
                                                                 "side_time": 0.0}))
    assert "flight config field 'leader.trajectory.side_time': must be > 0" in msg


def test_side_time_zero_is_exit_2_and_writes_nothing(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    rc = main(["eval", "--controller", "displacement", "--scenario",
               str(_write(tmp_path, SQUARE_0)), "--episodes", "1", "--out", str(out), "--quiet"])
    assert rc == 2 and not out.exists()
    assert "bad.toml: scenario field 'leader.trajectories[1].side_time'" in capsys.readouterr().err


def test_bad_flight_config_is_exit_2(tmp_path, capsys) -> None:
    from importlib import resources

    shipped = resources.files("resform.deployment").joinpath("scenarios/paper_flight_fake.toml")
    bad = _write(tmp_path, shipped.read_text().replace("duration = 16.0", "duration = 0.0"),
                 "flight.toml")
    assert main(["fly", "--config", str(bad), "--dry-run", "--no-keys"]) == 2
    assert "flight.toml: flight config field 'mission.duration': must be > 0" in \
        capsys.readouterr().err


def test_unreadable_inputs_and_outputs_are_exit_2_naming_them(tmp_path, capsys) -> None:
    """A scenario or flight config that is not UTF-8 text, an ``--out`` below a file, and
    ``calibrate-rc --rc`` that is not a list of integers: each exit 2 with a one-line
    message naming it (they were tracebacks or messages naming nothing), and ``eval``
    fails on its ``--out`` before it flies any episode."""
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b'name = "\xff\xfe"\n')
    args = ["--episodes", "1", "--quiet"]
    assert main(["eval", "--controller", "displacement", "--scenario", str(binary),
                 "--out", str(tmp_path / "o"), *args]) == 2
    assert f"scenario '{binary}': not a UTF-8 text file" in capsys.readouterr().err
    assert main(["fly", "--config", str(binary), "--dry-run", "--no-keys"]) == 2
    assert f"flight config '{binary}': not a UTF-8 text file" in capsys.readouterr().err
    afile = tmp_path / "a-file"
    afile.write_text("x")
    assert main(["eval", "--controller", "displacement", "--mission", "circle",
                 "--out", str(afile / "sub"), *args]) == 2
    err = capsys.readouterr()
    assert "Not a directory" in err.err and "formation_error" not in err.out
    assert main(["calibrate-rc", "--config", "paper_flight_fake", "--drone", "f2",
                 "--rc", "abc"]) == 2
    assert "--rc: comma-separated integers in 1..100, got 'abc'" in capsys.readouterr().err


def test_table_and_robustness_check_every_name_before_any_run(tmp_path, capsys) -> None:
    """An unknown controller or mission, or a policy directory that holds no policy, is
    exit 2 naming it before the first run (they used to fail when their turn came, after
    the runs before them), and nothing is written."""
    out = tmp_path / "t"
    quick = ["--episodes", "1", "--quiet", "--no-figures"]
    assert main(["table", "--out", str(out), "--controllers", "displacement",
                 "--missions", "circle,nope", *quick]) == 2
    assert "scenario 'nope'" in capsys.readouterr().err
    assert main(["table", "--out", str(out), "--controllers", "displacement,nope",
                 "--missions", "circle", *quick]) == 2
    assert "unknown controller 'nope'" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["robustness", "--out", str(out), "--quick", "--axes", "loss",
                 "--controllers", "displacement", "--policy", f"mine={empty}", "--workers",
                 "1", *quick]) == 2
    assert str(empty) in capsys.readouterr().err
    assert not out.exists()


# ------------------------------------------------------------------ the stale trajectory field


@pytest.mark.parametrize("ttype", ["circle", "square", "line_x", "hover"])
def test_no_trajectory_takes_a_speed(ttype: str) -> None:
    """The scenario copy checked a ``speed`` parameter that no trajectory has (and not
    ``side_time``, which the square has); each type's fields are now one table model, and a
    field the type does not have is an unknown field in both loaders."""
    bad = {"type": ttype, "speed": 1.0}
    assert "scenario field 'leader.trajectory.speed': unknown field" in _scenario_error(
        lambda r: r["leader"].update(trajectory=bad))
    assert "flight config field 'leader.trajectory.speed': unknown field" in _flight_error(
        lambda r: r["leader"].update(trajectory=bad))


def test_a_parameter_of_another_type_is_unknown() -> None:
    assert "'leader.trajectory.omega': unknown field (allowed: side, side_time, tilt, " \
        "tilt_axis, type)" in _scenario_error(
            lambda r: r["leader"].update(trajectory={"type": "square", "omega": 1.0}))
    assert "'leader.trajectory.radius'" in _flight_error(
        lambda r: r["leader"]["trajectory"].update(radius=1.0))  # a line_y


def test_tilt_is_the_same_rule_in_both_loaders() -> None:
    """A flight config's trajectory takes ``tilt`` like a scenario's (the runtime evaluates the
    same closed form), with the same bounds."""
    raw = flight_config_dict("paper_flight")
    raw["leader"]["trajectory"].update(tilt=30.0)
    assert validate_flight_dict(raw).trajectory.params["tilt"] == 30.0
    assert "'leader.trajectory.tilt': must be <= 360" in _flight_error(
        lambda r: r["leader"]["trajectory"].update(tilt=400.0))


# ------------------------------------------------------------------- slots and the collisions


def test_two_followers_sharing_a_slot_rejected() -> None:
    """Two followers holding one slot collide at every step: rejected, naming both slots."""
    msg = _scenario_error(lambda r: r["formation"].update(offsets=[[0.0, 1.0, 0.0]] * 2))
    assert msg == ("scenario field 'formation.offsets[1]': 0 m from formation.offsets[0], "
                   "closer than the collision distance 0.15 m")


def test_slot_on_the_leader_rejected_and_the_scenario_distance_used() -> None:
    assert "'formation.offsets[0]': 0.1 m from the leader's slot (the origin)" in \
        _scenario_error(lambda r: r["formation"].update(offsets=[[0.0, 0.1, 0.0]]))
    # the scenario's own collision_distance is the bound
    msg = _scenario_error(lambda r: r.update(collision_distance=0.6))
    assert "'formation.offsets[1]': 0.5 m from formation.offsets[0], closer than the " \
        "collision distance 0.6 m" in msg
    ok = copy.deepcopy(GOOD)
    ok["collision_distance"] = 0.5  # exactly apart: not closer, allowed
    validate_scenario_dict(ok)


def test_flight_slots_closer_than_the_collision_distance_rejected() -> None:
    msg = _flight_error(lambda r: r["formation"].update(
        offsets=[[-0.8, 0.8, 0.0], [0.0, 0.8, 0.0], [0.05, 0.8, 0.0], [0.0, 1.6, 0.0]]))
    assert "flight config field 'formation.offsets[2]': 0.05 m from formation.offsets[1], " \
        "closer than the collision distance 0.15 m" in msg


# ------------------------------------------------------- every value that makes a metric NaN


SCENARIO_BAD = [
    (lambda r: r.update(dt=0), "dt", "must be > 0"),
    (lambda r: r.update(dt=-0.02), "dt", "must be > 0"),
    (lambda r: r.update(dt=NAN), "dt", "finite"),
    (lambda r: r.update(dt=1e-300), "dt", "must be > 0"),
    (lambda r: r.update(episode_steps=0), "episode_steps", ">= 1"),
    (lambda r: r.update(comm_range=INF), "comm_range", "finite"),
    (lambda r: r.update(comm_range=0.0), "comm_range", "must be > 0"),
    (lambda r: r.update(collision_distance=0.0), "collision_distance", "must be > 0"),
    (lambda r: r.update(collision_distance=NAN), "collision_distance", "finite"),
    (lambda r: r["formation"].update(offsets=[]), "formation.offsets", "non-empty"),
    (lambda r: r["formation"].update(offsets=[[0.0, INF, 0.0]]), "formation.offsets[0][1]",
     "finite"),
    (lambda r: r["formation"].update(offsets=[[0.0, 1e300, 0.0]]), "formation.offsets[0][1]",
     "<= 1e+06"),
    (lambda r: r["leader"].update(trajectory={"type": "line_x", "period": 0.0}),
     "leader.trajectory.period", "must be > 0"),
    (lambda r: r["leader"].update(trajectory={"type": "line_z", "period": 1e-300}),
     "leader.trajectory.period", "must be > 0"),  # 2 pi / period overflows float32
    (lambda r: r["leader"].update(trajectory={"type": "circle", "omega": 1e300}),
     "leader.trajectory.omega", "<= 1e+06"),  # r omega^2 overflows float32
    (lambda r: r["leader"].update(trajectory={"type": "circle", "radius": NAN}),
     "leader.trajectory.radius", "finite"),
    (lambda r: r["leader"].update(trajectory={"type": "figure_eight", "scale": 0}),
     "leader.trajectory.scale", "must be > 0"),
    (lambda r: r["leader"].update(trajectory={"type": "circle", "tilt": INF}),
     "leader.trajectory.tilt", "finite"),
    (lambda r: r["leader"].update(trajectories=[]) or r["leader"].pop("trajectory"),
     "leader.trajectories", "non-empty"),
    (lambda r: r["leader"].update(kp=0.0), "leader.kp", "must be > 0"),
    (lambda r: r["leader"].update(kv=NAN), "leader.kv", "finite"),
    (lambda r: r["leader"].update(spawn={"kind": "ball", "radius": INF}), "leader.spawn.radius",
     "finite"),
    (lambda r: r["leader"].update(spawn={"kind": "ball", "radius": -1.0}), "leader.spawn.radius",
     ">= 0"),
    (lambda r: r.update(followers={"spawn": {"kind": "box", "low": [0, 0, 0],
                                             "high": [1, NAN, 1]}}),
     "followers.spawn.high[1]", "finite"),
    (lambda r: r.update(attackers=[{"position": [0, 0, NAN], "range": 1.0}]),
     "attackers[0].position[2]", "finite"),
    (lambda r: r.update(attackers=[{"position": [0, 0, 0], "range": 0.0}]), "attackers[0].range",
     "must be > 0"),
    (lambda r: r.update(attackers=[{"position": [0, 0, 0], "range": 1.0, "jitter": [INF, 0, 0]}]),
     "attackers[0].jitter[0]", "finite"),
    (lambda r: r.update(attackers=[{"position": [0, 0, 0], "range": 1.0,
                                    "target_probability": NAN}]),
     "attackers[0].target_probability", "finite"),
    (lambda r: r.update(reward={"lambda1": INF}), "reward.lambda1", "finite"),
    (lambda r: r.update(reward={"lambda2": -1.0}), "reward.lambda2", ">= 0"),
    (lambda r: r.update(dynamics={"tau": 0.0}), "dynamics.tau", "must be > 0"),
    (lambda r: r.update(dynamics={"accel_max": 0.0}), "dynamics.accel_max", "must be > 0"),
    (lambda r: r.update(dynamics={"v_max": NAN}), "dynamics.v_max", "finite"),
    (lambda r: r.update(dynamics={"mass": INF}), "dynamics.mass", "finite"),
    (lambda r: r.update(dynamics={"tau": 0.001}), "dynamics.tau", ">= dt"),
    (lambda r: r.update(dt=True), "dt", "expected a number"),
    (lambda r: r.update(dt="0.02"), "dt", "expected a number"),
]


@pytest.mark.parametrize(("mutate", "field", "reason"), SCENARIO_BAD)
def test_scenario_values_that_break_a_metric_rejected(mutate, field: str, reason: str) -> None:
    msg = _scenario_error(mutate)
    assert f"scenario field '{field}': " in msg and reason in msg, msg


FLIGHT_BAD = [
    (lambda r: r["mission"].update(duration=0.0), "mission.duration", "must be > 0"),
    (lambda r: r["mission"].update(duration=NAN), "mission.duration", "finite"),
    (lambda r: r["formation"].update(comm_range=INF), "formation.comm_range", "finite"),
    (lambda r: r["formation"]["offsets"][0].__setitem__(0, NAN), "formation.offsets[0][0]",
     "finite"),
    (lambda r: r["leader"]["trajectory"].update(length=INF), "leader.trajectory.length", "finite"),
    (lambda r: r["leader"]["trajectory"].update(period=0.0), "leader.trajectory.period",
     "must be > 0"),
    (lambda r: r["attackers"][0].update(range=NAN), "attackers[0].range", "finite"),
    (lambda r: r["attackers"][0].update(position=[0, INF, 0]), "attackers[0].position[1]",
     "finite"),
    (lambda r: r["limits"].update(v_max=[1.0, NAN, 0.5]), "limits.v_max[1]", "finite"),
    (lambda r: r["rates"].update(control_hz=INF), "rates.control_hz", "finite"),
    (lambda r: r["control"].update(velocity_filter_tau=NAN), "control.velocity_filter_tau",
     "finite"),
    (lambda r: r["mocap"].update(rate_hz=0.0), "mocap.rate_hz", "must be > 0"),
]


@pytest.mark.parametrize(("mutate", "field", "reason"), FLIGHT_BAD)
def test_flight_values_that_break_a_metric_rejected(mutate, field: str, reason: str) -> None:
    msg = _flight_error(mutate)
    assert f"flight config field '{field}': " in msg and reason in msg, msg


M, T = MAGNITUDE, TINY
EXTREME_TRAJECTORIES = [
    {"type": "circle", "radius": M, "omega": M}, {"type": "line_z", "length": M, "period": T},
    {"type": "square", "side": M, "side_time": T}, {"type": "figure_eight", "scale": M, "omega": M},
    {"type": "lemniscate", "scale": M, "omega": M, "tilt": 360.0, "tilt_axis": -360.0},
    {"type": "circle", "radius": T, "omega": T}, {"type": "hover"},
]


@pytest.mark.parametrize(("dt", "big"), [(T, T), (T, M), (0.5, T), (0.5, M)])
def test_the_corners_of_the_valid_range_give_finite_metrics(dt: float, big: float) -> None:
    """Every bound at its extreme at once still simulates to finite metrics (in float32):
    the bounds, not luck, keep a valid file away from NaN and infinity."""
    raw = {"dt": dt, "episode_steps": 20, "comm_range": big, "collision_distance": T,
           "formation": {"offsets": [[-M, M, M], [M, -M, -M], [T, 0.0, 0.0]]},
           "leader": {"trajectories": EXTREME_TRAJECTORIES, "kp": big, "kv": big,
                      "spawn": {"kind": "ball", "center": [M, M, M], "radius": M}},
           "followers": {"spawn": {"kind": "box", "low": [-M, -M, -M], "high": [M, M, M]}},
           "attackers": [{"position": [M, M, -M], "range": big, "jitter": [M, M, M],
                          "target_probability": T}],
           "reward": {"lambda1": M, "lambda2": M},
           "dynamics": {"tau": 0.5, "accel_max": big, "v_max": big, "yaw_rate_max": big,
                        "mass": big}}
    scen = validate_scenario_dict(raw)
    assert torch.isfinite(reference_table(scen.trajectories, scen.dt, 20)).all()
    for ctrl in (DisplacementController(scen), DistanceController(scen)):
        run_episodes(scen, ctrl, ctrl.name, episodes=len(EXTREME_TRAJECTORIES), seed=0).summary()


# ---------------------------------------------------------------------- shipped files unchanged


def test_shipped_files_load_to_the_same_values() -> None:
    circle = load_scenario("circle")
    assert circle.trajectories[0].params == {"radius": 2.0, "omega": 1.0}
    assert list(circle.trajectories[0].params) == ["radius", "omega"]  # order kept, no tilt
    assert circle.leader_spawn.center == (0.0, 4.0, 0.0) and circle.leader_spawn.radius == 0.5
    assert circle.follower_spawn.radius == 0.15 and circle.n_max == 6 and circle.seed == 0
    assert load_scenario("square").trajectories[0].params == {"side": 3.0, "side_time": 3.0}
    train = load_scenario("train")
    assert train.leader_spawn.low == (-1.2, -0.2, 2.5) and train.leader_spawn.kind == "box"
    assert train.attackers[0].jitter != (0.0, 0.0, 0.0)
    pool = load_scenario("train-tilt30")
    tilted = pool.trajectories[5].params
    assert list(tilted)[-2:] == ["tilt", "tilt_axis"] and isinstance(tilted["tilt"], float)
    assert circle.dynamics.tau == 0.1 and circle.reward_lambda2 == 0.5
    cfg = load_flight_config("paper_flight")
    assert cfg.limits.v_max == (1.0, 1.0, 0.6) and isinstance(cfg.limits.battery_min, int)
    assert cfg.trajectory.params == {"length": 2.0, "period": 8.0} and cfg.duration == 16.0
    assert cfg.tello.yaw_gain == 57.3 and cfg.mocap.axes == "yup"
    fake = load_flight_config("paper_flight_fake")
    assert all(d.link == "fake_tello" and len(d.start) == 4 for d in fake.drones)
    assert [d.order for d in fake.drones] == list(range(fake.n_drones))


# ------------------------------------------------------------------------- the last guard


def _nan_controller(scenario, *_):
    def act(meas, obs):
        return torch.full((*meas.ego_vel.shape[:-1], 4), math.nan)

    return act


@pytest.fixture
def nan_everywhere(monkeypatch):
    """Every controller commands NaN; scenarios are cut to 20 steps (fast)."""
    import resform.evaluation.controllers as controllers
    import resform.evaluation.reproduce as reproduce
    import resform.evaluation.table as table
    import resform.simulation.scenario as scenario

    short = lambda name: load_scenario(name).with_(episode_steps=20)  # noqa: E731
    for mod in (controllers, table):
        monkeypatch.setattr(mod, "make_controller", _nan_controller)
    for mod in (scenario, table):
        monkeypatch.setattr(mod, "load_scenario", short)
    monkeypatch.setattr(reproduce, "available_controllers", lambda: ["displacement"])


def test_eval_refuses_a_nan_metric(tmp_path, capsys, nan_everywhere) -> None:
    out = tmp_path / "o"
    rc = main(["eval", "--controller", "displacement", "--mission", "circle", "--episodes", "2",
               "--out", str(out), "--quiet"])
    assert rc == 2 and not (out / "results.json").exists()
    err = capsys.readouterr().err
    assert "controller 'displacement' on scenario 'circle': metric formation_error is nan" in err


@pytest.mark.parametrize("command", ["table", "reproduce"])
def test_table_and_reproduce_refuse_a_nan_metric(tmp_path, capsys, nan_everywhere,
                                                 command: str) -> None:
    out = tmp_path / "o"
    out.mkdir()
    (out / "table.md").write_text("an earlier table\n")
    args = [command, "--out", str(out), "--episodes", "1", "--quiet"]
    if command == "table":
        args += ["--controllers", "displacement", "--missions", "square", "--no-figures"]
    assert main(args) == 2
    err = capsys.readouterr().err
    scen = "square" if command == "table" else "circle-no-attack"
    assert f"controller 'displacement' on scenario '{scen}': metric formation_error" in err
    assert (out / "table.md").read_text() == "an earlier table\n"  # nothing saved is lost
    assert sorted(p.name for p in out.iterdir()) == ["table.md"]


def test_one_non_finite_number_anywhere_in_the_summary_is_refused() -> None:
    scen = load_scenario("circle").with_(episode_steps=10)
    roll = run_episodes(scen, DisplacementController(scen), "displacement", episodes=2, seed=0)
    assert np.isfinite(json.loads(json.dumps(roll.summary()))["return_mean"])
    roll.reward[3, 1, 2] = np.inf
    with pytest.raises(MetricError, match="controller 'displacement' on scenario 'circle': "
                       "metric return_mean is inf"):
        roll.summary()


def test_durations_and_integers_are_bounded(tmp_path, capsys) -> None:
    """A valid-looking file must not ask for a table of billions of rows: integers are
    bounded like numbers, a flight mission lasts at most an hour, and ``--duration`` obeys
    the same rule (``inf`` used to reach the table and fail with no field named)."""
    from importlib import resources

    assert "scenario field 'episode_steps'" in _scenario_error(
        lambda r: r.update(episode_steps=10**12))
    assert "flight config field 'mission.duration': must be <= 3600" in _flight_error(
        lambda r: r["mission"].update(duration=5000.0))
    shipped = resources.files("resform.deployment").joinpath("scenarios/paper_flight_fake.toml")
    good = _write(tmp_path, shipped.read_text(), "flight.toml")
    for bad in ("inf", "0", "7200"):
        assert main(["fly", "--config", str(good), "--dry-run", "--no-keys",
                     "--duration", bad]) == 2
        assert "--duration" in capsys.readouterr().err
