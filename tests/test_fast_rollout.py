"""The fast rollout: per-environment resets, staggered episodes, and the compiled simulator
checked against the eager reference on the same seeds."""

from __future__ import annotations

import pytest
import torch
from test_checkpoint import TINY

from resform.learning.config import PPOConfig
from resform.learning.ppo import build_trainer
from resform.simulation.core import SimParams, reset, reset_where, step
from resform.simulation.scenario import load_scenario


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)  # the tiny scenario of the checkpoint tests: 3 followers, 20 steps
    return str(p)


def _advanced(params: SimParams, batch: int, steps: int):
    out = reset(params, batch, torch.Generator().manual_seed(0))
    a = torch.zeros(batch, params.scenario.n_followers, 4)
    for _ in range(steps):
        out = step(params, out.state, a)
    return out


def test_reset_where_respawns_only_the_done_envs():
    params = SimParams.from_scenario(load_scenario("circle"))
    out = _advanced(params, 4, 3)
    done = torch.tensor([True, False, True, False])
    new = reset_where(params, out, done, torch.Generator().manual_seed(7))
    fresh = reset(params, 2, torch.Generator().manual_seed(7))
    for name in out.state._fields:
        got, old, want = (getattr(x.state, name) for x in (new, out, fresh))
        assert torch.equal(got[~done], old[~done]), name
        assert torch.equal(got[done], want), name
    assert torch.equal(new.obs.self_obs[done], fresh.obs.self_obs)
    assert torch.equal(new.meas.nbr_index[~done], out.meas.nbr_index[~done])
    assert new.state.step.tolist() == [0, 3, 0, 3] and not new.done.any()
    # every env done: exactly reset(params, B, gen); none done: the input itself
    all_done = reset_where(params, out, torch.ones(4, dtype=torch.bool),
                           torch.Generator().manual_seed(7))
    again = reset(params, 4, torch.Generator().manual_seed(7))
    assert all(torch.equal(a, b) for a, b in zip(all_done.state, again.state, strict=True))
    assert reset_where(params, out, torch.zeros(4, dtype=torch.bool),
                       torch.Generator()) is out


def _cfg(tiny: str, **kw) -> PPOConfig:
    base = dict(scenario=tiny, total_steps=10_000, n_envs=8, horizon=12, batch_size=32,
                hidden=16, sim="eager")
    return PPOConfig(**{**base, **kw})


def test_staggered_first_episodes_spread_the_cuts(tiny):
    """Each env's first episode ends at a random decision (a multiple of the decision
    period, at most the episode length); afterwards episodes have the full length, and a
    rollout's cuts fall at different decisions for different envs."""
    tr = build_trainer(_cfg(tiny, stagger=True))
    buf = tr.collect()
    T, dp = 20, 5
    cut = buf["cut"].reshape(12, 8, 3)
    assert torch.equal(cut, cut[..., :1].expand_as(cut))  # an env's followers cut together
    first = cut[..., 0].float().argmax(0)  # the first cut of each env
    assert len(set(first.tolist())) > 1
    assert tr.ep_limit.eq(T).all() and (tr.ep_len % dp == 0).all()
    # an env cut at decision d cuts again T / dp decisions later
    for e in range(8):
        at = cut[:, e, 0].nonzero().squeeze(-1).tolist()
        assert all(b - a == T // dp for a, b in zip(at, at[1:], strict=False)), at


def test_unstaggered_envs_end_together(tiny):
    tr = build_trainer(_cfg(tiny, stagger=False))
    cut = tr.collect()["cut"]
    assert torch.equal(cut, cut[:, :1].expand_as(cut))
    assert cut[:, 0].nonzero().squeeze(-1).tolist() == [3, 7, 11]


def test_compiled_rollout_matches_the_eager_reference(tiny):
    """The same seeds through the compiled simulator and the eager reference give the same
    rollout buffer (to float32 rounding: the compiled kernels may round in the last bit)."""
    kw = dict(fuse="estimate", aux_coef=1.0, std_final=0.05)
    eager = build_trainer(_cfg(tiny, stagger=True, **kw))
    fast = build_trainer(_cfg(tiny, sim="compiled", stagger=True, **kw))
    a, b = eager.collect(), fast.collect()
    assert fast.step_fn.mode == "compiled" and eager.step_fn.mode == "eager"
    assert a.keys() == b.keys()
    for k in a:
        if a[k].dtype == torch.bool:
            assert torch.equal(a[k], b[k]), k
        else:
            torch.testing.assert_close(a[k], b[k], atol=1e-4, rtol=1e-4, msg=k)
