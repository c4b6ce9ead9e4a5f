"""Estimators of one robot i: a bank of relative 8-state EKFs, one per teammate j (Eqs 43-72),
and one 4-state EKF for the target (Eqs 73-96) with the escape-force estimate (Eq 90).

| symbol        | meaning                                                   | unit  | eq     |
|---------------|-----------------------------------------------------------|-------|--------|
| X_ij          | X_j - X_Ci: [x_ij, x_dot_ij, y_ij, y_dot_ij, theta_j, theta_dot_j, v_j, Phi_j] | | 51 |
| z_1^ij        | RSS x (cos Psi, sin Psi): [P cos Psi, P sin Psi]          | dB    | 44     |
| P(R)          | p0 + alpha ln R                                           | dB    | 43     |
| z_2^ij        | payload [theta_j, v_j, Phi_j]                             |       | 53     |
| Theta^ij      | output Jacobian (5, 8)                                    |       | 52, 54 |
| R_2^ij        | measurement covariance (5, 5) = Q1 Q1' + Q2 Q2' (+ payload)|      | 58     |
| R_1^ij        | process covariance (8, 8); Eq 59 says 0                   |       | 59     |
| phi_ij        | I + df/dX dt at X_hat_ij                                  |       | 61, 67 |
| G             | -[0, x_dd_i, 0, y_dd_i, 0, 0, 0, 0] dt                    |       | 65     |
| X_it          | X_t - X_Ci^(1:4): [x_it, x_dot_it, y_it, y_dot_it]         |       | 76     |
| z^it          | [R cos Psi, R sin Psi, x_it + w_xr, y_it + w_yr]          | m     | 74, 77 |
| A_t, B_t      | target dynamics                                           |       | 83     |
| R_1^it        | B_t sigma_t^2 B_t' dt                                     |       | 93     |
| F_hat_t^i     | sum_j r_hat_jt / |r_hat_jt|^2, r_hat_jt = r_hat_it - r_hat_ij |  N | 90     |

Filter form: the paper writes the one-step predictor (Eqs 69-71, 94-96); we run the
equivalent update-then-predict pair with a Joseph-form update (as filterpy does), which is
the same filter for linear models. Radio receptions of tick k-1 (geometry and payload of
t_{k-1}) arrive with the sense message of tick k: the teammate filter updates with them,
then predicts to t_k with the sender's applied torque: exactly the predictor of Eq 71.
The target filter predicts to t_k and updates with the camera and tracer of t_k.
Stateless math is kept in functions next to the classes (STYLE.md 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent import model
from agent.params import EstimatorParams, RobotParams, SensorParams, TargetParams

_I8 = np.eye(8)
_I4 = np.eye(4)
THETA_ROWS_Z = 2  # index of theta_j in z^ij


def wrap_angle(a):
    """Wrap to (-pi, pi]. Idempotent."""
    w = np.mod(np.asarray(a, dtype=float) + math.pi, 2.0 * math.pi) - math.pi
    return np.where(w == -math.pi, math.pi, w)


# ---------------------------------------------------------------- teammate filter math


def teammate_hx(x: np.ndarray, s: SensorParams) -> np.ndarray:
    """Eq 60: z_hat^ij from X_hat_ij. x (..., 8) -> (..., 5)."""
    rx, ry = x[..., 0], x[..., 2]
    R = np.hypot(rx, ry)
    P = s.p0 + s.alpha * np.log(R)
    return np.stack([P * rx / R, P * ry / R, x[..., 4], x[..., 6], x[..., 7]], axis=-1)


def teammate_H(x: np.ndarray, s: SensorParams) -> np.ndarray:  # noqa: N802
    """Eqs 52, 54, 56: Theta^ij (..., 5, 8) at X_hat_ij (columns d/dx_ij and d/dy_ij)."""
    rx, ry = x[..., 0], x[..., 2]
    R2 = rx * rx + ry * ry
    R = np.sqrt(R2)
    R3 = R2 * R
    lnR = np.log(R)
    P = s.p0 + s.alpha * lnR
    H = np.zeros(x.shape[:-1] + (5, 8))
    H[..., 0, 0] = (ry * ry * P + s.alpha * rx * rx) / R3
    H[..., 0, 2] = -rx * ry * (s.p0 + s.alpha * (lnR - 1.0)) / R3
    H[..., 1, 0] = H[..., 0, 2]
    H[..., 1, 2] = (rx * rx * P + s.alpha * ry * ry) / R3
    H[..., 2, 4] = 1.0
    H[..., 3, 6] = 1.0
    H[..., 4, 7] = 1.0
    return H


def teammate_R(x: np.ndarray, s: SensorParams) -> np.ndarray:  # noqa: N802
    """Eqs 47, 58: R_2^ij (..., 5, 5) evaluated at the estimate."""
    rx, ry = x[..., 0], x[..., 2]
    R = np.hypot(rx, ry)
    c, sn = rx / R, ry / R
    P = s.p0 + s.alpha * np.log(R)
    sp, sq = s.sigma_psi, s.sigma_p
    # Q1 = [[-s P, c], [c P, s]] diag(sigma_psi, sigma_p); Q2 = [-s, c] sigma_psi sigma_p
    q11, q12 = -sn * P * sp, c * sq
    q21, q22 = c * P * sp, sn * sq
    w1, w2 = -sn * sp * sq, c * sp * sq
    out = np.zeros(x.shape[:-1] + (5, 5))
    out[..., 0, 0] = q11 * q11 + q12 * q12 + w1 * w1
    out[..., 0, 1] = q11 * q21 + q12 * q22 + w1 * w2
    out[..., 1, 0] = out[..., 0, 1]
    out[..., 1, 1] = q21 * q21 + q22 * q22 + w2 * w2
    out[..., 2, 2] = s.sigma_theta**2
    out[..., 3, 3] = s.sigma_v**2
    out[..., 4, 4] = s.sigma_phi**2
    return out


def teammate_z(rss, psi, theta, v, phi) -> np.ndarray:
    """Eqs 44, 53: the measurement vector from the raw sensor outputs (Eq 43)."""
    return np.array([math.cos(psi) * rss, math.sin(psi) * rss, theta, v, phi])


def teammate_residual(z: np.ndarray, hx: np.ndarray) -> np.ndarray:
    """z - h(x) with the body angle wrapped to (-pi, pi]."""
    y = z - hx
    y[..., THETA_ROWS_Z] = wrap_angle(y[..., THETA_ROWS_Z])
    return y


def teammate_Q(est: EstimatorParams, dt: float) -> np.ndarray:  # noqa: N802
    """R_1^ij: white noise of density q on x_dot, y_dot, theta_dot, v and Phi (Eq 59: q = 0)."""
    q = est.teammate_accel_noise * dt
    return np.diag([0.0, q, 0.0, q, 0.0, q, q, q])


def relative_fx(x: np.ndarray, tau: np.ndarray, own_acc, r: RobotParams) -> np.ndarray:
    """Eq 66 / 71: the relative dynamics f(X_ij, tau_j) + G/dt. x (..., 8), tau (..., 2)."""
    f = model.derivative(x, tau, r)
    f[..., 1] -= own_acc[0]
    f[..., 3] -= own_acc[1]
    return f


def ekf_predict(x, P, fx, F, Q, dt):
    """x+ = x + f dt (Euler, Eq 19), P+ = F P F' + Q. Works on stacks (..., n)."""
    x_new = x + dt * fx
    P_new = F @ P @ np.swapaxes(F, -1, -2) + Q
    return x_new, P_new


def ekf_update(x, P, y, H, R):
    """Joseph-form update: K = P H' S^-1, x+ = x + K y, P+ = (I-KH) P (I-KH)' + K R K'.

    Stacks allowed: x (..., n), P (..., n, n), y (..., m), H (..., m, n), R (..., m, m).
    Returns (x, P, S) with S the innovation covariance (for NIS logging).
    """
    Ht = np.swapaxes(H, -1, -2)
    PHt = P @ Ht
    S = H @ PHt + R
    K = PHt @ np.linalg.inv(S)
    x_new = x + (K @ y[..., None])[..., 0]
    n = x.shape[-1]
    I_KH = np.eye(n) - K @ H
    P_new = I_KH @ P @ np.swapaxes(I_KH, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
    return x_new, P_new, S


@dataclass
class Reception:
    """One radio packet from teammate j as robot i received it (raw, Eq 43 + payload)."""

    sender: int
    rss: float  # dB, p0 + alpha ln R + w_p
    psi: float  # rad, bearing of the signal in axes parallel to the inertial frame
    theta: float
    v: float
    phi: float
    tau1: float
    tau2: float


class TeammateBank:
    """All of robot i's teammate filters, batched: x (M, 8), P (M, 8, 8)."""

    def __init__(self, robot: RobotParams, sensors: SensorParams, est: EstimatorParams, dt: float):
        self.r, self.s, self.e, self.dt = robot, sensors, est, dt
        self.ids: list[int] = []
        self.x = np.zeros((0, 8))
        self.P = np.zeros((0, 8, 8))
        self.tau = np.zeros((0, 2))
        self.last_heard = np.zeros(0)
        self.Q = teammate_Q(est, dt)
        self.nis = np.zeros(0)

    def _init_filter(self, rec: Reception, own_vel_prev) -> tuple[np.ndarray, np.ndarray]:
        """Start a filter from one reception: invert Eq 43 for range, payload for the rest."""
        s = self.s
        R = math.exp((rec.rss - s.p0) / s.alpha)
        k1 = self.r.inertia / (self.r.d * self.r.m)
        a1, a2, a3, *_ = (float(a) for a in model.coefficients(rec.theta, rec.phi, self.r.d, k1))
        x = np.array(
            [
                R * math.cos(rec.psi),
                rec.v * a1 - own_vel_prev[0],
                R * math.sin(rec.psi),
                rec.v * a2 - own_vel_prev[1],
                rec.theta,
                rec.v * a3,
                rec.v,
                rec.phi,
            ]
        )
        sig_R = R * s.sigma_p / s.alpha  # dR = R dP / alpha
        sig_pos = math.hypot(sig_R, R * s.sigma_psi)
        sv = self.e.initial_velocity_sigma
        P = np.diag(
            [sig_pos**2, sv**2, sig_pos**2, sv**2, s.sigma_theta**2, sv**2, s.sigma_v**2, s.sigma_phi**2]
        )
        return x, P

    def step(self, t_prev: float, receptions: list[Reception], own_vel_prev, own_acc_prev) -> None:
        """Update with the receptions of t_{k-1}, then predict every filter to t_k.

        own_vel_prev, own_acc_prev: robot i's centre velocity and acceleration over
        [t_{k-1}, t_k] (from its own proprioception and applied torque).
        """
        if receptions:
            index = {j: n for n, j in enumerate(self.ids)}
            upd_rows, upd_z, upd_tau = [], [], []
            new = []
            for rec in receptions:
                n = index.get(rec.sender)
                if n is None:
                    new.append(rec)
                    continue
                upd_rows.append(n)
                upd_z.append(teammate_z(rec.rss, rec.psi, rec.theta, rec.v, rec.phi))
                upd_tau.append((rec.tau1, rec.tau2))
            if upd_rows:
                rows = np.array(upd_rows)
                xs, Ps = self.x[rows], self.P[rows]
                z = np.array(upd_z)
                H = teammate_H(xs, self.s)
                Rm = teammate_R(xs, self.s)
                y = teammate_residual(z, teammate_hx(xs, self.s))
                xs, Ps, S = ekf_update(xs, Ps, y, H, Rm)
                self.x[rows] = xs
                self.P[rows] = Ps
                self.tau[rows] = np.array(upd_tau)
                self.last_heard[rows] = t_prev
            for rec in new:
                x0, P0 = self._init_filter(rec, own_vel_prev)
                self._insert(rec.sender, x0, P0, (rec.tau1, rec.tau2), t_prev)
        self._drop_stale(t_prev)
        if self.ids:
            fx = relative_fx(self.x, self.tau, own_acc_prev, self.r)
            F = _I8 + model.jacobian(self.x, self.tau, self.r) * self.dt  # Eq 61, 67
            self.x, self.P = ekf_predict(self.x, self.P, fx, F, self.Q, self.dt)

    def _insert(self, j, x0, P0, tau, t):
        pos = int(np.searchsorted(np.array(self.ids, dtype=int), j))
        self.ids.insert(pos, j)
        self.x = np.insert(self.x, pos, x0, axis=0)
        self.P = np.insert(self.P, pos, P0, axis=0)
        self.tau = np.insert(self.tau, pos, np.asarray(tau), axis=0)
        self.last_heard = np.insert(self.last_heard, pos, t)

    def _drop_stale(self, t_now: float) -> None:
        if not self.ids:
            return
        keep = (t_now - self.last_heard) <= self.e.teammate_timeout_s + 1e-9
        if np.all(keep):
            return
        self.ids = [j for j, k in zip(self.ids, keep) if k]
        self.x, self.P = self.x[keep], self.P[keep]
        self.tau, self.last_heard = self.tau[keep], self.last_heard[keep]

    def relative(self) -> np.ndarray:
        """(M, 4) rows [x_ij, x_dot_ij, y_ij, y_dot_ij] for the controller."""
        return self.x[:, :4]


# ---------------------------------------------------------------- target filter math


def target_matrices(tp: TargetParams, dt: float, sigma_t: float):
    """Eqs 83, 85, 93: (phi_t, B_t, R_1^it)."""
    A = np.array(
        [[0.0, 1.0, 0.0, 0.0], [0.0, -tp.c_t / tp.m_t, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, -tp.c_t / tp.m_t]]
    )
    B = np.array([[0.0, 0.0], [tp.k_t / tp.m_t, 0.0], [0.0, 0.0], [0.0, tp.k_t / tp.m_t]])
    phi = A * dt + _I4
    Q = B @ (sigma_t * sigma_t * np.eye(2)) @ B.T * dt
    return phi, B, Q


TARGET_H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [1.0, 0, 0, 0], [0, 0, 1.0, 0]])  # Eq 81


def target_R(x: np.ndarray, s: SensorParams) -> np.ndarray:  # noqa: N802
    """Eqs 79, 82: R_2^it (4, 4) at the estimate."""
    rx, ry = float(x[0]), float(x[2])
    R = math.hypot(rx, ry)
    sp, sR = s.sigma_psi_cam, s.sigma_R
    q11, q12 = -ry * sp, rx / R * sR
    q21, q22 = rx * sp, ry / R * sR
    w1, w2 = -ry * sp * sR / R, rx * sp * sR / R
    out = np.zeros((4, 4))
    out[0, 0] = q11 * q11 + q12 * q12 + w1 * w1
    out[0, 1] = out[1, 0] = q11 * q21 + q12 * q22 + w1 * w2
    out[1, 1] = q21 * q21 + q22 * q22 + w2 * w2
    out[2, 2] = s.sigma_tracer_x**2
    out[3, 3] = s.sigma_tracer_y**2
    return out


def target_z(cam_range, cam_bearing, tracer_x, tracer_y) -> np.ndarray:
    """Eqs 74, 77."""
    return np.array(
        [cam_range * math.cos(cam_bearing), cam_range * math.sin(cam_bearing), tracer_x, tracer_y]
    )


def escape_force_estimate(rel_target_pos, rel_team_pos) -> np.ndarray:
    """Eq 90 with r_hat_jt = r_hat_it - r_hat_ij. rel_target_pos (2,), rel_team_pos (M, 2)."""
    pts = np.vstack([np.asarray(rel_target_pos)[None, :], np.asarray(rel_target_pos) - rel_team_pos])
    d2 = np.sum(pts * pts, axis=1)
    return np.sum(pts / d2[:, None], axis=0)


class TargetFilter:
    """Robot i's EKF for X_it (Eqs 73-96)."""

    def __init__(self, tp: TargetParams, sensors: SensorParams, est: EstimatorParams, dt: float):
        self.tp, self.s, self.dt = tp, sensors, dt
        self.phi, self.B, self.Q = target_matrices(tp, dt, est.target_sigma_t)
        self.v0 = est.initial_velocity_sigma
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.nis = float("nan")

    def initialize(self, z: np.ndarray, own_vel) -> None:
        # best position guess: the camera (far more precise than the tracer)
        self.x = np.array([z[0], -own_vel[0], z[1], -own_vel[1]])  # target assumed at rest
        sp = max(self.s.sigma_R, math.hypot(z[0], z[1]) * self.s.sigma_psi_cam)
        self.P = np.diag([sp * sp, self.v0**2, sp * sp, self.v0**2])

    def predict(self, F_hat, own_vel_prev, own_acc_prev) -> None:
        """Eq 88: X_it+ = phi_t X_it + B_t F_hat dt + (h - X_dot_Ci) dt."""
        tp, dt = self.tp, self.dt
        corr = np.array(
            [
                0.0,
                (-tp.c_t / tp.m_t * own_vel_prev[0] - own_acc_prev[0]) * dt,
                0.0,
                (-tp.c_t / tp.m_t * own_vel_prev[1] - own_acc_prev[1]) * dt,
            ]
        )
        fx = (self.phi @ self.x + self.B @ np.asarray(F_hat) * dt + corr - self.x) / dt
        self.x, self.P = ekf_predict(self.x, self.P, fx, self.phi, self.Q, dt)

    def update(self, z: np.ndarray) -> None:
        y = z - TARGET_H @ self.x  # Eq 89
        Rm = target_R(self.x, self.s)
        self.x, self.P, S = ekf_update(self.x, self.P, y, TARGET_H, Rm)
        self.nis = float(y @ np.linalg.solve(S, y))
