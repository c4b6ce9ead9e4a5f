"""True integration of every body together (RK4) and the actuators (Eqs 37-39).

The car model is agent.model (one copy of the physics); this module only composes it with
the target of world.target into one ODE and adds the steering stop.

`step_bodies` runs on Python floats: for the handful of robots of a run that is several
times cheaper than numpy on (N, 8) arrays, whose cost is per call, not per element. A car's
motion does not depend on the target or the other cars, so each car's four RK4 stages run
on their own (`_rk4_car`) and the target's stages use the cars' stage positions: the same
joint RK4 as `joint_derivative` stage by stage. The formulas are agent.model's and
world.target's own (`model._coefficients_cs`, `model._rates_a`, `target._target_rates`,
`target._escape_force_xy`), not a second copy.
"""

from __future__ import annotations

import math

import numpy as np

from agent import model
from agent.params import RobotParams, TargetParams
from world.target import _escape_force_xy, _target_rates, escape_force, target_derivative


def joint_derivative(robots, target, tau, noise, rp: RobotParams, tp: TargetParams):
    """d/dt of (robots (N, 8), target (4,)) with torques tau (N, 2) held."""
    f_r = model.derivative(robots, tau, rp)
    F = escape_force(robots[:, [0, 2]], target[[0, 2]])
    f_t = target_derivative(target, F, noise, tp)
    return f_r, f_t


def _car_rates(X, tau1: float, tau2: float, m: float, d: float, k1: float):
    """f(X, tau) of Eq 17 on floats: X 8 floats -> 8-tuple."""
    theta, v, phi = X[4], X[6], X[7]
    cp = math.cos(phi)
    a = model._coefficients_cs(math.cos(theta), math.sin(theta), cp, math.sin(phi), d, k1)
    x_dd, y_dd, th_dd, v_dot = model._rates_a(a, cp, v, tau1, tau2, m, d)
    return (X[1], x_dd, X[3], y_dd, X[5], th_dd, v_dot, tau1)


def _rk4_car(X, tau1: float, tau2: float, dt: float, m: float, d: float, k1: float):
    """Classical RK4 of one car (tau held), as model.rk4_step. X: 8 floats.

    Returns (X(t + dt) as a list, the (x, y) of the four stage states)."""
    h = 0.5 * dt
    k1r = _car_rates(X, tau1, tau2, m, d, k1)
    X2 = [x + h * k for x, k in zip(X, k1r)]
    k2r = _car_rates(X2, tau1, tau2, m, d, k1)
    X3 = [x + h * k for x, k in zip(X, k2r)]
    k3r = _car_rates(X3, tau1, tau2, m, d, k1)
    X4 = [x + dt * k for x, k in zip(X, k3r)]
    k4r = _car_rates(X4, tau1, tau2, m, d, k1)
    h6 = dt / 6.0
    X_new = [x + h6 * (a + 2.0 * b + 2.0 * c + e) for x, a, b, c, e in zip(X, k1r, k2r, k3r, k4r)]
    return X_new, ((X[0], X[2]), (X2[0], X2[2]), (X3[0], X3[2]), (X4[0], X4[2]))


def step_bodies(robots, target, tau, noise, dt: float, rp: RobotParams, tp: TargetParams):
    """One RK4 step of all bodies; steering stop applied (agent.model.steering_stop_tau).

    robots (N, 8), target (4,), tau (N, 2) applied torques, noise (2,) target force noise.
    Returns (robots', target').
    """
    robots = np.asarray(robots, dtype=float)
    n = robots.shape[0]
    m, d, k1 = model._constants(rp)
    lim = rp.steer_limit
    r_new, stages = [], []
    for X, (tau1, tau2) in zip(robots.tolist(), np.asarray(tau, dtype=float).reshape(n, 2).tolist()):
        # model.steering_stop_tau on floats: no steering rate that pushes Phi past the stop
        if rp.steering_stop and ((X[7] >= lim and tau1 > 0) or (X[7] <= -lim and tau1 < 0)):
            tau1 = 0.0
        X_new, xy = _rk4_car(X, tau1, tau2, dt, m, d, k1)
        r_new.append(X_new)
        stages.append(xy)
    # the target (Eqs 40-42), its escape force from the cars' positions at each stage
    w = np.asarray(noise, dtype=float).tolist()
    T = np.asarray(target, dtype=float).tolist()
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
    r_out = np.array(r_new, dtype=float).reshape(n, 8)
    if rp.steering_stop and any(abs(X[7]) > lim for X in r_new):
        r_out = model.clip_steering(r_out, rp)
    return r_out, np.array(t_new)
