"""The paper's Table II: every controller on the seven missions, ours beside the paper's.

Writes ``table.md`` (the paper's layout; each cell ``e_f / cr``, the paper's value below in
brackets), ``table.csv`` (one row per mission x controller) and ``table.json`` (every
summary of :meth:`Rollout.summary`, plus the paper's values), and the figures.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable
from importlib import resources
from pathlib import Path

from tqdm import tqdm

from resform.evaluation.controllers import DISPLAY, make_controller
from resform.evaluation.rollout import Rollout, run_episodes
from resform.simulation.scenario import BUILTIN_MISSIONS, load_scenario

MISSION_DISPLAY = {
    "circle-no-attack": "CircleNoAttack", "circle": "Circle", "z-direction": "Z-direction",
    "x-direction": "X-direction", "square": "Square", "figure-eight": "Figure-eight",
    "lemniscate": "Lemniscate",
}


def paper_table() -> dict:
    """The paper's reported (e_f, cr) per mission and controller."""
    text = resources.files("resform.evaluation").joinpath("paper_table.json").read_text()
    return json.loads(text)


def evaluate_pair(controller: str, mission: str, episodes: int, seed: int,
                  policy_dir: Path | None = None) -> Rollout:
    """One cell of the grid: ``controller``'s episodes on ``mission`` (checked metrics), with
    one torch thread, as ``compare`` and ``robustness`` evaluate, so that a pair gives the
    same numbers however the pairs are spread over processes (the batches are 10 episodes:
    a second thread buys nothing measurable, ``docs/design.md``). The caller's thread count
    is restored after."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        scen = load_scenario(mission)
        ctrl = make_controller(controller, scen, policy_dir)
        roll = run_episodes(scen, ctrl, controller, episodes=episodes, seed=seed)
    finally:
        torch.set_num_threads(threads)
    roll.summary()  # MetricError now, on a NaN/inf metric, not after the grid
    return roll


def evaluate_grid(controllers: Iterable[str], missions: Iterable[str] = BUILTIN_MISSIONS,
                  episodes: int = 10, seed: int = 0, policy_dirs: dict[str, Path] | None = None,
                  progress: bool = True, ray: bool = False) -> dict[str, dict[str, Rollout]]:
    """``rollouts[mission][controller]`` for every pair (same seed: same spawns for all).

    With ``ray`` (a Ray connection open, ``resform.ray_support.ray_session``) every pair is
    a Ray task running :func:`evaluate_pair`, which runs on one torch thread either way, so
    the rollouts are bitwise those of the local run.
    """
    controllers, missions = list(controllers), list(missions)
    policy_dirs = policy_dirs or {}
    jobs = [(c, m, episodes, seed, policy_dirs.get(c)) for m in missions for c in controllers]
    bar = tqdm(total=len(jobs), desc="table", disable=not progress, unit="run")
    if ray:
        from resform.ray_support import ray_map

        done = ray_map(evaluate_pair, jobs, on_done=lambda i: bar.update(1))
    else:
        done = []
        for job in jobs:
            bar.set_postfix_str(f"{job[1]} / {job[0]}")
            done.append(evaluate_pair(*job))
            bar.update(1)
    bar.close()
    rollouts: dict[str, dict[str, Rollout]] = {m: {} for m in missions}
    for (c, m, *_), roll in zip(jobs, done, strict=True):
        rollouts[m][c] = roll
    return rollouts


def write_table(rollouts: dict[str, dict[str, Rollout]], out: Path,
                seed_stats: dict[str, dict] | None = None) -> str:
    """Write table.md / table.csv / table.json into ``out``; return the markdown.

    ``seed_stats``: controller -> its policy's ``seed_mean_ci95`` (shipped ``meta.json``,
    written by ``resform compare``): the mean and 95 % interval of e_f over the variant's
    training seeds at the protocol's evaluation seed, shown beside the shipped value.

    Raises:
        MetricError: a metric is NaN or infinite (before anything is written).
    """
    paper = paper_table()["missions"]
    missions = list(rollouts)
    controllers = list(next(iter(rollouts.values())))
    summ = {m: {c: rollouts[m][c].summary() for c in controllers} for m in missions}
    out.mkdir(parents=True, exist_ok=True)

    head = "| Mission | " + " | ".join(DISPLAY.get(c, c) for c in controllers) + " |"
    lines = [
        "Formation error e_f (m) / collision rate cr, ours (resform simulator, "
        f"{summ[missions[0]][controllers[0]]['episodes']} episodes, seed "
        f"{summ[missions[0]][controllers[0]]['seed']}); the paper's Table II value in brackets. "
        "Lower is better; **bold** is the lowest e_f of the row.",
        "",
        head,
        "|" + "---|" * (len(controllers) + 1),
    ]
    for m in missions:
        best = min(controllers, key=lambda c: summ[m][c]["formation_error"])
        cells = []
        for c in controllers:
            s = summ[m][c]
            ef = f"{s['formation_error']:.4f}"
            if c == best:
                ef = f"**{ef}**"
            cell = f"{ef} / {s['collision_rate']:.4f}"
            p = paper.get(m, {}).get(c)
            if p is not None:
                cell += f" ({p[0]:.4f} / {p[1]:.4f})"
            st = (seed_stats or {}).get(c, {}).get("missions", {}).get(m)
            if st is not None:
                ef_s = st["formation_error"]
                cell += (f" [{ef_s['n']} seeds: {ef_s['mean']:.4f}"
                         + (f" +- {ef_s['ci95']:.4f}" if ef_s["ci95"] is not None else "")
                         + "]")
            cells.append(cell)
        lines.append(f"| {MISSION_DISPLAY.get(m, m)} | " + " | ".join(cells) + " |")
    lines.append("")
    if seed_stats:
        lines.append("In square brackets: the mean +- 95 % CI of e_f over the training seeds "
                     "of the policy's variant, at evaluation seed(s) " + ", ".join(sorted(
                         {str(v["evaluation_seed"]) for v in seed_stats.values()}))
                     + " (resform compare; the shipped weights are the seed the validation "
                     "set picked).")
        lines.append("")
    lines.append("Attacked fraction of follower-steps per mission: " + ", ".join(
        f"{MISSION_DISPLAY.get(m, m)} {summ[m][controllers[0]]['attacked_fraction']:.3f}"
        for m in missions) + " (first column's controller).")
    md = "\n".join(lines) + "\n"
    (out / "table.md").write_text(md)

    with (out / "table.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["mission", "controller", "formation_error", "collision_rate",
                    "attacked_fraction", "episodes", "paper_formation_error",
                    "paper_collision_rate"])
        for m in missions:
            for c in controllers:
                s = summ[m][c]
                p = paper.get(m, {}).get(c, [None, None])
                w.writerow([m, c, f"{s['formation_error']:.6f}", f"{s['collision_rate']:.6f}",
                            f"{s['attacked_fraction']:.6f}", s["episodes"], p[0], p[1]])
    (out / "table.json").write_text(json.dumps(
        {"results": summ, "paper": paper, "seed_stats": seed_stats or {}}, indent=1))
    return md


def write_figures(rollouts: dict[str, dict[str, Rollout]], out: Path,
                  animate: bool = True) -> list[Path]:
    """The paper's evaluation figures from the table's rollouts (those available)."""
    from resform.evaluation import figures

    out.mkdir(parents=True, exist_ok=True)
    made: list[Path] = []
    names = {"circle-no-attack": "no attack", "circle": "under DoS attack"}
    for m, label in names.items():
        if m in rollouts:
            made.append(figures.plot_error_over_time(
                {DISPLAY.get(c, c): r for c, r in rollouts[m].items()},
                out / f"formation_error_{m}.png",
                f"Formation error, Circle {label}"))
    controllers = list(next(iter(rollouts.values())))
    best = "gat" if "gat" in controllers else "displacement"
    made.append(figures.plot_error_per_mission(
        {MISSION_DISPLAY.get(m, m): rollouts[m][best] for m in rollouts},
        out / f"formation_error_per_mission_{best}.png",
        f"Formation error of {DISPLAY.get(best, best)} per mission"))
    if "circle" in rollouts:
        for c in controllers:
            made.append(figures.plot_trajectories_3d(
                rollouts["circle"][c], out / f"trajectories_circle_{c}.png",
                f"{DISPLAY.get(c, c)}, Circle under DoS attack"))
    if "circle-no-attack" in rollouts and best in rollouts["circle-no-attack"]:
        made.append(figures.plot_trajectories_3d(
            rollouts["circle-no-attack"][best], out / f"trajectories_circle-no-attack_{best}.png",
            f"{DISPLAY.get(best, best)}, Circle without attack"))
    if animate and "circle" in rollouts:
        made.append(figures.animate_episode(rollouts["circle"][best],
                                            out / f"replay_circle_{best}.gif"))
    return made
