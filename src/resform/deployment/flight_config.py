"""The ``resform fly --config flight.toml`` file: one real (or fake) formation flight.

:func:`load_flight_config` reads a TOML file (or a shipped config by name, e.g.
``paper_flight``) and :func:`validate_flight_dict` checks every field with the rules that
scenario files use too (:mod:`resform.simulation.schema`: bounded finite numbers, the
trajectory tables, attackers, formation slots at least the collision distance apart); a bad
field raises :class:`FlightConfigError` ``FILE: flight config field 'PATH': REASON``.
Every field and its default is listed in ``docs/flight.md``;
``deployment/scenarios/paper_flight.toml`` is the annotated example (the paper's five-Tello
flight, section IV.E).

All positions are ENU world-frame metres (x east, y north, z up), as the motion-capture
source delivers them after its axis conversion; times in seconds, speeds in m/s.

Drones: exactly one ``role = "leader"`` (``order = 0``) and ``F >= 1`` followers with
``order`` 1..F; follower ``order = k`` holds ``formation.offsets[k - 1]`` (its desired
offset p*_1i from the leader). Attack ``targets`` name followers (``"all"``: every one).
"""

from __future__ import annotations

import copy
import ipaddress
import math
import string
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

from pydantic import AfterValidator, Field

from resform.deployment.links import URI_SCHEMES, is_crazyflie_uri
from resform.simulation import schema
from resform.simulation.scenario import Trajectory
from resform.simulation.schema import UNSET, FieldError, Table

__all__ = [
    "AttackerConfig",
    "DroneConfig",
    "FlightConfig",
    "FlightConfigError",
    "LimitsConfig",
    "MocapConfig",
    "PolicyConfig",
    "TelloConfig",
    "flight_config_dict",
    "load_flight_config",
    "shipped_flight_configs",
    "validate_flight_dict",
]

Link = Literal["tello", "fake_tello", "crazyflie"]
Role = Literal["leader", "follower"]
LINK_TYPES: tuple[str, ...] = get_args(Link)


class FlightConfigError(ValueError):
    """A flight config is malformed; the message names the field and the reason."""


# --------------------------------------------------------------------------------------------
# dataclasses
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DroneConfig:
    """One vehicle. ``rc_gain`` / ``yaw_gain`` / ``vz_gain`` override ``[tello]`` per drone
    (calibrate each Tello). ``start`` is the spawn pose ``(x, y, z, yaw)`` of a
    ``fake_tello`` (simulated hardware on loopback); ignored for a real one. A
    ``crazyflie`` is addressed by its cflib ``uri`` (``radio://0/80/2M/E7E7E7E7E7``); its
    ``ip`` is optional and unused (``""`` when not given), as are ``port`` and the rc gains."""

    name: str
    role: str
    order: int
    link: str
    ip: str
    rigid_body: str
    port: int = 8889
    rigid_body_id: int | None = None
    rc_gain: float | None = None
    yaw_gain: float | None = None
    vz_gain: float | None = None
    start: tuple[float, float, float, float] | None = None
    uri: str | None = None


@dataclass(frozen=True)
class AttackerConfig:
    """A virtual DoS jammer: a follower in ``targets`` (names; None = all) within ``range``
    of ``position`` loses the leader link (the observation's eq. "dos")."""

    position: tuple[float, float, float]
    range: float
    targets: tuple[str, ...] | None = None


@dataclass(frozen=True)
class PolicyConfig:
    """``source``: a shipped policy name (gat | gat-dr | ...), a policy or run directory, an
    ``.onnx`` file, or a learning-free law of :data:`resform.control.laws.LAWS`
    (``relay-judge`` | ``relay-reach`` | ``relay-keep`` | ``relay-ahead`` | ``relay-sensed`` |
    ``relay-reference`` | ``relay-displacement`` | ``pred-displacement`` | ``displacement``).
    ``velocity``: what the observation's velocities are, ``"mocap"`` (filtered finite
    differences of the poses) or ``"command"`` (the last world velocity command, as the
    paper's real flight did).
    ``hold_ticks``: run the policy every k-th tick and hold its action in between (1:
    every tick)."""

    source: str = "gat"
    dual_mode: bool = True
    velocity: str = "mocap"
    hold_ticks: int = 1
    onnx_cache: str | None = None


@dataclass(frozen=True)
class LimitsConfig:
    """Safety limits (``docs/flight.md``, "Safety")."""

    v_max: tuple[float, float, float] = (1.0, 1.0, 0.6)
    yaw_rate_max: float = 0.6
    geofence_low: tuple[float, float, float] = (-3.0, -2.0, -0.5)
    geofence_high: tuple[float, float, float] = (3.0, 5.0, 2.5)
    mocap_timeout: float = 0.2
    link_timeout: float = 0.5
    hover_then_land_after: float = 2.0
    battery_min: int = 30
    battery_land: int = 10
    takeoff_height: float = 1.0
    hover_settle_s: float = 2.0
    connect_timeout: float = 5.0
    land_timeout: float = 15.0


@dataclass(frozen=True)
class ControlConfig:
    """Gains of the non-learned parts: the leader's tracking law ``v = v*_1 + leader_kp
    (p*_1 - p_1)``, position hold ``v = hold_kp (p_hold - p)``, heading hold ``yaw_rate =
    -yaw_kp wrap(yaw - yaw_hold)`` and the velocity estimate's low-pass time constant.
    ``law_tau``: the drones' velocity-loop time constant (s) a learning-free law assumes
    (``policy.source`` a law), and the law constant of an ONNX policy with a ``law`` input
    (trained with ``law_per_scenario``); 0.1 s is the simulator's point mass.
    ``law_latency``: the time (s) from a motion-capture frame to the drones acting on the
    command made from it; ``relay-ahead`` and the keeping laws (``relay-keep``, ``-reach``,
    ``-judge``) predict that far ahead (rounded to control ticks,
    :func:`resform.control.laws.predict_ahead`), as does the law part of an ONNX policy on
    ``relay-sensed``'s law (``gat-dr``,
    :func:`resform.deployment.formation.flies_relay_sensed_law`); every other policy
    ignores it. ``law_gain_tau``: the time constant (s) the critically damped laws
    (``relay-reference`` and the laws built on it) make their gains for, when not
    ``law_tau`` (``None``, the default): the simulator's relay laws on the rigid-body
    quadrotor take 0.35 of its velocity loop's time constant
    (``resform.control.classical.QUADROTOR_GAIN_FACTOR``); the command keeps ``law_tau``."""

    control_hz: float = 30.0
    leader_kp: float = 1.5
    hold_kp: float = 1.5
    yaw_kp: float = 1.0
    velocity_filter_tau: float = 0.05
    law_tau: float = 0.1
    law_latency: float = 0.0
    law_gain_tau: float | None = None


@dataclass(frozen=True)
class TelloConfig:
    """Tello SDK link settings shared by every drone (see ``resform.deployment.tello``)."""

    rc_gain: float = 100.0
    yaw_gain: float = 100.0 / math.radians(100.0)
    vz_gain: float | None = None
    local_address: str = "0.0.0.0"
    command_port: int = 0
    state_port: int = 8890
    command_timeout: float = 1.0
    motion_timeout: float = 20.0
    alive_timeout: float = 0.5
    retries: int = 2


@dataclass(frozen=True)
class MocapConfig:
    """``kind = "natnet"``: OptiTrack Motive over NatNet (unicast) at ``server:command_port``,
    this machine at ``local_address``; ``axes`` is Motive's up axis ("yup" default, "zup").
    ``kind = "simulated"``: poses read from the ``fake_tello`` drones (or from providers
    handed to the runtime) at ``rate_hz`` with optional noise."""

    kind: str = "natnet"
    server: str = "127.0.0.1"
    command_port: int = 1510
    local_address: str = "127.0.0.1"
    axes: str = "yup"
    scale: float = 1.0
    rate_hz: float = 120.0
    connect_timeout: float = 3.0
    position_noise_std: float = 0.0


@dataclass(frozen=True)
class FlightConfig:
    """A complete, validated flight. ``drones`` are sorted leader first, then by order."""

    name: str
    drones: tuple[DroneConfig, ...]
    offsets: tuple[tuple[float, float, float], ...]
    trajectory: Trajectory
    duration: float = 16.0
    comm_range: float = 0.8
    attackers: tuple[AttackerConfig, ...] = ()
    policy: PolicyConfig = PolicyConfig()
    control: ControlConfig = ControlConfig()
    limits: LimitsConfig = LimitsConfig()
    tello: TelloConfig = TelloConfig()
    mocap: MocapConfig = MocapConfig()
    log: str = "flights/{name}-{time}.jsonl"
    description: str = ""
    source: str = ""
    raw: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def leader(self) -> DroneConfig:
        return self.drones[0]

    @property
    def followers(self) -> tuple[DroneConfig, ...]:
        return self.drones[1:]

    @property
    def n_drones(self) -> int:
        return len(self.drones)

    @property
    def names(self) -> list[str]:
        return [d.name for d in self.drones]

    @property
    def offsets_all(self) -> tuple[tuple[float, float, float], ...]:
        """Row 0 the leader (zeros), row k follower ``order = k``."""
        return ((0.0, 0.0, 0.0), *self.offsets)

    def with_(self, **changes: Any) -> FlightConfig:
        """A copy with some top-level fields replaced (not re-validated)."""
        return replace(self, **changes)


# --------------------------------------------------------------------------------------------
# the file's tables (field rules from resform.simulation.schema, shared with scenario files)
# --------------------------------------------------------------------------------------------

Gain = Annotated[schema.Positive, Field(le=20.0)]
#: A mission's length (s): the leader's path is tabulated at 2 ms, so an hour is the bound.
MissionDuration = Annotated[schema.Positive, Field(le=3600.0)]


class _Mission(Table):
    duration: MissionDuration = UNSET


class _Leader(Table):
    trajectory: schema.TrajectoryTable
    kp: Gain = UNSET


class _Formation(Table):
    offsets: schema.Offsets = []
    comm_range: schema.Positive = UNSET


class _Drone(Table):
    name: schema.Text
    role: Role
    order: Annotated[schema.Integer, Field(ge=0)] = UNSET
    link: Link = "tello"
    ip: schema.IPv4 = UNSET
    port: schema.Port = 8889
    rigid_body: schema.Text = UNSET
    rigid_body_id: Annotated[schema.Integer, Field(ge=0)] = UNSET
    rc_gain: schema.Positive = UNSET
    yaw_gain: schema.Positive = UNSET
    vz_gain: schema.Positive = UNSET
    start: schema.Vec4 = UNSET
    uri: schema.Text = UNSET


class _Policy(Table):
    source: schema.Text = UNSET
    dual_mode: schema.Flag = UNSET
    velocity: Literal["mocap", "command"] = UNSET
    hold_ticks: Annotated[schema.Integer, Field(ge=1, le=100)] = UNSET
    onnx_cache: schema.Text = UNSET


class _Rates(Table):
    control_hz: Annotated[schema.Positive, Field(ge=5.0, le=200.0)] = UNSET


class _Control(Table):
    hold_kp: Gain = UNSET
    yaw_kp: Annotated[schema.NonNegative, Field(le=20.0)] = UNSET
    velocity_filter_tau: Annotated[schema.NonNegative, Field(le=1.0)] = UNSET
    law_tau: Annotated[schema.Positive, Field(le=2.0)] = UNSET
    law_latency: Annotated[schema.NonNegative, Field(le=1.0)] = UNSET
    law_gain_tau: Annotated[schema.Positive, Field(le=2.0)] = UNSET


class _Limits(Table):
    v_max: schema.PositiveVec3 = UNSET
    yaw_rate_max: schema.NonNegative = UNSET
    geofence_low: schema.Vec3 = UNSET
    geofence_high: schema.Vec3 = UNSET
    mocap_timeout: Annotated[schema.Positive, Field(le=1.0)] = UNSET  # longer blind is unsafe
    link_timeout: schema.NonNegative = UNSET
    hover_then_land_after: schema.NonNegative = UNSET
    battery_min: Annotated[schema.Integer, Field(ge=0, le=100)] = UNSET
    battery_land: Annotated[schema.Integer, Field(ge=0, le=100)] = UNSET
    takeoff_height: schema.Positive = UNSET
    hover_settle_s: schema.NonNegative = UNSET
    connect_timeout: schema.Positive = UNSET
    land_timeout: schema.Positive = UNSET


class _Tello(Table):
    rc_gain: schema.Positive = UNSET
    yaw_gain: schema.Positive = UNSET
    vz_gain: schema.Positive = UNSET
    local_address: schema.IPv4 = UNSET
    command_port: schema.Port = UNSET
    state_port: schema.Port = UNSET
    command_timeout: schema.Positive = UNSET
    motion_timeout: schema.Positive = UNSET
    alive_timeout: schema.Positive = UNSET
    retries: Annotated[schema.Integer, Field(ge=0, le=10)] = UNSET


class _Mocap(Table):
    kind: Literal["natnet", "simulated"] = UNSET
    server: schema.IPv4 = UNSET
    command_port: Annotated[schema.Port, Field(ge=1)] = UNSET
    local_address: schema.IPv4 = UNSET
    axes: Literal["yup", "zup"] = UNSET
    scale: schema.Positive = UNSET
    rate_hz: Annotated[schema.Positive, Field(le=1000.0)] = UNSET
    connect_timeout: schema.Positive = UNSET
    position_noise_std: schema.NonNegative = UNSET


def _log_pattern(value: str) -> str:
    """The log path pattern: text with the placeholders ``{name}`` and ``{time}`` only (no
    attribute, index, conversion or format spec), ``{{`` and ``}}`` for braces."""
    allowed = "allowed: {name}, {time}; write {{ and }} for a brace"
    try:
        fields = list(string.Formatter().parse(value))
    except ValueError as exc:
        raise schema.invalid(f"not a valid path pattern: {exc} ({allowed})") from None
    for _, key, spec, conversion in fields:
        if key is None:
            continue
        if key not in ("name", "time") or spec or conversion:
            shown = key + (f"!{conversion}" if conversion else "") + (f":{spec}" if spec else "")
            raise schema.invalid(f"unknown placeholder {{{shown}}} ({allowed})")
    return value


class _FlightFile(Table):
    name: schema.Text = UNSET
    description: schema.AnyText = ""
    log: Annotated[schema.Text, AfterValidator(_log_pattern)] = UNSET
    mission: _Mission = _Mission()
    leader: _Leader
    formation: _Formation
    drones: Annotated[list[_Drone], Field(min_length=1)]
    attackers: list[schema.AttackerTable] = []
    policy: _Policy = _Policy()
    rates: _Rates = _Rates()
    control: _Control = _Control()
    limits: _Limits = _Limits()
    tello: _Tello = _Tello()
    mocap: _Mocap = _Mocap()


# --------------------------------------------------------------------------------------------
# rules across fields
# --------------------------------------------------------------------------------------------


def _drone(d: _Drone, k: int) -> DroneConfig:
    p = f"drones[{k}]."
    if d.role == "follower" and not d.has("order"):
        raise FieldError(f"{p}order", "missing (required)")
    order = d.order if d.has("order") else 0
    if d.role == "leader" and order != 0:
        raise FieldError(f"{p}order", f"the leader's order must be 0, got {order}")
    if d.role == "follower" and order < 1:
        raise FieldError(f"{p}order", f"a follower's order must be >= 1 (its formation slot), "
                         f"got {order}")
    if d.link == "crazyflie":
        if not d.has("uri"):
            if d.has("ip"):  # a Tello's fields: the link type is the likely mistake
                raise FieldError(f"{p}link", "a crazyflie is addressed by uri = \"radio://...\", "
                                 "not by ip (uri missing; is this drone a tello?)")
            raise FieldError(f"{p}uri", "missing (required for link = \"crazyflie\", e.g. "
                             "\"radio://0/80/2M/E7E7E7E7E7\")")
        if not is_crazyflie_uri(d.uri):
            raise FieldError(f"{p}uri", f"expected a Crazyflie URI starting with "
                             f"{', '.join(URI_SCHEMES)} (e.g. \"radio://0/80/2M/E7E7E7E7E7\"), "
                             f"got {d.uri!r}")
    elif d.has("uri"):
        raise FieldError(f"{p}uri", f"only a crazyflie has a uri (a {d.link} is addressed by ip "
                         "and port)")
    elif not d.has("ip"):
        raise FieldError(f"{p}ip", "missing (required)")
    if d.link == "fake_tello" and not ipaddress.IPv4Address(d.ip).is_loopback:
        raise FieldError(f"{p}ip", f"a fake_tello must be on loopback 127.0.0.0/8, got {d.ip}")
    if d.port == 0 and d.link != "fake_tello":  # a fake one may take any free port
        raise FieldError(f"{p}port", "must be >= 1, got 0")
    if d.has("start") and d.link != "fake_tello":
        raise FieldError(f"{p}start", "only a fake_tello has a start pose")
    return DroneConfig(name=d.name, role=d.role, order=order, link=d.link,
                       ip=d.ip if d.has("ip") else "", port=d.port,
                       rigid_body=d.rigid_body if d.has("rigid_body") else d.name,
                       **d.given("rigid_body_id", "rc_gain", "yaw_gain", "vz_gain", "start",
                                 "uri"))


def _unique(drones: list[DroneConfig]) -> None:
    for field_name, what in (("name", "name"), ("rigid_body", "rigid body"),
                             ("rigid_body_id", "rigid-body id"), ("uri", "uri")):
        seen: dict[Any, int] = {}
        for k, d in enumerate(drones):
            v = getattr(d, field_name)
            if v is None:
                continue
            if v in seen:
                raise FieldError(f"drones[{k}].{field_name}", f"duplicate {what} {v!r} (also "
                                 f"drones[{seen[v]}])")
            seen[v] = k
    addr_seen: dict[tuple[str, int], int] = {}
    for k, d in enumerate(drones):
        if d.link == "crazyflie":  # addressed by its uri (checked above)
            continue
        if (d.ip, d.port) in addr_seen and d.port != 0:
            raise FieldError(f"drones[{k}].ip", f"duplicate address {d.ip}:{d.port} (also "
                             f"drones[{addr_seen[(d.ip, d.port)]}])")
        addr_seen[(d.ip, d.port)] = k


def _ordered(drones: list[DroneConfig], n_offsets: int) -> tuple[DroneConfig, ...]:
    """Leader first, then the followers by order 1..F (one per formation slot)."""
    leaders = [k for k, d in enumerate(drones) if d.role == "leader"]
    if len(leaders) != 1:
        raise FieldError("drones", f"expected exactly one drone with role = \"leader\", got "
                         f"{len(leaders)}")
    followers = sorted((d for d in drones if d.role == "follower"), key=lambda d: d.order)
    orders = [d.order for d in followers]
    if orders != list(range(1, len(followers) + 1)):
        k = next(k for k, d in enumerate(drones) if d.role == "follower"
                 and (orders.count(d.order) > 1 or d.order > len(followers)))
        raise FieldError(f"drones[{k}].order", f"follower orders must be 1..{len(followers)}, "
                         f"each once; got {sorted(orders)}")
    if n_offsets != len(followers):
        raise FieldError("formation.offsets", f"expected one offset per follower "
                         f"({len(followers)}), got {n_offsets}")
    ordered = (drones[leaders[0]], *followers)
    links = {d.link for d in ordered}
    if "fake_tello" in links and len(links) > 1:
        real = "/".join(t for t in LINK_TYPES if t != "fake_tello" and t in links)
        raise FieldError("drones", f"mix of fake_tello and {real} links: a flight is either "
                         "all real or all simulated")
    return ordered


def _limits(t: _Limits) -> LimitsConfig:
    lim = LimitsConfig(**t.given())
    low, high = lim.geofence_low, lim.geofence_high
    if any(h <= lo for lo, h in zip(low, high, strict=True)):
        raise FieldError("limits.geofence_high", f"must be > geofence_low on every axis, got "
                         f"low={low} high={high}")
    if lim.battery_land > lim.battery_min:
        raise FieldError("limits.battery_land", f"must be <= battery_min ({lim.battery_min}), "
                         f"got {lim.battery_land}")
    if not low[2] < lim.takeoff_height < high[2]:
        raise FieldError("limits.takeoff_height", f"must lie inside the geofence's z range "
                         f"({low[2]}, {high[2]}), got {lim.takeoff_height}")
    return lim


def _build(raw: Any, name: str, source: str) -> FlightConfig:
    t = schema.parse(_FlightFile, raw)
    schema.check_slots(t.formation.offsets, schema.COLLISION_DISTANCE)
    drones = [_drone(d, k) for k, d in enumerate(t.drones)]
    _unique(drones)
    ordered = _ordered(drones, len(t.formation.offsets))
    fnames = [d.name for d in ordered[1:]]
    attackers = []
    for k, a in enumerate(t.attackers):
        schema.check_targets(a.targets, fnames, f"attackers[{k}].targets")
        attackers.append(AttackerConfig(a.position, a.range, None if a.targets is None
                                        else tuple(dict.fromkeys(a.targets))))
    control = ControlConfig(**t.rates.given(), **t.control.given(),
                            **{f"leader_{k}": v for k, v in t.leader.given("kp").items()})
    return FlightConfig(
        name=t.name if t.has("name") else name, description=t.description, drones=ordered,
        offsets=tuple(t.formation.offsets), trajectory=Trajectory(t.leader.trajectory.type,
                                                                  t.leader.trajectory.params()),
        **t.mission.given(), **t.formation.given("comm_range"), **t.given("log"),
        attackers=tuple(attackers), policy=PolicyConfig(**t.policy.given()), control=control,
        limits=_limits(t.limits), tello=TelloConfig(**t.tello.given()),
        mocap=MocapConfig(**t.mocap.given()), source=source, raw=copy.deepcopy(raw))


def validate_flight_dict(raw: Any, *, name: str = "flight", source: str = "") -> FlightConfig:
    """Validate a parsed flight table and build a :class:`FlightConfig`.

    Raises:
        FlightConfigError: ``[FILE: ]flight config field 'PATH': REASON`` for the first bad
        field (``FILE`` when ``source`` names one).
    """
    where = f"{Path(source).name}: " if source else ""
    if not isinstance(raw, dict):
        raise FlightConfigError(f"{where}flight config: expected a table at the top level")
    try:
        return _build(raw, name, source)
    except FieldError as exc:
        raise FlightConfigError(f"{where}flight config field '{exc.path}': {exc.reason}") \
            from None


# --------------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------------


def shipped_flight_configs() -> list[str]:
    """Names of the example configs in ``resform/deployment/scenarios``."""
    root = resources.files("resform.deployment").joinpath("scenarios")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def _read(source: str | Path) -> tuple[str, str, str]:
    src = str(source)
    if src in shipped_flight_configs():
        text = resources.files("resform.deployment").joinpath(f"scenarios/{src}.toml").read_text()
        return text, src, f"resform:deployment/scenarios/{src}.toml"
    path = Path(src)
    if not path.is_file():
        raise FlightConfigError(f"flight config '{src}': no such file (shipped configs: "
                                f"{', '.join(shipped_flight_configs())})")
    try:
        return path.read_text(encoding="utf-8"), path.stem, str(path)
    except UnicodeDecodeError as exc:
        raise FlightConfigError(f"flight config '{source}': not a UTF-8 text file ({exc})"
                                ) from None


def flight_config_dict(source: str | Path) -> dict:
    """The raw TOML table of a config file or shipped name (to edit, then validate)."""
    text, _, _ = _read(source)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FlightConfigError(f"flight config '{source}': TOML syntax error: {exc}") from exc


def load_flight_config(source: str | Path) -> FlightConfig:
    """Load and validate a flight config from a TOML path or a shipped name."""
    text, name, where = _read(source)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FlightConfigError(f"flight config '{source}': TOML syntax error: {exc}") from exc
    return validate_flight_dict(raw, name=name, source=where)


class _Duration(Table):
    duration: MissionDuration


def checked_duration(value: Any, field: str = "--duration") -> float:
    """``value`` as a mission duration (s), by the rule of ``mission.duration``."""
    try:
        return float(schema.parse(_Duration, {"duration": value}).duration)
    except FieldError as exc:
        raise FlightConfigError(f"{field}: {exc.reason}") from None
