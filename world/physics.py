"""True integration of every body together (RK4) and the actuators (Eqs 37-39).

The car model is agent.model (one copy of the physics); this module only composes it with
the target of world.target into one ODE and adds the steering stop.

`step_bodies` runs on Python floats: for the handful of robots of a run that is several
times cheaper than numpy on (N, 8) arrays, whose cost is per call, not per element. A car's
motion does not depend on the target or the other cars, so each car's four RK4 stages run
on their own (`_rk4_car`) and the target's stages use the cars' stage positions: the same
joint RK4 as `joint_derivative` stage by stage. The formulas are agent.model's and
world.target's own (`model._coefficients_cs`, `model._rates_a`, `target._target_rates`,
`target._escape_force_xy`), not a second copy; the compiled step below spells them out once
more, held to these by an exact test.

`step_bodies_kernel` is the same step compiled (world._physics_jit, numba; the same floats,
tests/test_sim.py): the world's per-tick path when the kernels are on (agent.kernels:
HUNT_JIT, numba importable), ~0.3 ms a tick at 32 robots in Python (issue 15).
"""

from __future__ import annotations

import math

import numpy as np

from agent import model
from agent.params import RobotParams, TargetParams
from world.target import (
    _escape_force_xy,
    _target_rates,
    escape_force,
    target_derivative,
)


def joint_derivative(robots, target, tau, noise, rp: RobotParams, tp: TargetParams):
    """d/dt of (robots (N, 8), target (4,)) with torques tau (N, 2) held."""
    f_r = model.derivative(robots, tau, rp)
    F = escape_force(robots[:, [0, 2]], target[[0, 2]])
    f_t = target_derivative(target, F, noise, tp)
    return f_r, f_t


def _car_accels(theta: float, v: float, phi: float, tau1: float, tau2: float, m, d, k1):
    """The nonlinear rows of Eq 17 on floats: (x_ddot, y_ddot, theta_ddot, v_dot)."""
    try:
        ct, st, cp, sp = math.cos(theta), math.sin(theta), math.cos(phi), math.sin(phi)
    except ValueError:  # an infinite angle: NaN, as numpy gives
        ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    a = model._coefficients_cs(ct, st, cp, sp, d, k1)
    return model._rates_a(a, cp, v, tau1, tau2, m, d)


def _rk4_car(X, tau1: float, tau2: float, dt: float, m: float, d: float, k1: float):
    """Classical RK4 of one car (tau held), as model.rk4_step. X: 8 floats.

    f(X) = (x_dot, x_ddot, y_dot, y_ddot, theta_dot, theta_ddot, v_dot, tau1) (Eq 17); the
    stage states X + h k are written out component by component (same arithmetic as the
    vector form). Returns (X(t + dt) as a list, the (x, y) of the four stage states)."""
    x, xd, y, yd, th, thd, v, ph = X
    h = 0.5 * dt
    # k1 = f(X)
    a1, b1, c1, e1 = _car_accels(th, v, ph, tau1, tau2, m, d, k1)
    # k2 = f(X + h k1)
    x2, xd2, y2, yd2 = x + h * xd, xd + h * a1, y + h * yd, yd + h * b1
    th2, thd2, v2, ph2 = th + h * thd, thd + h * c1, v + h * e1, ph + h * tau1
    a2, b2, c2, e2 = _car_accels(th2, v2, ph2, tau1, tau2, m, d, k1)
    # k3 = f(X + h k2)
    x3, xd3, y3, yd3 = x + h * xd2, xd + h * a2, y + h * yd2, yd + h * b2
    th3, thd3, v3, ph3 = th + h * thd2, thd + h * c2, v + h * e2, ph + h * tau1
    a3, b3, c3, e3 = _car_accels(th3, v3, ph3, tau1, tau2, m, d, k1)
    # k4 = f(X + dt k3)
    x4, xd4, y4, yd4 = x + dt * xd3, xd + dt * a3, y + dt * yd3, yd + dt * b3
    th4, thd4, v4, ph4 = th + dt * thd3, thd + dt * c3, v + dt * e3, ph + dt * tau1
    a4, b4, c4, e4 = _car_accels(th4, v4, ph4, tau1, tau2, m, d, k1)
    h6 = dt / 6.0
    X_new = [
        x + h6 * (xd + 2.0 * xd2 + 2.0 * xd3 + xd4),
        xd + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
        y + h6 * (yd + 2.0 * yd2 + 2.0 * yd3 + yd4),
        yd + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
        th + h6 * (thd + 2.0 * thd2 + 2.0 * thd3 + thd4),
        thd + h6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4),
        v + h6 * (e1 + 2.0 * e2 + 2.0 * e3 + e4),
        ph + h6 * (tau1 + 2.0 * tau1 + 2.0 * tau1 + tau1),
    ]
    return X_new, ((x, y), (x2, y2), (x3, y3), (x4, y4))


def step_bodies(robots, target, tau, noise, dt: float, rp: RobotParams, tp: TargetParams):
    """One RK4 step of all bodies; steering stop applied (agent.model.steering_stop_tau).

    robots (N, 8), target (4,), tau (N, 2) applied torques, noise (2,) target force noise.
    Returns (robots', target').
    """
    robots = np.asarray(robots, dtype=float)
    n = robots.shape[0]
    r_new, t_new = _step_bodies_lists(
        robots.tolist(),
        np.asarray(target, dtype=float).tolist(),
        np.asarray(tau, dtype=float).reshape(n, 2).tolist(),
        np.asarray(noise, dtype=float).tolist(),
        dt,
        rp,
        tp,
    )
    r_out = np.array(r_new, dtype=float).reshape(n, 8)
    if rp.steering_stop and any(abs(X[7]) > rp.steer_limit for X in r_new):
        r_out = model.clip_steering(r_out, rp)
    return r_out, np.array(t_new)


_JIT: dict = {}  # "fn" once loaded (None: the kernels are off or failed to compile), "why"


def _kernel():
    if "fn" not in _JIT:
        from agent.kernels import switched_off  # HUNT_JIT: the robots' switch, also the world's

        fn, off = None, switched_off()
        if off:
            _JIT["why"] = off
        else:
            try:
                from world._physics_jit import step_bodies as fn
            except ImportError as exc:
                _JIT["why"] = f"numba cannot be imported: {exc}"
        _JIT["fn"] = fn
    return _JIT["fn"]


def kernel_why_not() -> str:
    """Why `step_bodies_kernel` declines ('' when the compiled step runs)."""
    return "" if _kernel() is not None else _JIT.get("why", "")


def step_bodies_kernel(R: np.ndarray, TAU: np.ndarray, target: np.ndarray, noise: np.ndarray, dt: float,
                       rp: RobotParams, tp: TargetParams):
    """`_step_bodies_lists` compiled: R (N, 8) float64, TAU (N, 2), target (4,), noise (2,) ->
    (R', target') arrays, the final clip_steering not applied. None when the kernels are off
    (or the kernel failed to compile, which turns it off for the process): run the lists."""
    fn = _kernel()
    if fn is None:
        return None
    n = R.shape[0]
    R_out, T_out, S = np.empty((n, 8)), np.empty(4), np.empty((2, 4, n))
    m, d, k1 = model._constants(rp)
    try:
        fn(R, TAU, target, noise, float(dt), float(m), float(d), float(k1), bool(rp.steering_stop),
           float(rp.steer_limit), float(tp.k_t), float(tp.c_t), float(tp.m_t), R_out, T_out, S[0], S[1])
    except Exception as exc:
        from numba.core.errors import NumbaError

        if not isinstance(exc, NumbaError):
            raise
        _JIT.update(fn=None, why=f"the kernel failed to compile: {type(exc).__name__}: {str(exc)[:300]}")
        return None
    return R_out, T_out


def prepare_kernel() -> tuple[float, bool]:
    """Compile (or load from numba's cache) `step_bodies_kernel` now, so that no tick pays for
    it: (seconds, compiled). (0.0, False) when the kernels are off."""
    import time

    from agent.params import RobotParams as RP, TargetParams as TP

    fn = _kernel()
    if fn is None:
        return 0.0, False
    misses = sum(fn.stats.cache_misses.values())
    t0 = time.perf_counter()
    if step_bodies_kernel(np.zeros((1, 8)), np.zeros((1, 2)), np.ones(4), np.zeros(2), 0.05, RP(), TP()) is None:
        return 0.0, False  # it failed to compile: off for this process, kernel_why_not says why
    return time.perf_counter() - t0, sum(fn.stats.cache_misses.values()) > misses


def _step_bodies_lists(robots, target, tau, noise, dt: float, rp: RobotParams, tp: TargetParams):
    """`step_bodies` on floats (robots N lists of 8, target 4, tau N pairs, noise 2) without
    the final clip_steering, which the caller applies. Returns (N lists of 8, list of 4)."""
    m, d, k1 = model._constants(rp)
    lim = rp.steer_limit
    r_new, stages = [], []
    for X, (tau1, tau2) in zip(robots, tau):
        # model.steering_stop_tau on floats: no steering rate that pushes Phi past the stop
        if rp.steering_stop and ((X[7] >= lim and tau1 > 0) or (X[7] <= -lim and tau1 < 0)):
            tau1 = 0.0
        X_new, xy = _rk4_car(X, tau1, tau2, dt, m, d, k1)
        r_new.append(X_new)
        stages.append(xy)
    # the target (Eqs 40-42), its escape force from the cars' positions at each stage
    w, T = noise, target
    h = 0.5 * dt
    k1t = _target_rates(T, _escape_force_xy([s[0] for s in stages], T[0], T[2]), w, tp)
    T2 = [x + h * k for x, k in zip(T, k1t)]
    k2t = _target_rates(T2, _escape_force_xy([s[1] for s in stages], T2[0], T2[2]), w, tp)
    T3 = [x + h * k for x, k in zip(T, k2t)]
    k3t = _target_rates(T3, _escape_force_xy([s[2] for s in stages], T3[0], T3[2]), w, tp)
    T4 = [x + dt * k for x, k in zip(T, k3t)]
    k4t = _target_rates(T4, _escape_force_xy([s[3] for s in stages], T4[0], T4[2]), w, tp)
    h6 = dt / 6.0
    t_new = [x + h6 * (a + 2.0 * b + 2.0 * c + e) for x, a, b, c, e in zip(T, k1t, k2t, k3t, k4t)]
    return r_new, t_new
