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
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(phi), np.sin(phi)
    a1 = cp * ct - st * sp / 2.0
    a2 = st * cp + ct * sp / 2.0
    a3 = sp / (2.0 * d)
    a4 = sp * ct + st * cp / 2.0
    a5 = st * sp - ct * cp / 2.0
    a6 = a1 * a1 + a2 * a2 + k1 * d * a3 * a3
    a7 = k1 * cp / 2.0 * a3 - a5 * a2 - a4 * a1
    return a1, a2, a3, a4, a5, a6, a7


def derivative(state, tau, params: RobotParams | None = None) -> np.ndarray:
    """f(X, tau) of Eq 17. state (..., 8), tau (..., 2) -> (..., 8)."""
    p = _p(params)
    X = np.asarray(state, dtype=float)
    u = np.asarray(tau, dtype=float)
    m, d = p.m, p.d
    k1 = p.inertia / (d * m)
    theta, v, phi = X[..., 4], X[..., 6], X[..., 7]
    tau1, tau2 = u[..., 0], u[..., 1]
    a1, a2, a3, a4, a5, a6, a7 = coefficients(theta, phi, d, k1)
    v_dot = (tau2 / m - tau1 * v * a7) / a6  # Eq 15 solved for v_dot
    out = np.empty(np.broadcast_shapes(X.shape, u.shape[:-1] + (8,)))
    out[..., 0] = X[..., 1]
    out[..., 1] = -v * v * a2 * a3 - tau1 * v * (a1 * a7 / a6 + a4) + tau2 * a1 / (m * a6)
    out[..., 2] = X[..., 3]
    out[..., 3] = v * v * a1 * a3 - tau1 * v * (a2 * a7 / a6 + a5) + tau2 * a2 / (m * a6)
    out[..., 4] = X[..., 5]
    out[..., 5] = tau1 * v * (np.cos(phi) / (2.0 * d) - a3 * a7 / a6) + tau2 * a3 / (m * a6)
    out[..., 6] = v_dot
    out[..., 7] = tau1
    return out


def jacobian(state, tau, params: RobotParams | None = None) -> np.ndarray:
    """Analytic df/dX of Eq 17 (the continuous part of Eq 61). -> (..., 8, 8).

    f depends on x_dot, y_dot, theta_dot linearly (rows 0, 2, 4) and on (theta, v, Phi)
    nonlinearly (rows 1, 3, 5, 6); row 7 is constant.
    """
    p = _p(params)
    X = np.asarray(state, dtype=float)
    u = np.asarray(tau, dtype=float)
    m, d = p.m, p.d
    k1 = p.inertia / (d * m)
    theta, v, phi = X[..., 4], X[..., 6], X[..., 7]
    tau1, tau2 = u[..., 0], u[..., 1]
    cp, sp = np.cos(phi), np.sin(phi)
    a1, a2, a3, a4, a5, a6, a7 = coefficients(theta, phi, d, k1)
    # partial derivatives of the coefficients (derived by hand, checked by finite differences)
    a1_t, a1_p = -a2, -a4
    a2_t, a2_p = a1, -a5
    a3_p = cp / (2.0 * d)
    a4_t, a4_p = -a5, a1
    a5_t, a5_p = a4, a2
    a6_p = 2.0 * (a1 * a1_p + a2 * a2_p) + 2.0 * k1 * d * a3 * a3_p  # a6 does not depend on theta
    a7_p = k1 / 2.0 * (-sp * a3 + cp * a3_p) - (a5_p * a2 + a5 * a2_p) - (a4_p * a1 + a4 * a1_p)
    # a7 does not depend on theta
    inv6 = 1.0 / a6
    shape = np.broadcast_shapes(X.shape[:-1], u.shape[:-1])
    J = np.zeros(shape + (8, 8))
    J[..., 0, 1] = 1.0
    J[..., 2, 3] = 1.0
    J[..., 4, 5] = 1.0

    # row 1: x_ddot = -v^2 a2 a3 - tau1 v (a1 a7/a6 + a4) + tau2 a1/(m a6)
    J[..., 1, 4] = -v * v * a2_t * a3 - tau1 * v * (a1_t * a7 * inv6 + a4_t) + tau2 * a1_t / m * inv6
    J[..., 1, 6] = -2.0 * v * a2 * a3 - tau1 * (a1 * a7 * inv6 + a4)
    d_a1a7_a6 = (a1_p * a7 + a1 * a7_p) * inv6 - a1 * a7 * a6_p * inv6 * inv6
    J[..., 1, 7] = (
        -v * v * (a2_p * a3 + a2 * a3_p)
        - tau1 * v * (d_a1a7_a6 + a4_p)
        + tau2 / m * (a1_p * inv6 - a1 * a6_p * inv6 * inv6)
    )
    # row 3: y_ddot = v^2 a1 a3 - tau1 v (a2 a7/a6 + a5) + tau2 a2/(m a6)
    J[..., 3, 4] = v * v * a1_t * a3 - tau1 * v * (a2_t * a7 * inv6 + a5_t) + tau2 * a2_t / m * inv6
    J[..., 3, 6] = 2.0 * v * a1 * a3 - tau1 * (a2 * a7 * inv6 + a5)
    d_a2a7_a6 = (a2_p * a7 + a2 * a7_p) * inv6 - a2 * a7 * a6_p * inv6 * inv6
    J[..., 3, 7] = (
        v * v * (a1_p * a3 + a1 * a3_p)
        - tau1 * v * (d_a2a7_a6 + a5_p)
        + tau2 / m * (a2_p * inv6 - a2 * a6_p * inv6 * inv6)
    )
    # row 5: theta_ddot = tau1 v (cPhi/(2d) - a3 a7/a6) + tau2 a3/(m a6)
    J[..., 5, 6] = tau1 * (cp / (2.0 * d) - a3 * a7 * inv6)
    d_a3a7_a6 = (a3_p * a7 + a3 * a7_p) * inv6 - a3 * a7 * a6_p * inv6 * inv6
    J[..., 5, 7] = tau1 * v * (-sp / (2.0 * d) - d_a3a7_a6) + tau2 / m * (
        a3_p * inv6 - a3 * a6_p * inv6 * inv6
    )
    # row 6: v_dot = (tau2/m - tau1 v a7) / a6
    J[..., 6, 6] = -tau1 * a7 * inv6
    J[..., 6, 7] = -tau1 * v * a7_p * inv6 - (tau2 / m - tau1 * v * a7) * a6_p * inv6 * inv6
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
    e = math.exp(-dt / p.rho)
    s_now = saturate(u_now, lim)
    s_prev = saturate(u_prev, lim)
    return np.asarray(tau_prev) * e + (s_now + s_prev * e) * dt / (2.0 * p.rho)
