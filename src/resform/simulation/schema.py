"""One set of field rules for every TOML file: scenarios and flight configs alike.

Both loaders (:mod:`resform.simulation.scenario`, :mod:`resform.deployment.flight_config`)
describe their files as pydantic v2 models built from the pieces here: numbers that are
finite and bounded, vectors, names, the leader's trajectory tables, spawn regions,
attackers and formation slots. Every table forbids unknown fields; numbers are strict (a
string or a boolean is not a number, a float is not an integer); nothing is coerced.

:func:`parse` validates a raw table and turns pydantic's first error into a
:class:`FieldError` holding the field's path (``leader.trajectories[3].side_time``) and
a reason in plain words (``must be > 0, got 0``); each loader re-raises it as its own
error class with the file name in front. Rules that tie fields together and are not local
to one table (slots against the collision distance, follower indices) raise
:class:`FieldError` directly.

Bounds keep every simulated quantity finite in float32 (``docs/scenarios.md``): every
number is finite with ``|x| <= 1e6``, and every quantity that must be positive (a length,
a duration, a period, a rate, a gain, a time step) is at least ``1e-6``, so no division
by it and no square of its inverse can overflow.
"""

from __future__ import annotations

import ipaddress
import math
from collections.abc import Sequence
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    model_validator,
)
from pydantic_core import PydanticCustomError

#: Largest magnitude of any number in a file.
MAGNITUDE = 1e6
#: Smallest value of a quantity that must be > 0.
TINY = 1e-6
#: The simulator's default collision distance (m): a pair of drones closer than this is
#: one collision. Flight configs, which have no such field, keep their slots this far apart.
COLLISION_DISTANCE = 0.15

#: A field left out of a file: the loader uses its dataclass default. (Pydantic does not
#: validate defaults, and an explicit ``None`` is rejected like any value of a wrong type.)
UNSET: Any = None


class FieldError(ValueError):
    """A bad field: ``path`` (e.g. ``attackers[0].range``) and ``reason``."""

    def __init__(self, path: str, reason: str) -> None:
        super().__init__(f"field '{path}': {reason}")
        self.path, self.reason = path, reason


def invalid(reason: str, at: str = "") -> PydanticCustomError:
    """A custom error for a validator to raise; ``at`` is appended to the field's path
    (``"[2]"``, ``".high"``)."""
    return PydanticCustomError("invalid", reason, {"at": at})


# --------------------------------------------------------------------------- values

Number = Annotated[float, Strict(), Field(allow_inf_nan=False, ge=-MAGNITUDE, le=MAGNITUDE)]
NonNegative = Annotated[Number, Field(ge=0.0)]
Positive = Annotated[Number, Field(ge=TINY)]
Fraction = Annotated[Number, Field(gt=0.0, le=1.0)]
Degrees = Annotated[Number, Field(ge=-360.0, le=360.0)]
Integer = Annotated[int, Strict(), Field(ge=-MAGNITUDE, le=MAGNITUDE)]
Flag = Annotated[bool, Strict()]
Text = Annotated[str, Strict(), Field(min_length=1)]
AnyText = Annotated[str, Strict()]


def _vector_shape(n: int) -> Any:
    def check(v: Any) -> Any:
        if not isinstance(v, list | tuple) or len(v) != n:
            shape = " [x, y, z]" if n == 3 else ""
            raise invalid(f"expected a list of {n} numbers{shape}, got {v!r}")
        return list(v)

    return BeforeValidator(check)


def _vector(n: int, item: Any) -> Any:
    return Annotated[list[item], _vector_shape(n), AfterValidator(tuple)]


Vec3 = _vector(3, Number)
NonNegativeVec3 = _vector(3, NonNegative)
PositiveVec3 = _vector(3, Positive)
Vec4 = _vector(4, Number)


def _ipv4(s: str) -> str:
    try:
        return str(ipaddress.IPv4Address(s))
    except ValueError:
        raise invalid(f"expected a dotted IPv4 address, got {s!r}") from None


IPv4 = Annotated[Text, AfterValidator(_ipv4)]
Port = Annotated[Integer, Field(ge=0, le=65535)]


def _targets(v: Any) -> Any:
    """``"all"`` (kept as ``None``) or a non-empty list of follower indices or names."""
    if v == "all":
        return None
    if not isinstance(v, list) or not v:
        raise invalid(f'expected "all" or a non-empty list of followers, got {v!r}')
    for j, t in enumerate(v):
        if isinstance(t, bool) or not isinstance(t, int | str):
            raise invalid(f"expected a follower index or name, got {t!r}", f"[{j}]")
    return v


Targets = Annotated[Any, AfterValidator(_targets)]


# --------------------------------------------------------------------------- tables


class Table(BaseModel):
    """A TOML table: unknown fields, wrong types and non-finite numbers are errors.
    Fields default to :data:`UNSET`; :meth:`given` holds those the file sets."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _known_fields(cls, data: Any) -> Any:
        if isinstance(data, dict):
            for key in data:
                if key not in cls.model_fields:
                    raise invalid(f"unknown field (allowed: {', '.join(sorted(cls.model_fields))})",
                                  f".{key}")
        return data

    def given(self, *names: str) -> dict[str, Any]:
        """The fields the file sets (of ``names``, or all), as ``{name: value}``."""
        return {k: getattr(self, k) for k in (names or type(self).model_fields)
                if k in self.model_fields_set}

    def has(self, name: str) -> bool:
        return name in self.model_fields_set


class _Shape(Table):
    tilt: Degrees = UNSET
    tilt_axis: Degrees = UNSET

    def params(self) -> dict[str, float]:
        """The shape's parameters, defaults filled in; ``tilt``/``tilt_axis`` only when set
        (an untilted trajectory reads as before tilting existed)."""
        shape = [k for k in type(self).model_fields if k != "type" and k not in TILT_PARAMS]
        return {k: getattr(self, k) for k in (*shape, *TILT_PARAMS)
                if k not in TILT_PARAMS or self.has(k)}


class Circle(_Shape):
    type: Literal["circle"]
    radius: Positive = 2.0
    omega: Positive = 1.0


class LineX(_Shape):
    type: Literal["line_x"]
    length: Positive = 4.0
    period: Positive = 8.0


class LineY(LineX):
    type: Literal["line_y"]  # type: ignore[assignment]


class LineZ(LineX):
    type: Literal["line_z"]  # type: ignore[assignment]


class Square(_Shape):
    type: Literal["square"]
    side: Positive = 3.0
    side_time: Positive = 3.0


class FigureEight(_Shape):
    type: Literal["figure_eight"]
    scale: Positive = 1.2
    omega: Positive = 1.0


class Lemniscate(FigureEight):
    type: Literal["lemniscate"]  # type: ignore[assignment]


class Hover(_Shape):
    type: Literal["hover"]


_SHAPES = (Circle, LineX, LineY, LineZ, Square, FigureEight, Lemniscate, Hover)
#: The optional rotation of every trajectory type (``resform.simulation.trajectories``).
TILT_PARAMS = ("tilt", "tilt_axis")
#: Each trajectory type's parameters and their defaults.
TRAJECTORY_PARAMS: dict[str, dict[str, float]] = {
    s.model_fields["type"].annotation.__args__[0]: {  # type: ignore[union-attr]
        k: f.default for k, f in s.model_fields.items() if k != "type" and k not in TILT_PARAMS}
    for s in _SHAPES
}
TRAJECTORY_TYPES = tuple(TRAJECTORY_PARAMS)

#: A leader trajectory table ``{ type = "...", params }``, one model per type.
TrajectoryTable = Annotated[Circle | LineX | LineY | LineZ | Square | FigureEight | Lemniscate
                            | Hover, Field(discriminator="type")]


class BoxSpawn(Table):
    kind: Literal["box"]
    low: Vec3
    high: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> BoxSpawn:
        if any(h < lo for lo, h in zip(self.low, self.high, strict=True)):
            raise invalid(f"must be >= low component-wise, got low={self.low} high={self.high}",
                          ".high")
        return self


class BallSpawn(Table):
    kind: Literal["ball"]
    center: Vec3 = (0.0, 0.0, 0.0)
    radius: NonNegative


#: A spawn region: ``{ kind = "box", low, high }`` or ``{ kind = "ball", center, radius }``.
SpawnTable = Annotated[BoxSpawn | BallSpawn, Field(discriminator="kind")]


class AttackerTable(Table):
    """A DoS jammer: followers in ``targets`` (``None``: every one) within ``range`` of
    ``position`` lose the leader link."""

    position: Vec3
    range: Positive
    targets: Targets = None  # "all"


#: Formation slots: the desired offsets p*_1i of the followers from the leader.
Offsets = list[Vec3]


def check_slots(offsets: Sequence[Sequence[float]], min_distance: float,
                path: str = "formation.offsets") -> None:
    """Every pair of slots, the leader's (the origin) included, at least ``min_distance``
    apart: two drones whose slots are closer collide at every step they hold them."""
    slots = [(0.0, 0.0, 0.0), *offsets]
    for i in range(len(slots)):
        for j in range(i + 1, len(slots)):
            d = math.dist(slots[i], slots[j])
            if d < min_distance:
                a = "the leader's slot (the origin)" if i == 0 else f"{path}[{i - 1}]"
                raise FieldError(f"{path}[{j - 1}]", f"{d:.3g} m from {a}, closer than the "
                                 f"collision distance {min_distance:g} m")


def check_targets(targets: tuple | None, allowed: Sequence[int] | Sequence[str],
                  path: str) -> None:
    """Each of an attacker's ``targets`` is one of ``allowed`` (follower indices or names)."""
    names = bool(allowed) and isinstance(allowed[0], str)
    what = "follower name" if names else "follower index"
    shown = (", ".join(map(str, allowed)) if names else f"0..{len(allowed) - 1}") if allowed \
        else "there are no followers"
    for j, t in enumerate(targets or ()):
        if isinstance(t, str) != names:
            raise FieldError(f"{path}[{j}]", f"expected a {what} ({shown}), got {t!r}")
        if t not in allowed:
            raise FieldError(f"{path}[{j}]", f"expected a {what} ({shown}), got {t!r}" if names
                             else f"{what} {t!r} out of range ({shown})")


# --------------------------------------------------------------------------- errors


def parse(table: type[Table], raw: Any, prefix: str = "") -> Any:
    """``table`` validated from ``raw``; the first error as a :class:`FieldError`."""
    try:
        return table.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        path, reason = _describe(err, raw)
        path = f"{prefix}{path}".strip(".")
        raise FieldError(path or "(top level)", reason) from None


def _path(loc: tuple, raw: Any) -> str:
    """``("leader", "trajectories", 0, "square", "side")`` -> ``leader.trajectories[0].side``
    (the union's tag, here ``square``, is not a field of the file: a union is tagged by its
    ``type``, ``kind`` or ``model`` field)."""
    out, node = "", raw
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
            node = node[part] if isinstance(node, list) and 0 <= part < len(node) else None
            continue
        if isinstance(node, dict) and part not in node and part in (
                node.get("type"), node.get("kind"), node.get("model")):
            continue
        out += f".{part}"
        node = node.get(part) if isinstance(node, dict) else None
    return out


def _describe(err: dict, raw: Any) -> tuple[str, str]:
    kind, ctx, v = err["type"], err.get("ctx") or {}, err.get("input")
    path = _path(err["loc"], raw)
    got = f"got {v!r}"
    typed = f"got {type(v).__name__} {v!r}"
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        key = str(ctx.get("discriminator", "type")).strip("'")
        if kind == "union_tag_not_found":
            return f"{path}.{key}", "missing (required)"
        return f"{path}.{key}", f"must be one of {_choices(ctx['expected_tags'])}, " \
            f"got {ctx['tag']!r}"
    if kind == "greater_than_equal" and ctx.get("ge") == TINY:
        return path, f"must be > 0 (at least {TINY:g}), {got}"
    reasons = {
        "invalid": err["msg"],
        "missing": "missing (required)",
        "extra_forbidden": "unknown field",
        "float_type": f"expected a number, {typed}",
        "int_type": f"expected an integer, {typed}",
        "bool_type": f"expected true or false, {got}",
        "string_type": f"expected a string, {typed}",
        "string_too_short": f"expected a non-empty string, {got}",
        "list_type": f"expected a list, {typed}",
        "too_short": f"expected a non-empty list, {got}",
        "finite_number": f"must be finite, {got}",
        "greater_than": f"must be > {ctx.get('gt', 0):g}, {got}",
        "greater_than_equal": f"must be >= {ctx.get('ge', 0):g}, {got}",
        "less_than": f"must be < {ctx.get('lt', 0):g}, {got}",
        "less_than_equal": f"must be <= {ctx.get('le', 0):g}, {got}",
        "literal_error": f"must be one of {_choices(ctx.get('expected', ''))}, {got}",
        "model_type": f"expected a table, got {type(v).__name__}",
        "model_attributes_type": f"expected a table, got {type(v).__name__}",
        "dict_type": f"expected a table, got {type(v).__name__}",
    }
    return path + str(ctx.get("at", "")), reasons.get(kind, err["msg"])


def _choices(expected: Any) -> str:
    """Pydantic's ``"'a', 'b' or 'c'"`` as ``a, b, c``."""
    return ", ".join(c.strip().strip("'") for c in str(expected).replace(" or ", ",").split(","))
