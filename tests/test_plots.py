"""tools.plots: every figure is written as a real PNG, the GIF as a real GIF, quickly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.test_metrics import make_log
from tools import plots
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
