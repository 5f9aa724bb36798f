"""Shared test helpers: small scenarios built as dicts."""

from __future__ import annotations

import copy
import logging

import pytest

from resform.simulation.scenario import Scenario, validate_scenario_dict

BASE = {
    "name": "toy",
    "dt": 0.02,
    "episode_steps": 50,
    "formation": {"offsets": [[-0.5, 1.0, 0.0], [0.0, 1.0, 0.0], [0.5, 1.0, 0.0]]},
    "leader": {
        "trajectory": {"type": "hover"},
        "spawn": {"kind": "ball", "center": [0.0, 0.0, 1.0], "radius": 0.0},
    },
    "followers": {"spawn": {"kind": "ball", "radius": 0.0}},
}


def make_scenario(**overrides) -> Scenario:
    """BASE with top-level keys replaced (deep-copied)."""
    raw = copy.deepcopy(BASE)
    raw.update(copy.deepcopy(overrides))
    return validate_scenario_dict(raw)


@pytest.fixture
def base_dict() -> dict:
    return copy.deepcopy(BASE)


def to_toml(d: dict) -> str:
    """Just enough TOML for the config dicts of the tests: scalars, lists, inline tables,
    tables and arrays of tables (one level)."""
    import json

    def val(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        return repr(v)

    def is_tables(v) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    lines = [f"{k} = {val(v)}" for k, v in d.items()
             if not isinstance(v, dict) and not is_tables(v)]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += [f"\n[{k}]"] + [f"{kk} = {val(x)}" for kk, x in v.items()]
        elif is_tables(v):
            for item in v:
                lines += [f"\n[[{k}]]"] + [f"{kk} = {val(x)}" for kk, x in item.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray instance with 2 CPUs for a test module (the tests
    that use Ray start it themselves, on loopback); stopped at the module's end."""
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False,
             logging_level=logging.WARNING, log_to_driver=False)
    yield ray
    ray.shutdown()
    assert not ray.is_initialized()
