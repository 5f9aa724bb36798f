"""Parametric formation shapes: the follower slots of a grid, wedge, line, ring or column.

A scenario gives its formation either as explicit ``formation.offsets`` or as one
``formation.shape`` table (exactly one of the two, ``docs/scenarios.md``)::

    [formation]
    shape = { kind = "ring", n = 12, spacing = 0.6 }

:func:`shape_offsets` turns a shape into the n follower slots p*_1i (offsets from the
leader, who is at the origin; ENU metres, x east, y north, z up); :data:`FormationShape` is
the pydantic table of ``formation.shape`` (one model per ``kind``, a discriminated union like
:data:`resform.simulation.schema.TrajectoryTable`), and :func:`describe` the kinds'
parameters as a Markdown table.

Every shape is laid out in the formation's own frame, then placed in the world:

* ``u``: lateral, positive to the formation's left;
* ``v``: how far behind the leader (positive behind it).

``plane = "horizontal"`` (default): ``v`` points opposite the ``heading`` (the formation's
forward direction, degrees counter-clockwise from +x, ENU) and ``u`` to its left, both
horizontal. The default heading is -90 deg (the formation faces -y), so the followers sit at
+y behind the leader and the lateral axis is +x: the paper's grid (``circle.toml``),
``[[-0.5, 1, 0], [0, 1, 0], [0.5, 1, 0], [-0.5, 2, 0], [0, 2, 0], [0.5, 2, 0]]``, is

    shape_offsets("grid", 6, 0.5, row_spacing=1.0)       # columns = ceil(sqrt(6)) = 3

``plane = "vertical"``: the same layout in the vertical plane through the lateral axis
(the x-z plane at the default heading), ``v`` pointing up (+z): the leader is the lowest
drone (rings excepted), so a leader kept clear of the floor keeps every follower clear.

Slots keep at least the shape's spacing apart, the leader's included: ``spacing`` between
neighbours (``min(spacing, row_spacing)`` for a grid), so ``check_slots(offsets,
spacing)`` holds up to rounding (coordinates are rounded to 1e-9 m so that the paper's grid
comes out exact). The scenario loader still checks the slots against its
``collision_distance``.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from resform.simulation import schema
from resform.simulation.schema import UNSET, Table

__all__ = [
    "KINDS",
    "MAX_FOLLOWERS",
    "ColumnShape",
    "FormationShape",
    "GridShape",
    "LineShape",
    "RingShape",
    "WedgeShape",
    "describe",
    "parse_shape",
    "ring_radius",
    "shape_offsets",
]

#: Most followers a shape may have (the simulator's cost grows with N^2).
MAX_FOLLOWERS = 1000
#: Rounding of every coordinate (m): the paper's grid comes out as exact decimals.
_DECIMALS = 9

Slots = tuple[tuple[float, float, float], ...]


class _Base(Table):
    """The parameters every kind has."""

    n: Annotated[schema.Integer, Field(ge=1, le=MAX_FOLLOWERS)]
    spacing: schema.Positive = 0.5
    plane: Literal["horizontal", "vertical"] = "horizontal"
    heading: schema.Degrees = -90.0

    # Each kind defines ``layout() -> list[(u, v)]``: its slots in the formation frame,
    # ``u`` to the left, ``v`` behind (or up); :meth:`offsets` turns them into ENU.

    def params(self) -> dict[str, Any]:
        """Every parameter, defaults and derived values (``columns``, ``radius``) filled in."""
        return {k: getattr(self, k) for k in type(self).model_fields}

    def offsets(self) -> Slots:
        """The n follower slots p*_1i (ENU, m), in the order of :meth:`layout`."""
        h = math.radians(self.heading)
        # unit vectors of u (left of the heading) and v (behind, or up in the vertical plane)
        left = (-math.sin(h), math.cos(h), 0.0)
        back = (-math.cos(h), -math.sin(h), 0.0) if self.plane == "horizontal" \
            else (0.0, 0.0, 1.0)
        return tuple(
            tuple(_clean(u * left[a] + v * back[a]) for a in range(3))  # type: ignore[misc]
            for u, v in self.layout())

    @model_validator(mode="after")
    def _bounded(self) -> _Base:
        # the file rules' bound |x| <= 1e6 holds for the slots a shape makes too
        reach = max((math.hypot(u, v) for u, v in self.layout()), default=0.0)
        if reach > schema.MAGNITUDE:
            raise schema.invalid(f"the formation reaches {reach:.3g} m from the leader, more "
                                 f"than {schema.MAGNITUDE:g} m", ".spacing")
        return self


def _clean(x: float) -> float:
    return round(x, _DECIMALS) + 0.0  # + 0.0: no -0.0 in a file written back


class GridShape(_Base):
    """Rows of ``columns`` behind the leader, the leader ahead of their middle: row r
    (1, 2, ...) at ``v = r * row_spacing``, its slots ``spacing`` apart and centred on
    ``u = 0`` (a last, partial row is centred too); rows in order, each from right (-u)
    to left (+u)."""

    kind: Literal["grid"]
    columns: Annotated[schema.Integer, Field(ge=1, le=MAX_FOLLOWERS)] = UNSET
    row_spacing: schema.Positive = UNSET

    def params(self) -> dict[str, Any]:
        return {**super().params(), "columns": self.n_columns, "row_spacing": self.row_gap}

    @property
    def n_columns(self) -> int:
        """``columns``, by default ``ceil(sqrt(n))`` (3 for the paper's 6 followers)."""
        return self.columns if self.has("columns") else math.isqrt(self.n - 1) + 1

    @property
    def row_gap(self) -> float:
        """``row_spacing``, by default ``spacing``."""
        return self.row_spacing if self.has("row_spacing") else self.spacing

    def layout(self) -> list[tuple[float, float]]:
        cols, out = self.n_columns, []
        for start in range(0, self.n, cols):
            m = min(cols, self.n - start)
            r = start // cols + 1
            out += [((j - (m - 1) / 2) * self.spacing, r * self.row_gap) for j in range(m)]
        return out


class WedgeShape(_Base):
    """A V with the leader at its apex, opening backwards: the followers alternate between
    the left and the right arm (left first), ``spacing`` apart along each arm; ``angle`` is
    the full opening angle between the arms (180 deg: a line abreast). At least 60 deg, so
    the two arms' first slots are ``spacing`` apart too."""

    kind: Literal["wedge"]
    angle: Annotated[schema.Number, Field(ge=60.0, le=180.0)] = 90.0

    def layout(self) -> list[tuple[float, float]]:
        half = math.radians(self.angle) / 2
        out = []
        for k in range(self.n):
            d = (k // 2 + 1) * self.spacing
            side = 1.0 if k % 2 == 0 else -1.0
            out.append((side * d * math.sin(half), d * math.cos(half)))
        return out


class LineShape(_Base):
    """A line abreast through the leader, ``spacing`` apart: ``side = "both"`` alternates
    left and right (left first, nearest first), ``"left"``/``"right"`` puts every follower
    on that side."""

    kind: Literal["line"]
    side: Literal["both", "left", "right"] = "both"

    def layout(self) -> list[tuple[float, float]]:
        if self.side == "both":
            return [((1.0 if k % 2 == 0 else -1.0) * (k // 2 + 1) * self.spacing, 0.0)
                    for k in range(self.n)]
        sign = 1.0 if self.side == "left" else -1.0
        return [(sign * (k + 1) * self.spacing, 0.0) for k in range(self.n)]


class ColumnShape(_Base):
    """Single file behind the leader, ``spacing`` apart (a line astern)."""

    kind: Literal["column"]

    def layout(self) -> list[tuple[float, float]]:
        return [(0.0, (k + 1) * self.spacing) for k in range(self.n)]


def ring_radius(n: int, spacing: float) -> float:
    """The least radius of a ring of ``n`` around the leader with every slot ``spacing``
    from its neighbours and from the leader: ``max(spacing, spacing / (2 sin(pi / n)))``
    (the chord between neighbours is ``spacing`` from 6 followers on)."""
    if n <= 6:  # sin(pi / n) >= 1/2: the leader is the nearest (and n = 1 has no chord)
        return spacing
    return max(spacing, spacing / (2.0 * math.sin(math.pi / n)))


class RingShape(_Base):
    """Evenly around a circle centred on the leader, the first slot directly behind it, the
    others following round by the left. ``radius`` defaults to
    :func:`ring_radius` and may not be smaller."""

    kind: Literal["ring"]
    radius: schema.Positive = UNSET

    @property
    def ring(self) -> float:
        return self.radius if self.has("radius") else ring_radius(self.n, self.spacing)

    def params(self) -> dict[str, Any]:
        return {**super().params(), "radius": self.ring}

    @model_validator(mode="after")
    def _radius_fits(self) -> RingShape:
        least = ring_radius(self.n, self.spacing)
        if self.has("radius") and self.radius < least * (1 - 1e-9):
            raise schema.invalid(f"must be >= {least:.6g} (n = {self.n} slots {self.spacing:g} "
                                 f"apart and from the leader), got {self.radius!r}", ".radius")
        return self

    def layout(self) -> list[tuple[float, float]]:
        r = self.ring
        return [(r * math.sin(2 * math.pi * k / self.n), r * math.cos(2 * math.pi * k / self.n))
                for k in range(self.n)]


_KIND_MODELS = (GridShape, WedgeShape, LineShape, RingShape, ColumnShape)
#: The shape kinds.
KINDS: tuple[str, ...] = tuple(
    m.model_fields["kind"].annotation.__args__[0] for m in _KIND_MODELS)  # type: ignore[union-attr]

#: The ``formation.shape`` table ``{ kind = "...", n = ..., params }``, one model per kind.
FormationShape = Annotated[GridShape | WedgeShape | LineShape | RingShape | ColumnShape,
                           Field(discriminator="kind")]


class _ShapeHolder(Table):
    shape: FormationShape


def parse_shape(raw: Any, prefix: str = "formation") -> GridShape | WedgeShape | LineShape \
        | RingShape | ColumnShape:
    """The shape table ``raw`` validated; the first error as a
    :class:`~resform.simulation.schema.FieldError` whose path is ``{prefix}.shape.FIELD``
    (``formation.shape.radius``)."""
    return schema.parse(_ShapeHolder, {"shape": raw}, prefix=prefix).shape


def shape_offsets(kind: str, n: int, spacing: float = 0.5, **params: Any) -> Slots:
    """The ``n`` follower slots of a ``kind`` formation (offsets from the leader, ENU, m).

    Args:
        kind: ``"grid"`` | ``"wedge"`` | ``"line"`` | ``"ring"`` | ``"column"``.
        n: followers, 1 to :data:`MAX_FOLLOWERS`.
        spacing: least distance between neighbouring slots and from the leader (m).
        params: ``plane`` (``"horizontal"`` | ``"vertical"``), ``heading`` (degrees, default
            -90: followers at +y) and the kind's own (:func:`describe`): grid ``columns``,
            ``row_spacing``; wedge ``angle``; line ``side``; ring ``radius``.

    Raises:
        FieldError: (a ``ValueError``) an unknown kind or parameter, or a bad value, e.g.
            ``field 'formation.shape.radius': must be >= 0.6 ...``.

    Example: the paper's grid (``circle.toml``) is ``shape_offsets("grid", 6, 0.5,
    row_spacing=1.0)``.
    """
    return parse_shape({"kind": kind, "n": n, "spacing": spacing, **params}).offsets()


#: Each kind's layout in a few words, for :func:`describe`.
_LAYOUT = {
    "grid": "rows of `columns` behind the leader, `row_spacing` apart, slots `spacing` apart "
            "and centred behind the leader (a partial last row too); row by row, each from "
            "right to left",
    "wedge": "a V opening backwards from the leader at its apex; followers alternate left "
             "and right arm (left first), `spacing` apart along each arm",
    "line": "a line abreast through the leader, `spacing` apart",
    "ring": "evenly on a circle centred on the leader, the first slot behind it, then round "
            "by the left",
    "column": "single file behind the leader, `spacing` apart",
}
#: What each parameter means, for :func:`describe` (``docs/scenarios.md``).
_MEANING = {
    "n": f"number of followers (required), 1 to {MAX_FOLLOWERS}",
    "spacing": "distance between neighbouring slots and from the leader (the least pair "
               "distance; a grid's is `min(spacing, row_spacing)`), m",
    "plane": '`"horizontal"`, or `"vertical"`: the plane through the lateral axis and +z, '
             "the rows (the wedge's arms, the column) going up",
    "heading": "the formation's forward direction, degrees counter-clockwise from +x in "
               "[-360, 360]; -90: facing -y, followers at +y behind the leader, lateral axis "
               "+x (the paper's grid)",
    "columns": "slots per row",
    "row_spacing": "distance between rows, m",
    "angle": "full opening angle between the two arms, degrees in [60, 180] (180: a line)",
    "side": '`"both"` (alternating, left first), `"left"` or `"right"` of the leader',
    "radius": "ring radius, m; not less than the default",
}
_DERIVED = {"columns": "ceil(sqrt(n))", "row_spacing": "`spacing`",
            "radius": "max(spacing, spacing / (2 sin(pi / n)))"}


def describe() -> str:
    """The kinds and their parameters (defaults, meaning) as two Markdown tables."""
    rows = ["| kind | layout | own parameters (defaults) |", "| --- | --- | --- |"]
    for m in _KIND_MODELS:
        kind = m.model_fields["kind"].annotation.__args__[0]  # type: ignore[union-attr]
        own = [k for k in m.model_fields if k not in _Base.model_fields and k != "kind"]
        rows.append(f"| `{kind}` | {_LAYOUT[kind]} | "
                    f"{', '.join(f'`{k}` {_default(m, k)}' for k in own) or 'none'} |")
    common = ", ".join(f"`{k}` {_default(_Base, k)}" for k in _Base.model_fields)
    rows.append(f"| every kind | | {common} |")
    rows += ["", "| parameter | meaning |", "| --- | --- |"]
    rows += [f"| `{k}` | {v} |" for k, v in _MEANING.items()]
    return "\n".join(rows)


def _default(model: type[Table], name: str) -> str:
    if name in _DERIVED:
        return _DERIVED[name]
    f = model.model_fields[name]
    if f.is_required():
        return "required"
    return f'"{f.default}"' if isinstance(f.default, str) else f"{f.default:g}"
