"""The escaping target, Eqs 40-42.

| symbol | meaning                               | unit      | eq |
|--------|---------------------------------------|-----------|----|
| X_t    | [x_t, x_dot_t, y_t, y_dot_t]           | m, m/s    | 75 |
| F_t    | sum_i r_it / |r_it|^2, r_it = p_t-p_i | 1/m (x k_t = N) | 41, 42 |
| m_t    | mass                                  | kg        | 40 |
| c_t    | damping                               | N s/m     | 40 |
| k_t    | escape force gain                     | N m       | 40 |
| w      | white force noise, sigma_t            | N sqrt(s) | Table 1 |
"""

from __future__ import annotations

import math

import numpy as np

from agent.params import TargetParams


def escape_force(robot_xy: np.ndarray, target_xy) -> np.ndarray:
    """Eq 41: F_t = sum_i r_it / |r_it|^2 over present robots. robot_xy (N, 2) -> (2,)."""
    r = np.asarray(target_xy)[None, :] - robot_xy  # Eq 42
    d2 = np.sum(r * r, axis=1)
    return np.sum(r / d2[:, None], axis=0)


def _escape_force_xy(robot_xy, tx: float, ty: float) -> tuple[float, float]:
    """`escape_force` on floats (the world's per-tick path): robot_xy rows (x_i, y_i).

    A robot exactly on the target gives NaN, as numpy's 0 / 0 does (not ZeroDivisionError).
    """
    fx = fy = 0.0
    for p in robot_xy:
        rx, ry = tx - p[0], ty - p[1]  # Eq 42: r_it = p_t - p_i
        d2 = rx * rx + ry * ry
        if d2 == 0.0:
            return math.nan, math.nan
        fx += rx / d2
        fy += ry / d2
    return fx, fy


def target_derivative(X_t: np.ndarray, F_t, noise_force, tp: TargetParams) -> np.ndarray:
    """Eq 40 with force noise: m_t q_dd_t = k_t (F_t + w) - c_t q_dot_t. X_t (4,) -> (4,)."""
    return np.array(_target_rates(X_t, F_t, noise_force, tp))


def _target_rates(X_t, F_t, noise_force, tp: TargetParams):
    """Eq 40 on any indexable X_t (4,): (x_dot, x_ddot, y_dot, y_ddot)."""
    ax = (tp.k_t * (F_t[0] + noise_force[0]) - tp.c_t * X_t[1]) / tp.m_t
    ay = (tp.k_t * (F_t[1] + noise_force[1]) - tp.c_t * X_t[3]) / tp.m_t
    return X_t[1], ax, X_t[3], ay


def force_noise(rng: np.random.Generator, tp: TargetParams, dt: float) -> np.ndarray:
    """Zero-order-hold sample of white noise of density sigma_t^2: variance sigma_t^2 / dt."""
    return rng.normal(0.0, tp.sigma_t / math.sqrt(dt), size=2)  # (math.sqrt = np.sqrt, cheaper)
