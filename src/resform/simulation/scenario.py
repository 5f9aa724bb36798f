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
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from resform.simulation import formations, schema
from resform.simulation.schema import TRAJECTORY_TYPES, UNSET, FieldError, Table

__all__ = ["TRAJECTORY_TYPES", "Actuation", "Attacker", "Bursts", "Duty", "Dynamics", "LinkLoss",
           "Scenario", "ScenarioError", "Sensing", "SpawnRegion", "Trajectory", "load_scenario",
           "scenario_to_dict", "validate_scenario_dict", "VALIDATION_SCENARIOS",
           "VALIDATION_EXTENSION", "VALIDATION_RATE_LIMIT"]
BUILTIN_MISSIONS = (
    "circle-no-attack",
    "circle",
    "z-direction",
    "x-direction",
    "square",
    "figure-eight",
    "lemniscate",
)
#: The drone models (docs/dynamics.md) and the quadrotor's parameter presets.
DYNAMICS_MODELS = ("point-mass", "quadrotor")
QUADROTOR_PRESETS = ("tello", "crazyflie")
#: Largest measurement or command delay, in steps (a ring buffer of this many states).
MAX_DELAY_STEPS = 100
#: Built-in training scenarios (docs/scenarios.md).
TRAINING_SCENARIOS = ("train", "train-tilt", "train-tilt30", "train-blackout")
#: The validation set (scripts/make_validation_set.py): what selection is scored on, never
#: the seven missions (docs/scenarios.md, "Validation scenarios").
VALIDATION_SCENARIOS = tuple(f"val-{k:02d}" for k in range(12))
#: Its off-paper extension (issue 14): the edge of sensing, delays and the quadrotor, where
#: the learning-free laws differ (``scripts/law_validation.py`` scores them on both sets;
#: ``resform compare`` selects on the twelve alone, so that its reports stay comparable).
VALIDATION_EXTENSION = tuple(f"valx-{k:02d}" for k in range(24))
#: Validation under a command rate limit (scripts/make_validation_set.py --rate-limit), for
#: the learning-free laws' gains there (issue 14; docs/design.md, "The rate limit").
VALIDATION_RATE_LIMIT = tuple(f"valr-{k:02d}" for k in range(6))
#: The randomised training scenarios (scripts/make_dr_pool.py), members of ``train-dr``.
DR_SCENARIOS = tuple(f"dr-{k:02d}" for k in range(16))
#: Built-in training pools (``scenarios/pools/``): several scenarios trained on in turn
#: (:func:`load_training_pool`, docs/scenarios.md "Training pools").
TRAINING_POOLS = ("train-dr",)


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


Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Duty:
    """A deterministic on/off cycle: on for ``on`` x ``period`` seconds of every ``period``,
    shifted by ``phase`` seconds."""

    period: float
    on: float
    phase: float = 0.0


@dataclass(frozen=True)
class Bursts:
    """Random on/off bursts: a two-state Markov chain with mean dwell times (s) ``mean_on``
    and ``mean_off`` (per-step switch probabilities dt / mean)."""

    mean_on: float
    mean_off: float


@dataclass(frozen=True)
class Attacker:
    """A ground attacker near the formation (``docs/scenarios.md``, "Attack models").

    ``kind="dos"`` (the paper's jammer): followers in ``targets`` within ``range`` lose the
    leader link (eq. "dos"). ``kind="spoof"`` (false-data injection): their leader link stays
    up but delivers the leader's state plus ``bias`` + ``bias_rate`` x (t - start) on the
    position and ``velocity_bias`` on the velocity, or, with ``replay_delay`` > 0, the
    leader's state of ``replay_delay`` seconds earlier.

    ``targets`` holds follower indices (0-based over followers, so follower F2 of the paper
    is 0) or is ``None`` for every follower. ``jitter`` is the half-extent of a uniform box
    the position is re-drawn in at every reset (0 keeps it fixed); training uses it so the
    attack is seen often (PAPER-NOTES section 1). ``target_probability``: at every reset each
    listed target is attackable in that episode with this probability (1 = always).
    ``trajectory``: the attacker moves along this path (relative to ``position``, a leader
    trajectory type). It acts from ``start`` to ``stop`` seconds (``None``: to the end),
    and, within that window, only in the on-phases of ``duty`` or ``bursts`` when given.
    ``jam_messages``: it also cuts follower-to-follower messages in its range (for
    controllers that use them; neighbour sensing is never jammed).
    """

    position: Vec3
    range: float
    targets: tuple[int, ...] | None
    jitter: Vec3 = ZERO3
    target_probability: float = 1.0
    kind: str = "dos"
    trajectory: Trajectory | None = None
    start: float = 0.0
    stop: float | None = None
    duty: Duty | None = None
    bursts: Bursts | None = None
    jam_messages: bool = False
    bias: Vec3 = ZERO3
    bias_rate: Vec3 = ZERO3
    velocity_bias: Vec3 = ZERO3
    replay_delay: float = 0.0


@dataclass(frozen=True)
class LinkLoss:
    """Random loss of each follower's leader packets, independently per follower and step.

    ``model="bernoulli"``: lost with probability ``loss_good`` every step. ``model=
    "gilbert-elliott"``: a two-state chain per follower, good -> bad with probability
    ``p_enter_bad`` per step, bad -> good with ``p_leave_bad``; a packet is lost with
    probability ``loss_good`` in the good state and ``loss_bad`` in the bad one.
    """

    model: str = "bernoulli"
    loss_good: float = 0.0
    loss_bad: float = 1.0
    p_enter_bad: float = 0.0
    p_leave_bad: float = 1.0


@dataclass(frozen=True)
class Sensing:
    """Measurement imperfections: Gaussian noise (sigma) on every measured position (m)
    and velocity (m/s), and a delay in steps of everything a follower measures."""

    position_noise: float = 0.0
    velocity_noise: float = 0.0
    delay: int = 0


@dataclass(frozen=True)
class Actuation:
    """Command imperfections: a delay in steps before a command acts, and a rate limit on
    the velocity command (m/s^2, per axis; ``None``: none)."""

    delay: int = 0
    rate_limit: float | None = None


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

    ``model="quadrotor"``: a rigid-body quadrotor with a cascaded velocity -> attitude ->
    rate controller (``resform.simulation.quadrotor``) with the ``preset`` drone's
    parameters ("tello" or "crazyflie"), taking the same commands.
    """

    tau: float = 0.1
    accel_max: float = 8.0
    v_max: float = 3.0
    yaw_rate_max: float = 1.5
    mass: float = 0.087
    model: str = "point-mass"
    preset: str = "tello"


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
    link_loss: LinkLoss | None = None
    sensing: Sensing = Sensing()
    actuation: Actuation = Actuation()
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
    offsets: Annotated[schema.Offsets, Field(min_length=1)] = UNSET
    shape: formations.FormationShape = UNSET

    @model_validator(mode="after")
    def _one_source(self) -> _Formation:
        if self.has("offsets") == self.has("shape"):
            raise schema.invalid("give exactly one of 'offsets' (a list of slots) or 'shape' "
                                 "(a parametric formation, docs/scenarios.md)", ".offsets")
        return self

    def slots(self) -> tuple[tuple[float, float, float], ...]:
        return tuple(self.shape.offsets()) if self.has("shape") else tuple(self.offsets)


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


class _Duty(Table):
    period: schema.Positive
    on: schema.Fraction
    phase: schema.NonNegative = 0.0


class _Bursts(Table):
    mean_on: schema.Positive
    mean_off: schema.Positive


#: Fields that only a spoofing attacker takes.
SPOOF_FIELDS = ("bias", "bias_rate", "velocity_bias", "replay_delay")


class _Attacker(schema.AttackerTable):
    kind: Literal["dos", "spoof"] = "dos"
    jitter: schema.NonNegativeVec3 = ZERO3
    target_probability: schema.Fraction = 1.0
    trajectory: schema.TrajectoryTable = UNSET
    start: schema.NonNegative = 0.0
    stop: schema.Positive = UNSET
    duty: _Duty = UNSET
    bursts: _Bursts = UNSET
    jam_messages: schema.Flag = False
    bias: schema.Vec3 = ZERO3
    bias_rate: schema.Vec3 = ZERO3
    velocity_bias: schema.Vec3 = ZERO3
    replay_delay: schema.NonNegative = 0.0

    @model_validator(mode="after")
    def _consistent(self) -> _Attacker:
        if self.has("duty") and self.has("bursts"):
            raise schema.invalid("give at most one of 'duty' (a fixed cycle) or 'bursts' "
                                 "(random)", ".bursts")
        if self.has("stop") and self.stop <= self.start:
            raise schema.invalid(f"must be > start ({self.start}), got {self.stop}", ".stop")
        if self.kind == "dos":
            for f in SPOOF_FIELDS:
                if self.has(f):
                    raise schema.invalid('only a spoofing attacker (kind = "spoof") takes '
                                         "this field", f".{f}")
        elif not any(self.has(f) for f in SPOOF_FIELDS):
            raise schema.invalid("a spoofing attacker needs at least one of "
                                 f"{', '.join(SPOOF_FIELDS)}", ".kind")
        return self


class _Bernoulli(Table):
    model: Literal["bernoulli"]
    p: schema.Fraction


class _GilbertElliott(Table):
    model: Literal["gilbert-elliott"]
    p_enter_bad: schema.Fraction
    p_leave_bad: schema.Fraction
    loss_good: Annotated[schema.Number, Field(ge=0.0, le=1.0)] = 0.0
    loss_bad: schema.Fraction = 1.0


_LinkLossTable = Annotated[_Bernoulli | _GilbertElliott, Field(discriminator="model")]


class _Sensing(Table):
    position_noise: schema.NonNegative = 0.0
    velocity_noise: schema.NonNegative = 0.0
    delay: Annotated[schema.Integer, Field(ge=0, le=MAX_DELAY_STEPS)] = 0


class _Actuation(Table):
    delay: Annotated[schema.Integer, Field(ge=0, le=MAX_DELAY_STEPS)] = 0
    rate_limit: schema.Positive = UNSET


class _Reward(Table):
    lambda1: schema.NonNegative = UNSET
    lambda2: schema.NonNegative = UNSET


class _Dynamics(Table):
    model: Literal[DYNAMICS_MODELS] = UNSET
    preset: Literal[QUADROTOR_PRESETS] = UNSET
    tau: schema.Positive = UNSET
    accel_max: schema.Positive = UNSET
    v_max: schema.Positive = UNSET
    yaw_rate_max: schema.Positive = UNSET
    mass: schema.Positive = UNSET

    @model_validator(mode="after")
    def _preset_needs_quadrotor(self) -> _Dynamics:
        if self.has("preset") and self.model != "quadrotor":
            raise schema.invalid('only the quadrotor model (model = "quadrotor") takes a '
                                 "preset", ".preset")
        return self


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
    link_loss: _LinkLossTable = UNSET
    sensing: _Sensing = _Sensing()
    actuation: _Actuation = _Actuation()


def _spawn(t: schema.BoxSpawn | schema.BallSpawn) -> SpawnRegion:
    if isinstance(t, schema.BoxSpawn):
        return SpawnRegion("box", low=t.low, high=t.high)
    return SpawnRegion("ball", center=t.center, radius=t.radius)


def _attacker(a: _Attacker) -> Attacker:
    return Attacker(
        a.position, a.range, None if a.targets is None else tuple(sorted(set(a.targets))),
        a.jitter, a.target_probability, kind=a.kind,
        trajectory=Trajectory(a.trajectory.type, a.trajectory.params())
        if a.has("trajectory") else None,
        start=a.start, stop=a.stop if a.has("stop") else None,
        duty=Duty(a.duty.period, a.duty.on, a.duty.phase) if a.has("duty") else None,
        bursts=Bursts(a.bursts.mean_on, a.bursts.mean_off) if a.has("bursts") else None,
        jam_messages=a.jam_messages, bias=a.bias, bias_rate=a.bias_rate,
        velocity_bias=a.velocity_bias, replay_delay=a.replay_delay)


def _link_loss(t: _Bernoulli | _GilbertElliott) -> LinkLoss:
    if isinstance(t, _Bernoulli):
        return LinkLoss("bernoulli", loss_good=t.p)
    return LinkLoss("gilbert-elliott", t.loss_good, t.loss_bad, t.p_enter_bad, t.p_leave_bad)


def _build(raw: Any, name: str) -> Scenario:
    t = schema.parse(_ScenarioFile, raw)
    lead = t.leader
    trajs = [lead.trajectory] if lead.has("trajectory") else lead.trajectories
    attackers = tuple(_attacker(a) for a in t.attackers)
    slots = t.formation.slots()
    n_others = len(slots)
    scen = Scenario(
        name=t.name if t.has("name") else name,
        description=t.description,
        offsets=slots,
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
        link_loss=_link_loss(t.link_loss) if t.has("link_loss") else None,
        sensing=Sensing(**t.sensing.given()),
        actuation=Actuation(**t.actuation.given()),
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
    for k, a in enumerate(scen.attackers):  # times are counted in whole steps
        if a.replay_delay and round(a.replay_delay / scen.dt) == 0:
            raise FieldError(f"attackers[{k}].replay_delay", f"{a.replay_delay} s rounds to "
                             f"no replay at dt = {scen.dt}; use 0 or at least dt / 2")
        if a.stop is not None and round(a.stop / scen.dt) <= round(a.start / scen.dt):
            raise FieldError(f"attackers[{k}].stop", f"{a.stop} s rounds to an empty window "
                             f"after start = {a.start} s at dt = {scen.dt}")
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
        "attackers": [_attacker_dict(a) for a in s.attackers],
        "reward": {"lambda1": s.reward_lambda1, "lambda2": s.reward_lambda2},
        "dynamics": {k: getattr(s.dynamics, k)
                     for k in ("tau", "accel_max", "v_max", "yaw_rate_max", "mass")}
        | _changed(s.dynamics, Dynamics(), ("model", "preset")),
        "sensing": _changed(s.sensing, Sensing()),
        "actuation": _changed(s.actuation, Actuation()),
    } | ({"link_loss": _link_loss_dict(s.link_loss)} if s.link_loss else {})


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, Trajectory):
        return {"type": v.type, **v.params}
    if isinstance(v, Duty | Bursts):
        return {k: getattr(v, k) for k in v.__dataclass_fields__}
    return v


def _changed(obj: Any, default: Any, names: tuple[str, ...] = ()) -> dict:
    """The fields of a dataclass that differ from ``default`` (so that a scenario without
    the later sections reads as it did before they existed)."""
    return {k: _plain(getattr(obj, k)) for k in names or obj.__dataclass_fields__
            if getattr(obj, k) != getattr(default, k)}


def _attacker_dict(a: Attacker) -> dict:
    base = Attacker(a.position, a.range, a.targets)
    return {"position": list(a.position), "range": a.range,
            "targets": "all" if a.targets is None else list(a.targets),
            "jitter": list(a.jitter), "target_probability": a.target_probability,
            } | _changed(a, base, ("kind", "trajectory", "start", "stop", "duty", "bursts",
                                   "jam_messages", *SPOOF_FIELDS)) | (
        # a spoofer whose only field is a zero bias still has to say it spoofs something
        {"bias": list(a.bias)} if a.kind == "spoof" and all(
            getattr(a, f) == getattr(base, f) for f in SPOOF_FIELDS) else {})


def _link_loss_dict(x: LinkLoss) -> dict:
    if x.model == "bernoulli":
        return {"model": "bernoulli", "p": x.loss_good}
    return {"model": x.model, "p_enter_bad": x.p_enter_bad, "p_leave_bad": x.p_leave_bad,
            "loss_good": x.loss_good, "loss_bad": x.loss_bad}


def scenario_to_dict(s: Scenario) -> dict:
    """A plain dict (JSON/TOML-serialisable) that :func:`validate_scenario_dict` reads back."""
    return _to_dict(s)


def _builtin_folder(name: str) -> str | None:
    """The folder under ``scenarios/`` that holds built-in scenario ``name`` ("" for the
    top level), or ``None`` when ``name`` is not built in."""
    if name in VALIDATION_SCENARIOS or name in VALIDATION_EXTENSION \
            or name in VALIDATION_RATE_LIMIT:
        return "validation/"
    if name in DR_SCENARIOS:
        return "train-dr/"
    if name in BUILTIN_MISSIONS or name in TRAINING_SCENARIOS:
        return ""
    return None


def load_scenario(source: str | Path) -> Scenario:
    """Load a scenario by built-in mission name or from a TOML file path.

    Raises:
        ScenarioError: unknown name, unreadable file, TOML syntax error, or a bad field.
    """
    src = str(source)
    sub = _builtin_folder(src)
    if sub is not None:
        text = resources.files("resform.simulation").joinpath(
            f"scenarios/{sub}{src}.toml").read_text()
        name, where = src, f"{src}.toml"
    else:
        path = Path(src)
        if not path.is_file():
            raise ScenarioError(
                f"scenario '{src}': not a built-in mission ({', '.join(BUILTIN_MISSIONS)}) "
                f"and no such file")
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise ScenarioError(f"scenario '{src}': not a UTF-8 text file ({exc})") from None
        name, where = path.stem, path.name
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario '{src}': TOML syntax error: {exc}") from exc
    return validate_scenario_dict(raw, name=name, source=where)


def load_training_pool(source: str | Path) -> list[Scenario]:
    """The scenarios a trainer trains on, in turn: a built-in pool name
    (``TRAINING_POOLS``), a pool file (TOML with ``members``, a list of built-in scenario
    names or scenario files relative to the pool file, and optional ``name`` and
    ``description``), or else one scenario (:func:`load_scenario`): a list of one.

    Raises:
        ScenarioError: a bad pool file (the field named), or a bad member scenario.
    """
    src = str(source)
    if src in TRAINING_POOLS:
        text = resources.files("resform.simulation").joinpath(
            f"scenarios/pools/{src}.toml").read_text()
        base: Path | None = None
    else:
        path = Path(src)
        if not path.is_file() or path.suffix != ".toml":
            return [load_scenario(src)]
        text = path.read_text()
        base = path.parent
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError:  # the scenario loader names the syntax error
        return [load_scenario(src)]
    if "members" not in raw:
        return [load_scenario(src)]
    unknown = sorted(set(raw) - {"name", "description", "members"})
    if unknown:
        raise ScenarioError(f"pool '{src}': pool field '{unknown[0]}': unknown field "
                            "(a pool holds name, description and members)")
    members = raw["members"]
    if (not isinstance(members, list) or not members
            or not all(isinstance(m, str) and m for m in members)):
        raise ScenarioError(f"pool '{src}': pool field 'members': must be a non-empty list "
                            "of scenario names or files")
    out = []
    for m in members:
        builtin = _builtin_folder(m) is not None
        out.append(load_scenario(m if builtin or base is None else base / m))
    dts = {sc.dt for sc in out}
    if len(dts) > 1:
        raise ScenarioError(f"pool '{src}': pool field 'members': every member needs the "
                            f"same dt (decisions are held a fixed number of steps), got "
                            f"{sorted(dts)}")
    return out
