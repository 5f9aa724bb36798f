"""Training pools (issue 14, ``train-dr``): the randomised scenarios as the script writes
them, the pool file's errors, and PPO over several scenarios in turn, resumed exactly."""

from __future__ import annotations

import importlib.util
import sys
from importlib import resources
from pathlib import Path

import pytest
import torch

from resform.simulation.scenario import (
    BUILTIN_MISSIONS,
    DR_SCENARIOS,
    ScenarioError,
    load_scenario,
    load_training_pool,
)

ROOT = Path(__file__).resolve().parents[1]


def _script():
    sys.path.insert(0, str(ROOT / "scripts"))  # it imports the validation set's generator
    try:
        spec = importlib.util.spec_from_file_location("make_dr_pool",
                                                      ROOT / "scripts" / "make_dr_pool.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    return mod


def test_shipped_dr_files_are_what_the_script_writes():
    want = _script().dr_pool(16, 1)
    folder = resources.files("resform.simulation").joinpath("scenarios/train-dr")
    shipped = {p.name: p.read_text() for p in folder.iterdir() if p.name.endswith(".toml")}
    assert shipped == want
    assert sorted(n[:-5] for n in shipped) == list(DR_SCENARIOS)


def test_train_dr_spans_sizes_threats_noise_and_both_drone_models_and_no_mission():
    pool = load_training_pool("train-dr")
    assert [s.name for s in pool].count("train-blackout") == 4 and len(pool) == 20
    dr = [s for s in pool if s.name.startswith("dr-")]
    sizes = {s.n_followers for s in dr}
    assert min(sizes) == 3 and max(sizes) == 12
    assert {s.dynamics.model for s in dr} == {"point-mass", "quadrotor"}
    assert any(s.sensing.position_noise > 0 and s.sensing.delay > 0 for s in dr)
    kinds = {a.kind for s in dr for a in s.attackers}
    assert kinds == {"dos", "spoof"} and any(s.link_loss is not None for s in dr)
    assert any(a.bursts is not None and a.targets is None for s in dr for a in s.attackers)
    missions = [load_scenario(m) for m in BUILTIN_MISSIONS]
    geometry = {(t.type, tuple(sorted(t.params.items()))) for m in missions
                for t in m.trajectories}
    for s in dr:
        assert s.offsets not in {m.offsets for m in missions}, s.name
        assert not geometry & {(t.type, tuple(sorted(t.params.items())))
                               for t in s.trajectories}, s.name


def test_a_single_scenario_is_a_pool_of_one():
    assert [s.name for s in load_training_pool("circle")] == ["circle"]


@pytest.mark.parametrize("text,field", [
    ('members = []\n', "members"),
    ('members = ["circle", 3]\n', "members"),
    ('members = ["circle"]\nweights = [1]\n', "weights"),
])
def test_a_bad_pool_file_names_its_field(tmp_path, text, field):
    p = tmp_path / "pool.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError, match=f"pool field '{field}'"):
        load_training_pool(p)


def test_pool_members_resolve_relative_to_the_pool_file_and_share_dt(tmp_path):
    (tmp_path / "a.toml").write_text(TINY3)
    (tmp_path / "b.toml").write_text(TINY3.replace('name = "t3"', 'name = "b"\ndt = 0.01'))
    p = tmp_path / "pool.toml"
    p.write_text('members = ["a.toml", "circle"]\n')
    assert [s.name for s in load_training_pool(p)] == ["t3", "circle"]
    p.write_text('members = ["a.toml", "b.toml"]\n')
    with pytest.raises(ScenarioError, match="same dt"):
        load_training_pool(p)


TINY3 = """
name = "t3"
episode_steps = 24
[formation]
offsets = [[-0.5, 1.0, 0.0], [0.0, 1.0, 0.0], [0.5, 1.0, 0.0]]
[leader]
trajectory = { type = "circle" }
[[attackers]]
position = [0.0, 0.5, 0.0]
range = 1.5
targets = "all"
"""
TINY5 = """
name = "t5"
episode_steps = 16
n_max = 4
[formation]
shape = { kind = "line", n = 5, spacing = 0.6 }
[leader]
trajectory = { type = "line_x" }
[[attackers]]
position = [0.0, 0.5, 0.0]
range = 1.5
targets = [0, 1]
"""


@pytest.fixture
def pool_file(tmp_path):
    (tmp_path / "t3.toml").write_text(TINY3)
    (tmp_path / "t5.toml").write_text(TINY5)
    p = tmp_path / "pool.toml"
    p.write_text('name = "tiny-pool"\nmembers = ["t3.toml", "t5.toml"]\n')
    return str(p)


def _cfg(pool: str, steps: int, **extra):
    from resform.learning.config import PPOConfig

    return PPOConfig(scenario=pool, encoder="gat", total_steps=steps, n_envs=2, horizon=8,
                     sim="eager", batch_size=32, epochs=1, hidden=16, checkpoints=4, seed=1,
                     **extra)


def test_ppo_trains_on_the_members_in_turn(pool_file):
    """Member k of update u is u mod 2; each member runs round(n_envs x 6 / F) envs, and
    the agent-steps add up member by member; the buffer is fitted to the pool's n_max."""
    from resform.learning.ppo import build_trainer

    tr = build_trainer(_cfg(pool_file, 10_000))
    assert [m.n_envs for m in tr.pool] == [4, 2]  # 2 x 6 / 3, 2 x 6 / 5 rounded
    assert tr.n_max == 4
    sizes = [4 * 3 * 8, 2 * 5 * 8]
    seen = []
    for _ in range(3):
        buf = tr.collect()
        seen.append((tr.member, buf["self_obs"].shape[1], buf["nbr_obs"].shape[2]))
        tr.update_policy(buf)
        tr.update += 1
    assert seen == [(0, 12, 4), (1, 10, 4), (0, 12, 4)]
    assert tr.steps_done == 2 * sizes[0] + sizes[1]
    assert tr.steps_after(tr.n_updates) >= 10_000 > tr.steps_after(tr.n_updates - 1)


@pytest.mark.parametrize("extra", [{}, {"fuse": "estimate", "aux_coef": 1.0, "memory": True}])
def test_exact_resume_with_a_pool(pool_file, tmp_path, extra):
    """A pool run stopped (after member 0 of the second round) and resumed equals the
    uninterrupted run to the bit: every member's environments are saved and restored."""
    from resform.learning.checkpoint import load_policy_file
    from resform.learning.ppo import train_ppo
    from resform.learning.train import resume_run

    steps = 96 * 6
    full, part = tmp_path / "full", tmp_path / "part"
    train_ppo(_cfg(pool_file, steps, **extra), full, progress=False)
    train_ppo(_cfg(pool_file, steps, **extra), part, stop_after=96 * 2 + 1, progress=False)
    resume_run(part, progress=False)
    a = load_policy_file(full / "final" / "policy.safetensors")
    b = load_policy_file(part / "final" / "policy.safetensors")
    assert a[1]["n_max"] == "4"
    assert a[0].keys() == b[0].keys() and all(torch.equal(a[0][k], b[0][k]) for k in a[0])


def test_linear_reward_replaces_only_the_squared_error_per_member(pool_file):
    """Known answer: the same seed flies the same first decisions (the reward does not act
    before an update), and with ``reward_error = linear`` each decision's reward is the
    squared one plus (e^2 - e) / T_max of the member flown (T_max 24 and 16 here)."""
    from resform.learning.ppo import build_trainer

    sq = build_trainer(_cfg(pool_file, 10_000, decision_period=1))
    lin = build_trainer(_cfg(pool_file, 10_000, decision_period=1, reward_error="linear"))
    for T in (24, 16):  # member 0, then member 1
        a, b = sq.collect(), lin.collect()
        torch.testing.assert_close(a["error"], b["error"])
        e = a["error"]
        torch.testing.assert_close(b["reward"], a["reward"] + (e * e - e) / T)
        for tr in (sq, lin):
            tr.update += 1


@pytest.fixture
def pool_two_drones(tmp_path):
    """``pool_file`` with the second member's point mass 3x slower (tau 0.3 s)."""
    (tmp_path / "t3.toml").write_text(TINY3)
    (tmp_path / "t5.toml").write_text(TINY5 + "[dynamics]\ntau = 0.3\n")
    p = tmp_path / "pool.toml"
    p.write_text('name = "tiny-pool"\nmembers = ["t3.toml", "t5.toml"]\n')
    return str(p)


LAW_PER_SCENARIO = {"fuse": "estimate", "aux_coef": 1.0, "memory": True,
                    "memory_source": "relay-law", "leader_acc": True, "residual": 0.02,
                    "residual_law": "reference", "residual_source": "memory",
                    "law_refresh": True, "correction": "jammed", "law_per_scenario": True,
                    "residual_noise": True}


def test_law_per_scenario_gives_each_update_its_members_law(pool_two_drones):
    """``law_per_scenario``: the rollout and the update of each update pass the actor the
    constants of the member it collects on (tau 0.1, then 0.3, then 0.1)."""
    from resform.learning.ppo import build_trainer

    tr = build_trainer(_cfg(pool_two_drones, 10_000, **LAW_PER_SCENARIO))
    seen: list[tuple[str, float]] = []
    inner = tr.actor.forward

    def spy(self_obs, nbr, mask, law=None):  # noqa: ANN001, ANN202
        seen.append((phase, float("nan") if law is None else float(law[0])))
        return inner(self_obs, nbr, mask, law)

    tr.actor.forward = spy
    taus = []
    for _ in range(3):
        phase = "collect"
        buf = tr.collect()
        phase = "update"
        tr.update_policy(buf)
        taus.append({p: sorted({t for q, t in seen if q == p}) for p in ("collect", "update")})
        seen.clear()
        tr.update += 1
    assert taus == [{"collect": [pytest.approx(t)], "update": [pytest.approx(t)]}
                    for t in (0.1, 0.3, 0.1)]


def test_exact_resume_with_a_pool_of_two_drone_models(pool_two_drones, tmp_path):
    """The same as :func:`test_exact_resume_with_a_pool` with each member's own law
    (``law_per_scenario``) and the noise in the correction's units: stopped after member
    0 of the second round, resumed, equal to the bit."""
    from resform.learning.checkpoint import load_policy_file
    from resform.learning.ppo import train_ppo
    from resform.learning.train import resume_run

    steps = 96 * 6
    full, part = tmp_path / "full", tmp_path / "part"
    cfg = _cfg(pool_two_drones, steps, **LAW_PER_SCENARIO)
    train_ppo(cfg, full, progress=False)
    train_ppo(cfg, part, stop_after=96 * 2 + 1, progress=False)
    resume_run(part, progress=False)
    a = load_policy_file(full / "final" / "policy.safetensors")
    b = load_policy_file(part / "final" / "policy.safetensors")
    assert a[1]["law_per_scenario"] == "1"
    assert a[0].keys() == b[0].keys() and all(torch.equal(a[0][k], b[0][k]) for k in a[0])
