"""tools.metrics on hand-built RunLogs with closed-form answers.

dt = 0.25 s (exact in binary) so window edges fall exactly on ticks: a 120 s run has
K = 481 ticks, the (60, 110) window holds ticks 240..440 (201 ticks), t >= 10 s is k >= 40.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tools import metrics
from tools.runlog import RunLog

TOL = 1e-12  # closed-form anchors, float64 round-off only
DT_S = 0.25
DURATION_S = 120.0
K = int(DURATION_S / DT_S) + 1  # 481
WINDOW = (60.0, 110.0)
K_WINDOW = slice(240, 441)  # ticks with 60 <= t <= 110
N_WINDOW = 201
K_LATE = 40  # first tick with t >= 10 s
R_T = 5.0


def make_log(robot_xy, target_xy=None, theta=None, dt=DT_S, **facts) -> RunLog:
    """RunLog with perfect estimates and zero commands from true positions.

    robot_xy: (K, N, 2), NaN rows = absent; target_xy: (K, 2) or (2,) (default origin);
    theta: (K, N) (default 0). facts: RunLog scalar fields (window_s, R_t, ...).
    """
    robot_xy = np.asarray(robot_xy, dtype=float)
    k, n = robot_xy.shape[:2]
    absent = ~np.isfinite(robot_xy).all(axis=-1)  # (K, N)
    robots = np.zeros((k, n, 8))
    robots[..., 0] = robot_xy[..., 0]
    robots[..., 2] = robot_xy[..., 1]
    if theta is not None:
        robots[..., 4] = theta
    robots[absent] = np.nan
    target = np.zeros((k, 4))
    if target_xy is not None:
        target[:, [0, 2]] = np.broadcast_to(np.asarray(target_xy, dtype=float), (k, 2))
    p = robots[..., [0, 2]]
    est_rel = p[:, None, :, :] - p[:, :, None, :]  # [k, i, j] = p_j - p_i
    est_rel[:, np.arange(n), np.arange(n)] = np.nan
    est_target = target[:, None, :] - robots[..., :4]
    force = np.zeros((k, 2))
    est_force = np.zeros((k, n, 2))
    est_force[absent] = np.nan
    u = np.zeros((k, n, 2))
    u[absent] = np.nan
    base = dict(window_s=WINDOW, R_t=R_T, scenario="synthetic", seed=7, clock="inprocess")
    base.update(facts)
    return RunLog(
        t=np.arange(k) * dt,
        robots=robots,
        target=target,
        u=u,
        tau=u.copy(),
        force=force,
        est_rel=est_rel,
        est_target=est_target,
        est_force=est_force,
        **base,
    )


def circle_xy(angles, radius=R_T, center=(0.0, 0.0), k=K) -> np.ndarray:
    """(k, N, 2): robots fixed at `angles` on a circle around `center`."""
    a = np.asarray(angles, dtype=float)
    xy = np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], axis=-1)
    return np.broadcast_to(xy, (k, a.size, 2)).copy()


SQUARE = [0.0, math.pi / 2, math.pi, 3 * math.pi / 2]
CENTER = (3.0, -2.0)


@pytest.fixture
def square_log() -> RunLog:
    return make_log(circle_xy(SQUARE, center=CENTER), target_xy=CENTER)


# ----------------------------------------------------------------------------- formation


def test_square_formation_anchors(square_log):
    s = metrics.summarize(square_log)
    d = s["distance_to_target_m"]
    for key in ("mean", "min", "max"):
        assert d[key] == pytest.approx(R_T, abs=TOL)
    assert d["per_robot_mean"] == pytest.approx([R_T] * 4, abs=TOL)
    assert s["encirclement_error"] == pytest.approx(0.0, abs=TOL)
    assert s["max_angular_gap_ratio"] == pytest.approx(1.0, abs=TOL)
    assert s["min_robot_distance_m"] == pytest.approx(R_T * math.sqrt(2.0), abs=TOL)
    assert s["robots"] == 4
    assert s["window_s"] == [60.0, 110.0]
    assert (s["scenario"], s["seed"], s["clock"]) == ("synthetic", 7, "inprocess")
    for value in s["rmse"].values():
        assert value == pytest.approx(0.0, abs=TOL)
    assert s["tau1_saturated_fraction"] == {"run": 0.0, "window": 0.0}
    assert s["tau2_saturated_fraction"] == {"run": 0.0, "window": 0.0}
    assert s["reversing_fraction_window"] == 0.0
    assert s["target_speed_final_mps"] == 0.0
    assert s["membership_events"] == []


def test_summary_keys_exact(square_log):
    assert set(metrics.summarize(square_log)) == {
        "scenario", "robots", "seed", "clock", "window_s", "distance_to_target_m",
        "encirclement_error", "max_angular_gap_ratio", "min_robot_distance_m", "rmse",
        "tau1_saturated_fraction", "tau2_saturated_fraction", "reversing_fraction_window",
        "target_speed_final_mps", "membership_events", "min_clearance_m", "collisions",
    }


def test_radius_5_5_gives_encirclement_error_0_1():
    log = make_log(circle_xy(SQUARE, radius=5.5))
    s = metrics.summarize(log)
    assert s["encirclement_error"] == pytest.approx(0.1, abs=TOL)
    assert s["distance_to_target_m"]["mean"] == pytest.approx(5.5, abs=TOL)


def test_encirclement_error_is_rms_over_robots():
    # two robots at 4 m (error -0.2), two at 6 m (+0.2): RMS 0.2, mean distance still 5
    xy = np.concatenate([circle_xy([0.0, math.pi], radius=4.0),
                         circle_xy([math.pi / 2, 3 * math.pi / 2], radius=6.0)], axis=1)
    s = metrics.summarize(make_log(xy))
    assert s["encirclement_error"] == pytest.approx(0.2, abs=TOL)
    assert s["distance_to_target_m"]["mean"] == pytest.approx(5.0, abs=TOL)
    assert s["distance_to_target_m"]["min"] == pytest.approx(4.0, abs=TOL)
    assert s["distance_to_target_m"]["max"] == pytest.approx(6.0, abs=TOL)


def test_known_gap():
    # angles 0, pi/4, pi, 3pi/2: gaps pi/4, 3pi/4, pi/2, pi/2 -> largest 3pi/4 over pi/2 = 1.5
    log = make_log(circle_xy([0.0, math.pi / 4, math.pi, 3 * math.pi / 2], center=CENTER),
                   target_xy=CENTER)
    assert metrics.summarize(log)["max_angular_gap_ratio"] == pytest.approx(1.5, abs=TOL)


def test_gap_uses_last_tick_and_robots_present_there():
    xy = circle_xy([0.0, 2 * math.pi / 3, 4 * math.pi / 3, math.pi / 3])
    xy[-1, 3] = np.nan  # robot 4 has left at the end: the three left are evenly spread
    xy[:-1, 1] = xy[0, 0]  # before the end robot 2 sat on robot 1 (ignored)
    assert metrics.summarize(make_log(xy))["max_angular_gap_ratio"] == pytest.approx(1.0, abs=TOL)


def test_angular_gap_ratio_helper():
    target = np.array([1.0, 1.0])
    assert metrics.angular_gap_ratio(np.array([[2.0, 1.0]]), target) is None
    assert metrics.angular_gap_ratio(np.zeros((0, 2)), target) is None
    two_same = np.array([[2.0, 1.0], [3.0, 1.0]])
    assert metrics.angular_gap_ratio(two_same, target) == pytest.approx(2.0, abs=TOL)
    with_absent = np.array([[2.0, 1.0], [np.nan, np.nan], [0.0, 1.0]])
    assert metrics.angular_gap_ratio(with_absent, target) == pytest.approx(1.0, abs=TOL)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-math.pi, math.pi, allow_nan=False), min_size=2, max_size=32))
def test_angular_gap_ratio_bounds(angles):
    xy = circle_xy(angles, k=1)[0]
    ratio = metrics.angular_gap_ratio(xy, np.zeros(2))
    assert type(ratio) is float
    n = len(angles)
    assert 1.0 - 1e-9 <= ratio <= n + 1e-9  # largest gap >= mean gap, <= full turn


def test_single_robot_has_no_pair_metrics():
    s = metrics.summarize(make_log(circle_xy([0.0])))
    assert s["max_angular_gap_ratio"] is None
    assert s["min_robot_distance_m"] is None
    assert s["rmse"]["robot_robot_position_m"] is None
    assert s["robots"] == 1
    assert s["distance_to_target_m"]["mean"] == pytest.approx(R_T, abs=TOL)


# ----------------------------------------------------------------------------- presence


def test_robot_absent_first_half():
    xy = np.concatenate([circle_xy([0.0, math.pi / 2, math.pi]),
                         circle_xy([3 * math.pi / 2], radius=7.0)], axis=1)
    half = K // 2  # 240: robot 4 joins at t = 60 s exactly, present on all window ticks
    xy[:half, 3] = np.nan
    s = metrics.summarize(make_log(xy, window_s=(0.0, DURATION_S)))
    n_present = 3 * K + (K - half)
    expected_mean = (3 * K * 5.0 + (K - half) * 7.0) / n_present
    d = s["distance_to_target_m"]
    assert d["mean"] == pytest.approx(expected_mean, abs=TOL)
    assert d["min"] == pytest.approx(5.0, abs=TOL)
    assert d["max"] == pytest.approx(7.0, abs=TOL)
    assert d["per_robot_mean"] == pytest.approx([5.0, 5.0, 5.0, 7.0], abs=TOL)
    expected_rms = math.sqrt((K - half) * 0.4**2 / n_present)
    assert s["encirclement_error"] == pytest.approx(expected_rms, abs=TOL)
    assert s["robots"] == 4


def test_slot_never_present_and_slot_outside_window():
    xy = circle_xy(SQUARE + [0.5])
    xy[:, 3] = np.nan  # slot 4 never present
    xy[200:, 4] = np.nan  # slot 5 leaves at t = 50 s, before the window
    s = metrics.summarize(make_log(xy))
    assert s["robots"] == 4
    assert s["distance_to_target_m"]["per_robot_mean"][3:] == [None, None]
    # left at the end: 0, pi/2, pi -> largest gap pi over 2 pi / 3
    assert s["max_angular_gap_ratio"] == pytest.approx(1.5, abs=TOL)


def test_min_robot_distance_over_whole_run_and_absent_pairs():
    xy = circle_xy([0.0, math.pi])
    xy[100, 1] = xy[100, 0] + [0.0, 1.25]  # a close pass at one tick
    assert metrics.summarize(make_log(xy))["min_robot_distance_m"] == pytest.approx(1.25,
                                                                                   abs=TOL)
    never_together = circle_xy([0.0, 0.1])
    never_together[:200, 1] = np.nan
    never_together[200:, 0] = np.nan
    assert metrics.min_robot_distance(make_log(never_together).robots) is None


def test_chunking_does_not_change_results():
    rng = np.random.default_rng(3)
    xy = rng.normal(scale=10.0, size=(37, 6, 2))
    xy[5:9, 2] = np.nan
    log = make_log(xy)
    log.est_rel = log.est_rel + rng.normal(scale=0.1, size=log.est_rel.shape)
    mask = np.ones(37, dtype=bool)
    assert metrics.min_robot_distance(log.robots, chunk_elements=1) == pytest.approx(
        metrics.min_robot_distance(log.robots), abs=TOL)
    assert metrics.robot_robot_rmse(log.robots, log.est_rel, mask, chunk_elements=1) == (
        pytest.approx(metrics.robot_robot_rmse(log.robots, log.est_rel, mask), abs=TOL))


# ----------------------------------------------------------------------------- estimators


def test_known_estimation_errors():
    log = make_log(circle_xy(SQUARE))
    late = slice(K_LATE, None)
    log.est_rel[late, 0, 1] += [0.3, 0.4]  # |e| = 0.5 on one of the pairs
    log.est_rel[late, 2, 3] = np.nan  # robot 3 has no filter for robot 4: not counted
    log.est_rel[:K_LATE] += 100.0  # transient before 10 s: ignored
    log.est_target[late, 0, 0] += 0.6  # |e| = 1 for robot 1 of 4
    log.est_target[late, 0, 2] += 0.8
    log.est_target[late, :, 1] += 9.0  # velocity error: not a position error
    log.est_force[late, :, 0] += 0.2  # every robot 0.2 N off
    log.est_force[:K_LATE] += 50.0
    r = metrics.summarize(log)["rmse"]
    assert r["robot_robot_position_m"] == pytest.approx(0.5 / math.sqrt(11.0), abs=TOL)
    assert r["robot_target_position_m"] == pytest.approx(0.5, abs=TOL)
    assert r["escape_force_n"] == pytest.approx(0.2, abs=TOL)


def test_estimates_of_absent_robots_are_not_counted():
    xy = circle_xy(SQUARE)
    xy[:, 3] = [50.0, 50.0]
    xy[K_LATE:, 3] = np.nan  # robot 4 leaves at 10 s ...
    log = make_log(xy)
    log.est_rel[K_LATE:, 0, 3] = [1.0, 1.0]  # ... but robot 1 keeps a stale filter for it
    log.est_force[K_LATE:, 3] = 7.0  # finite garbage in an absent slot
    r = metrics.summarize(log)["rmse"]
    assert r["robot_robot_position_m"] == pytest.approx(0.0, abs=TOL)
    assert r["escape_force_n"] == pytest.approx(0.0, abs=TOL)


def test_no_estimates_gives_none():
    log = make_log(circle_xy(SQUARE))
    log.est_rel[:] = np.nan
    log.est_target[:] = np.nan
    log.est_force[:] = np.nan
    assert metrics.summarize(log)["rmse"] == {
        "robot_robot_position_m": None, "robot_target_position_m": None, "escape_force_n": None}


# ----------------------------------------------------------------------------- actuators


def test_saturated_fractions():
    log = make_log(circle_xy(SQUARE), tau1_max=1.0, tau2_max=5.0)
    log.u[240:490, 0, 0] = 1.0  # exactly at the limit counts: 201 window ticks of robot 1
    log.u[:100, 1, 0] = -3.0  # negative side, outside the window
    log.u[:, 2, 0] = 0.999999  # just below: never
    log.u[300:310, 3, 1] = -5.0  # u2 on 10 window ticks
    s = metrics.summarize(log)
    steps = K * 4
    assert s["tau1_saturated_fraction"]["run"] == pytest.approx((241 + 100) / steps, abs=TOL)
    assert s["tau1_saturated_fraction"]["window"] == pytest.approx(201 / (N_WINDOW * 4), abs=TOL)
    assert s["tau2_saturated_fraction"]["run"] == pytest.approx(10 / steps, abs=TOL)
    assert s["tau2_saturated_fraction"]["window"] == pytest.approx(10 / (N_WINDOW * 4), abs=TOL)


def test_saturation_denominator_is_present_robot_steps():
    xy = circle_xy(SQUARE[:2])
    xy[: K // 2, 1] = np.nan  # robot 2 absent for ticks 0..239
    log = make_log(xy)
    log.u[:, 0, 0] = 2.0  # robot 1 always saturated
    s = metrics.summarize(log)
    assert s["tau1_saturated_fraction"]["run"] == pytest.approx(K / (K + K - K // 2), abs=TOL)
    assert s["tau1_saturated_fraction"]["window"] == pytest.approx(0.5, abs=TOL)


def test_reversing_fraction():
    log = make_log(circle_xy(SQUARE))
    log.robots[240:290, 0, 6] = -0.1  # 50 window ticks reversing
    log.robots[:240, 1, 6] = -1.0  # before the window: ignored
    log.robots[K_WINDOW, 2, 6] = -0.05  # exactly at the threshold: not reversing
    s = metrics.summarize(log)
    assert s["reversing_fraction_window"] == pytest.approx(50 / (N_WINDOW * 4), abs=TOL)


# ----------------------------------------------------------------------------- target, misc


def test_target_speed_final():
    log = make_log(circle_xy(SQUARE))
    log.target[:, 1] = 1.0
    log.target[440:, 1] = 1.2  # t >= 110 s: the last 10 s
    log.target[440:, 3] = 1.6  # |v| = 2
    assert metrics.summarize(log)["target_speed_final_mps"] == pytest.approx(2.0, abs=TOL)


def test_membership_copied(square_log):
    events = [{"t_s": 12.5, "robot": 3, "event": "leave"},
              {"t_s": 30.0, "robot": np.int64(3), "event": "join"}]
    log = dataclasses.replace(square_log, membership=events)
    out = metrics.summarize(log)["membership_events"]
    assert out == events
    assert out is not events and out[0] is not events[0]
    assert type(out[1]["robot"]) is int


def test_empty_window_is_none_and_strict_json(square_log):
    log = dataclasses.replace(square_log, window_s=(500.0, 600.0))
    s = metrics.summarize(log)
    assert s["distance_to_target_m"]["mean"] is None
    assert s["distance_to_target_m"]["per_robot_mean"] == [None] * 4
    assert s["encirclement_error"] is None
    assert s["tau1_saturated_fraction"]["window"] is None
    assert s["reversing_fraction_window"] is None
    json.dumps(s, allow_nan=False)
    json.dumps(metrics.summarize(square_log), allow_nan=False)


def _assert_plain_json(value, where="summary"):
    if isinstance(value, dict):
        for key, v in value.items():
            assert isinstance(key, str), where
            _assert_plain_json(v, f"{where}.{key}")
    elif isinstance(value, list):
        for n, v in enumerate(value):
            _assert_plain_json(v, f"{where}[{n}]")
    else:
        assert value is None or type(value) in (str, int, float, bool), (where, type(value))
        if isinstance(value, float):
            assert math.isfinite(value), where


def test_summary_values_are_plain_python(square_log):
    log = dataclasses.replace(square_log, membership=[{"t_s": 1.0, "robot": 0, "event": "join"}])
    _assert_plain_json(metrics.summarize(log))
    xy = circle_xy(SQUARE)
    xy[::3, 1] = np.nan
    _assert_plain_json(metrics.summarize(make_log(xy)))


def test_window_mask_inclusive():
    t = np.array([59.75, 60.0, 85.0, 110.0, 110.25])
    assert metrics.window_mask(t, (60.0, 110.0)).tolist() == [False, True, True, True, False]
