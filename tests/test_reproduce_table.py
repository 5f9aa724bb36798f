"""The reproduce table's extra columns and the seed statistics beside the shipped values."""

from __future__ import annotations

import json

from resform.evaluation import reproduce
from resform.evaluation.controllers import make_controller
from resform.evaluation.rollout import run_episodes
from resform.evaluation.table import write_table
from resform.simulation.scenario import load_scenario


def _rollouts(controllers):
    out = {}
    for m in ("circle", "square"):
        scen = load_scenario(m).with_(episode_steps=10)
        out[m] = {c: run_episodes(scen, make_controller(c, scen), c, episodes=1, seed=0)
                  for c in controllers}
    return out


def test_seed_statistics_stand_beside_the_shipped_value(tmp_path):
    rolls = _rollouts(["displacement", "nbr-displacement"])
    stats = {"nbr-displacement": {"evaluation_seed": 1000, "missions": {
        "circle": {"formation_error": {"mean": 0.1234, "ci95": 0.0100, "n": 5}}}}}
    md = write_table(rolls, tmp_path, seed_stats=stats)
    assert "[5 seeds: 0.1234 +- 0.0100]" in md
    assert md.count("seeds:") == 1  # only where a statistic exists (circle, not square)
    assert "Nbr-displacement" in md and "evaluation seed(s) 1000" in md
    assert json.loads((tmp_path / "table.json").read_text())["seed_stats"] == stats


def test_targets_compare_the_gat_with_the_papers_columns_only():
    paper = {"circle": {"gat": [0.2, 0.01]}}
    res = {"circle": {"gat": {"formation_error": 0.15, "collision_rate": 0.0},
                      "displacement": {"formation_error": 0.3, "collision_rate": 0.0},
                      "nbr-displacement": {"formation_error": 0.05, "collision_rate": 0.0}}}
    (line,) = reproduce.check_targets({"results": res, "paper": paper})
    assert "best other displacement" in line and "MISSED" not in line


def test_shipped_seed_statistics_are_read_from_meta(tmp_path, monkeypatch):
    import resform.learning.policies as policies

    (tmp_path / "gat").mkdir()
    (tmp_path / "gat" / "meta.json").write_text(json.dumps(
        {"seed_mean_ci95": {"circle": {}}, "evaluation_seed": 1000, "seeds": [0, 1]}))
    (tmp_path / "ppo").mkdir()
    (tmp_path / "ppo" / "meta.json").write_text(json.dumps({"runs": []}))  # older policy
    monkeypatch.setattr(policies, "shipped_dir", lambda: tmp_path)
    got = reproduce.shipped_seed_stats(["gat", "ppo", "distance"])
    assert set(got) == {"gat"} and got["gat"]["seeds"] == [0, 1]


def test_a_table_cell_runs_on_one_thread_and_gives_the_callers_back(monkeypatch):
    import torch

    from resform.evaluation import table

    seen = []
    real = table.run_episodes

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(table, "run_episodes", spy)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        table.evaluate_pair("displacement", "circle-no-attack", 1, 0)
        assert seen == [1]
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
