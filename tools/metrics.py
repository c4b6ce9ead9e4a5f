"""Run metrics: one `summarize(log)` dict per run, the numbers `hunt sim/up/report` print.

Pure functions of a RunLog (no clock, no I/O). Presence: a robot slot is present at tick k
when its true x and y are finite (a slot is NaN while the robot is absent).

| symbol     | name here                 | meaning                                         | unit |
|------------|---------------------------|-------------------------------------------------|------|
| d_it       | robot_target_distance     | true norm(p_i - p_t) (Eq 99 with j = t)        | m    |
| R_t        | log.R_t                   | robot-target equilibrium distance (Eq 100)      | m    |
| R_ij       | pairwise_distances        | true norm(p_j - p_i) (Eq 99)                   | m    |
| X_it       | log.est_target            | robot i's estimate of X_t - X_Ci (Eq 76)        | m, m/s |
| F_t        | log.force                 | escape force (Eq 41), estimate F_hat_t^i Eq 90 | N    |
| u1, u2     | log.u                     | ideal commanded torques before Eqs 37-39        | N m  |
| tau1_max   | log.tau1_max, tau2_max    | actuator limits (Table 1)                       | N m  |

Every value `summarize` returns is a Python float/int/str/list/dict or None; None replaces
every undefined number (empty sample set, NaN), so the dict is strict-JSON serialisable.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from tools.runlog import RunLog
from world import collide

# robot-state column indices, RunLog.robots[..., c]
X, X_DOT, Y, Y_DOT, THETA, THETA_DOT, V, PHI = range(8)
# target-state column indices, RunLog.target[..., c]
XT, XT_DOT, YT, YT_DOT = range(4)

RMSE_FROM_S = 10.0  # s, estimator RMSEs skip the initial transient
REVERSING_SPEED_MPS = -0.05  # m/s, v below this counts as reversing
TARGET_SPEED_TAIL_S = 10.0  # s, target_speed_final_mps averages over the last 10 s
# at most this many (tick, i, j) elements are materialised at once for (K, N, N) quantities
_CHUNK_ELEMENTS = 1 << 22


# ----------------------------------------------------------------------------- helpers


def window_mask(t: np.ndarray, window: Sequence[float]) -> np.ndarray:
    """t: (K,) -> (K,) bool, True where window[0] <= t <= window[1] (both ends inclusive)."""
    t0, t1 = float(window[0]), float(window[1])
    t = np.asarray(t, dtype=float)
    return (t >= t0) & (t <= t1)


def present_mask(robots: np.ndarray) -> np.ndarray:
    """robots: (K, N, 8) -> (K, N) bool, True where the slot's true x and y are finite."""
    return np.isfinite(robots[..., X]) & np.isfinite(robots[..., Y])


def robot_target_distance(robots: np.ndarray, target: np.ndarray) -> np.ndarray:
    """True d_it. robots: (K, N, 8), target: (K, 4) -> (K, N) m, NaN where absent."""
    dx = robots[..., X] - target[:, None, XT]
    dy = robots[..., Y] - target[:, None, YT]
    return np.hypot(dx, dy)


def rms(errors: np.ndarray) -> float | None:
    """Root mean square of the finite entries of `errors` (any shape); None if there are none."""
    e = np.asarray(errors, dtype=float)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return None
    return float(np.sqrt(np.mean(e * e)))


def masked_stats(values: np.ndarray, mask: np.ndarray) -> dict | None:
    """{mean, min, max} of values[mask] restricted to finite entries; None if empty."""
    v = np.asarray(values, dtype=float)[mask]
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    return {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())}


def fraction(flags: np.ndarray, mask: np.ndarray) -> float | None:
    """Share of True in flags[mask]; None when mask selects nothing."""
    n = int(np.count_nonzero(mask))
    if n == 0:
        return None
    return float(np.count_nonzero(flags & mask)) / n


def angular_gap_ratio(robot_xy: np.ndarray, target_xy: np.ndarray) -> float | None:
    """Largest angular gap of the robots around the target over the even spacing 2 pi / N.

    robot_xy: (N, 2) present robots only (rows with NaN are dropped), target_xy: (2,).
    Angles atan2(y_i - y_t, x_i - x_t) are sorted; gaps include the wrap-around one.
    Returns 1.0 for N robots evenly spread, 2.0 for two coincident robots, None for N < 2.
    """
    p = np.asarray(robot_xy, dtype=float).reshape(-1, 2)
    p = p[np.all(np.isfinite(p), axis=1)]
    target = np.asarray(target_xy, dtype=float).reshape(2)
    n = p.shape[0]
    if n < 2 or not np.all(np.isfinite(target)):
        return None
    angles = np.sort(np.arctan2(p[:, 1] - target[1], p[:, 0] - target[0]))
    gaps = np.diff(angles)
    wrap = 2.0 * math.pi - float(angles[-1] - angles[0])
    largest = max(float(gaps.max()), wrap)
    return largest / (2.0 * math.pi / n)


def _tick_chunks(k: int, n: int, chunk_elements: int) -> tuple[range, int]:
    """(start indices, chunk length) over k ticks, about chunk_elements (i, j) pairs a chunk."""
    step = max(1, chunk_elements // max(1, n * n))
    return range(0, k, step), step


def pairwise_distances(xy: np.ndarray) -> np.ndarray:
    """True R_ij. xy: (K, N, 2) -> (K, N, N) m; NaN on the diagonal and where absent."""
    diff = xy[:, None, :, :] - xy[:, :, None, :]  # [k, i, j] = p_j - p_i
    dist = np.hypot(diff[..., 0], diff[..., 1])
    n = xy.shape[1]
    dist[:, np.arange(n), np.arange(n)] = np.nan
    return dist


def min_robot_distance(
    robots: np.ndarray, chunk_elements: int = _CHUNK_ELEMENTS
) -> float | None:
    """Min over ticks and pairs i != j of the true R_ij between present robots.

    robots: (K, N, 8). None when no two robots are ever present together. Chunked over ticks
    so K = 1e5, N = 32 needs only a few MB.
    """
    k, n = robots.shape[:2]
    if n < 2:
        return None
    xy = robots[..., [X, Y]]
    starts, step = _tick_chunks(k, n, chunk_elements)
    best = math.inf
    for s in starts:
        dist = pairwise_distances(xy[s : s + step])
        finite = dist[np.isfinite(dist)]
        if finite.size:
            best = min(best, float(finite.min()))
    return best if math.isfinite(best) else None


def robot_robot_rmse(
    robots: np.ndarray,
    est_rel: np.ndarray,
    tick_mask: np.ndarray,
    chunk_elements: int = _CHUNK_ELEMENTS,
) -> float | None:
    """RMS over (k, i, j) of |est_rel[k, i, j] - (p_j - p_i)|, m.

    robots: (K, N, 8), est_rel: (K, N, N, 2), tick_mask: (K,) bool. Counts the pairs i != j
    with a finite estimate and both robots present; None if there are none. Chunked over ticks.
    """
    k, n = robots.shape[:2]
    idx = np.flatnonzero(tick_mask)
    if n < 2 or idx.size == 0:
        return None
    xy = robots[..., [X, Y]]
    off_diagonal = ~np.eye(n, dtype=bool)
    total, count = 0.0, 0
    starts, step = _tick_chunks(idx.size, n, chunk_elements)
    for s in starts:
        rows = idx[s : s + step]
        p = xy[rows]  # (k, N, 2)
        true_rel = p[:, None, :, :] - p[:, :, None, :]  # [k, i, j] = p_j - p_i
        err = est_rel[rows] - true_rel
        sq = err[..., 0] ** 2 + err[..., 1] ** 2  # NaN where estimate or either robot missing
        valid = np.isfinite(sq) & off_diagonal
        total += float(sq[valid].sum())
        count += int(np.count_nonzero(valid))
    return math.sqrt(total / count) if count else None


def robot_target_rmse(
    robots: np.ndarray, target: np.ndarray, est_target: np.ndarray, tick_mask: np.ndarray
) -> float | None:
    """RMS of |est_target[k, i, [0, 2]] - (p_t - p_i)| over present robots, m.

    robots: (K, N, 8), target: (K, 4), est_target: (K, N, 4), tick_mask: (K,) bool.
    """
    r, tg, est = robots[tick_mask], target[tick_mask], est_target[tick_mask]
    dx = est[..., 0] - (tg[:, None, XT] - r[..., X])
    dy = est[..., 2] - (tg[:, None, YT] - r[..., Y])
    return rms(np.hypot(dx, dy))  # NaN (absent robot / no estimate) dropped by rms


def escape_force_rmse(
    robots: np.ndarray, force: np.ndarray, est_force: np.ndarray, tick_mask: np.ndarray
) -> float | None:
    """RMS of |est_force[k, i] - F_t[k]| over present robots, N.

    robots: (K, N, 8) (presence only), force: (K, 2), est_force: (K, N, 2), tick_mask: (K,).
    """
    present = present_mask(robots[tick_mask])
    err = est_force[tick_mask] - force[tick_mask, None, :]
    e = np.hypot(err[..., 0], err[..., 1])
    return rms(e[present])


def saturated(u_component: np.ndarray, limit: float) -> np.ndarray:
    """(K, N) bool: |u| >= limit (the ideal command would be clipped by Eq 37). NaN -> False."""
    with np.errstate(invalid="ignore"):
        return np.abs(u_component) >= limit


# ----------------------------------------------------------------------------- summary


def _json_scalar(value):
    """numpy scalar -> Python scalar (value unchanged); other values pass through."""
    return value.item() if isinstance(value, np.generic) else value


def summarize(log: RunLog) -> dict:
    """Metric dict of one run. Window = log.window_s, both ends inclusive.

    scenario, robots (slots ever present), seed, clock, window_s [t0, t1];
    distance_to_target_m {mean, min, max, per_robot_mean[N]}: true d_it over window samples
        of present robots (pooled over robot-samples; per_robot_mean None for a slot absent
        throughout the window);
    encirclement_error: RMS of d_it / R_t - 1 over the same samples;
    max_angular_gap_ratio: angular_gap_ratio of the robots present at the last tick;
    min_robot_distance_m: min true R_ij over the whole run;
    min_clearance_m: min signed footprint-to-footprint distance (world/collide.py: < 0 the
        depth of an overlap) over the whole run, robot-robot and robot-target pairs;
    collisions: the world's contact events [{t_s, bodies [a, b] (robot id or "target"),
        relative_speed_mps}];
    rmse {robot_robot_position_m, robot_target_position_m, escape_force_n}: t >= 10 s;
    tau1/tau2_saturated_fraction {run, window}: |u| >= tau_max over present robot-steps with
        a finite command;
    reversing_fraction_window: v < -0.05 m/s over present robot-steps in the window;
    target_speed_final_mps: mean target speed over t >= t[-1] - 10 s;
    membership_events: copy of log.membership.
    """
    t = np.asarray(log.t, dtype=float)
    robots, target = log.robots, log.target
    k, n = robots.shape[:2]
    present = present_mask(robots)  # (K, N)
    in_window = window_mask(t, log.window_s)  # (K,)
    window_present = present & in_window[:, None]
    ever_present = present.any(axis=0)

    # distances to the target over the window
    d_it = robot_target_distance(robots, target)
    stats = masked_stats(d_it, window_present)
    per_robot = []
    for i in range(n):
        col = d_it[window_present[:, i], i]
        col = col[np.isfinite(col)]
        per_robot.append(float(col.mean()) if col.size else None)
    distance = {
        "mean": stats["mean"] if stats else None,
        "min": stats["min"] if stats else None,
        "max": stats["max"] if stats else None,
        "per_robot_mean": per_robot,
    }
    encirclement = rms(d_it[window_present] / log.R_t - 1.0)

    # angular spread at the last tick
    gap_ratio = None
    if k:
        last = present[-1]
        gap_ratio = angular_gap_ratio(robots[-1, last][:, [X, Y]], target[-1, [XT, YT]])

    # estimators after the transient
    late = t >= RMSE_FROM_S
    rmse = {
        "robot_robot_position_m": robot_robot_rmse(robots, log.est_rel, late),
        "robot_target_position_m": robot_target_rmse(robots, target, log.est_target, late),
        "escape_force_n": escape_force_rmse(robots, log.force, log.est_force, late),
    }

    # actuators: the denominators are present robot-steps whose command is finite
    u_valid = present & np.isfinite(log.u[..., 0]) & np.isfinite(log.u[..., 1])
    sat1 = saturated(log.u[..., 0], log.tau1_max)
    sat2 = saturated(log.u[..., 1], log.tau2_max)
    window_u_valid = u_valid & in_window[:, None]
    with np.errstate(invalid="ignore"):
        reversing = robots[..., V] < REVERSING_SPEED_MPS

    # target speed over the last 10 s of the run
    target_speed = None
    if k:
        tail = t >= t[-1] - TARGET_SPEED_TAIL_S
        target_speed = masked_stats(np.hypot(target[:, XT_DOT], target[:, YT_DOT]), tail)
        target_speed = target_speed["mean"] if target_speed else None

    summary = {
        "scenario": str(log.scenario),
        "robots": int(np.count_nonzero(ever_present)),
        "seed": int(log.seed),
        "clock": str(log.clock),
        "window_s": [float(log.window_s[0]), float(log.window_s[1])],
        "distance_to_target_m": distance,
        "encirclement_error": encirclement,
        "max_angular_gap_ratio": gap_ratio,
        "min_robot_distance_m": min_robot_distance(robots),
        "min_clearance_m": collide.min_clearance(robots, target, 0.5 * log.L, 0.5 * log.W, log.r_t),
        "collisions": [
            {"t_s": float(c["t_s"]),
             "bodies": ["target" if b == collide.TARGET else int(b) for b in (c["a"], c["b"])],
             "relative_speed_mps": float(c["relative_speed_mps"])}
            for c in log.contacts
        ],
        "rmse": rmse,
        "tau1_saturated_fraction": {
            "run": fraction(sat1, u_valid),
            "window": fraction(sat1, window_u_valid),
        },
        "tau2_saturated_fraction": {
            "run": fraction(sat2, u_valid),
            "window": fraction(sat2, window_u_valid),
        },
        "reversing_fraction_window": fraction(reversing, window_present),
        "target_speed_final_mps": target_speed,
        "membership_events": [
            {key: _json_scalar(value) for key, value in event.items()}
            for event in log.membership
        ],
    }
    return _no_nan(summary)


def _no_nan(value):
    """Recursively replace non-finite floats by None (defence in depth for strict JSON)."""
    if isinstance(value, dict):
        return {key: _no_nan(v) for key, v in value.items()}
    if isinstance(value, list):
        return [_no_nan(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
