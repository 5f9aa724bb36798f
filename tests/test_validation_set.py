"""The validation scenarios: what the script writes, all valid, and disjoint from the seven
evaluation missions and their geometry."""

from __future__ import annotations

import importlib.util
from importlib import resources
from pathlib import Path

from resform.simulation.scenario import (
    BUILTIN_MISSIONS,
    VALIDATION_EXTENSION,
    VALIDATION_SCENARIOS,
    load_scenario,
)

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location(
        "make_validation_set", ROOT / "scripts" / "make_validation_set.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_shipped_files_are_what_the_script_writes():
    want = _script().validation_set(12, 0)
    folder = resources.files("resform.simulation").joinpath("scenarios/validation")
    files = {p.name: p.read_text() for p in folder.iterdir() if p.name.endswith(".toml")}
    shipped = {n: t for n, t in files.items() if n.startswith("val-")}
    assert shipped == want
    assert sorted(n[:-5] for n in shipped) == list(VALIDATION_SCENARIOS)
    extension = {n: t for n, t in files.items() if n.startswith("valx-")}
    assert extension == _script().extension_set(8, 1)
    assert sorted(n[:-5] for n in extension) == list(VALIDATION_EXTENSION)
    assert set(files) == set(shipped) | set(extension)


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


def test_the_extension_holds_its_four_families_and_none_of_the_missions():
    geometry, formations, jammers = _missions_geometry()
    edge, sensing, command, quad = [], [], [], []
    for name in VALIDATION_EXTENSION:
        s = load_scenario(name)
        assert s.name == name and 3 <= s.n_followers <= 10
        assert s.offsets not in formations
        assert all(a.position not in jammers for a in s.attackers)
        for t in s.trajectories:
            assert t.type != "lemniscate"
            assert (t.type, tuple(sorted(t.params.items()))) not in geometry
        assert len(s.attackers) == 1 and s.attackers[0].kind == "dos"
        text = (resources.files("resform.simulation")
                .joinpath(f"scenarios/validation/{name}.toml").read_text())
        if "sensing]" in text:
            sensing.append(name)
        elif "actuation]" in text:
            command.append(name)
        elif 'model = "quadrotor"' in text:
            quad.append(name)
        else:
            edge.append(name)
            jammed = s.attackers[0].targets
            assert len(jammed) == 1
            assert 0.7 <= _nearest_slot(s.offsets, jammed[0]) <= 1.0
    assert len(edge) == len(sensing) == len(command) == len(quad) == 2
    # the edge family holds a blind slot (beyond d_c) and one a relay can still reach
    spans = sorted(_nearest_slot(load_scenario(n).offsets, load_scenario(n).attackers[0]
                                 .targets[0]) for n in edge)
    assert spans[0] <= load_scenario(edge[0]).comm_range < spans[1]


def _law_script():
    spec = importlib.util.spec_from_file_location(
        "law_validation", ROOT / "scripts" / "law_validation.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_law_validation_means_each_set_and_picks_the_lowest_over_all_twenty():
    mod = _law_script()
    # a: 0.1 on the base, 0.4 on the extension; b: 0.2 on both: b has the lower mean over
    # the twenty (0.2 against 0.22) although a wins the base set
    scores = {c: {**{n: {"formation_error": base, "collision_rate": 0.0}
                     for n in VALIDATION_SCENARIOS},
                  **{n: {"formation_error": ext, "collision_rate": 0.0}
                     for n in VALIDATION_EXTENSION}}
              for c, base, ext in (("a", 0.1, 0.4), ("b", 0.2, 0.2))}
    mean = mod.means(scores)
    assert abs(mean["a"]["base"] - 0.1) < 1e-12 and abs(mean["a"]["extension"] - 0.4) < 1e-12
    assert abs(mean["a"]["all"] - (12 * 0.1 + 8 * 0.4) / 20) < 1e-12
    assert mod.pick(mean) == "b"


def test_law_validation_flies_a_law_on_a_scenario():
    res = _law_script().score(["displacement"], ["valx-00"], episodes=1, seed=500)
    m = res["displacement"]["valx-00"]
    assert set(m) == {"formation_error", "collision_rate"}
    assert 0.0 < m["formation_error"] < 10.0 and 0.0 <= m["collision_rate"] <= 1.0
