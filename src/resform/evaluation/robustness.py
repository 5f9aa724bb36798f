"""``resform robustness``: every controller against the threats and swarms off the paper's case.

The matrix varies one thing at a time from the paper's Circle mission (6-follower grid,
leader circling at r = 2 m, 1 rad/s, the ground jammer at [0, 4, -1], range 3 m, jamming
F2): the swarm (size and shape), each attack model over a range of its strength, sensing
noise, delays, the command rate limit, the leader's speed and the dynamics model; plus a
few combined cases. Every cell is a validated scenario (built as a scenario file's dict, so
it is checked like one and written into ``robustness.json``), and every controller runs
the same episodes (same seed: same spawns) on it.

Each axis lists its values from the easiest to the hardest; ``docs/robustness.md`` has the
full report and its reading. A cell's row (``robustness.json``):

* ``formation_error``, ``collision_rate``, ``attacked_fraction`` as ``resform eval``
  (``docs/metrics.md``); ``attacked`` is the leader link flag down (jammed or lost);
* ``spoofed_fraction``: follower-steps with the flag up and false leader data;
* ``linked_error`` / ``jammed_error``: the mean formation error over the follower-steps
  with the flag up / down (``None`` where there is none); a spoofed step counts as linked
  (that is what the follower believes);
* ``detection_rate`` / ``false_alarm_rate``: the spoofing flags of a ``guard-<name>``
  controller or ``relay-sensed`` (:mod:`resform.evaluation.rollout`,
  ``spoof_detection``); absent for the others.

Cells run in worker processes (``workers``) or as Ray tasks (``ray``), each with one torch
thread, so the numbers do not depend on how the work is spread (tested).
"""

from __future__ import annotations

import copy
import json
import math
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from resform.evaluation.controllers import DISPLAY, make_controller
from resform.evaluation.rollout import Rollout, run_episodes
from resform.provenance import git_commit
from resform.simulation.scenario import load_scenario, scenario_to_dict, validate_scenario_dict

BASE_MISSION = "circle"
QUICK_STEPS = 500
Value = float | int | str


@dataclass(frozen=True)
class Axis:
    """One axis of the matrix: ``apply(base_dict, value)`` -> a scenario dict, for each
    of ``values`` (easiest first); ``quick`` is the CI subset."""

    name: str
    label: str  # what the value means, with its unit (figure x label)
    values: tuple[Value, ...]
    quick: tuple[Value, ...]
    apply: Callable[[dict, Any], dict]
    note: str = ""


def _jammer(d: dict) -> dict:
    return d["attackers"][0]


def _swarm(kind: str, **params: Any) -> Callable[[dict, int], dict]:
    def apply(d: dict, n: int) -> dict:
        d["formation"] = {"shape": {"kind": kind, "n": n, "spacing": 0.5, **params}}
        d["n_max"] = min(6, n)  # the paper's buffer, or every neighbour of a small swarm
        return d
    return apply


def _dos_range(d: dict, r: float) -> dict:
    _jammer(d)["range"] = r
    return d


def _dos_all(d: dict, r: float) -> dict:
    _jammer(d).update(range=r, targets="all")
    return d


def _messages_cut(d: dict, r: float) -> dict:
    # the paper's jammer (F2), which also cuts F2's inter-follower messages: what a
    # controller that relays leader estimates between followers loses
    _jammer(d).update(range=r, jam_messages=True)
    return d


def _moving(d: dict, omega: float) -> dict:
    # The jammer circles the leader's own circle centre at 1 m, 1 m below it, jamming every
    # follower within 2 m: it sweeps over the formation at a speed set by omega.
    _jammer(d).update(range=2.0, targets="all", position=[0.0, 4.0, -1.0],
                      trajectory={"type": "circle", "radius": 1.0, "omega": omega})
    return d


def _duty(d: dict, on: float) -> dict:
    _jammer(d).update(targets="all", duty={"period": 2.0, "on": on})
    return d


def _bursts(d: dict, mean_on: float) -> dict:
    _jammer(d).update(targets="all", bursts={"mean_on": mean_on, "mean_off": 1.0})
    return d


def _loss(d: dict, p: float) -> dict:
    d["link_loss"] = {"model": "bernoulli", "p": p}
    return d


def _loss_bursty(d: dict, p_enter: float) -> dict:
    # Gilbert-Elliott: bad spells of mean length 1 / 0.05 = 20 steps (0.4 s), all lost.
    d["link_loss"] = {"model": "gilbert-elliott", "p_enter_bad": p_enter, "p_leave_bad": 0.05}
    return d


def _spoof(d: dict, bias: float) -> dict:
    # The jammer becomes a spoofer of every follower in range: constant position bias.
    j = _jammer(d)
    j.update(kind="spoof", targets="all", bias=[bias, 0.0, 0.0])
    return d


def _ramp(d: dict, rate: float) -> dict:
    _jammer(d).update(kind="spoof", targets="all", bias_rate=[rate, 0.0, 0.0])
    return d


def _replay(d: dict, delay: float) -> dict:
    _jammer(d).update(kind="spoof", targets="all", replay_delay=delay)
    return d


def _position_noise(d: dict, sigma: float) -> dict:
    d.setdefault("sensing", {})["position_noise"] = sigma
    return d


def _velocity_noise(d: dict, sigma: float) -> dict:
    d.setdefault("sensing", {})["velocity_noise"] = sigma
    return d


def _sensing_delay(d: dict, steps: int) -> dict:
    d.setdefault("sensing", {})["delay"] = steps
    return d


def _command_delay(d: dict, steps: int) -> dict:
    d.setdefault("actuation", {})["delay"] = steps
    return d


def _rate_limit(d: dict, limit: float) -> dict:
    d.setdefault("actuation", {})["rate_limit"] = limit
    return d


def _neighbour_edge(d: dict, spacing: float) -> dict:
    # The paper's Z-direction line (4 m along y in 8 s, reversing), its jammer on F2, the
    # grid's columns ``spacing`` apart. F2's one possible neighbour is F3 at ``spacing``
    # (F5 is 1 m behind it, the leader 1.1 m or more away; d_c = 0.8 m): below d_c a jammed
    # F2 keeps a relay, above it F2 is blind, at d_c it keeps it only while it holds its
    # slot to the millimetre (the paper's real flight, whose f3 sits exactly at d_c).
    d["leader"]["trajectories"] = [{"type": "line_y", "length": 4.0, "period": 8.0}]
    d["formation"] = {"offsets": [[-spacing, 1.0, 0.0], [0.0, 1.0, 0.0], [spacing, 1.0, 0.0],
                                  [-spacing, 2.0, 0.0], [0.0, 2.0, 0.0], [spacing, 2.0, 0.0]]}
    return d


def _paper_flight(d: dict) -> dict:
    # The paper's real flight (deployment/scenarios/paper_flight.toml) in simulation: its
    # 4-follower formation (f2's only neighbour, f3, at exactly d_c), its 2 m line in 8 s,
    # the jammer at the green box on f2, the fake Tello's slower velocity loop (tau 0.15 s)
    # and 5 mm of motion-capture noise.
    d.update(n_max=4, formation={"offsets": [[-0.8, 0.8, 0.0], [0.0, 0.8, 0.0],
                                             [0.8, 0.8, 0.0], [0.0, 1.6, 0.0]]})
    d["leader"].update(trajectories=[{"type": "line_y", "length": 2.0, "period": 8.0}],
                       spawn={"kind": "ball", "center": [0.0, -1.5, 1.0], "radius": 0.0})
    d["followers"] = {"spawn": {"kind": "ball", "radius": 0.05}}
    _jammer(d).update(position=[-0.738, 2.915, 0.102], range=3.0, targets=[0])
    d.setdefault("sensing", {})["position_noise"] = 0.005
    d["dynamics"]["tau"] = 0.15
    return d


def _speed(d: dict, speed: float) -> dict:
    d["leader"]["trajectories"] = [{"type": "circle", "radius": 2.0, "omega": speed / 2.0}]
    return d


def _dynamics(d: dict, model: str) -> dict:
    if model != "point-mass":
        kind, preset = model.split("-", 1)
        d["dynamics"].update(model=kind, preset=preset)
    return d


COMBINED = {
    "all-jammed+noise+delay": lambda d: _sensing_delay(_position_noise(_dos_all(d, 3.0), 0.02), 2),
    "moving+loss": lambda d: _loss(_moving(d, 0.5), 0.2),
    "spoof+jam": lambda d: _combine_spoof_and_jam(d),
    "paper-flight": _paper_flight,
    "quadrotor+all-jammed+noise": lambda d: _position_noise(
        _dos_all(_dynamics(d, "quadrotor-tello"), 3.0), 0.02),
}


def _combine_spoof_and_jam(d: dict) -> dict:
    # The paper's jammer on F2 and a second, spoofing attacker over the rear row.
    d["attackers"].append({"kind": "spoof", "position": [0.0, 6.0, -1.0], "range": 2.5,
                           "targets": "all", "bias": [0.5, 0.0, 0.0]})
    return d


def _combined(d: dict, case: str) -> dict:
    return COMBINED[case](d)


AXES: tuple[Axis, ...] = (
    Axis("swarm-grid", "followers (grid, 0.5 m)", (3, 6, 12, 25), (3, 12), _swarm("grid")),
    Axis("swarm-wedge", "followers (wedge, 0.5 m)", (3, 6, 12, 25), (12,), _swarm("wedge")),
    Axis("swarm-ring", "followers (ring, 0.5 m)", (3, 6, 12, 25), (12,), _swarm("ring")),
    Axis("dos-range", "jammer range (m), jamming F2", (1.0, 2.0, 3.0, 4.0, 6.0), (6.0,),
         _dos_range),
    Axis("dos-all", "jammer range (m), jamming every follower", (1.0, 2.0, 3.0, 4.0),
         (3.0,), _dos_all),
    # no quick value: the comparison protocol's cell set (the quick cells) stays as it was
    # when its reports were made; relay-displacement's tests fly this case
    Axis("messages-cut", "jammer range (m), jamming F2 and cutting its messages",
         (1.0, 2.0, 3.0, 4.0, 6.0), (), _messages_cut),
    # no quick value either (the comparison's cells), added with the paper-flight case
    Axis("neighbour-edge", "F2's one neighbour at this distance (m), d_c = 0.8, Z-direction line",
         (0.5, 0.7, 0.8, 0.9), (), _neighbour_edge),
    Axis("moving", "moving jammer's angular speed (rad/s), range 2 m, all", (0.25, 0.5, 1.0),
         (1.0,), _moving),
    Axis("duty", "on fraction of a 2 s duty cycle, all in range", (0.25, 0.5, 0.75, 1.0),
         (0.5,), _duty),
    Axis("bursts", "mean burst length (s), mean gap 1 s, all in range", (0.25, 0.5, 1.0, 2.0),
         (1.0,), _bursts),
    Axis("loss", "packet-loss probability per step (Bernoulli)", (0.1, 0.3, 0.5, 0.8),
         (0.5,), _loss),
    Axis("loss-bursty", "probability per step of entering a 0.4 s loss spell",
         (0.005, 0.01, 0.02, 0.05), (0.02,), _loss_bursty),
    Axis("spoof-bias", "constant position bias (m), all in range", (0.1, 0.25, 0.5, 1.0),
         (0.5,), _spoof),
    Axis("spoof-ramp", "position-bias ramp (m/s), all in range", (0.02, 0.05, 0.1, 0.2),
         (0.1,), _ramp),
    Axis("spoof-replay", "replay delay (s), all in range", (0.25, 0.5, 1.0, 2.0), (1.0,),
         _replay),
    Axis("position-noise", "position noise sigma (m)", (0.01, 0.02, 0.05, 0.1), (0.05,),
         _position_noise),
    Axis("velocity-noise", "velocity noise sigma (m/s)", (0.02, 0.05, 0.1, 0.2), (0.1,),
         _velocity_noise),
    Axis("sensing-delay", "measurement delay (steps of 20 ms)", (1, 2, 5, 10), (5,),
         _sensing_delay),
    Axis("command-delay", "command delay (steps of 20 ms)", (1, 2, 5, 10), (5,),
         _command_delay),
    Axis("rate-limit", "command rate limit (m/s^2 per axis)", (20.0, 10.0, 5.0, 2.0), (5.0,),
         _rate_limit),
    Axis("leader-speed", "leader speed (m/s) on the r = 2 m circle", (1.0, 2.0, 2.5, 3.0),
         (3.0,), _speed, "3 m/s is v_max, the followers' per-axis command limit"),
    Axis("dynamics", "dynamics model", ("point-mass", "quadrotor-tello", "quadrotor-crazyflie"),
         ("quadrotor-tello",), _dynamics),
    Axis("combined", "combined case", tuple(COMBINED), ("spoof+jam",), _combined),
)
AXIS_NAMES = tuple(a.name for a in AXES)


@dataclass(frozen=True)
class Cell:
    """One scenario of the matrix: ``scenario`` is its (validated) scenario-file dict."""

    axis: str
    value: Value
    scenario: dict

    @property
    def name(self) -> str:
        return f"{self.axis}={self.value}"


def build_cells(axes: Iterable[str] | None = None, quick: bool = False) -> list[Cell]:
    """Every cell of the chosen axes (default all), each checked by the scenario validator
    (a ``ScenarioError`` names the cell's bad field). ``quick``: each axis's ``quick``
    values and episodes of ``QUICK_STEPS`` steps (10 s) instead of 20 s."""
    chosen = list(axes) if axes is not None else list(AXIS_NAMES)
    unknown = [a for a in chosen if a not in AXIS_NAMES]
    if unknown:
        raise ValueError(f"robustness: unknown axis {unknown} (known: {', '.join(AXIS_NAMES)})")
    base = scenario_to_dict(load_scenario(BASE_MISSION))
    cells = []
    for axis in AXES:
        if axis.name not in chosen:
            continue
        for value in axis.quick if quick else axis.values:
            d = axis.apply(copy.deepcopy(base), value)
            d["name"] = f"circle[{axis.name}={value}]"
            if quick:  # 10 s: still more than one lap of the circle (2 pi s)
                d["episode_steps"] = QUICK_STEPS
            validate_scenario_dict(d, name=d["name"])  # fail before any work
            cells.append(Cell(axis.name, value, d))
    return cells


def _mean_or_none(x: np.ndarray, mask: np.ndarray) -> float | None:
    return float(x[mask].mean()) if mask.any() else None


def cell_row(roll: Rollout, cell: Cell) -> dict:
    """The ``robustness.json`` row of one rollout (metrics checked finite)."""
    summ = roll.summary()  # MetricError on a NaN / inf
    linked = ~roll.attacked
    spoofed = roll.spoofed if roll.spoofed is not None else np.zeros_like(roll.attacked)
    return {
        "controller": roll.controller, "axis": cell.axis, "value": cell.value,
        "scenario": cell.scenario["name"],
        "formation_error": summ["formation_error"], "collision_rate": summ["collision_rate"],
        "attacked_fraction": summ["attacked_fraction"],
        "spoofed_fraction": float(spoofed.mean()),
        "linked_error": _mean_or_none(roll.formation_error, linked),
        "jammed_error": _mean_or_none(roll.formation_error, roll.attacked),
        "episodes": summ["episodes"], "seed": roll.seed,
        **summ.get("spoof_detection", {}),
    }


def evaluate_cell(controller: str, cell: Cell, episodes: int, seed: int,
                  policy_dir: str | None = None) -> dict:
    """One (controller, cell) pair, with one torch thread (so any spread gives the same)."""
    import torch

    torch.set_num_threads(1)
    scen = validate_scenario_dict(cell.scenario, name=cell.scenario["name"])
    ctrl = make_controller(controller, scen, policy_dir)
    return cell_row(run_episodes(scen, ctrl, controller, episodes=episodes, seed=seed), cell)


def _evaluate_job(job: tuple) -> dict:
    return evaluate_cell(*job)


def run_matrix(controllers: Sequence[str], cells: Sequence[Cell], episodes: int, seed: int,
               workers: int = 1, ray: bool = False, policy_dirs: dict[str, str] | None = None,
               progress: bool = True) -> list[dict]:
    """Every (controller, cell) row, in the order cells x controllers.

    ``workers`` > 1 spreads the pairs over that many local processes; ``ray`` (a Ray
    connection open) over Ray tasks instead. The rows do not depend on either."""
    from tqdm import tqdm

    policy_dirs = policy_dirs or {}
    # Slow pairs first (rigid-body dynamics, big swarms), so the pool ends together.
    jobs = [(c, cell, episodes, seed, policy_dirs.get(c)) for cell in cells for c in controllers]
    order = sorted(range(len(jobs)), key=lambda i: -_cost(jobs[i][1]))
    bar = tqdm(total=len(jobs), desc="robustness", disable=not progress, unit="run")
    rows: list[dict | None] = [None] * len(jobs)
    if ray:
        from resform.ray_support import ray_map

        done = ray_map(evaluate_cell, [jobs[i] for i in order], threads=1,
                       on_done=lambda i: bar.update(1))
        for i, row in zip(order, done, strict=True):
            rows[i] = row
    elif workers > 1:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(_evaluate_job, jobs[i]): i for i in order}
            for fut in as_completed(futures):
                rows[futures[fut]] = fut.result()
                bar.update(1)
    else:
        for i in order:
            rows[i] = _evaluate_job(jobs[i])
            bar.update(1)
    bar.close()
    return [r for r in rows if r is not None]


def _cost(cell: Cell) -> float:
    d = cell.scenario
    n = d["formation"]["shape"]["n"] if "shape" in d["formation"] else len(
        d["formation"]["offsets"])
    quad = d.get("dynamics", {}).get("model") == "quadrotor"
    return (n + 1) ** 1.3 * (6.0 if quad else 1.0)


# --- reports ---------------------------------------------------------------------------

def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def write_markdown(rows: list[dict], controllers: Sequence[str], out: Path,
                   header: str) -> str:
    """``robustness.md``: a table per axis (``e_f / cr``, with linked and jammed error),
    then the headline table: each controller at its axis's hardest tested value."""
    by = {(r["axis"], str(r["value"]), r["controller"]): r for r in rows}
    axes = [a for a in AXES if any(r["axis"] == a.name for r in rows)]
    lines = [header, ""]
    lines += ["## Hardest tested value of each axis", "",
              "formation error e_f (m), mean over followers, steps and episodes.", "",
              "| axis | value | " + " | ".join(DISPLAY.get(c, c) for c in controllers) + " |",
              "| --- | --- |" + " --- |" * len(controllers)]
    for a in axes:
        vals = [v for v in a.values if any(k[:2] == (a.name, str(v)) for k in by)]
        hard = vals[-1]
        cells = [_fmt(by.get((a.name, str(hard), c), {}).get("formation_error"))
                 for c in controllers]
        lines.append(f"| {a.name} | {hard} | " + " | ".join(cells) + " |")
    for a in axes:
        lines += ["", f"## {a.name}: {a.label}", ""]
        if a.note:
            lines += [a.note, ""]
        lines += ["Each cell: e_f / collision rate; then the error over linked / jammed "
                  "follower-steps.", "",
                  "| value | attacked | spoofed | " + " | ".join(
                      DISPLAY.get(c, c) for c in controllers) + " |",
                  "| --- | --- | --- |" + " --- |" * len(controllers)]
        for v in a.values:
            row = [by.get((a.name, str(v), c)) for c in controllers]
            if not any(row):
                continue
            first = next(r for r in row if r)
            cells = ["-" if r is None else
                     f"{r['formation_error']:.3f} / {r['collision_rate']:.3f}<br>"
                     f"{_fmt(r['linked_error'])} / {_fmt(r['jammed_error'])}" for r in row]
            lines.append(f"| {v} | {first['attacked_fraction']:.2f} | "
                         f"{first['spoofed_fraction']:.2f} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    (out / "robustness.md").write_text(text)
    return text


def write_figures(rows: list[dict], controllers: Sequence[str], out: Path) -> list[Path]:
    """One panel per axis, formation error against strength, one line per controller
    (bars for the categorical axes): ``figures/robustness.png`` and one file per axis."""
    from resform.evaluation.figures import _new_figure, _save

    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    axes = [a for a in AXES if any(r["axis"] == a.name for r in rows)]
    made = []
    cols = 4
    grid = _new_figure((4.0 * cols, 3.0 * math.ceil(len(axes) / cols)))
    panels = grid.subplots(math.ceil(len(axes) / cols), cols, squeeze=False).ravel()
    for k, a in enumerate(axes):
        single = _new_figure((5.0, 3.4))
        for ax in (panels[k], single.add_subplot()):
            _plot_axis(ax, a, rows, controllers)
        made.append(_save(single, figdir / f"robustness_{a.name}.png"))
    for ax in panels[len(axes):]:
        ax.set_visible(False)
    panels[0].legend(fontsize=7)
    grid.tight_layout()
    made.append(_save(grid, figdir / "robustness.png"))
    return made


def _plot_axis(ax, a: Axis, rows: list[dict], controllers: Sequence[str]) -> None:
    vals = [v for v in a.values if any(r["axis"] == a.name and r["value"] == v for r in rows)]
    numeric = all(isinstance(v, int | float) for v in vals)
    width = 0.8 / max(len(controllers), 1)
    for j, c in enumerate(controllers):
        ys = [next((r["formation_error"] for r in rows if r["axis"] == a.name
                    and r["value"] == v and r["controller"] == c), np.nan) for v in vals]
        if numeric:
            ax.plot(vals, ys, marker="o", ms=3, label=DISPLAY.get(c, c))
        else:
            ax.bar(np.arange(len(vals)) + (j - (len(controllers) - 1) / 2) * width, ys, width,
                   label=DISPLAY.get(c, c))
    if not numeric:
        ax.set_xticks(np.arange(len(vals)), [str(v) for v in vals], rotation=15, fontsize=6)
    ax.set_yscale("log")
    ax.set_xlabel(a.label, fontsize=7)
    ax.set_ylabel("formation error (m)", fontsize=7)
    ax.set_title(a.name, fontsize=8)
    ax.tick_params(labelsize=6)
    ax.grid(alpha=0.3, which="both")


def robustness(out: Path, controllers: Sequence[str], axes: Iterable[str] | None = None,
               quick: bool = False, episodes: int | None = None, seed: int = 0,
               workers: int | None = None, ray: bool = False, figures: bool = True,
               progress: bool = True, command: str = "",
               policy_dirs: dict[str, str] | None = None) -> list[dict]:
    """Run the matrix and write ``robustness.json``, ``robustness.md`` and the figures.

    ``episodes`` defaults to 10 (4 with ``quick``); ``workers`` to the CPU count;
    ``policy_dirs`` maps a controller name to a user's run or estimator directory."""
    t0 = time.perf_counter()
    cells = build_cells(axes, quick)
    episodes = episodes or (4 if quick else 10)
    workers = workers or (os.cpu_count() or 1)
    rows = run_matrix(controllers, cells, episodes, seed, workers=workers, ray=ray,
                      policy_dirs=policy_dirs, progress=progress)
    out.mkdir(parents=True, exist_ok=True)
    (out / "robustness.json").write_text(json.dumps(rows, indent=1))
    wall = time.perf_counter() - t0
    header = (f"# Robustness matrix\n\nBase: the paper's Circle mission; one axis at a time. "
              f"{len(cells)} cells x {len(controllers)} controllers, {episodes} episodes each, "
              f"seed {seed}{' (--quick)' if quick else ''}; commit {git_commit()}; "
              f"{wall:.0f} s.\n\nCommand: `{command or 'resform robustness'}`")
    write_markdown(rows, controllers, out, header)
    if figures:
        write_figures(rows, controllers, out)
    return rows
