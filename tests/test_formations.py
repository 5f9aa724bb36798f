"""Parametric formation shapes (``resform.simulation.formations``, ``formation.shape``)."""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from itertools import combinations
from pathlib import Path
from typing import Annotated

import pytest
from pydantic import Field

from resform.simulation import schema
from resform.simulation.formations import (
    KINDS,
    FormationShape,
    describe,
    parse_shape,
    ring_radius,
    shape_offsets,
)
from resform.simulation.schema import UNSET, FieldError, Table

ROOT = Path(__file__).resolve().parents[1]


def _min_distance(offsets) -> float:
    slots = [(0.0, 0.0, 0.0), *offsets]
    return min(math.dist(a, b) for a, b in combinations(slots, 2))


def test_the_papers_grid_is_reproduced_exactly() -> None:
    raw = tomllib.loads(resources.files("resform.simulation").joinpath(
        "scenarios/circle.toml").read_text())
    paper = tuple(tuple(o) for o in raw["formation"]["offsets"])
    assert shape_offsets("grid", 6, 0.5, row_spacing=1.0) == paper
    assert shape_offsets("grid", 6, 0.5, columns=3, row_spacing=1.0) == paper


def test_kinds() -> None:
    assert KINDS == ("grid", "wedge", "line", "ring", "column")


@pytest.mark.parametrize("plane", ["horizontal", "vertical"])
@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_and_size_keeps_its_spacing(kind: str, plane: str) -> None:
    spacing = 0.3
    for n in range(1, 51):
        offs = shape_offsets(kind, n, spacing, plane=plane)
        assert len(offs) == n and all(len(o) == 3 for o in offs)
        schema.check_slots(offs, spacing * 0.99)
        schema.check_slots(offs, schema.COLLISION_DISTANCE)
        # and compact: the nearest pair is the spacing, not more
        assert _min_distance(offs) == pytest.approx(spacing, rel=1e-6), (kind, n)
        if plane == "horizontal":
            assert all(o[2] == 0.0 for o in offs)
        else:  # the x-z plane at the default heading
            assert all(o[1] == 0.0 for o in offs)
            if kind != "ring":
                assert all(o[2] >= 0.0 for o in offs)


@pytest.mark.parametrize("kind", KINDS)
def test_any_heading_keeps_the_spacing(kind: str) -> None:
    for heading in (0.0, 30.0, 135.0, -200.0):
        offs = shape_offsets(kind, 17, 0.4, heading=heading)
        schema.check_slots(offs, 0.4 * 0.99)


def test_heading_turns_the_formation() -> None:
    # facing +x: the followers of a column are at -x behind the leader
    assert shape_offsets("column", 2, 0.5, heading=0.0) == ((-0.5, 0.0, 0.0), (-1.0, 0.0, 0.0))
    # the default (-90): behind is +y, the paper's rows
    assert shape_offsets("column", 2, 0.5) == ((0.0, 0.5, 0.0), (0.0, 1.0, 0.0))
    # vertical: stacked above the leader
    assert shape_offsets("column", 2, 0.5, plane="vertical") == ((0.0, 0.0, 0.5),
                                                                (0.0, 0.0, 1.0))


def test_kind_parameters() -> None:
    # grid: ceil(sqrt(n)) columns, a partial last row centred
    assert shape_offsets("grid", 5, 1.0) == ((-1.0, 1.0, 0.0), (0.0, 1.0, 0.0), (1.0, 1.0, 0.0),
                                             (-0.5, 2.0, 0.0), (0.5, 2.0, 0.0))
    assert parse_shape({"kind": "grid", "n": 10}).params()["columns"] == 4
    assert parse_shape({"kind": "grid", "n": 4, "spacing": 0.7}).params()["row_spacing"] == 0.7
    # line: alternating left (+x at the default heading) and right, or one side
    assert [o[0] for o in shape_offsets("line", 4, 0.5)] == [0.5, -0.5, 1.0, -1.0]
    assert [o[0] for o in shape_offsets("line", 3, 0.5, side="right")] == [-0.5, -1.0, -1.5]
    # wedge: 180 deg is a line abreast
    assert shape_offsets("wedge", 4, 0.5, angle=180) == shape_offsets("line", 4, 0.5)
    a = shape_offsets("wedge", 2, 1.0, angle=60)
    assert math.dist(a[0], a[1]) == pytest.approx(1.0)
    # ring: chord = spacing from n = 6 on, the leader spacing away below that
    assert ring_radius(3, 0.5) == 0.5 and ring_radius(6, 0.5) == pytest.approx(0.5)
    offs = shape_offsets("ring", 12, 0.6)
    r = 0.6 / (2 * math.sin(math.pi / 12))
    assert all(math.hypot(*o) == pytest.approx(r, abs=1e-8) for o in offs)
    assert math.dist(offs[0], offs[1]) == pytest.approx(0.6, abs=1e-8)
    assert offs[0] == (0.0, pytest.approx(r, abs=1e-8), 0.0)  # the first directly behind
    big = shape_offsets("ring", 12, 0.6, radius=2.0)
    assert all(math.hypot(*o) == pytest.approx(2.0) for o in big)


@pytest.mark.parametrize(("raw", "path", "reason"), [
    ({"kind": "spiral", "n": 3}, "formation.shape.kind", "must be one of grid, wedge, line, "
                                                          "ring, column, got 'spiral'"),
    ({"n": 3}, "formation.shape.kind", "missing (required)"),
    ({"kind": "grid"}, "formation.shape.n", "missing (required)"),
    ({"kind": "grid", "n": 0}, "formation.shape.n", "must be >= 1, got 0"),
    ({"kind": "grid", "n": 6.0}, "formation.shape.n", "expected an integer, got float 6.0"),
    ({"kind": "grid", "n": 6, "spacing": 0}, "formation.shape.spacing", "must be > 0"),
    ({"kind": "grid", "n": 6, "spacing": "0.5"}, "formation.shape.spacing", "expected a number"),
    ({"kind": "grid", "n": 6, "angle": 90}, "formation.shape.angle", "unknown field (allowed: "
                                                                       "columns, heading"),
    ({"kind": "column", "n": 6, "radius": 1.0}, "formation.shape.radius", "unknown field"),
    ({"kind": "wedge", "n": 6, "angle": 30}, "formation.shape.angle", "must be >= 60, got 30"),
    ({"kind": "line", "n": 6, "side": "up"}, "formation.shape.side", "must be one of both, "
                                                                      "left, right"),
    ({"kind": "line", "n": 6, "plane": "xz"}, "formation.shape.plane", "must be one of"),
    ({"kind": "ring", "n": 12, "spacing": 0.6, "radius": 0.5}, "formation.shape.radius",
     "must be >= 1.15911"),
    ({"kind": "ring", "n": 3, "radius": 0.4}, "formation.shape.radius", "must be >= 0.5"),
    ({"kind": "grid", "n": 6, "heading": 400}, "formation.shape.heading", "must be <= 360"),
    ({"kind": "line", "n": 1000, "spacing": 1e6}, "formation.shape.spacing",
     "the formation reaches"),
])
def test_bad_shapes_name_the_field(raw: dict, path: str, reason: str) -> None:
    with pytest.raises(FieldError) as err:
        parse_shape(raw)
    assert err.value.path == path
    assert err.value.reason.startswith(reason), err.value.reason


def test_shape_offsets_validates_its_arguments() -> None:
    with pytest.raises(ValueError, match="unknown field"):
        shape_offsets("ring", 6, 0.5, columns=3)
    with pytest.raises(ValueError, match="must be one of"):
        shape_offsets("star", 6, 0.5)


def test_formation_shape_plugs_into_a_table() -> None:
    # as scenario.py's _Formation takes it: `shape: FormationShape = UNSET` beside `offsets`
    class Formation(Table):
        offsets: Annotated[schema.Offsets, Field(min_length=1)] = UNSET
        shape: FormationShape = UNSET

    class File(Table):
        formation: Formation

    t = schema.parse(File, {"formation": {"shape": {"kind": "ring", "n": 12, "spacing": 0.6}}})
    assert t.formation.has("shape") and not t.formation.has("offsets")
    assert t.formation.shape.offsets() == shape_offsets("ring", 12, 0.6)
    with pytest.raises(FieldError) as err:
        schema.parse(File, {"formation": {"shape": {"kind": "ring", "n": 2, "columns": 1}}})
    assert err.value.path == "formation.shape.columns"
    # the model is frozen and round-trips through the fields a file sets
    shape = t.formation.shape
    assert parse_shape(shape.model_dump(exclude_unset=True)) == shape


def test_a_shape_makes_a_valid_scenario(base_dict: dict) -> None:
    from resform.simulation.scenario import validate_scenario_dict

    for kind in KINDS:
        base_dict["formation"] = {"offsets": [list(o) for o in shape_offsets(kind, 12, 0.3)]}
        scen = validate_scenario_dict(base_dict)
        assert scen.n_followers == 12 and scen.n_max == 6


def test_describe_and_the_docs_list_every_kind_and_parameter() -> None:
    text = describe()
    docs = (ROOT / "docs" / "scenarios.md").read_text()
    assert "## Parametric formations (`formation.shape`)" in docs
    assert 'shape = { kind = "ring", n = 12, spacing = 0.6 }' in docs
    assert "figures/formations.png" in docs
    assert text in docs  # the tables are describe()'s, kept in step
    for kind in KINDS:
        assert f"`{kind}`" in text and f"`{kind}`" in docs
        for name in set(parse_shape({"kind": kind, "n": 3}).params()) - {"kind"}:
            assert f"`{name}`" in text and f"`{name}`" in docs, (kind, name)
    assert (ROOT / "docs" / "figures" / "formations.png").is_file()
