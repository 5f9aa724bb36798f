"""Replace some controllers' rows of a robustness matrix with a newer run's, and rewrite
the report (a re-shipped policy needs its own rows only, not the whole matrix again).

    .venv/bin/python scripts/robustness_merge.py docs/robustness.json \
        runs/robustness-ppo/robustness.json --out runs/robustness-merged

Every controller of the newer file replaces that controller's rows in the older one; the
two must cover the same cells at the same episodes and seed (checked). With ``--extend``
the newer file's rows are added instead (a new axis, or a new controller), each (controller,
cell) at most once and at the older file's episodes and seed (checked). With ``--cells``
only the (controller, cell) rows the newer file has are replaced, in place (a rule that
changes a few cells, e.g. one axis); each must be in the older file already, at its
episodes and seed. Writes
``robustness.json``, ``robustness.md`` (``resform.evaluation.robustness.write_markdown``)
and the figures into ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from resform.evaluation.robustness import write_figures, write_markdown
from resform.provenance import git_commit


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("old", help="the robustness.json to update")
    ap.add_argument("new", help="a robustness.json whose controllers replace the old rows")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--extend", action="store_true",
                    help="add the newer rows (new cells or controllers) instead of replacing")
    ap.add_argument("--cells", action="store_true",
                    help="replace only the (controller, cell) rows of the newer file, in place")
    args = ap.parse_args()
    old = json.loads(Path(args.old).read_text())
    new = json.loads(Path(args.new).read_text())
    cell = lambda r: (r["axis"], str(r["value"]), r["episodes"], r["seed"])  # noqa: E731
    replaced = sorted({r["controller"] for r in new})
    cells = {cell(r) for r in old}
    if args.cells:
        by_key = {(r["controller"], cell(r)): r for r in new}
        missing = sorted(set(by_key) - {(r["controller"], cell(r)) for r in old})
        if missing:
            raise SystemExit(f"{args.new}: --cells replaces rows only, and {missing[:3]} "
                             f"are not in {args.old} (same episodes and seed)")
        rows = [by_key.get((r["controller"], cell(r)), r) for r in old]
        controllers = list(dict.fromkeys(r["controller"] for r in old))
        return _write(args, rows, controllers, replaced, f"{len(by_key)} rows replaced")
    if args.extend:
        runs = {(r["episodes"], r["seed"]) for r in old + new}
        seen = {(r["controller"], cell(r)) for r in old}
        twice = [k for k in ((r["controller"], cell(r)) for r in new) if k in seen]
        if len(runs) != 1 or twice:
            raise SystemExit(f"{args.new}: --extend needs one episodes/seed for both files "
                             f"(got {sorted(runs)}) and no row already in {args.old} "
                             f"({twice[:3]})")
    else:
        for c in replaced:
            got = {cell(r) for r in new if r["controller"] == c}
            if got != cells:
                raise SystemExit(f"{args.new}: {c} covers {len(got)} cells, not the "
                                 f"{len(cells)} of {args.old} (same episodes and seed)")
    controllers = list(dict.fromkeys(r["controller"] for r in old))
    controllers += [c for c in replaced if c not in controllers]
    keep = old if args.extend else [r for r in old if r["controller"] not in replaced]
    rows = keep + new
    axes = list(dict.fromkeys(r["axis"] for r in old + new))
    rows.sort(key=lambda r: (controllers.index(r["controller"]), axes.index(r["axis"])))
    return _write(args, rows, controllers, replaced,
                  f"{', '.join(replaced)} {'added' if args.extend else 'replaced'}")


def _write(args: argparse.Namespace, rows: list[dict], controllers: list[str],
           replaced: list[str], what: str) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "robustness.json").write_text(json.dumps(rows, indent=1))
    how = "and the rows" if args.extend else "with the rows"
    header = (f"# Robustness matrix\n\n{args.old} {how} of {', '.join(replaced)} "
              f"from {args.new} (scripts/robustness_merge.py, commit {git_commit()}).")
    write_markdown(rows, controllers, out, header)
    write_figures(rows, controllers, out)
    print(f"{len(rows)} rows ({what}) -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
