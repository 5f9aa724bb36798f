"""One robustness report (``robustness.md`` and the figures) from several robustness.json
files, e.g. ``docs/robustness.json`` (the paper's controllers and the shipped policies)
and ``docs/robustness_pred.json`` (the learning-free extras):

    .venv/bin/python scripts/robustness_report.py docs/robustness.json \
        docs/robustness_pred.json --out runs/rb-all

A (controller, cell) row found in several files is taken from the first; controllers are
reported in the order they first appear unless ``--controllers`` names the order.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from resform.evaluation.robustness import write_figures, write_markdown


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+", help="robustness.json files")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--controllers", help="comma-separated report order (default: as found)")
    args = ap.parse_args()
    rows, seen = [], set()
    for f in args.files:
        for r in json.loads(Path(f).read_text()):
            key = (r["controller"], r["axis"], str(r["value"]), r["episodes"], r["seed"])
            if key not in seen:
                seen.add(key)
                rows.append(r)
    found = list(dict.fromkeys(r["controller"] for r in rows))
    order = args.controllers.split(",") if args.controllers else found
    missing = [c for c in found if c not in order]
    if missing:
        raise SystemExit(f"--controllers leaves out {missing}")
    rows = [r for r in rows if r["controller"] in order]
    axes = list(dict.fromkeys(r["axis"] for r in rows))
    rows.sort(key=lambda r: (order.index(r["controller"]), axes.index(r["axis"])))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_markdown(rows, order, out, "# Robustness matrix\n\n" + " and ".join(args.files)
                   + " (scripts/robustness_report.py)")
    write_figures(rows, order, out)
    print(f"{len(rows)} rows, {len(order)} controllers -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
