"""Bodies (issue 14): exact footprint tests, the contact response, the proximity sensor and the
safety layer. Closed forms for the geometry; the crash scenario for the physics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent import control
from agent import protocol as P
from agent.brain import Brain
from agent.params import ControlParams, RobotParams, RunParams, Scenario, SensorParams
from tools.metrics import summarize
from tools.scenario_files import load_scenario
from tools.sim import run
from world import collide
from world.core import World

HL, HW, R = 1.0, 0.5, 0.5  # car half extents (d, width / 2) and target radius, the defaults
EXACT = 1e-12  # closed forms, floating point only
SAMPLED_TOL_M = 0.01  # boundary sampling at <= 0.0135 m spacing (150 points an edge)
NOISE_RTOL = 0.1  # sample std vs sigma over 2000 draws (3 sigma of the std estimate ~ 0.05)
ENERGY_TOL = 1e-12


# ------------------------------------------------------------------------------ geometry


@pytest.mark.parametrize(
    ("b", "expected"),
    [
        ((3.0, 0.0, 0.0), 1.0),  # end to end, aligned: 3 - 2 hl
        ((0.0, 1.5, 0.0), 0.5),  # side by side: 1.5 - 2 hw
        ((2.0, 0.0, 0.0), 0.0),  # touching end to end
        ((0.0, 1.0, math.pi), 0.0),  # touching side by side (b reversed)
        ((1.5, 0.0, 0.0), -0.5),  # overlap 0.5 along x (the smallest separating translation)
        ((0.0, 0.0, math.pi / 2), -1.5),  # a cross: no vertex inside the other, overlap 1.5
        ((2.3, 1.4, 0.0), 0.5),  # corner to corner: hypot(0.3, 0.4)
        ((2.0, 0.0, math.pi / 2), 0.5),  # b across: its half width along x is hw = 0.5
        ((3.0, 0.0, math.pi / 4), 3.0 - 1.0 - 1.5 / math.sqrt(2.0)),  # b's corner at a's end face
    ],
)
def test_rect_rect_closed_forms(b, expected):
    a = (0.0, 0.0, 0.0)
    assert collide.rect_rect(a, b, HL, HW) == pytest.approx(expected, abs=EXACT)
    assert collide.rect_rect(b, a, HL, HW) == pytest.approx(expected, abs=EXACT)
    # rotating and translating the pair together changes nothing
    th, ox, oy = 0.7, -3.0, 12.0
    c, s = math.cos(th), math.sin(th)

    def move(p):
        return (ox + c * p[0] - s * p[1], oy + s * p[0] + c * p[1], p[2] + th)

    assert collide.rect_rect(move(a), move(b), HL, HW) == pytest.approx(expected, abs=1e-9)
    vec = collide.rect_rect_np(np.array([a, move(a)]), np.array([b, move(b)]), HL, HW)
    np.testing.assert_allclose(vec, [expected, expected], atol=1e-9)


@pytest.mark.parametrize(
    ("centre", "expected"),
    [((2.5, 0.0), 1.0), ((0.0, -2.0), 1.0), ((1.3, 0.9), 0.0), ((1.0 + 3.0, 0.5 + 4.0), 4.5), ((0.5, 0.0), -1.0)],
)
def test_rect_disc_closed_forms(centre, expected):
    assert collide.rect_disc((0.0, 0.0, 0.0), centre[0], centre[1], R, HL, HW) == pytest.approx(expected, abs=EXACT)
    assert collide.signed_distance((centre[0], centre[1], None), (0.0, 0.0, 0.0), HL, HW, R) == pytest.approx(
        expected, abs=EXACT)


def _boundary(pose, n=150):
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    t = np.linspace(-1.0, 1.0, n)
    u = np.concatenate([t * HL, np.full(n, HL), t * HL, np.full(n, -HL)])
    w = np.concatenate([np.full(n, HW), t * HW, np.full(n, -HW), t * HW])
    return np.stack([x + u * c - w * s, y + u * s + w * c], axis=1)


def test_rect_rect_matches_sampled_boundaries_on_random_pairs():
    """Separated pairs: the exact gap equals the least distance between densely sampled
    boundaries; overlapping pairs: a boundary point of one lies inside the other."""
    rng = np.random.default_rng(14)
    checked = 0
    for _ in range(40):
        a = (0.0, 0.0, rng.uniform(-math.pi, math.pi))
        b = (rng.uniform(-3.5, 3.5), rng.uniform(-3.5, 3.5), rng.uniform(-math.pi, math.pi))
        d = collide.rect_rect(a, b, HL, HW)
        pa, pb = _boundary(a), _boundary(b)
        if d > 0.01:
            gap = np.min(np.hypot(*(pa[:, None, :] - pb[None, :, :]).transpose(2, 0, 1)))
            assert d == pytest.approx(gap, abs=SAMPLED_TOL_M), (a, b)
            checked += 1
        elif d < -0.01:
            inside = [collide.point_rect(px, py, b[0], b[1], math.cos(b[2]), math.sin(b[2]), HL, HW) < 0 for px, py in pa]
            assert any(inside), (a, b)
    assert checked >= 12


def test_min_clearance_over_a_log_is_the_smallest_pair():
    robots = np.full((3, 3, 8), np.nan)
    robots[:, 0, [0, 2, 4]] = [0.0, 0.0, 0.0]
    robots[:, 1, [0, 2, 4]] = [[3.0, 0.0, 0.0], [2.4, 0.0, 0.0], [5.0, 0.0, 0.0]]  # gaps 1.0, 0.4, 3.0
    target = np.zeros((3, 4))
    target[:, 0], target[:, 2] = 0.0, 5.0  # 5 - 0.5 - 0.5 = 4.0 from robot 0
    assert collide.min_clearance(robots, target, HL, HW, R) == pytest.approx(0.4, abs=EXACT)


def test_min_clearance_equals_brute_force_over_every_pair_and_tick():
    rng = np.random.default_rng(7)
    K, N = 300, 6
    robots = rng.uniform(-6.0, 6.0, (K, N, 8))
    robots[20:90, 2] = np.nan  # a robot absent for a while
    target = np.zeros((K, 4))
    target[:, 0], target[:, 2] = rng.uniform(-6.0, 6.0, K), rng.uniform(-6.0, 6.0, K)
    p = robots[..., [0, 2, 4]]
    iu, ju = np.triu_indices(N, 1)
    with np.errstate(invalid="ignore"):
        brute = min(np.nanmin(collide.rect_rect_np(p[:, iu], p[:, ju], HL, HW)),
                    np.nanmin(collide.rect_disc_np(p, target[:, None, 0], target[:, None, 2], R, HL, HW)))
    assert collide.min_clearance(robots, target, HL, HW, R) == brute
    far = robots.copy()
    far[..., 0] += np.arange(N) * 100.0  # every pair far apart: the filter skips almost all
    with np.errstate(invalid="ignore"):
        brute = min(np.nanmin(collide.rect_rect_np(far[..., [0, 2, 4]][:, iu], far[..., [0, 2, 4]][:, ju], HL, HW)),
                    np.nanmin(collide.rect_disc_np(far[..., [0, 2, 4]], target[:, None, 0], target[:, None, 2], R, HL, HW)))
    assert collide.min_clearance(far, target, HL, HW, R) == brute


# ------------------------------------------------------------------------------ contact


@pytest.fixture(scope="module")
def crash():
    sc = load_scenario("crash")
    return sc, run(sc)


def _kinetic(sc, X):
    """Translational + yaw kinetic energy of a car state (robot.m, robot.inertia)."""
    return 0.5 * sc.robot.m * (X[1] ** 2 + X[3] ** 2) + 0.5 * sc.robot.inertia * X[5] ** 2


def test_crash_records_exactly_one_contact_with_sane_physics(crash):
    sc, log = crash
    s = summarize(log)
    assert len(s["collisions"]) == 1, s["collisions"]
    c = s["collisions"][0]
    assert c["bodies"] == [0, 1] and c["relative_speed_mps"] > 1.0, c
    assert np.all(np.isfinite(log.robots)) and np.all(np.isfinite(log.target))
    # no overlap at any tick, so none grows: the bodies stop where they first touch
    assert s["min_clearance_m"] >= 0.0 and s["min_clearance_m"] < 1e-3, s["min_clearance_m"]
    p = log.robots[..., [0, 2, 4]]
    clearance = collide.rect_rect_np(p[:, 0], p[:, 1], HL, HW)
    assert np.all(clearance >= 0.0)
    # energy not created: both cars at rest right after the contact, moving before
    k = int(round(c["t_s"] / sc.run.dt_s))
    before = sum(_kinetic(sc, log.robots[k - 1, i]) for i in (0, 1))
    after = sum(_kinetic(sc, log.robots[k, i]) for i in (0, 1))
    assert before > 1.0 and after <= ENERGY_TOL, (before, after)
    assert log.robots[k, 0, 6] == 0.0 and log.robots[k, 1, 6] == 0.0  # v = 0


def test_response_none_lets_the_bodies_through_and_still_records_the_contact():
    sc = load_scenario("crash", sets=["contact.response=none", "run.duration_s=4.0", "run.window_s=[0.0, 4.0]"])
    s = summarize(run(sc))
    assert len(s["collisions"]) == 1 and s["collisions"][0]["bodies"] == [0, 1]
    assert s["min_clearance_m"] < -0.3, s["min_clearance_m"]  # they overlapped: the literal paper


def test_the_stop_keeps_three_bodies_apart():
    """Three cars driven into one point (v = 3 m/s each, no controller): every pair that
    touches gets its event, no footprint overlaps at any tick, nothing gains speed."""
    sc = Scenario(run=RunParams(robots=3))
    w = World(sc)
    for i, (x, y, th) in enumerate([(-3.0, 0.0, 0.0), (3.0, 0.0, math.pi), (0.0, -3.0, math.pi / 2)]):
        w.add_robot(i, np.array([x, 3.0 * math.cos(th), y, 3.0 * math.sin(th), th, 0.0, 3.0, 0.0]))
    w.target = np.array([0.0, 0.0, 30.0, 0.0])
    speed0 = 3.0
    for _ in range(40):
        w.step({i: (0.0, 5.0) for i in range(3)})  # full throttle, straight
        poses = {i: tuple(w.robots[i][[0, 2, 4]]) for i in range(3)}
        for a in range(3):
            for b in range(a + 1, 3):
                assert collide.rect_rect(poses[a], poses[b], HL, HW) >= 0.0
        assert all(np.all(np.isfinite(w.robots[i])) for i in range(3))
    pairs = {(a, b) for _, a, b, _ in w.contacts}
    # robot 2 reaches the crossing between 0 and 1 and stops both: one event per pair
    assert pairs == {(0, 2), (1, 2)} and len(w.contacts) == len(pairs), w.contacts
    assert all(speed <= 2 * (speed0 + 0.05 * 40 * 1.0) for *_, speed in w.contacts)


def test_the_stop_settles_bodies_that_push_each_other_back_in_turn():
    """Cover with 8 robots, seed 13, no safety layer: robot 0 touches robot 7 at t = 2.65 s,
    then robot 4 at 4.45 s while 7 still holds it, and moving it back for one pair pushes it
    into the other (a second round of the response, seen at 4.45-5.0 s; before the fix the
    last round left two bodies overlapping by 0.2 m). No footprint overlaps at any tick."""
    log = run(load_scenario("cover", robots=8, seed=13, duration=6.0, sets=["control.safety=false"]))
    s = summarize(log)
    assert [c["bodies"] for c in s["collisions"]] == [[0, 7], [0, 4]], s["collisions"]
    assert s["min_clearance_m"] >= 0.0, s["min_clearance_m"]


def test_a_pair_that_overlaps_already_is_left_as_it_is():
    """Two cars placed inside each other (0.5 m deep), driving apart at 1 m/s: the stop response
    has no pose to take them back to, so they go on and part (before session 17 the fallback
    round took every pair still overlapping back to t_k, itself included: they stood frozen)."""
    sc = Scenario(run=RunParams(robots=2))
    w = World(sc)
    w.add_robot(0, np.array([0.0, -1.0, 0.0, 0.0, math.pi, 0.0, 1.0, 0.0]))
    w.add_robot(1, np.array([1.5, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]))
    w.target = np.array([0.0, 0.0, 30.0, 0.0])
    start = [w.robots[i][0] for i in (0, 1)]
    for _ in range(20):  # 1 s
        w.step({0: (0.0, 0.0), 1: (0.0, 0.0)})
    moved = [abs(w.robots[i][0] - start[i]) for i in (0, 1)]
    assert min(moved) > 0.5, moved
    poses = [tuple(w.robots[i][[0, 2, 4]]) for i in (0, 1)]
    assert collide.rect_rect(poses[0], poses[1], HL, HW) > 0.0
    assert [(a, b) for _, a, b, _ in w.contacts] == [(0, 1)]  # one event: they were touching


@pytest.mark.parametrize("n", [16, 32, 64])
def test_spawned_robots_never_start_inside_each_other(n):
    """The spawn rule's default box holds about a dozen robots 3 m apart; a crowd's later
    robots find room in a wider box (before session 17 they took their 200th draw wherever it
    fell: 17 overlapping pairs at t = 0 in the 32-robot hunt, the deepest 1.1 m)."""
    sc = load_scenario("hunt", robots=n)
    w = World(sc)
    for i in range(n):
        w.add_robot(i)
    ini = sc.initial
    p = np.array([w.robots[i][[0, 2, 4]] for i in range(n)])
    iu, ju = np.triu_indices(n, 1)
    centre = np.hypot(p[ju, 0] - p[iu, 0], p[ju, 1] - p[iu, 1])
    assert centre.min() >= ini.spawn_min_separation, centre.min()
    assert collide.rect_rect_np(p[iu], p[ju], HL, HW).min() > 0.0
    # the first dozen found room in the box itself (their spawn is the one before the change)
    cx, cy = sc.initial.target[0] + ini.spawn_center[0], sc.initial.target[2] + ini.spawn_center[1]
    first = p[:12]
    assert np.all(np.abs(first[:, 0] - cx) <= ini.spawn_half_extent[0])
    assert np.all(np.abs(first[:, 1] - cy) <= ini.spawn_half_extent[1])


def test_robots_joining_a_running_hunt_never_start_inside_each_other():
    """Joiners spawn in the join box (4 x 8 m, 9 m behind the target), which holds about three
    cars 3 m apart: ten at one tick must find room around it, none inside another body."""
    sc = load_scenario("hunt")
    w = World(sc)
    for i in range(4):
        w.add_robot(i)
    w.step({})
    for i in range(4, 14):
        w.add_robot(i)
    n = len(w.robots)
    p = np.array([w.robots[i][[0, 2, 4]] for i in range(n)])
    iu, ju = np.triu_indices(n, 1)
    assert np.hypot(p[ju, 0] - p[iu, 0], p[ju, 1] - p[iu, 1]).min() >= sc.initial.spawn_min_separation
    assert collide.rect_rect_np(p[iu], p[ju], HL, HW).min() > 0.0
    assert collide.rect_disc_np(p, w.target[0], w.target[2], R, HL, HW).min() > 0.0


def test_a_spawn_box_around_the_target_keeps_the_robots_off_it():
    """A spawn box centred on the target (6 x 6 m, eight robots): every robot starts at least
    spawn_min_separation from the target's centre, none on its disc (the rule checked only
    the robots until session 17; a widened box may reach the target too)."""
    sc = load_scenario("hunt", robots=8, sets=["initial.spawn_center=[0.0, 0.0]", "initial.spawn_half_extent=[3.0, 3.0]"])
    w = World(sc)
    for i in range(8):
        w.add_robot(i)
    p = np.array([w.robots[i][[0, 2, 4]] for i in range(8)])
    tx, ty = w.target[0], w.target[2]
    assert np.hypot(p[:, 0] - tx, p[:, 1] - ty).min() >= sc.initial.spawn_min_separation
    assert collide.rect_disc_np(p, tx, ty, R, HL, HW).min() > 0.0


# ------------------------------------------------------------------------------ proximity


def _two_robot_world(sensors=SensorParams(), gap=1.5):
    sc = Scenario(run=RunParams(robots=2), sensors=sensors)
    w = World(sc)
    w.add_robot(0, np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    w.add_robot(1, np.array([2.0 * HL + gap, 0.0, 0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.0]))  # across
    w.target = np.array([0.0, 0.0, 20.0, 0.0])  # far beyond the sensor
    return w


def test_proximity_sees_the_nearest_point_of_a_body_within_its_radius_only():
    w = _two_robot_world()
    s = w.sense()
    # robot 1 stands across 3.5 m ahead: the nearest point of its footprint to robot 0's
    # centre is 3.5 - hw = 3.0 m ahead, bearing 0; robot 0's nearest point to robot 1's
    # centre is its front face, 3.5 - hl = 2.5 m behind (bearing pi)
    (r0, b0), = s[0].proximity
    (r1, b1), = s[1].proximity
    sig = w.sc.sensors
    assert abs(r0 - 3.0) < 5 * sig.sigma_prox_R and abs(b0) < 5 * sig.sigma_prox_psi
    assert abs(r1 - 2.5) < 5 * sig.sigma_prox_R and abs(abs(b1) - math.pi) < 5 * sig.sigma_prox_psi
    far = _two_robot_world(gap=5.0).sense()  # 5.5 m from centre to the nearest point > 4 m
    assert far[0].proximity == () and far[1].proximity == ()
    off = _two_robot_world(SensorParams(proximity_radius_m=0.0)).sense()
    assert off[0].proximity == ()
    # the sensor has its own generator: the camera and tracer noise are those without it
    assert (off[0].camera, off[0].tracer) == (s[0].camera, s[0].tracer)


def test_proximity_noise_has_the_documented_sigma():
    w = _two_robot_world()
    draws = np.array([w._proximity()[0][0] for _ in range(2000)])
    sig = w.sc.sensors
    assert np.std(draws[:, 0]) == pytest.approx(sig.sigma_prox_R, rel=NOISE_RTOL)
    assert np.std(draws[:, 1]) == pytest.approx(sig.sigma_prox_psi, rel=NOISE_RTOL)
    assert abs(np.mean(draws[:, 0]) - 3.0) < 4 * sig.sigma_prox_R / math.sqrt(2000)


def test_proximity_in_numpy_returns_the_same_floats_as_pair_by_pair(monkeypatch):
    """World._proximity's numpy path (from PROXIMITY_NUMPY_MIN_ROBOTS robots, issue 15) against
    the pair-by-pair one: the same returns, equal as floats, over random crowds of 2-40 cars
    with the target among them."""
    from world import core

    rng = np.random.default_rng(11)
    returns = 0
    for _ in range(60):
        n = int(rng.integers(2, 41))
        w = World(Scenario(run=RunParams(robots=n)))
        span = rng.uniform(2.0, 15.0)
        for i in range(n):
            w.add_robot(i, np.array([rng.uniform(-span, span), 0.0, rng.uniform(-span, span), 0.0,
                                     rng.uniform(-7.0, 7.0), 0.0, 0.0, 0.0]))
        w.target = np.array([rng.uniform(-span, span), 0.0, rng.uniform(-span, span), 0.0])
        ids = w.ids()
        states = [w.robots[i].tolist() for i in ids]
        R_p = w.sc.sensors.proximity_radius_m
        scalar = w._proximity_pairs(ids, states, R_p)
        assert w._proximity_pairs_numpy(ids, states, R_p) == scalar
        returns += sum(map(len, scalar.values()))
        twin = World(w.sc)  # the same generators: the noisy returns must agree too
        for i in ids:
            twin.add_robot(i, w.robots[i].copy())
        twin.target = w.target.copy()
        monkeypatch.setattr(core, "PROXIMITY_NUMPY_MIN_ROBOTS", 2)
        fast = w._proximity()
        monkeypatch.setattr(core, "PROXIMITY_NUMPY_MIN_ROBOTS", 10**9)
        assert twin._proximity() == fast
    assert returns > 1000  # the crowds were crowded


# ------------------------------------------------------------------------------ safety layer


def _stopping(vc, c):
    return vc * c.safety_reaction_s + vc * vc / (2.0 * c.safety_decel)


def test_safety_acceleration_is_none_unless_a_return_is_within_its_stopping_envelope():
    """Closed forms of control.safety_acceleration for returns straight ahead (theta = 0),
    own velocity 1 m/s along +x, nothing on the radio: a body at rest, v_c = 1 m/s."""
    c, r = ControlParams(), RobotParams()
    d0, d_s = c.safety_min_clearance_m, c.safety_clearance_m
    reach = d0 + _stopping(1.0, c) + 2.0 * d_s  # the envelope ahead of the front face
    far = ((r.d + reach + 0.01, 0.0), (0.5 * r.width_m + d0 + 2.0 * d_s + 0.01, math.pi / 2))  # ahead; abeam, not closing
    assert control.safety_acceleration(far, 0.0, (1.0, 0.0), [], None, (2.0, 1.0), c, r, R) is None
    # m = 1.5 d_s, the outer band: half the law's +x component removed, nothing else
    outer = ((r.d + reach - 0.5 * d_s, 0.0),)
    ax, ay, hold = control.safety_acceleration(outer, 0.0, (1.0, 0.0), [], None, (2.0, 1.0), c, r, R)
    assert (ax, ay, hold) == (pytest.approx(1.0, abs=EXACT), pytest.approx(1.0, abs=EXACT), False)
    # the law pulling away from the body: the outer band leaves it alone
    assert control.safety_acceleration(outer, 0.0, (1.0, 0.0), [], None, (-2.0, 1.0), c, r, R) is None
    # m = d_s / 2, the inner band: w = 1/2; the law's +x component removed; the push and
    # the brake on v_c = 1 m/s; the y component untouched; no hold (m > 0)
    near = ((r.d + reach - 1.5 * d_s, 0.0),)
    ax, ay, hold = control.safety_acceleration(near, 0.0, (1.0, 0.0), [], None, (2.0, 1.0), c, r, R)
    assert ax == pytest.approx(-(c.safety_gain * 0.5 + c.safety_brake * 0.5 * 1.0), abs=EXACT)
    assert ay == pytest.approx(1.0, abs=EXACT)
    assert not hold


def test_safety_acceleration_takes_the_closing_speed_of_the_body_it_matches():
    """A return 0.2 m inside d_0 + d_s: a teammate estimated there and moving with the own
    robot (relative velocity 0) gets the gentle push of a body at rest relative to us; the
    same return unmatched is a body at rest in the world, closing at the own 1 m/s: full
    weight (w = 2), the law's approach removed, and hold; a teammate closing at 0.5 m/s
    relative in between; the target filter matches the same way."""
    c, r = ControlParams(), RobotParams()
    d0, d_s = c.safety_min_clearance_m, c.safety_clearance_m
    clear = d0 + d_s - 0.2
    ret = ((r.d + clear, 0.0),)
    centre = r.d + clear + 1.0  # the teammate's estimated centre, 1 m beyond its nearest point
    law = (2.0, 0.0)
    with_us = [[centre, 0.0, 0.0, 0.0]]
    ax, ay, hold = control.safety_acceleration(ret, 0.0, (1.0, 0.0), with_us, None, law, c, r, R)
    w = 1.0 - (clear - d0) / d_s
    assert ax == pytest.approx(-c.safety_gain * w, abs=EXACT) and ay == 0.0 and not hold
    ax, _, hold = control.safety_acceleration(ret, 0.0, (1.0, 0.0), [], None, law, c, r, R)
    assert ax == pytest.approx(-(c.safety_gain * 2.0 + c.safety_brake * 2.0 * 1.0), abs=EXACT) and hold
    closing = [[centre, -0.5, 0.0, 0.0]]
    m = clear - d0 - _stopping(0.5, c)
    w = min(2.0, 1.0 - m / d_s)
    ax, _, _ = control.safety_acceleration(ret, 0.0, (1.0, 0.0), closing, None, law, c, r, R)
    assert ax == pytest.approx(2.0 - min(1.0, 2.0 - m / d_s) * 2.0 - (c.safety_gain * w + c.safety_brake * w * 0.5),
                               abs=EXACT)
    # beyond the gate the teammate does not match: the body is at rest again
    gone = [[centre + RobotParams().width_m + c.safety_gate_m + 1.0, 0.0, 0.0, 0.0]]
    assert control.safety_acceleration(ret, 0.0, (1.0, 0.0), gone, None, law, c, r, R)[2]
    target = [r.d + clear + 0.5, 0.0, 0.0, 0.0]  # the target disc's centre, r_t beyond the return
    ax_t, _, hold = control.safety_acceleration(ret, 0.0, (1.0, 0.0), [], target, law, c, r, R)
    assert ax_t == pytest.approx(-c.safety_gain * (1.0 - (clear - d0) / d_s), abs=EXACT) and not hold


def _sense(proximity):
    return P.Sense(robot=0, k=1, t_s=0.05, theta=0.0, v=1.0, phi=0.0, tau_prev=(0.0, 1.0), u_prev=(0.0, 1.0),
                   camera=(8.0, 0.3), tracer=(7.6, 2.4), receptions=(), n_alive=1, proximity=proximity)


def _command(sc, proximity):
    b = Brain(sc, 0)
    b.step(dataclasses.replace(_sense(()), k=0, t_s=0.0))
    act, _, _ = b.step(_sense(proximity))
    return act.u


def test_safety_layer_has_no_effect_when_nothing_is_near():
    on, off = Scenario(), Scenario(control=ControlParams(safety=False))
    far = ((3.9, 0.2), (3.0, -2.5))  # seen, but outside the stopping envelope (ahead) or opening (behind)
    assert _command(on, far) == _command(off, far) == _command(on, ())
    near = ((1.3, 0.0),)  # 0.3 m ahead of the front face
    assert _command(on, near) != _command(off, near)
    assert _command(off, near) == _command(off, ())


def test_safety_on_and_off_give_the_same_hunt_when_nothing_comes_near():
    """Near is where a body could be reached before stopping: in the hunt of seed 2 bodies
    come within 1.4 m of each other but never close fast, so safety on and off are bit for
    bit equal; in the hunt of seed 1 robots leave the spawn box closing on each other and the
    layer acts (t = 0.7 s), though no body comes nearer than 2.7 m."""
    a = run(load_scenario("hunt", seed=2, duration=20.0))
    b = run(load_scenario("hunt", seed=2, sets=["control.safety=false"], duration=20.0))
    assert np.array_equal(a.robots, b.robots) and np.array_equal(a.u, b.u)
    assert 1.0 < summarize(a)["min_clearance_m"] < 2.0
    a = run(load_scenario("hunt", seed=1, duration=2.0))
    b = run(load_scenario("hunt", seed=1, sets=["control.safety=false"], duration=2.0))
    assert not np.array_equal(a.u, b.u) and summarize(a)["min_clearance_m"] > 2.0


# ------------------------------------------------------------------------------ protocol


@pytest.mark.parametrize(
    ("contacts", "field"),
    [
        ([[0.05, -2, 1, 1.0]], "contacts[0][1]"),
        ([[0.05, 1, 1, 1.0]], "contacts[0]"),
        ([[0.05, 0, 1, -1.0]], "contacts[0][3]"),
        ([[0.05, 0, 1]], "contacts[0]"),
        ([[math.nan, 0, 1, 1.0]], "contacts[0][0]"),
    ],
)
def test_bad_contacts_are_refused_naming_the_field(contacts, field):
    truth = P.Truth(k=1, t_s=0.05, robots=(0, 1), states=((0.0,) * 8,) * 2, u=((0.0, 0.0),) * 2,
                    tau=((0.0, 0.0),) * 2, target=(0.0,) * 4, force=(0.0, 0.0), events=())
    d = P.to_wire(truth) | {"schema": "hunt.Truth", "version": P.SCHEMA_VERSION, "contacts": contacts}
    import msgpack

    with pytest.raises(P.ProtocolError, match=f"field '{field.replace('[', '.').replace(']', '.')}"):
        P.decode(msgpack.packb(d))


def test_bad_proximity_is_refused_naming_the_field():
    import msgpack

    d = P.to_wire(_sense(((1.0, 0.0),))) | {"schema": "hunt.Sense", "version": P.SCHEMA_VERSION}
    for bad, field in (([[1.0, 0.0, 2.0]], "proximity.0."), ([[math.inf, 0.0]], "proximity.0..0.")):
        with pytest.raises(P.ProtocolError, match=f"field '{field}"):
            P.decode(msgpack.packb(d | {"proximity": bad}))


# ------------------------------------------------------------------------------ hunt up


@pytest.mark.slow
def test_contact_and_sensing_in_lockstep_hunt_up_equal_hunt_sim_bit_for_bit(tmp_path):
    """The crash with the safety layer on (it acts on the proximity returns before the
    contact): `hunt up --clock lockstep` equals `hunt sim`, contact included; the recording
    gives the same collisions to `hunt report`; the world warns of the contact."""
    import json
    import os
    import uuid

    from tests.runtime_helpers import Procs, no_traceback

    common = ["crash", "--set", "control.safety=true", "--json"]
    a, b, rec = tmp_path / "up.npz", tmp_path / "sim.npz", tmp_path / "crash.mcap"
    with Procs(tmp_path) as group:
        up = group.start("up", "up", *common, "--clock", "lockstep", "--run",
                         f"crash-{os.getpid()}-{uuid.uuid4().hex[:6]}", "--record", rec, "--trajectory", a)
        assert up.wait(90.0) == 0, up.stderr()[-3000:]
        sim = group.start("sim", "sim", *common, "--trajectory", b)
        assert sim.wait(60.0) == 0, sim.stderr()[-3000:]
        report = group.start("report", "report", rec, "--json")
        assert report.wait(60.0) == 0, report.stderr()[-3000:]
        no_traceback(up, sim, report)
    with np.load(a) as x, np.load(b) as y:
        for name in ("t", "robots", "target"):
            assert np.array_equal(x[name], y[name], equal_nan=True), name

    def summary(p):
        return json.loads([ln for ln in p.stdout().splitlines() if ln.startswith("{")][-1])

    s_up, s_sim, s_rep = summary(up), summary(sim), summary(report)
    assert len(s_sim["collisions"]) == 1 and s_sim["collisions"][0]["bodies"] == [0, 1]
    assert s_up["collisions"] == s_sim["collisions"] == s_rep["collisions"]
    assert s_up["min_clearance_m"] == s_sim["min_clearance_m"] == s_rep["min_clearance_m"]
    assert "contact at t = 1.25 s: robot 0 and robot 1 touched" in up.stderr()


def test_the_safety_layer_ignores_only_teammates_no_return_can_match():
    """safety_acceleration looks for a return's body only among the teammates estimated within
    the farthest return + the gate (issue 15): one just inside that reach, closing fast at the
    farthest return, still sets its closing speed; one just beyond changes nothing, to the bit."""
    c, r = ControlParams(), RobotParams()
    prox = ((3.9, 0.3), (1.6, -1.0))
    gate = math.hypot(r.d, 0.5 * r.width_m) + c.safety_gate_m
    ux, uy = math.cos(0.3), math.sin(0.3)  # towards the farthest return

    def mate(dist, speed=5.0):  # a teammate dist beyond the farthest return, closing at speed
        return [(3.9 + dist) * ux, -speed * ux, (3.9 + dist) * uy, -speed * uy]

    args = (0.2, (0.5, 0.1))
    law = (0.3, -0.2)
    alone = control.safety_acceleration(prox, *args, [], None, law, c, r, R)
    inside = control.safety_acceleration(prox, *args, [mate(gate - 1e-6)], None, law, c, r, R)
    beyond = control.safety_acceleration(prox, *args, [mate(gate + 1e-6)], None, law, c, r, R)
    assert alone == beyond
    assert inside is not None and inside != alone
    assert control.safety_acceleration((), *args, [mate(0.0)], None, law, c, r, R) is None  # no return
    assert inside[2]  # closing at 5 m/s from 3.4 m: inside the stopping distance, hold
