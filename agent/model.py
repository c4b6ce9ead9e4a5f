"""The car-like robot of the paper, Eqs 1-18 and 37-39: one copy, used by world and agents.

State X (8,) = [x, x_dot, y, y_dot, theta, theta_dot, v, Phi]   (Eq 16)
Input tau (2,) = [tau1, tau2] with tau1 = Phi_dot (Eq 7), tau2 = F1 (Eq 8)

| symbol | meaning                                        | unit   | eq   |
|--------|------------------------------------------------|--------|------|
| x, y   | centre of the robot (mid-length, L = 2d)        | m      | 1-2  |
| theta  | body angle                                     | rad    | 1-2  |
| v      | front wheel speed                              | m/s    | 4-6  |
| Phi    | steering angle                                 | rad    | 1    |
| a1..a7 | kinematic/kinetic coefficients                 | -      | 3,9,13 |
| k1     | I / (d m)                                      | m      | 13   |
| tau1   | normalised steering torque = Phi_dot           | rad/s  | 7    |
| tau2   | normalised driving torque = F1                 | N      | 8    |

All functions accept arrays with leading batch axes: state (..., 8), tau (..., 2).
`derivative` is Eq 17 exactly; `jacobian` is its analytic derivative df/dX (used in Eq 61).
The world integrates with `rk4_step`; the EKF predicts with `euler_step` (Eq 19).

The formulas live once, in private functions of plain arithmetic (`_coefficients_cs`,
`_rates_a`, `_jacobian_a`, `_actuator_scalar`): the public functions evaluate them on numpy
arrays, the per-robot hot paths (world RK4, the teammate filters, the brain's own motion)
on Python floats with `math`, which for one state is many times cheaper than numpy's
per-call overhead. They share cos/sin and a1..a7 between f and df/dX.
"""

from __future__ import annotations

import math

import numpy as np

from agent.params import RobotParams

_DEFAULT = RobotParams()


def _p(params: RobotParams | None) -> RobotParams:
    return _DEFAULT if params is None else params


def coefficients(theta, phi, d: float, k1: float):
    """a1..a7 of Eqs 3, 9, 13 (arrays broadcast like theta, phi)."""
    return _coefficients_cs(np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi), d, k1)


def _coefficients_cs(ct, st, cp, sp, d: float, k1: float):
    """a1..a7 of Eqs 3, 9, 13 from cos/sin of theta and Phi.

    The one copy of these formulas: plain arithmetic, so it runs on Python floats (the
    single-state fast paths below) and on numpy arrays (the public batched functions) alike.
    """
    # (x * 0.5 is x / 2 exactly, and cheaper in CPython)
    a1 = cp * ct - st * sp * 0.5
    a2 = st * cp + ct * sp * 0.5
    a3 = sp / (2.0 * d)
    a4 = sp * ct + st * cp * 0.5
    a5 = st * sp - ct * cp * 0.5
    a6 = a1 * a1 + a2 * a2 + k1 * d * a3 * a3
    a7 = k1 * cp * 0.5 * a3 - a5 * a2 - a4 * a1
    return a1, a2, a3, a4, a5, a6, a7


def _rates(ct, st, cp, sp, v, tau1, tau2, m: float, d: float, k1: float):
    """The nonlinear rows of Eq 17: (x_ddot, y_ddot, theta_ddot, v_dot).

    Floats or arrays (see _coefficients_cs); `derivative` and the scalar paths share it.
    """
    return _rates_a(_coefficients_cs(ct, st, cp, sp, d, k1), cp, v, tau1, tau2, m, d)


def _rates_a(a, cp, v, tau1, tau2, m: float, d: float):
    """`_rates` from the coefficients a = (a1..a7) of `_coefficients_cs` (Eqs 15, 17)."""
    a1, a2, a3, a4, a5, a6, a7 = a
    vv, tv, r7, t2 = v * v, tau1 * v, a7 / a6, tau2 / (m * a6)  # common factors
    v_dot = (tau2 / m - tv * a7) / a6  # Eq 15 solved for v_dot
    x_dd = -vv * a2 * a3 - tv * (a1 * r7 + a4) + t2 * a1
    y_dd = vv * a1 * a3 - tv * (a2 * r7 + a5) + t2 * a2
    th_dd = tv * (cp / (2.0 * d) - a3 * r7) + t2 * a3
    return x_dd, y_dd, th_dd, v_dot


def _jacobian_entries(ct, st, cp, sp, v, tau1, tau2, m: float, d: float, k1: float):
    """The ten non-constant entries of df/dX (Eq 17), floats or arrays, in the order
    J[1,4], J[1,6], J[1,7], J[3,4], J[3,6], J[3,7], J[5,6], J[5,7], J[6,6], J[6,7]."""
    return _jacobian_a(_coefficients_cs(ct, st, cp, sp, d, k1), cp, sp, v, tau1, tau2, m, d, k1)


def _jacobian_a(a, cp, sp, v, tau1, tau2, m: float, d: float, k1: float):
    """`_jacobian_entries` from the coefficients a = (a1..a7) of `_coefficients_cs`.

    Eq 17 is Eqs 10-12 with v_dot of Eq 15 substituted:
        x_ddot = v_dot a1 - tau1 v a4 - v^2 a3 a2          (Eq 10)
        y_ddot = v_dot a2 - tau1 v a5 + v^2 a3 a1          (Eq 11)
        theta_ddot = v_dot a3 + tau1 v cos(Phi) / (2d)     (Eq 12)
        v_dot = (tau2 / m - tau1 v a7) / a6                (Eq 15)
    so df/dX follows by the chain rule through v_dot (a6, a7 and a3 do not depend on theta).
    """
    a1, a2, a3, a4, a5, a6, a7 = a
    # partial derivatives of the coefficients (derived by hand, checked by finite differences):
    # d/dtheta: a1 -> -a2, a2 -> a1, a4 -> -a5, a5 -> a4;  d/dPhi: a1 -> -a4, a2 -> -a5,
    # a4 -> a1, a5 -> a2, a3 -> cos(Phi) / (2d)
    a3_p = cp / (2.0 * d)
    a6_p = -2.0 * (a1 * a4 + a2 * a5) + 2.0 * k1 * d * a3 * a3_p
    a7_p = k1 / 2.0 * (-sp * a3 + cp * a3_p) - (a2 * a2 - a5 * a5) - (a1 * a1 - a4 * a4)
    inv6 = 1.0 / a6
    tv, vv = tau1 * v, v * v
    v_dot = (tau2 / m - tv * a7) * inv6  # Eq 15
    vd_v = -tau1 * a7 * inv6  # d v_dot / d v
    vd_p = -(tv * a7_p + v_dot * a6_p) * inv6  # d v_dot / d Phi
    # row 1 (x_ddot): d/dtheta, d/dv, d/dPhi
    j14 = -v_dot * a2 + tv * a5 - vv * a3 * a1
    j16 = vd_v * a1 - tau1 * a4 - 2.0 * v * a3 * a2
    j17 = vd_p * a1 - v_dot * a4 - tv * a1 - vv * (a3_p * a2 - a3 * a5)
    # row 3 (y_ddot)
    j34 = v_dot * a1 - tv * a4 - vv * a3 * a2
    j36 = vd_v * a2 - tau1 * a5 + 2.0 * v * a3 * a1
    j37 = vd_p * a2 - v_dot * a5 - tv * a2 + vv * (a3_p * a1 - a3 * a4)
    # row 5 (theta_ddot)
    j56 = vd_v * a3 + tau1 * a3_p
    j57 = vd_p * a3 + v_dot * a3_p - tv * sp / (2.0 * d)
    # row 6 (v_dot)
    return j14, j16, j17, j34, j36, j37, j56, j57, vd_v, vd_p


# (row, column) of the _jacobian_entries values, and their flat indices in an (8, 8) matrix
_JACOBIAN_ENTRIES = ((1, 4), (1, 6), (1, 7), (3, 4), (3, 6), (3, 7), (5, 6), (5, 7), (6, 6), (6, 7))
_JACOBIAN_FLAT = tuple(8 * r + c for r, c in _JACOBIAN_ENTRIES)


def _constants(p: RobotParams) -> tuple[float, float, float]:
    """(m, d, k1) with k1 = I / (d m) (Eq 13)."""
    return p.m, p.d, p.inertia / (p.d * p.m)


def _velocity_scalar(theta: float, v: float, phi: float, d: float, k1: float):
    """Eqs 4-6 on floats: (x_dot, y_dot, theta_dot) = v (a1, a2, a3)."""
    a1, a2, a3, *_ = _coefficients_cs(math.cos(theta), math.sin(theta), math.cos(phi), math.sin(phi), d, k1)
    return v * a1, v * a2, v * a3


def derivative(state, tau, params: RobotParams | None = None) -> np.ndarray:
    """f(X, tau) of Eq 17. state (..., 8), tau (..., 2) -> (..., 8)."""
    m, d, k1 = _constants(_p(params))
    X = np.asarray(state, dtype=float)
    u = np.asarray(tau, dtype=float)
    theta, v, phi = X[..., 4], X[..., 6], X[..., 7]
    tau1, tau2 = u[..., 0], u[..., 1]
    x_dd, y_dd, th_dd, v_dot = _rates(
        np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi), v, tau1, tau2, m, d, k1
    )
    out = np.empty(np.broadcast_shapes(X.shape, u.shape[:-1] + (8,)))
    out[..., 0] = X[..., 1]
    out[..., 1] = x_dd
    out[..., 2] = X[..., 3]
    out[..., 3] = y_dd
    out[..., 4] = X[..., 5]
    out[..., 5] = th_dd
    out[..., 6] = v_dot
    out[..., 7] = tau1
    return out


def jacobian(state, tau, params: RobotParams | None = None) -> np.ndarray:
    """Analytic df/dX of Eq 17 (the continuous part of Eq 61). -> (..., 8, 8).

    f depends on x_dot, y_dot, theta_dot linearly (rows 0, 2, 4) and on (theta, v, Phi)
    nonlinearly (rows 1, 3, 5, 6); row 7 is constant.
    """
    m, d, k1 = _constants(_p(params))
    X = np.asarray(state, dtype=float)
    u = np.asarray(tau, dtype=float)
    theta, v, phi = X[..., 4], X[..., 6], X[..., 7]
    tau1, tau2 = u[..., 0], u[..., 1]
    entries = _jacobian_entries(
        np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi), v, tau1, tau2, m, d, k1
    )
    shape = np.broadcast_shapes(X.shape[:-1], u.shape[:-1])
    J = np.zeros(shape + (8, 8))
    J[..., 0, 1] = 1.0
    J[..., 2, 3] = 1.0
    J[..., 4, 5] = 1.0
    for (r, c), value in zip(_JACOBIAN_ENTRIES, entries):
        J[..., r, c] = value
    return J


def tau2_from_forces(state, tau1, v_dot, params: RobotParams | None = None) -> float:
    """Solve the Newton-Euler system of Eq 14 for (F1, F2, F3) and return F1.

    Accelerations come from Eqs 10-12 for the given tau1 and v_dot; Eq 15 claims
    F1 = m (v_dot a6 + tau1 v a7). Scalar state (8,) only. Used to verify Eq 15.
    """
    p = _p(params)
    X = np.asarray(state, dtype=float)
    m, d = p.m, p.d
    k1 = p.inertia / (d * m)
    theta, v, phi = X[4], X[6], X[7]
    a1, a2, a3, a4, a5, _, _ = coefficients(theta, phi, d, k1)
    x_dd = v_dot * a1 - tau1 * v * a4 - v * v * a3 * a2  # Eq 10
    y_dd = v_dot * a2 - tau1 * v * a5 + v * v * a3 * a1  # Eq 11
    th_dd = v_dot * a3 + tau1 * v * math.cos(phi) / (2.0 * d)  # Eq 12
    beta = theta + phi
    A = np.array(
        [
            [math.cos(beta), math.sin(beta), math.sin(theta)],
            [math.sin(beta), -math.cos(beta), -math.cos(theta)],
            [math.sin(phi), -math.cos(phi), 1.0],
        ]
    )
    F = np.linalg.solve(A, m * np.array([x_dd, y_dd, k1 * th_dd]))
    return float(F[0])


def constraint_residuals(state, params: RobotParams | None = None) -> np.ndarray:
    """Residuals of the nonholonomic constraints: Eqs 1 and 2 and Eq 6. (..., 3)."""
    p = _p(params)
    X = np.asarray(state, dtype=float)
    theta, th_dot, phi = X[..., 4], X[..., 5], X[..., 7]
    xd, yd = X[..., 1], X[..., 3]
    beta = theta + phi
    r1 = xd * np.sin(beta) - yd * np.cos(beta) - p.d * th_dot * np.cos(phi)  # Eq 1
    r2 = xd * np.sin(theta) - yd * np.cos(theta) + p.d * th_dot  # Eq 2
    r3 = th_dot - X[..., 6] * np.sin(phi) / (2.0 * p.d)  # Eq 6
    return np.stack([r1, r2, r3], axis=-1)


def project_to_constraints(state, params: RobotParams | None = None) -> np.ndarray:
    """Recompute x_dot, y_dot, theta_dot from (theta, v, Phi) by Eqs 4-6 (a copy)."""
    p = _p(params)
    X = np.array(state, dtype=float)
    k1 = p.inertia / (p.d * p.m)
    a1, a2, a3, *_ = coefficients(X[..., 4], X[..., 7], p.d, k1)
    v = X[..., 6]
    X[..., 1] = v * a1
    X[..., 3] = v * a2
    X[..., 5] = v * a3
    return X


def euler_step(state, tau, dt: float, params: RobotParams | None = None) -> np.ndarray:
    """Eq 19: X(t+1) = f(X, tau) dt + X. For the EKF prediction."""
    X = np.asarray(state, dtype=float)
    return X + dt * derivative(X, tau, params)


def rk4_step(state, tau, dt: float, params: RobotParams | None = None) -> np.ndarray:
    """Classical RK4 with tau held over the step (for the world's true integration)."""
    X = np.asarray(state, dtype=float)
    k1 = derivative(X, tau, params)
    k2 = derivative(X + 0.5 * dt * k1, tau, params)
    k3 = derivative(X + 0.5 * dt * k2, tau, params)
    k4 = derivative(X + dt * k3, tau, params)
    return X + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def steering_stop_tau(state, tau, params: RobotParams | None = None) -> np.ndarray:
    """Mechanical steering stop: no steering rate that pushes Phi past +-steer_limit."""
    p = _p(params)
    X = np.asarray(state, dtype=float)
    u = np.array(tau, dtype=float)
    phi = X[..., 7]
    push_out = ((phi >= p.steer_limit) & (u[..., 0] > 0)) | ((phi <= -p.steer_limit) & (u[..., 0] < 0))
    u[..., 0] = np.where(push_out, 0.0, u[..., 0])
    return u


def clip_steering(state, params: RobotParams | None = None) -> np.ndarray:
    """Clip Phi to the stop and, where clipped, put the state back on the constraints."""
    p = _p(params)
    X = np.asarray(state, dtype=float)
    phi = X[..., 7]
    over = np.abs(phi) > p.steer_limit
    if not np.any(over):
        return X
    Y = X.copy()
    Y[..., 7] = np.clip(phi, -p.steer_limit, p.steer_limit)
    P = project_to_constraints(Y, p)
    return np.where(over[..., None], P, Y)


def saturate(u, tau_max) -> np.ndarray:
    """Eq 37: tau = u for |u| <= tau_max, tau_max sign(u) otherwise."""
    return np.clip(u, -np.asarray(tau_max), np.asarray(tau_max))


def actuator_step(tau_prev, u_prev, u_now, dt: float, params: RobotParams | None = None) -> np.ndarray:
    """Eqs 37-39 for both channels: saturate the ideal commands, then the discrete filter

        tau(t+1) = tau(t) e^(-dt/rho) + (u(t+1) + u(t) e^(-dt/rho)) dt / (2 rho)      (Eq 39)

    tau_prev, u_prev, u_now: (..., 2); u_* are ideal (unsaturated) commands.
    Returns the applied torque for the coming step.
    """
    p = _p(params)
    lim = np.array([p.tau1_max, p.tau2_max])
    return _actuator_filter(np.asarray(tau_prev), saturate(u_prev, lim), saturate(u_now, lim), dt, p.rho)


def _actuator_filter(tau_prev, s_prev, s_now, dt: float, rho: float):
    """Eq 39 on the saturated commands s_prev, s_now (floats or arrays)."""
    e = math.exp(-dt / rho)
    return tau_prev * e + (s_now + s_prev * e) * dt / (2.0 * rho)


def _clip_scalar(u: float, lim: float) -> float:
    """Eq 37 on one float; NaN passes through, as with np.clip (min/max would not)."""
    if u < -lim:
        return -lim
    if u > lim:
        return lim
    return u


def _actuator_scalar(tau_prev: float, u_prev: float, u_now: float, lim: float, dt: float, rho: float):
    """`actuator_step` (Eqs 37-39) for one channel on floats."""
    return _actuator_filter(tau_prev, _clip_scalar(u_prev, lim), _clip_scalar(u_now, lim), dt, rho)


def _actuator_pair(t1: float, p1: float, u1: float, t2: float, p2: float, u2: float, lim1: float, lim2: float,
                   dt: float, rho: float) -> tuple[float, float]:
    """`_actuator_scalar` for both channels (tau1: t1, p1, u1 within lim1; tau2 within lim2) in
    one call: the same operations in the same order, so the same floats (tests/test_model.py),
    without the 8 Python calls of two _actuator_scalar (the world's step and the brain run it
    for every robot every tick; issue 15)."""
    e = math.exp(-dt / rho)
    r2 = 2.0 * rho
    s1 = -lim1 if p1 < -lim1 else (lim1 if p1 > lim1 else p1)  # _clip_scalar: NaN passes
    n1 = -lim1 if u1 < -lim1 else (lim1 if u1 > lim1 else u1)
    s2 = -lim2 if p2 < -lim2 else (lim2 if p2 > lim2 else p2)
    n2 = -lim2 if u2 < -lim2 else (lim2 if u2 > lim2 else u2)
    return t1 * e + (n1 + s1 * e) * dt / r2, t2 * e + (n2 + s2 * e) * dt / r2
