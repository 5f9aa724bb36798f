"""Draw every parametric formation kind (``formation.shape``) at 6 and 16 followers.

    python scripts/plot_formations.py [--out docs/figures/formations.png] [--spacing 0.5]

One panel per kind and size, seen from above (x east, y north, m; the default heading, so
the followers sit at +y behind the leader). The leader is the star at the origin, the
followers are numbered in slot order (their index in ``formation.offsets``); each drone has a
disc of diameter ``spacing``, so touching discs are slots exactly ``spacing`` apart. The
6-follower grid is the paper's (``row_spacing = 1.0``), the rest use the defaults.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from resform.simulation.formations import KINDS, shape_offsets  # noqa: E402

SIZES = (6, 16)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/figures/formations.png"))
    ap.add_argument("--spacing", type=float, default=0.5)
    args = ap.parse_args()
    s = args.spacing

    fig, axes = plt.subplots(len(SIZES), len(KINDS), figsize=(3.2 * len(KINDS), 3.9 * len(SIZES)),
                             squeeze=False)
    for row, n in enumerate(SIZES):
        for col, kind in enumerate(KINDS):
            ax = axes[row][col]
            params = {"row_spacing": 1.0} if (kind, n) == ("grid", 6) else {}
            offs = shape_offsets(kind, n, s, **params)
            for x, y, _ in [(0.0, 0.0, 0.0), *offs]:
                ax.add_patch(Circle((x, y), s / 2, color="0.85", zorder=0))
            ax.plot(0.0, 0.0, marker="*", ms=14, color="tab:red", zorder=3)
            xs, ys = [o[0] for o in offs], [o[1] for o in offs]
            ax.scatter(xs, ys, s=22, color="tab:blue", zorder=2)
            for i, (x, y) in enumerate(zip(xs, ys, strict=True)):
                ax.annotate(str(i), (x, y), textcoords="offset points", xytext=(3, 3),
                            fontsize=6, color="0.25")
            extra = ", row_spacing 1.0 (the paper's)" if params else ""
            ax.set_title(f'kind = "{kind}", n = {n}\nspacing {s:g}{extra}', fontsize=9)
            # a square window around the drones: every panel the same size, each its own scale
            allx, ally = [0.0, *xs], [0.0, *ys]
            cx, cy = (min(allx) + max(allx)) / 2, (min(ally) + max(ally)) / 2
            half = max(max(allx) - min(allx), max(ally) - min(ally)) / 2 + s
            ax.set_xlim(cx - half, cx + half)
            ax.set_ylim(cy - half, cy + half)
            ax.set_aspect("equal")
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
            if row == len(SIZES) - 1:
                ax.set_xlabel("x (east), m", fontsize=8)
            if col == 0:
                ax.set_ylabel("y (north), m", fontsize=8)
    fig.suptitle("formation.shape: the leader (star) and the followers' slots, "
                 "default heading (facing -y)", fontsize=11)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
