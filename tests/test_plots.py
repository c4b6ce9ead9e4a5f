"""tools.plots: every figure is written as a real PNG, the GIF as a real GIF, quickly.

Issue 11: robots are labelled by their ids (0-based, as the CLI, logs and JSON number them);
no legend box, in display coordinates after drawing, overlaps a plotted line, polygon or
marker; an error panel's start-up spike is clipped and the title says so; `hunt sim --plots`
names on stderr every file it wrote (`hunt plot`: tests/test_report.py).
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PathCollection
from matplotlib.figure import Figure
from matplotlib.path import Path
from matplotlib.text import Text
from matplotlib.transforms import Bbox

from tests.test_metrics import make_log
from tools import cli, plots
from tools.runlog import RunLog

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
GIF_MAGICS = (b"GIF87a", b"GIF89a")
MIN_PNG_BYTES = 10_000  # a figure with axes, lines and text is well above this
MIN_GIF_BYTES = 2_000
DT_S = 0.25
K = 241  # 60 s


def circling_log(n_robots: int, k: int = K) -> RunLog:
    """Target drifting along x, robots circling it at 5 m, noisy estimates, busy torques."""
    rng = np.random.default_rng(11)
    t = np.arange(k) * DT_S
    target = np.stack([0.2 * t, 0.5 * np.sin(0.1 * t)], axis=-1)  # (K, 2)
    phase = 2 * math.pi * np.arange(n_robots) / n_robots  # (N,)
    angle = 0.05 * t[:, None] + phase[None, :]  # (K, N)
    xy = target[:, None, :] + 5.0 * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    log = make_log(xy, target_xy=target, theta=angle + math.pi / 2, dt=DT_S,
                   window_s=(30.0, 55.0), scenario=f"synthetic-{n_robots}")
    log.robots[..., 1] = -0.25 * np.sin(angle) + 0.2
    log.robots[..., 3] = 0.25 * np.cos(angle)
    log.robots[..., 6] = 0.3
    log.robots[..., 7] = 0.2 * np.sin(0.3 * t)[:, None]
    log.target[:, 1] = 0.2
    log.force[:] = np.stack([np.cos(0.2 * t), np.sin(0.2 * t)], axis=-1) * np.exp(-t / 30)[:, None]
    log.est_force[:] = log.force[:, None, :] + rng.normal(scale=0.05, size=log.est_force.shape)
    log.est_rel += rng.normal(scale=0.1, size=log.est_rel.shape)
    log.est_target += rng.normal(scale=0.1, size=log.est_target.shape)
    log.tau[..., 0] = np.clip(rng.normal(scale=0.6, size=(k, n_robots)), -1.0, 1.0)
    log.tau[..., 1] = np.clip(rng.normal(scale=3.0, size=(k, n_robots)), -5.0, 5.0)
    if n_robots > 1:  # last robot leaves for a while: NaN gap in every per-robot array
        gap = slice(k // 3, k // 2)
        for name in ("robots", "u", "tau", "est_target", "est_force"):
            getattr(log, name)[gap, -1] = np.nan
        log.est_rel[gap, -1] = np.nan
        log.est_rel[gap, :, -1] = np.nan
    return log


def assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > MIN_PNG_BYTES, (path, len(data))


@pytest.mark.parametrize("n_robots", [4, 1, 32])
def test_write_figures(tmp_path, n_robots):
    log = circling_log(n_robots, k=121 if n_robots == 32 else K)
    if n_robots == 32:  # robot 1 absent at the start: NaN at the front of its curves
        log.robots[:50, 0] = np.nan
        log.est_rel[:50, 0] = np.nan
        log.est_target[:50, 0] = np.nan
    out = tmp_path / "figs"
    paths = plots.write_figures(log, out)
    assert [p.name for p in paths] == list(plots.FIGURE_NAMES)
    assert {p.name for p in out.iterdir()} == set(plots.FIGURE_NAMES)
    for path in paths:
        assert_png(path)


def test_animate_writes_small_gif(tmp_path):
    path = plots.animate(circling_log(4), tmp_path / "run.gif", fps=10, stride=12)
    data = path.read_bytes()
    assert data[:6] in GIF_MAGICS
    assert len(data) > MIN_GIF_BYTES


def test_gif_frames_capped():
    assert plots.gif_ticks(100_000).size <= plots.MAX_GIF_FRAMES
    assert plots.gif_ticks(100_000, stride=1).size <= plots.MAX_GIF_FRAMES
    assert plots.gif_ticks(50, stride=5).tolist() == list(range(0, 50, 5))


# --------------------------------------------------- issue 11: numbering, legends, axes, output

ROBOT_ID = re.compile(r"\brobots? (\d+)(?:-(\d+))?|\bx_(\d+)")


@pytest.fixture(scope="module", params=[4, 1, 32])
def drawn(request):
    """(n_robots, {name: Figure}) of circling_log(n), every figure drawn (display coordinates)."""
    n = request.param
    log = circling_log(n, k=121 if n == 32 else K)
    figs = dict(plots.figures(log))
    for fig in figs.values():
        fig.canvas.draw()
    return n, figs


def figure_texts(fig) -> list[str]:
    return [t.get_text() for t in fig.findobj(Text) if t.get_text()]


def legends_of(fig) -> list:
    return [ax.get_legend() for ax in fig.axes if ax.get_legend()] + list(fig.legends)


def test_figures_number_robots_by_their_ids(drawn):
    """Robot i is "robot i" in every legend and title, as in the logs, JSON and
    membership_events (0-based): robots 0..N-1, never N."""
    n, figs = drawn
    want = [f"robot {i}" for i in range(n)]
    for name in ("trajectories.png", "speeds.png", "torques.png", "steering_body_angle.png"):
        for leg in legends_of(figs[name]):
            robots = [t.get_text() for t in leg.get_texts() if t.get_text().startswith("robot ")]
            assert robots in (want, []), (name, robots)
        assert any(t.get_text() == want[-1] for leg in legends_of(figs[name]) for t in leg.get_texts())
    seen = set()
    for name, fig in figs.items():
        for text in figure_texts(fig):
            for m in ROBOT_ID.finditer(text):
                ids = {int(g) for g in m.groups() if g is not None}
                assert ids <= set(range(n)), (name, text)
                seen |= ids
    assert 0 in seen


def _segments_hit_box(p: np.ndarray, box) -> bool:
    """Does the polyline p (M, 2) (display px, NaN breaks it) cross or touch the box?"""
    if len(p) == 1:
        p = np.vstack([p, p])
    a, b = p[:-1], p[1:]
    ok = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    a, b = a[ok], b[ok]
    if a.size == 0:
        return False
    d = b - a
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    hit = np.ones(len(a), dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):  # Liang-Barsky clipping
        for pk, qk in ((-d[:, 0], a[:, 0] - box.x0), (d[:, 0], box.x1 - a[:, 0]),
                       (-d[:, 1], a[:, 1] - box.y0), (d[:, 1], box.y1 - a[:, 1])):
            hit &= ~((pk == 0) & (qk < 0))
            r = qk / pk
            t0 = np.where(pk < 0, np.maximum(t0, r), t0)
            t1 = np.where(pk > 0, np.minimum(t1, r), t1)
    return bool((hit & (t0 <= t1)).any())


def _data_artists_hitting(ax, box) -> list[str]:
    """The data artists of ax drawn inside `box` (display px): lines, polygons, markers."""
    hits = []
    for line in ax.lines:
        pts = line.get_transform().transform(np.asarray(line.get_xydata(), dtype=float))
        if _segments_hit_box(pts, box):
            hits.append(f"line {line.get_label()!r}")
    for coll in ax.collections:
        if isinstance(coll, PathCollection):  # scatter: marker centres grown by their radius
            centres = coll.get_offset_transform().transform(coll.get_offsets())
            r = np.sqrt(np.max(coll.get_sizes())) / 2 * ax.figure.dpi / 72
            grown = Bbox.from_extents(box.x0 - r, box.y0 - r, box.x1 + r, box.y1 + r)
            inside = [grown.contains(x, y) for x, y in centres if np.isfinite([x, y]).all()]
            if any(inside):
                hits.append(f"markers {coll.get_label()!r}")
            continue
        corners = [(box.x0, box.y0), (box.x1, box.y1), ((box.x0 + box.x1) / 2, (box.y0 + box.y1) / 2)]
        for path in coll.get_paths():
            v = coll.get_transform().transform(path.vertices)
            if _segments_hit_box(np.vstack([v, v[:1]]), box) or \
                    Path(v).contains_points(corners).any():
                hits.append(f"polygon {coll.get_label()!r}")
                break
    return hits


def test_no_legend_covers_data(drawn):
    """Every legend's box, in display coordinates after drawing, overlaps no plotted line,
    polygon or marker of any axes (the part of an axes it covers holds no data), and lies
    within the figure (nothing cut off)."""
    n, figs = drawn
    n_legends = 0
    for name, fig in figs.items():
        renderer = fig.canvas.get_renderer()
        legends = legends_of(fig)
        n_legends += len(legends)
        page = fig.bbox
        for leg in legends:
            box = leg.get_window_extent(renderer)
            assert page.x0 - 1 <= box.x0 and box.x1 <= page.x1 + 1, (name, box, page)
            assert page.y0 - 1 <= box.y0 and box.y1 <= page.y1 + 1, (name, box, page)
            for ax in fig.axes:
                covered = Bbox.intersection(box, ax.bbox)  # data is clipped to its axes
                if covered is None or covered.width <= 0 or covered.height <= 0:
                    continue
                hits = _data_artists_hitting(ax, covered)
                assert not hits, f"{name}: the legend {box} covers {hits} of '{ax.get_title()}'"
    assert n_legends >= 6


def test_overlap_check_sees_a_legend_over_a_line():
    """The check above is real: a legend put in the middle of a line is caught."""
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.plot([0, 1], [0.5, 0.5], label="across")
    leg = ax.legend(loc="center")
    fig.canvas.draw()
    box = leg.get_window_extent(fig.canvas.get_renderer())
    assert _data_artists_hitting(ax, Bbox.intersection(box, ax.bbox)) == ["line 'across'"]


def _axes_titled(fig, prefix: str):
    (ax,) = [ax for ax in fig.axes if ax.get_title().startswith(prefix)]
    return ax


def test_escape_force_error_axis_clips_the_start_transient_and_says_so():
    """The estimators' start: a -0.17 N error at t = 0, then ~0.005 N. The error axis shows
    the steady band (not the spike) and its title says it is clipped; a run without such a
    spike is not clipped and says nothing."""
    log = circling_log(4)
    rng = np.random.default_rng(3)
    log.est_force[:] = log.force[:, None, :] + rng.normal(scale=0.005, size=log.est_force.shape)
    log.est_force[0, :, 0] = log.force[0, 0] - 0.17
    fig = dict(plots.figures(log))["escape_force.png"]
    ax = _axes_titled(fig, "(b)")
    err = (log.est_force[:, 0] - log.force)[log.t >= plots.CLIP_FROM_S]
    lo, hi = ax.get_ylim()
    band = np.percentile(err, plots.CLIP_PERCENTILES)
    assert lo < band[0] and band[1] < hi, ((lo, hi), band)  # the steady error is in view
    assert lo > -0.17 / 2, (lo, hi)  # the spike is not
    assert hi - lo < 0.1 * 0.17 * 2, (lo, hi)  # and the band is not a thin line
    assert "clipped" in ax.get_title() and f"t >= {plots.CLIP_FROM_S:g} s" in ax.get_title()

    calm_log = circling_log(4)  # 0.05 N noise from t = 0, no spike
    calm = dict(plots.figures(calm_log))["escape_force.png"]
    for ax in calm.axes:
        assert "clipped" not in ax.get_title(), ax.get_title()
    lo, hi = _axes_titled(calm, "(b)").get_ylim()
    err = calm_log.est_force[:, 0] - calm_log.force
    assert lo <= np.nanmin(err) and np.nanmax(err) <= hi  # every sample in view


@pytest.mark.slow
def test_sim_plots_lists_every_file_it_wrote(tmp_path, capsys):
    out = tmp_path / "figs"
    assert cli.main(["sim", "hunt", "--duration", "2", "--plots", str(out), "--json"]) == 0
    err = capsys.readouterr().err
    files = sorted(p.name for p in out.iterdir())
    assert files == sorted(plots.FIGURE_NAMES)
    (line,) = [ln for ln in err.splitlines() if str(out) in ln]
    assert all(name in line for name in files), line


def test_gif_legend_covers_no_data(tmp_path, monkeypatch):
    """Every GIF frame, as drawn: the legend box overlaps no trail, car or star."""
    from contextlib import contextmanager

    checked = []

    class Frames:  # stands in for plots.GifWriter: draws and checks each frame instead of saving
        def __init__(self, fps):
            pass

        @contextmanager
        def saving(self, fig, path, dpi):
            self.fig = fig
            yield self

        def grab_frame(self):
            self.fig.canvas.draw()
            (ax,) = self.fig.axes
            box = ax.get_legend().get_window_extent(self.fig.canvas.get_renderer())
            covered = Bbox.intersection(box, ax.bbox)
            if covered is not None and covered.width > 0 and covered.height > 0:
                assert not _data_artists_hitting(ax, covered)
            assert self.fig.bbox.x0 <= box.x0 and box.x1 <= self.fig.bbox.x1
            checked.append(box)

    log = circling_log(4)  # robot 0 starts in the top right corner, crosses the view
    log.robots[:, 0, 0] = np.linspace(30.0, -20.0, K)
    log.robots[:, 0, 2] = np.linspace(25.0, -25.0, K)
    monkeypatch.setattr(plots, "GifWriter", Frames)
    plots.animate(log, tmp_path / "run.gif", max_frames=6)
    assert len(checked) == 6
