"""The validation scenarios: what the script writes, all valid, and disjoint from the seven
evaluation missions and their geometry."""

from __future__ import annotations

import importlib.util
import json
import math
from importlib import resources
from pathlib import Path

from resform.simulation.scenario import (
    BUILTIN_MISSIONS,
    VALIDATION_EXTENSION,
    VALIDATION_RATE_LIMIT,
    VALIDATION_SCENARIOS,
    load_scenario,
)

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    """The repo script ``scripts/NAME.py`` as a module (scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _script():
    return _load("make_validation_set")


def test_shipped_files_are_what_the_script_writes():
    want = _script().validation_set(12, 0)
    folder = resources.files("resform.simulation").joinpath("scenarios/validation")
    files = {p.name: p.read_text() for p in folder.iterdir() if p.name.endswith(".toml")}
    shipped = {n: t for n, t in files.items() if n.startswith("val-")}
    assert shipped == want
    assert sorted(n[:-5] for n in shipped) == list(VALIDATION_SCENARIOS)
    extension = {n: t for n, t in files.items() if n.startswith("valx-")}
    assert extension == _script().extension_set(24, 1)
    assert sorted(n[:-5] for n in extension) == list(VALIDATION_EXTENSION)
    rate = {n: t for n, t in files.items() if n.startswith("valr-")}
    assert rate == _script().rate_limit_set(6, 2)
    assert sorted(n[:-5] for n in rate) == list(VALIDATION_RATE_LIMIT)
    assert set(files) == set(shipped) | set(extension) | set(rate)


def test_every_validation_scenario_loads_and_differs_from_the_missions():
    missions = [load_scenario(m) for m in BUILTIN_MISSIONS]
    geometry = {(t.type, tuple(sorted(t.params.items()))) for m in missions
                for t in m.trajectories}
    formations = {m.offsets for m in missions}
    jammers = {a.position for m in missions for a in m.attackers}
    types, threats = set(), set()
    for name in VALIDATION_SCENARIOS:
        s = load_scenario(name)
        assert s.name == name and 3 <= s.n_followers <= 10
        assert s.offsets not in formations
        for t in s.trajectories:
            assert t.type != "lemniscate"
            assert (t.type, tuple(sorted(t.params.items()))) not in geometry
            types.add(t.type)
        assert all(a.position not in jammers for a in s.attackers)
        assert s.attackers or s.link_loss is not None  # every one is attacked somehow
        threats |= {a.kind for a in s.attackers} | ({"loss"} if s.link_loss else set())
    assert types == {"circle", "line_x", "line_y", "line_z", "square", "figure_eight"}
    assert threats == {"dos", "spoof", "loss"}


def _missions_geometry():
    missions = [load_scenario(m) for m in BUILTIN_MISSIONS]
    return ({(t.type, tuple(sorted(t.params.items()))) for m in missions for t in m.trajectories},
            {m.offsets for m in missions}, {a.position for m in missions for a in m.attackers})


def _nearest_slot(offsets, i: int) -> float:
    """Distance from slot ``i`` to the nearest other slot, the leader's (the origin) included."""
    others = [(0.0, 0.0, 0.0)] + [o for k, o in enumerate(offsets) if k != i]
    return min(sum((a - b) ** 2 for a, b in zip(offsets[i], o, strict=True)) ** 0.5
               for o in others)


def test_the_extension_crosses_four_families_with_six_paths_and_none_of_the_missions():
    geometry, formations, jammers = _missions_geometry()
    families: dict[str, list] = {}
    for k, name in enumerate(VALIDATION_EXTENSION):
        s = load_scenario(name)
        assert s.name == name and 3 <= s.n_followers <= 10
        assert s.offsets not in formations
        assert all(a.position not in jammers for a in s.attackers)
        (t,) = s.trajectories
        assert t.type != "lemniscate"
        assert (t.type, tuple(sorted(t.params.items()))) not in geometry
        (a,) = s.attackers
        assert a.kind == "dos"
        # the jammer covers its target (for "all": at least the nearest follower) at the
        # start, wherever the ball spawns put the leader (0.3 m) and the follower (0.15 m)
        slots = range(s.n_followers) if a.targets is None else a.targets
        start = min(math.dist(a.position, [c + o for c, o in zip(s.leader_spawn.center,
                                                                  s.offsets[i], strict=True)])
                    for i in slots)
        assert start + s.leader_spawn.radius + s.follower_spawn.radius <= a.range
        if s.sensing.delay:
            family = "sensing-delay"
            assert 2 <= s.sensing.delay <= 10 and s.actuation.delay == 0
        elif s.actuation.delay:
            family = "command-delay"
            assert 2 <= s.actuation.delay <= 10
        elif s.dynamics.model == "quadrotor":
            family = "quadrotor"
        else:
            family = "edge"
        families.setdefault(family, []).append((k, s, t.type))
    assert {f: len(v) for f, v in families.items()} == {
        "edge": 6, "sensing-delay": 6, "command-delay": 6, "quadrotor": 6}
    for members in families.values():  # each family meets each trajectory type once
        assert sorted(t for _, _, t in members) == sorted(
            ["circle", "line_x", "line_y", "line_z", "square", "figure_eight"])
    for k, s, _ in families["edge"]:
        (target,) = s.attackers[0].targets
        nearest = _nearest_slot(s.offsets, target)
        if k // 4 % 2:  # blind: no slot within d_c
            assert nearest > s.comm_range
        else:  # a relay within relay-reach's d_c - 2 cm
            assert nearest <= s.comm_range - 0.02
    for k, s, _ in families["sensing-delay"] + families["command-delay"] + families["quadrotor"]:
        assert (s.attackers[0].targets is None) == bool(k // 4 % 2)  # one, then all
    presets = [s.dynamics.preset for _, s, _ in families["quadrotor"]]
    assert presets == ["tello", "tello", "crazyflie", "crazyflie", "tello", "tello"]


def test_the_rate_limit_set_limits_every_command_on_six_paths_and_none_of_the_missions():
    geometry, formations, jammers = _missions_geometry()
    types = []
    for k, name in enumerate(VALIDATION_RATE_LIMIT):
        s = load_scenario(name)
        assert s.name == name and s.offsets not in formations
        assert 1.0 <= s.actuation.rate_limit <= 4.0
        (t,) = s.trajectories
        assert (t.type, tuple(sorted(t.params.items()))) not in geometry
        types.append(t.type)
        (a,) = s.attackers
        assert a.position not in jammers and (a.targets is None) == bool(k % 2)
        slots = range(s.n_followers) if a.targets is None else a.targets
        start = min(math.dist(a.position, [c + o for c, o in zip(s.leader_spawn.center,
                                                                  s.offsets[i], strict=True)])
                    for i in slots)
        assert start + s.leader_spawn.radius + s.follower_spawn.radius <= a.range
    assert types == ["circle", "line_x", "line_y", "line_z", "square", "figure_eight"]


def _law_script():
    return _load("law_validation")


def _fake_scores(per_controller: dict[str, tuple[float, float]]):
    return {c: {**{n: {"formation_error": base, "collision_rate": 0.0}
                   for n in VALIDATION_SCENARIOS},
                **{n: {"formation_error": ext, "collision_rate": 0.0}
                   for n in VALIDATION_EXTENSION}}
            for c, (base, ext) in per_controller.items()}


def test_law_validation_means_each_set_and_picks_the_lowest_among_the_candidates():
    mod = _law_script()
    # a: 0.0 on the base, 0.25 on the extension; b: 0.3 and 0.2: a wins over all 36, b on
    # the extension alone; c: best everywhere, but not a candidate
    mean = mod.means(_fake_scores({"a": (0.0, 0.25), "b": (0.3, 0.2), "c": (0.0, 0.0)}))
    n_base, n_ext = len(VALIDATION_SCENARIOS), len(VALIDATION_EXTENSION)
    assert abs(mean["b"]["base"] - 0.3) < 1e-12 and abs(mean["b"]["extension"] - 0.2) < 1e-12
    assert abs(mean["b"]["all"] - (n_base * 0.3 + n_ext * 0.2) / (n_base + n_ext)) < 1e-12
    assert mod.pick(mean) == "c"
    assert mod.pick(mean, ["a", "b"]) == "a"  # over all 36, not over the extension
    assert mod.pick(mod.means(_fake_scores({"x": (0.1, 0.1), "y": (0.1, 0.1)})),
                    ["y", "x"]) == "y"  # a tie goes to the first candidate


def test_law_validation_merges_an_earlier_run_and_refuses_what_does_not_fit(
        tmp_path, monkeypatch, capsys):
    mod = _law_script()
    fake = _fake_scores({"a": (0.0, 0.25), "b": (0.3, 0.2)})
    flown = []
    monkeypatch.setattr(mod, "score", lambda names, *a, **k: (
        flown.extend(names), {n: fake[n] for n in names})[1])
    first, both = tmp_path / "a.json", tmp_path / "ab.json"
    assert mod.main(["--controllers", "a", "--json", str(first)]) == 0
    assert mod.main(["--controllers", "b", "--merge", str(first), "--candidates", "a,b",
                     "--json", str(both)]) == 0
    out = json.loads(both.read_text())
    assert out["pick"] == "a" and set(out["scores"]) == {"a", "b"}
    assert set(out["commits"]) == {"a", "b"} and out["scenario_digest"]
    assert "pick" in capsys.readouterr().out
    # refused before anything flies: another seed, another episode count, another scenario
    # set (a regenerated file), a controller scored twice, a candidate never scored
    flown.clear()
    assert mod.main(["--controllers", "b", "--merge", str(first), "--seed", "7"]) == 2
    assert mod.main(["--controllers", "b", "--merge", str(first), "--episodes", "3"]) == 2
    changed = json.loads(first.read_text())
    changed["scenario_digest"] = "0" * 16
    other = tmp_path / "other.json"
    other.write_text(json.dumps(changed))
    assert mod.main(["--controllers", "b", "--merge", str(other)]) == 2
    assert mod.main(["--controllers", "a", "--merge", str(first)]) == 2
    assert mod.main(["--controllers", "b", "--candidates", "a"]) == 2
    assert flown == []
    # --controllers "" only joins
    assert mod.main(["--controllers", "", "--merge", str(both)]) == 0 and flown == []


def test_law_validation_writes_nothing_for_a_non_finite_metric(tmp_path, monkeypatch):
    mod = _law_script()
    fake = _fake_scores({"a": (0.0, 0.25)})
    fake["a"]["valx-00"]["formation_error"] = float("nan")
    monkeypatch.setattr(mod, "score", lambda names, *a, **k: fake)
    out = tmp_path / "a.json"
    assert mod.main(["--controllers", "a", "--json", str(out)]) == 1
    assert not out.exists()


def test_law_validation_tells_a_predicting_law_from_a_plain_one_under_a_delay():
    # valx-02: 2-10 steps of command delay. relay-ahead predicts through it and
    # relay-reference does not (docs/design.md, "Predicting through the delays"): about
    # 0.011 against 0.131 m. A scorer that ignored the controller would tie them.
    res = _law_script().score(["relay-reference", "relay-ahead"], ["valx-02"], episodes=2,
                              seed=500)
    plain, ahead = (res[c]["valx-02"]["formation_error"] for c in ("relay-reference",
                                                                   "relay-ahead"))
    assert ahead < 0.25 * plain


def test_gain_grids_pick_the_lowest_mean_and_refuse_a_non_finite_one(capsys):
    """``scripts/rate_limit_gains.py``'s ``report_pick`` (also the quadrotor grid's): the
    lowest mean e_f over the scenarios, a tie within 0.1 mm to the first listed, no pick
    from a non-finite mean."""
    import numpy as np
    import pytest

    pick = _load("rate_limit_gains").report_pick
    table = np.array([[[0.30, 0.0], [0.10, 0.0], [0.10005, 0.0]],
                      [[0.30, 0.0], [0.20, 0.1], [0.19995, 0.0]]])
    assert pick(table, [0.0, 0.5, 1.0], "c", width=8) == 0.5  # 0.15 and 0.15: the first
    assert "c=0.5: 0.1500 (cr 0.0500)" in capsys.readouterr().out
    table[0, 2, 0] = 0.05
    assert pick(table, [0.0, 0.5, 1.0], "c", width=8) == 1.0
    table[1, 0, 0] = float("nan")
    with pytest.raises(SystemExit, match="non-finite"):
        pick(table, [0.0, 0.5, 1.0], "c", width=8)
