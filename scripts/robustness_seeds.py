"""Mean and 95 % interval over training seeds, per robustness cell, beside other rows.

    .venv/bin/python scripts/robustness_seeds.py runs/rb-re/robustness.json \
        docs/robustness_pred.json --seeds s0,s1,s2,s3,s4 --against relay-keep,relay-ahead \
        --axes neighbour-edge,combined

``--seeds``: the controller names that are one training seed each of one recipe
(``resform robustness --policy s0=RUN ...``); ``--against``: rows to print beside them
(learning-free or shipped). Per cell: each seed's e_f, their mean +- the half-width of the
Student-t 95 % interval (``resform.evaluation.compare.mean_ci``, as the comparison's
tables), the largest collision rate, and for each ``--against`` row its e_f and whether
the interval lies below it, above it, or contains it. Files given later win on a
duplicate row.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from resform.evaluation.compare import mean_ci


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+", help="robustness.json files")
    ap.add_argument("--seeds", required=True, help="comma-separated controller names")
    ap.add_argument("--against", default="", help="comma-separated controller names")
    ap.add_argument("--axes", help="comma-separated axes (default: every axis the seeds have)")
    args = ap.parse_args()
    seeds, against = args.seeds.split(","), [a for a in args.against.split(",") if a]
    by: dict[tuple, dict] = {}
    for f in args.files:
        for r in json.loads(Path(f).read_text()):
            by[(r["controller"], r["axis"], str(r["value"]))] = r
    axes = args.axes.split(",") if args.axes else None
    cells = list(dict.fromkeys((a, v) for c, a, v in by
                               if c == seeds[0] and (axes is None or a in axes)))
    if not cells:
        raise SystemExit(f"no rows for {seeds[0]!r} on those axes")
    head = ["cell", *seeds, "mean +- 95 % CI", "max cr", *against]
    print("| " + " | ".join(head) + " |")
    print("|" + " --- |" * len(head))
    for a, v in cells:
        rows = [by.get((s, a, v)) for s in seeds]
        if any(r is None for r in rows):
            raise SystemExit(f"{a}={v}: a seed's row is missing")
        ef = [r["formation_error"] for r in rows]
        m = mean_ci(ef)
        lo, hi = m["mean"] - m["ci95"], m["mean"] + m["ci95"]
        cells_out = [f"{a}={v}", *(f"{e:.4f}" for e in ef),
                     f"{m['mean']:.4f} +- {m['ci95']:.4f}",
                     f"{max(r['collision_rate'] for r in rows):.4f}"]
        for c in against:
            ref = by[(c, a, v)]["formation_error"]
            where = "below" if hi < ref else "above" if lo > ref else "overlaps"
            cells_out.append(f"{ref:.4f} ({where})")
        print("| " + " | ".join(cells_out) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
