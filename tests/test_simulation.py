"""Batched simulator: DoS rule, neighbour mask, collisions, metrics, determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from conftest import make_scenario

from resform.control.classical import DisplacementController
from resform.evaluation.rollout import run_episodes
from resform.simulation.core import Simulator
from resform.simulation.observation import measure, policy_observation, under_attack
from resform.simulation.scenario import load_scenario


def test_dos_rule_boundary_inclusive():
    att = torch.tensor([[[0.0, 0.0, 0.0]]])
    rng = torch.tensor([3.0])
    targets = torch.tensor([[True, True, False]])
    foll = torch.tensor([[[3.0, 0.0, 0.0], [3.0 + 1e-4, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    hit = under_attack(foll, att, rng, targets)
    # on the boundary: attacked; just outside: not; untargeted inside: not.
    assert hit.tolist() == [[True, False, False]]


def test_no_attackers_means_no_attack():
    foll = torch.zeros(2, 3, 3)
    hit = under_attack(foll, torch.zeros(2, 0, 3), torch.zeros(0), torch.zeros(0, 3, dtype=bool))
    assert not hit.any()


def test_jammed_follower_link_blanked_and_neighbours_exposed():
    scen = make_scenario(attackers=[{"position": [-0.5, 1.0, 1.0], "range": 0.1, "targets": [0]}])
    out = Simulator(scen).reset(1)
    m, o = out.meas, out.obs
    assert m.link_up.tolist() == [[False, True, True]]
    assert torch.all(m.leader_rel[0, 0] == 0) and torch.all(m.leader_vel[0, 0] == 0)
    assert torch.all(o.self_obs[0, 0, 3:] == 0)  # slot error, leader vel, link flag
    assert o.self_obs[0, 1, 9] == 1.0
    # F2 (index 0) at (-0.5, 1): only F3 at 0.5 m is within 0.8 m.
    assert o.nbr_mask[0, 0].tolist() == [True, False, False]
    assert m.nbr_index[0, 0].tolist() == [2, -1, -1]
    assert torch.allclose(o.nbr_obs[0, 0, 0], torch.zeros(6), atol=1e-6)  # both in slots
    # dual mode: followers with the link up see an all-masked, zero buffer
    assert not o.nbr_mask[0, 1:].any() and torch.all(o.nbr_obs[0, 1:] == 0)


def test_neighbour_mask_by_range_no_self_nearest_first():
    pos = torch.tensor([[[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.5, 0.8, 0.0], [0.5, 0.3, 0.0],
                         [5.0, 0.0, 0.0]]])
    vel = torch.arange(15, dtype=torch.float32).reshape(1, 5, 3)
    offsets = torch.zeros(5, 3)
    link = torch.zeros(1, 4, dtype=torch.bool)
    m = measure(pos, vel, torch.zeros(1, 3), link, offsets, comm_range=0.8, n_max=3)
    # follower at (0.5, 0, 0): agent 3 at 0.3, leader at 0.5, agent 2 at exactly 0.8 (inclusive)
    assert m.nbr_index[0, 0].tolist() == [3, 0, 2]
    assert torch.allclose(m.nbr_rel[0, 0, 0], torch.tensor([0.0, 0.3, 0.0]))
    assert torch.equal(m.nbr_vel[0, 0, 1], vel[0, 0])
    # the far drone has no neighbours at all
    assert not m.nbr_mask[0, 3].any() and m.nbr_index[0, 3].tolist() == [-1, -1, -1]
    o = policy_observation(m, dual_mode=True)
    assert torch.equal(o.nbr_mask, m.nbr_mask)  # every link down: buffer is live
    o_up = policy_observation(m._replace(link_up=~link), dual_mode=True)
    assert not o_up.nbr_mask.any()


def test_collision_counting_and_metrics_on_known_trajectory():
    # Hovering leader; followers spawn exactly 0.3 m off their slots (ball of radius 0)
    # and hold still (zero velocity command): e_f = 0.3 m exactly. Two followers whose
    # slots are 0.1 m apart collide at every step: one collision (one pair) per step.
    # (A scenario file may not hold such slots, so the offsets are set past validation.)
    scen = dataclasses.replace(make_scenario(
        followers={"spawn": {"kind": "ball", "center": [0.0, 0.0, 0.3], "radius": 0.0}},
    ), offsets=((-0.05, 1.0, 0.0), (0.05, 1.0, 0.0), (2.0, 0.0, 0.0)))

    def hold(meas, obs):
        return torch.zeros(*meas.ego_vel.shape[:-1], 4)

    roll = run_episodes(scen, hold, "hold", episodes=2, seed=0)
    s = roll.summary()
    assert s["formation_error"] == pytest.approx(0.3, abs=1e-5)
    assert s["collision_rate"] == pytest.approx(1.0)  # 50 collisions / 50 steps
    assert s["per_episode"][0]["collisions"] == 50
    assert s["attacked_fraction"] == 0.0
    assert s["per_follower"]["formation_error"] == pytest.approx([0.3] * 3, abs=1e-5)


def test_reward_is_paper_equation():
    scen = make_scenario(followers={"spawn": {"kind": "ball", "center": [0.0, 0.0, 0.2],
                                              "radius": 0.0}})
    sim = Simulator(scen)
    out = sim.reset(1)
    out = sim.step(out.state, torch.zeros(1, 3, 4))
    # zero command at rest: zero thrust beyond hover, no collision -> r = -|e|^2 / T_max
    assert torch.allclose(out.reward, torch.full((1, 3), -(0.2**2) / 50), atol=1e-7)


def test_identical_seeds_identical_results():
    scen = load_scenario("circle").with_(episode_steps=200)
    a = run_episodes(scen, DisplacementController(scen), "d", episodes=3, seed=7)
    b = run_episodes(scen, DisplacementController(scen), "d", episodes=3, seed=7)
    c = run_episodes(scen, DisplacementController(scen), "d", episodes=3, seed=8)
    assert np.array_equal(a.positions, b.positions)
    assert a.summary() == b.summary()
    assert not np.array_equal(a.positions, c.positions)


def test_leader_tracks_its_reference():
    sim = Simulator(load_scenario("circle-no-attack"))
    out = sim.reset(4)
    errs = []
    for _ in range(1000):
        out = sim.step(out.state, torch.zeros(4, 6, 4))
        errs.append(out.metrics["leader_error"])
    assert out.done.all()
    assert torch.stack(errs[200:]).max() < 0.05


def test_velocity_command_limits_and_first_order_response():
    scen = make_scenario()
    sim = Simulator(scen)
    out = sim.reset(1)
    act = torch.zeros(1, 3, 4)
    act[..., 0] = 5.0  # clipped to 1 -> v_max
    for _ in range(50):  # 1 s = 10 time constants
        out = sim.step(out.state, act)
    vx = out.state.vel[0, 1:, 0]
    assert torch.allclose(vx, torch.full((3,), scen.dynamics.v_max), atol=1e-3)


def test_target_probability_draws_per_episode():
    att = [{"position": [0.0, 0.5, 1.0], "range": 10.0, "targets": "all",
            "target_probability": 0.5}]
    scen = make_scenario(attackers=att)
    out = Simulator(scen, seed=3).reset(400)
    frac = out.metrics["attacked"].float().mean().item()
    assert 0.4 < frac < 0.6  # everyone is in range; half are jammable
    assert torch.equal(out.state.attacker_targets[:, 0], out.metrics["attacked"])
    always = Simulator(make_scenario(attackers=[{**att[0], "target_probability": 1.0}])).reset(5)
    assert out.metrics["attacked"].any() and always.metrics["attacked"].all()


@pytest.mark.parametrize("select", ["sort", "network"])
def test_observation_code_gives_the_same_values_on_numpy(select):
    """The flight runtime feeds NumPy arrays to the very functions the simulator feeds torch
    tensors: same neighbours, same observation, same jamming, on random swarms with ties
    and drones out of range."""
    from resform.simulation.observation import follower_self_mask

    gen = torch.Generator().manual_seed(3)
    B, N, M = 5, 7, 4
    pos = torch.rand(B, N, 3, generator=gen) * 1.5
    pos[0, 3] = pos[0, 2] + torch.tensor([0.3, 0.0, 0.0])  # equal distances from drone 2's
    pos[0, 4] = pos[0, 2] - torch.tensor([0.3, 0.0, 0.0])  # neighbours: a tie
    vel = torch.randn(B, N, 3, generator=gen)
    acc = torch.randn(B, 3, generator=gen)
    offsets = torch.randn(N, 3, generator=gen)
    offsets[0] = 0.0
    att_pos = torch.rand(B, 2, 3, generator=gen)
    att_range = torch.tensor([0.6, 0.9])
    targets = torch.rand(2, N - 1, generator=gen) < 0.7
    link_t = ~under_attack(pos[:, 1:], att_pos, att_range, targets)
    link_n = ~under_attack(pos[:, 1:].numpy(), att_pos.numpy(), att_range.numpy(),
                           targets.numpy())
    assert isinstance(link_n, np.ndarray)
    np.testing.assert_array_equal(link_n, link_t.numpy())
    assert (~link_t).any() and link_t.any()
    import array_api_compat.numpy as xnp

    mt = measure(pos, vel, acc, link_t, offsets, 0.8, M, select=select)
    mn = measure(pos.numpy(), vel.numpy(), acc.numpy(), link_n, offsets.numpy(), 0.8, M,
                 self_mask=follower_self_mask(N - 1, xp=xnp), select=select)
    assert mt.messages_ok is None and mn.messages_ok is None  # the simulator's core sets it
    for name, a, b in zip(mt._fields[:-1], mt[:-1], mn[:-1], strict=True):
        assert isinstance(b, np.ndarray), name
        np.testing.assert_allclose(b, a.numpy(), atol=1e-6, err_msg=name)
    assert mt.nbr_mask.any() and (~mt.nbr_mask).any()
    for dual in (True, False):
        ot, on = policy_observation(mt, dual), policy_observation(mn, dual)
        for a, b in zip(ot, on, strict=True):
            np.testing.assert_allclose(b, a.numpy(), atol=1e-6)


def test_link_truth_is_the_unjammed_unmasked_observation():
    """``link_truth`` (the auxiliary loss's targets): the true slot error and leader
    velocity for jammed followers too, and every sensed neighbour whatever the dual mode."""
    from resform.simulation.core import SimParams, link_truth, reset
    from resform.simulation.scenario import load_scenario

    params = SimParams.from_scenario(load_scenario("circle"))
    out = reset(params, 64, torch.Generator().manual_seed(3))
    jammed = ~out.meas.link_up
    assert jammed.any() and (~jammed).any()
    truth = link_truth(params, out.state)
    st = out.state
    slot_err = st.pos[:, 1:] - st.pos[:, :1] - params.offsets_all[1:]
    torch.testing.assert_close(truth.self_obs[..., 3:6], slot_err)
    torch.testing.assert_close(truth.self_obs[..., 6:9], st.vel[:, :1].expand_as(slot_err))
    assert bool((truth.self_obs[..., 9] == 1).all())
    # linked followers: exactly their own observation's o1
    torch.testing.assert_close(truth.self_obs[~jammed], out.obs.self_obs[~jammed])
    # the buffer is the sensed one: equal to the observation's where the follower is jammed
    assert torch.equal(truth.nbr_mask, out.meas.nbr_mask)
    torch.testing.assert_close(truth.nbr_obs[jammed], out.obs.nbr_obs[jammed])
    # from the step's measurements: the same values without measuring again
    again = link_truth(params, out.state, out.meas)
    for a, b in zip(truth, again, strict=True):
        torch.testing.assert_close(a, b)
