"""The Tello SDK 2.0 text protocol (UDP): ports, commands, replies and state packets, as pure
functions on text and bytes (no sockets).

* Commands: ASCII text to the drone's UDP port 8889 (``command``, ``takeoff``, ``land``,
  ``emergency``, queries ending in ``?`` such as ``battery?``). Each is answered, to the
  address it came from, by ``ok``, an error (:data:`ERROR_PREFIXES`) or, for a query, the
  value. Replies carry no command id. :data:`RETRY_SAFE` are the commands that may be sent
  again when their answer did not come (a second ``takeoff`` is not one of them).
* ``rc a b c d``: four unitless integers in -100..100, ``a`` roll (+right), ``b`` pitch
  (+forward), ``c`` throttle (+up), ``d`` yaw (+clockwise). Not acknowledged; it persists
  until the next ``rc``. DJI does not document how many m/s one rc unit is, so ``rc_gain``
  (rc units per m/s) and ``yaw_gain`` (rc units per rad/s) are configuration values
  calibrated on the real drone (``resform calibrate-rc``); :func:`velocity_to_rc` applies
  them.
* State: after ``command`` the drone pushes ``key:value;...`` at ~10 Hz to port 8890 of the
  PC that sent it (:func:`parse_state`; ``bat`` is the battery percent).

Malformed datagrams (non-UTF-8, empty, unprintable) decode to ``None``
(:func:`decode_datagram`), never an exception.
"""

from __future__ import annotations

import ipaddress
import math
from dataclasses import dataclass, field

__all__ = [
    "DEFAULT_RC_GAIN",
    "DEFAULT_YAW_GAIN",
    "ERROR_PREFIXES",
    "RC_LIMIT",
    "RETRY_SAFE",
    "TELLO_COMMAND_PORT",
    "TELLO_STATE_PORT",
    "Address",
    "StateSample",
    "StateValue",
    "decode_datagram",
    "is_percent",
    "normalise_ip",
    "parse_state",
    "to_rc",
    "velocity_to_rc",
]

TELLO_COMMAND_PORT = 8889
TELLO_STATE_PORT = 8890
RC_LIMIT = 100
#: rc units per m/s. Placeholder (rc 100 ~ 1 m/s); undocumented by DJI, calibrate per drone.
DEFAULT_RC_GAIN = 100.0
#: rc units per rad/s. Placeholder (rc 100 ~ 100 deg/s); undocumented by DJI, calibrate.
DEFAULT_YAW_GAIN = 100.0 / math.radians(100.0)

ERROR_PREFIXES = ("error", "unknown command", "out of range")
RETRY_SAFE = frozenset({"command", "land", "streamon", "streamoff", "keepalive"})

Address = tuple[str, int]
StateValue = int | float | str


def to_rc(value: float) -> int:
    """One rc value: rounded and clipped to [-100, 100]; a non-finite value is 0 (hover)."""
    if not math.isfinite(value):
        return 0
    return int(max(-RC_LIMIT, min(RC_LIMIT, round(value))))


def velocity_to_rc(
    vx_forward: float,
    vy_left: float,
    vz_up: float,
    yaw_rate: float,
    rc_gain: float = DEFAULT_RC_GAIN,
    yaw_gain: float = DEFAULT_YAW_GAIN,
    vz_gain: float | None = None,
) -> tuple[int, int, int, int]:
    """Convert an FLU body velocity (m/s) and yaw rate (rad/s, +CCW) to ``rc a b c d``.

    ``a = -vy_left * rc_gain`` (right positive), ``b = vx_forward * rc_gain``,
    ``c = vz_up * vz_gain`` (``vz_gain`` defaults to ``rc_gain``), ``d = -yaw_rate * yaw_gain``
    (clockwise positive). Each is rounded and clipped to [-100, 100]; a non-finite input maps
    to 0 so a NaN from upstream turns into "hover on that axis" rather than an exception.
    """
    vzg = rc_gain if vz_gain is None else vz_gain
    return (
        to_rc(-vy_left * rc_gain),
        to_rc(vx_forward * rc_gain),
        to_rc(vz_up * vzg),
        to_rc(-yaw_rate * yaw_gain),
    )


def _number(text: str) -> StateValue:
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def parse_state(text: str) -> dict[str, StateValue] | None:
    """Parse a Tello state string ``"pitch:0;roll:0;...;bat:87;...;\\r\\n"``.

    Values become ``int`` or ``float`` where possible, else stay strings (``mpry:0,0,0``).
    Returns ``None`` for a malformed string (a segment without ``key:``, no pairs at all).
    """
    values: dict[str, StateValue] = {}
    for segment in text.strip().split(";"):
        segment = segment.strip()
        if not segment:
            continue
        key, sep, value = segment.partition(":")
        key = key.strip()
        if not sep or not key or not key.isprintable():
            return None
        values[key] = _number(value.strip())
    return values or None


def decode_datagram(raw: bytes) -> str | None:
    """UTF-8 text of a datagram, stripped; ``None`` if undecodable, empty or unprintable."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        return None
    text = text.strip()
    if not text or not text.isprintable():
        return None
    return text


def is_percent(text: str) -> bool:
    """The reply of ``battery?``: an integer 0..100."""
    try:
        return 0 <= int(text) <= 100
    except ValueError:
        return False


def normalise_ip(ip: str) -> str:
    try:
        return str(ipaddress.IPv4Address(ip))
    except ValueError as exc:
        raise ValueError(f"expected a dotted IPv4 address, got {ip!r}") from exc


@dataclass(frozen=True)
class StateSample:
    """One parsed state packet and its arrival time (``time.monotonic()``)."""

    time: float
    values: dict[str, StateValue] = field(default_factory=dict)

