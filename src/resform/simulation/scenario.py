"""Scenarios as data: a TOML file describes one formation task completely.

A scenario holds the formation (any number of followers), the leader's trajectory,
zero or more DoS attackers, ranges, time step, episode length, spawn regions, the
neighbour-buffer size and the seed. :func:`load_scenario` validates every field with the
rules flight configs share (:mod:`resform.simulation.schema`) and raises
:class:`ScenarioError` ``FILE: scenario field 'PATH': REASON``; nothing is silently
defaulted except the fields documented as optional in ``docs/scenarios.md``. A valid file
cannot make a metric NaN or infinite: numbers are finite and bounded, durations and ranges
positive, the formation non-empty and its slots (the leader's included) at least the
collision distance apart.

All positions are in the ENU world frame (x east, y north, z up), metres.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, model_validator

from resform.simulation import schema
from resform.simulation.schema import TRAJECTORY_TYPES, UNSET, FieldError, Table

__all__ = ["TRAJECTORY_TYPES", "Attacker", "Dynamics", "Scenario", "ScenarioError", "SpawnRegion",
           "Trajectory", "load_scenario", "scenario_to_dict", "validate_scenario_dict"]
BUILTIN_MISSIONS = (
    "circle-no-attack",
    "circle",
    "z-direction",
    "x-direction",
    "square",
    "figure-eight",
    "lemniscate",
)
#: Built-in training scenarios (docs/scenarios.md).
TRAINING_SCENARIOS = ("train", "train-tilt", "train-tilt30")


class ScenarioError(ValueError):
    """A scenario file or dict is malformed; the message names the field and the reason."""


@dataclass(frozen=True)
class SpawnRegion:
    """Where an agent starts.

    ``kind="box"``: uniform in the axis-aligned box [low, high] (absolute, ENU).
    ``kind="ball"``: uniform in the ball of ``radius`` around ``center``; for followers
    ``center`` is an offset added to the follower's desired slot at the leader's start.
    """

    kind: str
    low: tuple[float, float, float] = (0.0, 0.0, 0.0)
    high: tuple[float, float, float] = (0.0, 0.0, 0.0)
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0


@dataclass(frozen=True)
class Attacker:
    """A ground DoS jammer: followers in ``targets`` within ``range`` of it lose the leader link.

    ``targets`` holds follower indices (0-based over followers, so follower F2 of the paper
    is 0) or is ``None`` for every follower. ``jitter`` is the half-extent of a uniform box
    the position is re-drawn in at every reset (0 keeps it fixed); training uses it so the
    attack is seen often (PAPER-NOTES section 1). ``target_probability``: at every reset each
    listed target is jammable in that episode with this probability (1 = always).
    """

    position: tuple[float, float, float]
    range: float
    targets: tuple[int, ...] | None
    jitter: tuple[float, float, float] = (0.0, 0.0, 0.0)
    target_probability: float = 1.0


@dataclass(frozen=True)
class Trajectory:
    """One leader trajectory; ``params`` are type specific (see ``trajectories.py``)."""

    type: str
    params: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Dynamics:
    """The drone model's parameters (see ``docs/dynamics.md``).

    Position dynamics m p'' + m g = f (eq. pos_dyn); the thrust f comes from a
    high-bandwidth inner loop tracking a velocity command with time constant ``tau``:
    p'' = clip((v_cmd - v) / tau, |.| <= accel_max). Commands are clipped per axis to
    ``v_max`` and the yaw rate to ``yaw_rate_max``.
    """

    tau: float = 0.1
    accel_max: float = 8.0
    v_max: float = 3.0
    yaw_rate_max: float = 1.5
    mass: float = 0.087


@dataclass(frozen=True)
class Scenario:
    """A complete, validated formation task. See ``docs/scenarios.md`` for each field."""

    name: str
    offsets: tuple[tuple[float, float, float], ...]
    trajectories: tuple[Trajectory, ...]
    attackers: tuple[Attacker, ...]
    comm_range: float = 0.8
    collision_distance: float = schema.COLLISION_DISTANCE
    dt: float = 0.02
    episode_steps: int = 1000
    leader_spawn: SpawnRegion = SpawnRegion("ball", center=(0.0, 4.0, 0.0), radius=0.5)
    follower_spawn: SpawnRegion = SpawnRegion("ball", radius=0.15)
    n_max: int = 6
    seed: int = 0
    reward_lambda1: float = 0.1
    reward_lambda2: float = 0.5
    leader_kp: float = 6.0
    leader_kv: float = 5.0
    dynamics: Dynamics = Dynamics()
    description: str = ""

    @property
    def n_followers(self) -> int:
        return len(self.offsets)

    @property
    def n_agents(self) -> int:
        return len(self.offsets) + 1

    def with_(self, **changes: Any) -> Scenario:
        """A copy with some fields replaced (re-validated)."""
        return validate_scenario_dict(_to_dict(replace(self, **changes)), name=self.name)


# --------------------------------------------------------------------------- validation


class _Formation(Table):
    offsets: Annotated[schema.Offsets, Field(min_length=1)]


class _Leader(Table):
    trajectory: schema.TrajectoryTable = UNSET
    trajectories: Annotated[list[schema.TrajectoryTable], Field(min_length=1)] = UNSET
    spawn: schema.SpawnTable = UNSET
    kp: schema.Positive = UNSET
    kv: schema.NonNegative = UNSET

    @model_validator(mode="after")
    def _one_source(self) -> _Leader:
        if self.has("trajectory") == self.has("trajectories"):
            raise schema.invalid("give exactly one of 'trajectory' (a table) or 'trajectories' "
                                 "(a list of tables, one drawn per episode)", ".trajectory")
        return self


class _Followers(Table):
    spawn: schema.SpawnTable = UNSET


class _Attacker(schema.AttackerTable):
    jitter: schema.NonNegativeVec3 = (0.0, 0.0, 0.0)
    target_probability: schema.Fraction = 1.0


class _Reward(Table):
    lambda1: schema.NonNegative = UNSET
    lambda2: schema.NonNegative = UNSET


class _Dynamics(Table):
    tau: schema.Positive = UNSET
    accel_max: schema.Positive = UNSET
    v_max: schema.Positive = UNSET
    yaw_rate_max: schema.Positive = UNSET
    mass: schema.Positive = UNSET


class _ScenarioFile(Table):
    name: schema.Text = UNSET
    description: schema.AnyText = ""
    seed: Annotated[schema.Integer, Field(ge=0)] = UNSET
    dt: Annotated[schema.Positive, Field(le=0.5)] = UNSET
    episode_steps: Annotated[schema.Integer, Field(ge=1)] = UNSET
    comm_range: schema.Positive = UNSET
    collision_distance: schema.Positive = UNSET
    n_max: Annotated[schema.Integer, Field(ge=1)] = UNSET
    formation: _Formation
    leader: _Leader
    followers: _Followers = _Followers()
    attackers: list[_Attacker] = []
    reward: _Reward = _Reward()
    dynamics: _Dynamics = _Dynamics()


def _spawn(t: schema.BoxSpawn | schema.BallSpawn) -> SpawnRegion:
    if isinstance(t, schema.BoxSpawn):
        return SpawnRegion("box", low=t.low, high=t.high)
    return SpawnRegion("ball", center=t.center, radius=t.radius)


def _build(raw: Any, name: str) -> Scenario:
    t = schema.parse(_ScenarioFile, raw)
    lead = t.leader
    trajs = [lead.trajectory] if lead.has("trajectory") else lead.trajectories
    attackers = tuple(
        Attacker(a.position, a.range, None if a.targets is None else tuple(sorted(set(a.targets))),
                 a.jitter, a.target_probability) for a in t.attackers)
    n_others = len(t.formation.offsets)
    scen = Scenario(
        name=t.name if t.has("name") else name,
        description=t.description,
        offsets=tuple(t.formation.offsets),
        trajectories=tuple(Trajectory(x.type, x.params()) for x in trajs),
        attackers=attackers,
        **t.given("comm_range", "collision_distance", "dt", "episode_steps", "seed"),
        n_max=t.n_max if t.has("n_max") else min(Scenario.n_max, n_others),
        **{field: _spawn(table.spawn) for field, table in (("leader_spawn", lead),
                                                            ("follower_spawn", t.followers))
           if table.has("spawn")},
        **{f"reward_{k}": v for k, v in t.reward.given().items()},
        **{f"leader_{k}": v for k, v in lead.given("kp", "kv").items()},
        dynamics=Dynamics(**t.dynamics.given()),
    )
    for k, a in enumerate(scen.attackers):
        schema.check_targets(a.targets, range(n_others), f"attackers[{k}].targets")
    if scen.dynamics.tau < scen.dt:
        raise FieldError("dynamics.tau", f"must be >= dt ({scen.dt}) for a stable velocity "
                         f"loop, got {scen.dynamics.tau}")
    if scen.n_max > n_others:
        raise FieldError("n_max", f"must be <= number of other drones ({n_others}), got "
                         f"{scen.n_max}")
    schema.check_slots(scen.offsets, scen.collision_distance)
    return scen


def validate_scenario_dict(raw: Any, *, name: str = "scenario", source: str = "") -> Scenario:
    """Validate a parsed scenario table and build a :class:`Scenario`.

    Raises:
        ScenarioError: ``[SOURCE: ]scenario field 'PATH': REASON`` for the first bad field.
    """
    where = f"{source}: " if source else ""
    if not isinstance(raw, dict):
        raise ScenarioError(f"{where}scenario: expected a table at the top level")
    try:
        return _build(raw, name)
    except FieldError as exc:
        raise ScenarioError(f"{where}scenario field '{exc.path}': {exc.reason}") from None


def _to_dict(s: Scenario) -> dict:
    """Inverse of :func:`validate_scenario_dict` (used for copies and for saving)."""

    def spawn(r: SpawnRegion) -> dict:
        if r.kind == "box":
            return {"kind": "box", "low": list(r.low), "high": list(r.high)}
        return {"kind": "ball", "center": list(r.center), "radius": r.radius}

    return {
        "name": s.name,
        "description": s.description,
        "seed": s.seed,
        "dt": s.dt,
        "episode_steps": s.episode_steps,
        "comm_range": s.comm_range,
        "collision_distance": s.collision_distance,
        "n_max": s.n_max,
        "formation": {"offsets": [list(o) for o in s.offsets]},
        "leader": {
            "trajectories": [{"type": t.type, **t.params} for t in s.trajectories],
            "spawn": spawn(s.leader_spawn),
            "kp": s.leader_kp,
            "kv": s.leader_kv,
        },
        "followers": {"spawn": spawn(s.follower_spawn)},
        "attackers": [
            {
                "position": list(a.position),
                "range": a.range,
                "targets": "all" if a.targets is None else list(a.targets),
                "jitter": list(a.jitter),
                "target_probability": a.target_probability,
            }
            for a in s.attackers
        ],
        "reward": {"lambda1": s.reward_lambda1, "lambda2": s.reward_lambda2},
        "dynamics": {k: getattr(s.dynamics, k)
                     for k in ("tau", "accel_max", "v_max", "yaw_rate_max", "mass")},
    }


def scenario_to_dict(s: Scenario) -> dict:
    """A plain dict (JSON/TOML-serialisable) that :func:`validate_scenario_dict` reads back."""
    return _to_dict(s)


def load_scenario(source: str | Path) -> Scenario:
    """Load a scenario by built-in mission name or from a TOML file path.

    Raises:
        ScenarioError: unknown name, unreadable file, TOML syntax error, or a bad field.
    """
    src = str(source)
    if src in BUILTIN_MISSIONS or src in TRAINING_SCENARIOS:
        text = resources.files("resform.simulation").joinpath(f"scenarios/{src}.toml").read_text()
        name, where = src, f"{src}.toml"
    else:
        path = Path(src)
        if not path.is_file():
            raise ScenarioError(
                f"scenario '{src}': not a built-in mission ({', '.join(BUILTIN_MISSIONS)}) "
                f"and no such file")
        text = path.read_text()
        name, where = path.stem, path.name
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario '{src}': TOML syntax error: {exc}") from exc
    return validate_scenario_dict(raw, name=name, source=where)
