"""The numba definition behind world.physics.step_bodies_kernel (imported only when the
kernels are on, see agent.kernels: HUNT_JIT, numba importable). A module of its own, so that
an edit here does not invalidate the robots' cached kernels, nor theirs this one.

It spells out world.physics._step_bodies_lists (the car's RK4 of `_rk4_car` with
model._coefficients_cs and model._rates_a, the steering stop on tau1, the target's RK4 with
target._escape_force_xy and target._target_rates) in the same operations and order, so that
it gives the same floats: tests/test_sim.py holds the two together exactly (no fused
multiply-adds: numba compiles without fastmath)."""

import math

import numba

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _car_accels(th, v, ph, tau1, tau2, m, d, k1):  # pragma: no cover - compiled
    """physics._car_accels: model._coefficients_cs then model._rates_a."""
    ct, st, cp, sp = math.cos(th), math.sin(th), math.cos(ph), math.sin(ph)
    a1 = cp * ct - st * sp * 0.5
    a2 = st * cp + ct * sp * 0.5
    a3 = sp / (2.0 * d)
    a4 = sp * ct + st * cp * 0.5
    a5 = st * sp - ct * cp * 0.5
    a6 = a1 * a1 + a2 * a2 + k1 * d * a3 * a3
    a7 = k1 * cp * 0.5 * a3 - a5 * a2 - a4 * a1
    vv, tv, r7, t2 = v * v, tau1 * v, a7 / a6, tau2 / (m * a6)
    v_dot = (tau2 / m - tv * a7) / a6
    x_dd = -vv * a2 * a3 - tv * (a1 * r7 + a4) + t2 * a1
    y_dd = vv * a1 * a3 - tv * (a2 * r7 + a5) + t2 * a2
    th_dd = tv * (cp / (2.0 * d) - a3 * r7) + t2 * a3
    return x_dd, y_dd, th_dd, v_dot


@_jit
def _escape(SX, SY, n, tx, ty):  # pragma: no cover - compiled
    """target._escape_force_xy over the first n stage positions: NaN if a car is on the target."""
    fx = 0.0
    fy = 0.0
    for i in range(n):
        rx, ry = tx - SX[i], ty - SY[i]
        d2 = rx * rx + ry * ry
        if d2 == 0.0:
            return math.nan, math.nan
        fx += rx / d2
        fy += ry / d2
    return fx, fy


@_jit
def step_bodies(R, TAU, T, w, dt, m, d, k1, stop, lim, k_t, c_t, m_t, R_out, T_out, SX, SY):  # pragma: no cover
    """One RK4 step of every car (R (N, 8), torques TAU (N, 2)) and the target (T (4,), force
    noise w (2,)) into R_out, T_out, without the final clip_steering. SX, SY: (4, N) scratch
    for the cars' stage positions."""
    n = R.shape[0]
    h = 0.5 * dt
    h6 = dt / 6.0
    for i in range(n):
        x, xd, y, yd, th, thd, v, ph = R[i, 0], R[i, 1], R[i, 2], R[i, 3], R[i, 4], R[i, 5], R[i, 6], R[i, 7]
        tau1, tau2 = TAU[i, 0], TAU[i, 1]
        if stop and ((ph >= lim and tau1 > 0) or (ph <= -lim and tau1 < 0)):
            tau1 = 0.0
        a1, b1, c1, e1 = _car_accels(th, v, ph, tau1, tau2, m, d, k1)
        x2, xd2, y2, yd2 = x + h * xd, xd + h * a1, y + h * yd, yd + h * b1
        th2, thd2, v2, ph2 = th + h * thd, thd + h * c1, v + h * e1, ph + h * tau1
        a2, b2, c2, e2 = _car_accels(th2, v2, ph2, tau1, tau2, m, d, k1)
        x3, xd3, y3, yd3 = x + h * xd2, xd + h * a2, y + h * yd2, yd + h * b2
        th3, thd3, v3, ph3 = th + h * thd2, thd + h * c2, v + h * e2, ph + h * tau1
        a3, b3, c3, e3 = _car_accels(th3, v3, ph3, tau1, tau2, m, d, k1)
        x4, xd4, y4, yd4 = x + dt * xd3, xd + dt * a3, y + dt * yd3, yd + dt * b3
        th4, thd4, v4, ph4 = th + dt * thd3, thd + dt * c3, v + dt * e3, ph + dt * tau1
        a4, b4, c4, e4 = _car_accels(th4, v4, ph4, tau1, tau2, m, d, k1)
        R_out[i, 0] = x + h6 * (xd + 2.0 * xd2 + 2.0 * xd3 + xd4)
        R_out[i, 1] = xd + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        R_out[i, 2] = y + h6 * (yd + 2.0 * yd2 + 2.0 * yd3 + yd4)
        R_out[i, 3] = yd + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        R_out[i, 4] = th + h6 * (thd + 2.0 * thd2 + 2.0 * thd3 + thd4)
        R_out[i, 5] = thd + h6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4)
        R_out[i, 6] = v + h6 * (e1 + 2.0 * e2 + 2.0 * e3 + e4)
        R_out[i, 7] = ph + h6 * (tau1 + 2.0 * tau1 + 2.0 * tau1 + tau1)
        SX[0, i], SY[0, i] = x, y
        SX[1, i], SY[1, i] = x2, y2
        SX[2, i], SY[2, i] = x3, y3
        SX[3, i], SY[3, i] = x4, y4
    # the target (Eqs 40-42): target._target_rates at each stage, the escape force from the
    # cars' positions at that stage
    X0, X1, X2, X3 = T[0], T[1], T[2], T[3]
    fx, fy = _escape(SX[0], SY[0], n, X0, X2)
    k1a = (k_t * (fx + w[0]) - c_t * X1) / m_t
    k1b = (k_t * (fy + w[1]) - c_t * X3) / m_t
    k10, k11, k12, k13 = X1, k1a, X3, k1b
    Y0, Y1, Y2, Y3 = X0 + h * k10, X1 + h * k11, X2 + h * k12, X3 + h * k13
    fx, fy = _escape(SX[1], SY[1], n, Y0, Y2)
    k20, k22 = Y1, Y3
    k21 = (k_t * (fx + w[0]) - c_t * Y1) / m_t
    k23 = (k_t * (fy + w[1]) - c_t * Y3) / m_t
    Y0, Y1, Y2, Y3 = X0 + h * k20, X1 + h * k21, X2 + h * k22, X3 + h * k23
    fx, fy = _escape(SX[2], SY[2], n, Y0, Y2)
    k30, k32 = Y1, Y3
    k31 = (k_t * (fx + w[0]) - c_t * Y1) / m_t
    k33 = (k_t * (fy + w[1]) - c_t * Y3) / m_t
    Y0, Y1, Y2, Y3 = X0 + dt * k30, X1 + dt * k31, X2 + dt * k32, X3 + dt * k33
    fx, fy = _escape(SX[3], SY[3], n, Y0, Y2)
    k40, k42 = Y1, Y3
    k41 = (k_t * (fx + w[0]) - c_t * Y1) / m_t
    k43 = (k_t * (fy + w[1]) - c_t * Y3) / m_t
    T_out[0] = X0 + h6 * (k10 + 2.0 * k20 + 2.0 * k30 + k40)
    T_out[1] = X1 + h6 * (k11 + 2.0 * k21 + 2.0 * k31 + k41)
    T_out[2] = X2 + h6 * (k12 + 2.0 * k22 + 2.0 * k32 + k42)
    T_out[3] = X3 + h6 * (k13 + 2.0 * k23 + 2.0 * k33 + k43)
