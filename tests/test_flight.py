"""Hardware-free flights: the ``fly`` runtime against five FakeTellos on 127.0.0.2-6 and a
fake motion capture (FakeNatNetServer through the real NatNet protocol, or a
SimulatedPoseSource), loopback only, ephemeral ports.

Timing: every flight runs in real time (the fakes are real-time threads); the whole file
takes about 60 s on 2 cores.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import re
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import to_toml

from resform.deployment import formation as formation_mod
from resform.deployment.fake_natnet import FakeNatNetServer
from resform.deployment.fake_tello import FakeTello
from resform.deployment.flight import FlightRuntime
from resform.deployment.flight_config import (
    FlightConfigError,
    flight_config_dict,
    load_flight_config,
    validate_flight_dict,
)
from resform.deployment.flight_log import plot_flight, read_flight_log
from resform.deployment.formation import FormationController, VelocityEstimator
from resform.deployment.links import DroneLink
from resform.deployment.policy import OnnxPolicy, resolve_policy_onnx
from resform.deployment.pose import world_to_body
from resform.deployment.safety import clip_velocity, inside_geofence
from resform.deployment.simulated_mocap import SimulatedPoseSource
from resform.deployment.tello_swarm import TelloSwarmSocket
from resform.simulation import observation as obs_mod

torch.set_num_threads(1)

IPS = [f"127.0.0.{k}" for k in range(2, 7)]
LEADER_START = np.array([0.0, -1.5, 0.0])
MAX_SPEED = 1.0  # FakeTello: rc 100 = 1 m/s, so rc_gain = 100 / MAX_SPEED
FAKE = {"max_speed": MAX_SPEED, "takeoff_duration": 0.3, "land_speed": 3.0}
SAFE_ACTION_S = 0.2  # the safe action must leave within 200 ms of the fault being observable


# ------------------------------------------------------------------------------------------
# policies
# ------------------------------------------------------------------------------------------


def _simple_policy_onnx(path: Path, kp: float = 2.0, v_max: float = 3.0, n_max: int = 6) -> Path:
    """A hand-made ONNX with the exported policies' interface: action = clip((-kp slot_err +
    v_leader) / v_max) (a displacement law on o1; zero when jammed). Fast to build, so the
    fault tests do not depend on a trained policy."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = np.zeros((10, 4), np.float32)
    for a in range(3):
        w[3 + a, a] = -kp / v_max
        w[6 + a, a] = 1.0 / v_max
    g = helper.make_graph(
        [helper.make_node("MatMul", ["self_obs", "W"], ["lin"]),
         helper.make_node("Clip", ["lin", "lo", "hi"], ["action"])], "simple",
        [helper.make_tensor_value_info("self_obs", TensorProto.FLOAT, ["batch", 10]),
         helper.make_tensor_value_info("nbr_obs", TensorProto.FLOAT, ["batch", n_max, 6]),
         helper.make_tensor_value_info("nbr_mask", TensorProto.BOOL, ["batch", n_max])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 4])],
        [numpy_helper.from_array(w, "W"), numpy_helper.from_array(np.array(-1, np.float32), "lo"),
         numpy_helper.from_array(np.array(1, np.float32), "hi")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    m.ir_version = 9
    for k, v in {"n_max": str(n_max), "v_max": str(v_max), "encoder": "test-linear"}.items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    onnx.save_model(m, str(path))
    return path


@pytest.fixture(scope="module")
def simple_onnx(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _simple_policy_onnx(tmp_path_factory.mktemp("onnx") / "simple.onnx")


@pytest.fixture(scope="module")
def simple_policy(simple_onnx: Path) -> OnnxPolicy:
    return OnnxPolicy(simple_onnx)


@pytest.fixture(scope="module")
def gat_policy(tmp_path_factory: pytest.TempPathFactory) -> OnnxPolicy:
    from resform.learning.policies import shipped_policy_names

    if "gat" not in shipped_policy_names():
        pytest.skip("the shipped GAT policy (src/resform/policies/gat/policy.safetensors) is "
                    "not installed")
    import warnings

    from resform.deployment.export import export_onnx

    with warnings.catch_warnings():  # torch.onnx's exporter chatter
        warnings.simplefilter("ignore")
        path = export_onnx("gat", tmp_path_factory.mktemp("gat") / "gat.onnx")
    return OnnxPolicy(path)


# ------------------------------------------------------------------------------------------
# the rig: five fake Tellos, one swarm socket, a fake mocap, the paper's config
# ------------------------------------------------------------------------------------------


class Rig:
    """Fakes at the paper's slots (leader at LEADER_START on the floor, followers at their
    offsets +- 15 cm, random headings), their poses served by a fake mocap through
    ``shift`` (a per-body offset the test can change: an out-of-fence drift)."""

    def __init__(self, tmp: Path, *, natnet: bool = True, seed: int = 0, fake: dict | None = None,
                 batteries: dict[str, int] | None = None, **overrides: dict) -> None:
        self.tmp = tmp
        self.raw = flight_config_dict("paper_flight")
        self.swarm = TelloSwarmSocket("127.0.0.1", 0, 0)
        rng = np.random.default_rng(seed)
        offs = [[0.0, 0.0, 0.0], *self.raw["formation"]["offsets"]]
        self.fakes: dict[str, FakeTello] = {}
        self.shift: dict[str, np.ndarray] = {}
        for k, d in enumerate(self.raw["drones"]):
            p = LEADER_START + np.array(offs[k])
            if k:
                p = p + np.r_[rng.uniform(-0.15, 0.15, 2), 0.0]
            yaw = float(rng.uniform(-0.8, 0.8))
            f = FakeTello(IPS[k], 0, state_port=self.swarm.state_address[1],
                          initial_pose=(*p, yaw), name=d["name"],
                          battery=(batteries or {}).get(d["name"], 87),
                          **{**FAKE, **(fake or {})}).start()
            self.fakes[d["name"]] = f
            self.shift[d["rigid_body"]] = np.zeros(3)
            d["ip"], d["port"] = f.address
        self.providers: dict[str, Callable[[], tuple]] = {
            d["rigid_body"]: self._provider(self.fakes[d["name"]], d["rigid_body"])
            for d in self.raw["drones"]}
        self.server: FakeNatNetServer | None = None
        self.source: SimulatedPoseSource | None = None
        if natnet:
            self.server = FakeNatNetServer(self.providers, rate_hz=120.0).start()
            self.raw["mocap"] = {"kind": "natnet", "server": "127.0.0.1",
                                 "command_port": self.server.port, "local_address": "127.0.0.1",
                                 "axes": "yup", "connect_timeout": 2.0}
        else:
            self.source = SimulatedPoseSource(self.providers, rate_hz=120.0)
            self.raw["mocap"] = {"kind": "simulated"}
        self.raw["tello"].update({"rc_gain": 100.0 / MAX_SPEED, "local_address": "127.0.0.1",
                                  "motion_timeout": 2.0, "retries": 0})
        self.raw["limits"].update({"hover_settle_s": 1.0, "connect_timeout": 2.0,
                                   "land_timeout": 3.0})
        for section, values in overrides.items():
            if isinstance(values, dict):
                self.raw.setdefault(section, {}).update(values)
            else:
                self.raw[section] = values

    def _provider(self, fake: FakeTello, body: str) -> Callable[[], tuple]:
        def pose() -> tuple:
            x, y, z, yaw = fake.pose()
            s = self.shift[body]
            return (x + s[0], y + s[1], z + s[2], yaw)
        return pose

    @property
    def cfg(self):  # -> FlightConfig
        return validate_flight_dict(copy.deepcopy(self.raw), name="test")

    def runtime(self, policy: OnnxPolicy, name: str = "flight", **kw) -> FlightRuntime:
        return FlightRuntime(self.cfg, swarm=self.swarm, policy=policy,
                             pose_source=self.source, log_path=self.tmp / f"{name}.jsonl", **kw)

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
        if self.source is not None:
            self.source.stop()
        for f in self.fakes.values():
            f.stop()
        self.swarm.close()


@pytest.fixture
def rig_factory(tmp_path: Path):
    rigs: list[Rig] = []

    def make(**kw) -> Rig:
        r = Rig(tmp_path, **kw)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


class Injector(threading.Thread):
    """Runs ``(mission_time, name, fn)`` actions once the runtime's mission clock passes
    each time; records the monotonic time each action ran."""

    def __init__(self, rt: FlightRuntime, actions: list[tuple[float, str, Callable[[], None]]]):
        super().__init__(daemon=True)
        self.rt = rt
        self.actions = sorted(actions, key=lambda a: a[0])
        self.at: dict[str, float] = {}

    def run(self) -> None:
        for when, name, fn in self.actions:
            while not (self.rt.phase == "mission" and self.rt.mission_time >= when):
                if self.rt.phase in ("land", "done"):
                    return
                time.sleep(0.002)
            self.at[name] = time.monotonic()
            fn()


def _event(log, kind: str, drone: str | None = None) -> dict:
    evs = log.events_of(kind, drone)
    assert evs, f"no {kind} event for {drone}: {[(e['kind'], e['drone']) for e in log.events]}"
    return evs[0]


def _first_tick_after(log, t: float) -> int:
    return int(np.searchsorted(log.t, t))


# ------------------------------------------------------------------------------------------
# pure parts
# ------------------------------------------------------------------------------------------


def test_paper_flight_config() -> None:
    cfg = load_flight_config("paper_flight")
    assert cfg.names == ["leader", "f2", "f3", "f4", "f5"]
    assert [d.ip for d in cfg.drones] == [f"192.168.1.{k}" for k in range(201, 206)]
    assert cfg.offsets == ((-0.8, 0.8, 0.0), (0.0, 0.8, 0.0), (0.8, 0.8, 0.0), (0.0, 1.6, 0.0))
    assert cfg.offsets_all[0] == (0.0, 0.0, 0.0)
    assert cfg.attackers[0].position == (-0.738, 2.915, 0.102)
    assert cfg.attackers[0].range == 3.0 and cfg.attackers[0].targets == ("f2",)
    assert cfg.trajectory.type == "line_y" and cfg.trajectory.params["length"] == 2.0
    assert cfg.comm_range == 0.8 and cfg.control.control_hz == 30.0


@pytest.mark.parametrize("mutate, field", [
    (lambda r: r["limits"].update(v_max=[1.0, -1.0, 0.5]), "limits.v_max[1]"),
    (lambda r: r["limits"].update(mocap_timeout="fast"), "limits.mocap_timeout"),
    (lambda r: r["limits"].update(geofence_high=[2.5, -4.0, 2.0]), "limits.geofence_high"),
    (lambda r: r["limits"].update(battery_min=120), "limits.battery_min"),
    (lambda r: r["limits"].update(bogus=1), "limits.bogus"),
    (lambda r: r["drones"][1].update(ip="192.168.1.999"), "drones[1].ip"),
    (lambda r: r["drones"][2].update(order=7), "drones[2].order"),
    (lambda r: r["drones"][3].update(name="f2"), "drones[3].name"),
    (lambda r: r["drones"][1].update(role="pilot"), "drones[1].role"),
    (lambda r: r["drones"][1].update(link="crazyflie"), "drones[1].link"),
    (lambda r: r["drones"][1].update(port=70000), "drones[1].port"),
    (lambda r: r["drones"][1].update(link="fake_tello", ip="10.0.0.1"), "drones[1].ip"),
    (lambda r: r["drones"].pop(), "formation.offsets"),
    (lambda r: r["attackers"][0].update(targets=["f9"]), "attackers[0].targets[0]"),
    (lambda r: r["attackers"][0].update(range=0), "attackers[0].range"),
    (lambda r: r["leader"]["trajectory"].update(type="spiral"), "leader.trajectory.type"),
    (lambda r: r["leader"]["trajectory"].update(period=-1.0), "leader.trajectory.period"),
    (lambda r: r["rates"].update(control_hz=1.0), "rates.control_hz"),
    (lambda r: r["control"].update(law_tau=0.0), "control.law_tau"),
    (lambda r: r["control"].update(law_latency=-0.1), "control.law_latency"),
    (lambda r: r["mocap"].update(kind="vicon"), "mocap.kind"),
    (lambda r: r["mocap"].update(axes="xup"), "mocap.axes"),
    (lambda r: r["policy"].update(velocity="radar"), "policy.velocity"),
    (lambda r: r.update(wings=2), "wings"),
    (lambda r: r.update(log="flights/{foo}.jsonl"), "log"),  # read only at take-off before
    (lambda r: r.update(log="flights/{0}.jsonl"), "log"),
    (lambda r: r.update(log="flights/{name"), "log"),
    (lambda r: r.update(log="flights/{name.x}.jsonl"), "log"),
    (lambda r: r["formation"].update(offsets=[[0, 1]] * 4), "formation.offsets[0]"),
])
def test_config_errors_name_the_field(mutate, field: str) -> None:
    raw = flight_config_dict("paper_flight")
    mutate(raw)
    with pytest.raises(FlightConfigError, match=re.escape(f"field '{field}'")):
        validate_flight_dict(raw)


def test_frames_limits_and_velocity_estimate() -> None:
    # world +x for a drone facing +y (yaw 90 deg) is to its right: left = -1
    body = world_to_body(np.array([[1.0, 0.0, 0.2], [0.0, 1.0, 0.0]]),
                         np.array([math.pi / 2, math.pi / 2]))
    np.testing.assert_allclose(body, [[0.0, -1.0, 0.2], [1.0, 0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(clip_velocity(np.array([[3.0, -3.0, np.nan]]), (1.0, 1.0, 0.5)),
                               [[1.0, -1.0, 0.0]])
    assert inside_geofence(np.array([[0, 0, 1], [5, 0, 1], [np.nan, 0, 1]]), (-1, -1, 0),
                           (1, 1, 2)).tolist() == [True, False, False]
    est = VelocityEstimator(1, tau=0.0, max_gap=0.1)
    for k in range(5):
        est.update(0, np.array([0.01 * k, 0.0, 0.0]), k / 100)
    np.testing.assert_allclose(est.vel[0], [1.0, 0.0, 0.0], atol=1e-9)
    est.update(0, np.array([5.0, 0.0, 0.0]), 1.0)  # after a gap: restart, no spike
    assert np.allclose(est.vel[0], 0.0)


def test_runtime_uses_the_training_observation_code(simple_policy: OnnxPolicy) -> None:
    # the very same functions, not copies
    assert formation_mod.measure is obs_mod.measure
    assert formation_mod.policy_observation is obs_mod.policy_observation
    assert formation_mod.under_attack is obs_mod.under_attack
    cfg = load_flight_config("paper_flight")
    ctl = FormationController(cfg, simple_policy)
    assert ctl.n_meas == 4 and simple_policy.n_max == 6  # 4 other drones, padded to 6
    pos = LEADER_START + np.array(cfg.offsets_all) + [0.0, 0.0, 1.0]
    pos[2, 0] += 0.1  # f3 off its slot by 10 cm
    z = np.zeros(3)
    out = ctl.step(pos, np.zeros_like(pos), np.ones(5, bool), pos[0], z, z)
    np.testing.assert_allclose(out.self_obs[1, 3:6], [0.1, 0.0, 0.0], atol=1e-6)
    assert out.nbr_obs.shape == (4, 6, 6) and not out.nbr_mask[:, 4:].any()
    assert not out.attacked.any()
    # f3 correcting at -kp * 0.1 = -0.2 m/s
    np.testing.assert_allclose(out.cmd[2], [-0.2, 0.0, 0.0], atol=1e-6)
    # f2 deep inside the jammer's range: link down, its neighbours (f3 at 0.8 m) fill o2
    pos2 = pos.copy()
    pos2[:, 1] += 2.0
    pos2[2, 0] -= 0.1
    out2 = ctl.step(pos2, np.zeros_like(pos2), np.ones(5, bool), pos2[0], z, z)
    assert out2.attacked.tolist() == [True, False, False, False]
    assert out2.self_obs[0, 9] == 0.0 and np.all(out2.self_obs[0, 3:9] == 0.0)
    assert out2.nbr_mask[0].sum() >= 1 and not out2.nbr_mask[1:].any()


def _law_flight_config(law: str, control_hz: float = 50.0, law_tau: float = 0.1):
    from dataclasses import replace

    cfg = load_flight_config("paper_flight")
    return cfg.with_(policy=replace(cfg.policy, source=law),
                     control=replace(cfg.control, control_hz=control_hz, law_tau=law_tau))


@pytest.mark.parametrize("law", ["relay-reference", "relay-sensed"])
def test_flight_flies_relay_reference_with_the_simulators_law(law: str) -> None:
    """``policy.source = "relay-reference"`` flies the learning-free law on the tick's
    measurements: known answers (linked, ``v_cmd = v_1 - e / (4 tau)``; jammed, the
    dead-reckoned error of a follower drifting off its slot), and tick for tick the same
    commands as the simulator's ``RelayReferenceController`` on the same measurements.
    ``relay-sensed`` gives the same known answers (in this geometry no follower senses
    the leader, so it has no chain: see the next test for one with chains), and the
    simulator's ``relay-sensed`` the same commands."""
    from resform.control.classical import CLASSICAL
    from resform.deployment.policy import LawPolicy, load_flight_policy
    from resform.simulation.observation import Measurements
    from resform.simulation.scenario import load_scenario

    cfg = _law_flight_config(law)
    pol = load_flight_policy(cfg)
    assert isinstance(pol, LawPolicy)
    assert (pol.law.kp, pol.law.kv, pol.law.dt) == pytest.approx((25.0, 10.0, 0.02))
    ctl = FormationController(cfg, pol)
    assert pol.law.memory is None  # the warm-up's memory is dropped
    seen: list = []
    inner = pol.law.velocity_command
    pol.law.velocity_command = lambda m: (seen.append(m), inner(m))[1]
    n, dt = cfg.n_drones, 0.02
    v1 = np.array([0.0, 0.3, 0.0])
    pos = LEADER_START + np.array(cfg.offsets_all) + [0.0, 0.0, 1.0]
    pos[2, 0] += 0.1  # f3 10 cm off its slot
    vel = np.tile(v1, (n, 1))
    z = np.zeros(3)
    ctl.att_targets[:] = False
    out = ctl.step(pos, vel, np.ones(n, bool), pos[0], v1, z)
    np.testing.assert_allclose(out.cmd[2], v1 + [-0.1 / 0.4, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(out.cmd[[1, 3, 4]], np.tile(v1, (3, 1)), atol=1e-6)
    # f2 jammed (its neighbours too far to relay: it flies on its own memory), drifting
    # at +5 cm/s in x: its memory dead-reckons that drift with its own velocity
    ctl.att_targets[:, 0], ctl.att_range[:] = True, 1e3
    drift = np.array([0.05, 0.0, 0.0])
    vel[1] = v1 + drift
    for _ in range(10):
        pos = pos + vel * dt
        out = ctl.step(pos, vel, np.ones(n, bool), pos[0], v1, z)
    assert out.attacked.tolist() == [True, False, False, False]
    e2 = pos[1] - pos[0] - np.array(cfg.offsets_all[1])
    np.testing.assert_allclose(e2, 10 * dt * drift, atol=1e-9)
    # the memory's trapezoid (its velocity jumped at the first jammed tick) is half a step
    # of drift behind the truth
    np.testing.assert_allclose(out.cmd[1], v1 - (e2 - 0.5 * dt * drift) / 0.4, atol=1e-5)
    # the simulator's controller, fed the same measurements in order, commands the same
    sim = CLASSICAL[law](load_scenario("circle"))
    assert (sim.kp, sim.kv, sim.dt, sim.tau) == pytest.approx((25.0, 10.0, 0.02, 0.1))
    pol.law.reset()  # replay the flight's measurements through both, from empty memories
    got, want = [], []
    for m in seen:
        got.append(np.asarray(inner(m))[0])
        tm = Measurements(*(torch.as_tensor(x) if isinstance(x, np.ndarray) else x
                            for x in m))
        want.append((tm.ego_vel + sim.tau * sim.acceleration(tm))[0].numpy())
    assert len(seen) == 11
    np.testing.assert_allclose(np.stack(got), np.stack(want), atol=1e-5)


def test_flight_flies_relay_sensed_on_chains_as_relay_reference() -> None:
    """``policy.source = "relay-sensed"`` with chains (neighbour range 1.2 m: f1-f3 sense
    the leader): no spoofer in flight, so tick for tick it commands what
    ``relay-reference`` commands, f2 jammed and drifting included, and what the
    simulator's ``relay-sensed`` commands on the same measurements."""
    from resform.control.classical import CLASSICAL
    from resform.deployment.policy import load_flight_policy
    from resform.simulation.memory import sensed_chain
    from resform.simulation.observation import Measurements
    from resform.simulation.scenario import load_scenario

    n, dt = 5, 0.02
    cmds, seen = {}, []
    for law in ("relay-sensed", "relay-reference"):
        cfg = _law_flight_config(law).with_(comm_range=1.2)
        pol = load_flight_policy(cfg)
        ctl = FormationController(cfg, pol)
        if law == "relay-sensed":
            inner = pol.law.velocity_command
            pol.law.velocity_command = lambda m, inner=inner: (seen.append(m), inner(m))[1]
        v1 = np.array([0.0, 0.3, 0.0])
        pos = LEADER_START + np.array(cfg.offsets_all) + [0.0, 0.0, 1.0]
        pos[2, 0] += 0.1
        vel = np.tile(v1, (n, 1))
        vel[1] += [0.05, 0.0, 0.0]
        z = np.zeros(3)
        ctl.att_targets[:] = False
        ctl.att_targets[:, 0], ctl.att_range[:] = True, 1e3  # f2 jammed
        out = []
        for _ in range(10):
            pos = pos + vel * dt
            out.append(ctl.step(pos, vel, np.ones(n, bool), pos[0], v1, z).cmd)
        cmds[law] = np.stack(out)
    np.testing.assert_allclose(cmds["relay-sensed"], cmds["relay-reference"], atol=1e-6)
    assert all(bool(sensed_chain(m)[3].any()) for m in seen)
    sim = CLASSICAL["relay-sensed"](load_scenario("circle"))
    want = []
    for m in seen:
        tm = Measurements(*(torch.as_tensor(x) if isinstance(x, np.ndarray) else x
                            for x in m))
        want.append((tm.ego_vel + sim.tau * sim.acceleration(tm))[0].numpy())
    sensed = load_flight_policy(_law_flight_config("relay-sensed").with_(comm_range=1.2))
    got = [np.asarray(sensed.law.velocity_command(m))[0] for m in seen]
    np.testing.assert_allclose(np.stack(got), np.stack(want), atol=1e-5)


def test_flight_flies_relay_ahead_with_control_law_latency() -> None:
    """``policy.source = "relay-ahead"`` predicts ``control.law_latency`` ahead, rounded
    to ticks (60 ms at 50 Hz: 3), with the simulator's law on the same measurements; with
    no latency it commands what ``relay-sensed`` commands; other laws ignore it."""
    from dataclasses import replace

    from resform.control.laws import MemoryLaw
    from resform.deployment.policy import load_flight_policy

    def config(law: str, latency: float):  # noqa: ANN202
        cfg = _law_flight_config(law)
        return cfg.with_(control=replace(cfg.control, law_latency=latency))

    assert load_flight_policy(config("relay-ahead", 0.06)).law.ahead_steps == 3
    for law in ("relay-keep", "relay-reach", "relay-judge"):
        keep = load_flight_policy(config(law, 0.06)).law
        assert keep.ahead_steps == 3 and keep.keep_range == pytest.approx(0.8 - 0.02)
    assert load_flight_policy(config("relay-sensed", 0.06)).law.ahead_steps == 0
    cmds = {}
    for law, latency in (("relay-ahead", 0.0), ("relay-sensed", 0.0), ("relay-ahead", 0.06)):
        cfg = config(law, latency)
        pol = load_flight_policy(cfg)
        ctl = FormationController(cfg, pol)
        seen, made = [], []
        inner = pol.law.velocity_command
        pol.law.velocity_command = lambda m, inner=inner, seen=seen, made=made: (
            seen.append(m), made.append(np.asarray(inner(m))), made[-1])[2]
        v1 = np.array([0.0, 0.3, 0.0])
        pos = LEADER_START + np.array(cfg.offsets_all) + [0.0, 0.0, 1.0]
        pos[2, 0] += 0.1
        vel = np.tile(v1, (cfg.n_drones, 1))
        ctl.att_targets[:] = False
        pol.law.reset()
        seen.clear(), made.clear()
        out = []
        for _ in range(10):
            pos = pos + vel * 0.02
            out.append(ctl.step(pos, vel, np.ones(cfg.n_drones, bool), pos[0], v1,
                                np.zeros(3)).cmd)
        cmds[(law, latency)] = np.stack(out)
        if latency:  # the same law, fed the same measurements, commands the same
            twin = MemoryLaw("relay-ahead", 0.1, 0.02, ahead_steps=3)
            got = np.stack([np.asarray(twin.velocity_command(m)) for m in seen])
            np.testing.assert_allclose(got, np.stack(made), atol=1e-9)
    np.testing.assert_allclose(cmds[("relay-ahead", 0.0)], cmds[("relay-sensed", 0.0)],
                               atol=1e-9)
    assert np.abs(cmds[("relay-ahead", 0.06)] - cmds[("relay-sensed", 0.0)]).max() > 1e-4


def test_flight_law_gain_tau_sets_the_critical_laws_gains_only() -> None:
    """``control.law_gain_tau``: the critically damped laws make their gains for it (0.175 s
    for a 0.5 s loop, the simulator's quadrotor rule: k_p 8.16, k_v 5.71) and keep
    ``law_tau`` in their command; the paper's gains ignore it; a bad value names its
    field."""
    from dataclasses import replace

    from resform.control.laws import critical_gains
    from resform.deployment.flight_config import FlightConfigError
    from resform.deployment.policy import load_flight_policy

    for law, want in (("relay-reach", critical_gains(0.175)), ("relay-sensed",
                                                                critical_gains(0.175)),
                      ("displacement", (6.0, 0.5))):
        cfg = _law_flight_config(law, law_tau=0.5)
        pol = load_flight_policy(cfg.with_(control=replace(cfg.control, law_gain_tau=0.175)))
        assert (pol.law.kp, pol.law.kv, pol.law.tau) == pytest.approx((*want, 0.5))
    plain = load_flight_policy(_law_flight_config("relay-reach", law_tau=0.5)).law
    assert (plain.kp, plain.kv) == pytest.approx(critical_gains(0.5))
    raw = flight_config_dict("paper_flight")
    raw["control"]["law_gain_tau"] = 0.0
    with pytest.raises(FlightConfigError, match="control.law_gain_tau"):
        validate_flight_dict(raw, name="test")
    raw["control"]["law_gain_tau"] = 0.175
    assert validate_flight_dict(raw, name="test").control.law_gain_tau == 0.175


@pytest.mark.parametrize("law", ["displacement", "pred-displacement", "relay-displacement"])
def test_flight_flies_each_law_with_its_gains(law: str) -> None:
    """Every law of ``resform.control.laws.LAWS`` is a ``policy.source``: the paper's gains
    but for ``relay-reference``, and a linked follower 10 cm off its slot, at rest,
    commands ``tau (-k_p e)`` (the displacement law through the velocity loop)."""
    from resform.deployment.policy import LawPolicy, load_flight_policy

    cfg = _law_flight_config(law, control_hz=30.0, law_tau=0.2)
    pol = load_flight_policy(cfg)
    assert isinstance(pol, LawPolicy) and (pol.law.kp, pol.law.kv) == (6.0, 0.5)
    assert pol.law.dt == pytest.approx(1 / 30)
    ctl = FormationController(cfg, pol)
    ctl.att_targets[:] = False
    pos = LEADER_START + np.array(cfg.offsets_all) + [0.0, 0.0, 1.0]
    pos[2, 0] += 0.1
    z = np.zeros(3)
    out = ctl.step(pos, np.zeros_like(pos), np.ones(cfg.n_drones, bool), pos[0], z, z)
    np.testing.assert_allclose(out.cmd[2], [-0.2 * 6.0 * 0.1, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(out.action[1, :3], out.cmd[2] / np.array(cfg.limits.v_max),
                               atol=1e-6)


# ------------------------------------------------------------------------------------------
# nominal flight (shipped GAT, NatNet)
# ------------------------------------------------------------------------------------------

#: bounds of the nominal flight (m), see test_nominal_paper_flight
LINKED_MEAN, LINKED_MAX = 0.30, 0.45  # f3, f4, f5: never jammed
JAMMED_MEAN, JAMMED_MAX = 0.80, 1.60  # f2: jammed for part of the mission


def _nominal_flight(rig_factory, policy, name: str):  # noqa: ANN001, ANN202
    """Fly the paper's nominal mission (one 9 s cycle, NatNet) with ``policy``; return the
    result, the log, the mission mask, and per follower the formation error ``err`` [T, F],
    mission time ``mt``, ``attacked`` [T, F], the mean and the max after 2 s of settling."""
    rig = rig_factory(natnet=True, mission={"duration": 9.0})
    res = rig.runtime(policy, name).run()
    assert res.reason == "completed", res.events
    log = read_flight_log(res.log_path)
    m = log.phase_mask("mission")
    err, mt, att = log.err[m], log.mt[m], log.attacked[m]
    assert np.isfinite(err).all()
    mean = err.mean(axis=0)
    late = err[mt >= 2.0].max(axis=0)
    print(f"{name}: formation error mean", mean.round(3), "max after 2 s", late.round(3),
          "max", err.max(axis=0).round(3), "attacked fraction", att.mean(axis=0).round(2))
    return rig, res, log, m, err, att, mean, late


def test_nominal_paper_flight(rig_factory, gat_policy: OnnxPolicy, tmp_path: Path) -> None:
    """The paper's real flight (its formation, 2 m forward and back along y in 8 s, the
    jammer at [-0.738, 2.915, 0.102] with 3 m range on f2) with the shipped GAT policy,
    through the NatNet protocol, for one cycle of the leader's path (9 s).

    Bounds, per follower, over the mission (formation error ||p_i - p_1 - p*_1i||):

    * f3, f4, f5 (leader link always up): mean < 0.30 m, and < 0.45 m at every tick after
      2 s of settling. The simulator gives the GAT shipped on 2026-12-21 0.07 m mean on
      the same scenario (``resform eval --controller gat`` of one 20 s episode, seed 0:
      this formation, path and jammer, leader at (0, -1.5, 1), followers on their slots;
      the GAT shipped before it, 0.08 m mean / 0.09 m max); the paper's GAT
      column is 0.20-0.30 m on the trained missions and this formation is unseen; the
      margin covers the fake drones' slower velocity loop (tau 0.15 s vs 0.1 s), 30 Hz
      control and the mocap/UDP latency. 0.45 m also keeps each of them closer to its own
      slot than to any other (spacing 0.8 m).
    * f2, jammed while within 3 m of the jammer (a quarter of the flight): its only
      neighbour in formation, f3, sits exactly at d_c = 0.8 m, so most of the time it is
      blind and drifts (the simulator: 0.15 m mean over the episode, jammed 62 % of it;
      the GAT shipped before, 0.21 m mean, 1.03 m max; an earlier seed drifted to 2.1 m).
      Bound:
      mean < 0.80 m and max < 1.60 m (two slot spacings: it stays with the formation and
      comes back when the link returns).
    """
    rig, res, log, m, err, att, mean, late = _nominal_flight(rig_factory, gat_policy, "nominal")
    assert 0.1 < att[:, 0].mean() < 0.9 and not att[:, 1:].any()
    assert (mean[1:] < LINKED_MEAN).all() and (late[1:] < LINKED_MAX).all(), (mean, late)
    assert mean[0] < JAMMED_MEAN and err[:, 0].max() < JAMMED_MAX, (mean, late)
    # the leader flew its 2 m along y and back
    lead_y = log.pos[m, 0, 1] - log.pos[m, 0, 1][0]
    assert lead_y.max() > 1.8 and abs(lead_y[-1]) < 0.3
    assert not [e for e in log.events if e["action"] not in ("none", "land_all")]
    assert res.overruns <= 0.05 * res.ticks
    assert all(f.phase == "landed" for f in rig.fakes.values())
    out = plot_flight(log, tmp_path / "nominal.png")
    assert out.stat().st_size > 10_000


def test_nominal_paper_flight_with_relay_reference(rig_factory) -> None:
    """The same flight with the learning-free ``relay-reference`` (``policy.source =
    "relay-reference"``, ``control.law_tau = 0.1`` s against the fake drones' 0.15 s).

    Measured (2026-12-21, 5 flights): the linked f3-f5 mean 0.022-0.029 m, max 0.031-0.041
    m after 2 s (the GAT on the same rig: 0.069-0.072 and 0.087-0.088). Bounds, about twice
    that: mean < 0.06 m, < 0.08 m after 2 s of settling. The jammed f2 is not bounded here:
    blind for seconds (its one neighbour at exactly d_c, so nothing to relay), it follows
    its dead-reckoned leader on past the real one's turn-back and can stay inside the
    jammer's range, at mean 0.25-1.29 m and max 0.87-3.87 m over those flights against the
    GAT's 0.18 and 0.59 (``docs/flight.md``).
    """
    from resform.deployment.policy import LawPolicy

    law = LawPolicy("relay-reference", 0.1, 1.0 / 30.0)  # paper_flight's 30 Hz
    _, res, log, _, err, att, mean, late = _nominal_flight(rig_factory, law, "relay-reference")
    assert log.header["policy"]["metadata"]["law"] == "relay-reference"
    assert att[:, 0].mean() > 0.1 and not att[:, 1:].any()
    assert (mean[1:] < 0.06).all() and (late[1:] < 0.08).all(), (mean, late)
    assert res.overruns <= 0.05 * res.ticks


def test_nominal_paper_flight_with_relay_keep(rig_factory) -> None:
    """The same flight with the learning-free ``relay-keep`` (``relay-ahead`` whose jammed
    follower keeps its nearest sensed neighbour inside ``d_c - 0.02`` m; no latency
    given, so no prediction): the blind f2 that ``relay-reference`` loses keeps f3 in range
    and so its relayed estimate.

    Measured (2026-12-24, 3 flights): f2 mean 0.032 m, max 0.039-0.040 m after 2 s (jammed
    51 % of the mission), where ``relay-reference`` lost it in the same sitting (0.25-1.77
    m mean, 0.88-4.87 m max) and the shipped ``gat-dr`` holds it at 0.028-0.030 / 0.032-
    0.039; the linked f3-f5 as ``relay-reference`` (0.023-0.028 mean). Bounds as
    ``gat-dr``'s below: linked mean < 0.06 m, < 0.08 m after 2 s; f2 mean < 0.08 m, < 0.12
    m after 2 s.
    """
    from resform.deployment.policy import LawPolicy

    law = LawPolicy("relay-keep", 0.1, 1.0 / 30.0, comm_range=0.8)  # paper_flight's 30 Hz
    _, res, log, _, err, att, mean, late = _nominal_flight(rig_factory, law, "relay-keep")
    assert log.header["policy"]["metadata"]["keep_range"] == repr(0.8 - 0.02)
    assert att[:, 0].mean() > 0.1 and not att[:, 1:].any()
    assert (mean[1:] < 0.06).all() and (late[1:] < 0.08).all(), (mean, late)
    assert mean[0] < 0.08 and late[0] < 0.12, (mean, late)
    assert res.overruns <= 0.05 * res.ticks


def _flight_with_command_delay(rig_factory, law, name: str, delay: float,  # noqa: ANN001, ANN202
                               **overrides):
    """The paper's nominal mission flown on fakes whose rc commands act ``delay`` s late
    (``overrides``: flight-config sections, e.g. ``control``)."""
    rig = rig_factory(natnet=True, mission={"duration": 9.0}, fake={"command_delay": delay},
                      **overrides)
    res = rig.runtime(law, name).run()
    assert res.reason == "completed", res.events
    log = read_flight_log(res.log_path)
    m = log.phase_mask("mission")
    err, mt = log.err[m], log.mt[m]
    assert np.isfinite(err).all()
    mean = err.mean(axis=0)
    print(f"{name} (command delay {delay} s): formation error mean", mean.round(3),
          "max after 2 s", err[mt >= 2.0].max(axis=0).round(3))
    return res, mean


def test_relay_ahead_predicts_through_the_fakes_command_delay(rig_factory) -> None:
    """``relay-ahead`` from a flight config with ``control.law_latency = 0.1`` (3 ticks at
    30 Hz) on fakes whose rc commands act 0.1 s late (``FakeTello.command_delay``),
    against ``relay-sensed`` (no prediction) on the same delayed rig.

    Measured (2026-12-24, 3 flights each, a training beside): the linked f3-f5 mean
    0.030-0.038 m against ``relay-sensed``'s 0.042-0.048 (the undelayed rig: 0.023-0.028),
    so the prediction removes about half of what the 0.1 s costs them. Before the
    predictor took the leader's along-track acceleration (``laws.tangential``) it removed
    none (0.047-0.058). The jammed f2 is not bounded (0.30-0.38 m with the prediction,
    0.31-1.96 without). Bound: the linked mean below 0.9x ``relay-sensed``'s.
    """
    from dataclasses import replace

    from resform.deployment.policy import LawPolicy, load_flight_policy

    cfg = _law_flight_config("relay-ahead", control_hz=30.0)
    pol = load_flight_policy(cfg.with_(control=replace(cfg.control, law_latency=0.1)))
    assert pol.law.ahead_steps == 3
    res, ahead = _flight_with_command_delay(rig_factory, pol, "relay-ahead", 0.1)
    _, plain = _flight_with_command_delay(
        rig_factory, LawPolicy("relay-sensed", 0.1, 1.0 / 30.0), "relay-sensed", 0.1)
    assert ahead[1:].mean() < 0.9 * plain[1:].mean(), (ahead, plain)
    assert res.overruns <= 0.05 * res.ticks


def test_gat_dr_predicts_its_law_through_control_law_latency(rig_factory, caplog) -> None:
    """The shipped ``gat-dr`` (``relay-sensed``'s law plus a learned correction) with
    ``control.law_latency = 0.1`` flies ``relay-ahead``'s law in its place, 3 ticks ahead
    at 30 Hz (``formation.flies_relay_sensed_law``; ``ahead-gat-dr`` in simulation); a
    policy on another law, or no latency, is flown as it is. On fakes whose commands act
    0.1 s late, the linked f3-f5 against the same ``gat-dr`` without the latency set.

    Measured (2026-12-24, 1 flight each, a training beside): linked mean 0.031-0.037 m
    with the prediction against 0.044-0.049 without (f2 0.036 against 0.047; the
    undelayed rig: 0.023-0.028). Bound: below 0.9x.
    """
    from dataclasses import replace

    from resform.deployment.formation import flies_relay_sensed_law
    from resform.learning.locate import shipped_policy_names

    if not {"gat-dr", "gat"} <= set(shipped_policy_names()):
        pytest.skip("the shipped policies gat-dr and gat are not installed")
    pol = OnnxPolicy(resolve_policy_onnx("gat-dr"))
    assert flies_relay_sensed_law(pol.metadata)
    assert not flies_relay_sensed_law(OnnxPolicy(resolve_policy_onnx("gat")).metadata)
    base = rig_factory(natnet=True).cfg
    late = base.with_(control=replace(base.control, law_latency=0.1))
    assert FormationController(late, pol).ahead.ahead_steps == 3
    assert FormationController(base, pol).ahead is None
    with caplog.at_level("WARNING"):  # a policy the latency cannot apply to says so
        assert FormationController(late, OnnxPolicy(resolve_policy_onnx("gat"))).ahead is None
    assert "control.law_latency = 0.1 is ignored" in caplog.text
    res, ahead = _flight_with_command_delay(rig_factory, pol, "gat-dr-ahead", 0.1,
                                            control={"law_latency": 0.1})
    _, plain = _flight_with_command_delay(rig_factory, pol, "gat-dr", 0.1)
    assert ahead[1:].mean() < 0.9 * plain[1:].mean(), (ahead, plain)
    assert res.overruns <= 0.05 * res.ticks


@pytest.mark.parametrize("name", ["relay-reach", "relay-judge"])
def test_nominal_paper_flight_with_relay_reach(rig_factory, name: str) -> None:
    """The same flight with the learning-free ``relay-reach`` (``relay-ahead`` whose jammed
    follower keeps the formation's nearest slot within ``d_c - 0.02`` m, from the geometry
    alone): the jammed f2, whose nearest slot (f3's) is exactly d_c away, flies 2 cm
    towards it from the first jammed tick. ``relay-judge`` makes that move only where its
    memory's measured drift costs more; it is held to the same bounds.

    Measured (2026-12-24, 3 flights): f2 mean 0.031 m, max 0.038-0.044 m after 2 s (jammed
    51 % of the mission); ``relay-keep`` 0.032 / 0.039-0.040, ``gat-dr`` 0.028-0.030 /
    0.032-0.039, ``relay-reference`` 0.25-1.77 m mean. Bounds as ``gat-dr``'s: linked mean
    < 0.06 m, < 0.08 m after 2 s; f2 mean < 0.08 m, < 0.12 m after 2 s.
    """
    from resform.deployment.policy import LawPolicy

    law = LawPolicy(name, 0.1, 1.0 / 30.0, comm_range=0.8)  # paper_flight's 30 Hz
    _, res, log, _, err, att, mean, late = _nominal_flight(rig_factory, law, name)
    assert att[:, 0].mean() > 0.1 and not att[:, 1:].any()
    assert (mean[1:] < 0.06).all() and (late[1:] < 0.08).all(), (mean, late)
    assert mean[0] < 0.08 and late[0] < 0.12, (mean, late)
    assert res.overruns <= 0.05 * res.ticks


#: f3's slot 0.2 m east of f2's (the paper's f2 at (-0.8, 0.8)), inside the separation
#: push's 0.3 m; f4, f5 as the paper's
CLOSE_SLOTS = [[-0.8, 0.8, 0.0], [-0.6, 0.8, 0.0], [0.8, 0.8, 0.0], [0.0, 1.6, 0.0]]


def _close_pair_flight(rig_factory, source: str):  # noqa: ANN001, ANN202
    """The paper's nominal mission (one 9 s cycle, its jammer on f2) on ``CLOSE_SLOTS``,
    ``policy.source = source`` loaded by the runtime: the result, the f2-f3 distance per
    mission tick and the mean formation error per follower."""
    rig = rig_factory(natnet=True, mission={"duration": 9.0},
                      formation={"offsets": CLOSE_SLOTS}, policy={"source": source})
    res = rig.runtime(None, source).run()
    assert res.reason == "completed", res.events
    log = read_flight_log(res.log_path)
    m = log.phase_mask("mission")
    gap = np.linalg.norm(log.pos[m, 1] - log.pos[m, 2], axis=-1)
    assert np.isfinite(gap).all() and np.isfinite(log.err[m]).all()
    mean = log.err[m].mean(axis=0)
    print(f"{source}: f2-f3 distance min {gap.min():.3f} mean {gap.mean():.3f}; formation "
          f"error mean {mean.round(3)}")
    return res, gap, mean


def test_sep_relay_reach_keeps_close_slots_apart_in_flight(rig_factory) -> None:
    """``policy.source = "sep-relay-reach"`` (``relay-reach`` plus the separation push of
    ``resform.control.separation``, as the simulator's controller) against ``relay-reach``
    on fakes, with two slots 0.2 m apart: the push holds them further apart, at a cost in
    those two drones' formation error only.

    Measured (2026-12-24, 3 flights each, the push with its 0.3 s look-ahead): f2-f3
    distance min 0.284 m, mean 0.324-0.325 with the push; 0.187-0.191 / 0.243-0.244
    without (the push without the look-ahead: 0.253-0.255 / 0.319-0.320). Formation error
    mean f2 0.052 and f3 0.085-0.087 with it, 0.025-0.028 and 0.057-0.061 without; f4, f5
    0.021-0.029 either way. Bounds: the minimum distance above 0.26 m and 6 cm above the
    law's; f4, f5 below 0.06 m.
    """
    res, gap, mean = _close_pair_flight(rig_factory, "sep-relay-reach")
    _, plain_gap, _ = _close_pair_flight(rig_factory, "relay-reach")
    assert gap.min() > 0.26 and gap.min() > plain_gap.min() + 0.06, (gap.min(),
                                                                     plain_gap.min())
    assert (mean[2:] < 0.06).all(), mean
    assert res.overruns <= 0.05 * res.ticks


def test_nominal_paper_flight_with_gat_dr(rig_factory) -> None:
    """The same flight with the shipped ``gat-dr`` (issue 14's general policy: the
    velocity-reference law on the relayed memory, fed exactly ``relay-reference``'s
    inputs, plus a bounded learned correction on jammed followers only, run every tick).

    Measured (2026-12-22, 3 flights, the ``gat-relay-law-jam-own-noise-dr`` pick): the
    linked f3-f5 mean 0.023-0.028 m, max 0.036-0.041 m after 2 s, as ``relay-reference``
    (above): they fly its law alone. The blind f2 (its only neighbour at d_c, jammed 51 %
    of the mission) mean 0.028-0.030 m, max 0.032-0.039 m after 2 s, where
    ``relay-reference`` loses it (0.25-1.29 m) and so did the ``gat-dr`` shipped just
    before (1.94-1.95 m, ``docs/flight.md``). Bounds: linked mean < 0.06 m, < 0.08 m after
    2 s; f2 mean < 0.08 m, < 0.12 m after 2 s.
    """
    from resform.learning.locate import shipped_policy_names

    if "gat-dr" not in shipped_policy_names():
        pytest.skip("the shipped policy gat-dr is not installed")
    _, res, _, _, err, att, mean, late = _nominal_flight(
        rig_factory, OnnxPolicy(resolve_policy_onnx("gat-dr")), "gat-dr")
    assert att[:, 0].mean() > 0.1 and not att[:, 1:].any()
    assert (mean[1:] < 0.06).all() and (late[1:] < 0.08).all(), (mean, late)
    assert mean[0] < 0.08 and late[0] < 0.12, (mean, late)
    assert res.overruns <= 0.05 * res.ticks


# ------------------------------------------------------------------------------------------
# faults
# ------------------------------------------------------------------------------------------


def test_faults_are_handled_within_200ms(rig_factory, simple_policy: OnnxPolicy) -> None:
    """One flight, faults in sequence (NatNet): a NaN pose (f3, 0.4 s), malformed NatNet
    packets and malformed Tello replies/state (f5, 0.3 s), a mocap dropout (f4, for good),
    an out-of-fence drift (f5's mocap pose pushed 3 m east), a silent drone (f2)."""
    rig = rig_factory(natnet=True, mission={"duration": 12.0},
                      limits={"mocap_timeout": 0.2, "link_timeout": 0.3,
                              "hover_then_land_after": 1.0},
                      tello={"alive_timeout": 0.5})
    srv = rig.server
    assert srv is not None
    rt = rig.runtime(simple_policy, "faults")

    def malformed() -> None:
        srv.send_malformed()
        rig.fakes["f5"].malformed = True
        threading.Timer(0.3, lambda: setattr(rig.fakes["f5"], "malformed", False)).start()

    def drift() -> None:
        rig.shift["tello5"][:] = [3.0, 0.0, 0.0]

    counters: dict[str, int] = {}

    def dropout() -> None:
        srv.drop("tello4")
        counters["natnet_malformed"] = rt.mocap.malformed_packets  # type: ignore[union-attr]

    inj = Injector(rt, [
        (1.0, "nan", lambda: srv.send_nan("tello3", 0.4)),
        (2.0, "malformed", malformed),
        (2.5, "dropout", dropout),
        (4.5, "geofence", drift),
        (5.5, "silent", lambda: setattr(rig.fakes["f2"], "silent", True)),
    ])
    inj.start()
    res = rt.run()
    inj.join(1.0)
    assert set(inj.at) == {"nan", "malformed", "dropout", "geofence", "silent"}
    log = read_flight_log(res.log_path)
    assert res.reason == "landed:hold_timeout", res.reason
    lim = rt.cfg.limits
    k = {nm: i for i, nm in enumerate(log.names)}
    delays = {}

    # NaN pose: f3 holds at once (observable at the first NaN frame), flies again after
    ev = _event(log, "pose_invalid", "f3")
    assert ev["observed_at"] >= inj.at["nan"] - 1e-3
    delays["nan"] = ev["t"] - inj.at["nan"]
    j = _first_tick_after(log, ev["t"])
    assert log.mode[j][k["f3"]] == "hold" and np.allclose(log.body[j, k["f3"]], 0.0)
    rec = _event(log, "mocap_recovered", "f3")
    assert rec["t"] - inj.at["nan"] < 0.4 + 0.3
    assert not log.events_of("hold_timeout", "f3")

    # malformed packets / replies: counted, nothing else happens
    assert counters["natnet_malformed"] >= 5
    assert rig.swarm.malformed_states >= 1
    assert not [e for e in log.events if e["drone"] == "f5" and e["kind"] == "link_lost"]

    # dropout: f4 holds when its pose is mocap_timeout old, lands hover_then_land_after later
    ev = _event(log, "mocap_lost", "f4")
    # (a frame already on its way when the drop began may still arrive: 20 ms of slack)
    t_drop = inj.at["dropout"]
    assert t_drop - 0.05 < ev["observed_at"] <= t_drop + lim.mocap_timeout + 0.02
    delays["dropout"] = ev["t"] - ev["observed_at"]
    assert ev["t"] - inj.at["dropout"] < lim.mocap_timeout + SAFE_ACTION_S
    j = _first_tick_after(log, ev["t"])
    assert log.mode[j][k["f4"]] == "hold" and np.allclose(log.body[j, k["f4"]], 0.0)
    ev2 = _event(log, "hold_timeout", "f4")
    assert ev2["action"] == "land"
    assert abs(ev2["t"] - ev["t"] - lim.hover_then_land_after) < SAFE_ACTION_S
    assert "land" in rig.fakes["f4"].received()

    # geofence: f5 lands as soon as the mocap shows it outside
    ev = _event(log, "geofence", "f5")
    delays["geofence"] = ev["t"] - inj.at["geofence"]
    assert ev["action"] == "land"
    assert "land" in rig.fakes["f5"].received() and rig.fakes["f5"].phase == "landed"

    # silent drone: everybody holds link_timeout after is_alive() turned False, then lands
    link = rt.links["f2"]
    last_heard = max(link.state().time, link._last_reply)  # type: ignore[attr-defined]
    observable = last_heard + rig.cfg.tello.alive_timeout + lim.link_timeout
    ev = _event(log, "link_lost", "f2")
    assert ev["action"] == "hold_all"
    delays["silent"] = ev["t"] - observable
    j = _first_tick_after(log, ev["t"])
    for nm in ("leader", "f3"):
        assert log.mode[j][k[nm]] == "hold" and np.allclose(log.body[j, k[nm]], 0.0)
    land = next(e for e in log.events if e["kind"] == "hold_timeout" and e["drone"] is None)
    assert land["action"] == "land_all"
    assert abs(land["t"] - ev["t"] - lim.hover_then_land_after) < SAFE_ACTION_S
    for nm in ("leader", "f3"):
        assert "land" in rig.fakes[nm].received() and rig.fakes[nm].phase == "landed"

    print("time to safe action (s):", {kk: round(v, 3) for kk, v in delays.items()})
    for kind, d in delays.items():
        assert -1e-3 <= d < SAFE_ACTION_S, (kind, d)


def test_sigint_lands_all_and_emergency_stops(rig_factory, simple_policy: OnnxPolicy) -> None:
    rig = rig_factory(natnet=False, mission={"duration": 6.0}, limits={"hover_settle_s": 0.5})
    before = signal.getsignal(signal.SIGINT)
    rt = rig.runtime(simple_policy, "sigint", install_signal_handlers=True)
    inj = Injector(rt, [(0.5, "sigint", lambda: signal.raise_signal(signal.SIGINT))])
    inj.start()
    res = rt.run()
    assert res.reason == "landed:sigint"
    log = read_flight_log(res.log_path)
    ev = _event(log, "sigint")
    assert ev["action"] == "land_all" and ev["t"] - inj.at["sigint"] < SAFE_ACTION_S
    assert all("land" in f.received() and f.phase == "landed" for f in rig.fakes.values())
    assert signal.getsignal(signal.SIGINT) is before

    rig2 = rig_factory(natnet=False, mission={"duration": 6.0}, limits={"hover_settle_s": 0.5})
    rt2 = rig2.runtime(simple_policy, "emergency")
    inj2 = Injector(rt2, [(0.5, "emergency", rt2.request_emergency)])
    inj2.start()
    res2 = rt2.run()
    assert res2.reason == "emergency:user_emergency"
    time.sleep(0.1)
    for f in rig2.fakes.values():
        assert "emergency" in f.received() and f.phase == "landed"  # motors off
        assert f.pose()[2] == pytest.approx(0.0)


def test_runtime_error_lands_everyone(rig_factory, simple_onnx: Path) -> None:
    """A policy that throws mid-mission: the loop survives, holds and lands every drone."""

    class Broken(OnnxPolicy):
        calls = 0

        def __call__(self, *a):
            self.calls += 1
            if self.calls > 20:
                raise RuntimeError("onnxruntime exploded")
            return super().__call__(*a)

    rig = rig_factory(natnet=False, mission={"duration": 5.0}, limits={"hover_settle_s": 0.3})
    res = rig.runtime(Broken(simple_onnx), "broken").run()
    assert res.reason == "landed:runtime_error"
    log = read_flight_log(res.log_path)
    assert "onnxruntime exploded" in _event(log, "runtime_error")["detail"]
    assert all(f.phase == "landed" for f in rig.fakes.values())


def test_typed_commands(monkeypatch, simple_policy: OnnxPolicy, tmp_path: Path) -> None:
    """'l' + Enter lands all, 'e' + Enter is the emergency stop (the CLI's key thread)."""
    import io

    cfg = load_flight_config("paper_flight")
    rt = FlightRuntime(cfg, policy=simple_policy, log_path=tmp_path / "keys.jsonl")
    monkeypatch.setattr("sys.stdin", io.StringIO("x\nl\n"))
    rt._stdin_loop()
    assert rt.safety.land_all_reason == "user_land" and not rt.safety.emergency
    monkeypatch.setattr("sys.stdin", io.StringIO("e\n"))
    rt._stdin_loop()
    assert rt.safety.emergency_reason == "user_emergency"
    assert [e.kind for e in rt.safety.events] == ["user_land", "user_emergency"]


def test_battery_floor_blocks_takeoff(rig_factory, simple_policy: OnnxPolicy) -> None:
    rig = rig_factory(natnet=False, batteries={"f4": 20})
    res = rig.runtime(simple_policy, "battery").run()
    assert res.reason == "aborted:battery"
    log = read_flight_log(res.log_path)
    assert _event(log, "battery_low_preflight", "f4")["action"] == "abort"
    for f in rig.fakes.values():
        assert "takeoff" not in f.received() and not f.flying


def test_dry_run_sends_nothing(rig_factory, simple_policy: OnnxPolicy) -> None:
    rig = rig_factory(natnet=False, limits={"hover_settle_s": 0.3})
    res = rig.runtime(simple_policy, "dry", dry_run=True, duration=1.5).run()
    assert res.reason == "completed"
    for f in rig.fakes.values():
        assert f.received() == [] and not f.sdk_mode
    log = read_flight_log(res.log_path)
    m = log.phase_mask("mission")
    assert m.sum() >= 30 and log.header["dry_run"]
    assert np.isfinite(log.body[m]).all()  # commands computed (and logged), never sent
    assert np.abs(log.cmd[m, 0]).max() > 0.05  # the leader's reference moves


@pytest.mark.parametrize("dynamics", ["kinematic", "quadrotor"])
def test_single_drone_first_flight(tmp_path: Path, simple_policy: OnnxPolicy,
                                   dynamics: str) -> None:
    """The first real flight of docs/flight.md: the leader alone flies its path; also on a
    fake that flies the simulator's rigid-body Tello model (attitude, motor lag, cascaded
    loop: ``FakeTello(dynamics="quadrotor")``), which tilts to move. (Five rigid-body fakes
    hold the GIL too long for the 5-drone real-time rig on 2 cores, so the rig keeps the
    kinematic fakes.)"""
    raw = flight_config_dict("paper_flight")
    raw["drones"] = raw["drones"][:1]
    raw["formation"]["offsets"] = []
    raw["attackers"] = []
    raw["tello"].update(local_address="127.0.0.1", motion_timeout=2.0, retries=0)
    raw["limits"].update(hover_settle_s=0.5)
    raw["mission"]["duration"] = 2.5
    with TelloSwarmSocket("127.0.0.1", 0, 0) as swarm, FakeTello(
            IPS[0], 0, state_port=swarm.state_address[1], initial_pose=(0.0, -1.5, 0.0, 1.2),
            dynamics=dynamics, **FAKE) as fake:
        raw["drones"][0].update(ip=fake.address[0], port=fake.address[1])
        src = SimulatedPoseSource({"tello1": fake}, rate_hz=120.0)
        try:
            res = FlightRuntime(validate_flight_dict(raw), swarm=swarm, policy=simple_policy,
                                pose_source=src, log_path=tmp_path / "one.jsonl").run()
        finally:
            src.stop()
        assert res.reason == "completed" and fake.phase == "landed"
        assert fake.max_tilt > (0.02 if dynamics == "quadrotor" else -1.0)
    log = read_flight_log(res.log_path)
    m = log.phase_mask("mission")
    track = np.linalg.norm(log.pos[m, 0] - log.ref[m], axis=1)
    assert log.ref[m, 1].max() - log.ref[m, 1].min() > 1.0  # 2.5 s of the 2 m line
    print(dynamics, "leader tracking error after 1 s: max", track[log.mt[m] > 1.0].max())
    # The rigid body's velocity loop rises in about 0.8 s (docs/dynamics.md) against the
    # kinematic fake's 0.15 s lag, so the leader trails its reference more: measured
    # 0.05 m kinematic and 0.25 m rigid-body on a loaded 2-core machine.
    assert track[log.mt[m] > 1.0].max() < (0.25 if dynamics == "kinematic" else 0.45), track


def test_cli_fly_and_plot_flight(tmp_path: Path, simple_onnx: Path) -> None:
    """``resform fly`` on simulated hardware (fake_tello links, simulated mocap), then
    ``resform plot-flight``; a crash-truncated log still plots."""
    from resform.cli import main

    cfg_path = _fake_cli_config(tmp_path, str(simple_onnx), 12)
    log_path = tmp_path / "cli.jsonl"
    rc = main(["fly", "--config", str(cfg_path), "--duration", "1.5", "--log", str(log_path),
               "--no-keys", "--quiet"])
    assert rc == 0
    lines = log_path.read_text().splitlines()
    assert json.loads(lines[-1])["type"] == "summary"
    truncated = tmp_path / "crashed.jsonl"
    truncated.write_text("\n".join(lines[: len(lines) // 2]) + "\n" + lines[len(lines) // 2][:17])
    log = read_flight_log(truncated)
    assert log.truncated and log.summary is None
    assert main(["plot-flight", str(truncated), "--out", str(tmp_path / "f.png")]) == 0
    assert (tmp_path / "f.png").stat().st_size > 5_000
    assert main(["fly", "--config", str(tmp_path / "missing.toml")]) == 2


def _fake_cli_config(tmp_path: Path, policy: str, first_ip: int) -> Path:
    """The paper's flight on simulated hardware (fake_tello links, simulated mocap)."""
    raw = flight_config_dict("paper_flight")
    offs = [[0.0, 0.0, 0.0], *raw["formation"]["offsets"]]
    for k, d in enumerate(raw["drones"]):
        d.update(link="fake_tello", ip=f"127.0.0.{first_ip + k}", port=0,
                 start=[*(LEADER_START + offs[k]).tolist(), 0.0])
    raw["mocap"] = {"kind": "simulated"}
    raw["tello"].update(state_port=0, local_address="127.0.0.1")
    raw["policy"]["source"] = policy
    raw["limits"].update(hover_settle_s=0.5)
    cfg_path = tmp_path / "fake_flight.toml"
    cfg_path.write_text(to_toml(raw))
    return cfg_path


@pytest.mark.parametrize("name", ["gat", "gat-dr", "gat-relay", "relay-reference",
                                  "relay-sensed"])
def test_fly_without_torch(tmp_path: Path, name: str) -> None:
    """``resform fly`` with a shipped policy (its shipped ``policy.onnx``; ``gat-dr``
    carries its leader memory per drone) or a learning-free law (``relay-reference``,
    ``relay-sensed``) in a process where ``import torch`` fails: observations, memory,
    relay, sensed chain, law, leader path, policy and links need no torch."""
    import subprocess
    import sys

    from resform.learning.locate import shipped_policy_names

    law = name in ("relay-reference", "relay-sensed")
    if not law and name not in shipped_policy_names():
        pytest.skip(f"the shipped policy {name} is not installed")
    cfg_path = _fake_cli_config(tmp_path, name, 40)
    log_path = tmp_path / "notorch.jsonl"
    code = (
        "import sys\n"
        "sys.modules['torch'] = None  # any 'import torch' now raises ImportError\n"
        "from resform.cli import main\n"
        f"rc = main(['fly', '--config', {str(cfg_path)!r}, '--duration', '2.0', '--log', "
        f"{str(log_path)!r}, '--no-keys', '--quiet'])\n"
        "assert sys.modules['torch'] is None\n"
        "sys.exit(rc)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    log = read_flight_log(log_path)
    assert log.summary is not None and log.summary["reason"] == "completed"
    policy = log.header["policy"]
    if law:
        assert policy["metadata"]["law"] == name and policy["metadata"]["memory_source"] == "relay"
        return
    assert Path(policy["path"]).name == "policy.onnx" and policy["metadata"]["encoder"] == "gat"


def test_shipped_onnx_matches_its_weights() -> None:
    """Each shipped ``policy.onnx`` is the export of the shipped weights beside it (the
    flight runtime picks it up without torch) and computes the same actions."""
    from resform.learning.locate import file_sha256, shipped_dir, shipped_policy_names
    from resform.learning.policies import load_actor

    names = shipped_policy_names()
    if not names:
        pytest.skip("no shipped policies installed")
    gen = torch.Generator().manual_seed(0)
    for name in names:
        onnx_path = shipped_dir() / name / "policy.onnx"
        assert resolve_policy_onnx(name) == onnx_path, f"{name}: stale or missing policy.onnx"
        policy = OnnxPolicy(onnx_path)
        assert policy.metadata["weights_sha256"] == file_sha256(
            shipped_dir() / name / "policy.safetensors")
        actor, _ = load_actor(name)
        so = torch.randn(7, policy.self_dim, generator=gen)  # 17 columns with the memory
        nb = torch.randn(7, policy.n_max, 6, generator=gen)
        mask = torch.rand(7, policy.n_max, generator=gen) < 0.5
        with torch.no_grad():
            want = actor(so, nb, mask).numpy()
        got = policy(so.numpy(), nb.numpy(), mask.numpy())
        np.testing.assert_allclose(got, want, atol=1e-5)


@contextlib.contextmanager
def _calibration_rig(**fake_options):  # noqa: ANN202
    """One fake Tello on loopback, its link and its simulated mocap: ``(fake, link, src)``."""
    with TelloSwarmSocket("127.0.0.1", 0, 0) as swarm, FakeTello(
            IPS[0], 0, state_port=swarm.state_address[1], initial_pose=(0.0, 0.0, 0.0, 0.7),
            **{**FAKE, **fake_options}) as fake:
        link = swarm.link(*fake.address, command_timeout=0.5, retries=0, motion_timeout=2.0)
        src = SimulatedPoseSource({"tello1": fake}, rate_hz=120.0)
        try:
            yield fake, link, src
        finally:
            src.stop()
            link.close()


def test_calibrate_rc_recovers_the_fake_gain() -> None:
    """A fake whose rc 100 is 1.25 m/s: the fitted gain is 80 rc units per m/s."""
    from resform.deployment.calibration import calibrate_rc

    cfg = load_flight_config("paper_flight")
    with _calibration_rig(max_speed=1.25) as (fake, link, src):
        res = calibrate_rc(cfg, "leader", [40], step_s=1.0, settle_s=0.5, link=link,
                           pose_source=src)
    assert [r for r, _ in res.samples] == [40, -40]
    assert res.samples[0][1] > 0 > res.samples[1][1]
    print("calibration", res)
    assert res.gain == pytest.approx(80.0, rel=0.08), res
    assert "land" in fake.received()


def test_calibrate_rc_refuses_a_bad_step_before_take_off_and_lands_on_an_error() -> None:
    """``--step-s`` 0, negative or NaN is refused before anything connects (the fake hears
    no ``takeoff``); an error once airborne (here the rc link failing mid-step) lands the
    drone and is raised, where it used to leave it hovering."""
    from resform.deployment.calibration import calibrate_rc

    cfg = load_flight_config("paper_flight")
    with _calibration_rig() as (fake, link, src):
        for bad in (0.0, -1.0, float("nan")):
            with pytest.raises(ValueError, match="--step-s"):
                calibrate_rc(cfg, "leader", [40], step_s=bad, link=link, pose_source=src)
        assert "takeoff" not in fake.received()

        class FailingRc:  # the real link, whose rc channel breaks once airborne
            def __getattr__(self, name):  # noqa: ANN001, ANN204
                return getattr(link, name)

            def send_rc(self, *values):  # noqa: ANN002, ANN202
                raise OSError("rc link lost")

        with pytest.raises(OSError, match="rc link lost"):
            calibrate_rc(cfg, "leader", [40], step_s=1.0, settle_s=0.2, link=FailingRc(),
                         pose_source=src)
    got = fake.received()
    assert "takeoff" in got and "land" in got[got.index("takeoff"):], got




def test_a_non_finite_policy_action_lands_everyone(rig_factory, simple_policy) -> None:
    """A policy that outputs NaN (diverged weights exported before ``load_actor`` refused
    them, or a broken ONNX file) is a safety event: every drone lands, logged as
    ``policy_output``, and the flight does not report ``completed``; the NaN is never sent."""

    class NanPolicy:  # the simple policy's interface, its actions NaN
        def __getattr__(self, name):  # noqa: ANN001, ANN204
            return getattr(simple_policy, name)

        def __call__(self, self_obs, nbr_obs, nbr_mask):  # noqa: ANN001, ANN204
            return np.full((self_obs.shape[0], 4), np.nan, dtype=np.float32)

    rig = rig_factory(natnet=False, mission={"duration": 3.0})
    res = rig.runtime(NanPolicy(), "nan_policy").run()
    assert res.reason == "landed:policy_output", res.reason
    log = read_flight_log(res.log_path)
    ev = _event(log, "policy_output")
    assert ev["action"] == "land_all" and "f2" in ev["detail"], ev
    assert all(np.isfinite(np.asarray(c, dtype=float)).all() for c in log.cmd)


def test_sigint_handler_only_counts(rig_factory, simple_policy: OnnxPolicy) -> None:
    """The handler may interrupt the main thread while it holds the flight log's lock (a
    deadlock seen in CI when the handler itself logged the landing request), so it only
    counts; the loop acts on the count: the first Ctrl-C lands all, the second is the
    emergency, each once."""
    rig = rig_factory(natnet=False, mission={"duration": 6.0})
    rt = rig.runtime(simple_policy, "sigint_count")
    calls: list[str] = []
    rt.request_land = lambda reason="": calls.append("land:" + reason)  # type: ignore[method-assign]
    rt.request_emergency = lambda reason="": calls.append("emergency:" + reason)  # type: ignore[method-assign]
    rt._sigint(signal.SIGINT, None)
    assert calls == []
    rt._handle_sigints()
    rt._handle_sigints()
    assert calls == ["land:sigint"]
    rt._sigint(signal.SIGINT, None)
    assert calls == ["land:sigint"]
    rt._handle_sigints()
    rt._handle_sigints()
    assert calls == ["land:sigint", "emergency:sigint_twice"]


def test_runtime_calls_links_only_through_the_protocol(tmp_path: Path,
                                                       simple_policy: OnnxPolicy) -> None:
    """A whole flight against links that accept exactly :class:`DroneLink`'s signatures
    (``create_autospec``): a call the protocol does not have, or with arguments it does not
    take (``battery()`` without ``query``, a body-frame ``send_velocity_body``), raises
    inside the runtime and the flight would end in ``error:...`` instead of ``completed``."""
    from unittest import mock

    cfg_raw = flight_config_dict("paper_flight")
    cfg_raw["mocap"] = {"kind": "simulated"}
    cfg_raw["limits"].update(hover_settle_s=0.2)
    cfg_raw["mission"]["duration"] = 0.5
    cfg = validate_flight_dict(cfg_raw)
    links = {}
    for nm in cfg.names:
        link = mock.create_autospec(DroneLink, instance=True)
        link.battery.return_value = 87
        link.is_alive.return_value = True
        links[nm] = link
    base = np.asarray(cfg.offsets_all) + [0.0, -1.5, 1.0]
    src = SimulatedPoseSource({d.rigid_body: (lambda p=base[k]: (*p, 0.2))
                               for k, d in enumerate(cfg.drones)}, rate_hz=120.0)
    try:
        res = FlightRuntime(cfg, links=links, policy=simple_policy, pose_source=src,
                            log_path=tmp_path / "protocol.jsonl").run()
    finally:
        src.stop()
    assert res.reason == "completed", res.events
    for nm, link in links.items():
        calls = {c[0] for c in link.mock_calls}
        assert {"connect", "battery", "takeoff", "send_mocap_pose", "send_velocity_world",
                "land"} <= calls, (nm, calls)
        link.battery.assert_any_call(query=True)
        link.battery.assert_any_call(query=False)

