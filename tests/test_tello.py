"""Tello link against fake Tellos on loopback (127.0.0.x only, ephemeral ports)."""

from __future__ import annotations

import inspect
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from resform.deployment.crazyflie import CrazyflieLink
from resform.deployment.fake_tello import FakeTello
from resform.deployment.links import DroneLink
from resform.deployment.tello import TelloError, TelloLink, TelloSwarmSocket, TelloTimeout
from resform.deployment.tello_protocol import parse_state, velocity_to_rc

FAST = {"takeoff_duration": 0.2, "land_speed": 4.0}


def wait_for(cond: Callable[[], bool], timeout: float = 2.0, period: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(period)
    return cond()


@pytest.fixture
def swarm() -> Iterator[TelloSwarmSocket]:
    sw = TelloSwarmSocket("127.0.0.1", 0, 0)
    yield sw
    sw.close()


_CLEANUP: list[TelloLink | FakeTello] = []


@pytest.fixture(autouse=True)
def _cleanup() -> Iterator[None]:
    yield
    while _CLEANUP:
        obj = _CLEANUP.pop()
        if isinstance(obj, FakeTello):
            obj.stop()
            assert not obj.running
        else:
            obj.close()


@pytest.fixture
def make_fake(swarm: TelloSwarmSocket) -> Callable[..., FakeTello]:
    def make(ip: str = "127.0.0.2", **kwargs) -> FakeTello:
        opts = {**FAST, **kwargs}
        fake = FakeTello(ip, 0, state_port=swarm.state_address[1], **opts).start()
        _CLEANUP.append(fake)
        return fake

    return make


def make_link(swarm: TelloSwarmSocket, fake: FakeTello, **kwargs) -> TelloLink:
    opts = {"command_timeout": 0.5, "retries": 0, "late_reply_grace": 1.0, **kwargs}
    link = swarm.link(*fake.address, **opts)
    _CLEANUP.append(link)
    return link


# ------------------------------------------------------------------------------------------
# pure conversion / parsing
# ------------------------------------------------------------------------------------------


def test_velocity_to_rc_signs_and_clipping() -> None:
    g, yg = 100.0, 50.0
    assert velocity_to_rc(0.5, 0, 0, 0, g, yg) == (0, 50, 0, 0)  # forward -> b > 0
    assert velocity_to_rc(0, 0.3, 0, 0, g, yg) == (-30, 0, 0, 0)  # left -> a < 0 (a is +right)
    assert velocity_to_rc(0, -0.3, 0, 0, g, yg) == (30, 0, 0, 0)
    assert velocity_to_rc(0, 0, 0.2, 0, g, yg) == (0, 0, 20, 0)  # up -> c > 0
    assert velocity_to_rc(0, 0, 0, 1.0, g, yg) == (0, 0, 0, -50)  # CCW -> d < 0 (d is +CW)
    assert velocity_to_rc(5, -5, -5, -5, g, yg) == (100, 100, -100, 100)  # clipped
    assert velocity_to_rc(-5, 5, 5, 5, g, yg) == (-100, -100, 100, -100)
    assert velocity_to_rc(0.114, 0, 0, 0, g, yg) == (0, 11, 0, 0)  # rounded to int
    assert velocity_to_rc(math.nan, math.inf, 0.1, -math.inf, g, yg) == (0, 0, 10, 0)
    assert velocity_to_rc(0, 0, 0.2, 0, g, yg, vz_gain=50.0) == (0, 0, 10, 0)
    assert all(isinstance(v, int) for v in velocity_to_rc(0.123, 0.456, 0.7, 0.1))


def test_parse_state() -> None:
    text = "mid:-1;x:0;y:0;z:0;mpry:0,0,0;pitch:1;roll:-2;yaw:30;bat:87;baro:12.50;\r\n"
    state = parse_state(text)
    assert state is not None
    assert state["bat"] == 87 and state["yaw"] == 30 and state["baro"] == 12.5
    assert state["mpry"] == "0,0,0"
    assert parse_state("") is None
    assert parse_state("garbage without colons") is None
    assert parse_state("bat:87;nonsense;") is None


@pytest.mark.parametrize("driver", [TelloLink, CrazyflieLink])
def test_drivers_implement_the_drone_link_signatures(driver: type) -> None:
    """Each abstract method of the protocol, implemented with exactly its signature (names,
    kinds, defaults, annotations): a driver whose ``battery`` lacks the ``query`` argument the
    runtime passes, or that still takes body-frame velocities, fails here."""
    abstract = sorted(DroneLink.__abstractmethods__)
    assert "send_velocity_world" in abstract and "battery" in abstract
    assert not getattr(driver, "__abstractmethods__", None)
    for name in abstract:
        want = inspect.signature(getattr(DroneLink, name))
        got = inspect.signature(getattr(driver, name))
        assert got == want, f"{driver.__name__}.{name}{got} != DroneLink.{name}{want}"
    # no leftover body-frame entry point or pose hook the runtime would not call
    assert not {"send_velocity_body", "set_yaw", "send_external_position"} & set(dir(driver))


# ------------------------------------------------------------------------------------------
# against fakes
# ------------------------------------------------------------------------------------------


def test_world_velocity_is_flown_in_the_body_frame(swarm, make_fake) -> None:
    fake = make_fake("127.0.0.3")
    link = make_link(swarm, fake, rc_gain=100.0)
    link.connect(timeout=2.0)
    link.send_velocity_world((0.3, 0.0, 0.1), 0.0, math.pi / 2)  # east, the drone faces north
    assert wait_for(lambda: fake.rc == (30, 0, 10, 0))  # east is its right: a = +30
    link.send_velocity_world((0.0, 0.3, 0.0), 0.0, math.pi / 2)
    assert wait_for(lambda: fake.rc == (0, 30, 0, 0))  # north is its forward: b = +30
    link.send_mocap_pose((1.0, 2.0, 0.5), 0.3)  # ignored: nothing is sent
    link.hold()
    assert wait_for(lambda: fake.rc == (0, 0, 0, 0))


def test_fake_command_delay_acts_rc_late_and_in_order(swarm, make_fake) -> None:
    """``command_delay``: an rc command acts that long after it arrives (the physics steps
    at 50 Hz, so within a step of it), the commands in order; a bad delay is refused."""
    fake = make_fake("127.0.0.4", command_delay=0.3)
    link = make_link(swarm, fake, rc_gain=100.0)
    link.connect(timeout=2.0)
    t0 = time.monotonic()
    link.send_velocity_world((0.2, 0.0, 0.0), 0.0, math.pi / 2)
    time.sleep(0.15)
    link.send_velocity_world((0.4, 0.0, 0.0), 0.0, math.pi / 2)
    assert fake.rc == (0, 0, 0, 0)  # nothing acts yet
    assert wait_for(lambda: fake.rc == (20, 0, 0, 0), timeout=1.0, period=0.005)
    assert time.monotonic() - t0 > 0.25
    assert wait_for(lambda: fake.rc == (40, 0, 0, 0), timeout=1.0)
    assert time.monotonic() - t0 > 0.4
    with pytest.raises(ValueError, match="command_delay"):
        FakeTello("127.0.0.5", 0, command_delay=-0.1)


def test_connect_takeoff_rc_land(swarm, make_fake) -> None:
    fake = make_fake("127.0.0.2")
    link = make_link(swarm, fake, rc_gain=100.0, yaw_gain=100.0 / math.radians(100.0))
    link.connect(timeout=2.0)
    assert link.connected and fake.sdk_mode
    link.takeoff()
    assert fake.flying
    assert fake.pose()[2] == pytest.approx(0.8, abs=1e-6)

    # forward + left + CCW yaw, sent at 20 Hz for 0.6 s
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.6:
        link.send_velocity_world((0.5, 0.3, 0.0), 0.5, 0.0)  # heading 0: body = world
        time.sleep(0.05)
    assert fake.rc == (-30, 50, 0, -29)
    assert "rc -30 50 0 -29" in fake.received()
    x, y, z, yaw = fake.pose()
    assert x > 0.1 and y > 0.05 and yaw > 0.05  # ENU: forward=+x, left=+y, CCW=+yaw at yaw 0
    assert z == pytest.approx(0.8, abs=1e-6)

    link.hold()
    assert wait_for(lambda: fake.rc == (0, 0, 0, 0))
    link.land()
    assert not fake.flying and fake.pose()[2] == pytest.approx(0.0)
    assert link.stats()["malformed_replies"] == 0
    link.close()
    link.close()  # idempotent


def test_five_fakes_routed_by_source_address(swarm, make_fake) -> None:
    ips = [f"127.0.0.{i}" for i in range(2, 7)]
    fakes = [make_fake(ip, battery=50 + i) for i, ip in enumerate(ips)]
    links = [make_link(swarm, f) for f in fakes]
    for link in links:
        link.connect(timeout=2.0)

    results: dict[int, int | None] = {}
    errors: list[BaseException] = []

    def query(i: int) -> None:
        try:
            for _ in range(5):
                value = links[i].command("battery?", expect=lambda r: r.isdigit())
                assert int(value) == 50 + i, (i, value)
            results[i] = int(value)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=query, args=(i,)) for i in range(5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert not errors, errors
    assert results == {i: 50 + i for i in range(5)}

    # state packets are routed per source ip as well
    assert wait_for(lambda: all(link.state() is not None for link in links))
    assert [link.battery(query=False) for link in links] == [50 + i for i in range(5)]

    # distinct rc set-points reach the right drone
    for i, link in enumerate(links):
        link.send_rc(i, -i, 2 * i, 0)
    assert wait_for(lambda: all(f.rc == (i, -i, 2 * i, 0) for i, f in enumerate(fakes)))
    assert swarm.unrouted_datagrams == 0
    for link in links:
        link.close()


def test_late_ok_is_not_taken_as_next_answer(swarm, make_fake) -> None:
    fake = make_fake("127.0.0.3")
    link = make_link(swarm, fake, late_reply_grace=1.0)
    link.connect(timeout=2.0)

    fake.reply_delay = 0.5
    with pytest.raises(TelloTimeout):
        link.command("streamon", timeout=0.15)  # its 'ok' arrives ~0.35 s too late
    fake.reply_delay = 0.0
    # 'bogus' is answered 'error'; taking the late 'ok' would return 'ok' instead
    with pytest.raises(TelloError) as info:
        link.command("bogus")
    assert info.value.reply == "error"
    assert link.stale_replies == 1

    # a late reply already sitting in the queue is drained before the next command
    fake.reply_delay = 0.3
    with pytest.raises(TelloTimeout):
        link.command("streamoff", timeout=0.1)
    fake.reply_delay = 0.0
    time.sleep(0.4)
    with pytest.raises(TelloError):
        link.command("bogus")
    assert link.stale_replies == 2
    assert link.command("streamon") == "ok"


def test_late_ok_rejected_by_query_validation_without_grace(swarm, make_fake) -> None:
    fake = make_fake("127.0.0.4", battery=42)
    link = make_link(swarm, fake, late_reply_grace=0.0, state_port=None)
    link.connect(timeout=2.0)
    fake.reply_delay = 0.4
    with pytest.raises(TelloTimeout):
        link.command("streamon", timeout=0.1)
    fake.reply_delay = 0.0
    # the late 'ok' comes first (the fake answers in order), then '42'
    assert link.command("battery?", timeout=1.0, expect=lambda r: r.isdigit()) == "42"
    assert link.malformed_replies == 1


def test_malformed_replies_do_not_crash_and_are_counted(swarm, make_fake) -> None:
    fake = make_fake("127.0.0.5")
    link = make_link(swarm, fake, late_reply_grace=0.2)
    link.connect(timeout=2.0)
    fake.malformed = True
    for cmd in ("streamon", "streamoff", "streamon", "battery?", "streamon"):
        with pytest.raises(TelloTimeout):
            link.command(cmd, timeout=0.15)
    assert link.malformed_replies >= 4  # non-UTF-8, empty, unprintable, unexpected text
    assert wait_for(lambda: swarm.malformed_states > 0)
    # garbage sent straight at the command socket from an unregistered address is dropped
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.9", 0))
        s.sendto(b"\xff\x00ok", swarm.command_address)
    assert wait_for(lambda: swarm.unrouted_datagrams == 1)
    fake.malformed = False
    assert link.command("streamon") == "ok"
    assert link.battery(query=True) == 87


def test_silent_drone_is_not_alive(swarm, make_fake) -> None:
    fake = make_fake("127.0.0.6")
    link = make_link(swarm, fake, alive_timeout=0.3)
    link.connect(timeout=2.0)
    assert wait_for(lambda: link.state() is not None)
    assert link.is_alive()
    fake.silent = True
    t0 = time.monotonic()
    assert wait_for(lambda: not link.is_alive(), timeout=1.0)
    assert time.monotonic() - t0 < 0.3 + 0.25
    with pytest.raises(TelloTimeout):
        link.command("streamon", timeout=0.1)
    assert link.battery(query=False) is None
    fake.silent = False
    assert wait_for(link.is_alive, timeout=1.0)


def test_fake_auto_lands_and_keepalive_prevents_it(swarm, make_fake) -> None:
    lonely = make_fake("127.0.0.2", auto_land_timeout=0.4)
    kept = make_fake("127.0.0.3", auto_land_timeout=0.4)
    no_keepalive = make_link(swarm, lonely, keepalive_interval=None, velocity_timeout=None)
    keepalive = make_link(swarm, kept, keepalive_interval=0.1)
    for link in (no_keepalive, keepalive):
        link.connect(timeout=2.0)
        link.takeoff()
    assert lonely.flying and kept.flying
    assert wait_for(lambda: not lonely.flying, timeout=2.0)
    assert lonely.auto_landings == 1
    time.sleep(0.3)
    assert kept.flying and kept.auto_landings == 0


def test_velocity_watchdog_holds_after_stale_setpoint(swarm, make_fake) -> None:
    fake = make_fake("127.0.0.4")
    link = make_link(swarm, fake, velocity_timeout=0.2)
    link.connect(timeout=2.0)
    link.takeoff()
    link.send_velocity_world((0.4, 0.0, 0.0), 0.0, 0.0)
    assert wait_for(lambda: fake.rc == (0, 40, 0, 0), timeout=0.5)
    assert wait_for(lambda: fake.rc == (0, 0, 0, 0), timeout=1.0)  # watchdog sent rc 0 0 0 0
    assert link.last_rc == (0, 0, 0, 0)


def test_battery_via_query_and_state(swarm, make_fake) -> None:
    fake = make_fake("127.0.0.5", battery=64)
    no_state = TelloLink(*fake.address, local_address="127.0.0.1", state_port=None)
    try:
        no_state.connect(timeout=2.0)
        assert no_state.battery(query=True) == 64  # battery? query on its own socket
        assert no_state.battery(query=False) is None
    finally:
        no_state.close()
    link = make_link(swarm, fake)
    link.connect(timeout=2.0)
    assert wait_for(lambda: link.state() is not None)
    fake.battery = 63
    assert wait_for(lambda: link.battery(query=False) == 63)


def test_emergency_stops_instantly_and_its_ok_is_discarded(swarm, make_fake) -> None:
    fake = make_fake("127.0.0.6")
    link = make_link(swarm, fake)
    link.connect(timeout=2.0)
    link.takeoff()
    link.emergency()
    assert wait_for(lambda: not fake.flying, timeout=0.5)
    assert fake.pose()[2] == pytest.approx(0.0)
    with pytest.raises(TelloError) as info:
        link.command("bogus")
    assert info.value.reply == "error"
    assert link.stale_replies == 2  # both 'ok's of the doubled emergency


def test_retries_recover_from_drops(swarm, make_fake) -> None:
    fake = make_fake("127.0.0.2", seed=1)
    link = make_link(swarm, fake, retries=8, late_reply_grace=0.3)
    link.connect(timeout=2.0)
    fake.drop_probability = 0.4
    assert link.command("battery?", timeout=0.1, expect=lambda r: r.isdigit()) == "87"
    fake.drop_probability = 0.0


def test_resources_released() -> None:
    before = threading.active_count()
    sw = TelloSwarmSocket("127.0.0.1", 0, 0)
    fake = FakeTello("127.0.0.2", 0, state_port=sw.state_address[1], **FAST)
    with fake, sw, make_link(sw, fake) as link:
        link.connect(timeout=2.0)
        addr = fake.address
    assert sw.closed and not fake.running
    assert wait_for(lambda: threading.active_count() == before)
    # the fake's port is free again
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(addr)
