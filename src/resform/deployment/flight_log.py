"""Flight logs (JSON lines) and the paper's Sim2Real figure (``resform plot-flight``).

Format: one JSON object per line, UTF-8, written and flushed as the flight goes (and
``fsync``-ed at every phase change and safety event), so a crash or a power cut keeps
everything up to the last line; a truncated last line is skipped by the reader. Floats are
rounded to 0.1 mm / 0.1 mm/s resolution; a missing or non-finite value is ``null``. All
times ``t`` are ``time.monotonic()`` seconds on the flight computer; ``mt`` is mission time
(the leader's trajectory clock, which stops while the formation is paused).

``type`` of each record:

* ``header`` (first line): ``version``, ``name``, ``started`` (ISO wall time), ``t0``,
  ``dry_run``, ``drones`` (names, leader first), ``roles``, ``rigid_bodies``,
  ``offsets_all`` (``[N, 3]``, row 0 the leader), ``attackers`` (position, range, target
  names or null for all), ``control_hz``, ``policy`` (ONNX path and metadata), ``config``
  (the raw config table).
* ``phase``: ``t``, ``phase`` (connect | preflight | takeoff | hover | mission | land |
  done).
* ``tick`` (every control tick): ``t``, ``phase``, ``mt``; per drone (lists of N, leader
  first): ``pos`` [x, y, z] (ENU m, last received), ``yaw`` (rad), ``fresh`` (the pose was
  usable this tick), ``vel`` (estimated velocity, m/s), ``cmd`` (world velocity command,
  m/s, after the limits), ``body`` (the command in the FLU body frame at the mocap
  heading, what a Tello's rc is made of: forward, left, up m/s and yaw rate rad/s; null
  when nothing was sent), ``mode`` (fly | hold | none), ``status``; per follower
  (lists of F): ``link_up`` (leader link up), ``attacked`` (jammed by a virtual attacker),
  ``err`` (formation error ``||p_i - p_1 - p*_1i||``, m); ``ref``: the leader's reference
  position (mission only).
* ``event``: a safety event, ``t``, ``kind``, ``drone`` (null: all), ``action``,
  ``detail``, ``observed_at`` (when the fault became observable).
* ``summary`` (last line of a flight that ended normally or by a handled fault): ``reason``,
  ``ticks``, ``overruns``, ``mission_time``, per-follower formation error statistics.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FlightLog", "FlightLogWriter", "plot_flight", "read_flight_log"]

LOG_VERSION = 1


def _clean(x: Any, nd: int = 4) -> Any:
    """JSON-safe: numpy -> lists, floats rounded, non-finite -> None."""
    if isinstance(x, np.ndarray):
        if x.dtype.kind == "f":
            r = np.round(x, nd)
            if np.isfinite(r).all():
                return r.tolist()
            return np.where(np.isfinite(r), r, None).tolist()
        return x.tolist()
    if isinstance(x, float | np.floating):
        f = float(x)
        return round(f, nd) if math.isfinite(f) else None
    if isinstance(x, list | tuple):
        return [_clean(v, nd) for v in x]
    if isinstance(x, dict):
        return {k: _clean(v, nd) for k, v in x.items()}
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


class FlightLogWriter:
    """Append-only JSON-lines writer; thread-safe; every record is flushed."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "x", encoding="utf-8")  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()
        self.records = 0

    def write(self, record: dict, *, sync: bool = False) -> None:
        line = json.dumps(_clean(record), separators=(",", ":"), allow_nan=False)
        with self._lock:
            if self._f.closed:
                return
            self._f.write(line + "\n")
            self._f.flush()
            if sync:
                os.fsync(self._f.fileno())
            self.records += 1

    def header(self, **fields: Any) -> None:
        self.write({"type": "header", "version": LOG_VERSION,
                    "started": _dt.datetime.now().isoformat(timespec="seconds"), **fields},
                   sync=True)

    def phase(self, t: float, phase: str) -> None:
        self.write({"type": "phase", "t": t, "phase": phase}, sync=True)

    def event(self, ev: dict) -> None:
        self.write({"type": "event", **ev}, sync=True)

    def tick(self, **fields: Any) -> None:
        self.write({"type": "tick", **fields})

    def summary(self, **fields: Any) -> None:
        self.write({"type": "summary", **fields}, sync=True)

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.flush()
                os.fsync(self._f.fileno())
                self._f.close()

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------


def _arr(rows: list, shape_tail: tuple[int, ...]) -> np.ndarray:
    """Lists of (lists of) numbers with ``None`` holes -> float array, NaN for ``None``."""
    out = np.full((len(rows), *shape_tail), np.nan)
    for k, r in enumerate(rows):
        if r is None:
            continue
        for j, v in enumerate(r[:shape_tail[0]]):
            if v is None:
                continue
            if len(shape_tail) == 1:
                out[k, j] = v
            else:
                out[k, j] = [np.nan if c is None else c for c in v[:shape_tail[1]]]
    return out


@dataclass
class FlightLog:
    """A parsed log. Arrays over T ticks: ``t``, ``mt`` ``[T]``; ``pos``, ``vel``, ``cmd``
    ``[T, N, 3]``; ``body`` ``[T, N, 4]`` (NaN where nothing was sent); ``yaw`` ``[T, N]``;
    ``fresh`` ``[T, N]`` bool; ``err`` ``[T, F]``; ``attacked``, ``link_up`` ``[T, F]`` bool;
    ``ref`` ``[T, 3]``; ``phase``, ``mode``, ``status`` lists."""

    header: dict
    t: np.ndarray
    mt: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    cmd: np.ndarray
    body: np.ndarray
    yaw: np.ndarray
    fresh: np.ndarray
    err: np.ndarray
    attacked: np.ndarray
    link_up: np.ndarray
    ref: np.ndarray
    phase: list[str]
    mode: list[list[str]]
    status: list[list[str]]
    phases: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    summary: dict | None = None
    truncated: bool = False

    @property
    def names(self) -> list[str]:
        return list(self.header.get("drones", []))

    def phase_mask(self, *phases: str) -> np.ndarray:
        return np.array([p in phases for p in self.phase], dtype=bool)

    def mission_start(self) -> float | None:
        for p in self.phases:
            if p["phase"] == "mission":
                return float(p["t"])
        return None

    def events_of(self, kind: str | None = None, drone: str | None = None) -> list[dict]:
        return [e for e in self.events if (kind is None or e["kind"] == kind)
                and (drone is None or e["drone"] == drone)]


def read_flight_log(path: str | Path) -> FlightLog:
    """Parse a JSON-lines flight log (tolerates a truncated last line)."""
    header: dict | None = None
    ticks: list[dict] = []
    phases: list[dict] = []
    events: list[dict] = []
    summary = None
    truncated = False
    with open(path, encoding="utf-8") as f:
        lines = f.read().split("\n")
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if k >= len(lines) - 2:  # the last (possibly partial) line
                truncated = True
                continue
            raise ValueError(f"{path}: line {k + 1} is not JSON") from None
        typ = rec.get("type")
        if typ == "header":
            header = rec
        elif typ == "tick":
            ticks.append(rec)
        elif typ == "phase":
            phases.append(rec)
        elif typ == "event":
            events.append(rec)
        elif typ == "summary":
            summary = rec
    if header is None:
        raise ValueError(f"{path}: not a resform flight log (no header line)")
    n = len(header["drones"])
    nf = n - 1

    def col(key: str) -> list:
        return [r.get(key) for r in ticks]

    def bools(key: str, width: int) -> np.ndarray:
        out = np.zeros((len(ticks), width), dtype=bool)
        for k, r in enumerate(col(key)):
            if r is not None:
                out[k] = [bool(v) for v in r]
        return out

    return FlightLog(
        header=header,
        t=np.array(col("t"), dtype=float),
        mt=np.array([np.nan if v is None else v for v in col("mt")], dtype=float),
        pos=_arr(col("pos"), (n, 3)), vel=_arr(col("vel"), (n, 3)),
        cmd=_arr(col("cmd"), (n, 3)), body=_arr(col("body"), (n, 4)),
        yaw=_arr(col("yaw"), (n,)), fresh=bools("fresh", n),
        err=_arr(col("err"), (nf,)), attacked=bools("attacked", nf),
        link_up=bools("link_up", nf), ref=_arr(col("ref"), (3,)),
        phase=[r.get("phase", "") for r in ticks],
        mode=[r.get("mode") or [] for r in ticks],
        status=[r.get("status") or [] for r in ticks],
        phases=phases, events=events, summary=summary, truncated=truncated)


# --------------------------------------------------------------------------------------------
# figure
# --------------------------------------------------------------------------------------------


def _intervals(mask: np.ndarray, t: np.ndarray) -> list[tuple[float, float]]:
    out = []
    start = None
    for k, m in enumerate(mask):
        if m and start is None:
            start = t[k]
        elif not m and start is not None:
            out.append((start, t[k]))
            start = None
    if start is not None:
        out.append((start, t[-1]))
    return out


def plot_flight(log: FlightLog | str | Path, out: str | Path,
                phases: Sequence[str] = ("hover", "mission", "land"),
                title: str | None = None) -> Path:
    """The Sim2Real figure: (top) the leader's x, y, z over time with its reference, (bottom)
    each follower's formation error; attack intervals shaded (per follower, its colour),
    safety events marked. Time is seconds from the start of the mission."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not isinstance(log, FlightLog):
        log = read_flight_log(log)
    sel = log.phase_mask(*phases)
    if not sel.any():
        sel = np.ones(len(log.t), dtype=bool)
    t0 = log.mission_start()
    if t0 is None:
        t0 = float(log.t[sel][0]) if sel.any() else 0.0
    t = log.t[sel] - t0
    names = log.names
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    lead = log.pos[sel, 0, :]
    for a, lab in enumerate("xyz"):
        ax1.plot(t, lead[:, a], color=colors[a], label=f"{lab}")
        ref = log.ref[sel, a]
        if np.isfinite(ref).any():
            ax1.plot(t, ref, color=colors[a], ls="--", lw=0.8, label=f"{lab} ref")
    ax1.set_ylabel("leader position (m)")
    ax1.legend(ncol=6, fontsize=8, loc="upper right")
    ax1.grid(alpha=0.3)
    any_att = log.attacked[sel].any(axis=1) if log.attacked.size else np.zeros(len(t), bool)
    for lo, hi in _intervals(any_att, t):
        ax1.axvspan(lo, hi, color="red", alpha=0.08, lw=0)
    for i in range(log.err.shape[1]):
        c = colors[(i + 3) % len(colors)]
        ax2.plot(t, log.err[sel, i], color=c, label=names[i + 1] if i + 1 < len(names)
                 else f"F{i + 2}")
        for lo, hi in _intervals(log.attacked[sel, i], t):
            ax2.axvspan(lo, hi, color=c, alpha=0.15, lw=0)
    ax2.set_ylabel("formation error (m)")
    ax2.set_xlabel("time from mission start (s)")
    ax2.grid(alpha=0.3)
    ax2.legend(ncol=len(names), fontsize=8, loc="upper right", title="shaded: under attack",
               title_fontsize=8)
    for ev in log.events:
        if ev.get("action") in ("none", "resume"):
            continue
        x = float(ev["t"]) - t0
        if t.size and t[0] <= x <= t[-1]:
            for ax in (ax1, ax2):
                ax.axvline(x, color="k", ls=":", lw=0.8)
            ax2.annotate(f"{ev['kind']}{'' if ev['drone'] is None else ' ' + ev['drone']}",
                         (x, ax2.get_ylim()[1]), fontsize=7, rotation=90, va="top",
                         ha="right")
    for p in log.phases:
        if p["phase"] in ("mission", "land"):
            x = float(p["t"]) - t0
            for ax in (ax1, ax2):
                ax.axvline(x, color="grey", lw=0.8)
    fig.suptitle(title or f"{log.header.get('name', 'flight')}"
                 f"{' (dry run)' if log.header.get('dry_run') else ''}")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
