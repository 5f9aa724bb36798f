"""Issue 14's figures for one controller, computed from robustness and compare reports
(no figure typed by hand), each marked met or not.

    .venv/bin/python scripts/issue14_figures.py docs/robustness_pred.json \
        docs/robustness.json --controller gat-dr --compare docs/compare.json --variant gat-dr

From the robustness rows (seed 0, 10 episodes per cell):
1. whole-swarm jamming: ``dos-all=3.0`` (the paper's Circle, the jammer on every follower
   in range) at most 2x ``dos-range=3.0`` (the paper's Circle, its one jammed follower);
2. linked precision: ``linked_error`` within 1.5x of the displacement law's in every cell
   where both are defined;
3. any swarm: every ``swarm-*`` cell (3-25 followers, grid / wedge / ring, the paper's
   jammer) within 1.5x of ``swarm-grid=6`` (the paper's 6-follower Circle);
4. the lowest e_f among the controllers with cr <= 0.005, in every cell (within ``TIE`` =
   0.1 mm of the lowest counts: a tie, printed apart from the cells it is lower in).
From the compare report (mean over the variant's seeds, evaluation seed 1000):
5. at most 0.05 m on each of the seven missions.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

CR_BAR = 0.005
TIE = 1e-4  # m: closer than this to the lowest counts as the lowest (a tie)


def _rows(files: list[str]) -> dict[tuple, dict]:
    by: dict[tuple, dict] = {}
    for f in files:
        for r in json.loads(Path(f).read_text()):
            by[(r["controller"], r["axis"], str(r["value"]))] = r
    return by


def _mark(ok: bool) -> str:
    return "met" if ok else "NOT met"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+", help="robustness.json files (later ones win)")
    ap.add_argument("--controller", required=True)
    ap.add_argument("--compare", help="a compare.json with the controller's variant")
    ap.add_argument("--variant", help="its variant name in --compare")
    args = ap.parse_args()
    by = _rows(args.files)
    c = args.controller
    cells = sorted({(a, v) for (k, a, v) in by if k == c})
    if not cells:
        raise SystemExit(f"no rows for controller {c!r}")
    ef = {cell: by[(c, *cell)]["formation_error"] for cell in cells}

    one, allj = ef[("dos-range", "3.0")], ef[("dos-all", "3.0")]
    print(f"1. whole swarm jammed: {allj:.3f} / single follower {one:.3f} = "
          f"{allj / one:.2f}x (bar 2x): {_mark(allj <= 2 * one)}")

    worst, n_ok, n = 0.0, 0, 0
    for cell in cells:
        mine, law = by[(c, *cell)].get("linked_error"), by.get(("displacement", *cell), {})
        law_le = law.get("linked_error")
        if mine is None or law_le is None:
            continue
        n += 1
        ratio = mine / max(law_le, 1e-9)
        n_ok += ratio <= 1.5
        if ratio > worst:
            worst, worst_cell = ratio, cell
    print(f"2. linked error within 1.5x of displacement's: {n_ok} of {n} cells; worst "
          f"{worst:.1f}x at {worst_cell[0]}={worst_cell[1]}: {_mark(n_ok == n)}")

    base = ef[("swarm-grid", "6")]
    swarm = {cell: ef[cell] / base for cell in cells if cell[0].startswith("swarm-")}
    bad = {k: r for k, r in swarm.items() if r > 1.5}
    top = max(swarm, key=swarm.get)
    print(f"3. any swarm within 1.5x of its 6-follower Circle ({base:.3f}): "
          f"{len(swarm) - len(bad)} of {len(swarm)} cells; worst {swarm[top]:.2f}x at "
          f"{top[0]}={top[1]}: {_mark(not bad)}")

    controllers = sorted({k for (k, _, _) in by})
    strict = tied = 0
    for cell in cells:
        mine = by[(c, *cell)]
        if mine["collision_rate"] > CR_BAR:
            continue
        others = [by[(k, *cell)]["formation_error"] for k in controllers
                  if k != c and (k, *cell) in by and by[(k, *cell)]["collision_rate"] <= CR_BAR]
        best = min(others, default=float("inf"))
        strict += mine["formation_error"] < best - TIE
        tied += abs(mine["formation_error"] - best) <= TIE
    print(f"4. lowest e_f among cr <= {CR_BAR} (of {', '.join(controllers)}): {strict + tied} "
          f"of {len(cells)} cells lowest or within {TIE * 1e3:.1f} mm of the lowest ({strict} "
          f"lower by more, {tied} within): {_mark(strict + tied == len(cells))}")

    if args.compare:
        rep = json.loads(Path(args.compare).read_text())["variants"][args.variant or c]
        missions = rep["missions"]
        means = {m: v["formation_error"]["mean"] for m, v in missions.items()}
        print(f"5. the seven missions (mean over seeds {rep.get('seeds')}): "
              + ", ".join(f"{m} {x:.3f}" for m, x in means.items())
              + f"; max {max(means.values()):.3f} (bar 0.05): "
              + _mark(max(means.values()) <= 0.05))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
