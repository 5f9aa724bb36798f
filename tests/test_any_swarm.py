"""Any-swarm policies: a policy trained with one neighbour-buffer size flies any formation
(``resform.learning.policies.fit_neighbour_buffer``; the flight runtime's equivalent in
``resform.deployment.formation``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from resform.learning.policies import (
    PolicyController,
    actor_n_max,
    fit_neighbour_buffer,
    load_actor,
    load_policy_controller,
    shipped_policy_names,
)
from resform.simulation.formations import shape_offsets
from resform.simulation.observation import PolicyObservation, measure, policy_observation
from resform.simulation.scenario import load_scenario, scenario_to_dict, validate_scenario_dict

needs_ppo = pytest.mark.skipif("ppo" not in shipped_policy_names(),
                               reason="the shipped ppo policy is not installed")


def _scenario(n: int, n_max: int, steps: int = 12):
    """``circle`` with an n-follower grid (explicit offsets), the jammer on every follower."""
    raw = scenario_to_dict(load_scenario("circle"))
    raw["formation"] = {"offsets": [list(o) for o in shape_offsets("grid", n, 0.5)]}
    raw["n_max"] = n_max
    raw["episode_steps"] = steps
    for a in raw["attackers"]:
        a["targets"] = "all"
    return validate_scenario_dict(raw, name=f"grid-{n}")


# ----------------------------------------------------------------------------- the buffer


def test_truncation_keeps_exactly_the_nearest_rows() -> None:
    # follower 1 at the origin, 9 others at known, distinct distances, ids shuffled
    dists = [0.55, 0.1, 0.7, 0.3, 0.2, 0.65, 0.45, 0.25, 0.6]
    pos = torch.zeros(1, 11, 3)
    pos[0, 0] = torch.tensor([5.0, 5.0, 0.0])  # the leader, out of range
    for j, d in enumerate(dists):
        pos[0, 2 + j] = torch.tensor([0.0, d, 0.0])
    vel = torch.randn(1, 11, 3, generator=torch.Generator().manual_seed(0))
    offsets = torch.zeros(11, 3)
    offsets[1:, 0] = torch.arange(10, dtype=torch.float32)
    jammed = torch.zeros(1, 10, dtype=torch.bool)  # link down: the buffer is filled

    def obs(n_max: int) -> PolicyObservation:
        return policy_observation(measure(pos, vel, torch.zeros(1, 3), jammed, offsets, 0.8,
                                          n_max))

    big, small = obs(10), obs(6)
    nbr, mask = fit_neighbour_buffer(big.nbr_obs, big.nbr_mask, 6)
    assert nbr.shape == (1, 10, 6, 6) and mask.shape == (1, 10, 6)
    assert torch.equal(nbr, small.nbr_obs) and torch.equal(mask, small.nbr_mask)
    # follower 0's kept rows are its six nearest, nearest first (velocities identify them)
    nearest = sorted(range(9), key=dists.__getitem__)[:6]
    assert torch.equal(nbr[0, 0, :, 3:], vel[0, [2 + j for j in nearest]])
    assert mask[0, 0].all()


def test_padding_adds_masked_zero_rows() -> None:
    nbr = torch.randn(2, 3, 4, 6)
    mask = torch.tensor([True, True, False, False]).expand(2, 3, 4)
    nbr = nbr * mask[..., None]  # padding rows are zero in an observation
    out, m = fit_neighbour_buffer(nbr, mask, 6)
    assert out.shape == (2, 3, 6, 6) and m.shape == (2, 3, 6) and m.dtype == torch.bool
    assert torch.equal(out[..., :4, :], nbr) and not out[..., 4:, :].any()
    assert torch.equal(m[..., :4], mask) and not m[..., 4:].any()
    same, same_m = fit_neighbour_buffer(nbr, mask, 4)
    assert same is nbr and same_m is mask


@needs_ppo
@pytest.mark.parametrize("n_small", [0, 2, 4])
def test_padding_gives_the_action_of_a_natively_smaller_buffer(n_small: int) -> None:
    actor, meta = load_actor("ppo")
    assert meta["encoder"] in ("flatten", "mlp") and actor_n_max(actor) == int(meta["n_max"]) == 6
    g = torch.Generator().manual_seed(1)
    B, F = 3, 5
    self_obs = torch.randn(B, F, 10, generator=g)
    self_obs[..., 9] = 0.0  # jammed: the buffer carries the neighbours
    self_obs[..., 3:9] = 0.0
    rows = torch.randn(B, F, n_small, 6, generator=g)
    # natively: a 6-row buffer with n_small neighbours in range, the rest padding
    native = torch.zeros(B, F, 6, 6)
    native[..., :n_small, :] = rows
    native_mask = torch.zeros(B, F, 6, dtype=torch.bool)
    native_mask[..., :n_small] = True
    # a scenario whose buffer has only n_small + 1 rows (one of them padding)
    short = torch.cat([rows, torch.zeros(B, F, 1, 6)], dim=-2)
    short_mask = torch.zeros(B, F, n_small + 1, dtype=torch.bool)
    short_mask[..., :n_small] = True
    ctrl = PolicyController(actor, "ppo", n_max=6)
    want = actor(self_obs, native, native_mask)
    got = ctrl(None, PolicyObservation(self_obs, short, short_mask))
    assert got.shape == (B, F, 4)
    assert torch.equal(got, want)
    if n_small:  # the neighbours matter, so the comparison is not vacuous
        assert not torch.equal(want, actor(self_obs, torch.zeros_like(native),
                                           torch.zeros_like(native_mask)))


# ----------------------------------------------------------------------------- shipped ppo


@needs_ppo
@pytest.mark.parametrize(("n", "n_max"), [(4, 4), (16, 15), (16, 6)])
def test_shipped_ppo_flies_any_swarm(n: int, n_max: int) -> None:
    from resform.evaluation.controllers import make_controller
    from resform.evaluation.rollout import run_episodes
    from resform.simulation.core import Simulator

    scen = _scenario(n, n_max)
    ctrl = load_policy_controller("ppo", scen)
    assert ctrl.n_max == 6
    assert isinstance(make_controller("ppo", scen), PolicyController)
    sim = Simulator(scen, seed=0)
    out = sim.reset(2)
    ctrl.reset()
    rows_seen = 0
    for _ in range(8):
        assert out.obs.nbr_obs.shape == (2, n, n_max, 6)
        rows_seen = max(rows_seen, int(out.obs.nbr_mask.sum(-1).max()))
        action = ctrl(out.meas, out.obs)
        assert action.shape == (2, n, 4)
        assert torch.isfinite(action).all() and action.abs().max() <= 1.0
        out = sim.step(out.state, action)
    if n_max > 6:  # jammed followers of the 16-grid sense more than the policy's 6
        assert rows_seen > 6
    roll = run_episodes(scen, load_policy_controller("ppo", scen), "ppo", episodes=2)
    assert np.isfinite(roll.formation_error).all()


# ----------------------------------------------------------------------------- flight


class _RecordingPolicy:
    """The :class:`~resform.deployment.policy.OnnxPolicy` interface, recording its input."""

    n_max, v_max = 6, 3.0

    def __init__(self) -> None:
        self.inputs: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def __call__(self, self_obs: np.ndarray, nbr: np.ndarray, mask: np.ndarray) -> np.ndarray:
        self.inputs.append((self_obs.copy(), nbr.copy(), mask.copy()))
        return np.zeros((self_obs.shape[0], 4), np.float32)


def _flight_config(n: int):
    from resform.deployment.flight_config import load_flight_config

    cfg = load_flight_config("paper_flight")
    proto = cfg.followers[0]
    followers = tuple(dataclasses.replace(proto, name=f"f{k + 2}", order=k + 1,
                                          rigid_body=f"f{k + 2}") for k in range(n))
    return cfg.with_(drones=(cfg.leader, *followers), offsets=shape_offsets("grid", n, 0.3),
                     attackers=())


@pytest.mark.parametrize("n", [2, 16])
def test_flight_runtime_fits_the_buffer_to_the_model(n: int) -> None:
    from resform.deployment.formation import FormationController

    cfg = _flight_config(n)
    policy = _RecordingPolicy()
    ctl = FormationController(cfg, policy)
    assert ctl.n_meas == min(n, 6)
    rng = np.random.default_rng(0)
    pos = np.asarray(cfg.offsets_all) + [0.0, 0.0, 1.0] + rng.normal(0, 0.02, (n + 1, 3))
    pos = pos.astype(np.float32).astype(float)
    z = np.zeros(3)
    # every follower jammed (dual mode: the buffer carries the neighbours) via link_up below
    ctl.att_pos = np.asarray([[[0.0, 0.0, 1.0]]], np.float32)
    ctl.att_range = np.asarray([100.0], np.float32)
    ctl.att_targets = np.ones((1, n), bool)
    out = ctl.step(pos, np.zeros_like(pos), np.ones(n + 1, bool), pos[0], z, z)
    assert out.attacked.all()
    assert out.nbr_obs.shape == (n, 6, 6) and out.nbr_mask.shape == (n, 6)
    # the same as the simulator's buffer cut (or padded) to the model's 6
    pos_t = torch.as_tensor(pos, dtype=torch.float32)[None]
    meas = measure(pos_t, torch.zeros_like(pos_t), torch.zeros(1, 3),
                   torch.zeros(1, n, dtype=torch.bool),
                   torch.as_tensor(np.asarray(cfg.offsets_all), dtype=torch.float32),
                   cfg.comm_range, n)
    full = policy_observation(meas, dual_mode=cfg.policy.dual_mode)
    nbr, mask = fit_neighbour_buffer(full.nbr_obs, full.nbr_mask, 6)
    np.testing.assert_allclose(out.nbr_obs, nbr[0].numpy(), atol=1e-6)
    np.testing.assert_array_equal(out.nbr_mask, mask[0].numpy())
    if n == 16:  # more in range than the model's buffer: it was cut, not overflowed
        assert (full.nbr_mask[0].sum(-1) > 6).any() and out.nbr_mask.all(-1).any()
    else:
        assert not out.nbr_mask[:, n:].any()
    _, fed_nbr, fed_mask = policy.inputs[-1]
    assert fed_nbr.shape == (n, 6, 6) and np.array_equal(fed_mask, out.nbr_mask)
