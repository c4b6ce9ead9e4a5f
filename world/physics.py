"""True integration of every body together (RK4) and the actuators (Eqs 37-39).

The car model is agent.model (one copy of the physics); this module only composes it with
the target of world.target into one ODE and adds the steering stop.
"""

from __future__ import annotations

import numpy as np

from agent import model
from agent.params import RobotParams, TargetParams
from world.target import escape_force, target_derivative


def joint_derivative(robots, target, tau, noise, rp: RobotParams, tp: TargetParams):
    """d/dt of (robots (N, 8), target (4,)) with torques tau (N, 2) held."""
    f_r = model.derivative(robots, tau, rp)
    F = escape_force(robots[:, [0, 2]], target[[0, 2]])
    f_t = target_derivative(target, F, noise, tp)
    return f_r, f_t


def step_bodies(robots, target, tau, noise, dt: float, rp: RobotParams, tp: TargetParams):
    """One RK4 step of all bodies; steering stop applied (agent.model.steering_stop_tau).

    robots (N, 8), target (4,), tau (N, 2) applied torques, noise (2,) target force noise.
    Returns (robots', target').
    """
    robots = np.asarray(robots, dtype=float)
    if rp.steering_stop:
        tau = model.steering_stop_tau(robots, tau, rp)
    k1r, k1t = joint_derivative(robots, target, tau, noise, rp, tp)
    k2r, k2t = joint_derivative(robots + 0.5 * dt * k1r, target + 0.5 * dt * k1t, tau, noise, rp, tp)
    k3r, k3t = joint_derivative(robots + 0.5 * dt * k2r, target + 0.5 * dt * k2t, tau, noise, rp, tp)
    k4r, k4t = joint_derivative(robots + dt * k3r, target + dt * k3t, tau, noise, rp, tp)
    r_new = robots + dt / 6.0 * (k1r + 2.0 * k2r + 2.0 * k3r + k4r)
    t_new = target + dt / 6.0 * (k1t + 2.0 * k2t + 2.0 * k3t + k4t)
    if rp.steering_stop:
        r_new = model.clip_steering(r_new, rp)
    return r_new, t_new
