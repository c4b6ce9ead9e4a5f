"""Messages between the world and the robots. Frozen dataclasses, SI field names.

Per tick k (dt = run.dt_s):
    world -> robot i : Sense    (own proprioception at t_k, camera + tracer of t_k, radio
                                 receptions of tick k-1 with the payloads sent then)
    robot i -> world : Actuate  (ideal torques u_k)
                       Radio    (broadcast payload: theta, v, Phi at t_k and the torque the
                                 actuator applies over [t_k, t_k+1])
                       Estimate (for the recorder only)
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.estimate import Reception

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Sense:
    robot: int
    k: int
    t_s: float
    theta: float  # own body angle (precise, INS/compass)
    v: float  # own front wheel speed
    phi: float  # own steering angle
    tau_prev: tuple[float, float]  # torque the actuator applied over [t_k-1, t_k]
    u_prev: tuple[float, float]  # ideal command the world applied at tick k-1 (held if late)
    camera: tuple[float, float] | None  # (range m, bearing rad) of the target, Eq 73
    tracer: tuple[float, float] | None  # (x_it, y_it) m from the overhead tracer, Eq 77
    receptions: tuple[Reception, ...]  # radio packets of tick k-1
    n_alive: int  # robots in the run (for logging only; the controller counts what it hears)


@dataclass(frozen=True)
class Actuate:
    robot: int
    k: int
    u: tuple[float, float]  # ideal [u1, u2]


@dataclass(frozen=True)
class Radio:
    robot: int
    k: int
    theta: float
    v: float
    phi: float
    tau: tuple[float, float]


@dataclass(frozen=True)
class Estimate:
    robot: int
    k: int
    teammates: tuple[int, ...]
    rel_pos: tuple[tuple[float, float], ...]  # p_j - p_i per teammate
    target: tuple[float, float, float, float]  # X_hat_it
    force: tuple[float, float]  # F_hat_t^i
