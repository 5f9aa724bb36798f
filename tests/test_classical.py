"""Classical baselines: the displacement law holds the formation, and the attack hurts it."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from conftest import make_scenario

from resform.control.classical import CLASSICAL, DisplacementController, reference_set
from resform.evaluation.rollout import run_episodes
from resform.simulation.core import Simulator
from resform.simulation.scenario import load_scenario


def test_displacement_holds_formation_without_attack():
    scen = load_scenario("circle-no-attack")
    s = run_episodes(scen, DisplacementController(scen), "displacement", 10, 0).summary()
    assert s["formation_error"] < 0.5  # the paper reports 0.29
    assert s["collision_rate"] <= 0.001


def test_displacement_clearly_worse_under_attack():
    clean = load_scenario("circle-no-attack")
    attacked = load_scenario("circle")
    a = run_episodes(clean, DisplacementController(clean), "d", 10, 0).summary()
    b = run_episodes(attacked, DisplacementController(attacked), "d", 10, 0).summary()
    assert b["attacked_fraction"] > 0.02
    assert b["formation_error"] > 3 * a["formation_error"]
    # the jammed follower (F2, index 0) is the one that suffers
    pf = b["per_follower"]["formation_error"]
    assert pf[0] > 3 * max(pf[1:])


def test_controllers_see_only_blanked_link_under_attack():
    scen = make_scenario(attackers=[{"position": [0.0, 0.0, 1.0], "range": 10.0,
                                     "targets": "all"}])
    out = Simulator(scen).reset(2)
    rel, des, mask = reference_set(out.meas)
    assert not mask[..., 0].any()  # leader slot unusable when jammed
    for name, cls in CLASSICAL.items():
        act = cls(scen)(out.meas, out.obs)
        assert act.shape == (2, 3, 4) and torch.isfinite(act).all(), name
        assert act.abs().max() <= 1.0


def test_displacement_is_paper_law_at_rest():
    # At rest in the slots with a hovering leader, the law commands nothing.
    scen = make_scenario()
    out = Simulator(scen).reset(1)
    act = DisplacementController(scen)(out.meas, out.obs)
    assert torch.allclose(act, torch.zeros_like(act), atol=1e-6)


def _meas(link_up: bool, nbr_rel, nbr_offset, nbr_vel, nbr_index, ego_vel=(0.3, 0.0, 0.0)):
    """One follower at slot (0, 1, 0) behind the leader, the given sensed neighbours."""
    from resform.simulation.observation import Measurements

    M = max(len(nbr_rel), 1)
    pad = [(0.0, 0.0, 0.0)] * (M - len(nbr_rel))
    t = lambda x: torch.tensor(x, dtype=torch.float32)  # noqa: E731
    return Measurements(
        ego_vel=t([[ego_vel]]), link_up=torch.tensor([[link_up]]),
        leader_rel=t([[(0.2, 1.1, 0.0)]]) if link_up else t([[(0.0, 0.0, 0.0)]]),
        leader_vel=t([[(1.0, 0.0, 0.0)]]) if link_up else t([[(0.0, 0.0, 0.0)]]),
        leader_acc=t([[(0.0, 0.0, 0.0)]]),
        nbr_rel=t([[list(nbr_rel) + pad]]), nbr_vel=t([[list(nbr_vel) + pad]]),
        nbr_offset=t([[list(nbr_offset) + pad]]),
        nbr_mask=torch.tensor([[[True] * len(nbr_rel) + [False] * len(pad)]]),
        nbr_index=torch.tensor([[list(nbr_index) + [-1] * len(pad)]]),
        offsets=t([(0.0, 1.0, 0.0)]))


def test_nbr_displacement_toy_cases():
    scen = load_scenario("circle")
    nbr = CLASSICAL["nbr-displacement"](scen)
    disp = DisplacementController(scen)
    # linked: exactly the displacement law
    m = _meas(True, [(0.5, 0.0, 0.0)], [(0.5, 0.0, 0.0)], [(1.0, 0.0, 0.0)], [2])
    torch.testing.assert_close(nbr.acceleration(m), disp.acceleration(m))
    # jammed, the leader among the neighbours: the slot error it gives is the true one
    # (p_i - p_1 = (0.2, 1.1, 0) -> error (0.2, 0.1, 0)), its velocity the leader's
    m = _meas(False, [(-0.2, -1.1, 0.0)], [(0.0, -1.0, 0.0)], [(1.0, 0.0, 0.0)], [0])
    err, v1 = torch.tensor([0.2, 0.1, 0.0]), torch.tensor([1.0, 0.0, 0.0])
    want = -nbr.kv * (torch.tensor([0.3, 0.0, 0.0]) - v1) - nbr.kp * err
    torch.testing.assert_close(nbr.acceleration(m)[0, 0], want)
    # jammed, two neighbours on their slots with one 0.1 m off: the mean of their estimates
    m = _meas(False, [(0.5, 0.0, 0.0), (0.0, 1.0, 0.0)], [(0.5, 0.0, 0.0), (0.0, 1.1, 0.0)],
              [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0)], [3, 5])
    err = torch.tensor([0.0, 0.05, 0.0])
    want = -nbr.kv * (torch.tensor([0.3, 0.0, 0.0]) - torch.tensor([0.5, 0.5, 0.0])) - nbr.kp * err
    torch.testing.assert_close(nbr.acceleration(m)[0, 0], want)
    # jammed and alone: it coasts (zero acceleration, the velocity command is its own)
    m = _meas(False, [], [], [], [])
    assert torch.equal(nbr.acceleration(m), torch.zeros(1, 1, 3))
    act = nbr(m)
    torch.testing.assert_close(act[0, 0, :3], torch.tensor([0.3, 0.0, 0.0]) / scen.dynamics.v_max)


def test_nbr_displacement_on_the_paper_missions():
    """The issue-13 numbers (10 episodes, seed 3): precise where the jammed follower keeps a
    neighbour; on the Circle better than the paper's naive displacement law."""
    got = {}
    for mission in ("circle-no-attack", "circle"):
        scen = load_scenario(mission)
        roll = run_episodes(scen, CLASSICAL["nbr-displacement"](scen), "nbr", 10, seed=3)
        got[mission] = roll.summary()["formation_error"]
    assert abs(got["circle-no-attack"] - 0.019) < 0.002, got
    assert abs(got["circle"] - 0.077) < 0.005, got
    disp = run_episodes(load_scenario("circle"), DisplacementController(load_scenario("circle")),
                        "displacement", 10, seed=3).summary()["formation_error"]
    assert got["circle"] < 0.7 * disp, (got, disp)


def _leader_sample(t: float, link_up: bool, radius: float = 2.0, omega: float = 1.0):
    """One follower riding rigidly with a leader on a circle (p_1 = R (cos wt, sin wt, 0)):
    its own velocity is the leader's, so p_i - p_1 stays (0.2, 1.1, 0)."""
    from resform.simulation.observation import Measurements

    c, s = torch.cos(torch.tensor(omega * t)), torch.sin(torch.tensor(omega * t))
    v1 = radius * omega * torch.stack([-s, c, torch.tensor(0.0)])
    a1 = -radius * omega ** 2 * torch.stack([c, s, torch.tensor(0.0)])
    up = torch.tensor([[link_up]])
    keep = lambda x: x.view(1, 1, 3) * float(link_up)  # noqa: E731 - blanked when jammed
    none = torch.zeros(1, 1, 1, 3)
    return Measurements(
        ego_vel=v1.view(1, 1, 3), link_up=up, leader_rel=keep(torch.tensor([0.2, 1.1, 0.0])),
        leader_vel=keep(v1), leader_acc=keep(a1), nbr_rel=none, nbr_vel=none,
        nbr_offset=none, nbr_mask=torch.zeros(1, 1, 1, dtype=torch.bool),
        nbr_index=-torch.ones(1, 1, 1, dtype=torch.int64),
        offsets=torch.tensor([[0.0, 1.0, 0.0]])), v1, a1


def test_pred_displacement_carries_a_turning_leader_through_a_blackout():
    """Known answer: a leader on a 2 m circle at 1 rad/s, jammed after one sample for 5 s
    (250 steps, 0.8 of a turn). The constant-turn-rate model is exact for it, so the
    prediction stays on the true leader and the law is the linked one fed the true data."""
    scen = load_scenario("circle")
    pred, disp = CLASSICAL["pred-displacement"](scen), DisplacementController(scen)
    m, _, _ = _leader_sample(0.0, True)
    torch.testing.assert_close(pred.acceleration(m), disp.acceleration(m))  # linked: same law
    for k in range(1, 251):
        m, v1, a1 = _leader_sample(k * scen.dt, False)
        got = pred.acceleration(m)
    truth, _, _ = _leader_sample(250 * scen.dt, True)
    torch.testing.assert_close(pred.memory.rel, truth.leader_rel, atol=1e-4, rtol=0)
    torch.testing.assert_close(pred.memory.vel, v1.view(1, 1, 3), atol=1e-4, rtol=0)
    torch.testing.assert_close(got, disp.acceleration(truth), atol=1e-3, rtol=0)
    naive = disp.acceleration(m)  # the paper's law on the blanked data is far off
    assert (naive - got).norm() > 3.0


def test_pred_displacement_without_a_sample_is_the_displacement_law_and_reset_forgets():
    scen = load_scenario("circle")
    pred, disp = CLASSICAL["pred-displacement"](scen), DisplacementController(scen)
    jammed, _, _ = _leader_sample(0.0, False)
    torch.testing.assert_close(pred.acceleration(jammed), disp.acceleration(jammed))
    pred.acceleration(_leader_sample(0.0, True)[0])  # a sample: now it predicts
    assert (pred.acceleration(jammed) - disp.acceleration(jammed)).norm() > 1.0
    pred.reset()  # a new batch of episodes: nothing remembered
    torch.testing.assert_close(pred.acceleration(jammed), disp.acceleration(jammed))


def test_pred_displacement_when_the_whole_swarm_is_jammed():
    """Memory is what survives a whole-swarm blackout (issue 14): on the paper's Circle with
    every follower in range jammed it more than halves the displacement law's error, where
    the neighbour estimate of issue 13 is worse than both (its neighbours are jammed too)."""
    from resform.simulation.scenario import _to_dict, validate_scenario_dict

    raw = _to_dict(load_scenario("circle"))
    raw["attackers"][0]["targets"] = "all"
    scen = validate_scenario_dict(raw, name="circle-all-jammed")
    ef = {c: run_episodes(scen, CLASSICAL[c](scen), c, 4, seed=3).summary()["formation_error"]
          for c in ("displacement", "nbr-displacement", "pred-displacement")}
    assert ef["pred-displacement"] < 0.5 * ef["displacement"] < ef["nbr-displacement"], ef


def _chain(link_up, messages_ok=None):
    """A leader and three followers on a line 0.6 m apart, neighbour range 0.7 m: each
    follower senses only the drones next to it (F1 the leader and F2, F2 F1 and F3, F3 F2)."""
    from resform.simulation.observation import measure

    pos = torch.tensor([[[0.0, 0.0, 1.0], [0.6, 0.05, 1.0], [1.2, -0.05, 1.0],
                         [1.8, 0.1, 1.0]]])
    vel = torch.tensor([[[0.5, 0.0, 0.0], [0.4, 0.1, 0.0], [0.6, 0.0, 0.0],
                         [0.5, -0.1, 0.0]]])
    offsets = torch.tensor([[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [1.2, 0.0, 0.0],
                            [1.8, 0.0, 0.0]])
    meas = measure(pos, vel, torch.tensor([[0.0, 0.3, 0.0]]), torch.tensor([link_up]),
                   offsets, comm_range=0.7, n_max=2)
    if messages_ok is not None:
        meas = meas._replace(messages_ok=torch.tensor([messages_ok]))
    return meas, pos[:, 1:] - pos[:, :1]


def test_relay_carries_the_leader_estimate_hop_by_hop():
    """Known answer: F1 linked, F2 and F3 jammed with nothing remembered. One round gives F2
    the exact p_2 - p_1 through F1; F3, two hops away, needs a second round."""
    from resform.simulation import memory
    from resform.simulation.memory import relay

    meas, truth = _chain([True, False, False])
    mem0 = memory.update(None, meas, 0.02)
    assert mem0.known.tolist() == [[True, False, False]]
    one = relay(mem0, meas, hops=1)
    assert one.known.tolist() == [[True, True, False]]
    torch.testing.assert_close(one.rel[0, :2], truth[0, :2])
    two = relay(mem0, meas, hops=2)
    acc = two.acc
    assert two.known.all()
    torch.testing.assert_close(two.rel, truth)
    torch.testing.assert_close(two.vel, torch.tensor([[0.5, 0.0, 0.0]]).expand(1, 3, 3))
    torch.testing.assert_close(acc, torch.tensor([[0.0, 0.3, 0.0]]).expand(1, 3, 3))
    torch.testing.assert_close(two.age[0, 1:], torch.tensor([1e-3, 2e-3]))


def test_relay_needs_messages_and_prefers_the_freshest_estimate():
    from resform.simulation import memory
    from resform.simulation.memory import relay

    meas, truth = _chain([True, False, False], messages_ok=[True, False, True])
    mem = relay(memory.update(None, meas, 0.02), meas)
    assert mem.known.tolist() == [[True, False, False]]  # F2 cut: nothing reaches F2 or F3
    # F3 holds an old estimate (2 s); F2, freshly relayed, replaces it with the exact one
    meas, truth = _chain([True, False, False])
    old = memory.update(None, meas, 0.02)
    stale = old.rel.clone()
    stale[:, 1:] += 1.0
    old = old._replace(rel=stale, age=torch.tensor([[0.0, 5.0, 2.0]]),
                       known=torch.ones_like(old.known))
    mem = relay(old, meas)
    torch.testing.assert_close(mem.rel, truth)
    # all jammed and the leader out of sight: F3's 0.5 s estimate is the freshest, so F3
    # keeps its own and F2 takes F3's, moved by the sensed p_3 - p_2
    lone = meas._replace(link_up=torch.tensor([[False, False, False]]))
    blind = lone._replace(nbr_mask=lone.nbr_mask & (lone.nbr_index != 0))
    own = old._replace(age=torch.tensor([[3.0, 3.0, 0.5]]))
    mem = relay(own, blind)
    torch.testing.assert_close(mem.rel[0, 2], own.rel[0, 2])
    torch.testing.assert_close(mem.rel[0, 1], own.rel[0, 2] - (truth[0, 2] - truth[0, 1]))
    torch.testing.assert_close(mem.age[0], torch.tensor([0.502, 0.501, 0.5]))
    # F1 jammed but sensing the leader: exact by sensing, and F2, F3 take it from there
    mem = relay(own, lone)
    torch.testing.assert_close(mem.rel, truth)


def test_relay_displacement_without_messages_is_pred_displacement():
    """With every message cut (jam_messages on the whole-swarm jammer) the relay controller
    flies as pred-displacement, the leader that a follower senses by range its one extra
    (within 1 %); with the messages it is far better on the paper's Circle."""
    from resform.simulation.scenario import _to_dict, validate_scenario_dict

    raw = _to_dict(load_scenario("circle"))
    raw["attackers"][0].update(targets="all", jam_messages=True, range=3.0)
    scen = validate_scenario_dict(raw, name="circle-all-jammed-no-messages")
    rel = run_episodes(scen, CLASSICAL["relay-displacement"](scen), "relay", 2, seed=3)
    pred = run_episodes(scen, CLASSICAL["pred-displacement"](scen), "pred", 2, seed=3)
    a, b = rel.summary()["formation_error"], pred.summary()["formation_error"]
    assert a != b and abs(a - b) < 0.01 * b, (a, b)
    circle = load_scenario("circle")
    ef = {c: run_episodes(circle, CLASSICAL[c](circle), c, 4, seed=3).summary()["formation_error"]
          for c in ("relay-displacement", "pred-displacement")}
    assert ef["relay-displacement"] < 0.025 < ef["pred-displacement"], ef


@pytest.mark.parametrize("trust", ["link", "sensed"])
def test_relay_gives_the_same_values_on_numpy(trust):
    """The flight runtime runs the relay on NumPy: same estimates as on torch."""
    import numpy as np

    from resform.simulation import memory

    meas, _ = _chain([True, False, False], messages_ok=[True, True, True])
    mem = memory.update(None, meas, 0.02)
    mem = mem._replace(age=torch.tensor([[0.0, 0.7, 0.2]]), known=torch.ones_like(mem.known))
    as_np = lambda t: t._replace(**{k: v.numpy() for k, v in t._asdict().items()  # noqa: E731
                                    if isinstance(v, torch.Tensor)})
    if trust == "sensed":
        meas = _spoofed(meas, [0.3, -0.2, 0.0])
    got_t = memory.relay(mem, meas, trust=trust)
    got_n = memory.relay(as_np(mem), as_np(meas), trust=trust)
    acc_t, acc_n = got_t.acc, got_n.acc
    for a, b in zip(got_t, got_n, strict=True):
        assert isinstance(b, np.ndarray)
        np.testing.assert_allclose(b, a.numpy(), atol=1e-6)
    np.testing.assert_allclose(acc_n, acc_t.numpy(), atol=1e-6)


def test_relay_reference_commands_the_velocity_reference_law_on_a_linked_follower():
    """Known answer: with k_v = 1 / tau and k_p = 1 / (4 tau^2) the command is
    ``v_1 + tau a_1 - e / (4 tau)`` whatever the follower's own velocity, and on the
    unattacked Circle it holds the slot far tighter than the paper's gains do."""
    from resform.control.classical import RelayReferenceController

    scen = load_scenario("circle-no-attack")
    out = Simulator(scen, seed=0).reset(3)
    meas = out.meas._replace(ego_vel=torch.randn_like(out.meas.ego_vel))
    tau, v_max = scen.dynamics.tau, scen.dynamics.v_max
    ctl = RelayReferenceController(scen)
    assert (ctl.kp, ctl.kv) == (1.0 / (4 * tau * tau), 1.0 / tau)
    e = meas.leader_rel - meas.offsets
    want = (meas.leader_vel + tau * meas.leader_acc - e / (4 * tau)) / v_max
    torch.testing.assert_close(ctl(meas)[..., :3], want.clamp(-1.0, 1.0))
    ref = run_episodes(scen, RelayReferenceController(scen), "r", 4, 0).summary()
    disp = run_episodes(scen, DisplacementController(scen), "d", 4, 0).summary()
    assert ref["formation_error"] < 0.5 * disp["formation_error"]
    assert ref["collision_rate"] == 0.0


def _spoofed(meas, bias):
    """``meas`` with every linked follower's link forged: the leader appears ``bias`` away
    (``leader_rel`` minus the bias, as the simulator's spoofer does); the flag stays up."""
    b = torch.tensor(bias) * meas.link_up[..., None].to(meas.leader_rel.dtype)
    return meas._replace(leader_rel=meas.leader_rel - b)


def test_sensed_chain_passes_the_range_sensed_leader_hop_by_hop():
    """Known answer on the line: F1 senses the leader (hop 0), F2 and F3 get the exact
    ``p_i - p_1`` through one and two hops; a cut message at F2 stops the chain there."""
    from resform.simulation.memory import sensed_chain

    meas, truth = _chain([True, True, True])
    rel, vel, hop, has = sensed_chain(meas)
    assert has.all()
    torch.testing.assert_close(rel, truth)
    torch.testing.assert_close(vel, torch.tensor([[0.5, 0.0, 0.0]]).expand(1, 3, 3))
    assert hop.tolist() == [[0.0, 1.0, 2.0]]
    assert sensed_chain(meas, hops=1)[3].tolist() == [[True, True, False]]
    cut, _ = _chain([True, True, True], messages_ok=[True, False, True])
    assert sensed_chain(cut)[3].tolist() == [[True, False, False]]


def test_relay_trusting_the_sensed_leader_ignores_a_forged_link():
    """A spoofer biases every follower's link by 0.5 m. Trusting the link, the relay keeps
    the forged samples; trusting the sensed leader, every follower the chain reaches has
    the truth, with its link's acceleration and turn rate. Without a spoofer the two trusts
    give the same memory."""
    from resform.simulation import memory

    meas, truth = _chain([True, True, True])
    forged = _spoofed(meas, [0.5, 0.0, 0.0])
    mem = memory.update(None, forged, 0.02)
    by_link = memory.relay(mem, forged)
    by_sense = memory.relay(mem, forged, trust="sensed")
    torch.testing.assert_close(by_link.rel, truth - torch.tensor([0.5, 0.0, 0.0]))
    torch.testing.assert_close(by_sense.rel, truth)
    # the acceleration is the link's, forged or not (range sensing measures none)
    fake_acc = forged._replace(leader_acc=forged.leader_acc + 1.0)
    mem_acc = memory.update(None, fake_acc, 0.02)
    got = memory.relay(mem_acc, fake_acc, trust="sensed")
    torch.testing.assert_close(got.acc, fake_acc.leader_acc)
    torch.testing.assert_close(got.omega, mem_acc.omega)
    torch.testing.assert_close(got.rel, truth)
    honest = memory.update(None, meas, 0.02)
    for a, b in zip(memory.relay(honest, meas), memory.relay(honest, meas, trust="sensed"),
                    strict=True):
        torch.testing.assert_close(a, b)
    # no chain (the leader out of everyone's range): the forged link is all there is
    blind = forged._replace(nbr_mask=forged.nbr_mask & (forged.nbr_index != 0))
    torch.testing.assert_close(memory.relay(mem, blind, trust="sensed").rel, by_link.rel)
    with pytest.raises(ValueError, match="trust"):
        memory.relay(mem, meas, trust="radio")


def test_relay_sensed_is_relay_reference_without_a_spoofer_and_holds_a_spoofed_grid():
    """Closed loop on two validation scenarios (the data designs may be read on): on a
    jammed one it flies exactly as ``relay-reference`` and never suspects anyone; on the
    spoofed grid (``val-05``, the spoofer over the whole formation from the spawn, which
    no guard can see) it holds the true slots, where ``relay-reference`` flies the forged
    ones, and it flags the spoofed followers whose link the sensed chain contradicts."""
    jam, spoof = load_scenario("val-00"), load_scenario("val-05")
    a = run_episodes(jam, CLASSICAL["relay-sensed"](jam), "s", 2, seed=3).summary()
    b = run_episodes(jam, CLASSICAL["relay-reference"](jam), "r", 2, seed=3).summary()
    assert a["formation_error"] == pytest.approx(b["formation_error"], abs=1e-6)
    assert a["spoof_detection"]["false_alarm_rate"] == 0.0
    s = run_episodes(spoof, CLASSICAL["relay-sensed"](spoof), "s", 2, seed=3).summary()
    r = run_episodes(spoof, CLASSICAL["relay-reference"](spoof), "r", 2, seed=3).summary()
    assert s["formation_error"] < 0.1 < 0.3 < r["formation_error"], (s, r)
    det = s["spoof_detection"]
    assert det["detection_rate"] > 0.2 and det["false_alarm_rate"] == 0.0, det


def test_relay_sensed_law_source_hides_a_forged_link_from_the_policy():
    """``memory_source = "relay-sensed-law"``: where the sensed chain reaches, the policy's
    o1 (link fields and memory columns alike) under a forged link is o1 without the
    forgery; ``relay-law`` passes the forgery on."""
    from resform.simulation import memory
    from resform.simulation.observation import policy_observation

    meas, _ = _chain([True, True, False])
    forged = _spoofed(meas, [0.4, 0.2, 0.0])

    def o1(m, source):
        mem, obs = memory.observe(None, m, policy_observation(m).self_obs, 0.02, source, True)
        return obs

    clean = o1(meas, "relay-law")
    torch.testing.assert_close(o1(forged, "relay-sensed-law"), clean)
    assert (o1(forged, "relay-law") - clean).abs().max() > 0.1
    torch.testing.assert_close(o1(meas, "relay-sensed-law"), clean)


def test_relay_sensed_is_relay_reference_with_noise_and_delay():
    """Without a spoofer the sensed chain telescopes the same sensed (noisy, delayed)
    positions as the link, so where chains exist (val-00's leader sits among its
    followers) ``relay-sensed`` flies as ``relay-reference`` with sensing noise and a
    sensing delay, and raises no false alarm."""
    from resform.simulation.memory import sensed_chain
    from resform.simulation.scenario import _to_dict, validate_scenario_dict

    raw = _to_dict(load_scenario("val-00"))
    raw["sensing"] = {"position_noise": 0.05, "velocity_noise": 0.1, "delay": 3}
    scen = validate_scenario_dict(raw, name="val-00-noisy")
    out = Simulator(scen, seed=0).reset(2)
    assert bool(sensed_chain(out.meas)[3].any())  # chains exist in this geometry
    a = run_episodes(scen, CLASSICAL["relay-sensed"](scen), "s", 2, seed=3).summary()
    b = run_episodes(scen, CLASSICAL["relay-reference"](scen), "r", 2, seed=3).summary()
    assert a["formation_error"] == pytest.approx(b["formation_error"], abs=1e-5)
    assert a["spoof_detection"]["false_alarm_rate"] == 0.0


def _with_delays(name: str, sensing: int, actuation: int):  # noqa: ANN202
    from resform.simulation.scenario import _to_dict, validate_scenario_dict

    raw = _to_dict(load_scenario(name))
    raw["sensing"] = {"delay": sensing}
    raw["actuation"] = {"delay": actuation}
    return validate_scenario_dict(raw, name=f"{name}-delayed")


@pytest.mark.parametrize("mission", ["circle-no-attack", "z-direction"])
def test_predict_ahead_is_the_point_mass_and_the_leaders_motion(mission: str) -> None:
    """Known answer: measurements 5 steps old and commands acting 2 steps late, no jammer.
    From each measurement and the last 7 commands, the prediction is the follower's true
    velocity at the step the next command acts (the point mass's velocity loop, exactly)
    and its true position relative to the leader: to 1e-4 m on the circle (a constant
    turn), to 1e-3 m on the Z-direction's line, where the leader speeds up and brakes and
    a turn alone (the acceleration's along-track part dropped) is off by 5x more (measured:
    4.1e-4 m against 8.7e-3 m, mean over 20 phases of the path)."""
    from resform.control.laws import predict_ahead, tangential
    from resform.simulation import memory
    from resform.simulation.scenario import scenario_to_dict, validate_scenario_dict

    D, K = 5, 2
    raw = scenario_to_dict(_with_delays(mission, D, K))
    raw["attackers"] = []
    scen = validate_scenario_dict(raw, name=f"{mission}-delayed-unjammed")
    sim = Simulator(scen, seed=0)
    out = sim.reset(3)
    gen = torch.Generator().manual_seed(0)
    sent, states, preds = [], [], {}  # velocity commands, oldest first; states per step
    for t in range(700):
        if t >= 300 and t % 20 == 0:  # the leader is on its path; 20 phases of it
            mem = memory.update(None, out.meas, scen.dt)  # linked: the sample D steps old
            turn_only = mem._replace(acc=mem.acc - tangential(mem.vel - 0.5 * scen.dt * mem.acc,
                                                               mem.acc))
            preds[t] = [predict_ahead(m, out.meas.ego_vel, sent[-(D + K):], scen.dynamics.tau,
                                      scen.dynamics.accel_max, scen.dt) for m in (mem, turn_only)]
        act = torch.rand(3, scen.n_followers, 4, generator=gen) * 2.4 - 1.2  # some clip
        sent.append(act[..., :3].clamp(-1, 1) * scen.dynamics.v_max)
        out = sim.step(out.state, act)  # acts K steps on: the predicted ones act first
        states.append((out.state.pos, out.state.vel))
    err, err_turn = [], []
    for t, ((pred, v), (pred_turn, _)) in preds.items():
        pos, vel = states[t + K - 1]  # the state the next command acts on
        torch.testing.assert_close(v, vel[:, 1:], atol=1e-5, rtol=0)
        rel = pos[:, 1:] - pos[:, :1]
        err.append(float((pred.rel - rel).abs().max()))
        err_turn.append(float((pred_turn.rel - rel).abs().max()))
    if mission == "circle-no-attack":
        assert max(err) < 1e-4, err
    else:
        assert sum(err) / len(err) < 1e-3 and sum(err) < sum(err_turn) / 5, (err, err_turn)
    same, v0 = predict_ahead(mem, out.meas.ego_vel, [], 0.1, 8.0, scen.dt)
    assert same is mem and v0 is out.meas.ego_vel  # no delay: nothing predicted


def _same_commands(name_a: str, name_b: str, scen, steps: int = 200) -> None:  # noqa: ANN001
    """Controllers ``name_a`` and ``name_b`` give the same actions and spoofing flags, step
    for step, flown by ``name_a`` (2 episodes, seed 2)."""
    a, b = CLASSICAL[name_a](scen), CLASSICAL[name_b](scen)
    sim = Simulator(scen, seed=2)
    out = sim.reset(2)
    for _ in range(steps):
        act = a(out.meas)
        torch.testing.assert_close(act, b(out.meas), atol=0, rtol=0)
        torch.testing.assert_close(a.suspected, b.suspected)
        out = sim.step(out.state, act)


def test_relay_ahead_removes_most_of_a_delay_and_is_relay_sensed_without_one():
    """The Smith predictor on the paper's Circle with a 0.1 s measurement delay: below a
    third of ``relay-sensed``'s error there. With neither delay its commands are
    ``relay-sensed``'s, step for step (the jammer on F2 included)."""
    delayed = _with_delays("circle-no-attack", 5, 0)
    ahead = run_episodes(delayed, CLASSICAL["relay-ahead"](delayed), "a", 2, seed=1)
    plain = run_episodes(delayed, CLASSICAL["relay-sensed"](delayed), "s", 2, seed=1)
    assert ahead.summary()["formation_error"] < plain.summary()["formation_error"] / 3
    assert ahead.summary()["collision_rate"] == 0.0
    _same_commands("relay-ahead", "relay-sensed", load_scenario("circle"))


def test_relay_ahead_runs_on_numpy_and_refuses_misuse():
    """The flight runtime's NumPy law gives the torch law's commands; a law that does not
    predict takes no ``ahead_steps``, and a predicting one has no acceleration alone."""
    import numpy as np

    from resform.control.laws import MemoryLaw

    scen = _with_delays("circle", 2, 1)
    sim = Simulator(scen, seed=0)
    out = sim.reset(2)
    lt = MemoryLaw("relay-ahead", 0.1, scen.dt, ahead_steps=3, v_max=3.0, accel_max=8.0)
    ln = MemoryLaw("relay-ahead", 0.1, scen.dt, ahead_steps=3, v_max=3.0, accel_max=8.0)
    as_np = lambda t: t._replace(**{k: v.numpy() for k, v in t._asdict().items()  # noqa: E731
                                    if isinstance(v, torch.Tensor)})
    for _ in range(60):
        ct = lt.velocity_command(out.meas)
        cn = ln.velocity_command(as_np(out.meas))
        assert isinstance(cn, np.ndarray)
        np.testing.assert_allclose(cn, ct.numpy(), atol=1e-4)
        act = torch.zeros(2, scen.n_followers, 4)
        act[..., :3] = (ct / 3.0).clamp(-1, 1)
        out = sim.step(out.state, act)
    with pytest.raises(ValueError, match="relay-sensed: ahead_steps must be 0"):
        MemoryLaw("relay-sensed", 0.1, 0.02, ahead_steps=2)
    with pytest.raises(ValueError, match="relay-ahead: ahead_steps must be 0 or more"):
        MemoryLaw("relay-ahead", 0.1, 0.02, ahead_steps=-1)
    with pytest.raises(RuntimeError, match="call velocity_command"):
        lt.acceleration(out.meas)


def test_relay_ahead_acceleration_is_what_its_command_asks():
    """``acceleration`` is the velocity loop's acceleration its command asks from the
    measured velocity: through the base class's ``v_i + tau a`` it gives the same action."""
    scen = _with_delays("circle", 3, 1)
    a, b = CLASSICAL["relay-ahead"](scen), CLASSICAL["relay-ahead"](scen)
    sim = Simulator(scen, seed=0)
    out = sim.reset(2)
    for _ in range(20):
        act = a(out.meas)
        acc = b.acceleration(out.meas)
        want = ((out.meas.ego_vel + b.tau * acc) / b.v_max).clamp(-1, 1)
        torch.testing.assert_close(act[..., :3], want, atol=1e-6, rtol=0)
        out = sim.step(out.state, act)


def _keep_case(link_up: bool, gap: float, leader_seen: bool = False, known: bool = True):  # noqa: ANN202
    """One follower on its slot (-0.8, 0.8, 0) with one follower neighbour ``gap`` m
    straight along +x (and the leader in its buffer when ``leader_seen``)."""
    from resform.simulation.memory import LeaderMemory
    from resform.simulation.observation import Measurements

    z = torch.zeros(1, 1, 3)
    slot = torch.tensor([[-0.8, 0.8, 0.0]])
    nbr_rel = torch.tensor([[[[gap, 0.0, 0.0], [0.8, -0.8, 0.0]]]])
    meas = Measurements(ego_vel=z, link_up=torch.tensor([[link_up]]), leader_rel=z,
                        leader_vel=z, leader_acc=z, nbr_rel=nbr_rel,
                        nbr_vel=torch.zeros(1, 1, 2, 3), nbr_offset=torch.zeros(1, 1, 2, 3),
                        nbr_mask=torch.tensor([[[True, leader_seen]]]),
                        nbr_index=torch.tensor([[[2, 0]]]), offsets=slot)
    mem = LeaderMemory(rel=slot[None].clone(), vel=z, omega=z, ego_vel=z,
                       age=torch.zeros(1, 1), known=torch.tensor([[known]]), acc=z)
    return meas, mem, slot


def test_keep_neighbour_target_moves_the_slot_just_inside_the_range():
    """Known answers: a jammed follower whose only neighbour sits 0.8 m away, on its slot,
    flies 2 cm towards it (its target 0.78 m from the neighbour, on the same line); with
    the neighbour 0.5 m away, or linked, or seeing the leader, or with no estimate, or
    with no follower in range, its target is its slot."""
    from resform.control.laws import KEEP_MARGIN, keep_neighbour_target

    meas, mem, slot = _keep_case(link_up=False, gap=0.8)
    target = keep_neighbour_target(meas, mem, 0.8 - KEEP_MARGIN)
    torch.testing.assert_close(target, torch.tensor([[[-0.78, 0.8, 0.0]]]), atol=1e-6, rtol=0)
    for case in (dict(link_up=False, gap=0.5), dict(link_up=True, gap=0.8),
                 dict(link_up=False, gap=0.8, leader_seen=True),
                 dict(link_up=False, gap=0.8, known=False)):
        meas, mem, slot = _keep_case(**case)
        torch.testing.assert_close(keep_neighbour_target(meas, mem, 0.78),
                                   slot.expand(1, 1, 3), atol=0, rtol=0)
    meas, mem, slot = _keep_case(link_up=False, gap=0.8)
    meas = meas._replace(nbr_mask=torch.zeros(1, 1, 2, dtype=torch.bool))
    torch.testing.assert_close(keep_neighbour_target(meas, mem, 0.78), slot.expand(1, 1, 3))


def test_relay_keep_holds_a_follower_at_the_edge_and_is_relay_ahead_elsewhere():
    """On the ``neighbour-edge=0.8`` cell (F2's one neighbour exactly at d_c, the leader
    reversing on a line), ``relay-ahead`` loses F2 in some episodes (its memory carries a
    braking leader's velocity into the jammer's sphere, where no sample reaches it) and
    ``relay-keep`` holds it in all but one (measured, seed 0: ``relay-ahead`` loses it in 4
    of 10, ``relay-keep`` in the one where F3 is just out of range when the jammer starts,
    so there is no neighbour to keep). On the paper's Circle (F2's neighbour 0.5 m away)
    its commands are ``relay-ahead``'s, step for step."""
    from resform.evaluation.robustness import build_cells
    from resform.simulation.scenario import validate_scenario_dict

    edge = next(c for c in build_cells(["neighbour-edge"]) if c.value == 0.8)
    scen = validate_scenario_dict(edge.scenario, name="edge")
    keep = run_episodes(scen, CLASSICAL["relay-keep"](scen), "k", 10, seed=0)
    ahead = run_episodes(scen, CLASSICAL["relay-ahead"](scen), "a", 10, seed=0)
    f2_keep = keep.formation_error[:, :, 0].mean(axis=0)  # per episode
    f2_ahead = ahead.formation_error[:, :, 0].mean(axis=0)
    assert (f2_ahead > 1.0).sum() >= 3 and (f2_keep > 0.05).sum() <= 1, (f2_ahead, f2_keep)
    assert f2_keep.mean() < f2_ahead.mean() / 3
    assert keep.summary()["collision_rate"] == 0.0
    _same_commands("relay-keep", "relay-ahead", load_scenario("circle"))


def test_relay_keep_runs_on_numpy_and_needs_the_sensing_range():
    """The flight runtime's NumPy law gives the torch law's commands on the edge cell; a
    keeping law without a finite ``comm_range`` is refused, naming it."""
    import numpy as np

    from resform.control.laws import MemoryLaw
    from resform.evaluation.robustness import build_cells
    from resform.simulation.scenario import validate_scenario_dict

    edge = next(c for c in build_cells(["neighbour-edge"]) if c.value == 0.8)
    scen = validate_scenario_dict(edge.scenario, name="edge")
    sim = Simulator(scen, seed=0)
    out = sim.reset(3)
    lt = MemoryLaw("relay-keep", 0.1, scen.dt, comm_range=0.8)
    ln = MemoryLaw("relay-keep", 0.1, scen.dt, comm_range=0.8)
    as_np = lambda t: t._replace(**{k: v.numpy() for k, v in t._asdict().items()  # noqa: E731
                                    if isinstance(v, torch.Tensor)})
    moved = 0.0
    plain = MemoryLaw("relay-sensed", 0.1, scen.dt)
    for _ in range(400):
        ct = lt.velocity_command(out.meas)
        cn = ln.velocity_command(as_np(out.meas))
        np.testing.assert_allclose(cn, ct.numpy(), atol=1e-4)
        moved = max(moved, float((ct - plain.velocity_command(out.meas)).abs().max()))
        act = torch.zeros(3, scen.n_followers, 4)
        act[..., :3] = (ct / 3.0).clamp(-1, 1)
        out = sim.step(out.state, act)
    assert moved > 1e-3  # the keeping acted in these steps
    for bad in (None, float("inf"), 0.01):
        with pytest.raises(ValueError, match="relay-keep: comm_range"):
            MemoryLaw("relay-keep", 0.1, 0.02, comm_range=bad)


def test_reach_slot_target_moves_an_isolated_slot_within_reach_of_the_nearest():
    """Known answers on the paper's grid with its columns 0.9 m apart (d_c 0.8): jammed F2
    flies to 0.78 m from F3's slot, along the row; linked followers, a jammed follower with
    no estimate or one seeing the leader, and every follower of the paper's 0.5 m grid keep
    their slots."""
    from resform.control.laws import KEEP_MARGIN, reach_slot_target
    from resform.simulation.memory import LeaderMemory
    from resform.simulation.observation import Measurements

    def case(spacing: float, link_f2: bool = False, known: bool = True,
             leader_seen: bool = False):  # noqa: ANN202
        offs = torch.tensor([[-spacing, 1.0, 0.0], [0.0, 1.0, 0.0], [spacing, 1.0, 0.0],
                             [-spacing, 2.0, 0.0], [0.0, 2.0, 0.0], [spacing, 2.0, 0.0]])
        z = torch.zeros(1, 6, 3)
        mask = torch.zeros(1, 6, 1, dtype=torch.bool)
        mask[0, 0, 0] = leader_seen
        meas = Measurements(ego_vel=z, link_up=torch.tensor([[link_f2] + [True] * 5]),
                            leader_rel=z, leader_vel=z, leader_acc=z,
                            nbr_rel=torch.zeros(1, 6, 1, 3), nbr_vel=torch.zeros(1, 6, 1, 3),
                            nbr_offset=torch.zeros(1, 6, 1, 3), nbr_mask=mask,
                            nbr_index=torch.zeros(1, 6, 1, dtype=torch.long), offsets=offs)
        mem = LeaderMemory(rel=offs[None].clone(), vel=z, omega=z, ego_vel=z,
                           age=torch.zeros(1, 6), known=torch.full((1, 6), known), acc=z)
        return reach_slot_target(meas, mem, 0.8 - KEEP_MARGIN), offs.expand(1, 6, 3)

    got, slots = case(0.9)
    want = slots.clone()
    want[0, 0, 0] = -0.78
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    for kw in ({"spacing": 0.5}, {"spacing": 0.9, "link_f2": True},
               {"spacing": 0.9, "known": False}, {"spacing": 0.9, "leader_seen": True}):
        got, slots = case(**kw)
        torch.testing.assert_close(got, slots, atol=0, rtol=0)


def test_relay_reach_holds_the_edge_and_the_blind_follower_and_is_relay_ahead_elsewhere():
    """On ``neighbour-edge`` 0.8 and 0.9 (seed 0) ``relay-reach`` holds F2 in every episode,
    where ``relay-ahead`` loses it (above 1 m in some). Measured per episode: 0.009-0.064 m
    at 0.8 (``gat-dr`` 0.007-0.069), 0.11-0.27 m at 0.9, where F2 flies 12 cm off its slot
    while jammed (``relay-ahead`` 1.4-2.3 m). On the paper's Circle, whose slots are all
    within reach of another, its commands are ``relay-ahead``'s, step for step."""
    from resform.evaluation.robustness import build_cells
    from resform.simulation.scenario import validate_scenario_dict

    for value in (0.8, 0.9):
        cell = next(c for c in build_cells(["neighbour-edge"]) if c.value == value)
        scen = validate_scenario_dict(cell.scenario, name=f"edge-{value}")
        reach = run_episodes(scen, CLASSICAL["relay-reach"](scen), "r", 10, seed=0)
        ahead = run_episodes(scen, CLASSICAL["relay-ahead"](scen), "a", 10, seed=0)
        f2_reach = reach.formation_error[:, :, 0].mean(axis=0)  # per episode
        f2_ahead = ahead.formation_error[:, :, 0].mean(axis=0)
        bound = 0.1 if value == 0.8 else 0.3  # at 0.9 F2 flies 12 cm off its slot, jammed
        assert f2_ahead.max() > 1.0 and f2_reach.max() < bound, (value, f2_ahead, f2_reach)
        assert reach.summary()["collision_rate"] == 0.0
    _same_commands("relay-reach", "relay-ahead", load_scenario("circle"))


def test_ahead_backbone_is_the_identity_without_delay_and_relay_ahead_with_one():
    """Known answers for ``ahead-<name>``: on ``relay-sensed`` with a 3 + 1 step delay it
    is ``relay-ahead`` step for step (the swap subtracts ``relay-sensed``'s law and adds
    ``relay-ahead``'s, and remembers the command flown); with no delay the swap returns any
    action unchanged (a random one here), on torch and on NumPy."""
    import numpy as np

    from resform.control.classical import AheadController
    from resform.control.laws import AheadBackbone

    scen = _with_delays("circle", 3, 1)
    ahead, ref = AheadController(CLASSICAL["relay-sensed"](scen), scen), \
        CLASSICAL["relay-ahead"](scen)
    assert ahead.name == "ahead-relay-sensed"
    sim = Simulator(scen, seed=2)
    out = sim.reset(2)
    for _ in range(120):
        act = ahead(out.meas)
        torch.testing.assert_close(act, ref(out.meas), atol=1e-6, rtol=0)
        torch.testing.assert_close(ahead.suspected, ref.suspected)
        out = sim.step(out.state, act)

    plain = load_scenario("circle")
    swap_t = AheadBackbone(0.1, plain.dt, 0, plain.dynamics.v_max)
    swap_n = AheadBackbone(0.1, plain.dt, 0, plain.dynamics.v_max)
    sim = Simulator(plain, seed=0)
    out = sim.reset(2)
    gen = torch.Generator().manual_seed(0)
    as_np = lambda t: t._replace(**{k: v.numpy() for k, v in t._asdict().items()  # noqa: E731
                                    if isinstance(v, torch.Tensor)})
    for _ in range(60):
        act = torch.rand(2, plain.n_followers, 4, generator=gen) * 2 - 1
        torch.testing.assert_close(swap_t(act, out.meas), act, atol=1e-6, rtol=0)
        got = swap_n(act.numpy(), as_np(out.meas))
        assert isinstance(got, np.ndarray)
        np.testing.assert_allclose(got, act.numpy(), atol=1e-6)
        out = sim.step(out.state, act)
    with pytest.raises(ValueError, match="v_max must be positive"):
        AheadBackbone(0.1, 0.02, 2, float("inf"))


def _line_meas(t: float, link: bool, reverse_at: float | None = None):  # noqa: ANN202
    """One follower 1 m behind a leader flying +x at 1 m/s (from x = 0 at t = 0), which
    turns back at ``reverse_at`` (s) and flies -x; the follower stands still at x = -1."""
    from resform.simulation.observation import Measurements

    if reverse_at is None or t <= reverse_at:
        x, v = t, 1.0
    else:
        x, v = reverse_at - (t - reverse_at), -1.0
    z = torch.zeros(1, 1, 3)
    rel = torch.tensor([[[-1.0 - x, 0.0, 0.0]]])
    return Measurements(ego_vel=z, link_up=torch.tensor([[link]]), leader_rel=rel,
                        leader_vel=torch.tensor([[[v, 0.0, 0.0]]]), leader_acc=z,
                        nbr_rel=torch.zeros(1, 1, 1, 3), nbr_vel=torch.zeros(1, 1, 1, 3),
                        nbr_offset=torch.zeros(1, 1, 1, 3),
                        nbr_mask=torch.zeros(1, 1, 1, dtype=torch.bool),
                        nbr_index=torch.zeros(1, 1, 1, dtype=torch.long),
                        offsets=torch.zeros(1, 3))


def test_probe_drift_is_zero_for_a_leader_the_model_predicts_and_measures_a_reversal():
    """Known answers: a leader on a straight line at constant speed is exactly what the
    constant-turn-rate model predicts, so the drift measured is 0 after the first 1 s
    check; unknown (-1) before it. A leader that turns back at 1.5 s, checked at 2 s, is
    1 m from where the probe put it: 1 m over its 1 s age, a drift of 1 m/s (to a step)."""
    from resform.control.laws import JUDGE_HORIZON, probe_drift

    dt = 0.05
    n = round(JUDGE_HORIZON / dt)
    for reverse_at, want in ((None, 0.0), (1.5, 1.0)):
        probe = rho = None
        for k in range(2 * n + 1):
            probe, rho = probe_drift(probe, rho, _line_meas(k * dt, True, reverse_at), dt)
            if k < n:
                assert float(rho) == -1.0  # no check yet
        assert float(rho) == pytest.approx(want, abs=1e-4), (reverse_at, float(rho))
    # a jammed stretch from 0 to 2 s: the probe carries its sample (the leader at x = 0,
    # +1 m/s) and checks it when the link returns at 2 s, the leader turned back at 0.5 s
    # (x = -1 where the model put it at x = 2): 3 m over 2 s
    probe = rho = None
    for k in range(2 * n + 1):
        probe, rho = probe_drift(probe, rho, _line_meas(k * dt, k == 0 or k >= 2 * n, 0.5), dt)
    assert float(rho) == pytest.approx(1.5, abs=1e-4) and float(probe.age) == 0.0
    # a batch of another size starts afresh: nothing measured
    two = _line_meas(0.0, True)._replace(**{
        f: torch.cat([getattr(_line_meas(0.0, True), f)] * 2) for f in
        ("ego_vel", "link_up", "leader_rel", "leader_vel", "leader_acc", "nbr_rel", "nbr_vel",
         "nbr_offset", "nbr_mask", "nbr_index")})
    probe, rho = probe_drift(probe, rho, two, dt)
    assert rho.shape == (2, 1) and (rho == -1.0).all()


def test_judged_target_reaches_only_where_the_move_costs_less_than_the_drift():
    """``relay-judge``'s rule on the 0.9 m grid of the ``reach_slot_target`` test (F2 jammed,
    its move 0.12 m): with no drift measured it moves as ``relay-reach``; with a model that
    held (rho 0) it keeps its slot at any age; with rho 0.1 m/s it moves once its memory is
    older than 1.2 s (0.12 m / 0.1 m/s), not before. Linked followers never move."""
    from resform.control.laws import KEEP_MARGIN, judged_target, reach_slot_target
    from resform.simulation.memory import LeaderMemory
    from resform.simulation.observation import Measurements

    offs = torch.tensor([[-0.9, 1.0, 0.0], [0.0, 1.0, 0.0], [0.9, 1.0, 0.0],
                         [-0.9, 2.0, 0.0], [0.0, 2.0, 0.0], [0.9, 2.0, 0.0]])
    z = torch.zeros(1, 6, 3)
    meas = Measurements(ego_vel=z, link_up=torch.tensor([[False] + [True] * 5]),
                        leader_rel=z, leader_vel=z, leader_acc=z,
                        nbr_rel=torch.zeros(1, 6, 1, 3), nbr_vel=torch.zeros(1, 6, 1, 3),
                        nbr_offset=torch.zeros(1, 6, 1, 3),
                        nbr_mask=torch.zeros(1, 6, 1, dtype=torch.bool),
                        nbr_index=torch.zeros(1, 6, 1, dtype=torch.long), offsets=offs)
    keep = 0.8 - KEEP_MARGIN

    def target(rho: float, age: float) -> torch.Tensor:
        mem = LeaderMemory(rel=offs[None].clone(), vel=z, omega=z, ego_vel=z,
                           age=torch.full((1, 6), age), known=torch.ones(1, 6, dtype=torch.bool),
                           acc=z)
        return judged_target(meas, mem, torch.full((1, 6), rho), keep), mem

    got, mem = target(-1.0, 0.5)
    torch.testing.assert_close(got, reach_slot_target(meas, mem, keep), atol=0, rtol=0)
    assert float(got[0, 0, 0]) == pytest.approx(-0.78)
    slots = offs.expand(1, 6, 3)
    for rho, age in ((0.0, 100.0), (0.1, 1.1)):
        torch.testing.assert_close(target(rho, age)[0], slots, atol=0, rtol=0)
    assert float(target(0.1, 1.3)[0][0, 0, 0]) == pytest.approx(-0.78)


def test_relay_judge_is_relay_ahead_where_no_slot_is_isolated_and_runs_on_numpy(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """On the paper's Circle (every slot within reach of another) ``relay-judge``'s commands
    are ``relay-ahead``'s, step for step. On the edge cell (F2 blind on the reversing Z
    line) it is ``relay-reach`` command for command while F2 has measured no drift, and
    differs from it once F2 has (it then waits until the drift pays for the move); the
    flight runtime's NumPy law gives the torch law's commands throughout, the judged
    steps included."""
    import numpy as np

    from resform.control.laws import LAWS, MemoryLaw
    from resform.evaluation.robustness import build_cells
    from resform.simulation.scenario import validate_scenario_dict

    _same_commands("relay-judge", "relay-ahead", load_scenario("circle"))
    edge = next(c for c in build_cells(["neighbour-edge"]) if c.value == 0.9)
    scen = validate_scenario_dict(edge.scenario, name="edge")
    sim = Simulator(scen, seed=0)
    out = sim.reset(2)
    lt, ln, reach = (MemoryLaw(n, 0.1, scen.dt, comm_range=0.8)
                     for n in ("relay-judge", "relay-judge", "relay-reach"))
    as_np = lambda t: t._replace(**{k: v.numpy() for k, v in t._asdict().items()  # noqa: E731
                                    if isinstance(v, torch.Tensor)})
    differed = 0
    for _ in range(500):
        ct = lt.velocity_command(out.meas)
        np.testing.assert_allclose(ln.velocity_command(as_np(out.meas)), ct.numpy(), atol=1e-4)
        np.testing.assert_allclose(ln.drift, lt.drift.numpy(), atol=1e-5)
        gap = (ct - reach.velocity_command(out.meas)).abs().amax(dim=-1)  # [B, F]
        unmeasured = lt.drift < 0
        assert (gap[unmeasured] < 1e-6).all()
        differed += int((gap[~unmeasured] > 1e-3).sum())
        act = torch.zeros(2, scen.n_followers, 4)  # no delay here: neither law's memory
        act[..., :3] = (ct / 3.0).clamp(-1, 1)  # depends on the commands flown
        out = sim.step(out.state, act)
    assert differed > 0 and (lt.drift[:, 0] > 0).all()
    monkeypatch.setitem(LAWS, "judge-neighbour",
                        replace(LAWS["relay-judge"], keep="neighbour"))
    with pytest.raises(ValueError, match="a judged move is a slot move"):
        MemoryLaw("judge-neighbour", 0.1, 0.02, comm_range=0.8)


def test_relay_laws_slow_their_gains_to_a_declared_rate_limit():
    """``law_time_constant``: the velocity loop's tau, or ``RATE_LIMIT_SLEW / R`` (0.5 / R
    s) behind a command rate limit R when that is slower; the relay family's gains follow
    it (at R = 2 m/s^2, tau_law 0.25 s: k_p = 4, k_v = 4), every other scenario keeps the
    loop's own. On ``valr-00`` (R 1.48 m/s^2) the law at the loop's gains oscillates (0.33
    m over 10 episodes, seed 500, ``docs/rate_limit_validation.txt``) and the slowed one
    holds (0.048): bounds on 2 episodes, 0.15 m and 0.2 m."""
    import dataclasses

    from resform.control.classical import RATE_LIMIT_SLEW, law_time_constant
    from resform.control.laws import critical_gains

    circle = load_scenario("circle")
    assert law_time_constant(circle) == pytest.approx(0.1)
    limited = dataclasses.replace(circle, actuation=dataclasses.replace(circle.actuation,
                                                                        rate_limit=2.0))
    assert law_time_constant(limited) == pytest.approx(RATE_LIMIT_SLEW / 2.0) == 0.25
    fast = dataclasses.replace(circle, actuation=dataclasses.replace(circle.actuation,
                                                                     rate_limit=20.0))
    assert law_time_constant(fast) == pytest.approx(0.1)  # 0.025 s: the loop is slower
    from resform.evaluation.controllers import make_controller

    assert (make_controller("sep-relay-reach", limited).inner.kp,
            make_controller("sep-relay-reach", limited).inner.kv) == pytest.approx((4.0, 4.0))
    for name in ("relay-reference", "relay-sensed", "relay-ahead", "relay-keep", "relay-reach",
                 "relay-judge"):
        ctrl = CLASSICAL[name](limited)
        assert (ctrl.kp, ctrl.kv) == pytest.approx((4.0, 4.0))
        assert (CLASSICAL[name](circle).kp, CLASSICAL[name](circle).kv) == pytest.approx(
            (25.0, 10.0))
    scen = load_scenario("valr-00")
    slowed = run_episodes(scen, CLASSICAL["relay-reach"](scen), "r", episodes=2, seed=500)
    loop = run_episodes(scen, CLASSICAL["relay-reach"](scen, *critical_gains(0.1)), "r",
                        episodes=2, seed=500)
    assert slowed.summary()["formation_error"] < 0.15 < 0.2 < loop.summary()["formation_error"]


def test_relay_laws_are_stiffer_on_the_quadrotor():
    """On the rigid body the relay laws' gains are made for ``QUADROTOR_GAIN_FACTOR / k_vel``
    (0.35 x 0.5 s on the Crazyflie: k_p 8.16, k_v 5.71), the command keeping the loop's own
    0.5 s; the point mass keeps its own. On ``valx-11`` (Crazyflie, one follower jammed) the
    loop's own gains left 0.136 m over 10 episodes (seed 500,
    ``docs/quadrotor_gains_validation.txt``) and the stiffer ones 0.026: bounds on 2
    episodes, 0.06 m and 0.09 m."""
    from resform.control.classical import QUADROTOR_GAIN_FACTOR, law_time_constant
    from resform.control.laws import critical_gains
    from resform.simulation.core import velocity_time_constant

    scen = load_scenario("valx-11")
    assert scen.dynamics.model == "quadrotor" and scen.dynamics.preset == "crazyflie"
    tau = velocity_time_constant(scen)
    assert tau == pytest.approx(0.5) and QUADROTOR_GAIN_FACTOR == 0.35
    assert law_time_constant(scen) == pytest.approx(0.175)
    ctrl = CLASSICAL["relay-reach"](scen)
    assert (ctrl.kp, ctrl.kv, ctrl.tau) == pytest.approx((*critical_gains(0.175), 0.5))
    assert law_time_constant(load_scenario("valx-00")) == pytest.approx(0.1)  # point mass
    stiff = run_episodes(scen, ctrl, "r", episodes=2, seed=500).summary()["formation_error"]
    soft = run_episodes(scen, CLASSICAL["relay-reach"](scen, *critical_gains(tau)), "r",
                        episodes=2, seed=500).summary()["formation_error"]
    assert stiff < 0.06 < 0.09 < soft, (stiff, soft)
