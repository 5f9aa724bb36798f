"""Scenario files: the built-ins load, bad fields are rejected with a message naming them."""

from __future__ import annotations

import math

import pytest

from resform.simulation.scenario import (
    BUILTIN_MISSIONS,
    TRAINING_SCENARIOS,
    ScenarioError,
    load_scenario,
    scenario_to_dict,
    validate_scenario_dict,
)


@pytest.mark.parametrize("name", [*BUILTIN_MISSIONS, *TRAINING_SCENARIOS])
def test_builtin_missions_load(name):
    s = load_scenario(name)
    assert s.n_followers == 6
    assert s.comm_range == 0.8 and s.collision_distance == 0.15
    assert s.episode_steps == 1000 and s.dt == 0.02


def test_paper_scenario_in_enu():
    s = load_scenario("circle")
    assert s.offsets[0] == (-0.5, 1.0, 0.0)
    (att,) = s.attackers
    assert att.position == (0.0, 4.0, -1.0) and att.range == 3.0 and att.targets == (0,)
    assert load_scenario("circle-no-attack").attackers == ()


def test_round_trip(base_dict):
    s = validate_scenario_dict(base_dict)
    assert validate_scenario_dict(scenario_to_dict(s)) == s


def _write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


GOOD = """
name = "x"
[formation]
offsets = [[0.0, 1.0, 0.0]]
[leader]
trajectory = { type = "circle" }
"""


def test_minimal_file_uses_defaults(tmp_path):
    s = load_scenario(_write(tmp_path, GOOD))
    assert s.n_followers == 1 and s.n_max == 1 and s.attackers == ()


@pytest.mark.parametrize(
    ("text", "field", "reason"),
    [
        ("name = 'x'\n[leader]\ntrajectory = { type = 'circle' }\n", "formation", "missing"),
        (GOOD.replace("offsets = [[0.0, 1.0, 0.0]]", "offsets = [[0.0, 1.0]]"),
         "formation.offsets[0]", "3 numbers"),
        (GOOD.replace("offsets = [[0.0, 1.0, 0.0]]", "offsets = [[0.0, 'a', 0.0]]"),
         "formation.offsets[0][1]", "number"),
        (GOOD.replace("offsets = [[0.0, 1.0, 0.0]]", "offsets = [[0.0, nan, 0.0]]"),
         "formation.offsets[0][1]", "finite"),
        (GOOD + "comm_range = -1.0\n", None, None),  # after a table: a leader key, see below
        ("comm_range = -0.8\n" + GOOD, "comm_range", "> 0"),
        ("comm_range = 'far'\n" + GOOD, "comm_range", "number"),
        ("dt = nan\n" + GOOD, "dt", "finite"),
        ("episode_steps = 1.5\n" + GOOD, "episode_steps", "integer"),
        (GOOD.replace("type = \"circle\"", "type = \"spiral\""), "leader.trajectory.type",
         "must be one of"),
        (GOOD.replace("type = \"circle\" }", "type = \"circle\", radius = -2.0 }"),
         "leader.trajectory.radius", "> 0"),
        (GOOD + "[[attackers]]\nposition = [0.0, 0.0, 0.0]\nrange = -3.0\n", "attackers[0].range",
         "> 0"),
        (GOOD + "[[attackers]]\nrange = 3.0\n", "attackers[0].position", "missing"),
        (GOOD + "[[attackers]]\nposition = [0.0, 0.0, 0.0]\nrange = 3.0\ntargets = [4]\n",
         "attackers[0].targets[0]", "out of range"),
        ("speed_of_light = 3\n" + GOOD, "speed_of_light", "unknown field"),
        ("n_max = 3\n" + GOOD, "n_max", "<= number of other drones"),
        ("name = 'x'\n[formation\n", None, "TOML syntax error"),
    ],
)
def test_bad_files_rejected(tmp_path, text, field, reason):
    path = _write(tmp_path, text)
    if field is None and reason is None:
        # 'comm_range' after [leader] lands in the leader table: rejected as unknown there.
        field, reason = "leader.comm_range", "unknown field"
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    if field is not None:
        assert f"'{field}'" in msg, msg
    assert reason in msg, msg


def test_unknown_builtin_or_missing_file():
    with pytest.raises(ScenarioError, match="not a built-in mission"):
        load_scenario("no-such-mission")


def test_with_revalidates():
    s = load_scenario("circle")
    assert s.with_(episode_steps=10).episode_steps == 10
    with pytest.raises(ScenarioError, match="episode_steps"):
        s.with_(episode_steps=0)
    with pytest.raises(ScenarioError, match="finite"):
        s.with_(comm_range=math.nan)
