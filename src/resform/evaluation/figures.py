"""Figures of recorded episodes (:class:`~resform.evaluation.rollout.Rollout`): the paper's
formation-error plots, 3D trajectories, an animated replay and training reward curves.

Everything renders off-screen with the Agg backend (PNG for the plots, GIF or a
self-contained HTML page for the animation); no window is ever opened and no pyplot
state is touched (figures are plain :class:`matplotlib.figure.Figure` objects).

Conventions: ENU world frame (x east, y north, z up), metres, seconds. Step ``t`` of a
rollout (``formation_error[t]``, ``attacked[t]``) ends at time ``(t + 1) dt``; frame ``k``
of ``positions`` is at time ``k dt`` (frame 0 is the spawn).
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Patch  # noqa: E402

from resform.evaluation.rollout import Rollout  # noqa: E402

__all__ = [
    "animate_episode",
    "attack_intervals",
    "plot_error_over_time",
    "plot_error_per_mission",
    "plot_reward_curves",
    "plot_trajectories_3d",
]

DPI = 120
ATTACK_COLOR = "#d62728"
ATTACK_SHADE = "#f4a6a6"

PathLike = str | os.PathLike


# --------------------------------------------------------------------------- helpers


def _new_figure(figsize: tuple[float, float], dpi: float = DPI) -> Figure:
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: PathLike, dpi: int = DPI) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return out


def _follower_colors(n: int) -> list:
    """Distinct colours for followers, never the attack red (tab10 minus red, then tab20)."""
    base = [c for i, c in enumerate(matplotlib.colormaps["tab10"].colors) if i != 3]
    if n > len(base):
        base = list(matplotlib.colormaps["tab20"].colors)
    return [base[i % len(base)] for i in range(n)]


def _targeted(rollout: Rollout) -> np.ndarray:
    """Bool ``[F]``: followers targeted by at least one attacker."""
    F = rollout.attacked.shape[2]
    mask = np.zeros(F, bool)
    for a in rollout.scenario.attackers:
        if a.targets is None:
            mask[:] = True
        else:
            mask[list(a.targets)] = True
    return mask


def attack_intervals(rollout: Rollout, episode: int = 0) -> list[tuple[float, float]]:
    """Time intervals ``[(t0, t1), ...]`` (s) during which any targeted follower of
    ``episode`` had its leader link jammed (step ``t`` covers ``[t dt, (t + 1) dt]``)."""
    on = rollout.attacked[:, episode][:, _targeted(rollout)].any(axis=1)
    if not on.any():
        return []
    d = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    dt = rollout.dt
    return [(s * dt, e * dt) for s, e in zip(starts, ends, strict=True)]


def _error_stats(rollout: Rollout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time ``[T]`` (s) and mean / std over episodes of the follower-mean error ``[T]``."""
    per_ep = rollout.formation_error.mean(axis=2)  # [T, E]
    t = (np.arange(per_ep.shape[0]) + 1) * rollout.dt
    return t, per_ep.mean(axis=1), per_ep.std(axis=1)


def _error_lines(ax, rollouts: dict[str, Rollout]) -> list:
    colors = _follower_colors(len(rollouts))
    handles = []
    for (name, r), c in zip(rollouts.items(), colors, strict=True):
        t, m, s = _error_stats(r)
        E = r.formation_error.shape[1]
        (h,) = ax.plot(t, m, color=c, lw=1.6,
                       label=f"{name} (mean ± std, {E} ep.)" if E > 1 else name)
        if E > 1:
            ax.fill_between(t, m - s, m + s, color=c, alpha=0.2, lw=0)
        handles.append(h)
    return handles


def _finish_error_axes(ax, title: str, t_max: float) -> None:
    ax.set_xlabel("time (s)")
    ax.set_ylabel("formation error, mean over followers (m)")
    ax.set_title(title)
    ax.set_xlim(0.0, t_max)
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)


# --------------------------------------------------------------------------- error plots


def plot_error_over_time(rollouts: dict[str, Rollout], path: PathLike, title: str) -> Path:
    """Formation error (mean over followers) vs time, one line per controller.

    Each line is the mean over the rollout's episodes with a shaded +-std band. The time
    intervals in which a targeted follower of episode 0 of the *first* rollout is jammed
    are shaded light red ("DoS on (ep. 0)"), if any attack occurs. The paper's figure
    "formation error for various controllers" (no attack / under DoS).

    Args:
        rollouts: controller name -> its rollout (same mission, same seed for a fair
            comparison; insertion order sets the legend order).
        path: output PNG path (parent folders are created).
        title: the figure title.

    Returns:
        The written path.
    """
    if not rollouts:
        raise ValueError("plot_error_over_time: no rollouts given")
    fig = _new_figure((8.0, 4.2))
    ax = fig.add_subplot()
    first_name, first = next(iter(rollouts.items()))
    handles = []
    spans = attack_intervals(first, 0)
    for t0, t1 in spans:
        ax.axvspan(t0, t1, color=ATTACK_SHADE, alpha=0.45, lw=0, zorder=0)
    handles += _error_lines(ax, rollouts)
    if spans:
        label = "DoS on (ep. 0)" if len(rollouts) == 1 else f"DoS on (ep. 0, {first_name})"
        handles.append(Patch(color=ATTACK_SHADE, alpha=0.45, label=label))
    t_max = max(r.formation_error.shape[0] * r.dt for r in rollouts.values())
    _finish_error_axes(ax, title, t_max)
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    return _save(fig, path)


def plot_error_per_mission(rollouts: dict[str, Rollout], path: PathLike, title: str) -> Path:
    """Formation error (mean over followers) vs time of one controller, one line per mission.

    Each line is the mean over episodes with a +-std band. Because every mission has its
    own attack times, the jammed intervals of episode 0 are drawn in a thin timeline panel
    below the plot (one row per attacked mission, in the mission's colour) instead of a
    full shading. The
    paper's figure "formation error of GAT per mission".

    Args:
        rollouts: mission name -> the controller's rollout on that mission.
        path: output PNG path.
        title: the figure title.

    Returns:
        The written path.
    """
    if not rollouts:
        raise ValueError("plot_error_per_mission: no rollouts given")
    spans = {name: attack_intervals(r, 0) for name, r in rollouts.items()}
    attacked = [name for name in rollouts if spans[name]]
    colors = dict(zip(rollouts, _follower_colors(len(rollouts)), strict=True))
    t_max = max(r.formation_error.shape[0] * r.dt for r in rollouts.values())
    fig = _new_figure((8.0, 4.2 + (0.22 * len(attacked) + 0.35 if attacked else 0.0)))
    fig.set_layout_engine("constrained")
    if attacked:
        gs = fig.add_gridspec(2, 1, height_ratios=[4.0, 0.22 * len(attacked) + 0.2])
        ax = fig.add_subplot(gs[0])
        ax_d = fig.add_subplot(gs[1], sharex=ax)
    else:
        ax = fig.add_subplot()
    handles = _error_lines(ax, rollouts)
    _finish_error_axes(ax, title, t_max)
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9)
    if attacked:
        ax.set_xlabel("")
        ax.tick_params(labelbottom=False)
        for row, name in enumerate(reversed(attacked)):
            ax_d.broken_barh([(t0, t1 - t0) for t0, t1 in spans[name]], (row + 0.15, 0.7),
                             facecolors=colors[name], lw=0)
        ax_d.set_yticks(np.arange(len(attacked)) + 0.5, list(reversed(attacked)), fontsize=7)
        ax_d.set_ylim(0, len(attacked))
        ax_d.set_xlabel("time (s)")
        ax_d.set_title("DoS on (ep. 0): a targeted follower's leader link jammed", fontsize=8,
                       loc="left")
        ax_d.grid(True, axis="x", alpha=0.3)
        ax_d.set_xlim(0.0, t_max)
    return _save(fig, path)


# --------------------------------------------------------------------------- 3D trajectories


def plot_trajectories_3d(rollout: Rollout, path: PathLike, title: str,
                         episode: int = 0) -> Path:
    """3D trajectories of one episode: leader (thick black), followers F2..F{N} (coloured),
    start (circle) and end (square) markers, the jammed stretches of each follower (red
    dots) and each attacker's jamming sphere (radius ``attacker.range`` around its
    position in that episode, translucent wireframe; only the half above the jammer
    unless a drone flew below it). Equal metres on every axis. The paper's
    figure "trajectory of formation in circle".

    Args:
        rollout: the recorded episodes.
        path: output PNG path.
        title: the figure title.
        episode: which episode to draw.

    Returns:
        The written path.
    """
    pos = rollout.positions[:, episode]  # [T+1, N, 3]
    N = pos.shape[1]
    att = rollout.attacked[:, episode]  # [T, F]
    fig = _new_figure((7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    colors = _follower_colors(N - 1)

    ax.plot(*pos[:, 0].T, color="black", lw=2.6, label="leader", zorder=5)
    for i in range(1, N):
        ax.plot(*pos[:, i].T, color=colors[i - 1], lw=1.1, label=f"F{i + 1}")
        jam = att[:, i - 1]
        if jam.any():
            p = pos[1:, i][jam]
            ax.plot(*p[::3].T, ls="none", marker=".", ms=2.5, color=ATTACK_COLOR)
    marker_c = np.array([to_rgba(c) for c in ["black", *colors]])
    ax.scatter(*pos[0].T, marker="o", s=28, c=marker_c, edgecolors="k", depthshade=False)
    ax.scatter(*pos[-1].T, marker="s", s=28, c=marker_c, edgecolors="k", depthshade=False)

    pts = [pos.reshape(-1, 3)]
    z_min = float(pos[..., 2].min())
    for a_idx, a in enumerate(rollout.scenario.attackers):
        c = rollout.attacker_pos[episode, a_idx]
        # a ground jammer: draw only the half above it unless a drone flew below it
        v_max = np.pi if z_min < c[2] else np.pi / 2
        u, v = np.mgrid[0:2 * np.pi:25j, 0:v_max:(13j if v_max > 2 else 7j)]
        sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)])
        xs, ys, zs = (c[:, None, None] + a.range * sphere)
        ax.plot_wireframe(xs, ys, zs, color=ATTACK_COLOR, alpha=0.2, lw=0.5)
        ax.scatter(*c, marker="X", s=60, color=ATTACK_COLOR, depthshade=False)
        pts.append(np.stack([xs.ravel(), ys.ravel(), zs.ravel()], axis=1))

    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Line2D([], [], ls="none", marker="o", color="grey", mec="k", label="start"),
        Line2D([], [], ls="none", marker="s", color="grey", mec="k", label="end"),
    ]
    if att.any():
        handles.append(Line2D([], [], ls="none", marker=".", color=ATTACK_COLOR,
                              label="leader link jammed"))
    if rollout.scenario.attackers:
        handles.append(Line2D([], [], ls="-", marker="X", color=ATTACK_COLOR, alpha=0.6,
                              label="jammer + range"))

    # equal metres on every axis: limits = data box (at least 1 m), box shaped like it
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2 * 1.03, 0.5)
    ax.set_xlim(mid[0] - half[0], mid[0] + half[0])
    ax.set_ylim(mid[1] - half[1], mid[1] + half[1])
    ax.set_zlim(mid[2] - half[2], mid[2] + half[2])
    ax.set_box_aspect(tuple(half / half.max()), zoom=0.95)
    ax.set_xlabel("x, east (m)")
    ax.set_ylabel("y, north (m)")
    ax.set_zlabel("z, up (m)")
    ax.set_title(title)
    ax.legend(handles=handles, loc="upper left", fontsize=7, ncol=2, framealpha=0.9)
    fig.tight_layout()
    return _save(fig, path)


# --------------------------------------------------------------------------- animation


def animate_episode(rollout: Rollout, path: PathLike, episode: int = 0, fps: int = 25,
                    stride: int = 4) -> Path:
    """An animated replay of one episode, as a GIF (``.gif``) or a self-contained HTML
    page with play controls (``.html``).

    Left: top view (x-y): the leader (black), followers (coloured dots, red with a red
    ring while their leader link is jammed) with short trails, their desired slots
    (hollow squares at leader position + offset), the leader's whole path (faint) and
    each attacker's jamming circle in the flight plane (radius
    ``sqrt(range^2 - dz^2)``, ``dz`` = mean flight height - attacker height). Right: the
    formation error over time with a moving cursor and the jammed intervals shaded.

    Args:
        rollout: the recorded episodes.
        path: output path ending in ``.gif`` or ``.html``.
        episode: which episode to replay.
        fps: frames per second of the replay.
        stride: draw every ``stride``-th recorded frame (the replay runs at
            ``fps * stride * dt`` times real time).

    The static parts are drawn once and only the moving artists per frame (blitting);
    the GIF is written with Pillow (what ``matplotlib.animation.PillowWriter`` does, minus
    its full redraw per frame), the HTML page inlines the frames as PNG with a small JS
    player (play/pause, step, slider, speed, loop; space and arrow keys).

    Returns:
        The written path.
    """
    out = Path(path)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".html", ".htm"):
        raise ValueError(f"animate_episode: path must end in .gif or .html, got {out.name!r}")
    if stride < 1 or fps < 1:
        raise ValueError("animate_episode: stride and fps must be >= 1")
    scen = rollout.scenario
    pos = rollout.positions[:, episode]  # [T+1, N, 3]
    att = rollout.attacked[:, episode]  # [T, F]
    T1, N = pos.shape[0], pos.shape[1]
    F = N - 1
    dt = rollout.dt
    offsets = np.asarray(scen.offsets, dtype=float)  # [F, 3]
    slots = pos[:, :1, :2] + offsets[None, :, :2]  # [T+1, F, 2]
    colors = _follower_colors(F)
    frames = list(range(0, T1, stride))
    if frames[-1] != T1 - 1:
        frames.append(T1 - 1)
    trail = max(1, int(round(1.0 / dt)))  # ~1 s trails

    fig = _new_figure((9.0, 4.6), dpi=80)
    ax = fig.add_axes((0.065, 0.2, 0.40, 0.72))
    ax_e = fig.add_axes((0.565, 0.2, 0.42, 0.72))

    # static: leader path, jamming circles, limits
    xy = [pos[..., :2].reshape(-1, 2), slots.reshape(-1, 2)]
    ax.plot(pos[:, 0, 0], pos[:, 0, 1], color="0.75", lw=0.8, zorder=1)
    z_flight = float(pos[..., 2].mean())
    for a_idx, a in enumerate(scen.attackers):
        c = rollout.attacker_pos[episode, a_idx]
        dz = z_flight - float(c[2])
        if a.range ** 2 > dz ** 2:
            rad = float(np.sqrt(a.range ** 2 - dz ** 2))
            ax.add_patch(Circle((c[0], c[1]), rad, facecolor=ATTACK_SHADE, alpha=0.25,
                                edgecolor=ATTACK_COLOR, ls="--", lw=1.0, zorder=0))
            xy.append(np.array([[c[0] - rad, c[1] - rad], [c[0] + rad, c[1] + rad]]))
        ax.plot(c[0], c[1], marker="X", ms=8, color=ATTACK_COLOR, ls="none", zorder=2)
    allxy = np.concatenate(xy)
    lo, hi = allxy.min(axis=0), allxy.max(axis=0)
    mid, half = (lo + hi) / 2, max((hi - lo).max() / 2, 0.5) * 1.05
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x, east (m)", fontsize=8)
    ax.set_ylabel("y, north (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, alpha=0.25)
    ax.set_title(f"{scen.name} · {rollout.controller} · ep. {episode}", fontsize=9)

    # dynamic artists, top view
    trails = [ax.plot([], [], color="black" if i == 0 else colors[i - 1], lw=0.8,
                      alpha=0.6, zorder=3)[0] for i in range(N)]
    slot_sc = ax.scatter(slots[0, :, 0], slots[0, :, 1], marker="s", s=30,
                         facecolors="none", edgecolors=colors, lw=0.9, zorder=4)
    fol_sc = ax.scatter(pos[0, 1:, 0], pos[0, 1:, 1], s=26, c=colors, edgecolors="k",
                        lw=0.5, zorder=5)
    lead_sc = ax.scatter(pos[0, :1, 0], pos[0, :1, 1], s=60, c="black", marker="*",
                         zorder=6)
    labels = [ax.text(0, 0, f"F{i + 2}", fontsize=6, zorder=7) for i in range(F)]
    time_txt = ax.text(0.02, 0.97, "", transform=ax.transAxes, fontsize=8, va="top",
                       bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.85))
    fig.legend(handles=[
        Line2D([], [], ls="none", marker="*", color="black", ms=8, label="leader"),
        Line2D([], [], ls="none", marker="o", color=colors[0], mec="k", label="follower"),
        Line2D([], [], ls="none", marker="s", mfc="none", mec="0.3", label="desired slot"),
        Line2D([], [], ls="none", marker="o", color=ATTACK_COLOR, mec=ATTACK_COLOR,
               label="link jammed"),
        Patch(facecolor=ATTACK_SHADE, edgecolor=ATTACK_COLOR, ls="--", alpha=0.5,
              label="jamming range"),
        Line2D([], [], color="black", lw=1.5, label="mean error"),
        Patch(facecolor=ATTACK_SHADE, alpha=0.45, label="DoS on (any target)"),
    ], loc="lower center", ncol=7, fontsize=7, frameon=False, bbox_to_anchor=(0.5, 0.0))

    # error panel
    err = rollout.formation_error[:, episode]  # [T, F]
    t = (np.arange(err.shape[0]) + 1) * dt
    for t0, t1 in attack_intervals(rollout, episode):
        ax_e.axvspan(t0, t1, color=ATTACK_SHADE, alpha=0.45, lw=0)
    for i in range(F):
        ax_e.plot(t, err[:, i], color=colors[i], lw=0.6, alpha=0.7)
    ax_e.plot(t, err.mean(axis=1), color="black", lw=1.5)
    ax_e.set_xlim(0, T1 * dt)
    ax_e.set_ylim(0, max(float(err.max()) * 1.05, 1e-3))
    ax_e.set_xlabel("time (s)", fontsize=8)
    ax_e.set_ylabel("formation error (m)", fontsize=8)
    ax_e.tick_params(labelsize=7)
    ax_e.grid(True, alpha=0.25)
    ax_e.set_title("formation error (black: mean; colours: per follower)",
                   fontsize=8)
    cursor = ax_e.axvline(0.0, color="0.2", lw=1.0)

    base_face = np.array([to_rgba(c) for c in colors])
    base_edge = np.tile(to_rgba("k"), (F, 1))
    red = np.array(to_rgba(ATTACK_COLOR))

    def update(k: int) -> list:
        p = pos[k]
        jam = att[max(k - 1, 0)]  # step k-1 ends at frame k; frame 0 shows step 0
        fol_sc.set_offsets(p[1:, :2])
        face, edge = base_face.copy(), base_edge.copy()
        face[jam], edge[jam] = red, red
        fol_sc.set_facecolors(face)
        fol_sc.set_edgecolors(edge)
        fol_sc.set_sizes(np.where(jam, 55.0, 26.0))
        lead_sc.set_offsets(p[:1, :2])
        slot_sc.set_offsets(slots[k])
        k0 = max(0, k - trail)
        for i, ln in enumerate(trails):
            ln.set_data(pos[k0:k + 1, i, 0], pos[k0:k + 1, i, 1])
        for i, txt in enumerate(labels):
            txt.set_position((p[i + 1, 0] + 0.06, p[i + 1, 1] + 0.06))
        n_jam = int(jam.sum())
        time_txt.set_text(f"t = {k * dt:5.2f} s" + (f"   jammed: {n_jam}" if n_jam else ""))
        cursor.set_xdata([k * dt, k * dt])
        return [fol_sc, lead_sc, slot_sc, time_txt, cursor, *trails, *labels]

    dynamic = [fol_sc, lead_sc, slot_sc, time_txt, cursor, *trails, *labels]
    images = _render_blitted(fig, dynamic, update, frames)
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        images[0].save(out, save_all=True, append_images=images[1:],
                       duration=int(round(1000.0 / fps)), loop=0, disposal=1)
    else:
        title = f"{scen.name} - {rollout.controller} - episode {episode}"
        out.write_text(_html_player(images, [k * dt for k in frames], fps, title),
                       encoding="utf-8")
    return out


def _render_blitted(fig: Figure, dynamic: list, update, frames: list[int]) -> list:
    """Render ``frames`` by drawing the static figure once and, per frame, only the
    ``dynamic`` artists over a restored background (about 10x faster than matplotlib's
    animation writers, which redraw the whole figure, twice, for every frame).

    Returns:
        One RGB ``PIL.Image`` per frame.
    """
    from PIL import Image

    for a in dynamic:
        a.set_animated(True)
    canvas = fig.canvas
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    images = []
    for k in frames:
        canvas.restore_region(background)
        update(k)
        for a in dynamic:
            fig.draw_artist(a)
        buf = np.asarray(canvas.buffer_rgba())
        images.append(Image.fromarray(buf[..., :3].copy(), mode="RGB"))
    return images


def _html_player(images: list, times: list[float], fps: int, title: str) -> str:
    """A self-contained HTML page (frames inlined as base64 PNG) with play/pause, step,
    a scrub slider, speed and loop controls; the page is the package's
    ``evaluation/templates/replay_player.html`` with its ``__TITLE__``, ``__FRAMES__``,
    ``__TIMES__`` and ``__FPS__`` filled in."""
    import base64
    import html
    import io
    import json
    from importlib import resources

    player = (resources.files("resform.evaluation") / "templates" / "replay_player.html"
              ).read_text(encoding="utf-8")
    encoded = []
    for im in images:
        bio = io.BytesIO()
        im.quantize(colors=256, method=2).save(bio, format="PNG")  # 2 = fast octree
        encoded.append(base64.b64encode(bio.getvalue()).decode("ascii"))
    return (player.replace("__TITLE__", html.escape(title))
            .replace("__FRAMES__", json.dumps(encoded))
            .replace("__TIMES__", json.dumps([round(t, 4) for t in times]))
            .replace("__FPS__", str(int(fps))))


# --------------------------------------------------------------------------- reward curves


def plot_reward_curves(curves: dict[str, list[tuple[np.ndarray, np.ndarray]]],
                       path: PathLike, title: str, *, grid_points: int = 200,
                       smooth: int = 1) -> Path:
    """Training reward curves: mean +- std across seeds, one line per algorithm.

    Every seed's ``(steps, mean_reward)`` curve is linearly interpolated onto a common grid
    of ``grid_points`` steps spanning all seeds of the algorithm; at each grid step only the
    seeds whose own step range covers it are averaged (no extrapolation), so seeds of
    different lengths are handled honestly.

    Args:
        curves: algorithm name -> list (one per training seed) of ``(steps, mean_reward)``
            1D arrays of equal length (steps increasing).
        path: output PNG path.
        title: the figure title.
        grid_points: size of the common step grid.
        smooth: width of a centred moving average applied to each seed's curve before
            interpolation (1 = none).

    Returns:
        The written path.
    """
    fig = _new_figure((8.0, 4.2))
    ax = fig.add_subplot()
    colors = _follower_colors(len(curves))
    drawn = 0
    for (name, runs), c in zip(curves.items(), colors, strict=True):
        runs = [(np.asarray(s, float).ravel(), np.asarray(r, float).ravel()) for s, r in runs]
        runs = [(s, r) for s, r in runs if s.size > 0]
        if not runs:
            continue
        for s, r in runs:
            if s.shape != r.shape:
                raise ValueError(f"plot_reward_curves: {name}: steps and rewards differ in "
                                 f"length ({s.size} vs {r.size})")
        lo = min(float(s.min()) for s, _ in runs)
        hi = max(float(s.max()) for s, _ in runs)
        grid = np.linspace(lo, hi, grid_points) if hi > lo else np.array([lo])
        ys = np.full((len(runs), grid.size), np.nan)
        for k, (s, r) in enumerate(runs):
            order = np.argsort(s, kind="stable")
            s, r = s[order], r[order]
            if smooth > 1 and r.size >= smooth:
                pad = np.pad(r, (smooth // 2, smooth - 1 - smooth // 2), mode="edge")
                r = np.convolve(pad, np.ones(smooth) / smooth, mode="valid")
            inside = (grid >= s[0]) & (grid <= s[-1])
            ys[k, inside] = np.interp(grid[inside], s, r)
        n = (~np.isnan(ys)).sum(axis=0)
        m = np.nanmean(ys, axis=0)
        sd = np.nanstd(ys, axis=0)
        ax.plot(grid, m, color=c, lw=1.6, label=f"{name} ({len(runs)} seed"
                f"{'s' if len(runs) != 1 else ''})")
        if len(runs) > 1:
            ax.fill_between(grid, m - sd, m + sd, where=n > 1, color=c, alpha=0.2, lw=0)
        drawn += 1
    if drawn == 0:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
    lo, _ = ax.get_ylim()
    if lo < -50:
        # returns span orders of magnitude (early random policies fly far off): symlog keeps
        # the converged part readable
        ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("agent-steps")
    ax.set_ylabel("mean episode return (last finished episode)")
    ax.set_title(title)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4), useMathText=True)
    ax.grid(True, alpha=0.3)
    if drawn:
        ax.legend(loc="lower right", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    return _save(fig, path)
