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

Speed (the in-process run steps this code for every robot every tick): a robot has a
handful of filters, so numpy's cost is per call, not per element. Hence the per-filter
terms (z_hat, Theta, R_2, f, df/dX) are evaluated on Python floats by the same formula
functions the batched public functions use (`_teammate_terms`, agent.model's `_rates_a`,
`_jacobian_a`) and written into reused buffers with one call (`_Pack`); on a tick where
every teammate is heard, TeammateBank runs the update, the prediction and the target
filter's update as one stack (`_update_predict`, `_gain`, `_joseph_predict`). Same
equations as `ekf_update` / `ekf_predict`; only the floating-point rounding differs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from agent import kernels, model
from agent.params import EstimatorParams, RobotParams, SensorParams, TargetParams

_I8 = np.eye(8)
_I4 = np.eye(4)
THETA_ROWS_Z = 2  # index of theta_j in z^ij


def wrap_angle(a):
    """Wrap to (-pi, pi]. Idempotent."""
    w = np.mod(np.asarray(a, dtype=float) + math.pi, 2.0 * math.pi) - math.pi
    return np.where(w == -math.pi, math.pi, w)


def _wrap_scalar(a: float) -> float:
    """wrap_angle on one float (Python's float % is numpy's np.mod: floored, same rounding)."""
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if w == -math.pi else w


try:  # the gufunc behind np.linalg.inv, without that wrapper's per-call checks and errstate
    from numpy.linalg import _umath_linalg

    _INV_GUFUNC = _umath_linalg.inv
except (ImportError, AttributeError):  # pragma: no cover - a numpy without it
    _INV_GUFUNC = None


def _inv(S: np.ndarray) -> np.ndarray:
    """np.linalg.inv for float64 stacks (..., m, m), about 3 us cheaper per call.

    A singular (or non-finite) S makes the gufunc return NaN; then np.linalg.inv runs and
    raises LinAlgError (or returns NaN) exactly as before.
    """
    if _INV_GUFUNC is not None and S.dtype == np.float64:
        S_inv = _INV_GUFUNC(S, signature="d->d")
        # a failed inversion fills its whole matrix with NaN: one entry per matrix tells
        if S_inv.ndim == 2:
            if math.isfinite(S_inv[0, 0]):
                return S_inv
        elif all(map(math.isfinite, S_inv.reshape(-1, S.shape[-1] ** 2)[:, 0].tolist())):
            return S_inv
    return np.linalg.inv(S)


_EYE: dict[int, np.ndarray] = {}


def _eye(n: int) -> np.ndarray:
    """Read-only identity (n, n), built once per n (the hot loop allocates none)."""
    e = _EYE.get(n)
    if e is None:
        e = np.eye(n)
        e.flags.writeable = False
        _EYE[n] = e
    return e


# ---------------------------------------------------------------- teammate filter math


def _teammate_terms(rx, ry, s: SensorParams, hypot, log):
    """The range-dependent terms of Eqs 47, 52-60 at the estimate (rx, ry) = (x_ij, y_ij):
    (zx, zy) of z_hat (Eq 60), (Theta_00, Theta_02 = Theta_10, Theta_12) (Eqs 52, 54, 56) and
    (R_00, R_01 = R_10, R_11) of R_2^ij (Eqs 47, 58).

    Floats (math.hypot, math.log) or arrays (np.hypot, np.log): the one copy of these formulas,
    shared by teammate_hx / teammate_H / teammate_R and TeammateBank's per-filter fast path.
    """
    R = hypot(rx, ry)
    lnR = log(R)
    P = s.p0 + s.alpha * lnR  # Eq 43 without noise
    zx, zy = P * rx / R, P * ry / R  # Eq 60
    # Eqs 52, 54, 56: d(P cos Psi, P sin Psi) / d(x_ij, y_ij)
    R2 = rx * rx + ry * ry
    R3 = R2 * R
    h00 = (ry * ry * P + s.alpha * rx * rx) / R3
    h02 = -rx * ry * (s.p0 + s.alpha * (lnR - 1.0)) / R3
    h12 = (rx * rx * P + s.alpha * ry * ry) / R3
    # Eqs 47, 58: Q1 = [[-s P, c], [c P, s]] diag(sigma_psi, sigma_p); Q2 = [-s, c] sigma_psi sigma_p
    c, sn = rx / R, ry / R
    sp, sq = s.sigma_psi, s.sigma_p
    q11, q12 = -sn * P * sp, c * sq
    q21, q22 = c * P * sp, sn * sq
    w1, w2 = -sn * sp * sq, c * sp * sq
    r00 = q11 * q11 + q12 * q12 + w1 * w1
    r01 = q11 * q21 + q12 * q22 + w1 * w2
    r11 = q21 * q21 + q22 * q22 + w2 * w2
    return zx, zy, h00, h02, h12, r00, r01, r11


def teammate_hx(x: np.ndarray, s: SensorParams) -> np.ndarray:
    """Eq 60: z_hat^ij from X_hat_ij. x (..., 8) -> (..., 5)."""
    zx, zy, *_ = _teammate_terms(x[..., 0], x[..., 2], s, np.hypot, np.log)
    return np.stack([zx, zy, x[..., 4], x[..., 6], x[..., 7]], axis=-1)


def teammate_H(x: np.ndarray, s: SensorParams) -> np.ndarray:  # noqa: N802
    """Eqs 52, 54, 56: Theta^ij (..., 5, 8) at X_hat_ij (columns d/dx_ij and d/dy_ij)."""
    _, _, h00, h02, h12, *_ = _teammate_terms(x[..., 0], x[..., 2], s, np.hypot, np.log)
    H = np.zeros(x.shape[:-1] + (5, 8))
    H[..., 0, 0] = h00
    H[..., 0, 2] = h02
    H[..., 1, 0] = h02
    H[..., 1, 2] = h12
    H[..., 2, 4] = 1.0
    H[..., 3, 6] = 1.0
    H[..., 4, 7] = 1.0
    return H


def teammate_R(x: np.ndarray, s: SensorParams) -> np.ndarray:  # noqa: N802
    """Eqs 47, 58: R_2^ij (..., 5, 5) evaluated at the estimate."""
    *_, r00, r01, r11 = _teammate_terms(x[..., 0], x[..., 2], s, np.hypot, np.log)
    out = np.zeros(x.shape[:-1] + (5, 5))
    out[..., 0, 0] = r00
    out[..., 0, 1] = r01
    out[..., 1, 0] = r01
    out[..., 1, 1] = r11
    out[..., 2, 2] = s.sigma_theta**2
    out[..., 3, 3] = s.sigma_v**2
    out[..., 4, 4] = s.sigma_phi**2
    return out


def teammate_z(rss, psi, theta, v, phi) -> np.ndarray:
    """Eqs 44, 53: the measurement vector from the raw sensor outputs (Eq 43)."""
    return np.array(_teammate_z_list(rss, psi, theta, v, phi))


def _teammate_z_list(rss, psi, theta, v, phi) -> list[float]:
    return [math.cos(psi) * rss, math.sin(psi) * rss, theta, v, phi]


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


def _relative_fx_and_F_values(x_rows, tau_rows, own_acc, r: RobotParams, dt: float) -> list[float]:
    """Per-filter fast path of Eqs 61, 66, 67 on floats, sharing the coefficients a1..a7.

    x_rows: M lists of 8 floats, tau_rows: M pairs. Returns, filter after filter, the 8
    values of `relative_fx` and the ten entries of F = I + df/dX dt (as
    `_I8 + model.jacobian(x, tau) * dt`) at model._JACOBIAN_ENTRIES: the varying values
    of TeammateBank's "predict" _Pack (the rest of F is _F_base(dt)).
    """
    m, d, k1 = model._constants(r)
    ax, ay = own_acc[0], own_acc[1]
    cos, sin = math.cos, math.sin
    coefficients, rates, jacobian = model._coefficients_cs, model._rates_a, model._jacobian_a
    out: list[float] = []
    for (_, x_dot, _, y_dot, theta, theta_dot, v, phi), (tau1, tau2) in zip(x_rows, tau_rows):
        try:
            ct, st, cp, sp = cos(theta), sin(theta), cos(phi), sin(phi)
        except ValueError:  # an infinite angle: NaN, as numpy gives
            ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
        a = coefficients(ct, st, cp, sp, d, k1)
        x_dd, y_dd, th_dd, v_dot = rates(a, cp, v, tau1, tau2, m, d)
        j14, j16, j17, j34, j36, j37, j56, j57, j66, j67 = jacobian(a, cp, sp, v, tau1, tau2, m, d, k1)
        out += (
            x_dot, x_dd - ax, y_dot, y_dd - ay, theta_dot, th_dd, v_dot, tau1,
            j14 * dt, j16 * dt, j17 * dt, j34 * dt, j36 * dt, j37 * dt, j56 * dt, j57 * dt,
            1.0 + j66 * dt, j67 * dt,  # (6, 6) is on the diagonal of I
        )  # fmt: skip
    return out


_F_BASE: dict[float, np.ndarray] = {}


def _F_base(dt: float) -> np.ndarray:
    """I + J0 dt with J0 the constant part of df/dX (ones at (0,1), (2,3), (4,5))."""
    F = _F_BASE.get(dt)
    if F is None:
        J0 = np.zeros((8, 8))
        J0[0, 1] = J0[2, 3] = J0[4, 5] = 1.0
        F = _I8 + J0 * dt
        F.flags.writeable = False
        _F_BASE[dt] = F
    return F


def ekf_predict(x, P, fx, F, Q, dt):
    """x+ = x + f dt (Euler, Eq 19), P+ = F P F' + Q. Works on stacks (..., n)."""
    return x + dt * fx, _predict_cov(P, F, Q)


def _predict_cov(P, F, Q):
    """P+ = F P F' + Q of `ekf_predict`."""
    if P.ndim == 2 and F.ndim == 2:  # one filter: ndarray.dot costs half of matmul's call
        return F.dot(P).dot(F.T) + Q
    return F @ P @ F.swapaxes(-1, -2) + Q


def ekf_update(x, P, y, H, R):
    """Joseph-form update: K = P H' S^-1, x+ = x + K y, P+ = (I-KH) P (I-KH)' + K R K'.

    Stacks allowed: x (..., n), P (..., n, n), y (..., m), H (..., m, n), R (..., m, m).
    Returns (x, P, S) with S the innovation covariance (for NIS logging).
    """
    x_new, P_new, S, _ = _ekf_update_inv(x, P, y, H, R)
    return x_new, P_new, S


def _ekf_update_inv(x, P, y, H, R):
    """`ekf_update` that also returns S^-1 (the NIS y' S^-1 y then needs no second solve)."""
    if P.ndim == 2 and H.ndim == 2 and R.ndim == 2:  # one filter: ndarray.dot, as above
        PHt = P.dot(H.T)
        S = H.dot(PHt) + R
        S_inv = _inv(S)
        K = PHt.dot(S_inv)
        x_new = x + K.dot(y)
        I_KH = _eye(x.shape[-1]) - K.dot(H)
        P_new = I_KH.dot(P).dot(I_KH.T) + K.dot(R).dot(K.T)
        return x_new, P_new, S, S_inv
    PHt = P @ H.swapaxes(-1, -2)
    S = H @ PHt + R
    S_inv = _inv(S)
    K = PHt @ S_inv
    x_new = x + (K @ y[..., None])[..., 0]
    I_KH = _eye(x.shape[-1]) - K @ H
    P_new = I_KH @ P @ I_KH.swapaxes(-1, -2) + K @ R @ K.swapaxes(-1, -2)
    return x_new, P_new, S, S_inv


def _joseph_predict(P, K, H, R, F, Q, C, W):
    """F [(I - K H) P (I - K H)' + K R K'] F' + Q: the Joseph-form covariance update
    (`ekf_update`) followed by the prediction (`ekf_predict`), evaluated as one product.

    With C = [I - K H | K] (..., n, n + m) and W = blockdiag(P, R) (..., n + m, n + m) the
    bracket is C W C', so the whole is G W G' + Q with G = F C. C and W are buffers the
    caller owns (W zero outside its two blocks); F = I and Q = 0 give the update alone.
    C, W may also be given as (array, left block view, right block view).
    """
    n = P.shape[-1]
    C, C_A, C_K = C if isinstance(C, tuple) else (C, C[..., :n], C[..., n:])
    W, W_P, W_R = W if isinstance(W, tuple) else (W, W[..., :n, :n], W[..., n:, n:])
    np.subtract(_eye(n), K @ H, out=C_A)
    C_K[...] = K
    if P is not W_P:  # (the caller may have built P in W's block already)
        W_P[...] = P
    W_R[...] = R
    G = F @ C
    return G @ W @ G.swapaxes(-1, -2) + Q


def _gain(x, P, y, H, R):
    """The gain half of `ekf_update` on stacks: (x + K y, K, S^-1), K = P H' S^-1."""
    PHt = P @ H.swapaxes(-1, -2)
    S_inv = _inv(H @ PHt + R)
    K = PHt @ S_inv
    return x + (K @ y[..., None])[..., 0], K, S_inv


class Reception(NamedTuple):
    """One radio packet from teammate j as robot i received it (raw, Eq 43 + payload).

    One row of a Receptions block; iterating a Sense's receptions yields these."""

    sender: int
    rss: float  # dB, p0 + alpha ln R + w_p
    psi: float  # rad, bearing of the signal in axes parallel to the inertial frame
    theta: float
    v: float
    phi: float
    tau1: float
    tau2: float


RECEPTION_FIELDS = len(Reception._fields)  # 8: a packet's row in a Receptions block


class Receptions:
    """The radio packets of one tick for one robot (Sense.receptions): an (M, 8) float64
    array, one row per packet in Reception's field order (the sender's id as a float, exact).

    Why a block and not a tuple of Reception: the world's medium computes every packet of a
    tick in numpy and the robot's teammate kernel wants them as one array; in between, the
    wire carries the block as one msgpack bin of little-endian float64 (agent.protocol). A
    tuple per packet cost the world ~2 ms a tick at 48 robots to build and pack, and the
    robot ~50-70 us to validate and repack (issue 15). It reads as a sequence of Reception
    (len, iteration, indexing, equality with a tuple of them), so code that looks at single
    packets is unchanged. The array is never written after construction."""

    __slots__ = ("array",)

    def __init__(self, array: np.ndarray):
        self.array = array

    @classmethod
    def of(cls, packets) -> "Receptions":
        """A block from Receptions (itself) or an iterable of Reception / 8-item sequences."""
        if isinstance(packets, Receptions):
            return packets
        rows = [tuple(p) for p in packets]
        return cls(np.array(rows, dtype=float).reshape(len(rows), RECEPTION_FIELDS))

    def senders(self) -> list[int]:
        return self.array[:, 0].astype(np.int64).tolist()

    def __len__(self) -> int:
        return self.array.shape[0]

    def __bool__(self) -> bool:
        return self.array.shape[0] > 0

    def __iter__(self):
        for row in self.array.tolist():
            row[0] = int(row[0])
            yield Reception._make(row)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return Receptions(self.array[i])
        row = self.array[i].tolist()
        row[0] = int(row[0])
        return Reception._make(row)

    def __eq__(self, other) -> bool:
        if isinstance(other, Receptions):
            return self.array.shape == other.array.shape and bool((self.array == other.array).all())
        if isinstance(other, (tuple, list)):
            return len(other) == len(self) and all(tuple(a) == tuple(b) for a, b in zip(self, other))
        return NotImplemented

    def __hash__(self) -> int:
        return hash(self.array.tobytes())

    def __repr__(self) -> str:
        return f"Receptions({list(self)!r})"


NO_RECEPTIONS = Receptions(np.empty((0, RECEPTION_FIELDS)))


# constant part of Theta^ij (rows 2-4 select theta_j, v_j, Phi_j) and the flat (5 x 8)
# indices of the entries _teammate_terms fills: (0,0), (0,2), (1,0), (1,2); likewise for R_2^ij
_H_BASE = np.zeros((5, 8))
_H_BASE[2, 4] = _H_BASE[3, 6] = _H_BASE[4, 7] = 1.0
_H_BASE.flags.writeable = False
_H_FLAT = (0, 2, 8, 10)
_R_FLAT = (0, 1, 5, 6)


class _Pack:
    """Several (M, ...) arrays of one tick in one flat buffer, for M filters.

    parts: (name, base, varying) with base the per-filter array (its constant entries are
    written once) and varying the flat indices within base that change every tick (None:
    all); either may instead be a list with one entry per filter. `fill(values)` writes
    every varying entry with one `put`, values ordered filter after filter and, within a
    filter, part after part; it returns the (M, ...) views, which are valid until the next
    fill. The hot loop then builds no constant structure.
    M = None: one filter, views of base's own shape.
    """

    def __init__(self, parts, M: int | None):
        lead = () if M is None else (M,)
        M = 1 if M is None else M
        def each(v):
            return v if isinstance(v, list) else [v] * M

        per_slot = [(name, each(base), each(varying)) for name, base, varying in parts]
        size = sum(M * bases[0].size for _, bases, _ in per_slot)
        self.buf = np.empty(size)
        self._layout = []  # (name, offset, size, shape) of each view into buf
        offset, index = 0, [[] for _ in range(M)]
        for name, bases, varyings in per_slot:
            n = bases[0].size
            self._layout.append((name, offset, M * n, lead + bases[0].shape))
            for m, varying in enumerate(varyings):
                index[m] += [offset + m * n + i for i in (range(n) if varying is None else varying)]
            offset += M * n
        self._views()
        for (name, bases, _), (_, _, _, shape) in zip(per_slot, self._layout):
            self.views[name][:] = np.array(bases).reshape(shape)
        self.index = np.array([i for slot in index for i in slot], dtype=np.intp)

    def _views(self) -> None:
        self.views: dict[str, np.ndarray] = {
            name: self.buf[offset : offset + size].reshape(shape) for name, offset, size, shape in self._layout}

    def __getstate__(self):  # a copy's views must look into the copy's buffer (copy.deepcopy, pickle)
        return {"buf": self.buf, "index": self.index, "_layout": self._layout}

    def __setstate__(self, state) -> None:
        self.__dict__.update(state)
        self._views()

    def fill(self, values) -> dict[str, np.ndarray]:
        self.buf.put(self.index, values)
        return self.views


class TeammateBank:
    """All of robot i's teammate filters, batched: x (M, 8), P (M, 8, 8)."""

    def __getstate__(self):
        # a copy (copy.deepcopy, pickle) rebuilds the reference path's buffers, whose views
        # into one another a copy would not keep
        return {**self.__dict__, "_fused": None}

    def __init__(self, robot: RobotParams, sensors: SensorParams, est: EstimatorParams, dt: float):
        self.r, self.s, self.e, self.dt = robot, sensors, est, dt
        self.ids: list[int] = []
        self.x = np.zeros((0, 8))
        self.P = np.zeros((0, 8, 8))
        self.tau = np.zeros((0, 2))
        self.last_heard = np.zeros(0)
        self.lost: dict[int, float] = {}  # teammate -> last packet time, for filters dropped by the timeout
        self.Q = teammate_Q(est, dt)
        self.nis = np.zeros(0)
        # R_2^ij without its position block (Eq 58): the payload noise, constant
        s = sensors
        self._R2_payload = np.diag([0.0, 0.0, s.sigma_theta**2, s.sigma_v**2, s.sigma_phi**2])
        self._packs: dict[str, tuple] = {}  # see _pack
        self._fused = None  # (key, buffers) of _update_predict, see _fused_buffers
        # the compiled path's constants (agent.kernels.bank_update_predict_raw)
        self._k_sensor = np.array([s.p0, s.alpha, s.sigma_psi, s.sigma_p, s.sigma_theta, s.sigma_v, s.sigma_phi])
        self._k_robot = np.array(model._constants(robot), dtype=float)
        self.compiled = kernels.available()  # False: the numpy reference path only (tests set it)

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

    def _init_filters(self, recs, own_vel_prev) -> tuple[np.ndarray, np.ndarray]:
        """_init_filter of every reception in recs (a Receptions block or Reception rows) at
        once: (x (n, 8), P (n, 8, 8)), the same floats (math's exp, cos, sin and hypot per
        packet as there, the coefficients by numpy on arrays as model.coefficients computes
        them; tests/test_estimate.py). A run's first tick starts N - 1 filters in every
        robot: one at a time, that was ~0.6 ms of that tick at 48 robots; the block's columns
        are read as they are (a Reception per packet was ~1.5 us more each)."""
        s, r = self.s, self.r
        k1 = r.inertia / (r.d * r.m)
        block = Receptions.of(recs).array  # the packets' rows: their columns as they came
        n = block.shape[0]
        rss, psi = block[:, 1].tolist(), block[:, 2].tolist()
        theta, v, phi = block[:, 3].copy(), block[:, 4].copy(), block[:, 5].copy()
        R = [math.exp((q - s.p0) / s.alpha) for q in rss]
        a1, a2, a3, *_ = model.coefficients(theta, phi, r.d, k1)
        ovx, ovy = float(own_vel_prev[0]), float(own_vel_prev[1])
        x = np.empty((n, 8))
        x[:, 0] = [Rm * math.cos(p) for Rm, p in zip(R, psi)]
        x[:, 1] = v * a1 - ovx
        x[:, 2] = [Rm * math.sin(p) for Rm, p in zip(R, psi)]
        x[:, 3] = v * a2 - ovy
        x[:, 4] = theta
        x[:, 5] = v * a3
        x[:, 6] = v
        x[:, 7] = phi
        sv = self.e.initial_velocity_sigma
        pos2 = [math.hypot(Rm * s.sigma_p / s.alpha, Rm * s.sigma_psi) ** 2 for Rm in R]
        P = np.zeros((n, 8, 8))
        P[:, 0, 0] = P[:, 2, 2] = pos2
        P[:, 1, 1] = P[:, 3, 3] = P[:, 5, 5] = sv**2
        P[:, 4, 4], P[:, 6, 6], P[:, 7, 7] = s.sigma_theta**2, s.sigma_v**2, s.sigma_phi**2
        return x, P

    def step(self, t_prev: float, receptions: Receptions | list[Reception], own_vel_prev, own_acc_prev) -> None:
        """Update with the receptions of t_{k-1}, then predict every filter to t_k.

        own_vel_prev, own_acc_prev: robot i's centre velocity and acceleration over
        [t_{k-1}, t_k] (from its own proprioception and applied torque).
        """
        self._step(t_prev, receptions, own_vel_prev, own_acc_prev, None)

    def _step(self, t_prev: float, receptions, own_vel_prev, own_acc_prev, target_update) -> None:
        """`step`, and with target_update = (target, z) also `target.update(z)` (a
        TargetFilter already predicted to t_k): when every teammate filter is heard, the
        target's update rides in the same stack (zero-padded to 8 states and 5 outputs, see
        _TARGET_H_PADDED), one set of numpy calls for all. The filters are independent, so
        this is the same math as the updates one after the other (Eqs 69-71, 94-96).
        """
        receptions = Receptions.of(receptions)
        if receptions and receptions.senders() == self.ids:
            # the usual tick: one packet from every filter's teammate, in order, none new
            # (so none stale either): update, target update and predict in one stack;
            # compiled, from the receptions' block as it came (forming z and tau in Python
            # was ~1 us a reception, issue 15)
            if not (self.compiled and self._update_predict_raw(receptions, own_acc_prev, target_update)):
                zs = [_teammate_z_list(r.rss, r.psi, r.theta, r.v, r.phi) for r in receptions]
                self._update_predict(zs, [(r.tau1, r.tau2) for r in receptions], own_acc_prev, target_update)
            self.last_heard[:] = t_prev
            return
        if receptions:
            index = {j: n for n, j in enumerate(self.ids)}
            upd_rows, upd_z, upd_tau = [], [], []
            senders = receptions.senders()
            if any(j in index for j in senders):
                new_rows = []
                for m, (j, rec) in enumerate(zip(senders, receptions)):
                    n = index.get(j)
                    if n is None:
                        new_rows.append(m)
                        continue
                    upd_rows.append(n)
                    upd_z.append(_teammate_z_list(rec.rss, rec.psi, rec.theta, rec.v, rec.phi))
                    upd_tau.append((rec.tau1, rec.tau2))
                new = receptions.array[new_rows]
            else:  # newcomers only (every robot's first receptions of a run: N - 1 of them)
                new = receptions.array
            if upd_rows:
                # every filter heard once, in order (the usual tick): no gather / scatter
                whole = upd_rows == list(range(len(self.ids)))
                rows = slice(None) if whole else np.array(upd_rows)
                if whole:
                    y, H, Rm = self._measurement(self.x, upd_z)
                    self.x, self.P, _, _ = _ekf_update_inv(self.x, self.P, y, H, Rm)
                    self.tau = np.array(upd_tau, dtype=float)
                else:
                    xs, Ps = self.x[rows], self.P[rows]
                    y, H, Rm = self._measurement(xs, upd_z)
                    xs, Ps, _, _ = _ekf_update_inv(xs, Ps, y, H, Rm)
                    self.x[rows] = xs
                    self.P[rows] = Ps
                    self.tau[rows] = np.array(upd_tau)
                self.last_heard[rows] = t_prev
            if len(new):
                xs, Ps = self._init_filters(Receptions(new), own_vel_prev)
                self._insert_block(new[:, 0].astype(np.int64).tolist(), xs, Ps, new[:, 6:8], t_prev)
        if target_update is not None:
            target_update[0].update(target_update[1])
        self._drop_stale(t_prev)
        if self.ids:
            if self.compiled:  # the same prediction compiled (kernels.bank_predict)
                M = len(self.ids)
                x_out, P_out = np.empty((M, 8)), np.empty((M, 8, 8))
                if kernels.bank_predict(np.ascontiguousarray(self.x), np.ascontiguousarray(self.P),
                                        np.ascontiguousarray(self.tau, dtype=np.float64), float(own_acc_prev[0]),
                                        float(own_acc_prev[1]), self._k_robot, float(self.dt), self.Q, x_out, P_out):
                    self.x, self.P = x_out, P_out
                    return
            # relative_fx and F = I + model.jacobian(x, tau) dt (Eqs 61, 66, 67) per filter
            x, tau = self.x.tolist(), self.tau.tolist()
            values = _relative_fx_and_F_values(x, tau, own_acc_prev, self.r, self.dt)
            v = self._pack("predict", len(self.ids)).fill(values)
            self.x, self.P = ekf_predict(self.x, self.P, v["fx"], v["F"], self.Q, self.dt)

    def _pack(self, kind: str, M: int) -> _Pack:
        """The reused _Pack of `kind` for M filters (rebuilt when M or dt changes)."""
        key = (kind, M, self.dt)
        pack = self._packs.get(kind)
        if pack is None or pack[0] != key:
            if kind == "predict":  # fx (8,) and F = I + df/dX dt (8, 8), Eqs 61, 66, 67
                parts = [("fx", np.zeros(8), None), ("F", _F_base(self.dt), model._JACOBIAN_FLAT)]
                pack = (key, _Pack(parts, M))
            elif kind == "update":  # y (5,), Theta^ij (5, 8), R_2^ij (5, 5), Eqs 52-60
                parts = [("y", np.zeros(5), None), ("H", _H_BASE, _H_FLAT), ("R", self._R2_payload, _R_FLAT)]
                pack = (key, _Pack(parts, M))
            elif kind == "predict+target":  # as "predict", then the target slot: F = I
                parts = [
                    ("fx", [np.zeros(8)] * (M + 1), [None] * M + [()]),
                    ("F", [_F_base(self.dt)] * M + [_I8], [model._JACOBIAN_FLAT] * M + [()]),
                ]
                pack = (key, _Pack(parts, M + 1))
            else:  # "update+target": M teammate filters, then the padded target filter
                parts = [
                    ("y", [np.zeros(5)] * (M + 1), [None] * M + [(0, 1, 2, 3)]),
                    ("H", [_H_BASE] * M + [_TARGET_H_PADDED], [_H_FLAT] * M + [()]),
                    ("R", [self._R2_payload] * M + [_target_R_padded(self.s)], [_R_FLAT] * M + [_R_FLAT]),
                ]
                pack = (key, _Pack(parts, M + 1))
            self._packs[kind] = pack
        return pack[1]

    def _update_predict_raw(self, receptions, own_acc_prev, target_update) -> bool:
        """`_update_predict` on the compiled path from the receptions themselves
        (kernels.bank_update_predict_raw); False (nothing changed) when the kernel declines."""
        M = len(receptions)
        raw = np.ascontiguousarray(receptions.array, dtype=np.float64)
        x_out, P_out, tau = np.empty((M, 8)), np.empty((M, 8, 8)), np.empty((M, 2))
        if not kernels.bank_update_predict_raw(
            np.ascontiguousarray(self.x), np.ascontiguousarray(self.P), raw,
            float(own_acc_prev[0]), float(own_acc_prev[1]), self._k_sensor, self._k_robot, float(self.dt),
            self.Q, x_out, P_out, tau,
        ):
            return False
        if target_update is not None:
            target_update[0].update(target_update[1])
        self.x, self.P, self.tau = x_out, P_out, tau
        return True

    def _update_predict(self, zs: list, taus: list, own_acc_prev, target_update) -> None:
        """The reference (numpy) path of the usual tick: the update of every filter with zs
        (Eqs 69-70) and the prediction to t_k (Eq 71) with the Joseph form and the
        prediction as one product (_joseph_predict); with target_update = (target, z),
        target.update(z) rides in the same stack as an extra, zero-padded filter with F = I
        and Q = 0 (see _TARGET_H_PADDED).

        The compiled path of the same tick is `_update_predict_raw`; `_step` runs this one
        without the kernels or when the kernel declines (an innovation covariance it cannot
        factor), and it behaves as it always did."""
        M = len(zs)
        n = M if target_update is None else M + 1
        key = (M, n, self.dt)
        if self._fused is None or self._fused[0] != key:
            self._fused = (key, self._fused_buffers(M, n))
        u_pack, p_pack, C, W, Q, x, P = self._fused[1]
        values = self._measurement_values(self.x, zs)
        if target_update is None:
            x, P = self.x, self.P
        else:
            target, z = target_update
            values += target._update_values(z)
            x[:M] = self.x  # x, P: the zero-padded stack buffers
            P[:M] = self.P
            x[M, :4] = target.x
            P[M, :4, :4] = target.P
        u = u_pack.fill(values)
        x_post, K, S_inv = _gain(x, P, u["y"], u["H"], u["R"])
        # F at the posterior (Eqs 61, 66, 67) with the senders' torques
        values = _relative_fx_and_F_values(x_post[:M].tolist(), taus, own_acc_prev, self.r, self.dt)
        p = p_pack.fill(values)
        P_out = _joseph_predict(P, K, u["H"], u["R"], p["F"], Q, C, W)
        self.x = x_post[:M] + self.dt * p["fx"][:M]  # Eq 19, as ekf_predict
        self.P = P_out[:M]
        self.tau = np.array(taus, dtype=float)
        if n > M:
            target._accept_update(x_post[M, :4], P_out[M, :4, :4], u["y"][M, :4], S_inv[M, :4, :4])

    def _fused_buffers(self, M: int, n: int):
        """For _update_predict with M teammate filters (n = M + 1: and the target): the
        update and predict packs, C (n, 8, 13), W (n, 13, 13) zero outside its blocks, Q
        (n, 8, 8) (self.Q, then 0 for the target), and zero (n, 8), (n, 8, 8) stacks for x
        and P of which only [:M] and the target's [M, :4(, :4)] are written; the P stack is
        W's P block, so _joseph_predict finds P in place."""
        with_target = n > M
        u_pack = self._pack("update+target" if with_target else "update", M)
        p_pack = self._pack("predict+target" if with_target else "predict", M)
        Q = np.zeros((n, 8, 8))
        Q[:M] = self.Q
        C, W = np.zeros((n, 8, 13)), np.zeros((n, 13, 13))
        C = (C, C[..., :8], C[..., 8:])  # with the views _joseph_predict writes
        W = (W, W[..., :8, :8], W[..., 8:, 8:])
        return u_pack, p_pack, C, W, Q, np.zeros((n, 8)), W[1]

    def _measurement(self, xs: np.ndarray, zs: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(y, H, R) for the filters xs (M, 8) and measurements zs (M lists of 5): the
        values of teammate_residual(z, teammate_hx), teammate_H and teammate_R, computed
        per filter on floats (Eqs 52-60)."""
        v = self._pack("update", len(zs)).fill(self._measurement_values(xs, zs))
        return v["y"], v["H"], v["R"]

    def _measurement_values(self, xs: np.ndarray, zs: list) -> list[float]:
        """The varying values of the "update" pack: per filter y (5), Theta_00, Theta_02,
        Theta_10, Theta_12, R_00, R_01, R_10, R_11."""
        s = self.s
        hyp, log = math.hypot, math.log
        values: list[float] = []
        for (rx, _, ry, _, theta, _, v, phi), z in zip(xs.tolist(), zs):
            try:
                zx, zy, h00, h02, h12, r00, r01, r11 = _teammate_terms(rx, ry, s, hyp, log)
            except (ValueError, ZeroDivisionError):  # range 0: numpy's inf / NaN, as the batch
                terms = _teammate_terms(np.float64(rx), np.float64(ry), s, np.hypot, np.log)
                zx, zy, h00, h02, h12, r00, r01, r11 = (float(t) for t in terms)
            values += (
                z[0] - zx, z[1] - zy, _wrap_scalar(z[2] - theta), z[3] - v, z[4] - phi,  # y
                h00, h02, h02, h12, r00, r01, r01, r11,
            )  # fmt: skip
        return values

    def _insert_block(self, ids: list[int], xs: np.ndarray, Ps: np.ndarray, taus: np.ndarray, t: float) -> None:
        """_insert of every newcomer ids[n] with its rows xs[n] (8,), Ps[n] (8, 8) and taus[n]
        (2,), in order, heard at t: the filters of a tick's newcomers placed by id in one go,
        as arrays (a run's first tick brings N - 1 of them, and one np.insert of each array
        per filter made that tick ~5 ms a robot at 48 robots, more than a realtime period for
        all of them on 2 cores; issue 15). The same arrays as one _insert after the other; a
        sender twice among them takes that path."""
        if len(ids) == 1 or len(set(ids)) < len(ids):
            for j, x0, P0, tau in zip(ids, xs, Ps, taus.tolist()):
                self._insert(j, x0, P0, tuple(tau), t)
            return
        for j in ids:
            self.lost.pop(j, None)
        all_ids = self.ids + ids
        order = np.argsort(np.array(all_ids, dtype=np.int64), kind="stable")
        self.ids = [all_ids[n] for n in order.tolist()]
        self.x = np.concatenate([self.x, np.asarray(xs, dtype=float)])[order]
        self.P = np.concatenate([self.P, np.asarray(Ps, dtype=float)])[order]
        self.tau = np.concatenate([self.tau, np.asarray(taus, dtype=float)])[order]
        self.last_heard = np.concatenate([self.last_heard, np.full(len(ids), t)])[order]

    def _insert(self, j, x0, P0, tau, t):
        self.lost.pop(j, None)
        pos = int(np.searchsorted(np.array(self.ids, dtype=int), j))
        self.ids.insert(pos, j)
        self.x = np.insert(self.x, pos, x0, axis=0)
        self.P = np.insert(self.P, pos, P0, axis=0)
        self.tau = np.insert(self.tau, pos, np.asarray(tau), axis=0)
        self.last_heard = np.insert(self.last_heard, pos, t)

    def _drop_stale(self, t_now: float) -> None:
        if not self.ids:
            return
        limit = self.e.teammate_timeout_s + 1e-9
        # t - lh is monotone in lh, so all are kept iff the oldest is
        if t_now - min(self.last_heard.tolist()) <= limit:
            return
        keep = (t_now - self.last_heard) <= limit
        for j, k, lh in zip(self.ids, keep.tolist(), self.last_heard.tolist()):
            if not k:
                self.lost[j] = lh
        self.ids = [j for j, k in zip(self.ids, keep) if k]
        self.x, self.P = self.x[keep], self.P[keep]
        self.tau, self.last_heard = self.tau[keep], self.last_heard[keep]

    def recently_lost(self, t_now: float, memory_s: float) -> int:
        """How many teammates whose filter the timeout dropped were last heard at most
        memory_s before t_now (older ones are forgotten)."""
        if not self.lost:
            return 0
        for j in [j for j, lh in self.lost.items() if t_now - lh > memory_s + 1e-9]:
            del self.lost[j]
        return len(self.lost)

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

# The target's update zero-padded to a teammate filter's sizes (8 states, 5 outputs) for
# TeammateBank._update_predict: H and y padded with zeros and R with a unit variance, so the
# padded output has zero gain and the padded states zero covariance and gain (exactly).
_TARGET_H_PADDED = np.pad(TARGET_H, ((0, 1), (0, 4)))


def _target_R_padded(s: SensorParams) -> np.ndarray:
    """target_R's constant part (tracer noise, Eq 82) padded with a unit fifth variance."""
    return np.diag([0.0, 0.0, s.sigma_tracer_x**2, s.sigma_tracer_y**2, 1.0])


def target_R(x: np.ndarray, s: SensorParams) -> np.ndarray:  # noqa: N802
    """Eqs 79, 82: R_2^it (4, 4) at the estimate."""
    r00, r01, r11 = _target_R_block(float(x[0]), float(x[2]), s)
    return np.array(
        [
            [r00, r01, 0.0, 0.0],
            [r01, r11, 0.0, 0.0],
            [0.0, 0.0, s.sigma_tracer_x**2, 0.0],
            [0.0, 0.0, 0.0, s.sigma_tracer_y**2],
        ]
    )


def _target_R_block(rx: float, ry: float, s: SensorParams) -> tuple[float, float, float]:
    """Eqs 79, 82: the camera block (R_00, R_01 = R_10, R_11) of R_2^it at (x_it, y_it)."""
    R = math.hypot(rx, ry)
    sp, sR = s.sigma_psi_cam, s.sigma_R
    q11, q12 = -ry * sp, rx / R * sR
    q21, q22 = rx * sp, ry / R * sR
    w1, w2 = -ry * sp * sR / R, rx * sp * sR / R
    r00 = q11 * q11 + q12 * q12 + w1 * w1
    r01 = q11 * q21 + q12 * q22 + w1 * w2
    r11 = q21 * q21 + q22 * q22 + w2 * w2
    return r00, r01, r11


def target_z(cam_range, cam_bearing, tracer_x, tracer_y) -> np.ndarray:
    """Eqs 74, 77."""
    return np.array(_target_z_list(cam_range, cam_bearing, tracer_x, tracer_y))


def _target_z_list(cam_range, cam_bearing, tracer_x, tracer_y) -> list[float]:
    return [cam_range * math.cos(cam_bearing), cam_range * math.sin(cam_bearing), tracer_x, tracer_y]


def escape_force_estimate(rel_target_pos, rel_team_pos) -> np.ndarray:
    """Eq 90 with r_hat_jt = r_hat_it - r_hat_ij. rel_target_pos (2,), rel_team_pos (M, 2)."""
    pts = np.vstack([np.asarray(rel_target_pos)[None, :], np.asarray(rel_target_pos) - rel_team_pos])
    d2 = np.sum(pts * pts, axis=1)
    return np.sum(pts / d2[:, None], axis=0)


def _escape_force_xy(tx: float, ty: float, team, iy: int = 1) -> tuple[float, float]:
    """`escape_force_estimate` on floats (the brain's per-tick path): r_hat_it = (tx, ty),
    team = rows of r_hat_ij with x_ij at [0] and y_ij at [iy] (2 for rows of X_ij).
    A zero distance gives NaN, as numpy's 0 / 0."""
    d2 = tx * tx + ty * ty
    if d2 == 0.0:
        return math.nan, math.nan
    fx, fy = tx / d2, ty / d2
    for row in team:
        px, py = tx - row[0], ty - row[iy]  # r_hat_jt = r_hat_it - r_hat_ij
        d2 = px * px + py * py
        if d2 == 0.0:
            return math.nan, math.nan
        fx += px / d2
        fy += py / d2
    return fx, fy


class TargetFilter:
    """Robot i's EKF for X_it (Eqs 73-96)."""

    def __init__(self, tp: TargetParams, sensors: SensorParams, est: EstimatorParams, dt: float):
        self.tp, self.s, self.dt = tp, sensors, dt
        self.phi, self.B, self.Q = target_matrices(tp, dt, est.target_sigma_t)
        self._rows = (None, None, None, None)  # (phi, B, phi as lists, B as lists), see predict
        self.v0 = est.initial_velocity_sigma
        R_tracer = np.diag([0.0, 0.0, sensors.sigma_tracer_x**2, sensors.sigma_tracer_y**2])
        self._pack = _Pack([("y", np.zeros(4), None), ("R", R_tracer, (0, 1, 4, 5))], None)
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.nis = float("nan")
        # the compiled update (agent.kernels.ekf_update; False: numpy only, tests set it) and
        # its R buffer: the tracer's constant variances, the camera block set per update
        self.compiled = kernels.available()
        self._R = R_tracer.copy()

    def initialize(self, z: np.ndarray, own_vel) -> None:
        # best position guess: the camera (far more precise than the tracer)
        self.x = np.array([z[0], -own_vel[0], z[1], -own_vel[1]])  # target assumed at rest
        sp = max(self.s.sigma_R, math.hypot(z[0], z[1]) * self.s.sigma_psi_cam)
        self.P = np.diag([sp * sp, self.v0**2, sp * sp, self.v0**2])

    def predict(self, F_hat, own_vel_prev, own_acc_prev) -> None:
        """Eq 88: X_it+ = phi_t X_it + B_t F_hat dt + (h - X_dot_Ci) dt."""
        tp, dt = self.tp, self.dt
        corr = (
            0.0,
            (-tp.c_t / tp.m_t * own_vel_prev[0] - own_acc_prev[0]) * dt,
            0.0,
            (-tp.c_t / tp.m_t * own_vel_prev[1] - own_acc_prev[1]) * dt,
        )
        # Eq 88 on floats (the ekf_predict step with f = (X_it+ - X_it) / dt)
        x0, x1, x2, x3 = self.x.tolist()
        f0, f1 = F_hat.tolist() if isinstance(F_hat, np.ndarray) else map(float, F_hat)
        if self._rows[0] is not self.phi or self._rows[1] is not self.B:
            self._rows = (self.phi, self.B, self.phi.tolist(), self.B.tolist())
        x_new = [
            p0 * x0 + p1 * x1 + p2 * x2 + p3 * x3 + (b0 * f0 + b1 * f1) * dt + c
            for (p0, p1, p2, p3), (b0, b1), c in zip(self._rows[2], self._rows[3], corr)
        ]
        self.x, self.P = np.array(x_new), _predict_cov(self.P, self.phi, self.Q)

    def update(self, z: np.ndarray) -> None:
        """Eqs 89-92 (Joseph form) with z = [R cos Psi, R sin Psi, x_tracer, y_tracer].

        Compiled (agent.kernels.ekf_update) when the kernels run; an update the kernel
        declines (S not positive definite, anything not finite) runs the numpy reference
        below, which behaves as it always did."""
        if self.compiled:
            y0, y1, y2, y3, r00, r01, _, r11 = self._update_values(z)
            R = self._R
            R[0, 0], R[0, 1], R[1, 0], R[1, 1] = r00, r01, r01, r11
            y = np.array((y0, y1, y2, y3))
            x, P = np.empty(4), np.empty((4, 4))
            nis = kernels.ekf_update(self.x, self.P, y, TARGET_H, R, x, P)
            if nis == nis:  # not NaN
                self.x, self.P, self.nis = x, P, nis
                return
        v = self._pack.fill(self._update_values(z))
        y, Rm = v["y"], v["R"]  # = z - TARGET_H x (Eq 89) and target_R(x)
        x, P, _, S_inv = _ekf_update_inv(self.x, self.P, y, TARGET_H, Rm)
        self._accept_update(x, P, y, S_inv)

    def _update_values(self, z) -> list[float]:
        """y = z - TARGET_H x (Eq 89) and the camera block of target_R(x) (Eqs 79, 82)."""
        x0, _, x2, _ = self.x.tolist()
        z0, z1, z2, z3 = z.tolist() if isinstance(z, np.ndarray) else map(float, z)
        r00, r01, r11 = _target_R_block(x0, x2, self.s)
        return [z0 - x0, z1 - x2, z2 - x0, z3 - x2, r00, r01, r01, r11]

    def _accept_update(self, x, P, y, S_inv) -> None:
        """Store an update's result (P copied: it may be a strided view into a stack) and
        its NIS."""
        self.x, self.P = x, np.array(P)
        self.nis = float(y.dot(S_inv).dot(y))
