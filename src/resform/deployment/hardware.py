"""The hardware of a flight config: its drone links, their shared Tello socket, the fake drones
of ``link = "fake_tello"`` and the pose source of ``[mocap]``.

:class:`Hardware` builds them the one way both ``resform fly``
(:class:`~resform.deployment.flight.FlightRuntime`) and ``resform calibrate-rc``
(:func:`~resform.deployment.calibration.calibrate_rc`) use, so a calibrated drone is driven
by exactly the link, gains and timeouts it flies with. It closes what it built, in reverse
order (links, pose source, socket, fakes); what it was handed (a shared swarm socket) stays
open.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from resform.deployment.errors import FlightError
from resform.deployment.links import DroneLink
from resform.deployment.pose import PoseProvider, PoseSource

if TYPE_CHECKING:
    from resform.deployment.flight_config import DroneConfig, FlightConfig

__all__ = ["Hardware", "make_pose_source"]

logger = logging.getLogger(__name__)


def make_pose_source(cfg: FlightConfig,
                     providers: Mapping[str, PoseProvider] | None = None) -> PoseSource:
    """The (not yet started) pose source of ``cfg.mocap``: the NatNet client, or a simulated
    source over ``providers`` (rigid-body name -> provider, e.g. fake drones)."""
    m = cfg.mocap
    if m.kind == "natnet":
        from resform.deployment.natnet_source import NatNetPoseSource

        # one NatNet client in the runtime, the built-in one (docs/flight.md says why)
        ids = [d.rigid_body_id for d in cfg.drones]
        bodies = ({d.rigid_body: d.rigid_body_id for d in cfg.drones}
                  if all(i is not None for i in ids) else None)
        return NatNetPoseSource(m.server, m.command_port, local_address=m.local_address,
                                bodies=bodies, axes=m.axes, scale=m.scale,  # type: ignore
                                connect_timeout=m.connect_timeout)
    from resform.deployment.simulated_mocap import SimulatedPoseSource

    if providers is None:
        raise FlightError("mocap.kind = 'simulated' needs fake_tello drones (or pose providers "
                          "handed to the runtime)")
    return SimulatedPoseSource(providers, rate_hz=m.rate_hz,
                               position_noise_std=m.position_noise_std, seed=0)


class Hardware:
    """Builds (lazily) and owns the links, socket, fakes and pose source of ``cfg``.

    ``swarm``: a ``TelloSwarmSocket`` to use instead of opening one (not closed here);
    ``pose_providers``: rigid-body name -> provider for ``mocap.kind = "simulated"`` (default:
    the fake drones, once :meth:`start_fakes` made them).
    """

    def __init__(self, cfg: FlightConfig, *, swarm: Any = None,
                 pose_providers: Mapping[str, PoseProvider] | None = None) -> None:
        self.cfg = cfg
        self._swarm = swarm
        self._providers = dict(pose_providers) if pose_providers is not None else None
        #: drone name -> its started FakeTello (``link = "fake_tello"``)
        self.fakes: dict[str, Any] = {}
        self._owned: list[Callable[[], None]] = []

    def swarm(self) -> Any:
        """The Tellos' shared socket (opened on first use; loopback for fake drones)."""
        if self._swarm is None:
            from resform.deployment.tello_swarm import TelloSwarmSocket

            t = self.cfg.tello
            local = "127.0.0.1" if all(d.link == "fake_tello" for d in self.cfg.drones) \
                else t.local_address
            self._swarm = TelloSwarmSocket(local, t.command_port, t.state_port)
            self._owned.append(self._swarm.close)
        return self._swarm

    def start_fakes(self, drones: list[DroneConfig]) -> None:
        """Start a FakeTello for each ``fake_tello`` drone of ``drones`` at its ``start``
        pose, its rc 100 the speed the configured rc gain assumes."""
        from resform.deployment.fake_tello import FakeTello

        for d in drones:
            if d.link != "fake_tello" or d.name in self.fakes:
                continue
            gain = d.rc_gain or self.cfg.tello.rc_gain
            fake = FakeTello(d.ip, d.port, state_port=self.swarm().state_address[1],
                             initial_pose=d.start or (0.0, 0.0, 0.0, 0.0),
                             max_speed=100.0 / gain, takeoff_duration=1.0, land_speed=1.0,
                             name=f"fake-{d.name}").start()
            self.fakes[d.name] = fake
            self._owned.append(fake.stop)

    def link(self, d: DroneConfig) -> DroneLink:
        """A new (not yet connected) link to drone ``d``: a Crazyflie through cflib, else a
        Tello on the shared socket (a fake one at its fake's address)."""
        lim = self.cfg.limits
        if d.link == "crazyflie":
            from resform.deployment.crazyflie import CrazyflieLink

            link: DroneLink = CrazyflieLink(
                str(d.uri), takeoff_height=lim.takeoff_height, v_max=lim.v_max,
                yaw_rate_max=lim.yaw_rate_max, name=d.name)
        else:
            t = self.cfg.tello
            ip, port = self.fakes[d.name].address if d.name in self.fakes else (d.ip, d.port)
            link = self.swarm().link(
                ip, port, rc_gain=d.rc_gain or t.rc_gain, yaw_gain=d.yaw_gain or t.yaw_gain,
                vz_gain=d.vz_gain if d.vz_gain is not None else t.vz_gain,
                command_timeout=t.command_timeout, motion_timeout=t.motion_timeout,
                retries=t.retries, alive_timeout=t.alive_timeout, name=d.name)
        self._owned.append(link.close)
        return link

    def pose_source(self) -> PoseSource:
        """The config's pose source, started (closed with the rest); its simulated bodies
        are the given providers, else the fake drones."""
        providers = self._providers
        if providers is None and self.fakes:
            providers = {d.rigid_body: self.fakes[d.name] for d in self.cfg.drones
                         if d.name in self.fakes}
        source = make_pose_source(self.cfg, providers)
        source.start()
        self._owned.append(source.stop)
        return source

    def close(self) -> None:
        """Close everything built here, newest first (idempotent; errors are logged)."""
        while self._owned:
            fn = self._owned.pop()
            try:
                fn()
            except Exception:  # noqa: BLE001 - close the rest anyway
                logger.exception("closing %s", fn)
