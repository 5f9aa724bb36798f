"""GAE and returns on a 3-step episode worked by hand; the clipped PPO loss on a toy batch."""

from __future__ import annotations

import math

import pytest
import torch

from resform.learning.ppo import compute_gae, linear_decay, ppo_loss
from resform.learning.runs import checkpoint_updates

G, L = 0.5, 0.5  # gamma, lambda chosen so the arithmetic is exact
R = torch.tensor([[1.0], [2.0], [3.0]])
V = torch.tensor([[0.5], [1.0], [1.5]])
NV = torch.tensor([[1.0], [1.5], [2.0]])


def test_gae_time_limit_bootstraps_with_next_value():
    cuts = torch.tensor([[False], [False], [True]])
    adv, ret = compute_gae(R, V, NV, cuts, G, L)
    # d2 = 3 + .5*2 - 1.5 = 2.5; d1 = 2 + .5*1.5 - 1 = 1.75; d0 = 1 + .5*1 - .5 = 1
    # A2 = 2.5; A1 = 1.75 + .25*2.5 = 2.375; A0 = 1 + .25*2.375 = 1.59375
    assert adv[:, 0].tolist() == [1.59375, 2.375, 2.5]
    assert ret[:, 0].tolist() == [2.09375, 3.375, 4.0]


def test_gae_cut_mid_rollout_stops_the_trace():
    nv = torch.tensor([[1.0], [1.2], [2.0]])  # V(final obs of episode 1) = 1.2
    cuts = torch.tensor([[False], [True], [False]])
    adv, _ = compute_gae(R, V, nv, cuts, G, L)
    # A2 = 2.5 (rollout end, bootstrapped); A1 = 2 + .5*1.2 - 1 = 1.6 (no carry from A2)
    assert adv[:, 0].tolist() == pytest.approx([1.4, 1.6, 2.5])


def test_ppo_clipped_loss_by_hand():
    new = torch.log(torch.tensor([1.5, 0.5]))
    old = torch.zeros(2)
    adv = torch.tensor([1.0, -1.0])
    loss = ppo_loss(new, old, adv, values=torch.tensor([1.0, 0.0]),
                    old_values=torch.tensor([0.5, 0.5]), returns=torch.tensor([2.0, 0.0]),
                    entropy=torch.tensor([1.0, 1.0]), clip_eps=0.2, beta=0.01, value_coef=0.5)
    # ratios 1.5, 0.5 -> min(1.5, 1.2) = 1.2 and min(-0.5, -0.8) = -0.8 -> -mean = -0.2
    assert loss.policy.item() == pytest.approx(-0.2)
    # v_clip = 0.7, 0.3: max((1-2)^2, (0.7-2)^2) = 1.69; max(0, 0.09) -> mean 0.89
    assert loss.value.item() == pytest.approx(0.89)
    assert loss.total.item() == pytest.approx(-0.2 + 0.5 * 0.89 - 0.01)
    assert loss.clip_frac.item() == 1.0


def test_schedules_and_checkpoint_spacing():
    assert linear_decay(3e-4, 1e-10, 0.0, "linear") == 3e-4
    assert linear_decay(0.2, 0.1, 0.5, "linear") == pytest.approx(0.15)
    assert linear_decay(0.2, 0.1, 2.0, "linear") == 0.1
    assert linear_decay(0.2, 0.1, 0.7, "constant") == 0.2
    ck = checkpoint_updates(245, 10)
    assert len(ck) == 10 and max(ck) == 245
    assert checkpoint_updates(3, 10) == {1, 2, 3}


def test_auxiliary_link_loss_trains_the_readout():
    """One update with ``aux_coef``: the rollout carries the privileged targets, the loss is
    logged and the link readout moves."""
    from resform.learning.config import PPOConfig
    from resform.learning.ppo import build_trainer

    cfg = PPOConfig(scenario="circle", sim="eager", total_steps=20_000,
                    n_envs=4, horizon=8, batch_size=64,
                    fuse="estimate", aux_coef=1.0)
    tr = build_trainer(cfg)
    buf = tr.collect()
    assert {"aux_self", "aux_nbr", "aux_mask"} <= buf.keys()
    before = tr.actor.net.link_readout.weight.detach().clone()
    stats = tr.update_policy(buf)
    assert math.isfinite(stats["loss_aux"]) and stats["loss_aux"] > 0
    assert not torch.equal(before, tr.actor.net.link_readout.weight.detach())


def test_auxiliary_loss_config_is_checked():
    from resform.learning.config import PPOConfig
    from resform.learning.ppo import build_trainer

    with pytest.raises(ValueError, match="aux_coef.*estimate"):
        build_trainer(PPOConfig(total_steps=20_000, n_envs=2, horizon=8, aux_coef=1.0))


def test_std_cap_schedule_by_hand():
    """``std_final``: the cap falls linearly from the initial std to ``std_final``; a learned
    std below the cap is kept; 0 leaves the learned std alone."""
    from resform.learning.ppo import capped_log_std

    s0 = 1.0 / 3.0
    ls = torch.log(torch.tensor([s0, 0.05, 1.0]))
    half = capped_log_std(ls, math.log(s0), 0.05, 0.5).exp()
    cap = s0 + (0.05 - s0) * 0.5
    assert torch.allclose(half, torch.tensor([cap, 0.05, cap]))
    assert torch.allclose(capped_log_std(ls, math.log(s0), 0.05, 1.0).exp(),
                          torch.tensor([0.05, 0.05, 0.05]))
    assert torch.equal(capped_log_std(ls, math.log(s0), 0.0, 0.9), ls)


def test_std_cap_is_what_the_rollout_samples_with():
    """Late in a run the rollout's log-probabilities use the capped std, and the update
    reports that std: the logged ``std`` is the cap, not the learned parameter."""
    from resform.learning.config import PPOConfig
    from resform.learning.ppo import build_trainer, gaussian_log_prob

    cfg = PPOConfig(scenario="circle", sim="eager", total_steps=20_000,
                    n_envs=2, horizon=8, batch_size=32,
                    std_final=0.05, normalize=False)  # the mean does not move after collect
    tr = build_trainer(cfg)
    tr.update = tr.n_updates - 1  # the last iteration: cap near std_final
    frac = tr.steps_done / cfg.total_steps
    cap = (1 / 3) + (0.05 - 1 / 3) * frac
    buf = tr.collect()
    n = buf["action"].shape[1]
    mean = tr.actor(buf["self_obs"][0], buf["nbr_obs"][0], buf["nbr_mask"][0])
    want = gaussian_log_prob(mean, torch.full((4,), math.log(cap)), buf["action"][0])
    assert torch.allclose(buf["logp"][0], want.reshape(n), atol=1e-5)
    assert tr.update_policy(buf)["std"] == pytest.approx(cap, rel=1e-5)


def test_std_cap_keeps_the_ppo_ratio_at_one():
    """With no learning (lr 0, one epoch, no normaliser) the update's log-probabilities must
    equal the rollout's: any mismatch in the cap between the two (the raw log-std, or the
    fraction of another iteration) shows up as a KL and clipped samples; the entropy bonus
    is that of the capped std."""
    from resform.learning.config import PPOConfig
    from resform.learning.ppo import build_trainer, gaussian_entropy

    cfg = PPOConfig(scenario="circle", sim="eager", total_steps=20_000,
                    n_envs=2, horizon=8, batch_size=32,
                    epochs=1, lr=0.0, lr_schedule="constant", std_final=0.05,
                    normalize=False)
    tr = build_trainer(cfg)
    tr.update = tr.n_updates // 2
    cap = (1 / 3) + (0.05 - 1 / 3) * tr.steps_done / cfg.total_steps
    stats = tr.update_policy(tr.collect())
    assert abs(stats["approx_kl"]) < 1e-7 and stats["clip_frac"] == 0.0
    want = float(gaussian_entropy(torch.full((4,), math.log(cap))))
    assert stats["entropy"] == pytest.approx(want, rel=1e-6)


@pytest.mark.parametrize("bad", [-0.1, 0.5, float("nan"), float("inf")])
def test_std_final_is_checked(bad):
    from resform.learning.config import PPOConfig
    from resform.learning.ppo import build_trainer

    with pytest.raises(ValueError, match="std_final"):
        build_trainer(PPOConfig(total_steps=20_000, n_envs=2, horizon=8, std_final=bad))
