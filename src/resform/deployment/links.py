"""The interface between the formation runtime and one physical drone: :class:`DroneLink`.

A :class:`DroneLink` hides the radio protocol of one vehicle (a DJI Tello over UDP, a Crazyflie
over its radio, ...) behind SI units in the world frame. The runtime only ever talks to this
interface, the same calls for every vehicle, so a new vehicle type needs one new
implementation and nothing else.

Conventions
-----------
* World frame ENU (the motion capture's, :mod:`resform.deployment.pose`): x east, y north,
  z up; yaw counter-clockwise from +x seen from above, yaw rate positive counter-clockwise.
* Velocities in m/s, yaw rate in rad/s, angles in rad. The runtime sends each drone its
  command as a world velocity together with the drone's mocap heading; each link converts to
  its own frame and units (a Tello: FLU body frame, rc units; a Crazyflie: its world-frame
  set-point as it is) and clips to the vehicle's limits.
* Set-points (:meth:`DroneLink.send_velocity_world`, :meth:`DroneLink.send_mocap_pose`) are
  fire-and-forget: the runtime sends them at the control rate and a link must never block on
  them. Acknowledged actions (``connect``, ``takeoff``, ``land``) may block and raise
  :class:`LinkError` (or a subclass) on failure.
* All methods must be thread-safe: the control loop, a safety monitor and a user pressing the
  emergency key may call them concurrently.

``tests/test_tello.py`` checks that every driver's methods have exactly the signatures of
this protocol, and ``tests/test_flight.py`` flies the runtime against links that accept only
these signatures.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from types import TracebackType
from typing import Self

__all__ = ["URI_SCHEMES", "DroneLink", "LinkError", "is_crazyflie_uri"]

#: URI schemes of cflib's drivers (Crazyradio, USB cable, UDP and TCP, e.g. a simulator).
#: Here, not in the Crazyflie driver, so the flight config can check a ``uri`` without
#: importing a driver.
URI_SCHEMES = ("radio://", "usb://", "udp://", "tcp://")


def is_crazyflie_uri(uri: object) -> bool:
    """A cflib URI: one of :data:`URI_SCHEMES`, an address after it, no white space (the one
    rule of the flight config and the Crazyflie driver)."""
    if not isinstance(uri, str):
        return False
    scheme = uri.split("://", 1)[0] + "://"
    return scheme in URI_SCHEMES and len(uri) > len(scheme) and not any(
        c.isspace() for c in uri)


class LinkError(RuntimeError):
    """A drone link failed: no answer, an error answer, or a closed link."""


class DroneLink(abc.ABC):
    """One drone, seen through world-frame velocity set-points."""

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
    def send_velocity_world(self, v_enu: Sequence[float], yaw_rate: float, yaw: float) -> None:
        """Command the world velocity ``v_enu`` (m/s, ENU) and the yaw rate (rad/s, +CCW).

        ``yaw`` is the drone's heading (rad, ENU) as the motion capture saw it this tick: a
        link whose vehicle takes body-frame commands converts with it. Fire-and-forget; the
        link converts to its own units and clips to its limits.
        """

    @abc.abstractmethod
    def send_mocap_pose(self, position: Sequence[float], yaw: float) -> None:
        """The drone's fresh motion-capture pose (position m, ENU; heading rad), sent every
        tick the pose is usable, before the velocity. For a vehicle whose own estimator fuses
        an external position (a Crazyflie without a positioning deck); a vehicle that holds
        its position by itself ignores it. Fire-and-forget, never raises."""

    @abc.abstractmethod
    def battery(self, query: bool) -> int | None:
        """Battery charge in percent, or ``None`` when it cannot be read right now.

        ``query=False`` (in flight, every second): only what the link already has from its
        telemetry, never blocking. ``query=True`` (before take-off): the link may also ask
        the vehicle and wait for the answer.
        """

    @abc.abstractmethod
    def is_alive(self) -> bool:
        """True when the vehicle answered or sent telemetry within the link's alive timeout."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the link's resources. Idempotent. Does not land the vehicle."""

    def hold(self) -> None:
        """Command zero velocity and zero yaw rate (hover in place; the heading does not
        matter for a zero velocity)."""
        self.send_velocity_world((0.0, 0.0, 0.0), 0.0, 0.0)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
