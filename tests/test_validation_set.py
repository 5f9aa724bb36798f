"""The validation scenarios: what the script writes, all valid, and disjoint from the seven
evaluation missions and their geometry."""

from __future__ import annotations

import importlib.util
from importlib import resources
from pathlib import Path

from resform.simulation.scenario import (
    BUILTIN_MISSIONS,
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
    shipped = {p.name: p.read_text() for p in folder.iterdir() if p.name.endswith(".toml")}
    assert shipped == want
    assert sorted(n[:-5] for n in shipped) == list(VALIDATION_SCENARIOS)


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
