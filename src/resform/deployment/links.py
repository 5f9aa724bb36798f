"""Minimal interface between the formation runtime and one physical drone.

A :class:`DroneLink` hides the radio protocol of one vehicle (a DJI Tello over UDP, a Crazyflie
over its radio, ...) behind SI units. The runtime only ever talks to this interface, so a new
vehicle type needs one new implementation and nothing else.

Conventions
-----------
* Body frame FLU (REP-103): x forward, y left, z up; yaw rate positive counter-clockwise seen
  from above (right-hand rule about +z).
* Velocities in m/s, yaw rate in rad/s. Each link converts to its own units and clips to the
  vehicle's limits.
* Velocity set-points are fire-and-forget: the runtime sends them at the control rate and a
  link must never block on them. Acknowledged actions (``connect``, ``takeoff``, ``land``) may
  block and raise :class:`LinkError` (or a subclass) on failure.
* All methods must be thread-safe: the control loop, a safety monitor and a user pressing the
  emergency key may call them concurrently.
"""

from __future__ import annotations

import abc
from types import TracebackType
from typing import Self

__all__ = ["DroneLink", "LinkError"]


class LinkError(RuntimeError):
    """A drone link failed: no answer, an error answer, or a closed link."""


class DroneLink(abc.ABC):
    """One drone, seen through velocity set-points in the FLU body frame."""

    @abc.abstractmethod
    def connect(self, timeout: float = 5.0) -> None:
        """Open the link and put the vehicle into a commandable mode.

        Raises :class:`LinkError` if the vehicle does not answer within ``timeout`` seconds.
        """

    @abc.abstractmethod
    def takeoff(self) -> None:
        """Take off and hover; returns once the vehicle reports success."""

    @abc.abstractmethod
    def land(self) -> None:
        """Land; returns once the vehicle reports success."""

    @abc.abstractmethod
    def emergency(self) -> None:
        """Stop the motors at once (the vehicle falls). Never blocks, never raises."""

    @abc.abstractmethod
    def send_velocity_body(
        self, vx_forward: float, vy_left: float, vz_up: float, yaw_rate: float
    ) -> None:
        """Command a body-frame velocity (m/s, FLU) and yaw rate (rad/s, +counter-clockwise).

        Fire-and-forget; the link converts to its own units and clips to its limits.
        """

    @abc.abstractmethod
    def battery(self) -> int | None:
        """Battery charge in percent, or ``None`` when it cannot be read right now."""

    @abc.abstractmethod
    def is_alive(self) -> bool:
        """True when the vehicle answered or sent telemetry within the link's alive timeout."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the link's resources. Idempotent. Does not land the vehicle."""

    def hold(self) -> None:
        """Command zero velocity and zero yaw rate (hover in place)."""
        self.send_velocity_body(0.0, 0.0, 0.0, 0.0)

    # Optional pose hooks: the runtime calls them each tick, before ``send_velocity_body``,
    # on links whose class overrides them (a Tello ignores both). Fire-and-forget, never raise.

    def set_yaw(self, yaw: float) -> None:  # noqa: B027 - optional, deliberately empty
        """The mocap yaw (rad, world ENU, +counter-clockwise from +x) the runtime used for
        this tick's world -> body conversion, for a link that flies world-frame set-points
        and must convert back with the same yaw. Default: ignored."""

    def send_external_position(self, x: float, y: float, z: float) -> None:  # noqa: B027
        """The drone's fresh motion-capture position (m, world ENU), for a vehicle whose own
        estimator fuses an external position. Default: ignored."""

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
