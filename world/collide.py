"""Footprints, exact overlap and clearance tests, the contact response (ours, issue 14).

The paper's robots and target are points; ours have bodies (docs/PAPER.md, "bodies"):

* a car is a rectangle centred on its centre (x, y), long axis along theta, length
  L = 2d (Table 1) and width robot.width_m (ours, 1.0 m); half extents (d, width / 2);
* the target is a disc of radius target.radius_m (ours, 0.5 m) about (x_t, y_t).

`signed_distance` is the exact footprint-to-footprint distance: > 0 the gap between two
separated bodies (the smallest distance between their points), 0 touching, < 0 minus the
penetration depth (the smallest translation along a separating axis that parts them).
Rectangle-rectangle uses separating axes (the 4 edge normals) for the overlap test and the
depth; when separated, the gap of two convex polygons is attained between a vertex of one
and the other polygon, so it is the least of the 8 vertex-to-rectangle distances.

Tunnelling bound: the world tests the bodies at every tick (t_k = k dt). The signed distance
of two bodies changes at most as fast as V, the largest relative speed of any two of their
points (|v_a - v_b| + |omega_a| r_a + |omega_b| r_b, r the half-diagonal), so a penetration
that happens between two ticks and is gone at both is at most V dt / 2 deep, and a clearance
c sampled at the ticks is never more than V dt / 2 above the smallest one between them. At
the speeds the cars reach (measured: benchmarks/bench_contacts.py) the bound is in
docs/PAPER.md.

Bodies are named by int: a robot by its id, the target by TARGET = -1.
"""

from __future__ import annotations

import math

import numpy as np

TARGET = -1  # the target's body id in contact events


def body_name(b: int) -> str:
    return "target" if b == TARGET else f"robot {b}"


# ----------------------------------------------------------------------- scalar tests


def point_rect(px: float, py: float, cx: float, cy: float, c: float, s: float, hl: float, hw: float) -> float:
    """Signed distance from point (px, py) to the rectangle centred at (cx, cy) with axis
    (c, s) = (cos, sin) of its heading and half extents hl (along), hw (across)."""
    dx, dy = px - cx, py - cy
    ex = abs(dx * c + dy * s) - hl
    ey = abs(dy * c - dx * s) - hw
    if ex > 0.0 or ey > 0.0:
        return math.hypot(max(ex, 0.0), max(ey, 0.0))
    return max(ex, ey)


def nearest_point_rect(px, py, cx, cy, c, s, hl, hw) -> tuple[float, float]:
    """The point of the rectangle (inside or on it) nearest to (px, py)."""
    dx, dy = px - cx, py - cy
    u = max(-hl, min(hl, dx * c + dy * s))
    w = max(-hw, min(hw, dy * c - dx * s))
    return cx + u * c - w * s, cy + u * s + w * c


def _corners(cx, cy, c, s, hl, hw):
    ux, uy, wx, wy = hl * c, hl * s, -hw * s, hw * c
    return ((cx + ux + wx, cy + uy + wy), (cx + ux - wx, cy + uy - wy),
            (cx - ux - wx, cy - uy - wy), (cx - ux + wx, cy - uy + wy))


def rect_rect(a, b, hl: float, hw: float) -> float:
    """Signed distance between two cars' footprints; a, b = (x, y, theta)."""
    ax, ay, ath = a
    bx, by, bth = b
    ca, sa, cb, sb = math.cos(ath), math.sin(ath), math.cos(bth), math.sin(bth)
    dx, dy = bx - ax, by - ay
    # separating axes: the edge normals of both rectangles
    depth = math.inf
    for nx, ny in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        ra = hl * abs(ca * nx + sa * ny) + hw * abs(-sa * nx + ca * ny)
        rb = hl * abs(cb * nx + sb * ny) + hw * abs(-sb * nx + cb * ny)
        overlap = ra + rb - abs(dx * nx + dy * ny)
        if overlap <= 0.0:
            depth = None
            break
        depth = min(depth, overlap)
    if depth is not None:
        return -depth
    best = math.inf
    for px, py in _corners(ax, ay, ca, sa, hl, hw):
        best = min(best, point_rect(px, py, bx, by, cb, sb, hl, hw))
    for px, py in _corners(bx, by, cb, sb, hl, hw):
        best = min(best, point_rect(px, py, ax, ay, ca, sa, hl, hw))
    return max(best, 0.0)


def rect_disc(a, cx: float, cy: float, r: float, hl: float, hw: float) -> float:
    """Signed distance between a car's footprint a = (x, y, theta) and a disc."""
    ax, ay, ath = a
    return point_rect(cx, cy, ax, ay, math.cos(ath), math.sin(ath), hl, hw) - r


def signed_distance(pa, pb, hl: float, hw: float, r: float) -> float:
    """Between two bodies given as poses (x, y, theta) of a car or (x, y, None) of the target."""
    if pa[2] is None:
        pa, pb = pb, pa
    if pb[2] is None:
        return rect_disc(pa, pb[0], pb[1], r, hl, hw)
    return rect_rect(pa, pb, hl, hw)


# ----------------------------------------------------------------------- vectorised


def _point_rect_np(px, py, cx, cy, c, s, hl, hw):
    dx, dy = px - cx, py - cy
    ex = np.abs(dx * c + dy * s) - hl
    ey = np.abs(dy * c - dx * s) - hw
    out = np.hypot(np.maximum(ex, 0.0), np.maximum(ey, 0.0))
    return np.where((ex > 0.0) | (ey > 0.0), out, np.maximum(ex, ey))


def rect_rect_np(a: np.ndarray, b: np.ndarray, hl: float, hw: float) -> np.ndarray:
    """`rect_rect` over arrays: a, b (..., 3) poses -> (...) signed distances (NaN in, NaN out)."""
    ax, ay, ath = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bth = b[..., 0], b[..., 1], b[..., 2]
    ca, sa, cb, sb = np.cos(ath), np.sin(ath), np.cos(bth), np.sin(bth)
    dx, dy = bx - ax, by - ay
    overlaps = []
    for nx, ny in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        ra = hl * np.abs(ca * nx + sa * ny) + hw * np.abs(-sa * nx + ca * ny)
        rb = hl * np.abs(cb * nx + sb * ny) + hw * np.abs(-sb * nx + cb * ny)
        overlaps.append(ra + rb - np.abs(dx * nx + dy * ny))
    depth = np.minimum.reduce(overlaps)
    gaps = []
    for (px, py), (qx, qy, qc, qs) in (
        (_corners_np(ax, ay, ca, sa, hl, hw), (bx, by, cb, sb)),
        (_corners_np(bx, by, cb, sb, hl, hw), (ax, ay, ca, sa)),
    ):
        gaps.append(np.min(_point_rect_np(px, py, qx[..., None], qy[..., None], qc[..., None], qs[..., None], hl, hw), axis=-1))
    gap = np.maximum(np.minimum(gaps[0], gaps[1]), 0.0)
    return np.where(depth > 0.0, -depth, gap)


def _corners_np(cx, cy, c, s, hl, hw):
    ux, uy, wx, wy = hl * c, hl * s, -hw * s, hw * c
    sx = np.array([1.0, 1.0, -1.0, -1.0])
    sy = np.array([1.0, -1.0, -1.0, 1.0])
    px = cx[..., None] + sx * ux[..., None] + sy * wx[..., None]
    py = cy[..., None] + sx * uy[..., None] + sy * wy[..., None]
    return px, py


def rect_disc_np(a: np.ndarray, cx, cy, r: float, hl: float, hw: float) -> np.ndarray:
    """`rect_disc` over arrays: a (..., 3), cx, cy broadcastable to a[..., 0]."""
    ath = a[..., 2]
    return _point_rect_np(cx, cy, a[..., 0], a[..., 1], np.cos(ath), np.sin(ath), hl, hw) - r


def min_clearance(robots: np.ndarray, target: np.ndarray, hl: float, hw: float, r: float) -> float | None:
    """Smallest signed footprint distance over ticks and body pairs (robot-robot, robot-target).

    robots (K, N, 8) true states (NaN while absent), target (K, 4). None when no pair is
    ever present together. The exact test runs only on (tick, pair)s whose centre distance
    allows a value below the least upper bound found from centre distances (a car pair's
    clearance lies within [c - 2 rc, c - 2 hw], c the centre distance, rc the half-diagonal;
    a car and the disc within [c - rc - r, c - hw - r])."""
    K, N = robots.shape[:2]
    if K == 0 or N == 0:
        return None
    rc = math.hypot(hl, hw)
    xy = robots[..., [0, 2]]
    pose = robots[..., [0, 2, 4]]
    with np.errstate(invalid="ignore"):
        ct = np.hypot(xy[..., 0] - target[:, None, 0], xy[..., 1] - target[:, None, 2])  # (K, N)
        iu, ju = np.triu_indices(N, 1)
        cr = np.hypot(*(xy[:, ju] - xy[:, iu]).transpose(2, 0, 1)) if iu.size else np.empty((K, 0))
        ubs = [np.nanmin(ct) - hw - r if np.isfinite(ct).any() else math.inf,
               np.nanmin(cr) - 2.0 * hw if np.isfinite(cr).any() else math.inf]
        ub = min(ubs)
        if not math.isfinite(ub):
            return None
        best = math.inf
        k, i = np.nonzero(ct - rc - r <= ub)
        if k.size:
            d = rect_disc_np(pose[k, i], target[k, 0], target[k, 2], r, hl, hw)
            best = min(best, float(np.nanmin(d)))
        k, p = np.nonzero(cr - 2.0 * rc <= ub)
        if k.size:
            d = rect_rect_np(pose[k, iu[p]], pose[k, ju[p]], hl, hw)
            best = min(best, float(np.nanmin(d)))
    return best if math.isfinite(best) else None


# ----------------------------------------------------------------------- the response


def _lerp_pose(p0, p1, a: float):
    if p0[2] is None:
        return (p0[0] + a * (p1[0] - p0[0]), p0[1] + a * (p1[1] - p0[1]), None)
    return tuple(x + a * (y - x) for x, y in zip(p0, p1))


def first_touch(a0, a1, b0, b1, hl, hw, r, iters: int = 12) -> float:
    """Largest fraction s in [0, 1] of the step (poses moved linearly from *0 to *1) at which
    the two bodies do not overlap, by bisection (to 2^-iters of the step); 0 if they
    overlap already at the start."""
    if signed_distance(a0, b0, hl, hw, r) < 0.0:
        return 0.0
    lo, hi = 0.0, 1.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if signed_distance(_lerp_pose(a0, a1, mid), _lerp_pose(b0, b1, mid), hl, hw, r) < 0.0:
            hi = mid
        else:
            lo = mid
    return lo
