"""The ``resform fly --config flight.toml`` file: one real (or fake) formation flight.

:func:`load_flight_config` reads a TOML file (or a shipped config by name, e.g.
``paper_flight``) and :func:`validate_flight_dict` checks every field; a bad field raises
:class:`FlightConfigError` ``flight config field 'PATH': REASON``. Every field and its
default is listed in ``docs/flight.md``; ``deployment/scenarios/paper_flight.toml`` is the
annotated example (the paper's five-Tello flight, section IV.E).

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
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, NoReturn

from resform.deployment.crazyflie import URI_SCHEMES
from resform.simulation import fields
from resform.simulation.scenario import TRAJECTORY_TYPES, Trajectory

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

LINK_TYPES = ("tello", "fake_tello", "crazyflie")
MOCAP_KINDS = ("natnet", "simulated")
VELOCITY_SOURCES = ("mocap", "command")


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
    """``source``: a shipped policy name (gat | ppo | sac), a policy or run directory, or an
    ``.onnx`` file. ``velocity``: what the observation's velocities are, ``"mocap"``
    (filtered finite differences of the poses) or ``"command"`` (the last world velocity
    command, as the paper's real flight did). ``hold_ticks``: run the policy every k-th
    tick and hold its action in between (1: every tick)."""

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
    -yaw_kp wrap(yaw - yaw_hold)`` and the velocity estimate's low-pass time constant."""

    control_hz: float = 30.0
    leader_kp: float = 1.5
    hold_kp: float = 1.5
    yaw_kp: float = 1.0
    velocity_filter_tau: float = 0.05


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
    backend: str = "auto"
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
# field helpers
# --------------------------------------------------------------------------------------------


def _fail(path: str, reason: str) -> NoReturn:
    raise FlightConfigError(f"flight config field '{path}': {reason}")


def _check_keys(d: dict, allowed: set[str], prefix: str) -> None:
    fields.check_keys(_fail, d, allowed, prefix)


def _table(d: dict, key: str, prefix: str, *, required: bool = False) -> dict:
    if key not in d:
        if required:
            _fail(f"{prefix}{key}", "missing (required)")
        return {}
    v = d[key]
    if not isinstance(v, dict):
        _fail(f"{prefix}{key}", f"expected a table, got {type(v).__name__}")
    return v


def _num(d: dict, key: str, prefix: str, default: Any = ..., *, positive: bool = False,
         nonneg: bool = False, maximum: float | None = None) -> float:
    return fields.number(_fail, d, key, prefix, default, positive=positive, nonneg=nonneg,
                         maximum=maximum)


def _int(d: dict, key: str, prefix: str, default: Any = ..., *, minimum: int | None = None,
         maximum: int | None = None) -> int:
    return fields.integer(_fail, d, key, prefix, default, minimum=minimum, maximum=maximum)


def _str(d: dict, key: str, prefix: str, default: Any = ..., *,
         choices: tuple[str, ...] | None = None) -> str:
    path = f"{prefix}{key}"
    if key not in d:
        if default is ...:
            _fail(path, "missing (required)")
        return default
    v = d[key]
    if not isinstance(v, str) or not v:
        _fail(path, f"expected a non-empty string, got {v!r}")
    if choices is not None and v not in choices:
        _fail(path, f"must be one of {', '.join(choices)}, got {v!r}")
    return v


def _bool(d: dict, key: str, prefix: str, default: bool) -> bool:
    if key not in d:
        return default
    v = d[key]
    if not isinstance(v, bool):
        _fail(f"{prefix}{key}", f"expected true or false, got {v!r}")
    return v


def _vec(v: Any, path: str, n: int = 3, *, positive: bool = False) -> tuple[float, ...]:
    return fields.vector(_fail, v, path, n, positive=positive)


def _ipv4(d: dict, key: str, prefix: str, default: Any = ...) -> str:
    s = _str(d, key, prefix, default)
    try:
        return str(ipaddress.IPv4Address(s))
    except ValueError:
        _fail(f"{prefix}{key}", f"expected a dotted IPv4 address, got {s!r}")
    raise AssertionError  # unreachable


def _port(d: dict, key: str, prefix: str, default: Any = ..., *, allow_zero: bool) -> int:
    return _int(d, key, prefix, default, minimum=0 if allow_zero else 1, maximum=65535)


def _uri(d: dict, key: str, prefix: str) -> str:
    s = _str(d, key, prefix)
    scheme = s.split("://", 1)[0] + "://"
    if scheme not in URI_SCHEMES or len(s) == len(scheme) or any(c.isspace() for c in s):
        _fail(f"{prefix}{key}", f"expected a Crazyflie URI starting with "
              f"{', '.join(URI_SCHEMES)} (e.g. \"radio://0/80/2M/E7E7E7E7E7\"), got {s!r}")
    return s


# --------------------------------------------------------------------------------------------
# sections
# --------------------------------------------------------------------------------------------


def _trajectory(d: Any, path: str) -> Trajectory:
    from resform.simulation.trajectories import TRAJECTORY_PARAMS

    if not isinstance(d, dict):
        _fail(path, f"expected a table {{ type = ..., params }}, got {type(d).__name__}")
    ttype = d.get("type")
    if ttype not in TRAJECTORY_TYPES:
        _fail(f"{path}.type", f"must be one of {', '.join(TRAJECTORY_TYPES)}, got {ttype!r}")
    defaults = TRAJECTORY_PARAMS[ttype]
    _check_keys(d, {"type", *defaults}, f"{path}.")
    params = {k: _num(d, k, f"{path}.", dv) for k, dv in defaults.items()}
    for k in ("radius", "side", "length", "scale", "period", "omega", "side_time"):
        if k in params and params[k] <= 0:
            _fail(f"{path}.{k}", f"must be > 0, got {params[k]!r}")
    return Trajectory(ttype, params)


_DRONE_KEYS = {"name", "role", "order", "link", "ip", "port", "rigid_body", "rigid_body_id",
               "rc_gain", "yaw_gain", "vz_gain", "start", "uri"}


def _drone(d: Any, k: int) -> DroneConfig:
    p = f"drones[{k}]."
    if not isinstance(d, dict):
        _fail(f"drones[{k}]", "expected a table")
    _check_keys(d, _DRONE_KEYS, p)
    name = _str(d, "name", p)
    role = _str(d, "role", p, choices=("leader", "follower"))
    order = _int(d, "order", p, 0 if role == "leader" else ..., minimum=0)
    if role == "leader" and order != 0:
        _fail(f"{p}order", f"the leader's order must be 0, got {order}")
    if role == "follower" and order < 1:
        _fail(f"{p}order", f"a follower's order must be >= 1 (its formation slot), got {order}")
    link = _str(d, "link", p, "tello", choices=LINK_TYPES)
    uri = None
    if link == "crazyflie":
        if "uri" not in d:
            if "ip" in d:  # a Tello's fields: the link type is the likely mistake
                _fail(f"{p}link", "a crazyflie is addressed by uri = \"radio://...\", not by "
                      "ip (uri missing; is this drone a tello?)")
            _fail(f"{p}uri", "missing (required for link = \"crazyflie\", e.g. "
                  "\"radio://0/80/2M/E7E7E7E7E7\")")
        uri = _uri(d, "uri", p)
    elif "uri" in d:
        _fail(f"{p}uri", f"only a crazyflie has a uri (a {link} is addressed by ip and port)")
    ip = _ipv4(d, "ip", p) if link != "crazyflie" or "ip" in d else ""
    if link == "fake_tello" and not ipaddress.IPv4Address(ip).is_loopback:
        _fail(f"{p}ip", f"a fake_tello must be on loopback 127.0.0.0/8, got {ip}")
    port = _port(d, "port", p, 8889, allow_zero=link == "fake_tello")  # fake: 0 = any free
    rb = _str(d, "rigid_body", p, name)
    rb_id = _int(d, "rigid_body_id", p, None, minimum=0) if "rigid_body_id" in d else None
    gains = {g: (_num(d, g, p, positive=True) if g in d else None)
             for g in ("rc_gain", "yaw_gain", "vz_gain")}
    start = None
    if "start" in d:
        if link != "fake_tello":
            _fail(f"{p}start", "only a fake_tello has a start pose")
        start = _vec(d["start"], f"{p}start", 4)
    return DroneConfig(name=name, role=role, order=order, link=link, ip=ip, port=port,
                       rigid_body=rb, rigid_body_id=rb_id, start=start,  # type: ignore[arg-type]
                       uri=uri, **gains)


def _limits(d: dict) -> LimitsConfig:
    p = "limits."
    dflt = LimitsConfig()
    _check_keys(d, set(LimitsConfig.__dataclass_fields__), p)
    v_max = _vec(d["v_max"], f"{p}v_max", positive=True) if "v_max" in d else dflt.v_max
    low = _vec(d["geofence_low"], f"{p}geofence_low") if "geofence_low" in d \
        else dflt.geofence_low
    high = _vec(d["geofence_high"], f"{p}geofence_high") if "geofence_high" in d \
        else dflt.geofence_high
    for a in range(3):
        if high[a] <= low[a]:
            _fail(f"{p}geofence_high", f"must be > geofence_low on every axis, got low={low} "
                  f"high={high}")
    lim = LimitsConfig(
        v_max=v_max,  # type: ignore[arg-type]
        yaw_rate_max=_num(d, "yaw_rate_max", p, dflt.yaw_rate_max, nonneg=True),
        geofence_low=low, geofence_high=high,  # type: ignore[arg-type]
        mocap_timeout=_num(d, "mocap_timeout", p, dflt.mocap_timeout, positive=True),
        link_timeout=_num(d, "link_timeout", p, dflt.link_timeout, nonneg=True),
        hover_then_land_after=_num(d, "hover_then_land_after", p, dflt.hover_then_land_after,
                                   nonneg=True),
        battery_min=_int(d, "battery_min", p, dflt.battery_min, minimum=0, maximum=100),
        battery_land=_int(d, "battery_land", p, dflt.battery_land, minimum=0, maximum=100),
        takeoff_height=_num(d, "takeoff_height", p, dflt.takeoff_height, positive=True),
        hover_settle_s=_num(d, "hover_settle_s", p, dflt.hover_settle_s, nonneg=True),
        connect_timeout=_num(d, "connect_timeout", p, dflt.connect_timeout, positive=True),
        land_timeout=_num(d, "land_timeout", p, dflt.land_timeout, positive=True),
    )
    if lim.battery_land > lim.battery_min:
        _fail(f"{p}battery_land", f"must be <= battery_min ({lim.battery_min}), got "
              f"{lim.battery_land}")
    if lim.mocap_timeout > 1.0:
        _fail(f"{p}mocap_timeout", f"must be <= 1.0 s (flying blind longer is unsafe), got "
              f"{lim.mocap_timeout}")
    if not low[2] < lim.takeoff_height < high[2]:
        _fail(f"{p}takeoff_height", f"must lie inside the geofence's z range ({low[2]}, "
              f"{high[2]}), got {lim.takeoff_height}")
    return lim


def _control(rates: dict, ctrl: dict, leader: dict) -> ControlConfig:
    _check_keys(rates, {"control_hz"}, "rates.")
    _check_keys(ctrl, {"hold_kp", "yaw_kp", "velocity_filter_tau"}, "control.")
    dflt = ControlConfig()
    hz = _num(rates, "control_hz", "rates.", dflt.control_hz, positive=True, maximum=200.0)
    if hz < 5.0:
        _fail("rates.control_hz", f"must be >= 5 Hz for a stable formation loop, got {hz}")
    return ControlConfig(
        control_hz=hz,
        leader_kp=_num(leader, "kp", "leader.", dflt.leader_kp, positive=True, maximum=20.0),
        hold_kp=_num(ctrl, "hold_kp", "control.", dflt.hold_kp, positive=True, maximum=20.0),
        yaw_kp=_num(ctrl, "yaw_kp", "control.", dflt.yaw_kp, nonneg=True, maximum=20.0),
        velocity_filter_tau=_num(ctrl, "velocity_filter_tau", "control.",
                                 dflt.velocity_filter_tau, nonneg=True, maximum=1.0),
    )


def _tello(d: dict) -> TelloConfig:
    p = "tello."
    dflt = TelloConfig()
    _check_keys(d, set(TelloConfig.__dataclass_fields__), p)
    return TelloConfig(
        rc_gain=_num(d, "rc_gain", p, dflt.rc_gain, positive=True),
        yaw_gain=_num(d, "yaw_gain", p, dflt.yaw_gain, positive=True),
        vz_gain=_num(d, "vz_gain", p, positive=True) if "vz_gain" in d else None,
        local_address=_ipv4(d, "local_address", p, dflt.local_address),
        command_port=_port(d, "command_port", p, dflt.command_port, allow_zero=True),
        state_port=_port(d, "state_port", p, dflt.state_port, allow_zero=True),
        command_timeout=_num(d, "command_timeout", p, dflt.command_timeout, positive=True),
        motion_timeout=_num(d, "motion_timeout", p, dflt.motion_timeout, positive=True),
        alive_timeout=_num(d, "alive_timeout", p, dflt.alive_timeout, positive=True),
        retries=_int(d, "retries", p, dflt.retries, minimum=0, maximum=10),
    )


def _mocap(d: dict) -> MocapConfig:
    p = "mocap."
    dflt = MocapConfig()
    _check_keys(d, set(MocapConfig.__dataclass_fields__), p)
    kind = _str(d, "kind", p, dflt.kind, choices=MOCAP_KINDS)
    return MocapConfig(
        kind=kind,
        server=_ipv4(d, "server", p, dflt.server),
        command_port=_port(d, "command_port", p, dflt.command_port, allow_zero=False),
        local_address=_ipv4(d, "local_address", p, dflt.local_address),
        axes=_str(d, "axes", p, dflt.axes, choices=("yup", "zup")),
        scale=_num(d, "scale", p, dflt.scale, positive=True),
        backend=_str(d, "backend", p, dflt.backend, choices=("auto", "natnet", "builtin")),
        rate_hz=_num(d, "rate_hz", p, dflt.rate_hz, positive=True, maximum=1000.0),
        connect_timeout=_num(d, "connect_timeout", p, dflt.connect_timeout, positive=True),
        position_noise_std=_num(d, "position_noise_std", p, dflt.position_noise_std,
                                nonneg=True),
    )


def _policy(d: dict) -> PolicyConfig:
    p = "policy."
    _check_keys(d, set(PolicyConfig.__dataclass_fields__), p)
    dflt = PolicyConfig()
    return PolicyConfig(
        source=_str(d, "source", p, dflt.source),
        dual_mode=_bool(d, "dual_mode", p, dflt.dual_mode),
        velocity=_str(d, "velocity", p, dflt.velocity, choices=VELOCITY_SOURCES),
        hold_ticks=_int(d, "hold_ticks", p, dflt.hold_ticks, minimum=1, maximum=100),
        onnx_cache=_str(d, "onnx_cache", p) if "onnx_cache" in d else None,
    )


_TOP_KEYS = {"name", "description", "log", "mission", "leader", "formation", "attackers",
             "policy", "rates", "control", "limits", "tello", "mocap", "drones"}


def validate_flight_dict(raw: Any, *, name: str = "flight", source: str = "") -> FlightConfig:
    """Validate a parsed flight table and build a :class:`FlightConfig`.

    Raises:
        FlightConfigError: naming the first bad field and why it is bad.
    """
    if not isinstance(raw, dict):
        raise FlightConfigError("flight config: expected a table at the top level")
    _check_keys(raw, _TOP_KEYS, "")
    fname = _str(raw, "name", "", name)
    desc = raw.get("description", "")
    if not isinstance(desc, str):
        _fail("description", "expected a string")
    log = _str(raw, "log", "", FlightConfig.log)

    mission = _table(raw, "mission", "")
    _check_keys(mission, {"duration"}, "mission.")
    duration = _num(mission, "duration", "mission.", FlightConfig.duration, positive=True)

    leader = _table(raw, "leader", "", required=True)
    _check_keys(leader, {"trajectory", "kp"}, "leader.")
    if "trajectory" not in leader:
        _fail("leader.trajectory", "missing (required)")
    traj = _trajectory(leader["trajectory"], "leader.trajectory")

    formation = _table(raw, "formation", "", required=True)
    _check_keys(formation, {"offsets", "comm_range"}, "formation.")
    offs = formation.get("offsets", [])
    if not isinstance(offs, list):
        _fail("formation.offsets", f"expected a list of [x, y, z] offsets (one per follower), "
              f"got {offs!r}")
    offsets = tuple(_vec(o, f"formation.offsets[{k}]") for k, o in enumerate(offs))
    comm_range = _num(formation, "comm_range", "formation.", FlightConfig.comm_range,
                      positive=True)

    drones_raw = raw.get("drones")
    if not isinstance(drones_raw, list) or not drones_raw:
        _fail("drones", "expected a non-empty list of [[drones]] tables")
    drones = [_drone(d, k) for k, d in enumerate(drones_raw)]
    for field_name, what in (("name", "name"), ("rigid_body", "rigid body"),
                             ("rigid_body_id", "rigid-body id"), ("uri", "uri")):
        seen: dict[Any, int] = {}
        for k, d in enumerate(drones):
            v = getattr(d, field_name)
            if v is None:
                continue
            if v in seen:
                _fail(f"drones[{k}].{field_name}", f"duplicate {what} {v!r} (also drones"
                      f"[{seen[v]}])")
            seen[v] = k
    addr_seen: dict[tuple[str, int], int] = {}
    for k, d in enumerate(drones):
        if d.link == "crazyflie":  # addressed by its uri (checked above)
            continue
        if (d.ip, d.port) in addr_seen and d.port != 0:
            _fail(f"drones[{k}].ip", f"duplicate address {d.ip}:{d.port} (also drones"
                  f"[{addr_seen[(d.ip, d.port)]}])")
        addr_seen[(d.ip, d.port)] = k
    leaders = [k for k, d in enumerate(drones) if d.role == "leader"]
    if len(leaders) != 1:
        _fail("drones", f"expected exactly one drone with role = \"leader\", got {len(leaders)}")
    followers = sorted((d for d in drones if d.role == "follower"), key=lambda d: d.order)
    orders = [d.order for d in followers]
    if orders != list(range(1, len(followers) + 1)):
        k = next(k for k, d in enumerate(drones) if d.role == "follower"
                 and (orders.count(d.order) > 1 or d.order > len(followers)))
        _fail(f"drones[{k}].order", f"follower orders must be 1..{len(followers)}, each once; "
              f"got {sorted(orders)}")
    if len(offsets) != len(followers):
        _fail("formation.offsets", f"expected one offset per follower ({len(followers)}), got "
              f"{len(offsets)}")
    ordered = (drones[leaders[0]], *followers)
    fnames = [d.name for d in followers]

    att_raw = raw.get("attackers", [])
    if not isinstance(att_raw, list):
        _fail("attackers", f"expected a list of [[attackers]] tables, got "
              f"{type(att_raw).__name__}")
    attackers = []
    for k, a in enumerate(att_raw):
        p = f"attackers[{k}]."
        if not isinstance(a, dict):
            _fail(f"attackers[{k}]", "expected a table")
        _check_keys(a, {"position", "range", "targets"}, p)
        if "position" not in a:
            _fail(f"{p}position", "missing (required)")
        pos = _vec(a["position"], f"{p}position")
        rng = _num(a, "range", p, positive=True)
        tg = a.get("targets", "all")
        if tg == "all":
            targets = None
        elif isinstance(tg, list) and tg:
            for j, t in enumerate(tg):
                if t not in fnames:
                    _fail(f"{p}targets[{j}]", f"expected a follower name ({', '.join(fnames)}),"
                          f" got {t!r}")
            targets = tuple(dict.fromkeys(tg))
        else:
            _fail(f"{p}targets", f"expected \"all\" or a non-empty list of follower names, got "
                  f"{tg!r}")
        attackers.append(AttackerConfig(pos, rng, targets))  # type: ignore[arg-type]

    policy = _policy(_table(raw, "policy", ""))
    control = _control(_table(raw, "rates", ""), _table(raw, "control", ""), leader)
    limits = _limits(_table(raw, "limits", ""))
    tello = _tello(_table(raw, "tello", ""))
    mocap = _mocap(_table(raw, "mocap", ""))
    if any(d.link == "fake_tello" for d in ordered) and not all(
            d.link == "fake_tello" for d in ordered):
        real = "/".join(t for t in LINK_TYPES if t != "fake_tello"
                        and any(d.link == t for d in ordered))
        _fail("drones", f"mix of fake_tello and {real} links: a flight is either all real or "
              "all simulated")
    return FlightConfig(
        name=fname, description=desc, drones=ordered, offsets=offsets,  # type: ignore[arg-type]
        trajectory=traj, duration=duration, comm_range=comm_range, attackers=tuple(attackers),
        policy=policy, control=control, limits=limits, tello=tello, mocap=mocap, log=log,
        source=source, raw=copy.deepcopy(raw))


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
    return path.read_text(), path.stem, str(path)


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
