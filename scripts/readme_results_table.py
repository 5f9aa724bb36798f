"""Print the README's results table from ``resform reproduce``'s ``table.json``.

    .venv/bin/python scripts/readme_results_table.py out/reproduce/table.json

e_f (m) per mission and controller, the paper's value in brackets for the paper's six
controllers, the lowest e_f of each row (at three decimals) in bold: the README's table is
this script's output, never typed by hand.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

MISSIONS = {"circle-no-attack": "CircleNoAttack", "circle": "Circle",
            "z-direction": "Z-direction", "x-direction": "X-direction", "square": "Square",
            "figure-eight": "Figure-eight", "lemniscate": "Lemniscate"}
COLUMNS = {"distance": "Distance", "displacement": "Displacement", "angle": "Angle",
           "ppo": "PPO (no attention)", "sac": "SAC", "gat": "GAT",
           "est-displacement": "est-displacement", "nbr-displacement": "nbr-displacement"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("table", help="table.json of resform reproduce or resform table")
    args = ap.parse_args()
    t = json.loads(Path(args.table).read_text())
    res, paper = t["results"], t["paper"]
    cols = [c for c in COLUMNS if all(c in res[m] for m in res)]
    print("| Mission | " + " | ".join(COLUMNS[c] for c in cols) + " |")
    print("|---|" + "---|" * len(cols))
    for m, name in MISSIONS.items():
        if m not in res:
            continue
        ef = {c: f"{res[m][c]['formation_error']:.3f}" for c in cols}
        best = min(ef.values(), key=float)
        cells = []
        for c in cols:
            v = f"**{ef[c]}**" if ef[c] == best else ef[c]
            if c in paper.get(m, {}):
                v += f" ({paper[m][c][0]:.3f})"
            cells.append(v)
        print(f"| {name} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
