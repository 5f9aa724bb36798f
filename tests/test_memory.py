"""Leader memory (issue 14): the dead-reckoning, its o1 columns, and the memory carried
through training, resume, evaluation, ONNX and the flight runtime."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from resform.simulation import memory
from resform.simulation.observation import Measurements

DT = 0.02


def _circle_sample(t: float, link_up: bool, b: int = 1):
    """Followers riding rigidly with a leader on a 2 m circle at 1 rad/s (their velocity is
    the leader's, so p_i - p_1 stays (0.2, 1.1, 0)); blanked leader data when jammed."""
    c, s = np.cos(t), np.sin(t)
    v1 = np.array([-2.0 * s, 2.0 * c, 0.0], np.float32)
    a1 = np.array([-2.0 * c, -2.0 * s, 0.0], np.float32)
    rel = np.array([0.2, 1.1, 0.0], np.float32)
    on = float(link_up)
    tile = lambda x: np.tile(x, (b, 1, 1)).astype(np.float32)  # noqa: E731 - [b, 1, 3]
    none = np.zeros((b, 1, 1, 3), np.float32)
    return Measurements(
        ego_vel=tile(v1), link_up=np.full((b, 1), link_up), leader_rel=tile(rel * on),
        leader_vel=tile(v1 * on), leader_acc=tile(a1 * on), nbr_rel=none, nbr_vel=none,
        nbr_offset=none, nbr_mask=np.zeros((b, 1, 1), bool),
        nbr_index=-np.ones((b, 1, 1), np.int64), offsets=np.array([[0.0, 1.0, 0.0]], np.float32))


def _to_torch(m: Measurements) -> Measurements:
    return Measurements(*(None if x is None else torch.as_tensor(x) for x in m))


def test_a_turning_leader_is_carried_exactly_through_a_blackout():
    """Known answer: jammed after one sample for 5 s (0.8 of a turn). The constant-turn-rate
    model is exact for a circle, so the remembered slot error and leader velocity are the
    true ones at the end, and the age feature says 5 s."""
    mem = memory.update(None, _circle_sample(0.0, True), DT)
    assert mem.known.all() and float(mem.age[0, 0]) == 0.0
    for k in range(1, 251):
        mem = memory.update(mem, _circle_sample(k * DT, False), DT)
    truth = _circle_sample(250 * DT, True)
    cols = memory.columns(mem, truth.offsets)
    np.testing.assert_allclose(cols[..., 0:3], truth.leader_rel - truth.offsets, atol=1e-4)
    np.testing.assert_allclose(cols[..., 3:6], truth.leader_vel, atol=1e-4)
    np.testing.assert_allclose(cols[..., 6], 5.0 / (5.0 + memory.AGE_SCALE), atol=1e-4)
    # a new sample replaces the memory at once, age 0, and equals the link fields
    mem = memory.update(mem, truth, DT)
    cols = memory.columns(mem, truth.offsets)
    np.testing.assert_array_equal(cols[..., 0:3], truth.leader_rel - truth.offsets)
    assert float(cols[0, 0, 6]) == 0.0


def test_the_leader_acceleration_is_the_links_then_the_remembered_turns():
    """Known answer (``leader_acc``): the link's acceleration while linked; through a 5 s
    blackout on the circle, the remembered turn's centripetal acceleration, which is the
    true one there; the columns come after the memory's seven."""
    linked = _circle_sample(0.0, True)
    mem = memory.update(None, linked, DT)
    np.testing.assert_array_equal(memory.acceleration(mem, linked), linked.leader_acc)
    for k in range(1, 251):
        jammed = _circle_sample(k * DT, False)
        mem = memory.update(mem, jammed, DT)
    acc = memory.acceleration(mem, jammed)
    np.testing.assert_allclose(acc, _circle_sample(250 * DT, True).leader_acc, atol=1e-4)
    assert float(np.abs(jammed.leader_acc).max()) == 0.0  # the link gave nothing
    obs = memory.with_memory(np.zeros((1, 1, 10), np.float32), mem, jammed.offsets, acc)
    assert obs.shape == (1, 1, 20)
    np.testing.assert_array_equal(obs[..., 17:20], acc)
    np.testing.assert_array_equal(obs[..., 10:17], memory.columns(mem, jammed.offsets))


def test_no_sample_yet_is_zero_with_age_feature_one_and_rows_can_be_refreshed():
    jammed = _circle_sample(0.0, False, b=2)
    mem = memory.update(None, jammed, DT)
    cols = memory.columns(mem, jammed.offsets)
    assert not mem.known.any()
    np.testing.assert_array_equal(cols[..., :6], 0.0)
    np.testing.assert_array_equal(cols[..., 6], 1.0)
    linked = memory.update(None, _circle_sample(0.0, True, b=2), DT)
    mixed = memory.select_rows(np.array([True, False]), linked, mem)
    assert mixed.known.tolist() == [[True], [False]]


def test_numpy_and_torch_give_the_same_memory():
    """One implementation for the simulator (torch) and the flight runtime (NumPy)."""
    mem_n = mem_t = None
    for k in range(40):
        m = _circle_sample(k * DT, k % 15 < 3, b=3)
        mem_n = memory.update(mem_n, m, DT)
        mem_t = memory.update(mem_t, _to_torch(m), DT)
    for a, b in zip(memory.columns(mem_n, m.offsets),
                    memory.columns(mem_t, torch.as_tensor(m.offsets)).numpy(), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_the_estimate_head_uses_memory_for_a_jammed_follower_alone():
    """With memory, a jammed follower with no neighbour but a remembered sample is served
    by the link readout (flag up in o1*); without a sample it keeps its blanked o1."""
    from resform.learning.networks import Actor

    torch.manual_seed(0)
    actor = Actor("gat", 4, 32, normalize=False, fuse="estimate", memory=True)
    self_obs = torch.zeros(2, 17)
    self_obs[:, 10:16] = torch.randn(2, 6)
    self_obs[0, 16] = 0.3  # remembered, 0.3 age feature
    self_obs[1, 16] = 1.0  # nothing remembered
    mask = torch.zeros(2, 4, dtype=torch.bool)
    src = actor.net._has_source(self_obs, mask)
    assert src.squeeze(-1).tolist() == [1.0, 0.0]
    with torch.no_grad():
        est = actor.net._readout(torch.zeros(2, actor.net.encoder.out_dim), self_obs,
                                 self_obs, mask)
        star = actor.net._estimated_self_obs(self_obs, est, self_obs[:, 9:10], src)
    assert float(star[0, 9]) == 1.0 and float(star[1, 9]) == 0.0
    torch.testing.assert_close(star[0, 3:9], est[0])
    torch.testing.assert_close(star[1], self_obs[1])



def _gated(normalize: bool):
    from resform.learning.networks import Actor

    torch.manual_seed(0)
    return Actor("gat", 4, 32, normalize=normalize, fuse="estimate", memory=True,
                 memory_fuse="gate")


def test_the_memory_gate_blends_per_row_as_documented():
    """Gated memory: memory alone with no neighbour, the neighbour readout alone with no
    memory, a per-field convex blend of the two with both (normalize off: raw units)."""
    actor = _gated(normalize=False)
    net = actor.net
    self_obs = torch.zeros(3, 17)
    self_obs[:, 10:16] = torch.randn(3, 6)
    self_obs[:, 16] = torch.tensor([0.3, 1.0, 0.3])  # memory, none, memory
    mask = torch.tensor([[False] * 4, [True, False, False, False], [True, True, False, False]])
    feat = torch.randn(3, net.encoder.out_dim)
    feat[0] = 0.0  # no neighbour: the encoder gives exactly zero
    with torch.no_grad():
        est = net._readout(feat, self_obs, self_obs, mask)
        nbr_only = net.link_readout(feat)
    torch.testing.assert_close(est[0], self_obs[0, 10:16])
    torch.testing.assert_close(est[1], nbr_only[1])
    lo = torch.minimum(self_obs[2, 10:16], nbr_only[2])
    hi = torch.maximum(self_obs[2, 10:16], nbr_only[2])
    assert ((est[2] > lo) | torch.isclose(est[2], lo)).all()
    assert ((est[2] < hi) | torch.isclose(est[2], hi)).all()
    assert not torch.allclose(est[2], self_obs[2, 10:16])
    assert not torch.allclose(est[2], nbr_only[2])


def test_the_gated_trunk_never_sees_the_memory_of_a_linked_follower():
    """Gated, the trunk's input is o1's ten columns: a linked follower's action does not
    depend on the memory columns; a jammed one alone with a memory flies the remembered
    fields with the flag up, the action of a linked follower on those fields."""
    actor = _gated(normalize=True)
    g = torch.Generator().manual_seed(1)
    actor.net.norm_self.update(torch.randn(500, 17, generator=g))
    assert actor.net.trunk[0].in_features == 10
    linked = torch.randn(4, 17, generator=g)
    linked[:, 9] = 1.0
    linked[:, 16] = torch.rand(4, generator=g) * 0.9
    other = linked.clone()
    other[:, 10:17] = torch.randn(4, 7, generator=g)
    other[:, 16] = other[:, 16].abs().clamp(max=0.9)
    mask = torch.zeros(4, 4, dtype=torch.bool)
    nbr = torch.zeros(4, 4, 6)
    with torch.no_grad():
        torch.testing.assert_close(actor(linked, nbr, mask), actor(other, nbr, mask))
        jammed = linked.clone()
        jammed[:, 3:10] = 0.0
        as_linked = linked.clone()
        as_linked[:, 3:9] = linked[:, 10:16]
        torch.testing.assert_close(actor(jammed, nbr, mask), actor(as_linked, nbr, mask))


def test_memory_gate_needs_memory_and_the_estimate_head():
    from resform.learning.config import PPOConfig

    with pytest.raises(ValueError, match="memory_fuse"):
        PPOConfig(memory_fuse="gate", fuse="estimate")
    with pytest.raises(ValueError, match="memory_fuse"):
        PPOConfig(memory_fuse="gate", memory=True)
    PPOConfig(memory_fuse="gate", memory=True, fuse="estimate")
    with pytest.raises(ValueError, match="memory_source"):
        PPOConfig(memory_source="relay")
    PPOConfig(memory_source="relay", memory=True)
    with pytest.raises(ValueError, match="leader_acc"):
        PPOConfig(leader_acc=True)
    PPOConfig(leader_acc=True, memory=True)


TINY = """
name = "tiny"
episode_steps = 20
[formation]
offsets = [[-0.5, 1.0, 0.0], [0.0, 1.0, 0.0], [0.5, 1.0, 0.0]]
[leader]
trajectories = [{ type = "circle" }, { type = "line_x" }]
spawn = { kind = "ball", center = [0.0, 0.0, 1.0], radius = 0.5 }
[followers]
spawn = { kind = "ball", radius = 0.5 }
[[attackers]]
position = [0.0, 0.5, 1.0]
range = 1.0
targets = "all"
jitter = [0.5, 0.5, 0.5]
bursts = { mean_on = 0.1, mean_off = 0.1 }
"""


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return str(p)


def _cfg(scenario: str, steps: int, **extra):
    from resform.learning.config import PPOConfig

    return PPOConfig(scenario=scenario, encoder="gat", total_steps=steps, n_envs=2, horizon=16,
                     sim="eager", batch_size=32, epochs=2, hidden=32, checkpoints=3, seed=3,
                     memory=True, **extra)


@pytest.mark.parametrize("extra", [{}, {"fuse": "estimate", "aux_coef": 1.0},
                                   {"fuse": "estimate", "aux_coef": 1.0, "memory_fuse": "gate"},
                                   {"fuse": "estimate", "aux_coef": 1.0, "memory_fuse": "gate",
                                    "memory_source": "relay"},
                                   {"fuse": "estimate", "aux_coef": 1.0, "memory_fuse": "gate",
                                    "memory_source": "relay", "leader_acc": True,
                                    "residual": 0.1},
                                   {"fuse": "estimate", "aux_coef": 1.0, "memory_fuse": "gate",
                                    "memory_source": "relay-law", "leader_acc": True,
                                    "residual": 0.02, "residual_law": "reference",
                                    "residual_source": "memory", "law_refresh": True,
                                    "correction": "jammed"},
                                   {"fuse": "estimate", "aux_coef": 1.0, "memory_fuse": "gate",
                                    "memory_source": "relay-law", "leader_acc": True,
                                    "residual": 0.02, "residual_law": "reference",
                                    "residual_source": "memory", "law_refresh": True,
                                    "correction": "jammed", "law_per_scenario": True,
                                    "residual_noise": True},
                                   {"fuse": "estimate", "aux_coef": 1.0, "memory_fuse": "gate",
                                    "memory_source": "relay-sensed-law", "leader_acc": True,
                                    "residual": 0.02, "residual_law": "reference",
                                    "residual_source": "memory", "law_refresh": True,
                                    "correction": "jammed"}])
def test_exact_resume_with_memory(tiny, tmp_path, extra):
    """The memory is part of the rollout state: a run stopped and resumed equals the
    uninterrupted one to the bit (episodes end inside the run: 20 steps, staggered)."""
    from resform.learning.checkpoint import load_policy_file
    from resform.learning.ppo import train_ppo
    from resform.learning.train import resume_run

    full, part = tmp_path / "full", tmp_path / "part"
    train_ppo(_cfg(tiny, 96 * 3, **extra), full, progress=False)
    train_ppo(_cfg(tiny, 96 * 3, **extra), part, stop_after=96, progress=False)
    resume_run(part, progress=False)
    a = load_policy_file(full / "final" / "policy.safetensors")
    b = load_policy_file(part / "final" / "policy.safetensors")
    assert a[1]["memory"] == "1"
    assert a[0].keys() == b[0].keys() and all(torch.equal(a[0][k], b[0][k]) for k in a[0])


def test_trainer_memory_matches_a_fresh_replay_of_its_measurements(tiny):
    """The trainer's memory after a rollout is what :func:`memory.update` gives on the
    measurements it saw, step by step, with re-spawned environments starting afresh."""
    from resform.learning.ppo import build_trainer
    from resform.simulation.core import reset_where as real_reset_where

    tr = build_trainer(_cfg(tiny, 96 * 2))
    seen: list = []
    orig_step = tr.step_fn

    def step(params, state, action):
        out = orig_step(params, state, action)
        seen.append(("step", out.meas))
        return out

    tr.step_fn = step
    import resform.learning.ppo as ppo_mod

    def spy(params, out, done, gen):
        new = real_reset_where(params, out, done, gen)
        seen.append(("reset", new.meas, done.clone()))
        return new

    ppo_mod.reset_where, saved = spy, ppo_mod.reset_where
    try:
        tr._reset_envs()
        mem = memory.update(None, tr.out.meas, tr.params.scenario.dt)
        tr.collect()
    finally:
        ppo_mod.reset_where = saved
    dt = tr.params.scenario.dt
    for ev in seen:
        if ev[0] == "step":
            mem = memory.update(mem, ev[1], dt)
        else:
            mem = memory.select_rows(ev[2], memory.update(None, ev[1], dt), mem)
    assert any(ev[0] == "reset" for ev in seen)
    for a, b in zip(mem, tr.memory, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("memory_fuse,source,acc", [("trunk", "own", False),
                                                   ("gate", "own", False),
                                                   ("gate", "relay", False),
                                                   ("gate", "relay", True),
                                                   ("gate", "relay-law", True)])
def test_memory_policy_exports_and_the_flight_runtime_carries_its_memory(tiny, tmp_path,
                                                                           memory_fuse, source,
                                                                           acc):
    """A memory policy exports with a 17-column o1 (20 with ``leader_acc``); onnxruntime
    matches torch on it; the flight runtime appends the memory columns it carries tick to
    tick, which grow in age while a follower is jammed and equal the link fields while it
    is linked, and the leader acceleration after them (with ``relay-law``, the relayed
    one's tangential part too)."""
    pytest.importorskip("onnxruntime")
    from resform.deployment.export import export_onnx, onnx_metadata
    from resform.deployment.flight_config import load_flight_config
    from resform.deployment.formation import FormationController
    from resform.deployment.policy import OnnxPolicy
    from resform.learning.policies import load_actor
    from resform.learning.ppo import train_ppo

    run = tmp_path / "run"
    extra = {"leader_acc": True, "residual": 0.1} if acc else {}
    dim = 20 if acc else 17
    train_ppo(_cfg(tiny, 96, fuse="estimate", aux_coef=1.0, memory_fuse=memory_fuse,
                   memory_source=source, **extra), run, progress=False)
    onnx_path = export_onnx(run, tmp_path / "p.onnx")
    assert onnx_metadata(onnx_path)["memory"] == "1"
    assert onnx_metadata(onnx_path)["memory_fuse"] == memory_fuse
    assert onnx_metadata(onnx_path)["memory_source"] == source
    pol = OnnxPolicy(onnx_path)
    assert onnx_metadata(onnx_path)["leader_acc"] == str(int(acc))
    assert pol.memory and pol.self_dim == dim and pol.memory_source == source
    assert pol.leader_acc == acc
    actor, _ = load_actor(run)
    assert actor.net.leader_acc == acc and actor.residual == (0.1 if acc else 0.0)
    x = torch.randn(5, dim)
    x[:, 9] = (x[:, 9] > 0).float()
    x[:, 16] = torch.rand(5)
    nbr, mask = torch.randn(5, pol.n_max, 6), torch.rand(5, pol.n_max) > 0.5
    with torch.no_grad():
        ref = actor(x, nbr, mask).numpy()
    np.testing.assert_allclose(pol(x.numpy(), nbr.numpy(), mask.numpy()), ref, atol=1e-5)

    cfg = load_flight_config("paper_flight")
    ctl = FormationController(cfg, pol)
    assert ctl.memory is None  # the warm-up's memory is dropped
    n = cfg.n_drones
    pos = np.asarray(cfg.offsets_all, float) + [0.0, 0.0, 1.5]
    vel = np.tile([0.5, 0.0, 0.0], (n, 1))
    z = np.zeros(3)
    ctl.att_targets[:] = False  # linked first
    a1 = np.array([0.3, 0.0, 0.0])  # along the velocity: no turn, the memory goes straight
    out = ctl.step(pos, vel, np.ones(n, bool), pos[0], vel[0], a1)
    assert out.self_obs.shape == (n - 1, dim)
    if acc:  # the link's leader acceleration, linked
        np.testing.assert_allclose(out.self_obs[:, 17:20], np.tile(a1, (n - 1, 1)), atol=1e-6)
    np.testing.assert_allclose(out.self_obs[:, 10:16], out.self_obs[:, 3:9], atol=1e-6)
    assert (out.self_obs[:, 16] == 0).all()
    ctl.att_targets[:] = True  # now every follower is jammed, wherever the jammer is
    ctl.att_range[:] = 1e3
    if source != "own":
        ctl.att_targets[:, 0] = False  # ... but F1, whose fresh sample the others relay
    for _ in range(3):
        pos = pos + vel * ctl.dt
        out = ctl.step(pos, vel, np.ones(n, bool), pos[0], vel[0], a1)
    if source != "own":
        assert out.attacked[1:].all() and not out.attacked[0]
        assert (out.self_obs[1:, 3:10] == 0).all()
        # hops of 1 ms (0 for F2, which senses the leader 0.8 m away), not the 60 ms since
        # the jamming began
        age = out.self_obs[1:, 16]
        assert (age < 1e-3).all() and (age > 0).any() and age[0] == 0
    else:
        assert out.attacked.all() and (out.self_obs[:, 3:10] == 0).all()
        np.testing.assert_allclose(out.self_obs[:, 16],
                                   3 * ctl.dt / (3 * ctl.dt + memory.AGE_SCALE), rtol=1e-5)
    np.testing.assert_allclose(out.self_obs[:, 13:16], np.tile([0.5, 0.0, 0.0], (n - 1, 1)),
                               atol=1e-6)
    if acc and source != "own":  # F2 linked too: F3 and F4 relay a linked sample (with its
        ctl.att_targets[:, 1] = False  # tangential a1), and none of them senses the leader
        out = ctl.step(pos + vel * ctl.dt, vel, np.ones(n, bool), pos[0] + vel[0] * ctl.dt,
                       vel[0], a1)
        assert out.attacked[2:].all() and not out.attacked[:2].any()
        want = a1 if source == "relay-law" else z  # "relay": the straight turn's centripetal
        np.testing.assert_allclose(out.self_obs[2:, 17:20], np.tile(want, (n - 3, 1)),
                                   atol=1e-6)
