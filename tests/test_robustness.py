"""resform robustness: the matrix's cells, its metrics on known rollouts, the same rows
however the work is spread (serial, worker processes, Ray), and the --quick CLI run."""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest

from resform.cli import main
from resform.evaluation import robustness as rb
from resform.evaluation.rollout import Rollout
from resform.simulation.scenario import (
    ScenarioError,
    load_scenario,
    scenario_to_dict,
    validate_scenario_dict,
)


def _cell(axis: str, value, steps: int = 40) -> rb.Cell:
    """The matrix's cell with a short episode (the tests need the spread, not the laps)."""
    cell = next(c for c in rb.build_cells([axis]) if c.value == value)
    d = copy.deepcopy(cell.scenario)
    d["episode_steps"] = steps
    return rb.Cell(axis, value, d)


def test_every_cell_is_a_valid_scenario_and_changes_what_its_axis_names():
    cells = rb.build_cells()
    assert {c.axis for c in cells} == set(rb.AXIS_NAMES)
    assert len({c.scenario["name"] for c in cells}) == len(cells)
    base = load_scenario("circle")
    by = {(c.axis, c.value): validate_scenario_dict(c.scenario) for c in cells}
    assert by["swarm-ring", 25].n_followers == 25 and by["swarm-ring", 25].n_max == 6
    assert by["swarm-grid", 3].n_max == 3
    assert by["dos-all", 2.0].attackers[0].targets is None
    assert by["dos-all", 2.0].attackers[0].range == 2.0
    assert by["dos-range", 1.0].attackers[0].targets == (0,)
    assert by["moving", 0.5].attackers[0].trajectory is not None
    assert by["duty", 0.25].attackers[0].duty.on == 0.25
    assert by["loss", 0.8].link_loss.model == "bernoulli"
    assert by["spoof-bias", 1.0].attackers[0].kind == "spoof"
    assert by["spoof-bias", 1.0].attackers[0].bias == (1.0, 0.0, 0.0)
    assert by["spoof-replay", 2.0].attackers[0].replay_delay == 2.0
    assert by["sensing-delay", 10].sensing.delay == 10
    assert by["command-delay", 5].actuation.delay == 5
    assert by["rate-limit", 2.0].actuation.rate_limit == 2.0
    assert by["leader-speed", 3.0].trajectories[0].params["omega"] == 1.5
    assert by["dynamics", "quadrotor-crazyflie"].dynamics.model == "quadrotor"
    assert by["dynamics", "quadrotor-crazyflie"].dynamics.preset == "crazyflie"
    assert len(by["combined", "spoof+jam"].attackers) == 2
    # the base itself is untouched by the axes (each cell works on a copy)
    assert by["dynamics", "point-mass"].offsets == base.offsets
    assert by["dynamics", "point-mass"].attackers == base.attackers
    quick = rb.build_cells(quick=True)
    # every axis has a CI value but messages-cut and neighbour-edge (which would change the
    # comparison's cells)
    assert {c.axis for c in quick} == set(rb.AXIS_NAMES) - {"messages-cut", "neighbour-edge"}
    assert all(c.scenario["episode_steps"] == rb.QUICK_STEPS for c in quick)


def test_neighbour_edge_puts_f2s_one_neighbour_at_the_spacing_and_paper_flight_is_the_rigs():
    """F2's only slot within d_c is F3's, at the axis's value; ``paper-flight`` is the
    shipped flight config's geometry (formation, d_c, path, jammer)."""
    from resform.deployment.flight_config import load_flight_config

    cells = {(c.axis, c.value): validate_scenario_dict(c.scenario)
             for c in rb.build_cells(["neighbour-edge", "combined"])}
    for s in (0.5, 0.7, 0.8, 0.9):
        sc = cells["neighbour-edge", s]
        slots = np.vstack([np.zeros(3), np.asarray(sc.offsets)])  # leader first
        d = np.linalg.norm(slots - slots[1], axis=1)
        near = [k for k in range(len(slots)) if k != 1 and d[k] <= sc.comm_range + 1e-9]
        assert near == ([2] if s <= sc.comm_range else []), (s, d)
        assert d[2] == pytest.approx(s) and sc.trajectories[0].type == "line_y"
        assert sc.attackers[0].targets == (0,)
    sc, cfg = cells["combined", "paper-flight"], load_flight_config("paper_flight_fake")
    assert np.allclose(sc.offsets, cfg.offsets) and sc.comm_range == cfg.comm_range
    assert np.allclose(sc.attackers[0].position, cfg.attackers[0].position)
    assert sc.attackers[0].range == cfg.attackers[0].range
    assert sc.trajectories[0].params["length"] == cfg.trajectory.params["length"]
    assert sc.trajectories[0].params["period"] == cfg.trajectory.params["period"]


def test_a_bad_axis_is_refused_and_a_bad_cell_names_its_field():
    with pytest.raises(ValueError, match="unknown axis"):
        rb.build_cells(["no-such-axis"])
    d = scenario_to_dict(load_scenario("circle"))
    d["link_loss"] = {"model": "bernoulli", "p": 1.5}
    with pytest.raises(ScenarioError, match="link_loss"):
        validate_scenario_dict(d)


def _rollout(err: np.ndarray, attacked: np.ndarray, spoofed: np.ndarray | None = None) -> Rollout:
    T, E, F = err.shape
    scen = dataclasses.replace(load_scenario("circle"), episode_steps=T)
    return Rollout(scen, "toy", 0, err.astype(np.float32), np.zeros((T, E), np.int64), attacked,
                   np.zeros((T + 1, E, F + 1, 3), np.float32), np.zeros((E, 1, 3), np.float32),
                   np.zeros((T, E, F), np.float32), spoofed)


def test_linked_and_jammed_errors_average_over_their_follower_steps():
    err = np.zeros((4, 1, 2))
    err[:, 0, 0] = [1.0, 1.0, 3.0, 3.0]  # follower 0: jammed on the last two steps
    err[:, 0, 1] = 2.0
    att = np.zeros((4, 1, 2), bool)
    att[2:, 0, 0] = True
    spf = np.zeros_like(att)
    spf[0, 0, 1] = True
    row = rb.cell_row(_rollout(err, att, spf), _cell("loss", 0.5))
    assert row["jammed_error"] == pytest.approx(3.0)
    assert row["linked_error"] == pytest.approx((1 + 1 + 2 * 4) / 6)
    assert row["formation_error"] == pytest.approx((1 + 1 + 3 + 3 + 8) / 8)
    assert row["attacked_fraction"] == pytest.approx(2 / 8)
    assert row["spoofed_fraction"] == pytest.approx(1 / 8)
    clean = rb.cell_row(_rollout(err, np.zeros_like(att)), _cell("loss", 0.5))
    assert clean["jammed_error"] is None and clean["spoofed_fraction"] == 0.0
    json.dumps(clean, allow_nan=False)  # no NaN where nothing was jammed


def test_a_cell_measures_what_its_attack_does():
    """Toy cases: with every follower jammed the attacked fraction is near 1, with none it
    is 0; the spoofer spoofs and leaves the flag up."""
    full = rb.evaluate_cell("displacement", _cell("dos-all", 4.0), 1, 0)
    assert full["attacked_fraction"] > 0.9 and full["jammed_error"] is not None
    clean = rb.evaluate_cell("displacement", _cell("position-noise", 0.01), 1, 0)
    assert clean["attacked_fraction"] == pytest.approx(1 / 6, abs=0.05)  # the paper's F2
    spoof = rb.evaluate_cell("displacement", _cell("spoof-bias", 1.0), 1, 0)
    assert spoof["spoofed_fraction"] > 0.5 and spoof["attacked_fraction"] == 0.0


SPREAD = [("swarm-wedge", 3), ("loss", 0.3), ("spoof-ramp", 0.2)]


def _spread_rows(**kw) -> list[dict]:
    cells = [_cell(a, v) for a, v in SPREAD]
    return rb.run_matrix(["displacement", "gat"], cells, 2, 5, progress=False, **kw)


def test_worker_processes_give_the_serial_rows():
    serial = _spread_rows(workers=1)
    assert [(r["axis"], r["controller"]) for r in serial] == [
        (a, c) for a, _ in SPREAD for c in ("displacement", "gat")]
    assert _spread_rows(workers=2) == serial


def test_ray_gives_the_serial_rows(ray_local):
    assert _spread_rows(ray=True) == _spread_rows(workers=1)


def test_cli_quick_writes_the_report(tmp_path):
    """``resform robustness --quick``, as CI runs it (every controller, every axis)."""
    out = tmp_path / "rb"
    assert main(["robustness", "--out", str(out), "--quick", "--quiet"]) == 0
    rows = json.loads((out / "robustness.json").read_text())
    controllers = {r["controller"] for r in rows}
    assert {"displacement", "distance", "angle"} <= controllers
    assert {r["axis"] for r in rows} == set(rb.AXIS_NAMES) - {"messages-cut", "neighbour-edge"}
    for r in rows:
        assert set(r) >= {"controller", "axis", "value", "scenario", "formation_error",
                          "collision_rate", "attacked_fraction", "linked_error",
                          "jammed_error"}
        assert np.isfinite(r["formation_error"]) and r["formation_error"] >= 0
    md = (out / "robustness.md").read_text()
    assert "## Hardest tested value of each axis" in md and "## dos-all" in md
    assert (out / "figures" / "robustness.png").stat().st_size > 10_000
    assert (out / "figures" / "robustness_dos-all.png").exists()


def test_cli_refuses_bad_arguments(tmp_path, capsys):
    assert main(["robustness", "--out", str(tmp_path), "--axes", "bogus"]) == 2
    assert "unknown axis" in capsys.readouterr().err
    assert main(["robustness", "--out", str(tmp_path), "--workers", "0"]) == 2
    assert main(["robustness", "--out", str(tmp_path), "--episodes", "0"]) == 2
    assert not (tmp_path / "robustness.json").exists()


def test_cli_runs_a_users_policy_under_its_own_name(tmp_path, capsys):
    """``--policy NAME=DIR``: a policy directory (here the shipped GAT's own) gives the
    shipped GAT's rows under the user's name; a bad pair is refused."""
    from resform.learning.locate import shipped_dir

    out = tmp_path / "mine"
    gat_dir = str(shipped_dir() / "gat")
    assert main(["robustness", "--out", str(out), "--axes", "loss", "--episodes", "1",
                 "--controllers", "gat", "--policy", f"mine={gat_dir}", "--quiet",
                 "--no-figures", "--workers", "1"]) == 0
    rows = json.loads((out / "robustness.json").read_text())
    mine = [r for r in rows if r["controller"] == "mine"]
    gat = [r for r in rows if r["controller"] == "gat"]
    assert len(mine) == len(gat) == 4
    for a, b in zip(mine, gat, strict=True):
        assert {k: v for k, v in a.items() if k != "controller"} == {
            k: v for k, v in b.items() if k != "controller"}
    assert main(["robustness", "--out", str(tmp_path / "x"), "--policy", "nodir"]) == 2
    assert main(["robustness", "--out", str(tmp_path / "x"), "--policy",
                 f"m={tmp_path / 'missing'}"]) == 2
    assert "NAME=DIR" in capsys.readouterr().err
