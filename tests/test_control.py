"""agent.control: the single-robot law (Eqs 20-36) and the group law (Eqs 100-103)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent import control, model
from agent.params import ControlParams, RobotParams

R = RobotParams()
PAPER = ControlParams(steering_law="paper")
SMOOTH = ControlParams()  # defaults: smooth law, forward_only
K1 = R.inertia / (R.d * R.m)

# --------------------------------------------------------------------------- tolerances
FD_STEP_S = 1e-6  # s, central-difference step in time for Phi_d(t)
PHI_D_DOT_TOL = 1e-6  # rad/s absolute + relative: Eq 34 vs d/dt Eq 31
PHI_D_TOL = 1e-12  # rad: torques' phi_d vs Eq 31 written out here
PARALLEL_TOL = 1e-12  # sine of the angle between (a1, a2) and q_d_d at Phi = Phi_d
V_DOT_TOL = 1e-10  # m/s^2: Eq 25 vs the minimiser of Eq 21 written out here
J2_CURVATURE_RTOL = 1e-6  # J^2(v_dot +- eps) - J^2(v_dot) = a8 eps^2
V_DOT_EPS = 1e-3  # m/s^2
# Eq 102 with D = -delta at R_it = R_t: beta = (1 - tanh(delta a^2)) / 2 = 5.6e-8
TANH_TOL = (1.0 - math.tanh(PAPER.delta * PAPER.a**2)) / 2.0 * 1.001
GAIN_FAR_TOL = 1e-12  # beta = 1 to double precision 100 m out
MONOTONE_TOL = 4.0 * np.finfo(float).eps  # Eq 103's beta k1 + (1 - beta) k2 wiggles by an ulp
ACC_TOL = 1e-12  # m/s^2: Eq 100 closed form
FORWARD_TOL = 1e-9  # m/s^2: v_dot >= -v / brake_time_s
J2_ATOL = 1e-12  # (m/s^2)^2, round-off of J^2 differences
BOUND_RTOL = 1e-12  # smooth-law |Phi_d_dot| bound, round-off
RATIO_RTOL = 1e-6  # paper law: |Phi_d_dot| |q_d_d| / |q_dd_d| is constant along the ray
GROWTH_PER_DECADE_MIN = 9.0  # paper law: 10x per decade of reference speed
PAPER_RATE_AT_1UM_S_MIN = 1e5  # rad/s at |q_d_d| = 1e-6 m/s


def random_robot(rng):
    theta = rng.uniform(-math.pi, math.pi)
    v = rng.uniform(-3, 3)
    phi = rng.uniform(-1.4, 1.4)
    return theta, v, phi


# --------------------------------------------------------------------------- Eqs 30-35


def paper_phi_d(theta, q_d_d):
    """Eq 31 with Eq 30 written out: principal-branch arctan."""
    xd, yd = q_d_d
    a9 = yd * math.cos(theta) - xd * math.sin(theta)
    a10 = yd * math.sin(theta) + xd * math.cos(theta)
    return math.atan(2.0 * a9 / a10), a9, a10


def test_eq34_is_the_time_derivative_of_eq31():
    rng = np.random.default_rng(34)
    checked = 0
    while checked < 300:
        theta0, v, phi = random_robot(rng)
        q_d_d0 = rng.uniform(-3, 3, 2)
        q_dd_d = rng.uniform(-2, 2, 2)
        _, a9, a10 = paper_phi_d(theta0, q_d_d0)
        if abs(a10) < 0.2 * math.hypot(a9, a10):  # stay away from the arctan branch flip
            continue
        _, _, a3, *_ = model.coefficients(theta0, phi, R.d, K1)
        theta_dot = v * float(a3)  # Eq 6 with v, Phi fixed

        def phi_d_at(t):
            th = theta0 + theta_dot * t
            q = (q_d_d0[0] + q_dd_d[0] * t, q_d_d0[1] + q_dd_d[1] * t)
            return paper_phi_d(th, q)[0]

        fd = (phi_d_at(FD_STEP_S) - phi_d_at(-FD_STEP_S)) / (2 * FD_STEP_S)
        _, _, info = control.torques(theta0, v, phi, tuple(q_d_d0), tuple(q_dd_d), PAPER, R)
        assert info["phi_d"] == pytest.approx(phi_d_at(0.0), abs=PHI_D_TOL)
        assert info["phi_d_dot"] == pytest.approx(fd, rel=PHI_D_DOT_TOL, abs=PHI_D_DOT_TOL)
        checked += 1


def test_eq35_steering_torque():
    rng = np.random.default_rng(35)
    for _ in range(100):
        theta, v, phi = random_robot(rng)
        q_d_d, q_dd_d = tuple(rng.uniform(-3, 3, 2)), tuple(rng.uniform(-2, 2, 2))
        u1, _, info = control.torques(theta, v, phi, q_d_d, q_dd_d, PAPER, R)
        expected = -PAPER.k_phi * (phi - info["phi_d"]) + info["phi_d_dot"]
        assert u1 == pytest.approx(expected, abs=PHI_D_TOL)


def test_eq31_steers_the_centre_along_the_desired_velocity():
    rng = np.random.default_rng(31)
    checked = 0
    while checked < 300:
        theta = rng.uniform(-math.pi, math.pi)
        q_d_d = rng.uniform(-3, 3, 2)
        phi_d, a9, a10 = paper_phi_d(theta, q_d_d)
        if a10 <= 0.0:
            continue
        _, _, info = control.torques(theta, 1.0, 0.0, tuple(q_d_d), (0.0, 0.0), PAPER, R)
        phi_d = info["phi_d"]
        a1, a2, *_ = (float(a) for a in model.coefficients(theta, phi_d, R.d, K1))
        v = 1.7
        vel = np.array([v * a1, v * a2])  # Eqs 4-5 at Phi = Phi_d
        cross = vel[0] * q_d_d[1] - vel[1] * q_d_d[0]
        sine = cross / (np.linalg.norm(vel) * np.linalg.norm(q_d_d))
        assert abs(sine) < PARALLEL_TOL
        assert vel @ q_d_d > 0.0  # same direction, not opposite, for a10 > 0
        checked += 1


# --------------------------------------------------------------------------- Eqs 21-26


def accel_from(theta, v, phi, tau1, v_dot):
    """Eqs 10-11: the centre acceleration produced by (tau1, v_dot)."""
    a1, a2, a3, a4, a5, *_ = (float(a) for a in model.coefficients(theta, phi, R.d, K1))
    return np.array(
        [v_dot * a1 - tau1 * v * a4 - v * v * a3 * a2, v_dot * a2 - tau1 * v * a5 + v * v * a3 * a1]
    )


def test_eq25_minimises_eq21():
    rng = np.random.default_rng(25)
    for _ in range(300):
        theta, v, phi = random_robot(rng)
        q_d_d = tuple(rng.uniform(-3, 3, 2))
        q_dd_d = np.array(rng.uniform(-3, 3, 2))
        u1, u2, _ = control.torques(theta, v, phi, q_d_d, tuple(q_dd_d), PAPER, R)
        tau1 = max(-R.tau1_max, min(R.tau1_max, u1))  # tau2_with_saturated_tau1 = True
        a1, a2, _, _, _, a6, a7 = (float(a) for a in model.coefficients(theta, phi, R.d, K1))
        v_dot = (u2 / R.m - tau1 * v * a7) / a6  # Eq 15 inverted
        # the least-squares minimiser of Eq 21 over v_dot, written out
        c = q_dd_d - accel_from(theta, v, phi, tau1, 0.0)
        a8 = a1 * a1 + a2 * a2
        v_dot_star = (c[0] * a1 + c[1] * a2) / a8
        assert v_dot == pytest.approx(v_dot_star, abs=V_DOT_TOL)

        def J2(vd):
            e = accel_from(theta, v, phi, tau1, vd) - q_dd_d
            return float(e @ e)

        j0 = J2(v_dot)
        for eps in (V_DOT_EPS, -V_DOT_EPS):
            rise = J2(v_dot + eps) - j0
            assert rise > 0.0
            assert rise == pytest.approx(a8 * eps * eps, rel=J2_CURVATURE_RTOL, abs=J2_ATOL)


# --------------------------------------------------------------------------- Eqs 100-103


def test_gain_blend_far_near_monotone():
    c = ControlParams()
    kp, kd = control.gain_blend(100.0, c)
    assert kp == pytest.approx(c.kp_t_far, abs=GAIN_FAR_TOL)
    assert kd == pytest.approx(c.kd_t_far, abs=GAIN_FAR_TOL)
    kp, kd = control.gain_blend(c.R_t, c)
    assert abs(kp - c.kp_t_near) <= TANH_TOL * abs(c.kp_t_far - c.kp_t_near)
    assert abs(kd - c.kd_t_near) <= TANH_TOL * abs(c.kd_t_far - c.kd_t_near)
    # at D = 0 (R_it = R_t + delta) the blend is exactly half-way
    kp, kd = control.gain_blend(c.R_t + c.delta, c)
    assert kp == pytest.approx((c.kp_t_far + c.kp_t_near) / 2, abs=GAIN_FAR_TOL)
    R_it = np.linspace(0.0, 30.0, 3001)
    gains = np.array([control.gain_blend(r, c) for r in R_it])
    # beta rises with R_it: kp moves from near (3) to far (0.5), kd from near (3) to far (4)
    assert np.all(np.diff(gains[:, 0]) * np.sign(c.kp_t_far - c.kp_t_near) >= -MONOTONE_TOL)
    assert np.all(np.diff(gains[:, 1]) * np.sign(c.kd_t_far - c.kd_t_near) >= -MONOTONE_TOL)
    # and strictly across the switching band (R_t + delta +- 1 m)
    band = (R_it > c.R_t + c.delta - 1.0) & (R_it < c.R_t + c.delta + 1.0)
    assert np.all(np.diff(gains[band, 0]) < 0.0) and np.all(np.diff(gains[band, 1]) > 0.0)


def test_desired_acceleration_closed_form():
    # Eq 100 as printed: no bound on the springs (the bound is tested below)
    c1 = ControlParams(spring_accel_max=None)
    c2 = ControlParams(robot_spring="two_sided", spring_accel_max=None)
    R_R = 7.0
    # teammate A: 10 m out along +x (farther than R_R), moving (0.3, -0.2) relative
    # teammate B: 4 m out along +y (closer than R_R), no relative motion
    team = np.array([[10.0, 0.3, 0.0, -0.2], [0.0, 0.0, 4.0, 0.0]])
    # target exactly at R_t (3-4-5), relative velocity (0.1, 0.2), acceleration (0.05, -0.02)
    tgt = np.array([3.0, 0.1, 4.0, 0.2])
    a_t = (0.05, -0.02)
    kp_t, kd_t = control.gain_blend(5.0, c1)

    ax, ay = control.desired_acceleration(team, tgt, a_t, R_R, c1)
    # one-sided: A adds only damping, B repels with kp (4 - 7) along +y; target spring is 0
    ex = c1.kd * 0.3 + kd_t * 0.1 + 0.05
    ey = c1.kd * -0.2 + c1.kp * (4.0 - R_R) + kd_t * 0.2 - 0.02
    assert (ax, ay) == pytest.approx((ex, ey), abs=ACC_TOL)

    ax2, ay2 = control.desired_acceleration(team, tgt, a_t, R_R, c2)
    # two-sided: A also pulls with kp (10 - 7) along +x
    assert (ax2, ay2) == pytest.approx((ex + c2.kp * (10.0 - R_R), ey), abs=ACC_TOL)

    # no teammates, target 8 m out along -y: spring kp_t (8 - 5) towards it
    kp_t8, kd_t8 = control.gain_blend(8.0, c1)
    ax, ay = control.desired_acceleration(np.zeros((0, 4)), np.array([0.0, 0.0, -8.0, 0.5]), (0.0, 0.0), R_R, c1)
    assert (ax, ay) == pytest.approx((0.0, -kp_t8 * 3.0 + kd_t8 * 0.5), abs=ACC_TOL)


def test_one_sided_spring_is_damping_only_beyond_R_R():
    rng = np.random.default_rng(100)
    c = ControlParams()
    tgt = np.array([5.0, 0.0, 0.0, 0.0])
    for _ in range(100):
        ang = rng.uniform(-math.pi, math.pi)
        dist = rng.uniform(7.01, 30.0)
        vel = rng.uniform(-1, 1, 2)
        row = np.array([[dist * math.cos(ang), vel[0], dist * math.sin(ang), vel[1]]])
        with_mate = control.desired_acceleration(row, tgt, (0.0, 0.0), 7.0, c)
        alone = control.desired_acceleration(np.zeros((0, 4)), tgt, (0.0, 0.0), 7.0, c)
        diff = np.subtract(with_mate, alone)
        np.testing.assert_allclose(diff, c.kd * vel, atol=ACC_TOL)


def test_spring_bound_near_the_ring_scales_only_the_springs():
    """control.spring_accel_max (ours): within spring_bound_radius of the target the sum of the
    Eq 100 springs is scaled to |.| <= a_s; damping and target terms are unchanged; beyond
    the radius, and with "none", Eq 100 as printed."""
    c = ControlParams()
    literal = ControlParams(spring_accel_max=None)
    assert (c.spring_accel_max, c.spring_bound_radius) == (1.0, 11.0)
    R_R = 6.7
    # two teammates 2.5 m away (a re-merge after a partition): springs 6 (2.5 - 6.7) each,
    # |sum| = 44 m/s^2 unbounded; relative velocities (0.3, -0.2) and (0.0, 0.1)
    team = np.array([[2.5, 0.3, 0.0, -0.2], [0.0, 0.0, 2.5, 0.1]])
    a_t = (0.05, -0.02)
    no_springs = ControlParams(kp=0.0, spring_accel_max=None)
    for R_it, bounded in ((5.0, True), (10.9, True), (11.1, False), (30.0, False)):
        tgt = np.array([0.0, 0.1, -R_it, 0.2])  # target straight down -y, away from both
        got = np.array(control.desired_acceleration(team, tgt, a_t, R_R, c))
        rest = np.array(control.desired_acceleration(team, tgt, a_t, R_R, no_springs))
        full = np.array(control.desired_acceleration(team, tgt, a_t, R_R, literal))
        springs = full - rest
        assert np.hypot(*springs) == pytest.approx(c.kp * (R_R - 2.5) * math.sqrt(2.0), rel=1e-12)
        if bounded:
            np.testing.assert_allclose(got - rest, springs / np.hypot(*springs) * c.spring_accel_max, atol=ACC_TOL)
        else:
            np.testing.assert_array_equal(got, full)
    # a spring sum already within the bound is left as it is: one teammate 6.6 m away
    near = np.array([[6.6, 0.0, 0.0, 0.0]])
    tgt = np.array([0.0, 0.0, -5.0, 0.0])
    np.testing.assert_allclose(control.desired_acceleration(near, tgt, (0.0, 0.0), R_R, c),
                               control.desired_acceleration(near, tgt, (0.0, 0.0), R_R, literal), atol=ACC_TOL)


def test_collision_guard_under_the_bound_acts_on_closing_teammates_only():
    """control.spring_guard_m = d_g (ours): under the spring bound, a teammate nearer than d_g
    and closing adds k_p (R - d_g) e_ij, unbounded; one moving away, or d_g = "none", does not."""
    c = ControlParams()
    no_guard = ControlParams(spring_guard_m=None)
    assert c.spring_guard_m == 2.5
    R_R = 6.7
    tgt = np.array([0.0, 0.0, -5.0, 0.0])  # inside spring_bound_radius: the bound is on
    for vx, guarded in ((-0.4, True), (0.4, False), (0.0, False)):
        team = np.array([[1.5, vx, 0.0, 0.0]])  # 1.5 m along +x, closing when vx < 0
        got = np.array(control.desired_acceleration(team, tgt, (0.0, 0.0), R_R, c))
        base = np.array(control.desired_acceleration(team, tgt, (0.0, 0.0), R_R, no_guard))
        expected = np.array([c.kp * (1.5 - 2.5), 0.0]) if guarded else np.zeros(2)
        np.testing.assert_allclose(got - base, expected, atol=ACC_TOL)
    # beyond d_g nothing is added, closing or not
    team = np.array([[2.6, -0.4, 0.0, 0.0]])
    np.testing.assert_array_equal(control.desired_acceleration(team, tgt, (0.0, 0.0), R_R, c),
                                  control.desired_acceleration(team, tgt, (0.0, 0.0), R_R, no_guard))


def test_ring_slide_pushes_the_outer_robot_of_a_radial_stack_along_the_ring():
    """control.ring_slide = k_sl (ours, issue 14): a teammate nearer than R_sl =
    max(R_R, ring_slide_range_m), within the cone about the line through the own centre and
    the target, and nearer the target, adds k_sl k_p (R_sl - R) (1 - sin / sin(cone)) along the
    tangent about the target, away from its side (on the ray: counter-clockwise), measured
    against k_sl = 0; the inner robot, a teammate outside the cone or beyond R_sl add nothing."""
    c = ControlParams(spring_accel_max=None)  # no bound: the closed form shows
    off = ControlParams(spring_accel_max=None, ring_slide=0.0)
    assert (c.ring_slide, c.ring_slide_range_m, c.ring_slide_cone_deg) == (0.7, 3.5, 30.0)
    R_R = 2.68  # cover 8's R_R < R_sl = 3.5 m
    tgt = np.array([5.0, 0.0, 0.0, 0.0])  # target 5 m along +x, at R_t: its spring is 0
    sin_cone = math.sin(math.radians(c.ring_slide_cone_deg))

    def slide(team):
        got = control.desired_acceleration(np.array(team), tgt, (0.0, 0.0), R_R, c)
        base = control.desired_acceleration(np.array(team), tgt, (0.0, 0.0), R_R, off)
        return np.subtract(got, base)

    # on the ray, between the own robot and the target: counter-clockwise about the target,
    # from (-5, 0) relative to it, is -y
    np.testing.assert_allclose(slide([[2.0, 0.0, 0.0, 0.0]]), [0.0, -0.7 * c.kp * (3.5 - 2.0)], atol=ACC_TOL)
    # 8.5 deg off the ray on the +y side (clockwise of the own robot): again -y, weighted
    R = math.hypot(2.0, 0.3)
    sn = 5.0 * 0.3 / (5.0 * R)
    np.testing.assert_allclose(slide([[2.0, 0.0, 0.3, 0.0]]),
                               [0.0, -0.7 * c.kp * (3.5 - R) * (1.0 - sn / sin_cone)], atol=ACC_TOL)
    # mirrored to the -y side: +y
    np.testing.assert_allclose(slide([[2.0, 0.0, -0.3, 0.0]]),
                               [0.0, 0.7 * c.kp * (3.5 - R) * (1.0 - sn / sin_cone)], atol=ACC_TOL)
    # the inner robot of the pair (its teammate behind it, farther from the target) holds
    np.testing.assert_array_equal(slide([[-2.0, 0.0, 0.0, 0.0]]), [0.0, 0.0])
    # outside the cone (40 deg off the ray), or beyond R_sl: nothing
    np.testing.assert_array_equal(slide([[2.0 * math.cos(math.radians(40)), 0.0, 2.0 * math.sin(math.radians(40)), 0.0]]),
                                  [0.0, 0.0])
    np.testing.assert_array_equal(slide([[3.6, 0.0, 0.0, 0.0]]), [0.0, 0.0])


# --------------------------------------------------------------------------- smooth law


def test_paper_phi_d_dot_blows_up_at_standstill_smooth_stays_bounded():
    theta, v, phi = 0.3, 0.0, 0.1
    direction = np.array([math.cos(1.0), math.sin(1.0)])  # a10 > 0 at theta = 0.3
    q_dd_d = (0.4, -0.7)
    acc = math.hypot(*q_dd_d)
    bound = acc / SMOOTH.speed_floor  # |Phi_d_dot| <= (|q_dd_d| + |theta_dot| s) / floor, v = 0
    paper_rates, ratios = [], []
    for s in (1e-1, 1e-2, 1e-3, 1e-4, 1e-6):
        q_d_d = tuple(s * direction)
        _, _, info_p = control.torques(theta, v, phi, q_d_d, q_dd_d, PAPER, R)
        _, _, info_s = control.torques(theta, v, phi, q_d_d, q_dd_d, SMOOTH, R)
        paper_rates.append(abs(info_p["phi_d_dot"]))
        ratios.append(abs(info_p["phi_d_dot"]) * s / acc)  # paper: ~ |q_dd_d| / |q_d_d|
        assert abs(info_s["phi_d_dot"]) <= bound
        assert math.isfinite(info_s["phi_d"]) and abs(info_s["phi_d"]) <= R.steer_limit
    # the paper's rate grows 10x per decade of speed: ratio constant, rate unbounded
    assert all(b > GROWTH_PER_DECADE_MIN * a for a, b in zip(paper_rates, paper_rates[1:3]))
    assert max(ratios) / min(ratios) < 1.0 + RATIO_RTOL
    assert paper_rates[-1] > PAPER_RATE_AT_1UM_S_MIN


def test_smooth_phi_d_dot_bounded_everywhere():
    rng = np.random.default_rng(7)
    for _ in range(1000):
        theta, v, phi = random_robot(rng)
        s = 10.0 ** rng.uniform(-8, 1)
        ang = rng.uniform(-math.pi, math.pi)
        q_d_d = (s * math.cos(ang), s * math.sin(ang))
        q_dd_d = tuple(rng.uniform(-3, 3, 2))
        _, _, info = control.torques(theta, v, phi, q_d_d, q_dd_d, SMOOTH, R)
        theta_dot = v * math.sin(phi) / (2 * R.d)
        bound = (math.hypot(*q_dd_d) + abs(theta_dot) * s) / SMOOTH.speed_floor
        assert abs(info["phi_d_dot"]) <= bound * (1 + BOUND_RTOL)


def test_forward_only_never_brakes_through_zero():
    rng = np.random.default_rng(8)
    c = SMOOTH
    assert c.forward_only
    for _ in range(2000):
        theta, _, phi = random_robot(rng)
        v = rng.uniform(0.0, 3.0) if rng.random() > 0.1 else 0.0
        q_d_d = tuple(rng.uniform(-4, 4, 2))
        q_dd_d = tuple(rng.uniform(-5, 5, 2))
        u1, u2, _ = control.torques(theta, v, phi, q_d_d, q_dd_d, c, R)
        tau1 = max(-R.tau1_max, min(R.tau1_max, u1))
        _, _, _, _, _, a6, a7 = (float(a) for a in model.coefficients(theta, phi, R.d, K1))
        v_dot = (u2 / R.m - tau1 * v * a7) / a6  # Eq 15 inverted
        assert v_dot >= -v / c.brake_time_s - FORWARD_TOL, (theta, v, phi, q_d_d, q_dd_d, v_dot)
