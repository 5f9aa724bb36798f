"""A short, honest learning test: PPO-GAT on an easy scenario beats its untrained self."""

from __future__ import annotations

import pytest
import torch

from resform.evaluation.rollout import run_episodes
from resform.learning.config import PPOConfig
from resform.learning.policies import PolicyController, load_policy_controller
from resform.learning.ppo import build_trainer, train_ppo
from resform.simulation.scenario import load_scenario

EASY = """
name = "easy"
episode_steps = 100
[formation]
offsets = [[-0.5, 1.0, 0.0], [0.5, 1.0, 0.0]]
[leader]
trajectory = { type = "hover" }
spawn = { kind = "ball", center = [0.0, 0.0, 1.0], radius = 0.2 }
[followers]
spawn = { kind = "ball", radius = 1.0 }
"""


def test_ppo_gat_learns_to_close_the_formation(tmp_path):
    path = tmp_path / "easy.toml"
    path.write_text(EASY)
    # Small, fast settings (not the paper's) so the test fits CI: ~10 s on 2 cores.
    cfg = PPOConfig(scenario=str(path), encoder="gat", total_steps=24_000, n_envs=16, sim="eager",
                    horizon=50, batch_size=200, epochs=8, lr=1e-3, hidden=64, seed=0,
                    checkpoints=1, entropy_beta=0.0)
    torch.manual_seed(0)
    untrained = PolicyController(build_trainer(cfg).actor, decision_period=cfg.decision_period)
    train_ppo(cfg, tmp_path / "run", progress=False)
    trained = load_policy_controller("trained", load_scenario(path), tmp_path / "run")
    assert trained.decision_period == cfg.decision_period
    scen = load_scenario(path)
    before = run_episodes(scen, untrained, "untrained", episodes=8, seed=123).summary()
    after = run_episodes(scen, trained, "trained", episodes=8, seed=123).summary()
    # Untrained: ~0.84 m (spawn errors, drifting). Trained: ~0.28 m when this was written.
    assert after["formation_error"] < 0.5 * before["formation_error"], (before, after)
    assert after["formation_error"] < 0.4


def test_seed_selection_uses_the_end_of_the_training_log(tmp_path):
    from resform.learning.retrain import final_training_error, select_seed

    def log(name, errs):
        p = tmp_path / name
        p.write_text("update,episode_formation_error\n" +
                     "".join(f"{k},{e}\n" for k, e in enumerate(errs)))
        return p

    # seed 1 is best early but worst at the end; nan rows (no finished episode) are skipped
    a = log("a.csv", [0.9] * 18 + [0.30, 0.20])
    b = log("b.csv", [0.1] * 18 + [0.50, float("nan")])
    c = log("c.csv", [float("nan")] * 20)
    assert final_training_error(a) == pytest.approx(0.25)
    assert final_training_error(b) == pytest.approx(0.50)
    assert final_training_error(c) == float("inf")
    assert select_seed({0: b, 1: a, 2: c}) == 1
    assert select_seed({0: a, 1: log("d.csv", [0.9] * 18 + [0.30, 0.20])}) == 0  # tie
