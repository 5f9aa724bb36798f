"""The Crazyflie link against an in-test fake of cflib (no radio, no cflib installed), the
``crazyflie`` drone config, and one short flight of the runtime with a simulated Crazyflie."""

from __future__ import annotations

import math
import re
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import to_toml

from resform.deployment import crazyflie as cf_mod
from resform.deployment.crazyflie import CrazyflieError, CrazyflieLink, vbat_to_percent
from resform.deployment.flight import FlightRuntime
from resform.deployment.flight_config import (
    FlightConfigError,
    flight_config_dict,
    load_flight_config,
    validate_flight_dict,
)
from resform.deployment.flight_log import read_flight_log
from resform.deployment.links import DroneLink, LinkError
from resform.deployment.simulated_mocap import SimulatedPoseSource

URI = "radio://0/80/2M/E7E7E7E7E7"
FAST = {"takeoff_duration": 0.05, "land_duration": 0.05, "estimator_settle_s": 0.01,
        "extpos_timeout": 0.3, "velocity_timeout": None, "rw_cache": None}


# ------------------------------------------------------------------------------------------
# a fake cflib: records every call in one list, lets the test fire log packets
# ------------------------------------------------------------------------------------------


class FakeSim:
    """A point-mass Crazyflie: high-level take-off/land move z linearly, velocity set-points
    integrate (world frame), stop set-points drop it to the floor. Thread-safe."""

    def __init__(self, pose: tuple[float, float, float, float]) -> None:
        self.lock = threading.Lock()
        self.pos = np.array(pose[:3], dtype=float)
        self.yaw = float(pose[3])
        self.ground = float(pose[2])
        self.mode = "ground"
        self.t = time.monotonic()
        self.hl: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)  # z0, z1, t0, T
        self.vel = np.zeros(3)
        self.yawrate = 0.0  # rad/s, CCW

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self.t = now - self.t, now
        if self.mode == "hl":
            z0, z1, t0, dur = self.hl
            self.pos[2] = z0 + (z1 - z0) * min((now - t0) / dur, 1.0)
        elif self.mode == "vel":
            self.pos += self.vel * dt
            self.yaw += self.yawrate * dt

    def command(self, kind: str, *args: float) -> None:
        with self.lock:
            self._advance()
            if kind == "hl":
                self.mode, self.hl = "hl", (self.pos[2], args[0], time.monotonic(), args[1])
            elif kind == "vel":
                self.mode = "vel"
                self.vel = np.array(args[:3])
                self.yawrate = math.radians(args[3])  # new cflib: deg/s, CCW positive
            elif kind == "off":
                self.mode = "ground"
                self.pos[2] = self.ground

    def pose(self) -> tuple[float, float, float, float]:
        with self.lock:
            self._advance()
            return (*self.pos.tolist(), self.yaw)


class FakeCaller:
    def __init__(self) -> None:
        self.callbacks: list = []

    def add_callback(self, cb) -> None:
        self.callbacks.append(cb)

    def call(self, *args) -> None:
        for cb in list(self.callbacks):
            cb(*args)


class FakeCflib:
    """The slice of cflib's API that :class:`CrazyflieLink` uses. ``new_yaw`` models cflib
    releases whose commander module defines ``TYPE_VELOCITY_WORLD_LEGACY``."""

    def __init__(self, *, new_yaw: bool = True, vbat: float = 4.0, yaw_deg: float = 0.0,
                 auto_log: bool = True, log_hz: float | None = None,
                 open_block: threading.Event | None = None,
                 sims: dict[str, FakeSim] | None = None) -> None:
        self.calls: list[tuple] = []
        self.vbat, self.yaw_deg = vbat, yaw_deg
        self.auto_log, self.log_hz, self.open_block = auto_log, log_hz, open_block
        self.sims = sims or {}
        self.confs: list = []
        self.cfs: list = []
        fake = self
        commander = SimpleNamespace()
        if new_yaw:
            commander.TYPE_VELOCITY_WORLD_LEGACY = 1
        self.crtp = SimpleNamespace(init_drivers=lambda: fake.calls.append(("init_drivers",)))

        class LogConfig:
            def __init__(self, name: str, period_in_ms: int) -> None:
                self.name, self.period_in_ms = name, period_in_ms
                self.variables: list[tuple[str, str | None]] = []
                self.data_received_cb, self.error_cb = FakeCaller(), FakeCaller()
                self.started = False
                self._stop = threading.Event()

            def add_variable(self, name: str, fetch_as: str | None = None) -> None:
                self.variables.append((name, fetch_as))

            def start(self) -> None:
                fake.calls.append(("log.start", self.name))
                self.started = True
                fake.confs.append(self)
                if fake.auto_log:
                    fake.fire()
                if fake.log_hz:
                    threading.Thread(target=self._run, daemon=True).start()

            def _run(self) -> None:
                while not self._stop.wait(1.0 / fake.log_hz):
                    fake.fire()

            def stop(self) -> None:
                fake.calls.append(("log.stop",))
                self.started = False
                self._stop.set()

        class Crazyflie:
            def __init__(self, rw_cache: str | None = None) -> None:
                fake.calls.append(("Crazyflie", rw_cache))
                fake.cfs.append(self)
                self.sim: FakeSim | None = None
                rec = fake.calls.append

                def sim(kind: str, *args: float) -> None:
                    if self.sim is not None:
                        self.sim.command(kind, *args)

                def param_set(name: str, value: str) -> None:
                    rec(("param", name, value))

                def takeoff(height: float, duration: float, **kw) -> None:
                    rec(("hl.takeoff", height, duration, kw))
                    sim("hl", height, duration)

                def land(height: float, duration: float) -> None:
                    rec(("hl.land", height, duration))
                    sim("hl", height, duration)

                def hl_stop() -> None:
                    rec(("hl.stop",))
                    sim("off")

                def velocity(vx: float, vy: float, vz: float, yawrate: float) -> None:
                    rec(("velocity", vx, vy, vz, yawrate))
                    sim("vel", vx, vy, vz, yawrate)

                def stop_setpoint() -> None:
                    rec(("stop_setpoint",))
                    sim("off")

                self.param = SimpleNamespace(set_value=param_set)
                self.log = SimpleNamespace(add_config=lambda conf: rec(
                    ("log.add_config", conf.name, tuple(v for v, _ in conf.variables))))
                self.high_level_commander = SimpleNamespace(takeoff=takeoff, land=land,
                                                            stop=hl_stop)
                self.commander = SimpleNamespace(
                    send_velocity_world_setpoint=velocity,
                    send_notify_setpoint_stop=lambda: rec(("notify_setpoint_stop",)),
                    send_stop_setpoint=stop_setpoint)
                self.extpos = SimpleNamespace(
                    send_extpos=lambda x, y, z: rec(("extpos", x, y, z)))

        class SyncCrazyflie:
            def __init__(self, uri: str, cf=None) -> None:
                fake.calls.append(("SyncCrazyflie", uri))
                self.uri, self.cf = uri, cf
                cf.sim = fake.sims.get(uri)

            def open_link(self) -> None:
                if fake.open_block is not None:
                    fake.open_block.wait()
                fake.calls.append(("open_link", self.uri))

            def wait_for_params(self) -> None:
                fake.calls.append(("wait_for_params",))

            def close_link(self) -> None:
                fake.calls.append(("close_link", self.uri))

        self.crazyflie = SimpleNamespace(
            Crazyflie=Crazyflie, syncCrazyflie=SimpleNamespace(SyncCrazyflie=SyncCrazyflie),
            log=SimpleNamespace(LogConfig=LogConfig), commander=commander)

    def fire(self, vbat: float | None = None, yaw_deg: float | None = None) -> None:
        """One log packet on every started log block."""
        data = {"pm.vbat": self.vbat if vbat is None else vbat,
                "stabilizer.yaw": self.yaw_deg if yaw_deg is None else yaw_deg}
        for conf in self.confs:
            if conf.started:
                conf.data_received_cb.call(int(time.monotonic() * 1000), data, conf)

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]

    def of(self, name: str) -> list[tuple]:
        return [c for c in self.calls if c[0] == name]


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def make_link(fake: FakeCflib, **kw) -> CrazyflieLink:
    return CrazyflieLink(URI, cflib=fake, name="cf1", **{**FAST, **kw})


def flying_link(fake: FakeCflib, **kw) -> CrazyflieLink:
    """Connected, taken off (extpos forwarded) and hovering."""
    link = make_link(fake, **kw)
    link.connect(timeout=1.0)
    link.send_mocap_pose((0.0, 0.0, 0.0), 0.0)
    link.takeoff()
    assert link.state == "hovering" and link.flush()
    return link


def last_velocity(link: CrazyflieLink, fake: FakeCflib) -> tuple:
    """The last velocity set-point the link's sender thread handed to cflib."""
    assert link.flush()
    return fake.of("velocity")[-1]


# ------------------------------------------------------------------------------------------
# the link
# ------------------------------------------------------------------------------------------


def test_connect_sequence_and_battery() -> None:
    fake = FakeCflib(vbat=4.0)
    link = make_link(fake)
    assert not link.is_alive() and link.battery(query=True) is None
    link.connect(timeout=1.0)
    assert fake.names() == ["init_drivers", "Crazyflie", "SyncCrazyflie", "open_link",
                            "wait_for_params", "param", "param", "log.add_config", "log.start"]
    assert fake.of("SyncCrazyflie") == [("SyncCrazyflie", URI)]
    assert fake.of("param") == [("param", "commander.enHighLevel", "1"),
                                ("param", "stabilizer.estimator", "2")]
    assert fake.of("log.add_config") == [("log.add_config", "resform", ("pm.vbat",))]
    assert fake.confs[0].period_in_ms == 100
    assert link.is_alive() and link.battery(query=True) == 83 and link.battery(query=False) == 83
    link.connect(timeout=1.0)  # idempotent
    other = make_link(fake, use_extpos=False)
    other.connect(timeout=1.0)  # init_drivers once per process, no estimator switch
    assert fake.names().count("init_drivers") == 1
    assert ("param", "stabilizer.estimator", "2") not in fake.calls[9:]
    for lk in (link, other):
        lk.close()
        lk.close()  # idempotent
    assert len(fake.of("close_link")) == 2 and not link.is_alive()
    with pytest.raises(LinkError, match="closed"):
        link.send_velocity_world((0.1, 0.0, 0.0), 0.0, 0.0)


def test_takeoff_and_land_sequence() -> None:
    fake = FakeCflib()
    link = make_link(fake)
    link.connect(timeout=1.0)
    with pytest.raises(LinkError, match="no external position"):
        link.takeoff()  # a mocap-less Crazyflie must not take off
    assert link.state == "connected"
    link.hold()  # on the ground: dropped
    link.send_mocap_pose((1.0, 2.0, 0.05), 0.3)
    assert link.flush()
    fake.calls.clear()
    link.takeoff()
    assert fake.calls == [
        ("param", "kalman.initialX", "1.0000"), ("param", "kalman.initialY", "2.0000"),
        ("param", "kalman.initialZ", "0.0500"), ("param", "kalman.initialYaw", "0.3000"),
        ("param", "kalman.resetEstimation", "1"), ("param", "kalman.resetEstimation", "0"),
        ("hl.takeoff", pytest.approx(1.05), 0.05, {"yaw": None})]
    assert link.state == "hovering"
    link.send_mocap_pose((1.0, 2.0, 1.0), 0.0)
    assert link.flush() and fake.calls[-1] == ("extpos", 1.0, 2.0, 1.0)
    link.send_velocity_world((0.2 * math.cos(0.3), 0.2 * math.sin(0.3), 0.0), 0.0, 0.3)
    v = last_velocity(link, fake)  # forward at yaw 0.3
    assert link.state == "velocity" and v[1:3] == (pytest.approx(0.2 * math.cos(0.3)),
                                                   pytest.approx(0.2 * math.sin(0.3)))
    fake.calls.clear()
    link.land()
    assert fake.calls == [("notify_setpoint_stop",), ("hl.land", pytest.approx(0.05), 0.05),
                          ("hl.stop",)]
    assert link.state == "landed"
    link.land()  # on the ground: nothing to do
    link.send_velocity_world((0.2, 0.0, 0.0), 0.0, 0.0)  # dropped
    assert link.flush() and fake.calls[-1] == ("hl.stop",)
    link.close()


def test_land_interrupts_a_takeoff_and_emergency_stops_everything() -> None:
    fake = FakeCflib()
    link = make_link(fake, takeoff_duration=5.0)
    link.connect(timeout=1.0)
    link.send_mocap_pose((0.0, 0.0, 0.0), 0.0)
    errors: list[BaseException] = []

    def takeoff() -> None:
        try:
            link.takeoff()
        except LinkError as exc:
            errors.append(exc)

    th = threading.Thread(target=takeoff)
    th.start()
    deadline = time.monotonic() + 2.0
    while not fake.of("hl.takeoff") and time.monotonic() < deadline:
        time.sleep(0.005)
    link.send_velocity_world((0.5, 0.0, 0.0), 0.0, 0.0)  # during the take-off: dropped
    assert not fake.of("velocity")
    t0 = time.monotonic()
    link.land()
    th.join(2.0)
    assert time.monotonic() - t0 < 1.0 and errors and "interrupted" in str(errors[0])
    assert link.state == "landed"

    fake2 = FakeCflib()
    link2 = flying_link(fake2)
    link2.send_velocity_world((0.3, 0.0, 0.0), 0.0, 0.0)
    assert last_velocity(link2, fake2)[1] == pytest.approx(0.3)
    link2.emergency()
    assert fake2.names()[-2:] == ["stop_setpoint", "hl.stop"] and link2.state == "emergency"
    n = len(fake2.calls)
    link2.send_velocity_world((0.3, 0.0, 0.0), 0.0, 0.0)  # would override the stop: dropped
    link2.hold()
    time.sleep(0.05)
    assert link2.flush() and len(fake2.calls) == n
    with pytest.raises(LinkError):
        link2.land()
    CrazyflieLink(URI, cflib=fake2).emergency()  # never connected: no raise
    link.close()
    link2.close()


@pytest.mark.parametrize("new_yaw, sign", [(True, 1.0), (False, -1.0)])
def test_world_setpoint_and_yaw_rate(new_yaw: bool, sign: float) -> None:
    fake = FakeCflib(new_yaw=new_yaw)
    link = flying_link(fake)
    assert link.yaw_rate_sign == sign
    # the set-point is world-frame: sent as it is, whatever the heading that comes with it
    for yaw in (0.0, math.pi / 2, 2.1):
        link.send_velocity_world((0.3, -0.7, 0.1), 0.0, yaw)
        assert last_velocity(link, fake)[1:4] == (pytest.approx(0.3), pytest.approx(-0.7),
                                                  pytest.approx(0.1))
    # yaw rate: rad/s CCW -> deg/s, CCW positive for new cflib, negated for the legacy one
    link.send_velocity_world((0.0, 0.0, 0.0), 0.2, 0.0)
    assert last_velocity(link, fake)[4] == pytest.approx(sign * math.degrees(0.2))
    link.send_velocity_world((0.0, 0.0, 0.0), -0.1, 0.0)
    assert last_velocity(link, fake)[4] == pytest.approx(-sign * math.degrees(0.1))
    link.close()
    forced = make_link(FakeCflib(new_yaw=True), yaw_rate_sign=-1.0)
    forced.connect(timeout=1.0)
    assert forced.yaw_rate_sign == -1.0
    forced.close()


def test_velocity_clipping_and_bad_values() -> None:
    fake = FakeCflib()
    link = flying_link(fake, v_max=(1.0, 0.8, 0.5), yaw_rate_max=0.6)
    link.send_velocity_world((3.0, -2.0, 2.0), -5.0, 0.0)
    assert last_velocity(link, fake)[1:] == (1.0, -0.8, 0.5, pytest.approx(-math.degrees(0.6)))
    link.send_velocity_world((0.0, 0.0, -9.0), 9.0, 0.0)
    assert last_velocity(link, fake)[1:] == (0.0, 0.0, -0.5, pytest.approx(math.degrees(0.6)))
    link.send_velocity_world((float("nan"), 0.3, 0.1), 0.0, 0.0)  # non-finite: hover
    assert last_velocity(link, fake)[1:] == (0.0, 0.0, 0.0, 0.0)
    link.close()


def test_battery_from_vbat_log() -> None:
    assert [vbat_to_percent(v) for v in (3.0, 3.6, 4.2, 2.5, 4.5, None, float("nan"))] == \
        [0, 50, 100, 0, 100, None, None]
    clock = Clock()
    fake = FakeCflib(vbat=3.9)
    link = make_link(fake, clock=clock)
    link.connect(timeout=1.0)
    assert link.battery(query=True) == 75
    fake.fire(vbat=3.6)
    assert link.battery(query=True) == 50
    fake.fire(vbat=3.12)
    assert link.battery(query=False) == 10
    clock.t += 0.6  # no packet for longer than alive_timeout: unknown
    assert link.battery(query=True) is None
    link.close()


def test_is_alive_follows_the_log_stream() -> None:
    clock = Clock()
    fake = FakeCflib()
    link = make_link(fake, clock=clock, alive_timeout=0.5)
    link.connect(timeout=1.0)
    assert link.is_alive()
    clock.t += 0.4
    assert link.is_alive()
    clock.t += 0.2  # 0.6 s without a log packet
    assert not link.is_alive()
    fake.fire()
    assert link.is_alive()
    link.close()


def test_keepalive_hovers_a_stalled_loop() -> None:
    fake = FakeCflib()
    link = flying_link(fake, velocity_timeout=0.05, keepalive_interval=0.01)
    link.send_velocity_world((0.4, 0.0, 0.0), 0.0, 0.0)
    time.sleep(0.3)
    vel = fake.of("velocity")
    assert vel[0][1] == pytest.approx(0.4) and len(vel) >= 5
    assert all(v[1:] == (0.0, 0.0, 0.0, 0.0) for v in vel[1:])
    link.land()
    n = len(fake.of("velocity"))
    time.sleep(0.1)
    assert len(fake.of("velocity")) == n  # not while landed
    link.close()


def test_connect_timeout_and_missing_cflib(monkeypatch: pytest.MonkeyPatch) -> None:
    gate = threading.Event()
    fake = FakeCflib(open_block=gate)
    link = make_link(fake)
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="no answer"):
        link.connect(timeout=0.1)
    assert time.monotonic() - t0 < 1.0 and not link.is_alive()
    gate.set()  # the link opens late: released, not leaked
    deadline = time.monotonic() + 2.0
    while not fake.of("close_link") and time.monotonic() < deadline:
        time.sleep(0.005)
    assert fake.of("close_link")
    link.close()

    no_log = make_link(FakeCflib(auto_log=False))
    with pytest.raises(LinkError, match="no answer"):
        no_log.connect(timeout=0.1)  # a link with no telemetry does not count as connected
    no_log.close()

    monkeypatch.setitem(sys.modules, "cflib", None)
    link = CrazyflieLink(URI, cflib=None)
    with pytest.raises(CrazyflieError, match=re.escape("pip install cflib")) as err:
        link.connect(timeout=0.5)
    assert isinstance(err.value, LinkError) and isinstance(err.value.__cause__, ImportError)
    with pytest.raises(ValueError, match="URI"):
        CrazyflieLink("bluetooth://cf")
    assert isinstance(link, DroneLink)


# ------------------------------------------------------------------------------------------
# config
# ------------------------------------------------------------------------------------------


def _crazyflie_raw(n: int = 5) -> dict:
    """The paper's flight with its first ``n`` drones as Crazyflies (no ip, a uri each)."""
    raw = flight_config_dict("paper_flight")
    for k, d in enumerate(raw["drones"][:n]):
        d.pop("ip", None)
        d.pop("port", None)
        d.update(link="crazyflie", uri=f"radio://0/80/2M/E7E7E7E7{k:02X}")
    return raw


def test_crazyflie_config_loads(tmp_path: Path) -> None:
    raw = _crazyflie_raw(2)  # leader and f2 Crazyflies, three Tellos: a mixed real flight
    raw["drones"][1]["ip"] = "192.168.1.50"  # optional on a crazyflie, and unused
    path = tmp_path / "cf_flight.toml"
    path.write_text(to_toml(raw))
    cfg = load_flight_config(path)
    leader, f2, f3 = cfg.drones[:3]
    assert (leader.link, leader.uri, leader.ip) == ("crazyflie", "radio://0/80/2M/E7E7E7E700",
                                                    "")
    assert (f2.uri, f2.ip) == ("radio://0/80/2M/E7E7E7E701", "192.168.1.50")
    assert (f3.link, f3.uri, f3.ip) == ("tello", None, "192.168.1.203")
    all_cf = validate_flight_dict(_crazyflie_raw(5))  # no ip anywhere: no duplicate address
    assert [d.link for d in all_cf.drones] == ["crazyflie"] * 5
    for scheme in ("usb://0", "udp://127.0.0.1:19850", "tcp://127.0.0.1:5000"):
        raw = _crazyflie_raw(1)
        raw["drones"][0]["uri"] = scheme
        assert validate_flight_dict(raw).leader.uri == scheme
    tello = load_flight_config("paper_flight")  # unchanged for Tellos
    assert all(d.uri is None and d.link == "tello" for d in tello.drones)


def _no_uri(r: dict) -> None:
    r["drones"][0].pop("uri")


def _no_uri_but_ip(r: dict) -> None:
    r["drones"][0].pop("uri")
    r["drones"][0]["ip"] = "192.168.1.201"


def _same_uri(r: dict) -> None:
    r["drones"][2].pop("ip")
    r["drones"][2].update(link="crazyflie", uri=r["drones"][0]["uri"])


@pytest.mark.parametrize("mutate, field, says", [
    (_no_uri, "drones[0].uri", "missing"),
    (_no_uri_but_ip, "drones[0].link", "uri"),
    (lambda r: r["drones"][0].update(uri="bluetooth://E7"), "drones[0].uri", "radio://"),
    (lambda r: r["drones"][0].update(uri="radio://"), "drones[0].uri", "radio://"),
    (lambda r: r["drones"][0].update(uri=7), "drones[0].uri", "string"),
    (lambda r: r["drones"][1].update(uri="radio://0/80/2M/E7"), "drones[1].uri",
     "only a crazyflie"),
    (_same_uri, "drones[2].uri", "duplicate uri"),
    (lambda r: r["drones"][0].update(ip="10.0.0.999"), "drones[0].ip", "IPv4"),
])
def test_crazyflie_config_errors_name_the_field(mutate, field: str, says: str) -> None:
    raw = _crazyflie_raw(1)  # the leader a Crazyflie, the followers Tellos
    mutate(raw)
    with pytest.raises(FlightConfigError, match=re.escape(f"flight config field '{field}'")) \
            as err:
        validate_flight_dict(raw)
    assert says in str(err.value)


def test_crazyflie_and_fake_tello_do_not_mix() -> None:
    raw = flight_config_dict("paper_flight_fake")
    d = raw["drones"][0]
    d.pop("ip", None)
    d.pop("port", None)
    d.pop("start", None)
    d.update(link="crazyflie", uri=URI)
    with pytest.raises(FlightConfigError, match="mix of fake_tello and crazyflie links"):
        validate_flight_dict(raw)


# ------------------------------------------------------------------------------------------
# the runtime with a simulated Crazyflie
# ------------------------------------------------------------------------------------------


class _NoPolicy:
    """The leader flies alone: the policy is never called."""

    path = Path("no-policy.onnx")
    metadata: dict = {}
    n_max = 6
    v_max = 1.0

    def __call__(self, self_obs, nbr_obs, nbr_mask):
        return np.zeros((len(self_obs), 4), np.float32)


def test_runtime_flies_a_crazyflie(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``link = "crazyflie"`` through the runtime: the link is built from the config, the
    mocap pose reaches it every tick, and the world velocity the simulated Crazyflie
    flies is the runtime's command, whatever its heading."""
    raw = _crazyflie_raw(1)
    raw["drones"] = raw["drones"][:1]
    raw["formation"]["offsets"] = []
    raw["attackers"] = []
    raw["mocap"] = {"kind": "simulated"}
    raw["limits"].update(takeoff_height=0.4, hover_settle_s=0.5, connect_timeout=2.0,
                         land_timeout=5.0)
    raw["mission"]["duration"] = 2.0
    cfg = validate_flight_dict(raw)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))  # cflib's TOC cache
    sim = FakeSim((0.0, -1.5, 0.02, 1.2))  # heading 1.2 rad: body and world axes differ
    fake = FakeCflib(log_hz=20.0, sims={cfg.leader.uri: sim})
    monkeypatch.setattr(cf_mod, "load_cflib", lambda: fake)
    src = SimulatedPoseSource({cfg.leader.rigid_body: sim}, rate_hz=120.0)
    try:
        rt = FlightRuntime(cfg, policy=_NoPolicy(), pose_source=src,
                           log_path=tmp_path / "cf.jsonl")
        res = rt.run()
    finally:
        src.stop()
    assert res.reason == "completed", res.events
    assert isinstance(rt.links["leader"], CrazyflieLink) and rt.links["leader"].state == "closed"
    names = fake.names()
    assert names.index("hl.takeoff") < names.index("velocity") < names.index("hl.land")
    takeoff = fake.of("hl.takeoff")[0]
    assert takeoff[1] == pytest.approx(0.02 + 0.4, abs=0.01)  # the floor's z + takeoff_height
    ext = np.array([c[1:] for c in fake.of("extpos")])
    assert len(ext) > 60 and np.abs(ext[0] - [0.0, -1.5, 0.02]).max() < 0.01
    log = read_flight_log(res.log_path)
    m = log.phase_mask("mission")
    track = np.linalg.norm(log.pos[m, 0] - log.ref[m], axis=1)
    assert log.ref[m, 1].max() - log.ref[m, 1].min() > 1.0  # 2 s of the 2 m line (+y)
    assert track[log.mt[m] > 0.8].max() < 0.15, track.max()
    vel = np.array([c[1:4] for c in fake.of("velocity")])
    assert vel[:, 1].max() > 0.5 and np.abs(vel[:, 0]).max() < 0.3  # along world +y
