"""Sensor models and the radio medium: true geometry + Table 1 noise (Eqs 43, 53, 68, 73, 77).

Every function takes the receiver's own generator, so one robot's noise never depends on
which other robots exist or in which order processes started (STYLE.md 7).
Bearings are measured in axes parallel to the inertial frame (each robot knows its heading).
"""

from __future__ import annotations

import math

import numpy as np

from agent.estimate import Reception
from agent.params import SensorParams

# Each function draws its standard normals in one call; `_camera`, `_tracer`, `_reception`
# take them as floats instead, so the world can draw a tick's worth in one call (a Generator
# gives the same numbers for standard_normal(a + b) as for standard_normal(a), then (b)).
CAMERA_NORMALS, TRACER_NORMALS, RECEPTION_NORMALS = 2, 2, 7


def camera(robot_xy, target_xy, rng: np.random.Generator, s: SensorParams) -> tuple[float, float]:
    """Eq 73: (R_it + w_R, Psi_it + w_Psi)."""
    return _camera(robot_xy, target_xy, rng.standard_normal(CAMERA_NORMALS).tolist(), s)


def _camera(robot_xy, target_xy, w, s: SensorParams) -> tuple[float, float]:
    dx, dy = target_xy[0] - robot_xy[0], target_xy[1] - robot_xy[1]
    return (math.hypot(dx, dy) + s.sigma_R * w[0], math.atan2(dy, dx) + s.sigma_psi_cam * w[1])


def tracer(robot_xy, target_xy, rng: np.random.Generator, s: SensorParams) -> tuple[float, float]:
    """Eq 77: (x_it + w_xr, y_it + w_yr)."""
    return _tracer(robot_xy, target_xy, rng.standard_normal(TRACER_NORMALS).tolist(), s)


def _tracer(robot_xy, target_xy, w, s: SensorParams) -> tuple[float, float]:
    return (
        target_xy[0] - robot_xy[0] + s.sigma_tracer_x * w[0],
        target_xy[1] - robot_xy[1] + s.sigma_tracer_y * w[1],
    )


def reception(
    rx_xy, tx_xy, sender: int, payload, rng: np.random.Generator, s: SensorParams
) -> Reception:
    """Eq 43 (RSS and bearing of j's signal at i) and Eqs 53, 68 (noisy payload).

    payload: (theta, v, Phi, tau1, tau2) as robot j broadcast it.
    """
    return _reception(rx_xy, tx_xy, sender, payload, rng.standard_normal(RECEPTION_NORMALS).tolist(), s)


def _reception(rx_xy, tx_xy, sender: int, payload, w, s: SensorParams) -> Reception:
    """`reception` with its 7 standard normals w given."""
    dx, dy = tx_xy[0] - rx_xy[0], tx_xy[1] - rx_xy[1]
    R = math.hypot(dx, dy)
    theta, v, phi, tau1, tau2 = payload
    return Reception(
        sender=sender,
        rss=s.p0 + s.alpha * math.log(R) + s.sigma_p * w[0],
        psi=math.atan2(dy, dx) + s.sigma_psi * w[1],
        theta=theta + s.sigma_theta * w[2],
        v=v + s.sigma_v * w[3],
        phi=phi + s.sigma_phi * w[4],
        tau1=tau1 + s.sigma_tau * w[5],
        tau2=tau2 + s.sigma_tau * w[6],
    )
