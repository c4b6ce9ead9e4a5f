"""The paper's figure set (Section 10, Figs 9-18) from a RunLog, as PNGs, plus a GIF.

Thin I/O shell over tools.metrics: the numbers come from the metric helpers, this module only
draws. Figures are built on `matplotlib.figure.Figure` with the Agg canvas (no pyplot global
state), so several runs can be plotted from one process.

| file                     | paper   | content                                                |
|--------------------------|---------|--------------------------------------------------------|
| trajectories.png         | Fig 9   | x-y paths; robots as triangles oriented by theta, star  |
| distances.png            | Fig 11  | d_it with R_t; R_ij with L                              |
| estimation_errors.png    | Figs 12, 14 | x_j - x_i and x_t - x_i, estimate and error        |
| escape_force.png         | Fig 13  | F_t components, robot's estimate F_hat_t^i, error       |
| speeds.png               | Fig 15  | robot centre speeds, target speed                       |
| torques.png              | Fig 16  | applied tau2 (driving), tau1 (steering) with +-limits   |
| steering_body_angle.png  | Fig 18  | Phi and theta in degrees                                |

Time series are drawn at most MAX_PLOT_POINTS samples per line (uniform stride, last sample
kept); the metrics use every sample. Robots are labelled by their ids, as the command line, the
logs, the JSON summary and membership_events number them ("robot 0" is slot 0).

Legends sit outside the axes (right of each panel, or one figure legend for many robots), so
they never cover data. An error panel whose first seconds (the estimators' start-up transient)
would squash the steady error into a thin band gets y-limits from the CLIP_PERCENTILES of its
samples after CLIP_FROM_S, and its title says so.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from tools.metrics import (  # noqa: E402
    PHI,
    THETA,
    X,
    X_DOT,
    XT,
    XT_DOT,
    Y,
    Y_DOT,
    YT,
    YT_DOT,
    pairwise_distances,
    present_mask,
    robot_target_distance,
)
from tools.runlog import RunLog  # noqa: E402

MAX_PLOT_POINTS = 4000  # samples per drawn line
MAX_GIF_FRAMES = 300
SNAPSHOT_EVERY_S = 20.0  # s, triangles on the trajectory plot
MAX_SNAPSHOTS = 13  # widen the snapshot spacing (multiples of 20 s) beyond this many
LEGEND_PER_PANEL_MAX = 8  # more entries than this -> one figure legend (right) for all panels
LEGEND_ROOM_IN = 1.6  # in, extra figure width for per-panel legends right of the axes
CLIP_FROM_S = 5.0  # s, error panels: y-limits from the samples after this (start-up transient)
CLIP_PERCENTILES = (1.0, 99.0)  # of those samples
CLIP_PAD = 0.25  # share of the percentile span added above and below
CLIP_WHEN = 1.5  # clip only when the full data span exceeds the clipped span this many times
PAIRS_DRAWN_MAX = 15  # more robot pairs than this -> min/max envelope instead of lines
DPI = 110
TARGET_STYLE = {"color": "black"}

FIGURE_NAMES = (
    "trajectories.png",
    "distances.png",
    "estimation_errors.png",
    "escape_force.png",
    "speeds.png",
    "torques.png",
    "steering_body_angle.png",
)

__all__ = ["FIGURE_NAMES", "animate", "figures", "write_figures"]


# ----------------------------------------------------------------------------- helpers


def _new_figure(nrows: int = 1, ncols: int = 1, *, figsize=(8.0, 6.0), sharex=True):
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return fig, axes


def _width(base_in: float, n_entries: int) -> float:
    """Figure width with room for the legends right of the axes."""
    return base_in + (LEGEND_ROOM_IN if n_entries <= LEGEND_PER_PANEL_MAX else 2.5)


def _display_index(k: int, max_points: int = MAX_PLOT_POINTS) -> np.ndarray:
    """Tick indices to draw: uniform stride, at most ~max_points, always including the last."""
    if k == 0:
        return np.zeros(0, dtype=int)
    stride = max(1, math.ceil(k / max_points))
    idx = np.arange(0, k, stride)
    if idx[-1] != k - 1:
        idx = np.append(idx, k - 1)
    return idx


def _robot_colors(n: int) -> np.ndarray:
    """(n, 4) RGBA, one per slot, stable across figures."""
    if n <= 10:
        return matplotlib.colormaps["tab10"](np.arange(n))
    if n <= 20:
        return matplotlib.colormaps["tab20"](np.arange(n))
    return matplotlib.colormaps["turbo"](np.linspace(0.05, 0.95, n))


def _present_slots(log: RunLog) -> list[int]:
    return [int(i) for i in np.flatnonzero(present_mask(log.robots).any(axis=0))]


def _label(i: int) -> str:
    """A robot's name in every figure: its id, as the CLI, logs and JSON number robots."""
    return f"robot {i}"


def _panel_legend(ax) -> None:
    """The legend of one panel, right of its axes (never over the data)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
                  fontsize="small")


def _legends(fig: Figure, axes, n_entries: int) -> None:
    """Per-panel legends right of the axes for few entries, one figure legend for many."""
    if n_entries == 0:
        return
    if n_entries <= LEGEND_PER_PANEL_MAX:
        for ax in np.ravel(axes):
            _panel_legend(ax)
        return
    seen: dict[str, object] = {}
    for ax in np.ravel(axes):
        for handle, label in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(label, handle)
    ncol = max(1, math.ceil(len(seen) / 16))
    fig.legend(list(seen.values()), list(seen.keys()), loc="outside right upper", fontsize=6,
               ncol=ncol)


def _note(ax, text: str) -> None:
    """Centred message in an empty panel (single robot, no estimate, ...)."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=14,
            color="0.4")


def _clip_transient(ax, t: np.ndarray, *series: np.ndarray) -> str:
    """y-limits of an error panel without its start-up transient.

    t: (K',) s; each series (K',), as drawn. When the full span of the finite samples exceeds
    CLIP_WHEN times the CLIP_PERCENTILES span (padded by CLIP_PAD) of the samples at
    t >= t[0] + CLIP_FROM_S, sets those limits and returns the note for the title; else
    leaves the axis alone and returns "".
    """
    if t.size == 0 or not series:
        return ""
    values = np.concatenate([np.asarray(s, dtype=float).ravel() for s in series])
    times = np.tile(np.asarray(t, dtype=float), len(series))
    finite = np.isfinite(values)
    late = finite & (times >= t[0] + CLIP_FROM_S)
    if not late.any():
        return ""
    lo, hi = (float(v) for v in np.percentile(values[late], CLIP_PERCENTILES))
    pad = CLIP_PAD * (hi - lo) if hi > lo else max(abs(hi), 1e-9)
    lo, hi = lo - pad, hi + pad
    full = values[finite]
    if float(full.max() - full.min()) <= CLIP_WHEN * (hi - lo):
        return ""
    ax.set_ylim(lo, hi)
    p0, p1 = CLIP_PERCENTILES
    return f"y clipped to the {p0:g}-{p1:g} % range of t >= {CLIP_FROM_S:g} s"


def _clipped_title(ax, title: str, note: str) -> None:
    ax.set_title(f"{title}\n({note})" if note else title)


def _per_robot_series(ax, t, values, slots, colors) -> None:
    """values: (K', N) already at display ticks; one line per slot in `slots`."""
    for i in slots:
        ax.plot(t, values[:, i], color=colors[i], lw=1.0, label=_label(i))


def _wrapped_degrees(angle_rad: np.ndarray) -> np.ndarray:
    """Angle in degrees wrapped to (-180, 180], NaN at wrap jumps so lines do not cross."""
    deg = np.degrees(np.asarray(angle_rad, dtype=float))
    deg = 180.0 - np.mod(180.0 - deg, 360.0)
    with np.errstate(invalid="ignore"):
        jump = np.abs(np.diff(deg, axis=0)) > 180.0
    deg[1:][jump] = np.nan
    return deg


def _triangles(xy: np.ndarray, theta: np.ndarray, length_m: float) -> np.ndarray:
    """Car glyphs. xy: (M, 2), theta: (M,) -> (M, 3, 2) vertices, nose along theta."""
    body = np.array([[0.6, 0.0], [-0.4, 0.35], [-0.4, -0.35]]) * length_m  # (3, 2)
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    vx = c * body[None, :, 0] - s * body[None, :, 1]
    vy = s * body[None, :, 0] + c * body[None, :, 1]
    return np.stack([vx, vy], axis=-1) + xy[:, None, :]


def _snapshot_ticks(t: np.ndarray) -> tuple[np.ndarray, float]:
    """(tick indices, spacing s): every ~20 s from t[0] (wider for long runs) plus the last."""
    if t.size == 0:
        return np.zeros(0, dtype=int), SNAPSHOT_EVERY_S
    span = float(t[-1] - t[0])
    every = SNAPSHOT_EVERY_S * max(1, math.ceil(span / (SNAPSHOT_EVERY_S * (MAX_SNAPSHOTS - 1))))
    instants = t[0] + every * np.arange(int(span // every) + 1)
    idx = np.unique(np.clip(np.searchsorted(t, instants), 0, t.size - 1))
    return np.unique(np.append(idx, t.size - 1)), every


def _extent(log: RunLog) -> tuple[float, float, float, float]:
    xs = np.concatenate([log.robots[..., X].ravel(), log.target[:, XT]])
    ys = np.concatenate([log.robots[..., Y].ravel(), log.target[:, YT]])
    xs, ys = xs[np.isfinite(xs)], ys[np.isfinite(ys)]
    if xs.size == 0:
        return -1.0, 1.0, -1.0, 1.0
    return float(xs.min()), float(xs.max()), float(ys.min()), float(ys.max())


def _glyph_length(log: RunLog) -> float:
    x0, x1, y0, y1 = _extent(log)
    return max(float(log.L), 0.03 * max(x1 - x0, y1 - y0))


def _pair_envelope(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-tick (min, max) of R_ij over present pairs. xy: (K', N, 2) -> two (K',)."""
    lo = np.full(xy.shape[0], np.nan)
    hi = np.full(xy.shape[0], np.nan)
    step = max(1, (1 << 20) // max(1, xy.shape[1] ** 2))
    for s in range(0, xy.shape[0], step):
        d = pairwise_distances(xy[s : s + step]).reshape(min(step, xy.shape[0] - s), -1)
        any_pair = np.isfinite(d).any(axis=1)
        lo[s : s + step][any_pair] = np.nanmin(d[any_pair], axis=1)
        hi[s : s + step][any_pair] = np.nanmax(d[any_pair], axis=1)
    return lo, hi


# ----------------------------------------------------------------------------- figures


def _fig_trajectories(log: RunLog) -> Figure:
    n = log.n_slots
    colors = _robot_colors(n)
    slots = _present_slots(log)
    fig, axes = _new_figure(figsize=(_width(8.0, len(slots) + 2), 7.0), sharex=False)
    ax = axes[0, 0]
    idx = _display_index(log.t.size)
    for i in slots:
        ax.plot(log.robots[idx, i, X], log.robots[idx, i, Y], color=colors[i], lw=1.0,
                label=_label(i))
    ax.plot(log.target[idx, XT], log.target[idx, YT], lw=1.2, label="target", **TARGET_STYLE)

    snaps, every = _snapshot_ticks(log.t)
    length = _glyph_length(log)
    present = present_mask(log.robots)
    verts, faces = [], []
    for k in snaps:
        rows = np.flatnonzero(present[k] & np.isfinite(log.robots[k, :, THETA]))
        if rows.size:
            xy = log.robots[k, rows][:, [X, Y]]
            verts.append(_triangles(xy, log.robots[k, rows, THETA], length))
            faces.append(colors[rows])
    if verts:
        ax.add_collection(PolyCollection(np.concatenate(verts), facecolors=np.concatenate(faces),
                                         edgecolors="black", linewidths=0.5, zorder=3))
    ax.scatter(log.target[snaps, XT], log.target[snaps, YT], marker="*", s=160, c="gold",
               edgecolors="black", linewidths=0.7, zorder=4, label="target (snapshots)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    end = f"{log.t[-1]:.1f}" if log.t.size else "-"
    ax.set_title(f"Trajectories ({log.scenario or 'run'})\n"
                 f"robots (triangles) and target (star) every {every:g} s and at t = {end} s",
                 fontsize="medium")
    _legends(fig, axes, len(slots) + 2)
    return fig


def _fig_distances(log: RunLog) -> Figure:
    n = log.n_slots
    colors = _robot_colors(n)
    slots = _present_slots(log)
    fig, axes = _new_figure(2, 1, figsize=(_width(8.0, len(slots) + 1), 6.0))
    ax_t, ax_r = axes[0, 0], axes[1, 0]
    idx = _display_index(log.t.size)
    t = log.t[idx]
    d_it = robot_target_distance(log.robots[idx], log.target[idx])
    _per_robot_series(ax_t, t, d_it, slots, colors)
    ax_t.axhline(log.R_t, color="black", ls="--", lw=1.0, label=f"R_t = {log.R_t:g} m")
    ax_t.set_ylabel("robot-target distance (m)")
    ax_t.set_title("(a) Distances between the robots and the target")

    xy = log.robots[idx][..., [X, Y]]
    if len(slots) < 2:
        _note(ax_r, "single robot")
    elif len(slots) * (len(slots) - 1) // 2 <= PAIRS_DRAWN_MAX:
        pair_colors = _robot_colors(len(slots) * (len(slots) - 1) // 2)
        c = 0
        for a, i in enumerate(slots):
            for j in slots[a + 1 :]:
                r_ij = np.hypot(xy[:, j, 0] - xy[:, i, 0], xy[:, j, 1] - xy[:, i, 1])
                ax_r.plot(t, r_ij, color=pair_colors[c], lw=1.0, label=f"robots {i}-{j}")
                c += 1
    else:
        lo, hi = _pair_envelope(xy)
        ax_r.fill_between(t, lo, hi, color="C0", alpha=0.25, label="all pairs (min-max)")
        ax_r.plot(t, lo, color="C0", lw=1.0, label="closest pair")
    if len(slots) >= 2:
        ax_r.axhline(log.L, color="black", ls="--", lw=1.0, label=f"L = {log.L:g} m")
    ax_r.set_ylabel("robot-robot distance (m)")
    ax_r.set_xlabel("time (s)")
    ax_r.set_title("(b) Distances between robots")
    if len(slots) <= LEGEND_PER_PANEL_MAX:
        _legends(fig, axes, 1)
    else:  # robots in the figure legend, pair/limit entries beside (b)
        _legends(fig, [ax_t], len(slots) + 1)
        _panel_legend(ax_r)
    return fig


def _fig_estimation_errors(log: RunLog) -> Figure:
    fig, axes = _new_figure(2, 2, figsize=(11.0, 6.5))  # legends beside (a), (c)
    slots = _present_slots(log)
    idx = _display_index(log.t.size)
    t = log.t[idx]
    (ax_rr, ax_rr_err), (ax_rt, ax_rt_err) = axes
    note_rr = note_rt = ""
    if len(slots) < 2:
        _note(ax_rr, "single robot")
        _note(ax_rr_err, "single robot")
        ax_rr.set_title("(a) Relative position x between two robots")
    else:
        i, j = slots[0], slots[1]
        true_x = log.robots[idx, j, X] - log.robots[idx, i, X]
        est_x = log.est_rel[idx, i, j, 0]
        ax_rr.plot(t, true_x, color="C0", lw=1.2, label=f"true x_{j} - x_{i}")
        ax_rr.plot(t, est_x, color="C1", lw=1.0, ls="--", label=f"robot {i}'s estimate")
        ax_rr_err.plot(t, est_x - true_x, color="C3", lw=0.8)
        note_rr = _clip_transient(ax_rr_err, t, est_x - true_x)
        ax_rr.set_title(f"(a) Relative position x of robot {j} seen by robot {i}")
        if not np.isfinite(est_x).any():
            _note(ax_rr_err, "no estimate")
    _clipped_title(ax_rr_err, "(b) Its estimation error", note_rr)
    ax_rr.set_ylabel("x (m)")
    ax_rr_err.set_ylabel("estimate - true (m)")

    if not slots:
        _note(ax_rt, "no robot")
        _note(ax_rt_err, "no robot")
        ax_rt.set_title("(c) Relative position x of the target seen by a robot")
    else:
        i = slots[0]
        true_x = log.target[idx, XT] - log.robots[idx, i, X]
        est_x = log.est_target[idx, i, 0]
        ax_rt.plot(t, true_x, color="C0", lw=1.2, label=f"true x_t - x_{i}")
        ax_rt.plot(t, est_x, color="C1", lw=1.0, ls="--", label=f"robot {i}'s estimate")
        ax_rt_err.plot(t, est_x - true_x, color="C3", lw=0.8)
        note_rt = _clip_transient(ax_rt_err, t, est_x - true_x)
        ax_rt.set_title(f"(c) Relative position x of the target seen by robot {i}")
        if not np.isfinite(est_x).any():
            _note(ax_rt_err, "no estimate")
    _clipped_title(ax_rt_err, "(d) Its estimation error", note_rt)
    ax_rt.set_ylabel("x (m)")
    ax_rt_err.set_ylabel("estimate - true (m)")
    for ax in axes[1]:
        ax.set_xlabel("time (s)")
    fig.suptitle("Relative positions and their estimation errors (Figs 12, 14)")
    _legends(fig, axes, 1)
    return fig


def _fig_escape_force(log: RunLog) -> Figure:
    fig, axes = _new_figure(2, 1, figsize=(8.0 + LEGEND_ROOM_IN, 6.0))
    ax_f, ax_e = axes[0, 0], axes[1, 0]
    slots = _present_slots(log)
    idx = _display_index(log.t.size)
    t = log.t[idx]
    force = log.force[idx]
    ax_f.plot(t, np.hypot(force[:, 0], force[:, 1]), color="0.5", lw=1.0, label="|F_t|")
    ax_f.plot(t, force[:, 0], color="C0", lw=1.2, label="F_t,x true")
    ax_f.plot(t, force[:, 1], color="C1", lw=1.2, label="F_t,y true")
    note_f = note_e = ""
    if slots:
        i = slots[0]
        est = log.est_force[idx, i]
        ax_f.plot(t, est[:, 0], color="C0", lw=0.9, ls="--", label=f"F_t,x robot {i}'s est.")
        ax_f.plot(t, est[:, 1], color="C1", lw=0.9, ls="--", label=f"F_t,y robot {i}'s est.")
        note_f = _clip_transient(ax_f, t, np.hypot(force[:, 0], force[:, 1]), force[:, 0],
                                 force[:, 1], est[:, 0], est[:, 1])
        err = est - force
        ax_e.plot(t, err[:, 0], color="C0", lw=0.8, label="x error")
        ax_e.plot(t, err[:, 1], color="C1", lw=0.8, label="y error")
        note_e = _clip_transient(ax_e, t, err[:, 0], err[:, 1])
        _clipped_title(ax_e, f"(b) Estimation error of robot {i} (estimate - true)", note_e)
        if not np.isfinite(est).any():
            _note(ax_e, "no estimate")
    else:
        _note(ax_e, "no robot")
        ax_e.set_title("(b) Estimation error")
    _clipped_title(ax_f, "(a) Escape force of the target", note_f)
    ax_f.set_ylabel("force (N)")
    ax_e.set_ylabel("error (N)")
    ax_e.set_xlabel("time (s)")
    _legends(fig, axes, 1)
    return fig


def _fig_speeds(log: RunLog) -> Figure:
    colors = _robot_colors(log.n_slots)
    slots = _present_slots(log)
    fig, axes = _new_figure(2, 1, figsize=(_width(8.0, len(slots) + 1), 6.0))
    ax_r, ax_t = axes[0, 0], axes[1, 0]
    idx = _display_index(log.t.size)
    t = log.t[idx]
    speed = np.hypot(log.robots[idx][..., X_DOT], log.robots[idx][..., Y_DOT])
    _per_robot_series(ax_r, t, speed, slots, colors)
    ax_r.set_title("(a) Speed of the robot centres")
    ax_r.set_ylabel("speed (m/s)")
    ax_t.plot(t, np.hypot(log.target[idx, XT_DOT], log.target[idx, YT_DOT]), lw=1.2,
              label="target", **TARGET_STYLE)
    ax_t.set_title("(b) Speed of the target")
    ax_t.set_ylabel("speed (m/s)")
    ax_t.set_xlabel("time (s)")
    if len(slots) <= LEGEND_PER_PANEL_MAX:
        _legends(fig, axes, len(slots))
    else:
        _legends(fig, [ax_r], len(slots))
        _panel_legend(ax_t)
    return fig


def _fig_torques(log: RunLog) -> Figure:
    colors = _robot_colors(log.n_slots)
    slots = _present_slots(log)
    fig, axes = _new_figure(2, 1, figsize=(_width(8.0, len(slots) + 1), 6.0))
    idx = _display_index(log.t.size)
    t = log.t[idx]
    panels = (
        (axes[0, 0], 1, log.tau2_max, "(a) Driving torque tau2 (applied)", "tau2 (N m)"),
        (axes[1, 0], 0, log.tau1_max, "(b) Steering torque tau1 (applied)", "tau1 (N m)"),
    )
    for ax, c, limit, title, ylabel in panels:
        _per_robot_series(ax, t, log.tau[idx][..., c], slots, colors)
        ax.axhline(limit, color="black", ls="--", lw=1.0, label=f"±{limit:g} limit")
        ax.axhline(-limit, color="black", ls="--", lw=1.0)
        ax.set_ylim(-1.15 * limit, 1.15 * limit)
        ax.set_title(title)
        ax.set_ylabel(ylabel)
    axes[1, 0].set_xlabel("time (s)")
    _legends(fig, axes, len(slots) + 1)
    return fig


def _fig_steering_body_angle(log: RunLog) -> Figure:
    colors = _robot_colors(log.n_slots)
    slots = _present_slots(log)
    fig, axes = _new_figure(2, 1, figsize=(_width(8.0, len(slots) + 1), 6.0))
    idx = _display_index(log.t.size)
    t = log.t[idx]
    _per_robot_series(axes[0, 0], t, np.degrees(log.robots[idx][..., PHI]), slots, colors)
    axes[0, 0].set_title("(a) Steering angle Phi")
    axes[0, 0].set_ylabel("Phi (deg)")
    _per_robot_series(axes[1, 0], t, _wrapped_degrees(log.robots[idx][..., THETA]), slots, colors)
    axes[1, 0].set_title("(b) Body angle theta (wrapped to (-180, 180])")
    axes[1, 0].set_ylabel("theta (deg)")
    axes[1, 0].set_xlabel("time (s)")
    _legends(fig, axes, len(slots))
    return fig


_FIGURES = (
    _fig_trajectories,
    _fig_distances,
    _fig_estimation_errors,
    _fig_escape_force,
    _fig_speeds,
    _fig_torques,
    _fig_steering_body_angle,
)


def figures(log: RunLog) -> Iterator[tuple[str, Figure]]:
    """(file name, Figure) of each of FIGURE_NAMES, one at a time, not yet drawn or saved."""
    for draw, name in zip(_FIGURES, FIGURE_NAMES):
        with np.errstate(invalid="ignore"):
            fig = draw(log)
        yield name, fig


def write_figures(log: RunLog, out_dir) -> list[Path]:
    """Write the seven PNGs of FIGURE_NAMES into out_dir (created); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in figures(log):
        with np.errstate(invalid="ignore"):
            fig.savefig(out / name, dpi=DPI)
        paths.append(out / name)
    return paths


# ----------------------------------------------------------------------------- animation


def gif_ticks(k: int, stride: int | None = None, max_frames: int = MAX_GIF_FRAMES) -> np.ndarray:
    """Tick indices of the GIF frames: every `stride`-th tick, widened to <= max_frames."""
    if k == 0:
        return np.zeros(0, dtype=int)
    step = max(int(stride or 1), math.ceil(k / max_frames))
    return np.arange(0, k, step)


class GifWriter:
    """matplotlib's PillowWriter interface (`saving`, `grab_frame`), drawn by blitting: the
    figure without its animated artists once (axes, ticks, labels, legend: most of a frame's
    drawing), then per frame that background and the animated artists only. 201 frames of a
    20 s run: 17.8 s with PillowWriter (a whole savefig per frame), measured."""

    def __init__(self, fps: int):
        self.fps = fps

    @contextmanager
    def saving(self, fig, path, dpi):
        from PIL import Image

        self._Image = Image
        fig.set_dpi(dpi)
        canvas = fig.canvas
        canvas.draw()  # everything but the animated artists
        self.fig, self.bg, self.frames = fig, canvas.copy_from_bbox(fig.bbox), []
        self.animated = [a for a in fig.findobj() if a.get_animated()]
        yield self
        if self.frames:
            self.frames[0].save(path, save_all=True, append_images=self.frames[1:],
                                duration=int(1000 / self.fps), loop=0)

    def grab_frame(self) -> None:
        canvas = self.fig.canvas
        canvas.restore_region(self.bg)
        for a in self.animated:
            self.fig.draw_artist(a)
        w, h = canvas.get_width_height()
        self.frames.append(self._Image.frombuffer("RGBA", (w, h), bytes(canvas.buffer_rgba()), "raw", "RGBA", 0, 1))


def animate(log: RunLog, path_gif, fps: int = 10, stride: int | None = None,
            max_frames: int = MAX_GIF_FRAMES, status=None) -> Path:
    """GIF of the run: trails, car triangles by theta, the target star, the time.

    stride: ticks per frame (None -> as few as keep frames <= max_frames; a given stride is
    widened to respect max_frames too). status: a tools.status.StatusLine told the frames
    done / total (None: nothing). Returns the path written.
    """
    path = Path(path_gif)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = gif_ticks(log.t.size, stride, max_frames)
    n = log.n_slots
    colors = _robot_colors(n)
    slots = _present_slots(log)
    present = present_mask(log.robots)

    legend = len(slots) + 1 <= LEGEND_PER_PANEL_MAX
    # fixed layout (constrained layout per frame is slow); the legend right of the axes
    fig = Figure(figsize=(7.0 if legend else 5.5, 5.5))
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.13, right=0.76 if legend else 0.97, bottom=0.1, top=0.93)
    ax = fig.add_subplot()
    x0, x1, y0, y1 = _extent(log)
    length = _glyph_length(log)
    pad = 2.0 * length
    half = 0.5 * max(x1 - x0, y1 - y0) + pad  # square view, fixed for every frame
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cy - half, cy + half)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")

    trails = {i: ax.plot([], [], color=colors[i], lw=0.8, label=_label(i))[0] for i in slots}
    target_trail = ax.plot([], [], lw=1.0, **TARGET_STYLE)[0]
    cars = PolyCollection([], edgecolors="black", linewidths=0.5, zorder=3)
    ax.add_collection(cars)
    star = ax.scatter([np.nan], [np.nan], marker="*", s=160, c="gold", edgecolors="black",
                      zorder=4, label="target")
    title = ax.set_title("")
    if legend:
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
                  fontsize="x-small")

    for artist in (*trails.values(), target_trail, cars, star, title):
        artist.set_animated(True)  # drawn per frame; the rest once (GifWriter)
    writer = GifWriter(fps=fps)
    with writer.saving(fig, str(path), dpi=80):
        for f, k in enumerate(frames):
            upto = frames[: f + 1]
            for i, line in trails.items():
                line.set_data(log.robots[upto, i, X], log.robots[upto, i, Y])
            target_trail.set_data(log.target[upto, XT], log.target[upto, YT])
            rows = np.flatnonzero(present[k] & np.isfinite(log.robots[k, :, THETA]))
            xy = log.robots[k, rows][:, [X, Y]]
            cars.set_verts(_triangles(xy, log.robots[k, rows, THETA], length))
            cars.set_facecolors(colors[rows])
            star.set_offsets([[log.target[k, XT], log.target[k, YT]]])
            title.set_text(f"t = {log.t[k]:6.1f} s   robots present: {rows.size}")
            writer.grab_frame()
            if status is not None and status.due():
                status.show(f"{path.name}: {f + 1}/{len(frames)} frames")
    return path

