"""Scenarios as data: a TOML file describes one formation task completely.

A scenario holds the formation (any number of followers), the leader's trajectory,
zero or more DoS attackers, ranges, time step, episode length, spawn regions, the
neighbour-buffer size and the seed. :func:`load_scenario` validates every field and
raises :class:`ScenarioError` naming the field and the reason; nothing is silently
defaulted except the fields documented as optional in ``docs/scenarios.md``.

All positions are in the ENU world frame (x east, y north, z up), metres.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, NoReturn

from resform.simulation import fields

TRAJECTORY_TYPES = ("circle", "line_x", "line_y", "line_z", "square", "figure_eight", "lemniscate",
                    "hover")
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
    collision_distance: float = 0.15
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


def _fail(path: str, reason: str) -> NoReturn:
    raise ScenarioError(f"scenario field '{path}': {reason}")


def _number(d: dict, key: str, path: str, *, default: Any = ..., positive: bool = False,
            nonneg: bool = False) -> float:
    return fields.number(_fail, d, key, path, default, positive=positive, nonneg=nonneg)


def _integer(d: dict, key: str, path: str, *, default: Any = ..., minimum: int = 0) -> int:
    return fields.integer(_fail, d, key, path, default, minimum=minimum)


def _vec3(v: Any, path: str, *, nonneg: bool = False) -> tuple[float, float, float]:
    x, y, z = fields.vector(_fail, v, path, 3, nonneg=nonneg)
    return (x, y, z)


def _table(d: dict, key: str, path: str, *, required: bool = True) -> dict | None:
    if key not in d:
        if required:
            _fail(f"{path}{key}", "missing (required)")
        return None
    v = d[key]
    if not isinstance(v, dict):
        _fail(f"{path}{key}", f"expected a table, got {type(v).__name__}")
    return v


def _check_keys(d: dict, allowed: set[str], path: str) -> None:
    fields.check_keys(_fail, d, allowed, path)


def _spawn(d: dict | None, path: str, default: SpawnRegion) -> SpawnRegion:
    if d is None:
        return default
    _check_keys(d, {"kind", "low", "high", "center", "radius"}, path)
    kind = d.get("kind")
    if kind == "box":
        for k in ("low", "high"):
            if k not in d:
                _fail(f"{path}{k}", "missing (required for kind = 'box')")
        low, high = _vec3(d["low"], f"{path}low"), _vec3(d["high"], f"{path}high")
        if any(h < lo for lo, h in zip(low, high, strict=True)):
            _fail(f"{path}high", f"must be >= low component-wise, got low={low} high={high}")
        return SpawnRegion("box", low=low, high=high)
    if kind == "ball":
        center = _vec3(d.get("center", [0.0, 0.0, 0.0]), f"{path}center")
        radius = _number(d, "radius", path, nonneg=True)
        return SpawnRegion("ball", center=center, radius=radius)
    _fail(f"{path}kind", f"must be 'box' or 'ball', got {kind!r}")
    raise AssertionError  # unreachable


def _trajectory(d: Any, path: str) -> Trajectory:
    from resform.simulation.trajectories import TILT_PARAMS, TRAJECTORY_PARAMS

    if not isinstance(d, dict):
        _fail(path, f"expected a table, got {type(d).__name__}")
    ttype = d.get("type")
    if ttype not in TRAJECTORY_TYPES:
        _fail(f"{path}.type", f"must be one of {', '.join(TRAJECTORY_TYPES)}, got {ttype!r}")
    defaults = TRAJECTORY_PARAMS[ttype]
    _check_keys(d, {"type", *defaults, *TILT_PARAMS}, f"{path}.")
    params = {}
    for key, dflt in defaults.items():
        params[key] = _number(d, key, f"{path}.", default=dflt)
    for key in TILT_PARAMS:  # kept only when given, so untilted scenarios read as before
        if key in d:
            params[key] = _number(d, key, f"{path}.")
            if not -360.0 <= params[key] <= 360.0:
                _fail(f"{path}.{key}", f"must be in [-360, 360] degrees, got {params[key]!r}")
    for key in ("radius", "side", "length", "scale", "period", "speed", "omega"):
        if key in params and params[key] <= 0:
            _fail(f"{path}.{key}", f"must be > 0, got {params[key]!r}")
    return Trajectory(ttype, params)


_TOP_KEYS = {
    "name", "description", "seed", "dt", "episode_steps", "comm_range", "collision_distance",
    "n_max", "formation", "leader", "followers", "attackers", "reward", "dynamics",
}


def validate_scenario_dict(raw: dict, *, name: str = "scenario") -> Scenario:
    """Validate a parsed scenario table and build a :class:`Scenario`.

    Raises:
        ScenarioError: naming the first bad field and why it is bad.
    """
    if not isinstance(raw, dict):
        raise ScenarioError("scenario: expected a table at the top level")
    _check_keys(raw, _TOP_KEYS, "")
    sname = raw.get("name", name)
    if not isinstance(sname, str) or not sname:
        _fail("name", f"expected a non-empty string, got {sname!r}")
    desc = raw.get("description", "")
    if not isinstance(desc, str):
        _fail("description", "expected a string")

    formation = _table(raw, "formation", "")
    _check_keys(formation, {"offsets"}, "formation.")
    offs = formation.get("offsets")
    if offs is None:
        _fail("formation.offsets", "missing (required)")
    if not isinstance(offs, list) or len(offs) == 0:
        _fail("formation.offsets", f"expected a non-empty list of [x, y, z] offsets, got {offs!r}")
    offsets = tuple(_vec3(o, f"formation.offsets[{k}]") for k, o in enumerate(offs))

    leader = _table(raw, "leader", "")
    _check_keys(leader, {"trajectory", "trajectories", "spawn", "kp", "kv"}, "leader.")
    if ("trajectory" in leader) == ("trajectories" in leader):
        _fail("leader.trajectory", "give exactly one of 'trajectory' (a table) or "
              "'trajectories' (a list of tables, one drawn per episode)")
    if "trajectory" in leader:
        trajs = (_trajectory(leader["trajectory"], "leader.trajectory"),)
    else:
        tl = leader["trajectories"]
        if not isinstance(tl, list) or not tl:
            _fail("leader.trajectories", "expected a non-empty list of trajectory tables")
        trajs = tuple(_trajectory(t, f"leader.trajectories[{k}]") for k, t in enumerate(tl))
    leader_spawn = _spawn(_table(leader, "spawn", "leader.", required=False), "leader.spawn.",
                          Scenario.leader_spawn)
    leader_kp = _number(leader, "kp", "leader.", default=Scenario.leader_kp, positive=True)
    leader_kv = _number(leader, "kv", "leader.", default=Scenario.leader_kv, nonneg=True)

    followers = _table(raw, "followers", "", required=False) or {}
    _check_keys(followers, {"spawn"}, "followers.")
    follower_spawn = _spawn(_table(followers, "spawn", "followers.", required=False),
                            "followers.spawn.", Scenario.follower_spawn)

    att_raw = raw.get("attackers", [])
    if not isinstance(att_raw, list):
        _fail("attackers", f"expected a list of attacker tables, got {type(att_raw).__name__}")
    attackers = []
    for k, a in enumerate(att_raw):
        p = f"attackers[{k}]."
        if not isinstance(a, dict):
            _fail(f"attackers[{k}]", "expected a table")
        _check_keys(a, {"position", "range", "targets", "jitter", "target_probability"}, p)
        if "position" not in a:
            _fail(f"{p}position", "missing (required)")
        pos = _vec3(a["position"], f"{p}position")
        rng = _number(a, "range", p, positive=True)
        tg = a.get("targets", "all")
        if tg == "all":
            targets = None
        elif isinstance(tg, list) and tg:
            for j, t in enumerate(tg):
                if isinstance(t, bool) or not isinstance(t, int):
                    _fail(f"{p}targets[{j}]", f"expected a follower index, got {t!r}")
                if not 0 <= t < len(offsets):
                    _fail(f"{p}targets[{j}]",
                          f"follower index {t} out of range 0..{len(offsets) - 1}")
            targets = tuple(sorted(set(tg)))
        else:
            _fail(f"{p}targets", f"expected \"all\" or a non-empty list of follower indices, "
                  f"got {tg!r}")
        jitter = _vec3(a.get("jitter", [0.0, 0.0, 0.0]), f"{p}jitter", nonneg=True)
        prob = _number(a, "target_probability", p, default=1.0, positive=True)
        if prob > 1.0:
            _fail(f"{p}target_probability", f"must be <= 1, got {prob}")
        attackers.append(Attacker(pos, rng, targets, jitter, prob))

    reward = _table(raw, "reward", "", required=False) or {}
    _check_keys(reward, {"lambda1", "lambda2"}, "reward.")

    dyn = _table(raw, "dynamics", "", required=False) or {}
    _check_keys(dyn, {"tau", "accel_max", "v_max", "yaw_rate_max", "mass"}, "dynamics.")
    dynamics = Dynamics(**{
        k: _number(dyn, k, "dynamics.", default=getattr(Dynamics, k), positive=True)
        for k in ("tau", "accel_max", "v_max", "yaw_rate_max", "mass")
    })

    n_agents = len(offsets) + 1
    scen = Scenario(
        name=sname,
        description=desc,
        offsets=offsets,
        trajectories=trajs,
        attackers=tuple(attackers),
        comm_range=_number(raw, "comm_range", "", default=Scenario.comm_range, positive=True),
        collision_distance=_number(raw, "collision_distance", "",
                                   default=Scenario.collision_distance, positive=True),
        dt=_number(raw, "dt", "", default=Scenario.dt, positive=True),
        episode_steps=_integer(raw, "episode_steps", "", default=Scenario.episode_steps,
                               minimum=1),
        leader_spawn=leader_spawn,
        follower_spawn=follower_spawn,
        n_max=_integer(raw, "n_max", "", default=min(Scenario.n_max, n_agents - 1), minimum=1),
        seed=_integer(raw, "seed", "", default=0, minimum=0),
        reward_lambda1=_number(reward, "lambda1", "reward.", default=0.1, nonneg=True),
        reward_lambda2=_number(reward, "lambda2", "reward.", default=0.5, nonneg=True),
        leader_kp=leader_kp,
        leader_kv=leader_kv,
        dynamics=dynamics,
    )
    if scen.dt > 0.5:
        _fail("dt", f"must be <= 0.5 s for a stable integration, got {scen.dt}")
    if scen.dynamics.tau < scen.dt:
        _fail("dynamics.tau", f"must be >= dt ({scen.dt}) for a stable velocity loop, "
              f"got {scen.dynamics.tau}")
    if scen.n_max > n_agents - 1:
        _fail("n_max", f"must be <= number of other drones ({n_agents - 1}), got {scen.n_max}")
    return scen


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
        name = src
    else:
        path = Path(src)
        if not path.is_file():
            raise ScenarioError(
                f"scenario '{src}': not a built-in mission ({', '.join(BUILTIN_MISSIONS)}) "
                f"and no such file")
        text = path.read_text()
        name = path.stem
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario '{src}': TOML syntax error: {exc}") from exc
    return validate_scenario_dict(raw, name=name)
