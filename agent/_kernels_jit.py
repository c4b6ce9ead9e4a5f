"""The numba definitions behind agent.kernels (imported only when the kernels are on; see
agent.kernels for what they compute and why). Module-level functions, so that numba's
on-disk cache can hold them."""

import math

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _chol_inv(S, out):  # pragma: no cover - compiled
    """out = S^-1 for a symmetric positive-definite (m, m) S by Cholesky. False if S is not
    positive definite (or not finite): the caller then runs the reference path."""
    m = S.shape[0]
    L = np.zeros((m, m))
    for j in range(m):
        s = S[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:  # also catches NaN
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, m):
            t = S[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    Li = np.zeros((m, m))
    for i in range(m):
        Li[i, i] = 1.0 / L[i, i]
        for j in range(i):
            t = 0.0
            for k in range(j, i):
                t -= L[i, k] * Li[k, j]
            Li[i, j] = t / L[i, i]
    for i in range(m):
        for j in range(i, m):
            t = 0.0
            for k in range(j, m):
                t += Li[k, i] * Li[k, j]
            out[i, j] = t
            out[j, i] = t
    return True


@_jit
def _matmul(A, B, out):  # pragma: no cover - compiled
    """out = A @ B for small matrices (plain loops, k innermost)."""
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            t = 0.0
            for k in range(A.shape[1]):
                t += A[i, k] * B[k, j]
            out[i, j] = t


# the nonzero columns of each row (ascending, -1 after the last) of bank_update_predict's
# A = I - K H (H nonzero in columns 0, 2, 4, 6, 7) and of F = I + df/dX dt (Eqs 61, 66, 67)
_A_COLS = np.array([[0, 2, 4, 6, 7, -1], [0, 1, 2, 4, 6, 7], [0, 2, 4, 6, 7, -1], [0, 2, 3, 4, 6, 7],
                    [0, 2, 4, 6, 7, -1], [0, 2, 4, 5, 6, 7], [0, 2, 4, 6, 7, -1], [0, 2, 4, 6, 7, -1]])
_F_COLS = np.array([[0, 1, -1, -1], [1, 4, 6, 7], [2, 3, -1, -1], [3, 4, 6, 7], [4, 5, -1, -1], [5, 6, 7, -1],
                    [6, 7, -1, -1], [7, -1, -1, -1]])


@_jit
def _coefficients(ct, st, cp, sp, d, k1):  # pragma: no cover - compiled
    """model._coefficients_cs, the same expressions: a1..a7 of Eqs 3, 9, 13."""
    a1 = cp * ct - st * sp * 0.5
    a2 = st * cp + ct * sp * 0.5
    a3 = sp / (2.0 * d)
    a4 = sp * ct + st * cp * 0.5
    a5 = st * sp - ct * cp * 0.5
    a6 = a1 * a1 + a2 * a2 + k1 * d * a3 * a3
    a7 = k1 * cp * 0.5 * a3 - a5 * a2 - a4 * a1
    return a1, a2, a3, a4, a5, a6, a7


@_jit
def _predict_filter(xp, Pu, tau1, tau2, ax, ay, m_, d, k1, dt, Q, F, T, x_out, P_out, n):  # pragma: no cover
    """One teammate filter's prediction from (xp, Pu) to the next tick with the sender's
    torques (tau1, tau2), into x_out[n], P_out[n]; F, T: (8, 8) scratch. The prediction of
    bank_update_predict (at the posterior) and of bank_predict."""
    # F = I + df/dX dt and f at the posterior (Eqs 17, 61, 66, 67; model._rates_a,
    # model._jacobian_a with the coefficients of model._coefficients_cs)
    theta, v, phi = xp[4], xp[6], xp[7]
    ct, st, cp, sp = math.cos(theta), math.sin(theta), math.cos(phi), math.sin(phi)
    a1, a2, a3, a4, a5, a6, a7 = _coefficients(ct, st, cp, sp, d, k1)
    vv, tv, r7, t2 = v * v, tau1 * v, a7 / a6, tau2 / (m_ * a6)
    v_dot = (tau2 / m_ - tv * a7) / a6
    x_dd = -vv * a2 * a3 - tv * (a1 * r7 + a4) + t2 * a1
    y_dd = vv * a1 * a3 - tv * (a2 * r7 + a5) + t2 * a2
    th_dd = tv * (cp / (2.0 * d) - a3 * r7) + t2 * a3
    a3_p = cp / (2.0 * d)
    a6_p = -2.0 * (a1 * a4 + a2 * a5) + 2.0 * k1 * d * a3 * a3_p
    a7_p = k1 / 2.0 * (-sp * a3 + cp * a3_p) - (a2 * a2 - a5 * a5) - (a1 * a1 - a4 * a4)
    inv6 = 1.0 / a6
    vdj = (tau2 / m_ - tv * a7) * inv6
    vd_v = -tau1 * a7 * inv6
    vd_p = -(tv * a7_p + vdj * a6_p) * inv6
    for i in range(8):
        for j in range(8):
            F[i, j] = 1.0 if i == j else 0.0
    F[0, 1] = F[2, 3] = F[4, 5] = dt
    F[1, 4] = (-vdj * a2 + tv * a5 - vv * a3 * a1) * dt
    F[1, 6] = (vd_v * a1 - tau1 * a4 - 2.0 * v * a3 * a2) * dt
    F[1, 7] = (vd_p * a1 - vdj * a4 - tv * a1 - vv * (a3_p * a2 - a3 * a5)) * dt
    F[3, 4] = (vdj * a1 - tv * a4 - vv * a3 * a2) * dt
    F[3, 6] = (vd_v * a2 - tau1 * a5 + 2.0 * v * a3 * a1) * dt
    F[3, 7] = (vd_p * a2 - vdj * a5 - tv * a2 + vv * (a3_p * a1 - a3 * a4)) * dt
    F[5, 6] = (vd_v * a3 + tau1 * a3_p) * dt
    F[5, 7] = (vd_p * a3 + vdj * a3_p - tv * sp / (2.0 * d)) * dt
    F[6, 6] = 1.0 + vd_v * dt
    F[6, 7] = vd_p * dt
    # x' = x+ + f dt (Eq 19), f = relative_fx (Eq 66: own acceleration subtracted)
    x_out[n, 0] = xp[0] + dt * xp[1]
    x_out[n, 1] = xp[1] + dt * (x_dd - ax)
    x_out[n, 2] = xp[2] + dt * xp[3]
    x_out[n, 3] = xp[3] + dt * (y_dd - ay)
    x_out[n, 4] = xp[4] + dt * xp[5]
    x_out[n, 5] = xp[5] + dt * th_dd
    x_out[n, 6] = xp[6] + dt * v_dot
    x_out[n, 7] = xp[7] + dt * tau1
    # P' = F Pu F' + Q, F's zeros skipped (_F_COLS)
    for i in range(8):
        for j in range(8):
            t = 0.0
            for c in range(_F_COLS.shape[1]):
                k = _F_COLS[i, c]
                if k < 0:
                    break
                t += F[i, k] * Pu[k, j]
            T[i, j] = t
    for i in range(8):
        for j in range(i, 8):
            t = Q[i, j]
            for c in range(_F_COLS.shape[1]):
                k = _F_COLS[j, c]
                if k < 0:
                    break
                t += T[i, k] * F[j, k]
            P_out[n, i, j] = t
            P_out[n, j, i] = t


@_jit
def bank_update_predict(x, P, z, tau, ax, ay, sensor, robot, dt, Q, x_out, P_out):  # pragma: no cover
    """Update every filter m with z[m] and predict it to the next tick with tau[m].

    x (M, 8), P (M, 8, 8): the filters; z (M, 5): [P cos Psi, P sin Psi, theta, v, Phi]
    (Eqs 44, 53); tau (M, 2): the senders' applied torques; (ax, ay): robot i's own
    acceleration over the step (the G term, Eq 65); sensor = [p0, alpha, sigma_psi,
    sigma_p, sigma_theta, sigma_v, sigma_phi]; robot = [m, d, k1]; Q (8, 8) = R_1^ij.
    Writes x_out, P_out; returns False (outputs undefined) if some innovation
    covariance is not positive definite.
    """
    p0, alpha, sg_psi, sg_p = sensor[0], sensor[1], sensor[2], sensor[3]
    r_th, r_v, r_ph = sensor[4] * sensor[4], sensor[5] * sensor[5], sensor[6] * sensor[6]
    m_, d, k1 = robot[0], robot[1], robot[2]
    two_pi = 2.0 * math.pi
    M = x.shape[0]
    R = np.zeros((5, 5))
    R[2, 2], R[3, 3], R[4, 4] = r_th, r_v, r_ph
    PHt = np.empty((8, 5))
    KR = np.empty((8, 5))
    S = np.empty((5, 5))
    Si = np.empty((5, 5))
    K = np.empty((8, 5))
    A = np.empty((8, 8))
    T = np.empty((8, 8))
    Pu = np.empty((8, 8))
    F = np.empty((8, 8))
    xp = np.empty(8)
    y = np.empty(5)
    for n in range(M):
        rx, ry = x[n, 0], x[n, 2]
        # Eqs 43, 47, 52-60 at the estimate (as estimate._teammate_terms)
        Rr = math.hypot(rx, ry)
        lnR = math.log(Rr)
        Pw = p0 + alpha * lnR
        zx, zy = Pw * rx / Rr, Pw * ry / Rr
        R2 = rx * rx + ry * ry
        R3 = R2 * Rr
        h00 = (ry * ry * Pw + alpha * rx * rx) / R3
        h02 = -rx * ry * (p0 + alpha * (lnR - 1.0)) / R3
        h12 = (rx * rx * Pw + alpha * ry * ry) / R3
        c, sn = rx / Rr, ry / Rr
        q11, q12 = -sn * Pw * sg_psi, c * sg_p
        q21, q22 = c * Pw * sg_psi, sn * sg_p
        w1, w2 = -sn * sg_psi * sg_p, c * sg_psi * sg_p
        R[0, 0] = q11 * q11 + q12 * q12 + w1 * w1
        R[0, 1] = R[1, 0] = q11 * q21 + q12 * q22 + w1 * w2
        R[1, 1] = q21 * q21 + q22 * q22 + w2 * w2
        # residual, body angle wrapped to (-pi, pi] (estimate._wrap_scalar)
        y[0] = z[n, 0] - zx
        y[1] = z[n, 1] - zy
        w = (z[n, 2] - x[n, 4] + math.pi) % two_pi - math.pi
        y[2] = math.pi if w == -math.pi else w
        y[3] = z[n, 3] - x[n, 6]
        y[4] = z[n, 4] - x[n, 7]
        # S = H P H' + R, K = P H' S^-1; H's zeros skipped (rows 0-1: columns 0 and 2;
        # rows 2-4: ones at 4, 6, 7), which leaves every sum as the dense loop's: a skipped
        # term is an exact 0 (finite P)
        for i in range(8):
            pi0, pi2 = P[n, i, 0], P[n, i, 2]
            PHt[i, 0] = pi0 * h00 + pi2 * h02
            PHt[i, 1] = pi0 * h02 + pi2 * h12
            PHt[i, 2] = P[n, i, 4]
            PHt[i, 3] = P[n, i, 6]
            PHt[i, 4] = P[n, i, 7]
        for j in range(5):
            S[0, j] = R[0, j] + h00 * PHt[0, j] + h02 * PHt[2, j]
            S[1, j] = R[1, j] + h02 * PHt[0, j] + h12 * PHt[2, j]
            S[2, j] = R[2, j] + PHt[4, j]
            S[3, j] = R[3, j] + PHt[6, j]
            S[4, j] = R[4, j] + PHt[7, j]
        for i in range(5):  # symmetric by construction; make it exactly so
            for j in range(i + 1, 5):
                S[i, j] = S[j, i] = 0.5 * (S[i, j] + S[j, i])
        if not _chol_inv(S, Si):
            return False
        _matmul(PHt, Si, K)
        for i in range(8):
            t = x[n, i]
            for k in range(5):
                t += K[i, k] * y[k]
            xp[i] = t
        # Joseph form: Pu = A P A' + K R K', A = I - K H (A is I but for columns 0, 2, 4,
        # 6, 7: _A_COLS; K R once per filter, R's zeros skipped)
        for i in range(8):
            for j in range(8):
                A[i, j] = 1.0 if i == j else 0.0
            k0, k1_ = K[i, 0], K[i, 1]
            A[i, 0] = (1.0 if i == 0 else 0.0) - k0 * h00 - k1_ * h02
            A[i, 2] = (1.0 if i == 2 else 0.0) - k0 * h02 - k1_ * h12
            A[i, 4] = (1.0 if i == 4 else 0.0) - K[i, 2]
            A[i, 6] = (1.0 if i == 6 else 0.0) - K[i, 3]
            A[i, 7] = (1.0 if i == 7 else 0.0) - K[i, 4]
            KR[i, 0] = K[i, 0] * R[0, 0] + K[i, 1] * R[1, 0]
            KR[i, 1] = K[i, 0] * R[0, 1] + K[i, 1] * R[1, 1]
            KR[i, 2] = K[i, 2] * R[2, 2]
            KR[i, 3] = K[i, 3] * R[3, 3]
            KR[i, 4] = K[i, 4] * R[4, 4]
        for i in range(8):
            for j in range(8):
                t = 0.0
                for c in range(_A_COLS.shape[1]):
                    k = _A_COLS[i, c]
                    if k < 0:
                        break
                    t += A[i, k] * P[n, k, j]
                T[i, j] = t
        for i in range(8):
            for j in range(i, 8):
                t = 0.0
                for c in range(_A_COLS.shape[1]):
                    k = _A_COLS[j, c]
                    if k < 0:
                        break
                    t += T[i, k] * A[j, k]
                u = 0.0
                for a in range(5):
                    u += KR[i, a] * K[j, a]
                Pu[i, j] = Pu[j, i] = t + u
        _predict_filter(xp, Pu, tau[n, 0], tau[n, 1], ax, ay, m_, d, k1, dt, Q, F, T, x_out, P_out, n)
    return True


@_jit
def bank_predict(x, P, tau, ax, ay, robot, dt, Q, x_out, P_out):  # pragma: no cover - compiled
    """The prediction alone of every filter (a tick that updates none, or after the
    updates of a tick with newcomers): x_out, P_out from x (M, 8), P (M, 8, 8) with the
    senders' torques tau (M, 2), as TeammateBank._step's numpy path (relative_fx and F of
    Eqs 61, 66, 67, ekf_predict)."""
    m_, d, k1 = robot[0], robot[1], robot[2]
    F = np.empty((8, 8))
    T = np.empty((8, 8))
    for n in range(x.shape[0]):
        _predict_filter(x[n], P[n], tau[n, 0], tau[n, 1], ax, ay, m_, d, k1, dt, Q, F, T, x_out, P_out, n)


@_jit
def ekf_update(x, P, y, H, R, x_out, P_out):  # pragma: no cover - compiled
    """One Joseph-form EKF update (estimate._ekf_update_inv): K = P H' S^-1 with S = H P H' + R,
    x+ = x + K y, P+ = (I - K H) P (I - K H)' + K R K' (exactly symmetric). x (n,), P (n, n),
    y (m,), H (m, n), R (m, m). Writes x_out, P_out; returns the NIS y' S^-1 y, or NaN
    (outputs undefined) when S is not positive definite or anything is not finite."""
    n, m = x.shape[0], y.shape[0]
    PHt = np.empty((n, m))
    for i in range(n):
        for j in range(m):
            t = 0.0
            for k in range(n):
                t += P[i, k] * H[j, k]
            PHt[i, j] = t
    S = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            t = R[i, j]
            for k in range(n):
                t += H[i, k] * PHt[k, j]
            S[i, j] = t
    for i in range(m):  # symmetric by construction; make it exactly so
        for j in range(i + 1, m):
            S[i, j] = S[j, i] = 0.5 * (S[i, j] + S[j, i])
    Si = np.empty((m, m))
    if not _chol_inv(S, Si):
        return math.nan
    K = np.empty((n, m))
    _matmul(PHt, Si, K)
    for i in range(n):
        t = x[i]
        for k in range(m):
            t += K[i, k] * y[k]
        x_out[i] = t
    A = np.empty((n, n))  # I - K H
    for i in range(n):
        for j in range(n):
            t = 1.0 if i == j else 0.0
            for k in range(m):
                t -= K[i, k] * H[k, j]
            A[i, j] = t
    T = np.empty((n, n))
    _matmul(A, P, T)
    KR = np.empty((n, m))
    _matmul(K, R, KR)
    for i in range(n):
        for j in range(i, n):
            t = 0.0
            for k in range(n):
                t += T[i, k] * A[j, k]
            for k in range(m):
                t += KR[i, k] * K[j, k]
            P_out[i, j] = t
            P_out[j, i] = t
    nis = 0.0
    for i in range(m):
        t = 0.0
        for j in range(m):
            t += Si[i, j] * y[j]
        nis += y[i] * t
    if not math.isfinite(nis):
        return math.nan
    for i in range(n):
        if not math.isfinite(x_out[i]):
            return math.nan
    return nis


@_jit
def bank_update_predict_raw(x, P, raw, ax, ay, sensor, robot, dt, Q, x_out, P_out, tau_out):  # pragma: no cover
    """bank_update_predict from the receptions as they came (raw (M, 8): the fields of
    estimate.Reception, sender first): z = [rss cos psi, rss sin psi, theta, v, Phi] as
    estimate._teammate_z_list computes it (the same libm cos and sin, the same products, so
    the same floats) and tau = (tau1, tau2), written to tau_out (M, 2)."""
    M = raw.shape[0]
    z = np.empty((M, 5))
    for n in range(M):
        rss, psi = raw[n, 1], raw[n, 2]
        z[n, 0] = math.cos(psi) * rss
        z[n, 1] = math.sin(psi) * rss
        z[n, 2] = raw[n, 3]
        z[n, 3] = raw[n, 4]
        z[n, 4] = raw[n, 5]
        tau_out[n, 0] = raw[n, 6]
        tau_out[n, 1] = raw[n, 7]
    return bank_update_predict(x, P, z, tau_out, ax, ay, sensor, robot, dt, Q, x_out, P_out)


@_jit
def safety(prox, theta, ovx, ovy, team, x_it, has_target, ax, ay, k):  # pragma: no cover - compiled
    """control.safety_acceleration (the safety layer, ours) on arrays: prox (K, 2) the
    returns (range, bearing); team (M, >= 4) the teammate filters' relative states (rows
    [x, x_dot, y, y_dot, ...]); x_it (4,) the target filter's (read only with has_target);
    (ax, ay) the group law's q_dd_d; k = [d_0, d_s, a_b, t_r, half length, half width, gate,
    target radius, k_s, k_b]. Returns (ax, ay, hold, hit): hit False means "no return near
    enough" (the caller leaves q_dd_d as it was). Every teammate row is matched (the
    reference's prefilter by reach is exact, so it changes nothing)."""
    d0, band, a_b, t_r, hl, hw, gate, r_t, k_s, k_b = k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8], k[9]
    half_diag = math.hypot(hl, hw)
    ct, st = math.cos(theta), math.sin(theta)
    gate_r2 = (half_diag + gate) ** 2
    gate_t2 = (r_t + gate) ** 2
    hit = False
    hold = False
    for p in range(prox.shape[0]):
        rho, psi = prox[p, 0], prox[p, 1]
        px, py = rho * math.cos(psi), rho * math.sin(psi)
        u = px * ct + py * st  # the return in body axes
        v = py * ct - px * st
        eu, ev = abs(u) - hl, abs(v) - hw
        if eu > 0.0 or ev > 0.0:
            qu = max(-hl, min(hl, u))
            qv = max(-hw, min(hw, v))
            gu, gv = u - qu, v - qv
            clearance = math.hypot(gu, gv)
        else:  # inside the own footprint (noise): push along the line from the centre
            gu, gv = u, v
            clearance = max(eu, ev)
        g = math.hypot(gu, gv)
        if g == 0.0:
            continue
        nx, ny = (gu * ct - gv * st) / g, (gu * st + gv * ct) / g
        own_n = ovx * nx + ovy * ny
        matched = False
        vc = 0.0
        for j in range(team.shape[0]):
            dx, dy = team[j, 0] - px, team[j, 2] - py
            if dx * dx + dy * dy < gate_r2:
                vj = -(team[j, 1] * nx + team[j, 3] * ny)
                if not matched or vj > vc:
                    vc, matched = vj, True
        if has_target:
            dx, dy = x_it[0] - px, x_it[2] - py
            if dx * dx + dy * dy < gate_t2:
                vj = -(x_it[1] * nx + x_it[3] * ny)
                if not matched or vj > vc:
                    vc, matched = vj, True
        if not matched:
            vc = own_n
        m = clearance - d0 - (vc * t_r + vc * vc / (2.0 * a_b) if vc > 0.0 else 0.0)
        if m >= 2.0 * band:
            continue
        an = ax * nx + ay * ny
        if an > 0.0:
            f = min(1.0, 2.0 - m / band)
            ax -= f * an * nx
            ay -= f * an * ny
            hit = True
        if m >= band:
            continue
        w = min(2.0, 1.0 - m / band)
        a = k_s * w + (k_b * w * vc if vc > 0.0 else 0.0)
        ax -= a * nx
        ay -= a * ny
        hit = True
        if m < 0.0 and own_n > 0.0:
            hold = True
    return ax, ay, hold, hit


@_jit
def receptions_check(a, lim):  # pragma: no cover - compiled
    """The first bad packet of a receptions block a (M, 8), or -1: a packet is good when its
    sender a[i, 0] is an integer in [0, lim[0]] and every other item has |a[i, j]| <=
    lim[j] (NaN fails the comparison); protocol._receptions' numpy check, packet by packet."""
    for i in range(a.shape[0]):
        s = a[i, 0]
        if not (0.0 <= s <= lim[0]) or math.floor(s) != s:
            return i
        for j in range(1, a.shape[1]):
            if not abs(a[i, j]) <= lim[j]:
                return i
    return -1


@_jit
def group_law(team, x_it, atx, aty, R_R, g):  # pragma: no cover - compiled
    """control.desired_acceleration (Eq 100 with our spring bound, guard and ring slide) on
    arrays, the same operations in the same order: team (M, >= 4) rows [x_ij, x_dot_ij,
    y_ij, y_dot_ij, ...]; x_it (4,); (atx, aty) the target's acceleration; g = the control
    constants of kernels.brain_constants (GL_* there). Returns (ax, ay)."""
    kp, kd, two_sided, a_s, R_s, guard = g[0], g[1], g[2] > 0.0, g[3], g[4], g[5]
    slide_k, sin_cone, slide_range = g[6], g[7], g[8]
    R_t, delta, a_, kp_far, kp_near, kd_far, kd_near = g[9], g[10], g[11], g[12], g[13], g[14], g[15]
    ax = 0.0
    ay = 0.0
    x, xd, y, yd = x_it[0], x_it[1], x_it[2], x_it[3]
    R_it = math.hypot(x, y)
    bounded = a_s >= 0.0 and R_it < R_s
    sx = 0.0
    sy = 0.0
    slide = slide_k if R_it > 1e-9 else 0.0
    R_slide = max(R_R, slide_range)
    for n in range(team.shape[0]):
        jx, jxd, jy, jyd = team[n, 0], team[n, 1], team[n, 2], team[n, 3]
        R = math.hypot(jx, jy)
        if R > 1e-9 and (two_sided or R < R_R):
            s = kp * (R - R_R) / R
            if not bounded:
                ax += s * jx
                ay += s * jy
            else:
                sx += s * jx
                sy += s * jy
                if R < guard and jx * jxd + jy * jyd < 0.0:
                    gg = kp * (R - guard) / R
                    ax += gg * jx
                    ay += gg * jy
        if slide > 0.0 and R_slide > R > 1e-9:
            cr = x * jy - y * jx
            sn = cr / (R_it * R)
            if abs(sn) < sin_cone and R_it > math.hypot(jx - x, jy - y):
                k = slide * kp * (R_slide - R) * (1.0 - abs(sn) / sin_cone) / R_it
                if cr >= 0.0:
                    tx, ty = y * k, -x * k
                else:
                    tx, ty = -y * k, x * k
                if not bounded:
                    ax += tx
                    ay += ty
                else:
                    sx += tx
                    sy += ty
        ax += kd * jxd
        ay += kd * jyd
    if bounded:
        mag = math.hypot(sx, sy)
        if mag > a_s:
            sx *= a_s / mag
            sy *= a_s / mag
        ax += sx
        ay += sy
    D = R_it - (R_t + delta)  # Eqs 101-103 (control.gain_blend)
    beta = (1.0 + math.tanh(D * a_ * a_)) / 2.0
    kp_t = beta * kp_far + (1.0 - beta) * kp_near
    kd_t = beta * kd_far + (1.0 - beta) * kd_near
    if R_it > 1e-9:
        s = kp_t * (R_it - R_t) / R_it
        ax += s * x
        ay += s * y
    ax += kd_t * xd + atx
    ay += kd_t * yd + aty
    return ax, ay


@_jit
def brain_tick(bx, bP, raw, tx, tP, prox, inp, kon, Q, tphi, tB, tQ,
               bx_out, bP_out, tau_out, tx_out, tP_out, out):  # pragma: no cover - compiled
    """Brain.step's estimation and group law on the usual tick, in one call (issue 15): the
    target filter's prediction (Eq 88, TargetFilter.predict), the teammate bank's update and
    prediction from the receptions as they came (bank_update_predict_raw), the target's
    update with camera and tracer (ekf_update, Eqs 89-92), the escape force and the target's
    acceleration (Eqs 90, 40), the group law (group_law, Eq 100) and the safety layer
    (safety). The layouts of inp and kon are kernels.brain_constants' (IN_*, K_*). Writes
    the filters' new states to the *_out arrays and out = [q_dd_x, q_dd_y, hold, F_x, F_y,
    nis]; returns 0, or (outputs undefined, nothing else changed) 1 when the bank declines,
    2 when the target update does, 3 when the safety layer's result is not finite: the
    caller then runs Brain.step's separate steps, which behave as they always did."""
    dt = kon[0]
    apx, apy, vpx, vpy, fx, fy = inp[0], inp[1], inp[2], inp[3], inp[4], inp[5]
    # target: predict to t_k (Eq 88, as TargetFilter.predict on floats, P by phi P phi' + Q)
    corr1 = (kon[11] * vpx - apx) * dt
    corr3 = (kon[11] * vpy - apy) * dt
    xp = np.empty(4)
    for r in range(4):
        c = corr1 if r == 1 else (corr3 if r == 3 else 0.0)
        xp[r] = (tphi[r, 0] * tx[0] + tphi[r, 1] * tx[1] + tphi[r, 2] * tx[2] + tphi[r, 3] * tx[3]
                 + (tB[r, 0] * fx + tB[r, 1] * fy) * dt + c)
    T = np.empty((4, 4))
    _matmul(tphi, tP, T)
    Pp = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            t = 0.0
            for k in range(4):
                t += T[i, k] * tphi[j, k]
            Pp[i, j] = t + tQ[i, j]
    # teammates: update with tick k-1's receptions, predict to t_k
    if not bank_update_predict_raw(bx, bP, raw, apx, apy, kon[1:8], kon[8:11], dt, Q, bx_out, bP_out, tau_out):
        return 1
    # target: update with camera + tracer (TargetFilter.update; the camera block of R as
    # estimate._target_R_block)
    rx, ry = xp[0], xp[2]
    Rr = math.hypot(rx, ry)
    sp, sR = kon[12], kon[13]
    q11, q12 = -ry * sp, rx / Rr * sR
    q21, q22 = rx * sp, ry / Rr * sR
    w1, w2 = -ry * sp * sR / Rr, rx * sp * sR / Rr
    R = np.zeros((4, 4))
    R[0, 0] = q11 * q11 + q12 * q12 + w1 * w1
    R[0, 1] = R[1, 0] = q11 * q21 + q12 * q22 + w1 * w2
    R[1, 1] = q21 * q21 + q22 * q22 + w2 * w2
    R[2, 2], R[3, 3] = kon[14], kon[15]
    y = np.empty(4)
    y[0], y[1], y[2], y[3] = inp[6] - rx, inp[7] - ry, inp[8] - rx, inp[9] - ry
    H = np.zeros((4, 4))
    H[0, 0] = H[1, 2] = H[2, 0] = H[3, 2] = 1.0
    nis = ekf_update(xp, Pp, y, H, R, tx_out, tP_out)
    if nis != nis:
        return 2
    # escape force (Eq 90, estimate._escape_force_xy) and the target's acceleration (Eq 40)
    ttx, tty = tx_out[0], tx_out[2]
    d2 = ttx * ttx + tty * tty
    if d2 == 0.0:
        Fx = Fy = math.nan
    else:
        Fx, Fy = ttx / d2, tty / d2
        for n in range(bx_out.shape[0]):
            px, py = ttx - bx_out[n, 0], tty - bx_out[n, 2]
            d2 = px * px + py * py
            if d2 == 0.0:
                Fx = Fy = math.nan
                break
            Fx += px / d2
            Fy += py / d2
    ovx, ovy = inp[10], inp[11]
    k_t, c_t, m_t = kon[16], kon[17], kon[18]
    atx = (k_t * Fx - c_t * (tx_out[1] + ovx)) / m_t
    aty = (k_t * Fy - c_t * (tx_out[3] + ovy)) / m_t
    ax, ay = group_law(bx_out, tx_out, atx, aty, inp[13], kon[19:35])
    hold = False
    if inp[14] > 0.0 and prox.shape[0] > 0:  # the safety layer, when on and something is near
        sx, sy, shold, hit = safety(prox, inp[12], ovx, ovy, bx_out, tx_out, True, ax, ay, kon[35:45])
        if not (math.isfinite(sx) and math.isfinite(sy)):
            return 3
        if hit:
            ax, ay, hold = sx, sy, shold
    out[0], out[1], out[2], out[3], out[4], out[5] = ax, ay, 1.0 if hold else 0.0, Fx, Fy, nis
    return 0


@_jit
def _lo_hi(x, lo, hi):  # pragma: no cover - compiled
    """Python's max(lo, min(hi, x)) with its NaN behaviour: min(hi, x) keeps hi unless x < hi,
    max(lo, y) keeps lo unless y > lo (a NaN x gives hi)."""
    y = x if x < hi else hi
    return y if y > lo else lo


@_jit
def torques(v, phi, xd_d, yd_d, xdd_d, ydd_d, a1, a2, a3, a4, a5, a6, a7, ct, st, turn_side, hold,
            kt):  # pragma: no cover - compiled
    """control._torques_a with control._smooth_steering (Eqs 25-35 and our smooth steering),
    the same operations in the same order; kt = kernels.torque_constants (T_* there).
    Returns (tau1, tau2, phi_d, phi_d_dot, turn_side)."""
    paper, k_phi, tau1_max, sat, forward_only = kt[0] > 0.0, kt[1], kt[2], kt[4] > 0.0, kt[5] > 0.0
    turn_threshold, turn_speed, brake_time_s, speed_floor, lim, m = kt[6], kt[7], kt[8], kt[9], kt[10], kt[13]
    a9 = yd_d * ct - xd_d * st  # Eq 30
    a10 = yd_d * st + xd_d * ct
    b1 = ydd_d * ct - xdd_d * st  # Eq 32
    b2 = -yd_d * st - xd_d * ct
    b3 = ydd_d * st + xdd_d * ct
    b4 = yd_d * ct - xd_d * st
    theta_dot = v * a3
    a9_dot = b1 + theta_dot * b2  # Eq 33
    a10_dot = b3 + theta_dot * b4
    a8 = a1 * a1 + a2 * a2
    behind = False
    if paper:
        phi_d = math.atan(2.0 * a9 / a10) if a10 != 0.0 else math.copysign(math.pi / 2, a9)
        den = a10 * a10 + 4.0 * a9 * a9
        phi_d_dot = 2.0 * (a9_dot * a10 - a10_dot * a9) / den if den > 0.0 else 0.0
    else:
        floor2 = speed_floor * speed_floor
        speed2 = a9 * a9 + a10 * a10
        w = speed2 / (speed2 + floor2)
        behind = forward_only and a10 < 0.0
        if behind:
            phi_d = _lo_hi(math.atan2(2.0 * a9, a10), -lim, lim)
            phi_d_dot = 0.0
        else:
            phi_d = math.atan(2.0 * a9 / a10) if a10 != 0.0 else math.copysign(math.pi / 2, a9)
            phi_d_dot = 2.0 * (a9_dot * a10 - a10_dot * a9) / (a10 * a10 + 4.0 * a9 * a9 + floor2)
        phi_d, phi_d_dot = w * phi_d, w * phi_d_dot
        if behind:
            if turn_side == 0.0:
                turn_side = 1.0 if a9 >= 0.0 else -1.0
            q = abs(phi_d / w) if w > 0.0 else lim
            phi_d = turn_side * (q if q < lim else lim) * w
    if not behind:
        turn_side = 0.0
    tau1 = -k_phi * (phi - phi_d) + phi_d_dot  # Eq 35
    tau1_eff = _lo_hi(tau1, -tau1_max, tau1_max) if sat else tau1
    v_dot = (xdd_d * a1 + ydd_d * a2) / a8 + v * (a4 * a1 + a5 * a2) / a8 * tau1_eff  # Eq 25
    if not paper and forward_only:
        if behind:
            fast = a9 * a9 + a10 * a10 > turn_threshold * turn_threshold
            v_dot = ((turn_speed if fast and not hold else 0.0) - v) / brake_time_s
        else:
            floor_v = -v / brake_time_s
            v_dot = floor_v if floor_v > v_dot else v_dot  # max(v_dot, -v / brake_time_s)
    tau2 = m * (v_dot * a6 + tau1_eff * v * a7)  # Eq 15 (= Eq 26 for the paper law)
    return tau1, tau2, phi_d, phi_d_dot, turn_side


@_jit
def brain_step(bx, bP, raw, tx, tP, prox, inp, kon, kt, Q, tphi, tB, tQ,
               bx_out, bP_out, tau_out, tx_out, tP_out, out):  # pragma: no cover - compiled
    """The whole of Brain.step's usual tick in one call (issue 15): own motion over the last
    step (Brain._own_motion_prev: Eqs 4-5 and rows 1, 3 of Eq 17 at the previous state with
    the applied torque), the coefficients at the state now (Brain._coefficients), brain_tick
    (estimation, group law, safety layer), the desired velocity and the torques
    (control._torques_a), a command that is not finite replaced by (0, 0) as Brain.step does,
    and the actuator's torques for the radio (model._actuator_pair). inp = kernels.STEP_IN_*,
    out = kernels.STEP_OUT_*; returns brain_tick's status (outputs undefined unless 0)."""
    m_, d, k1, dt = kon[8], kon[9], kon[10], kon[0]
    th, v, ph, pth, pv, pph = inp[0], inp[1], inp[2], inp[3], inp[4], inp[5]
    tau1_p, tau2_p, u1_p, u2_p = inp[6], inp[7], inp[8], inp[9]
    # own motion over [t_{k-1}, t_k] (model._rates_a at the previous state, its torques)
    p1, p2, p3, p4, p5, p6, p7 = _coefficients(math.cos(pth), math.sin(pth), math.cos(pph), math.sin(pph), d, k1)
    vv, tv, r7, t2 = pv * pv, tau1_p * pv, p7 / p6, tau2_p / (m_ * p6)
    apx = -vv * p2 * p3 - tv * (p1 * r7 + p4) + t2 * p1
    apy = vv * p1 * p3 - tv * (p2 * r7 + p5) + t2 * p2
    ct, st = math.cos(th), math.sin(th)
    a1, a2, a3, a4, a5, a6, a7 = _coefficients(ct, st, math.cos(ph), math.sin(ph), d, k1)
    ovx, ovy = v * a1, v * a2
    t_in = np.empty(15)
    t_in[0], t_in[1], t_in[2], t_in[3] = apx, apy, pv * p1, pv * p2
    for n in range(6):  # F_hat of the last tick, z
        t_in[4 + n] = inp[10 + n]
    t_in[10], t_in[11], t_in[12], t_in[13], t_in[14] = ovx, ovy, th, inp[16], inp[17]
    t_out = np.empty(6)
    status = brain_tick(bx, bP, raw, tx, tP, prox, t_in, kon, Q, tphi, tB, tQ, bx_out, bP_out, tau_out, tx_out,
                        tP_out, t_out)
    if status != 0:
        return status
    qx, qy, hold = t_out[0], t_out[1], t_out[2] > 0.0
    if inp[18] > 0.0:  # desired_velocity = "integrated" with a desired velocity of the last tick
        bvx, bvy = inp[19], inp[20]
    else:
        bvx, bvy = ovx, ovy
    h = kt[11]
    vdx, vdy = bvx + qx * h, bvy + qy * h
    u1, u2, phi_d, phi_d_dot, side = torques(v, ph, vdx, vdy, qx, qy, a1, a2, a3, a4, a5, a6, a7, ct, st, inp[21],
                                             hold, kt)
    bad = 0.0
    if not (math.isfinite(u1) and math.isfinite(u2)):
        u1, u2, bad = 0.0, 0.0, 1.0
    # the actuator's torques (model._actuator_pair)
    tau1_max, tau2_max, rho = kt[2], kt[3], kt[12]
    e = math.exp(-dt / rho)
    r2 = 2.0 * rho
    s1 = -tau1_max if u1_p < -tau1_max else (tau1_max if u1_p > tau1_max else u1_p)
    n1 = -tau1_max if u1 < -tau1_max else (tau1_max if u1 > tau1_max else u1)
    s2 = -tau2_max if u2_p < -tau2_max else (tau2_max if u2_p > tau2_max else u2_p)
    n2 = -tau2_max if u2 < -tau2_max else (tau2_max if u2 > tau2_max else u2)
    for n in range(6):
        out[n] = t_out[n]
    out[6], out[7], out[8], out[9], out[10] = u1, u2, phi_d, phi_d_dot, side
    out[11], out[12] = vdx, vdy
    out[13] = tau1_p * e + (n1 + s1 * e) * dt / r2
    out[14] = tau2_p * e + (n2 + s2 * e) * dt / r2
    out[15] = bad
    return 0
