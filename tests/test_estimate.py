"""agent.estimate: teammate EKF bank (Eqs 43-72), target filter (Eqs 73-96), Eq 90.

The filters are checked against filterpy step for step on measurements produced by the real
world (world.core.World with random torques), and against closed forms.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from agent import kernels, model
from agent.brain import Brain
from agent.estimate import (
    TARGET_H,
    Reception,
    Receptions,
    TargetFilter,
    TeammateBank,
    ekf_predict,
    ekf_update,
    escape_force_estimate,
    target_R,
    target_z,
    teammate_H,
    teammate_hx,
    teammate_Q,
    teammate_R,
    teammate_residual,
    teammate_z,
    wrap_angle,
)
from agent.params import (
    EstimatorParams,
    InitialParams,
    RobotParams,
    RunParams,
    Scenario,
    SensorParams,
    TargetParams,
)
from agent.protocol import Radio
from world.core import World
from world.target import escape_force

S = SensorParams()
RP = RobotParams()
TP = TargetParams()
EP = EstimatorParams()
DT = 0.05

# --------------------------------------------------------------------------- tolerances
FD_STEP = 1e-6  # m, central differences of teammate_hx
H_RTOL = 1e-6  # relative part of the Theta^ij check
H_ATOL = 1e-7  # absolute part (dB/m); round-off of h / FD_STEP is ~1e-10 at 50 m
R_TOL = 1e-12  # teammate_R / target_R vs the literal Eq 47 / Eq 79 products
PSD_TOL = 1e-12  # smallest eigenvalue >= -PSD_TOL * largest
MC_SAMPLES = 200_000
MC_REL_TOL = 0.03  # Monte-Carlo covariance within 3 % (sampling error ~0.3 %, linearisation ~0.3 %)
FILTERPY_X_TOL = 1e-10  # absolute, state
FILTERPY_P_RTOL = 1e-10  # relative to max |P|, covariance
BATCH_TOL = 1e-12  # batched bank vs single filters (relative to max |P| for P)
KF_TOL = 1e-12  # linear case vs the plain Kalman filter
SYM_RTOL = 1e-12  # |P - P'| <= SYM_RTOL max |P| over a run
WRAP_TOL = 4.0 * np.finfo(float).eps * math.pi  # a few ulps of pi
WRAP_TURNS_TOL = 1e-9  # (a - wrap(a)) / 2 pi is an integer, relative to max(1, |a|)
FORCE_TOL = 1e-12  # Eq 90 with exact positions vs Eq 41
NIS_RTOL = 1e-9  # logged NIS vs y' S^-1 y from filterpy's y and S


# --------------------------------------------------------------------------- helpers


def _scenario(robots, seed=3) -> Scenario:
    return Scenario(
        name="estimate-test",
        run=RunParams(mode="hunt", robots=len(robots), seed=seed, dt_s=DT),
        initial=InitialParams(robots=tuple(robots)),
    )


def world_ticks(robots, steps: int, seed: int):
    """Drive a World with random ideal torques (no brains); yield (k, senses, world).

    robots: initial (x, y, theta_deg, v, Phi_deg) per robot. Commands: u1 ~ U(-1.2, 1.2),
    u2 ~ U(-6, 6) (so saturation is exercised), braking above 2 m/s. The Radio payload is the
    torque the actuator will apply (Eqs 37-39), like agent.brain.Brain sends.
    """
    sc = _scenario(robots, seed)
    world = World(sc)
    for i in range(len(robots)):
        world.add_robot(i)
    rng = np.random.default_rng(seed)
    for k in range(steps):
        senses = world.sense()
        yield k, senses, world
        commands, radios = {}, []
        for i, sn in senses.items():
            u = np.array([rng.uniform(-1.2, 1.2), rng.uniform(-6, 6)])
            if abs(sn.v) > 2.0:
                u[1] = -math.copysign(abs(u[1]), sn.v)
            tau = model.actuator_step(np.asarray(sn.tau_prev), np.asarray(sn.u_prev), u, DT, RP)
            commands[i] = (float(u[0]), float(u[1]))
            radios.append(Radio(robot=i, k=k, theta=sn.theta, v=sn.v, phi=sn.phi, tau=tuple(map(float, tau))))
        world.radio(radios)
        world.step(commands)


def own_motion_prev(prev, sense):
    """Robot i's centre velocity and acceleration over [t_{k-1}, t_k] (as Brain computes)."""
    if prev is None:
        a1, a2, *_ = model.coefficients(sense.theta, sense.phi, RP.d, RP.inertia / (RP.d * RP.m))
        return (float(sense.v * a1), float(sense.v * a2)), (0.0, 0.0)
    X = model.project_to_constraints(np.array([0, 0, 0, 0, prev.theta, 0, prev.v, prev.phi], float), RP)
    f = model.derivative(X, sense.tau_prev, RP)
    return (float(X[1]), float(X[3])), (float(f[1]), float(f[3]))


class EulerEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the Euler state prediction supplied from outside.

    filterpy's predict does x = F x; the relative model (Eq 71) is x + f(x, tau) dt - G, so
    predict_x is overridden; P = F P F' + Q is filterpy's own.
    """

    next_x: np.ndarray

    def predict_x(self, u=0):
        self.x = self.next_x


def relative_euler(x, tau, own_acc):
    """Eq 71 written here: x + (f(x, tau) - [0, x_dd_i, 0, y_dd_i, 0...]) dt."""
    f = model.derivative(x, tau, RP).copy()
    f[1] -= own_acc[0]
    f[3] -= own_acc[1]
    return x + f * DT


def assert_filter_close(x, P, x_ref, P_ref):
    np.testing.assert_allclose(x, x_ref, rtol=0.0, atol=FILTERPY_X_TOL)
    scale = max(1.0, float(np.max(np.abs(P_ref))))
    np.testing.assert_allclose(P, P_ref, rtol=0.0, atol=FILTERPY_P_RTOL * scale)


def assert_sym_psd(P):
    scale = float(np.max(np.abs(P)))
    assert np.max(np.abs(P - np.swapaxes(P, -1, -2))) <= SYM_RTOL * scale
    eig = np.linalg.eigvalsh(0.5 * (P + np.swapaxes(P, -1, -2)))
    assert np.min(eig) >= -PSD_TOL * scale, np.min(eig)


# --------------------------------------------------------------------------- Eq 52


@pytest.mark.parametrize("R_m", [0.8, 1.0, 3.0, 12.0, 50.0])
def test_teammate_H_matches_central_differences(R_m):
    rng = np.random.default_rng(int(R_m * 10))
    for _ in range(40):
        ang = rng.uniform(-math.pi, math.pi)
        x = rng.normal(size=8)
        x[0], x[2] = R_m * math.cos(ang), R_m * math.sin(ang)
        H = teammate_H(x, S)
        H_fd = np.empty((5, 8))
        for k in range(8):
            e = np.zeros(8)
            e[k] = FD_STEP
            H_fd[:, k] = (teammate_hx(x + e, S) - teammate_hx(x - e, S)) / (2 * FD_STEP)
        np.testing.assert_allclose(H, H_fd, rtol=H_RTOL, atol=H_ATOL)
    # batched
    xs = rng.normal(size=(6, 8)) * 5
    Hb = teammate_H(xs, S)
    for n in range(6):
        np.testing.assert_allclose(Hb[n], teammate_H(xs[n], S), rtol=0, atol=BATCH_TOL)


# --------------------------------------------------------------------------- Eqs 47, 58, 79, 82


def literal_teammate_R(x):
    """Eqs 47, 55, 58 built as matrices: R_2 = Q Q' + Q2 Q2' with the payload block."""
    xij, yij = x[0], x[2]
    R = math.hypot(xij, yij)
    P = S.p0 + S.alpha * math.log(R)
    Q1 = np.array([[-yij / R * P, xij / R], [xij / R * P, yij / R]]) @ np.diag([S.sigma_psi, S.sigma_p])
    Q2 = np.array([[-yij / R], [xij / R]]) * S.sigma_psi * S.sigma_p
    Q = np.zeros((5, 5))
    Q[:2, :2] = Q1
    Q[2:, 2:] = np.diag([S.sigma_theta, S.sigma_v, S.sigma_phi])
    Q2b = np.zeros((5, 1))
    Q2b[:2] = Q2
    return Q @ Q.T + Q2b @ Q2b.T


def literal_target_R(x):
    """Eqs 79, 82."""
    xit, yit = x[0], x[2]
    R = math.hypot(xit, yit)
    Q1 = np.array(
        [[-yit, xit / R, 0, 0], [xit, yit / R, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float
    ) @ np.diag([S.sigma_psi_cam, S.sigma_R, S.sigma_tracer_x, S.sigma_tracer_y])
    Q2 = S.sigma_psi_cam * S.sigma_R / R * np.array([[-yit], [xit], [0.0], [0.0]])
    return Q1 @ Q1.T + Q2 @ Q2.T


def test_teammate_R_and_target_R_are_the_literal_products():
    rng = np.random.default_rng(47)
    for _ in range(200):
        R_m = 10.0 ** rng.uniform(-0.2, 1.8)
        ang = rng.uniform(-math.pi, math.pi)
        x = rng.normal(size=8)
        x[0], x[2] = R_m * math.cos(ang), R_m * math.sin(ang)
        Rt = teammate_R(x, S)
        ref = literal_teammate_R(x)
        np.testing.assert_allclose(Rt, ref, rtol=R_TOL, atol=R_TOL * np.max(np.abs(ref)))
        assert_sym_psd(Rt)
        Rg = target_R(x[:4], S)
        ref = literal_target_R(x[:4])
        np.testing.assert_allclose(Rg, ref, rtol=R_TOL, atol=R_TOL * np.max(np.abs(ref)))
        assert_sym_psd(Rg)
    xs = rng.normal(size=(5, 8)) * 4
    Rb = teammate_R(xs, S)
    for n in range(5):
        np.testing.assert_allclose(Rb[n], teammate_R(xs[n], S), rtol=0, atol=BATCH_TOL)


@pytest.mark.parametrize("rel_xy", [(4.2, -3.1), (-1.0, 0.6), (20.0, 25.0)])
def test_teammate_R_matches_monte_carlo_of_eq44(rel_xy):
    rng = np.random.default_rng(44)
    xij, yij = rel_xy
    R = math.hypot(xij, yij)
    psi = math.atan2(yij, xij)
    P = S.p0 + S.alpha * math.log(R)
    e = rng.standard_normal((MC_SAMPLES, 2))
    w_psi, w_p = S.sigma_psi * e[:, 0], S.sigma_p * e[:, 1]
    z = np.column_stack([np.cos(psi + w_psi) * (P + w_p), np.sin(psi + w_psi) * (P + w_p)])  # Eq 44
    C = np.cov(z, rowvar=False)
    x = np.array([xij, 0.0, yij, 0.0, 0.0, 0.0, 0.0, 0.0])
    R2 = teammate_R(x, S)[:2, :2]
    rel = np.linalg.norm(C - R2) / np.linalg.norm(R2)
    assert rel < MC_REL_TOL, (C, R2)
    np.testing.assert_allclose(np.diag(C), np.diag(R2), rtol=MC_REL_TOL)


# --------------------------------------------------------------------------- filterpy equivalence

# the target starts at the origin; robots around (-10, -5)
ROBOTS_PAIR = ((-10.0, -5.0, 20.0, 0.5, 0.0), (-4.0, -2.0, -70.0, 0.8, 10.0))
ROBOTS_FOUR = (
    (-10.0, -5.0, 20.0, 0.5, 0.0),
    (-4.0, -2.0, -70.0, 0.8, 10.0),
    (-14.0, 2.0, 160.0, 0.3, -20.0),
    (-8.0, -14.0, 90.0, 1.0, 5.0),
)


@pytest.fixture(params=["reference", "compiled"])
def bank_path(request):
    """Both teammate-bank paths: numpy (reference) and agent.kernels (compiled, the default)."""
    if request.param == "compiled" and not kernels.available():
        if os.environ.get("CI") == "true":
            pytest.fail(f"the compiled kernels must run in CI: {kernels.why_not()}")
        pytest.skip(f"compiled kernels off: {kernels.why_not()}")
    return request.param == "compiled"


def make_bank(compiled: bool) -> TeammateBank:
    bank = TeammateBank(RP, S, EP, DT)
    bank.compiled = compiled
    return bank


def test_teammate_bank_equals_filterpy_ekf(bank_path):
    bank = make_bank(bank_path)
    ekf = EulerEKF(dim_x=8, dim_z=5)
    Q = teammate_Q(EP, DT)
    started = False
    tau = None
    prev = None
    checked = 0
    for k, senses, _ in world_ticks(ROBOTS_PAIR, steps=300, seed=5):
        sense = senses[0]
        vel_prev, acc_prev = own_motion_prev(prev, sense)
        t_prev = sense.t_s - DT
        bank.step(t_prev, list(sense.receptions), vel_prev, acc_prev)
        prev = sense
        recs = [r for r in sense.receptions if r.sender == 1]
        if not started:
            if recs:  # the bank started its filter (init + predict): start filterpy from there
                ekf.x, ekf.P = bank.x[0].copy(), bank.P[0].copy()
                tau = (recs[0].tau1, recs[0].tau2)
                started = True
            continue
        for rec in recs:
            z = teammate_z(rec.rss, rec.psi, rec.theta, rec.v, rec.phi)
            ekf.update(
                z,
                HJacobian=teammate_H,
                Hx=teammate_hx,
                R=teammate_R(ekf.x, S),
                args=(S,),
                hx_args=(S,),
                residual=teammate_residual,
            )
            tau = (rec.tau1, rec.tau2)
        ekf.F = np.eye(8) + model.jacobian(ekf.x, tau, RP) * DT  # Eq 61, 67
        ekf.Q = Q
        ekf.next_x = relative_euler(ekf.x, tau, acc_prev)
        ekf.predict()
        assert bank.ids == [1]
        assert_filter_close(bank.x[0], bank.P[0], ekf.x, ekf.P)
        checked += 1
    assert checked > 250


def test_target_filter_equals_filterpy_ekf():
    tf = TargetFilter(TP, S, EP, DT)
    ekf = EulerEKF(dim_x=4, dim_z=4)
    A = np.array([[0, 1, 0, 0], [0, -TP.c_t / TP.m_t, 0, 0], [0, 0, 0, 1], [0, 0, 0, -TP.c_t / TP.m_t]], float)
    B = np.array([[0, 0], [TP.k_t / TP.m_t, 0], [0, 0], [0, TP.k_t / TP.m_t]], float)
    phi_t = A * DT + np.eye(4)  # Eq 85
    Q_t = B @ B.T * EP.target_sigma_t**2 * DT  # Eq 93
    H81 = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [1, 0, 0, 0], [0, 0, 1, 0]], float)  # Eq 81
    prev = None
    checked = 0
    for k, senses, world in world_ticks(ROBOTS_PAIR[:1], steps=300, seed=6):
        sense = senses[0]
        vel_prev, acc_prev = own_motion_prev(prev, sense)
        prev = sense
        z = target_z(sense.camera[0], sense.camera[1], sense.tracer[0], sense.tracer[1])
        if tf.x is None:
            own_vel = own_motion_prev(None, sense)[0]
            tf.initialize(z, own_vel)
            ekf.x, ekf.P = tf.x.copy(), tf.P.copy()
            continue
        F_hat = world.true_force() * (1.0 + 0.1 * math.sin(k))  # any input sequence will do
        tf.predict(F_hat, vel_prev, acc_prev)
        corr = np.array([0.0, -TP.c_t / TP.m_t * vel_prev[0] - acc_prev[0], 0.0, -TP.c_t / TP.m_t * vel_prev[1] - acc_prev[1]])
        ekf.next_x = phi_t @ ekf.x + B @ F_hat * DT + corr * DT  # Eq 96 (X_Ci terms)
        ekf.F, ekf.Q = phi_t, Q_t
        ekf.predict()
        assert_filter_close(tf.x, tf.P, ekf.x, ekf.P)
        tf.update(z)
        ekf.update(z, HJacobian=lambda x: H81, Hx=lambda x: H81 @ x, R=target_R(ekf.x, S))
        assert_filter_close(tf.x, tf.P, ekf.x, ekf.P)
        assert tf.nis == pytest.approx(float(ekf.y @ np.linalg.solve(ekf.S, ekf.y)), rel=NIS_RTOL)
        checked += 1
    assert checked == 299
    np.testing.assert_array_equal(TARGET_H, H81)


def test_batched_bank_equals_single_filters(bank_path):
    full = make_bank(bank_path)
    singles = {j: make_bank(bank_path) for j in (1, 2, 3)}
    prev = None
    checked = 0
    for k, senses, _ in world_ticks(ROBOTS_FOUR, steps=200, seed=7):
        sense = senses[0]
        vel_prev, acc_prev = own_motion_prev(prev, sense)
        prev = sense
        t_prev = sense.t_s - DT
        full.step(t_prev, list(sense.receptions), vel_prev, acc_prev)
        for j, b in singles.items():
            b.step(t_prev, [r for r in sense.receptions if r.sender == j], vel_prev, acc_prev)
        if k == 0:
            continue
        assert full.ids == [1, 2, 3]
        for n, j in enumerate(full.ids):
            b = singles[j]
            np.testing.assert_allclose(full.x[n], b.x[0], rtol=0, atol=BATCH_TOL * max(1.0, np.max(np.abs(b.x[0]))))
            np.testing.assert_allclose(full.P[n], b.P[0], rtol=0, atol=BATCH_TOL * max(1.0, np.max(np.abs(b.P[0]))))
        checked += 1
    assert checked == 199


# --------------------------------------------------------------------------- linear anchor


def test_ekf_functions_equal_plain_kalman_filter_on_a_linear_model():
    rng = np.random.default_rng(12)
    n, m = 4, 2
    F = np.eye(n) + 0.05 * rng.normal(size=(n, n))
    H = rng.normal(size=(m, n))
    Aq = rng.normal(size=(n, n))
    Q = 0.01 * Aq @ Aq.T
    Ar = rng.normal(size=(m, m))
    Rm = 0.1 * Ar @ Ar.T + 0.05 * np.eye(m)
    kf = KalmanFilter(dim_x=n, dim_z=m)
    kf.F, kf.H, kf.Q, kf.R = F, H, Q, Rm
    x0 = rng.normal(size=n)
    kf.x = x0.copy()
    kf.P = np.eye(n) * 2.0
    x, P = x0.copy(), np.eye(n) * 2.0
    truth = x0.copy()
    dt = 0.1
    for _ in range(100):
        truth = F @ truth + rng.multivariate_normal(np.zeros(n), Q)
        z = H @ truth + rng.multivariate_normal(np.zeros(m), Rm)
        kf.predict()
        x, P = ekf_predict(x, P, (F @ x - x) / dt, F, Q, dt)
        np.testing.assert_allclose(x, kf.x, rtol=KF_TOL, atol=KF_TOL)
        np.testing.assert_allclose(P, kf.P, rtol=KF_TOL, atol=KF_TOL)
        kf.update(z)
        x, P, Sm = ekf_update(x, P, z - H @ x, H, Rm)
        np.testing.assert_allclose(x, kf.x, rtol=KF_TOL, atol=KF_TOL)
        np.testing.assert_allclose(P, kf.P, rtol=KF_TOL, atol=KF_TOL)
        np.testing.assert_allclose(Sm, kf.S, rtol=KF_TOL, atol=KF_TOL)


# --------------------------------------------------------------------------- covariance health


@pytest.mark.parametrize(
    "seed,accel_noise", [(1, EstimatorParams().teammate_accel_noise), (2, EstimatorParams().teammate_accel_noise), (1, 0.0)]
)
def test_covariances_stay_symmetric_psd_over_a_30s_hunt(seed, accel_noise):
    """Every robot's teammate and target covariances over 30 s of a 4-robot hunt (World + Brains).

    accel_noise = 0.0 is the paper's literal R_1^ij = 0 (Eq 59).
    """
    sc = Scenario(
        run=RunParams(mode="hunt", robots=4, duration_s=30.0, seed=seed),
        estimator=dataclasses.replace(EstimatorParams(), teammate_accel_noise=accel_noise),
    )
    world = World(sc)
    brains = {}
    for i in range(4):
        world.add_robot(i)
        brains[i] = Brain(sc, i)
    for _ in range(sc.run.steps):
        senses = world.sense()
        commands, radios = {}, []
        for i, b in brains.items():
            act, radio, _ = b.step(senses[i])
            commands[i] = act.u
            radios.append(radio)
            if b.bank.ids:
                assert_sym_psd(b.bank.P)
            if b.target.P is not None:
                assert_sym_psd(b.target.P)
        world.radio(radios)
        world.step(commands)
    assert all(len(b.bank.ids) == 3 for b in brains.values())


# --------------------------------------------------------------------------- angles, Eq 90


@settings(derandomize=True, max_examples=500, deadline=None)
@given(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False))
def test_wrap_angle_range_and_idempotence(a):
    w = float(wrap_angle(a))
    assert -math.pi < w <= math.pi
    ww = float(wrap_angle(w))
    assert ww == w  # exactly: w + pi - pi round-trips (Sterbenz) on (-pi, pi]
    assert -math.pi < ww <= math.pi
    # same angle: a - w is a multiple of 2 pi (to the round-off of |a|)
    turns = (a - w) / (2 * math.pi)
    assert abs(turns - round(turns)) <= WRAP_TURNS_TOL * max(1.0, abs(a))


def test_wrap_angle_edges():
    assert float(wrap_angle(math.pi)) == math.pi
    assert float(wrap_angle(-math.pi)) == math.pi
    assert float(wrap_angle(3 * math.pi)) == pytest.approx(math.pi, abs=WRAP_TOL)
    assert float(wrap_angle(0.0)) == 0.0
    np.testing.assert_allclose(wrap_angle(np.array([0.5, 7.0, -7.0])), [0.5, 7.0 - 2 * math.pi, -7.0 + 2 * math.pi], atol=WRAP_TOL)


def test_escape_force_estimate_with_exact_positions_equals_eq41():
    rng = np.random.default_rng(90)
    for n in (1, 2, 4, 7):
        for _ in range(50):
            robots = rng.uniform(-20, 20, (n, 2))
            target = rng.uniform(-5, 5, 2)
            F = escape_force(robots, target)
            for i in range(n):
                others = np.delete(robots, i, axis=0)
                F_hat = escape_force_estimate(target - robots[i], others - robots[i])
                np.testing.assert_allclose(F_hat, F, rtol=FORCE_TOL, atol=FORCE_TOL * np.max(np.abs(F)))


@pytest.mark.parametrize("dupe", [False, True])
def test_a_ticks_newcomers_are_inserted_in_one_go_as_one_after_the_other(dupe):
    """TeammateBank._insert_block (a run's first tick brings N - 1 newcomers at once) leaves
    exactly the arrays that one _insert after the other leaves: filters by id, the lost
    teammates' records cleared; a sender twice among them takes the one-by-one path."""
    rng = np.random.default_rng(21)
    banks = []
    new_ids = [9, 2, 30, 5, 17] + ([5] if dupe else [])
    new = [(j, rng.normal(size=8), np.diag(rng.uniform(0.1, 1.0, 8)), (float(j), -float(j))) for j in new_ids]
    for batched in (False, True):
        bank = TeammateBank(RobotParams(), SensorParams(), EstimatorParams(), 0.05)
        for j in (3, 12, 25):
            bank._insert(j, np.full(8, float(j)), np.eye(8) * j, (0.0, 1.0), 0.5)
        bank.lost = {17: 0.2, 40: 0.1}
        if batched:
            bank._insert_block([j for j, *_ in new], np.array([x0 for _, x0, _, _ in new]),
                               np.array([P0 for _, _, P0, _ in new]), np.array([tau for *_, tau in new]), 1.0)
        else:
            for j, x0, P0, tau in new:
                bank._insert(j, x0, P0, tau, 1.0)
        banks.append(bank)
    one, many = banks
    assert many.ids == one.ids and many.ids == sorted(many.ids)
    for name in ("x", "P", "tau", "last_heard"):
        np.testing.assert_array_equal(getattr(many, name), getattr(one, name))
    assert many.lost == one.lost == {40: 0.1}


@pytest.mark.parametrize("dupe", [False, True])
def test_a_first_tick_of_newcomers_only_starts_their_filters_from_the_block_as_one_at_a_time(dupe):
    """A bank's step whose packets all come from newcomers (every robot's first receptions
    of a run: N - 1 of them) starts their filters from the block's columns and inserts them
    as arrays: exactly the filters _init_filter and _insert give packet by packet, then the
    same prediction; a sender twice among them takes the one-by-one path."""
    rng = np.random.default_rng(23)
    senders = [14, 3, 27, 8, 1, 40, 19] + ([8] if dupe else [])
    recs = [Reception(j, float(rng.uniform(-80, -30)), float(rng.uniform(-np.pi, np.pi)),
                      float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(-1, 2)), float(rng.uniform(-0.6, 0.6)),
                      float(rng.normal()), float(rng.normal())) for j in senders]
    own_vel, own_acc, t = (0.3, -0.2), (0.05, 0.1), 0.05
    bank = TeammateBank(RobotParams(), SensorParams(), EstimatorParams(), 0.05)
    bank.step(t, Receptions.of(recs), own_vel, own_acc)
    ref = TeammateBank(RobotParams(), SensorParams(), EstimatorParams(), 0.05)
    for rec in recs:
        x0, P0 = ref._init_filter(rec, own_vel)
        ref._insert(rec.sender, x0, P0, (rec.tau1, rec.tau2), t)
    ref.step(t, [], own_vel, own_acc)  # nothing heard: the prediction alone
    assert bank.ids == ref.ids == sorted(senders)
    for name in ("x", "P", "tau", "last_heard"):
        np.testing.assert_array_equal(getattr(bank, name), getattr(ref, name))


def test_newcomers_filters_started_at_once_equal_one_at_a_time():
    """TeammateBank._init_filters (a tick's newcomers at once) gives exactly the x and P of
    _init_filter packet by packet (Eq 43 inverted for the range, the payload for the rest)."""
    rng = np.random.default_rng(22)
    bank = TeammateBank(RobotParams(), SensorParams(), EstimatorParams(), 0.05)
    recs = [Reception(j, float(rng.uniform(-80, -30)), float(rng.uniform(-np.pi, np.pi)),
                      float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(-1, 2)), float(rng.uniform(-0.6, 0.6)),
                      float(rng.normal()), float(rng.normal())) for j in range(1, 40)]
    own = (0.3, -0.2)
    xs, Ps = bank._init_filters(recs, own)
    for rec, x, P in zip(recs, xs, Ps):
        x1, P1 = bank._init_filter(rec, own)
        np.testing.assert_array_equal(x, x1)
        np.testing.assert_array_equal(P, P1)
