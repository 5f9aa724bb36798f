"""Pose sources: frames, SimulatedPoseSource faults, NatNet over loopback against the fake server
(and the fake server cross-checked by the PyPI ``natnet`` client, where it is installed).

Network use is loopback only (127.0.0.1, unicast, ports picked by binding to port 0).
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from resform.deployment.fake_natnet import MALFORMED_KINDS, FakeNatNetServer
from resform.deployment.natnet_source import NatNetPoseSource
from resform.deployment.natnet_wire import (
    RawRigidBody,
    parse_frame_rigid_bodies,
    parse_model_definitions,
    split_packet,
)
from resform.deployment.pose import (
    MocapError,
    Pose,
    axes_matrix,
    enu_to_mocap,
    mocap_to_enu,
    quaternion_from_yaw,
    yaw_from_quaternion,
)
from resform.deployment.simulated_mocap import Fault, SimulatedPoseSource

LOCALHOST = "127.0.0.1"


class FakeDrone:
    def __init__(self, x: float, y: float, z: float, yaw: float) -> None:
        self.x, self.y, self.z, self.yaw = x, y, z, yaw

    def pose(self) -> tuple[float, float, float, float]:
        return (self.x, self.y, self.z, self.yaw)


def make_drones() -> dict[str, FakeDrone]:
    return {"cf1": FakeDrone(1.0, 2.0, 0.5, 0.3),
            "cf2": FakeDrone(-1.5, 0.25, 1.0, -2.0),
            "cf3": FakeDrone(0.0, -3.0, 1.75, 3.0)}


def wait_until(pred: Callable[[], bool], timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.005)


@pytest.fixture
def drones() -> dict[str, FakeDrone]:
    return make_drones()


@pytest.fixture
def server(drones):
    srv = FakeNatNetServer(drones, host=LOCALHOST, command_port=0, rate_hz=120.0).start()
    yield srv
    srv.stop()


@pytest.fixture
def source(server):
    src = NatNetPoseSource(LOCALHOST, server.port, local_address=LOCALHOST, axes="yup",
                           connect_timeout=2.0)
    src.start()
    src.wait_for(["cf1", "cf2", "cf3"])
    yield src
    src.stop()


# -- frames -----------------------------------------------------------------------------------


def test_yaw_quaternion_roundtrip():
    for yaw in np.linspace(-3.1, 3.1, 13):
        assert yaw_from_quaternion(quaternion_from_yaw(yaw)) == pytest.approx(yaw, abs=1e-12)
    assert yaw_from_quaternion(2.0 * quaternion_from_yaw(0.7)) == pytest.approx(0.7)
    assert math.isnan(yaw_from_quaternion([0, 0, 0, 0]))
    assert math.isnan(yaw_from_quaternion([np.nan, 0, 0, 1]))


def test_yup_to_enu_conversion():
    p, q = mocap_to_enu([1.0, 2.0, 3.0], [0, 0, 0, 1], "yup")
    np.testing.assert_allclose(p, [1.0, -3.0, 2.0])  # (x, y, z)_opti -> (x, -z, y)
    # a yaw of theta about Motive's up axis (+y) is a yaw of theta about ENU +z
    theta = 0.8
    q_opti = [0.0, math.sin(theta / 2), 0.0, math.cos(theta / 2)]
    _, q = mocap_to_enu([0, 0, 0], q_opti, "yup")
    assert yaw_from_quaternion(q) == pytest.approx(theta)
    np.testing.assert_allclose(q, quaternion_from_yaw(theta), atol=1e-12)
    p2, q2 = enu_to_mocap(*mocap_to_enu([0.3, -0.2, 1.1], q_opti, "yup", 0.001), "yup", 0.001)
    np.testing.assert_allclose(p2, [0.3, -0.2, 1.1])
    np.testing.assert_allclose(q2, q_opti)
    p, q = mocap_to_enu([1.0, 2.0, 3.0], q_opti, "zup")
    np.testing.assert_allclose(p, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(q, q_opti)
    assert np.linalg.det(axes_matrix("yup")) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        axes_matrix(np.diag([1.0, 1.0, -1.0]))  # a reflection
    with pytest.raises(ValueError):
        axes_matrix("xup")  # type: ignore[arg-type]


def test_pose_is_immutable():
    pose = Pose.from_yaw("a", [1, 2, 3], 0.5, timestamp=10.0)
    assert pose.yaw == pytest.approx(0.5)
    with pytest.raises(ValueError):
        pose.position[0] = 5.0
    with pytest.raises(AttributeError):
        pose.valid = False  # type: ignore[misc]
    assert pose.age(now=10.25) == pytest.approx(0.25)
    assert pose.is_fresh(0.3, now=10.25) and not pose.is_fresh(0.2, now=10.25)


# -- SimulatedPoseSource ----------------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_simulated_values_and_providers():
    clock = FakeClock()
    src = SimulatedPoseSource({"obj": FakeDrone(1, 2, 3, 0.4),
                               "fn": lambda: (0.0, 1.0, 2.0, -1.0),
                               "quat": lambda: (5, 6, 7, *quaternion_from_yaw(2.0))},
                              rate_hz=None, clock=clock)
    poses = src.latest()  # on-demand sample
    assert set(poses) == {"obj", "fn", "quat"}
    np.testing.assert_allclose(poses["obj"].position, [1, 2, 3])
    assert poses["obj"].yaw == pytest.approx(0.4)
    assert poses["fn"].yaw == pytest.approx(-1.0)
    assert poses["quat"].yaw == pytest.approx(2.0)
    assert all(p.valid and p.timestamp == 100.0 and p.frame_id == "enu" for p in poses.values())
    clock.t = 100.5
    assert src.latest()["obj"].timestamp == 100.5


def test_simulated_dropout_and_nan_faults():
    clock = FakeClock()
    drone = FakeDrone(1, 1, 1, 0.0)
    src = SimulatedPoseSource({"a": drone, "b": FakeDrone(0, 0, 1, 0.0)}, rate_hz=None,
                              clock=clock, faults=[Fault("dropout", 1.0, 2.0, body="a"),
                                                   Fault("nan", 3.0, 4.0, body="b")])
    src.sample(now=100.0)  # t0
    src.sample(now=100.5)
    drone.x = 9.0
    for t in (101.0, 101.5, 101.9):  # dropout of "a": stale, others still advance
        poses = src.sample(now=t)
        assert poses["a"].timestamp == 100.5
        np.testing.assert_allclose(poses["a"].position, [1, 1, 1])
        assert poses["b"].timestamp == t
    poses = src.sample(now=102.0)  # over
    assert poses["a"].timestamp == 102.0 and poses["a"].position[0] == 9.0
    poses = src.sample(now=103.2)  # NaN on "b": updated, but invalid
    assert not poses["b"].valid and np.isnan(poses["b"].position).all()
    assert poses["b"].timestamp == 103.2 and poses["a"].valid
    assert not poses["b"].is_fresh(1.0, now=103.2)
    assert src.sample(now=104.0)["b"].valid
    # a body whose dropout covers the start never appears; a fault on every body
    src2 = SimulatedPoseSource({"a": drone}, rate_hz=None, clock=clock,
                               faults=[Fault("dropout", 0.0, 1.0)])
    assert src2.latest() == {}  # t0 = clock() = 100.0; the fake clock does not move
    with pytest.raises(MocapError):
        src2.wait_for(["a"], timeout=0.05)
    assert src2.sample(now=101.0)["a"].valid


def test_simulated_noise_and_failing_provider():
    def broken() -> tuple[float, float, float, float]:
        raise RuntimeError("link lost")

    src = SimulatedPoseSource({"a": FakeDrone(0, 0, 1, 0.0), "bad": broken}, rate_hz=None,
                              position_noise_std=0.05, yaw_noise_std=0.02, seed=3,
                              clock=FakeClock())
    xs, yaws = [], []
    for i in range(400):
        p = src.sample(now=100.0 + i)["a"]
        xs.append(p.position)
        yaws.append(p.yaw)
    assert "bad" not in src.latest()
    xs = np.array(xs)
    np.testing.assert_allclose(xs.mean(0), [0, 0, 1], atol=0.02)
    np.testing.assert_allclose(xs.std(0), 0.05, rtol=0.2)
    assert np.std(yaws) == pytest.approx(0.02, rel=0.2)


def test_simulated_background_rate_and_stop():
    before = threading.active_count()
    src = SimulatedPoseSource({"a": FakeDrone(0, 0, 1, 0.0)}, rate_hz=120.0)
    with src:
        s0 = src.latest()["a"].seq
        time.sleep(0.3)
        s1 = src.latest()["a"].seq
        assert 15 <= s1 - s0 <= 45  # ~36 samples at 120 Hz, loose for a loaded machine
        assert src.latest()["a"].age() < 0.1
    assert threading.active_count() == before


# -- NatNet over loopback ---------------------------------------------------------------------


def _check_poses(poses: dict[str, Pose], drones: dict[str, FakeDrone]) -> None:
    for name, d in drones.items():
        p = poses[name]
        assert p.valid and p.frame_id == "enu"
        np.testing.assert_allclose(p.position, [d.x, d.y, d.z], atol=1e-5)  # float32 on wire
        assert p.yaw == pytest.approx(d.yaw, abs=1e-5)


@pytest.mark.parametrize("version", [(3, 0, 0, 0), (4, 1, 0, 0)])
def test_natnet_receives_fake_server_poses(version):
    drones = make_drones()
    with FakeNatNetServer(drones, natnet_version=version) as srv:
        src = NatNetPoseSource(LOCALHOST, srv.port, axes="yup")
        with src:
            assert src.server_info is not None
            assert src.server_info.natnet_version == version
            assert src.body_names == {1: "cf1", 2: "cf2", 3: "cf3"}
            poses = src.wait_for(drones)
            _check_poses(poses, drones)
            t_first = poses["cf1"].timestamp
            drones["cf2"].x = 4.0  # moves on the server side
            wait_until(lambda: src.latest()["cf2"].position[0] == pytest.approx(4.0, abs=1e-5))
            assert src.latest()["cf1"].timestamp > t_first
            assert src.latest()["cf1"].seq > poses["cf1"].seq
            assert srv.clients  # registered by NAT_CONNECT, unicast back to it
        wait_until(lambda: not srv.clients)  # NAT_DISCONNECT on stop


def test_natnet_without_conversion_sees_motive_y_up(source, server, drones):
    # Raw check of the wire frame: what Motive sends is (x, z, -y) of the ENU pose.
    frame_number, bodies = parse_frame_rigid_bodies(
        split_packet(b"\x07\x00\x00\x00" + server.frame_payload())[1], server.natnet_version)
    raw = {b.body_id: b for b in bodies}
    d = drones["cf1"]
    np.testing.assert_allclose(raw[1].position, [d.x, d.z, -d.y], atol=1e-6)
    assert raw[1].tracking_valid is True
    _check_poses(source.latest(), drones)


def test_natnet_name_mapping_from_config_and_zup():
    drones = make_drones()
    with FakeNatNetServer(drones, ids={"cf1": 11, "cf2": 12, "cf3": 13}, axes="zup") as srv:
        src = NatNetPoseSource(LOCALHOST, srv.port, axes="zup",
                               bodies={"leader": 12, "wing": 13, "absent": 99})
        with src:
            poses = src.wait_for(["leader", "wing"])
            assert set(poses) == {"leader", "wing"}  # only configured bodies, unknown 99 absent
            np.testing.assert_allclose(poses["leader"].position, [-1.5, 0.25, 1.0], atol=1e-6)
            assert poses["wing"].yaw == pytest.approx(3.0, abs=1e-5)


def test_connect_timeout_without_server():
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind((LOCALHOST, 0))  # a port that receives but never answers
    try:
        port = silent.getsockname()[1]
        t0 = time.monotonic()
        with pytest.raises(MocapError, match="no NatNet server"):
            NatNetPoseSource(LOCALHOST, port, connect_timeout=0.5).start()
        assert time.monotonic() - t0 < 3.0
    finally:
        silent.close()
    # nothing bound at all on that port now
    t0 = time.monotonic()
    src = NatNetPoseSource(LOCALHOST, port, connect_timeout=0.3)
    with pytest.raises(MocapError):
        src.start()
    assert time.monotonic() - t0 < 3.0
    assert not src.running and src.latest() == {}
    src.stop()  # idempotent


def test_untracked_and_nan_bodies_are_invalid(source, server, drones):
    server.untrack("cf1")
    server.send_nan("cf2")
    wait_until(lambda: not source.latest()["cf1"].valid and not source.latest()["cf2"].valid)
    poses = source.latest()
    assert poses["cf3"].valid
    assert np.isnan(poses["cf2"].position).all()
    t1 = poses["cf1"].timestamp  # untracked bodies are still reported: timestamp advances
    wait_until(lambda: source.latest()["cf1"].timestamp > t1)
    assert not source.latest()["cf1"].is_fresh(1.0)
    server.restore()
    wait_until(lambda: source.latest()["cf1"].valid and source.latest()["cf2"].valid)
    _check_poses(source.latest(), drones)


def test_stale_during_dropout_and_pause(source, server):
    server.drop("cf1")
    time.sleep(0.05)  # let frames already in flight arrive
    t_drop = source.latest()["cf1"].timestamp
    wait_until(lambda: source.latest()["cf2"].timestamp > t_drop + 0.1)
    poses = source.latest()
    assert poses["cf1"].timestamp == t_drop  # stale: no new data for cf1
    assert poses["cf1"].age() > 0.1 and not poses["cf1"].is_fresh(0.05)
    assert poses["cf2"].is_fresh(0.05)
    server.restore("cf1")
    wait_until(lambda: source.latest()["cf1"].timestamp > t_drop + 0.1)

    server.pause()
    time.sleep(0.05)
    frozen = {n: p.timestamp for n, p in source.latest().items()}
    n_frames = source.frames_received
    time.sleep(0.15)
    assert {n: p.timestamp for n, p in source.latest().items()} == frozen
    assert source.frames_received == n_frames
    assert source.last_frame_time is not None and time.monotonic() - source.last_frame_time > 0.1
    server.resume()
    wait_until(lambda: all(p.is_fresh(0.05) for p in source.latest().values()))


def test_timed_faults_expire(source, server):
    server.untrack("cf3", duration=0.1)
    wait_until(lambda: not source.latest()["cf3"].valid)
    wait_until(lambda: source.latest()["cf3"].valid)


def test_malformed_packets_do_not_crash(source, server, drones):
    for _ in range(3):
        assert server.send_malformed() == len(MALFORMED_KINDS) * len(server.clients)
    time.sleep(0.05)
    n = source.frames_received
    drones["cf3"].z = 2.5
    wait_until(lambda: source.frames_received > n + 5)  # receiver still alive
    wait_until(lambda: source.latest()["cf3"].position[2] == pytest.approx(2.5, abs=1e-5))
    _check_poses(source.latest(), drones)
    assert set(source.latest()) == {"cf1", "cf2", "cf3"}  # no garbage bodies
    assert source.malformed_packets >= 3 * 7


def test_builtin_parser_rejects_each_malformed_kind(drones):
    srv = FakeNatNetServer(drones, natnet_version=(4, 1, 0, 0))
    v = srv.natnet_version
    for kind in MALFORMED_KINDS:
        pkt = srv._malformed_packet(kind)
        if kind == "unknown_message":
            assert split_packet(pkt)[0] == 999
            continue
        with pytest.raises(ValueError):
            msg, payload = split_packet(pkt)
            if msg == 5:
                parse_model_definitions(payload, v)
            else:
                parse_frame_rigid_bodies(payload, v)
    # and the good packets parse
    assert parse_model_definitions(srv.model_def_payload(), v) == {1: "cf1", 2: "cf2", 3: "cf3"}


def test_undescribed_ids_get_fallback_names_until_described():
    # No networking: feed the source's frame/model callbacks directly.
    src = NatNetPoseSource(axes="zup")
    body = RawRigidBody(7, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), True)
    src._on_frame(1, [body])
    assert set(src.latest()) == {"rigid_body_7"}
    src._on_model({7: "cf7"})
    assert set(src.latest()) == set()  # the fallback entry is dropped once the id is named
    src._on_frame(2, [body, RawRigidBody(8, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), None)])
    poses = src.latest()
    assert poses["cf7"].valid and poses["cf7"].seq == 2
    assert not poses["rigid_body_8"].valid  # zero quaternion


def test_fake_server_start_stop_releases_resources(drones):
    before = threading.active_count()
    srv = FakeNatNetServer(drones)
    for _ in range(2):
        srv.start()
        port = srv.port
        src = NatNetPoseSource(LOCALHOST, port)
        src.start()
        src.wait_for(["cf1"])
        src.stop()
        srv.stop()
        assert not srv.running
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind((LOCALHOST, port))  # the port is free again
        probe.close()
    assert threading.active_count() == before


@pytest.mark.parametrize("version", [(3, 0, 0, 0), (4, 1, 0, 0)])
def test_fake_server_cross_checked_by_the_natnet_package(drones, version):
    """A second, independent client of the fake server: the PyPI ``natnet`` package (where it
    is installed; ``pip install natnet==0.3.0``) reads the same versions, ids and poses as the
    built-in client, so the fake does not merely agree with the parser it was written with."""
    natnet = pytest.importorskip("natnet")
    with FakeNatNetServer(drones, natnet_version=version) as srv:
        client = natnet.NatNetClient(server_ip_address=LOCALHOST, local_ip_address=LOCALHOST,
                                     command_port=srv.port, use_multicast=False)
        frames: list = []
        client.on_data_frame_received_event.handlers.append(frames.append)
        client.connect(timeout=2.0)
        try:
            assert tuple(client.server_info.nat_net_protocol_version.components) == version
            wait_until(lambda: client.update_sync() or bool(frames))
        finally:
            client.shutdown()
    bodies = {rb.id_num: rb for rb in frames[-1].rigid_bodies}
    assert sorted(bodies) == [1, 2, 3]
    for body_id, d in enumerate(drones.values(), start=1):
        rb = bodies[body_id]
        assert rb.tracking_valid
        p, q = mocap_to_enu(rb.pos, rb.rot, "yup")
        np.testing.assert_allclose(p, [d.x, d.y, d.z], atol=1e-5)
        assert yaw_from_quaternion(q) == pytest.approx(d.yaw, abs=1e-5)
