"""The TorchRL env (optional extra ``resform[torchrl]``): specs, an exact view of the core,
partial resets, time limits; and nothing else imports TorchRL."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from conftest import make_scenario

from resform.simulation import core


def _torchrl_env():
    """The module under test; skips the test when the extra is not installed."""
    pytest.importorskip("torchrl")
    from resform.simulation import torchrl_env

    return torchrl_env


def test_nothing_else_imports_torchrl():
    code = ("import sys\n"
            "import resform.simulation, resform.simulation.core, resform.cli\n"
            "import resform.simulation.scenario, resform.learning.ppo\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torchrl', 'tensordict'))\n"
            "assert not bad, bad\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr


def test_check_env_specs_passes():
    tre = _torchrl_env()
    from torchrl.envs.utils import check_env_specs

    env = tre.make_env("circle", 4)
    check_env_specs(env)
    check_env_specs(tre.make_env("circle", 3, stagger=True, decision_period=3))
    F, M = env.scenario.n_followers, env.scenario.n_max
    assert env.batch_size == torch.Size([4])
    assert env.full_action_spec["followers", "action"].shape == (4, F, 4)
    assert env.full_reward_spec["followers", "reward"].shape == (4, F, 1)
    assert env.full_observation_spec["followers", "nbr_obs"].shape == (4, F, M, 6)


def _actions(n: int, B: int, F: int) -> torch.Tensor:
    return 1.5 * torch.randn(n, B, F, 4, generator=torch.Generator().manual_seed(3))


def test_rollout_is_the_core_step():
    """Same seed and actions: the env's observations and summed rewards are the core's."""
    tre = _torchrl_env()
    B, dp, seed = 3, 5, 11
    env = tre.make_env("circle", B, decision_period=dp, seed=seed)
    params = env.params
    out = core.reset(params, B, torch.Generator().manual_seed(seed))
    td = env.reset()
    assert torch.equal(td["followers", "self_obs"], out.obs.self_obs)
    acts = _actions(4, B, env.n_followers)
    for a in acts:
        td.set(("followers", "action"), a)
        nxt = env.step(td)["next"]
        r = torch.zeros_like(out.reward)
        err = torch.zeros_like(r)
        for _ in range(dp):
            out = core.step(params, out.state, a)
            r += out.reward
            err += out.metrics["formation_error"]
        assert torch.equal(nxt["followers", "self_obs"], out.obs.self_obs)
        assert torch.equal(nxt["followers", "nbr_obs"], out.obs.nbr_obs)
        assert torch.equal(nxt["followers", "nbr_mask"], out.obs.nbr_mask)
        torch.testing.assert_close(nxt["followers", "reward"], r.unsqueeze(-1))
        torch.testing.assert_close(nxt["followers", "formation_error"], (err / dp).unsqueeze(-1))
        assert not nxt["done"].any()
        td = nxt


def test_time_limit_truncates_and_partial_reset_keeps_the_others():
    tre = _torchrl_env()
    scen = make_scenario(episode_steps=20)  # 20 steps = 4 decisions of 5
    B = 4
    env = tre.make_env(scen, B, seed=5)
    td = env.reset()
    F = env.n_followers
    for k in range(4):
        td.set(("followers", "action"), torch.full((B, F, 4), 0.3))
        nxt = env.step(td)["next"]
        assert bool(nxt["done"].all()) == (k == 3)
        assert torch.equal(nxt["done"], nxt["truncated"])
        assert not nxt["terminated"].any()
        td = nxt
    assert torch.equal(env.sim_output.state.step, torch.full((B,), 20))

    # re-spawn envs 1 and 3 only: the others keep their state, the fresh ones are reset_where's
    mask = torch.tensor([False, True, False, True])
    before = env.sim_output
    gen = torch.Generator()
    gen.set_state(env._gen.get_state())
    want = core.reset_where(env.params, before, mask, gen)
    # as a collector does: the last observation with the "_reset" mask (TorchRL keeps the
    # input's entries for the envs not reset)
    got = env.reset(td.set("_reset", mask.unsqueeze(-1)))
    assert torch.equal(got["followers", "self_obs"], want.obs.self_obs)
    assert torch.equal(env.sim_output.state.pos, want.state.pos)
    assert torch.equal(env.sim_output.state.step, torch.tensor([20, 0, 20, 0]))
    assert not got["done"][mask].any()  # the re-spawned ones; the others keep theirs


def test_decision_crossing_the_limit_ends_there():
    """A decision that reaches an env's limit ends that env's episode at the limit (its
    reward sums only the steps taken); the other envs take the whole decision."""
    tre = _torchrl_env()
    scen = make_scenario(episode_steps=12)
    B, dp = 2, 5
    env = tre.make_env(scen, B, decision_period=dp, seed=2)
    td = env.reset()
    env._limit = torch.tensor([12, 7])  # env 1 ends two steps into its second decision
    out = core.reset(env.params, B, torch.Generator().manual_seed(2))
    a = torch.full((B, env.n_followers, 4), -0.2)
    dones = []
    for _ in range(2):
        td.set(("followers", "action"), a)
        nxt = env.step(td)["next"]
        dones.append(nxt["done"].squeeze(-1).tolist())
        td = nxt
    assert dones == [[False, False], [False, True]]
    assert env.sim_output.state.step.tolist() == [10, 7]
    ref = out
    r1 = torch.zeros_like(out.reward[1])
    for s in range(10):
        ref = core.step(env.params, ref.state, a)
        if s in (5, 6):
            r1 += ref.reward[1]
        if s == 6:
            pos_at_limit = ref.state.pos[1].clone()
    assert torch.equal(env.sim_output.state.pos[1], pos_at_limit)
    torch.testing.assert_close(nxt["followers", "reward"][1, :, 0], r1)


def test_stagger_spreads_first_episodes():
    tre = _torchrl_env()
    env = tre.make_env("circle", 64, stagger=True, seed=0)
    env.reset()
    lim = env._limit
    assert (lim % env.decision_period == 0).all()
    assert lim.min() >= env.decision_period and lim.max() <= env.scenario.episode_steps
    assert len(set(lim.tolist())) > 20
