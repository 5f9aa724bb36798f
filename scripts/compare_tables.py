"""Print the README's and docs/design.md's comparison tables from a ``compare.json``.

    .venv/bin/python scripts/compare_tables.py docs/compare.json [--cells a,b,...]
        [--variants a,b,...] [--metric formation_error|collision_rate]

One table of the missions and one of the chosen robustness cells: mean +- 95 % CI over
training seeds (a learning-free row is a point), so that no figure in the docs is typed by
hand.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from resform.evaluation.compare import _cell as cell  # compare.md's own cell format

SHORT = {"circle-no-attack": "CNA", "circle": "Circle", "z-direction": "Z",
         "x-direction": "X", "square": "Square", "figure-eight": "Fig-8",
         "lemniscate": "Lemniscate"}


def table(report: dict, family: str, keys: list[str], variants: list[str], metric: str) -> str:
    vs = report["variants"]
    head = [SHORT.get(k, k) for k in keys]
    lines = ["| variant | seeds | " + " | ".join(head) + " |",
             "| --- | --- |" + " --- |" * len(keys)]
    for v in variants:
        seeds = vs[v]["seeds"]
        n = "-" if seeds == [None] else str(len(seeds))
        lines.append(f"| {v} | {n} | " + " | ".join(
            cell(vs[v][family][k][metric]) for k in keys) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("report", help="a compare.json")
    ap.add_argument("--variants", help="comma-separated, in this order (default: all)")
    ap.add_argument("--cells", help="comma-separated robustness cells (default: all)")
    ap.add_argument("--metric", default="formation_error",
                    choices=("formation_error", "collision_rate"))
    args = ap.parse_args()
    report = json.loads(Path(args.report).read_text())
    variants = args.variants.split(",") if args.variants else list(report["variants"])
    first = report["variants"][variants[0]]
    cells = args.cells.split(",") if args.cells else list(first["robustness"])
    print(table(report, "missions", list(first["missions"]), variants, args.metric))
    print()
    print(table(report, "robustness", cells, variants, args.metric))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
