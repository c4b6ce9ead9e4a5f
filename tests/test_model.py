"""agent.model: the car of Eqs 1-19 and the actuator of Eqs 37-39.

Closed-form anchors and finite-difference checks; every random draw is seeded.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent import model
from agent.params import RobotParams

P = RobotParams()
M, D = P.m, P.d
K1 = P.inertia / (P.d * P.m)  # Eq 13

# --------------------------------------------------------------------------- tolerances
FD_STEP = 1e-6  # central-difference step (scaled by max(1, |X_k|))
JAC_RTOL = 1e-6  # relative part of the Jacobian check
JAC_ATOL = 1e-6  # absolute part, multiplied by max(1, |f|) (round-off of f / FD_STEP)
# Eq 14 solved numerically vs Eq 15 closed form, relative to max(|F1|, |m [x_dd, y_dd, k1 th_dd]|):
# at v = 40 m/s, Phi = pi/2 - 1e-4 the centripetal m v^2 a3 ~ 4 kN cancels in the solve down to
# F1 = -0.06 N, so relative to F1 alone the error reaches 1.2e-12 (median 2e-16).
EQ15_RTOL = 1e-12
EQ17_TOL = 1e-12  # Eq 17 rows vs Eqs 10-12 (same algebra, different grouping)
BATCH_TOL = 1e-12  # batched vs per-row evaluation
RK4_RESIDUAL_MAX = 1e-3  # m/s, rad/s: RK4 over 2000 s stays on the constraints
EULER_OVER_RK4_MIN = 10.0  # Euler drifts at least this many times more than RK4
STOP_PROJECTION_TOL = 1e-9  # constraint residual right after clip_steering projected
STOP_HOLD_TOL = 1e-6  # residual while Phi rests on the stop (RK4 truncation, ~6e-11 a step)
ACT_TOL = 1e-12  # actuator recursion vs its closed form
ACT_CLOSED_RTOL = 1e-9  # 60 steps of the recursion vs e^(k-1): round-off grows with k

DT = 0.05  # s, Table 1
LONG_RUN_STEPS = 40000  # 2000 s at dt = 0.05
LONG_RUN_TRAJECTORIES = 4  # integrated together as one (4, 8) batch
EULER_STEPS = 4000  # 200 s: Euler's drift against RK4's over the whole LONG_RUN_STEPS
# Speed governor of the long run: a fair random walk of tau2 in +-5 N drives |v| to 20-35 m/s
# over 2000 s (theta_dot = v/2 at full lock, so omega dt ~ 1 and no fixed-step scheme is
# accurate there: measured RK4 residual 1e-3..1.5e-2 for seeds 0-3). Above this speed the
# random tau2 keeps its magnitude but takes the sign that slows the car, so |v| stays near
# the operating envelope of the paper's runs (a few m/s).
LONG_RUN_SPEED_CAP = 5.0  # m/s


def random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """n random states (n, 8) with the awkward ones the style guide names appended."""
    X = np.empty((n, 8))
    X[:, 0] = rng.uniform(-50, 50, n)
    X[:, 1] = rng.uniform(-5, 5, n)
    X[:, 2] = rng.uniform(-50, 50, n)
    X[:, 3] = rng.uniform(-5, 5, n)
    X[:, 4] = rng.uniform(-math.pi, math.pi, n)
    X[:, 5] = rng.uniform(-3, 3, n)
    X[:, 6] = rng.uniform(-5, 5, n)
    X[:, 7] = rng.uniform(-1.5, 1.5, n)
    special = []
    for v in (0.0, 1e-8, -2.0, 3.0, 40.0, -60.0):  # v = 0 and large |v|
        for phi in (0.0, math.pi / 2 - 1e-4, -(math.pi / 2 - 1e-4), math.pi / 2, -math.pi / 2, 0.3):
            for theta in (0.0, 1.0, -2.5, math.pi):
                s = np.array([1.0, 0.0, -2.0, 0.0, theta, 0.0, v, phi])
                special.append(model.project_to_constraints(s, P))
    return np.vstack([X, np.array(special)])


def random_taus(rng: np.random.Generator, n: int) -> np.ndarray:
    tau = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-5, 5, n)])
    tau[::7] = 0.0  # some zero inputs
    return tau


def fd_jacobian(X: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Central differences of model.derivative w.r.t. the state. X (8,) -> (8, 8)."""
    J = np.empty((8, 8))
    for k in range(8):
        h = FD_STEP * max(1.0, abs(X[k]))
        e = np.zeros(8)
        e[k] = h
        J[:, k] = (model.derivative(X + e, tau, P) - model.derivative(X - e, tau, P)) / (2 * h)
    return J


# --------------------------------------------------------------------------- Jacobian


def test_jacobian_matches_central_differences_on_awkward_states():
    rng = np.random.default_rng(11)
    Xs = random_states(rng, 300)
    taus = random_taus(rng, len(Xs))
    worst = 0.0
    for X, tau in zip(Xs, taus):
        J = model.jacobian(X, tau, P)
        J_fd = fd_jacobian(X, tau)
        scale = max(1.0, float(np.abs(model.derivative(X, tau, P)).max()))
        err = np.abs(J - J_fd)
        allowed = JAC_ATOL * scale + JAC_RTOL * np.abs(J_fd)
        worst = max(worst, float((err / allowed).max()))
        assert np.all(err <= allowed), (X, tau, np.unravel_index(np.argmax(err - allowed), err.shape))
    assert worst <= 1.0


def test_jacobian_batched_equals_per_row():
    rng = np.random.default_rng(12)
    Xs = random_states(rng, 50)
    taus = random_taus(rng, len(Xs))
    J_b = model.jacobian(Xs, taus, P)
    f_b = model.derivative(Xs, taus, P)
    assert J_b.shape == (len(Xs), 8, 8)
    assert f_b.shape == (len(Xs), 8)
    for n in range(len(Xs)):
        np.testing.assert_allclose(J_b[n], model.jacobian(Xs[n], taus[n], P), rtol=BATCH_TOL, atol=BATCH_TOL)
        np.testing.assert_allclose(f_b[n], model.derivative(Xs[n], taus[n], P), rtol=BATCH_TOL, atol=BATCH_TOL)
    # broadcasting: one tau for a stack of states
    J_1 = model.jacobian(Xs, taus[3], P)
    np.testing.assert_allclose(J_1[5], model.jacobian(Xs[5], taus[3], P), rtol=BATCH_TOL, atol=BATCH_TOL)


# --------------------------------------------------------------------------- Eqs 10-17


def paper_coefficients(theta, phi):
    """a1..a7 written out again from Eqs 3, 9 and 13 (independent of agent.model)."""
    C, S = math.cos, math.sin
    a1 = C(phi) * C(theta) - S(theta) * S(phi) / 2
    a2 = S(theta) * C(phi) + C(theta) * S(phi) / 2
    a3 = S(phi) / (2 * D)
    a4 = S(phi) * C(theta) + S(theta) * C(phi) / 2
    a5 = S(theta) * S(phi) - C(theta) * C(phi) / 2
    a6 = a1**2 + a2**2 + K1 * D * a3**2
    a7 = K1 * C(phi) / 2 * a3 - a5 * a2 - a4 * a1
    return a1, a2, a3, a4, a5, a6, a7


def test_eq15_from_newton_euler_eq14():
    rng = np.random.default_rng(15)
    Xs = random_states(rng, 400)
    for X in Xs:
        tau1 = rng.uniform(-1, 1)
        v_dot = rng.uniform(-3, 3)
        theta, v, phi = X[4], X[6], X[7]
        _, _, _, _, _, a6, a7 = paper_coefficients(theta, phi)
        expected = M * (v_dot * a6 + tau1 * v * a7)  # Eq 15
        got = model.tau2_from_forces(X, tau1, v_dot, P)
        a1, a2, a3, a4, a5, _, _ = paper_coefficients(theta, phi)
        rhs = M * np.array(
            [
                v_dot * a1 - tau1 * v * a4 - v * v * a3 * a2,  # Eq 10
                v_dot * a2 - tau1 * v * a5 + v * v * a3 * a1,  # Eq 11
                K1 * (v_dot * a3 + tau1 * v * math.cos(phi) / (2 * D)),  # Eq 12
            ]
        )
        scale = max(abs(expected), float(np.linalg.norm(rhs)))
        assert abs(got - expected) <= EQ15_RTOL * scale, (X, tau1, v_dot, got, expected)


def test_eq17_rows_equal_eqs_10_to_12():
    rng = np.random.default_rng(17)
    Xs = random_states(rng, 400)
    taus = random_taus(rng, len(Xs))
    for X, (tau1, tau2) in zip(Xs, taus):
        f = model.derivative(X, (tau1, tau2), P)
        theta, v, phi = X[4], X[6], X[7]
        a1, a2, a3, a4, a5, a6, a7 = paper_coefficients(theta, phi)
        v_dot = f[6]
        # Eq 15 inverted gives the same v_dot
        assert v_dot == pytest.approx((tau2 / M - tau1 * v * a7) / a6, rel=EQ17_TOL, abs=EQ17_TOL)
        x_dd = v_dot * a1 - tau1 * v * a4 - v * v * a3 * a2  # Eq 10
        y_dd = v_dot * a2 - tau1 * v * a5 + v * v * a3 * a1  # Eq 11
        th_dd = v_dot * a3 + tau1 * v * math.cos(phi) / (2 * D)  # Eq 12
        scale = 1.0 + v * v
        assert abs(f[1] - x_dd) <= EQ17_TOL * scale
        assert abs(f[3] - y_dd) <= EQ17_TOL * scale
        assert abs(f[5] - th_dd) <= EQ17_TOL * scale
        # rows 0, 2, 4, 7 are the state's own rates and Phi_dot = tau1 (Eq 7)
        assert (f[0], f[2], f[4], f[7]) == (X[1], X[3], X[5], tau1)


# --------------------------------------------------------------------------- integration


def _long_run(stepper, seed: int, steps: int = LONG_RUN_STEPS) -> float:
    """Max constraint residual over `steps` of `stepper` with random torques."""
    rng = np.random.default_rng(seed)
    n = LONG_RUN_TRAJECTORIES
    X = np.zeros((n, 8))
    X[:, 4] = rng.uniform(-math.pi, math.pi, n)
    X = model.project_to_constraints(X, P)
    worst = 0.0
    for _ in range(steps):
        tau = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-5, 5, n)])
        fast = np.abs(X[:, 6]) > LONG_RUN_SPEED_CAP
        tau[:, 1] = np.where(fast, -np.sign(X[:, 6]) * np.abs(tau[:, 1]), tau[:, 1])
        tau = model.steering_stop_tau(X, tau, P)  # as world.physics.step_bodies
        X = stepper(X, tau, DT, P)
        X = model.clip_steering(X, P)
        assert np.all(np.abs(X[:, 7]) <= P.steer_limit)
        r = np.abs(model.constraint_residuals(X, P))
        worst = max(worst, float(np.max(r)) if np.all(np.isfinite(r)) else math.inf)
    return worst


@pytest.mark.slow
@pytest.mark.integration  # a soak (40 000 steps, ~20 s of one core): the CI group, not the default run
def test_rk4_stays_on_constraints_and_euler_drifts():
    rk4 = _long_run(model.rk4_step, seed=1)
    euler = _long_run(model.euler_step, seed=1, steps=EULER_STEPS)  # Euler drifts long before 2000 s
    assert rk4 < RK4_RESIDUAL_MAX, rk4  # measured ~9e-6
    assert euler > EULER_OVER_RK4_MIN * rk4, (euler, rk4)  # measured ~20 (m/s)


@pytest.mark.parametrize("sign", [+1.0, -1.0])
def test_steering_stop_holds_phi_and_constraints(sign):
    """Push into the stop (tau1 = +-1) for 2 s, back off for 0.25 s, repeat for 20 s.

    On every step where clip_steering acts the state is projected back onto Eqs 1, 2, 6
    (< STOP_PROJECTION_TOL); while Phi rests on the stop only RK4's truncation error
    accumulates (< STOP_HOLD_TOL).
    """
    lim = P.steer_limit
    X = np.array([0.0, 0.0, 0.0, 0.0, 0.4, 0.0, 1.5, sign * (lim - 1e-3)])
    X = model.project_to_constraints(X, P)
    clipped_steps = 0
    worst_hold = 0.0
    for k in range(400):
        tau1 = sign * (1.0 if k % 45 < 40 else -0.5)
        tau = model.steering_stop_tau(X, np.array([tau1, 0.5 if k % 2 else -0.5]), P)
        X_raw = model.rk4_step(X, tau, DT, P)
        X_new = model.clip_steering(X_raw, P)
        assert abs(X_new[7]) <= lim, k
        residual = float(np.max(np.abs(model.constraint_residuals(X_new, P))))
        if abs(X_raw[7]) > lim:
            clipped_steps += 1
            assert X_new[7] == sign * lim
            assert residual < STOP_PROJECTION_TOL, (k, residual)
        else:
            worst_hold = max(worst_hold, residual)
        X = X_new
    assert clipped_steps >= 8  # came back to the stop after every back-off
    assert worst_hold < STOP_HOLD_TOL, worst_hold


def test_clip_steering_projects_only_clipped_rows():
    X = np.array(
        [
            [0.0, 0.1, 0.0, 0.2, 0.3, 0.05, 1.0, 1.7],  # past the stop, off the constraints
            [0.0, 0.1, 0.0, 0.2, 0.3, 0.05, 1.0, 0.2],  # inside: left alone
        ]
    )
    Y = model.clip_steering(X, P)
    assert Y[0, 7] == P.steer_limit
    assert np.max(np.abs(model.constraint_residuals(Y[0], P))) < STOP_PROJECTION_TOL
    np.testing.assert_array_equal(Y[1], X[1])


# --------------------------------------------------------------------------- actuator


def dc_gain(dt: float, rho: float) -> float:
    e = math.exp(-dt / rho)
    return (1 + e) * dt / (2 * rho * (1 - e))


def test_actuator_converges_to_dc_gain_times_command():
    u = np.array([0.6, -3.0])  # inside (tau1_max, tau2_max) = (1, 5)
    tau = np.zeros(2)
    u_prev = np.zeros(2)
    for _ in range(400):
        tau = model.actuator_step(tau, u_prev, u, DT, P)
        u_prev = u
    np.testing.assert_allclose(tau, dc_gain(DT, P.rho) * u, rtol=ACT_TOL, atol=ACT_TOL)


def test_actuator_saturates_before_filtering():
    u = np.array([3.0, -40.0])  # beyond the limits: filtered value is the limit's
    limited = np.array([P.tau1_max, -P.tau2_max])
    tau = np.zeros(2)
    u_prev = np.zeros(2)
    for _ in range(400):
        tau = model.actuator_step(tau, u_prev, u, DT, P)
        u_prev = u
    np.testing.assert_allclose(tau, dc_gain(DT, P.rho) * limited, rtol=ACT_TOL, atol=ACT_TOL)
    np.testing.assert_array_equal(model.saturate(np.array([0.3, 7.0, -7.0]), 5.0), [0.3, 5.0, -5.0])


def test_actuator_step_response_closed_form():
    """From rest, u steps at k = 0: tau_1 = u dt/(2 rho); then tau_k = g u + (tau_1 - g u) e^(k-1)."""
    for dt, rho in ((DT, P.rho), (0.01, 0.3), (0.1, 0.05)):
        p = RobotParams(rho=rho)
        e = math.exp(-dt / rho)
        g = dc_gain(dt, rho)
        u = np.array([0.7, 2.5])
        tau = model.actuator_step(np.zeros(2), np.zeros(2), u, dt, p)
        tau1 = u * dt / (2 * rho)
        np.testing.assert_allclose(tau, tau1, rtol=ACT_TOL, atol=ACT_TOL)
        for k in range(2, 60):
            tau = model.actuator_step(tau, u, u, dt, p)
            closed = g * u + (tau1 - g * u) * e ** (k - 1)
            np.testing.assert_allclose(tau, closed, rtol=ACT_CLOSED_RTOL, atol=ACT_TOL)


def test_actuator_pair_is_two_scalar_channels_bit_for_bit():
    """model._actuator_pair (the world's step and the brain, both channels in one call) gives
    the very floats of two model._actuator_scalar calls: inside, at and beyond both limits,
    NaN and +-inf commands (NaN passes the clip as with np.clip), several dt and rho."""
    rng = np.random.default_rng(7)
    specials = [0.0, -0.0, 1.0, -1.0, 5.0, -5.0, 7.5, -7.5, math.nan, math.inf, -math.inf]
    for dt, rho in ((DT, P.rho), (0.01, 0.3), (0.1, 0.05)):
        for _ in range(400):
            t1, t2 = rng.normal(0.0, 2.0, 2).tolist()
            p1, u1, p2, u2 = [rng.choice(specials) if rng.random() < 0.3 else float(x)
                              for x in rng.normal(0.0, 6.0, 4)]
            got = model._actuator_pair(t1, p1, u1, t2, p2, u2, P.tau1_max, P.tau2_max, dt, rho)
            want = (model._actuator_scalar(t1, p1, u1, P.tau1_max, dt, rho),
                    model._actuator_scalar(t2, p2, u2, P.tau2_max, dt, rho))
            assert np.array_equal(np.array(got), np.array(want), equal_nan=True), (t1, p1, u1, t2, p2, u2)
