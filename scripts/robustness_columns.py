"""Print a robustness table from one or more ``robustness.json`` files, side by side.

    .venv/bin/python scripts/robustness_columns.py docs/robustness_pred.json \
        docs/robustness.json --controllers pred-displacement,displacement,nbr-displacement,gat

Each axis's hardest tested value (its last in the matrix's order), e_f / cr per
controller (rows of the same controller and cell must agree across files), then how
many of the cells each controller has the lowest e_f in, and the lowest e_f among those
with cr <= 0.005 (issue 14's bar): no figure in the docs is typed by hand. A tie (within
``--tie`` m, default 1 um: float rounding between two runs of the same arithmetic) counts
for the first column listed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from resform.evaluation.robustness import AXES

CR_BAR = 0.005


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+", help="robustness.json files")
    ap.add_argument("--controllers", required=True, help="comma-separated, in column order")
    ap.add_argument("--tie", type=float, default=1e-6,
                    help="m: e_f this close to the lowest is a tie, counted for the first "
                         "column listed (default 1e-6)")
    args = ap.parse_args()
    cols = args.controllers.split(",")
    by: dict[tuple, dict] = {}
    for f in args.files:
        for r in json.loads(Path(f).read_text()):
            key = (r["controller"], r["axis"], str(r["value"]))
            if r["controller"] not in cols:
                continue
            if key in by and abs(by[key]["formation_error"] - r["formation_error"]) > 1e-9:
                raise SystemExit(f"{key}: the files disagree")
            by[key] = r
    cells = list(dict.fromkeys((a, v) for c, a, v in by if c == cols[0]))
    order = {a.name: [str(v) for v in a.values] for a in AXES}  # the matrix's order
    cells.sort(key=lambda cell: (list(order).index(cell[0]), order[cell[0]].index(cell[1])))
    axes = list(dict.fromkeys(a for a, _ in cells))
    print("| axis | value | " + " | ".join(cols) + " |")
    print("| --- | --- |" + " --- |" * len(cols))
    for a in axes:
        hard = [v for x, v in cells if x == a][-1]
        print(f"| {a} | {hard} | " + " | ".join(
            f"{by[(c, a, hard)]['formation_error']:.3f} / {by[(c, a, hard)]['collision_rate']:.3f}"
            for c in cols) + " |")
    def first_lowest(ef: dict[str, float]) -> str:
        best = min(ef.values())
        return next(c for c in ef if ef[c] <= best + args.tie)

    lowest = dict.fromkeys(cols, 0)
    safe = dict.fromkeys([*cols, "none"], 0)
    for a, v in cells:
        ef = {c: by[(c, a, v)]["formation_error"] for c in cols}
        lowest[first_lowest(ef)] += 1
        ok = {c: e for c, e in ef.items() if by[(c, a, v)]["collision_rate"] <= CR_BAR}
        safe[first_lowest(ok) if ok else "none"] += 1
    print(f"\n{len(cells)} cells. Lowest e_f: " + ", ".join(f"{c} {n}" for c, n in lowest.items()))
    print(f"Lowest e_f among cr <= {CR_BAR}: " + ", ".join(f"{c} {n}" for c, n in safe.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
