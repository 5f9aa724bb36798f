"""resform compare: the statistics, the protocol's selection (validation only) and
evaluation (fresh seed, the selected seeds only), and the --quick run as CI runs it."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from resform.cli import main
from resform.evaluation import compare as cmp


def test_mean_ci_known_values():
    s = cmp.mean_ci([1.0, 2.0, 3.0])
    assert s["mean"] == 2.0 and s["n"] == 3
    assert s["ci95"] == pytest.approx(4.303 * 1.0 / math.sqrt(3))
    assert cmp.mean_ci([0.5])["ci95"] is None
    assert cmp.mean_ci([0.5], point=True)["ci95"] == 0.0  # a learning-free row
    with pytest.raises(ValueError):
        cmp.mean_ci([0.5, 0.6], point=True)
    with pytest.raises(ValueError):
        cmp.mean_ci([1.0, float("nan")])
    a, b = {"mean": 1.0, "ci95": 0.1}, {"mean": 1.3, "ci95": 0.1}
    assert not cmp.overlap(a, b) and cmp.overlap(a, {"mean": 1.15, "ci95": 0.1})
    assert cmp.overlap(a, {"mean": 9.0, "ci95": None})


def test_selection_uses_the_validation_set_and_evaluation_the_selected_seeds(
        tmp_path, monkeypatch):
    """A fake evaluator: on the validation set the lr = 1e-3 runs score lower, on every
    other scenario the lr = 3e-4 runs would. The protocol must pick lr = 1e-3 (what the
    validation set says) and report the missions from those seeds only, at the fresh
    evaluation seed."""
    proto = dataclasses.replace(cmp.quick_protocol(), variants=("flatten-estimate",),
                                grids={"ppo": {"lr": [3e-4, 1e-3]}}, seeds=(0, 1, 2),
                                tune_seeds=2)
    calls = []

    def fake(run_dir, scenarios, episodes, seed, episode_steps=None, controller="policy"):
        calls.append((run_dir, seed, len(scenarios)))
        fast = "lr=0.001" in run_dir
        on_validation = seed == cmp.VALIDATION_SEED
        e = (0.1 if fast else 0.5) if on_validation else (0.9 if fast else 0.2)
        e += 0.01 * int(run_dir.split("seed")[1][0])  # differs by seed
        return [{"formation_error": e, "collision_rate": 0.0} for _ in scenarios]

    monkeypatch.setattr(cmp, "evaluate_policy", fake)
    rep = cmp.run_compare(tmp_path / "c", proto, progress=False)
    v = rep["variants"]["flatten-estimate"]
    assert v["selected"] == {"lr": 0.001}
    assert v["validation_score"]['{"lr": 0.001}'] < v["validation_score"]['{"lr": 0.0003}']
    circle = v["missions"]["circle"]["formation_error"]
    # the selected point's seeds only (the third trained in the second stage), fresh seed
    assert circle["values"] == pytest.approx([0.90, 0.91, 0.92])
    assert v["seeds"] == [0, 1, 2] and rep["complete"]
    assert v["pick"]["seed"] == 0  # the seed rule: lowest validation score
    trials = {p.name for p in (tmp_path / "c" / "flatten-estimate" / "trials").iterdir()}
    assert trials == {"seed0__lr=0.0003", "seed1__lr=0.0003", "seed0__lr=0.001",
                      "seed1__lr=0.001", "seed2__lr=0.001"}  # stage 2: the chosen point only
    assert {s for _, s, _ in calls} == {cmp.VALIDATION_SEED, cmp.EVALUATION_SEED}
    assert all("lr=0.001" in d for d, s, _ in calls if s == cmp.EVALUATION_SEED)
    n_calls = len(calls)
    cmp.run_compare(tmp_path / "c", proto, progress=False)  # a rerun reads the cache
    assert len(calls) == n_calls


def test_cli_quick_runs_the_protocol_and_resumes(tmp_path):
    out = tmp_path / "cmp"
    assert main(["compare", "--out", str(out), "--quick", "--quiet"]) == 0
    first = json.loads((out / "compare.json").read_text())
    assert set(first["variants"]) == set(cmp.ALL_VARIANTS) and first["complete"]
    for name, v in first["variants"].items():
        fixed = name in cmp.CLASSICAL_VARIANTS
        assert v["seeds"] == ([None] if fixed else [0, 1])
        for fam in ("missions", "robustness"):
            for stats in v[fam].values():
                assert stats["formation_error"]["n"] == (1 if fixed else 2)
                assert math.isfinite(stats["formation_error"]["mean"])
                assert stats["formation_error"]["point"] == fixed
                assert stats["formation_error"]["ci95"] is not None  # two seeds or a point
    md = (out / "compare.md").read_text()
    assert "Selection (validation set only)" in md and "95 % CI" in md
    assert "## missions: cr, mean +- 95 % CI" in md  # collision rates beside e_f
    assert (out / "figures" / "compare_missions.png").stat().st_size > 5_000
    trial = next((out / "gat-estimate" / "trials").iterdir())
    stamp = (trial / "config.json").stat().st_mtime_ns
    assert main(["compare", "--out", str(out), "--quick", "--quiet"]) == 0  # resumes
    assert (trial / "config.json").stat().st_mtime_ns == stamp  # nothing retrained
    again = json.loads((out / "compare.json").read_text())
    assert {k: v for k, v in again.items() if k != "wall_s"} == {
        k: v for k, v in first.items() if k != "wall_s"}


def test_no_train_reports_what_is_trained_so_far(tmp_path):
    """Seed-major order and a partial report: with one of two seeds trained, --no-train
    reports that seed alone and says the report is partial."""
    proto = dataclasses.replace(cmp.quick_protocol(), variants=("flatten-estimate", "est-gat"),
                                seeds=(0,))
    cmp.run_compare(tmp_path / "c", proto, progress=False)
    two = dataclasses.replace(proto, seeds=(0, 1))
    rep = cmp.run_compare(tmp_path / "c", two, progress=False, train=False)
    assert not rep["complete"]
    assert rep["variants"]["flatten-estimate"]["seeds"] == [0]
    assert rep["variants"]["est-gat"]["seeds"] == [0]
    assert "**Partial**" in (tmp_path / "c" / "compare.md").read_text()
    assert not (tmp_path / "c" / "flatten-estimate" / "trials" / "seed1__lr=0.0003").exists()


def test_cli_refuses_an_unknown_variant(tmp_path, capsys):
    assert main(["compare", "--out", str(tmp_path), "--quick", "--variants", "bogus"]) == 2
    assert "unknown variant" in capsys.readouterr().err


def _report(variants: dict, **protocol) -> dict:
    proto = {**cmp.Protocol().as_dict(), "variants": list(variants), **protocol}
    return {"protocol": proto, "commit": "abc1234", "complete": True,
            "variants": {v: {"kind": cmp.variant_kind(v), "tag": tag}
                         for v, tag in variants.items()}}


def test_merge_takes_the_variants_a_report_lacks_and_refuses_another_protocol(tmp_path):
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps(_report({"gat-estimate": "old", "nbr-displacement": "old"})))
    rep = _report({"nbr-displacement": "new", "flatten-concat": "new"})
    cmp.merge_reports(rep, [earlier])
    assert {v: e["tag"] for v, e in rep["variants"].items()} == {
        "gat-estimate": "old", "flatten-concat": "new", "nbr-displacement": "new"}
    assert list(rep["variants"]) == ["gat-estimate", "flatten-concat", "nbr-displacement"]
    assert rep["merged"] == {"gat-estimate": {"file": str(earlier), "commit": "abc1234"}}

    earlier.write_text(json.dumps(_report({"gat-estimate": "old"}, episodes=3)))
    with pytest.raises(ValueError, match="protocol.episodes differs"):
        cmp.merge_reports(_report({"flatten-concat": "new"}), [earlier])
    other_grid = {**cmp.GRIDS, "ppo": {"lr": [1e-3]}}
    earlier.write_text(json.dumps(_report({"gat-estimate": "old", "est-gat": "old"},
                                          grids=other_grid)))
    with pytest.raises(ValueError, match="gat-estimate was tuned on protocol.grids.ppo"):
        cmp.merge_reports(_report({"flatten-concat": "new"}), [earlier])
    rep = _report({"flatten-concat": "new"})  # an estimator row cares for its own grid only
    earlier.write_text(json.dumps(_report({"est-gat": "old"}, grids=other_grid)))
    assert "est-gat" in cmp.merge_reports(rep, [earlier])["variants"]
    untuned = {k: g for k, g in cmp.GRIDS.items() if k != "estimator"}  # before its grid
    earlier.write_text(json.dumps(_report({"est-gat": "old", "nbr-displacement": "old"},
                                          grids=untuned)))
    with pytest.raises(ValueError, match="est-gat was tuned on protocol.grids.estimator = None"):
        cmp.merge_reports(_report({"flatten-concat": "new"}), [earlier])
    rep = _report({"est-gat": "new"})  # a row the report has is not taken, so not checked
    assert cmp.merge_reports(rep, [earlier])["variants"]["nbr-displacement"]["tag"] == "old"


def test_cli_merge_joins_an_earlier_run_into_one_table(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(["compare", "--out", str(one), "--quick", "--quiet",
                 "--variants", "nbr-displacement"]) == 0
    assert main(["compare", "--out", str(two), "--quick", "--quiet", "--variants", "est-gat",
                 "--seeds", "0", "--merge", str(one / "compare.json")]) == 0
    rep = json.loads((two / "compare.json").read_text())
    assert list(rep["variants"]) == ["est-gat", "nbr-displacement"]
    assert rep["variants"]["nbr-displacement"] == json.loads(
        (one / "compare.json").read_text())["variants"]["nbr-displacement"]
    assert "`nbr-displacement` is taken from" in (two / "compare.md").read_text()


def test_a_bad_merge_file_fails_before_any_work_and_a_broken_cache_is_recomputed(
        tmp_path, capsys):
    """A ``--merge`` file that is missing, truncated or not a report is exit 2 naming it,
    before anything is trained or evaluated (it used to be read at the very end); a
    truncated evaluation cache is ignored with a warning and recomputed, giving the same
    report."""
    out = tmp_path / "out"
    empty, cut = tmp_path / "empty.json", tmp_path / "cut.json"
    empty.write_text("{}")
    cut.write_text('{"protocol": {')
    for bad, why in ((empty, "not a resform compare.json"), (cut, "not a readable JSON"),
                     (tmp_path / "none.json", "no such file")):
        assert main(["compare", "--out", str(out), "--quick", "--quiet",
                     "--variants", "nbr-displacement", "--merge", str(bad)]) == 2
        err = capsys.readouterr().err
        assert f"compare --merge {bad}: {why}" in err, err
        assert not (out / "evals").exists()
    assert main(["compare", "--out", str(out), "--quick", "--quiet",
                 "--variants", "nbr-displacement"]) == 0
    first = json.loads((out / "compare.json").read_text())["variants"]
    caches = sorted((out / "evals").rglob("*.json"))
    assert caches
    for c in caches:
        c.write_text(c.read_text()[:50])
    assert main(["compare", "--out", str(out), "--quick", "--quiet",
                 "--variants", "nbr-displacement"]) == 0
    assert "ignoring the unreadable evaluation cache" in capsys.readouterr().err
    assert json.loads((out / "compare.json").read_text())["variants"] == first


def _trained(seeds: list[int], val: list[float], ef: list[float]) -> dict:
    def stats(x):
        return {"formation_error": cmp.mean_ci(x), "collision_rate": cmp.mean_ci([0.0] * len(x))}
    trials = [f"seed{s}__lr=0.0003" for s in seeds]
    pick = min(range(len(seeds)), key=lambda i: val[i])
    return {"kind": "rl", "config": {"algo": "ppo"}, "selected": {"lr": 0.0003},
            "validation_score": {'{"lr": 0.0003}': sum(val) / len(val)},
            "validation_per_trial": dict(zip(trials, val, strict=True)), "seeds": seeds,
            "pick": {"trial": trials[pick], "seed": seeds[pick], "source": f"/runs/{pick}"},
            "missions": {"circle": stats(ef)}, "robustness": {"dos-all=3.0": stats(ef)}}


def test_merge_joins_one_variant_trained_in_two_pieces(tmp_path):
    """Seeds 0-2 in an earlier report, 3-4 here: one entry over five seeds, every interval
    recomputed from the per-seed values, the seed rule over all five; overlapping seeds
    keep this report's entry; another grid point is refused."""
    earlier = tmp_path / "earlier.json"
    old = _report({"gat-estimate": "old"})
    old["variants"]["gat-estimate"] = _trained([0, 1, 2], [0.30, 0.20, 0.40], [1.0, 2.0, 3.0])
    earlier.write_text(json.dumps(old))
    rep = _report({"gat-estimate": "new"})
    rep["variants"]["gat-estimate"] = _trained([3, 4], [0.25, 0.35], [4.0, 5.0])
    cmp.merge_reports(rep, [earlier])
    got = rep["variants"]["gat-estimate"]
    assert got["seeds"] == [0, 1, 2, 3, 4]
    assert got["missions"]["circle"]["formation_error"] == cmp.mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    assert got["pick"]["seed"] == 1 and got["pick"]["source"] == "/runs/1"
    assert got["validation_score"] == {'{"lr": 0.0003}': pytest.approx(0.30)}
    assert rep["merged"]["gat-estimate"]["seeds"] == [0, 1, 2]
    assert list(got["validation_per_trial"]) == [f"seed{s}__lr=0.0003" for s in range(5)]
    # the earlier piece second in the other order: still in seed order
    late = _report({"gat-estimate": "x"})
    late["variants"]["gat-estimate"] = _trained([0, 1, 2], [0.30, 0.20, 0.40], [1.0, 2.0, 3.0])
    first = tmp_path / "first.json"
    first.write_text(json.dumps({**old, "variants": {
        "gat-estimate": _trained([3, 4], [0.25, 0.35], [4.0, 5.0])}}))
    cmp.merge_reports(late, [first])
    assert list(late["variants"]["gat-estimate"]["validation_per_trial"]) == [
        f"seed{s}__lr=0.0003" for s in range(5)]
    assert late["variants"]["gat-estimate"]["missions"] == got["missions"]
    rep = _report({"gat-estimate": "new"})
    rep["variants"]["gat-estimate"] = _trained([2, 3], [0.25, 0.35], [4.0, 5.0])
    cmp.merge_reports(rep, [earlier])
    assert rep["variants"]["gat-estimate"]["seeds"] == [2, 3]  # a seed in common: ours wins
    other = _trained([3, 4], [0.25, 0.35], [4.0, 5.0])
    other["selected"] = {"lr": 0.001}
    with pytest.raises(ValueError, match="selected differs"):
        cmp.join_seeds(other, old["variants"]["gat-estimate"], "earlier.json")


def test_the_estimator_rows_have_a_grid_and_its_second_stage_keeps_the_trial_names(tmp_path):
    """Each ``est-*`` row trains every point of ``GRIDS["estimator"]`` on the tuning seeds
    (``EstimatorConfig`` fields, checked, a bad value naming its point); the selected
    point, rebuilt from its sorted JSON in the grid's own key order, names the same fits,
    so the second stage trains only the new seeds (this also holds for SAC's grid, whose
    keys are not in alphabetical order)."""
    proto = cmp.Protocol(variants=("est-gat", "sac-flatten"))
    first = cmp.plan(tmp_path, proto)["est-gat"]
    assert [j.name for j in first] == [
        "seed0__lr=0.001__epochs=10", "seed1__lr=0.001__epochs=10",
        "seed0__lr=0.001__epochs=30", "seed1__lr=0.001__epochs=30",
        "seed0__lr=0.003__epochs=10", "seed1__lr=0.003__epochs=10",
        "seed0__lr=0.003__epochs=30", "seed1__lr=0.003__epochs=30"]
    for v, some in (("est-gat", first[2]), ("sac-flatten", cmp.plan(tmp_path, proto)[
            "sac-flatten"][1])):
        sel = json.loads(some.point)  # sorted keys, as the selection stores it
        grid = {k: [sel[k]] for k in cmp.full_grid(proto, v) if k in sel}
        again = cmp.jobs_for(tmp_path, proto, v, proto.seeds, grid)
        assert some.name in {j.name for j in again} and len(again) == len(proto.seeds)
    bad = dataclasses.replace(proto, grids={**cmp.GRIDS, "estimator": {"epochs": [0]}})
    with pytest.raises(ValueError, match="epochs"):
        cmp.plan(tmp_path, bad)
    assert not any(tmp_path.iterdir())  # nothing created
