"""Controller: group law (Eqs 100-103) -> desired acceleration -> optimal torques (Eqs 20-36).

| symbol      | meaning                                              | unit    | eq      |
|-------------|------------------------------------------------------|---------|---------|
| q_dd_d      | desired acceleration of the robot centre             | m/s^2   | 98, 100 |
| q_d_d       | desired velocity of the robot centre                 | m/s     | 28-29   |
| a8          | a1^2 + a2^2                                          | -       | 25      |
| a9, a10     | desired velocity in body axes (lateral, longitudinal)| m/s     | 30      |
| b1..b4      | terms of the a9, a10 derivatives                     | -       | 32      |
| Phi_d       | desired steering angle                               | rad     | 31      |
| Phi_d_dot   | its rate                                             | rad/s   | 34      |
| beta        | far/near gain blend                                  | -       | 102     |
| D           | R_it - (R_t + delta)                                 | m       | 101     |
| a_s, R_s    | spring bound near the ring (ours, spring_accel_max)  | m/s^2, m| 100     |
| d_g         | collision guard under the bound (ours)               | m       | 100     |
| k_sl, R_sl  | ring slide: gain fraction, range (ours, issue 14)    | -, m    | 100     |

Scalar functions use `math` (one robot per call: this is the per-tick hot path).
Relative vectors follow Eq 99: r_ij = p_j - p_i, r_it = p_t - p_i.
"""

from __future__ import annotations

import math

import numpy as np

from agent.model import _coefficients_cs
from agent.params import ControlParams, RobotParams


def gain_blend(R_it: float, c: ControlParams) -> tuple[float, float]:
    """Eqs 101-103: (k_p^t, k_d^t) blended between the far and near pairs."""
    D = R_it - (c.R_t + c.delta)  # Eq 101
    beta = (1.0 + math.tanh(D * c.a * c.a)) / 2.0  # Eq 102
    kp_t = beta * c.kp_t_far + (1.0 - beta) * c.kp_t_near  # Eq 103
    kd_t = beta * c.kd_t_far + (1.0 - beta) * c.kd_t_near
    return kp_t, kd_t


def desired_acceleration(
    rel_team: np.ndarray, rel_target, a_t, R_R: float, c: ControlParams
) -> tuple[float, float]:
    """Eq 100: q_dd_di.

    rel_team: (M, 4) rows [x_ij, x_dot_ij, y_ij, y_dot_ij] (teammate minus self), M >= 0.
    rel_target: (4,) [x_it, x_dot_it, y_it, y_dot_it];  a_t: (2,) target acceleration.

    With control.spring_accel_max = a_s (ours, docs/RELIABILITY.md) the sum of the
    robot-robot springs is scaled to |.| <= a_s while R_it < spring_bound_radius: near the
    ring the spring is a spacing controller, and a command far beyond what the drive gives
    (tau2_max / m = 1 m/s^2) throws robots out of the ring (after a radio partition ~20 m/s^2
    were commanded, robots ended at 8-15 m). Damping and the target terms are never bounded.
    The bound alone lets approaching robots come within 1.2-2 m (8 of 40 hunt/cover seeds),
    so a teammate closer than control.spring_guard_m and closing still gets the part of the
    spring below that distance, unbounded.

    With control.ring_slide = k_sl > 0 (ours, issue 14: bodies cannot pass through each
    other), a teammate closer than R_sl = max(R_R, ring_slide_range_m) that lies within
    ring_slide_cone_deg of the line through the own centre and the target, and nearer the
    target than the own robot, pushes the own robot along the ring (the tangent about the
    target, away from the teammate's side; exactly on the ray, counter-clockwise) at
    k_sl k_p (R_sl - R_ij) (1 - sin(angle) / sin(cone)), inside the spring bound. The
    springs alone are radial between two robots stacked on one ray, so the outer one would
    stay outside the ring for good; the inner one holds its place.

    agent._kernels_jit.group_law is this function compiled (the same operations in the same
    order), which Brain.step runs on the usual tick: a change here must be made there too
    (tests/test_kernels.py::test_the_fused_tick_equals_the_separate_steps fails otherwise).
    """
    ax = 0.0
    ay = 0.0
    two_sided = c.robot_spring == "two_sided"
    rows = rel_team.tolist() if isinstance(rel_team, np.ndarray) else rel_team
    x, xd, y, yd = map(float, rel_target)
    R_it = math.hypot(x, y)
    bound = c.spring_accel_max if c.spring_accel_max is not None and R_it < c.spring_bound_radius else None
    sx = sy = 0.0  # the springs apart, to be bounded
    guard = c.spring_guard_m if c.spring_guard_m is not None else 0.0
    slide = c.ring_slide if R_it > 1e-9 else 0.0
    sin_cone = math.sin(math.radians(c.ring_slide_cone_deg))
    R_slide = max(R_R, c.ring_slide_range_m)
    for row in rows:
        jx, jxd, jy, jyd = row[0], row[1], row[2], row[3]
        R = math.hypot(jx, jy)
        if R > 1e-9 and (two_sided or R < R_R):
            s = c.kp * (R - R_R) / R  # k_p (R_ij - R_R) e_ij
            if bound is None:
                ax += s * jx
                ay += s * jy
            else:
                sx += s * jx
                sy += s * jy
                if R < guard and jx * jxd + jy * jyd < 0.0:
                    # collision guard: a teammate closer than `guard` and closing keeps the
                    # spring's part below `guard`, unbounded (k_p (R - guard) e_ij)
                    g = c.kp * (R - guard) / R
                    ax += g * jx
                    ay += g * jy
        if slide > 0.0 and R_slide > R > 1e-9:
            # ring slide (ours): the outer robot of a pair nearly on one ray from the target
            # is pushed along the ring (a radial stack has no sideways force)
            cr = x * jy - y * jx  # R_it R sin(angle between r_it and r_ij)
            sn = cr / (R_it * R)
            if abs(sn) < sin_cone and R_it > math.hypot(jx - x, jy - y):
                # only the outer robot of the pair moves (the inner one holds the ring);
                # away from the teammate's side, on the ray counter-clockwise
                ccw = cr >= 0.0
                k = slide * c.kp * (R_slide - R) * (1.0 - abs(sn) / sin_cone) / R_it
                tx, ty = (y * k, -x * k) if ccw else (-y * k, x * k)
                if bound is None:
                    ax += tx
                    ay += ty
                else:
                    sx += tx
                    sy += ty
        ax += c.kd * jxd  # k_d (q_dot_j - q_dot_i): always on
        ay += c.kd * jyd
    if bound is not None:
        mag = math.hypot(sx, sy)
        if mag > bound:
            sx *= bound / mag
            sy *= bound / mag
        ax += sx
        ay += sy
    kp_t, kd_t = gain_blend(R_it, c)
    if R_it > 1e-9:
        s = kp_t * (R_it - c.R_t) / R_it
        ax += s * x
        ay += s * y
    ax += kd_t * xd + float(a_t[0])
    ay += kd_t * yd + float(a_t[1])
    return ax, ay


def safety_constants(c: ControlParams, r: RobotParams, r_t: float) -> np.ndarray:
    """safety_acceleration's constants as the compiled layer (agent.kernels.safety) takes
    them: [d_0, d_s, a_b, t_r, half length, half width, gate, target radius, k_s, k_b]."""
    return np.array([c.safety_min_clearance_m, c.safety_clearance_m, c.safety_decel, c.safety_reaction_s,
                     r.d, 0.5 * r.width_m, c.safety_gate_m, r_t, c.safety_gain, c.safety_brake], dtype=float)


def safety_acceleration(proximity, theta: float, own_vel, rel_team, x_it, q_dd_d,
                        c: ControlParams, r: RobotParams, r_t: float):
    """The safety layer (ours, issue 14): q_dd_d of the group law corrected for what the
    proximity sensor sees, as (ax, ay, hold); None when no return is near enough to matter
    (then the caller leaves q_dd_d untouched: the paper's law, bit for bit).

    proximity: (range, bearing) returns relative to the own centre (inertial axes, as
    Sense.proximity); rel_team: the teammate filters' relative states [x, x_dot, y, y_dot]
    (Estimate rows); x_it: the target filter's relative state or None; r_t: the target
    disc's radius (target.radius_m). For a return at p:

    * c: its distance to the own footprint (an L x robot.width_m rectangle along theta), n
      the unit vector from the footprint's nearest point to p;
    * v_c, the closing speed along n: the relative velocity of the body whose estimated
      centre lies within a car's half-diagonal + safety_gate_m of p (the target's: r_t +
      safety_gate_m), v_c = -(x_dot, y_dot) . n; a return that matches no estimate (a
      teammate not heard on the radio) is taken as a body at rest, v_c = q_dot_own . n;
    * m = c - d_0 - s(v_c), s = v_c t_r + v_c^2 / (2 a_b) for v_c > 0 (the stopping distance),
      d_0 = safety_min_clearance_m; the return acts while m < d_s = safety_clearance_m, with
      weight w = min(2, 1 - m / d_s);
    * it removes min(1, w) of the law's component towards the return (q_dd_d . n > 0) and
      adds -(k_s w + k_b w max(0, v_c)) n (k_s = safety_gain, k_b = safety_brake);
    * hold: some return has m < 0 while the own velocity approaches it; a robot turning
      round at full lock (forward_only) then brakes instead of driving on at turn_speed.
    """
    d0, band, a_b, t_r = c.safety_min_clearance_m, c.safety_clearance_m, c.safety_decel, c.safety_reaction_s
    hl, hw = r.d, 0.5 * r.width_m
    half_diag = math.hypot(hl, hw)
    ct, st = math.cos(theta), math.sin(theta)
    gate_r2 = (half_diag + c.safety_gate_m) ** 2
    gate_t2 = (r_t + c.safety_gate_m) ** 2
    ax, ay = q_dd_d
    hit = hold = False
    # only a teammate estimated within the farthest return + the gate can match a return
    # (triangle inequality; a margin for rounding): at 32 robots ~5 of 31 filters (issue 15)
    reach = max((rho for rho, _ in proximity), default=0.0) + math.sqrt(gate_r2)
    reach2 = reach * reach * (1.0 + 1e-9) + 1e-9
    near = [row for row in rel_team if row[0] * row[0] + row[2] * row[2] < reach2]
    for rho, psi in proximity:  # every return (how far one can act depends on its v_c)
        px, py = rho * math.cos(psi), rho * math.sin(psi)
        u = px * ct + py * st  # the return in body axes
        v = py * ct - px * st
        eu, ev = abs(u) - hl, abs(v) - hw
        if eu > 0.0 or ev > 0.0:
            qu, qv = max(-hl, min(hl, u)), max(-hw, min(hw, v))
            gu, gv = u - qu, v - qv
            clearance = math.hypot(gu, gv)
        else:  # inside the own footprint (noise): push along the line from the centre
            gu, gv = u, v
            clearance = max(eu, ev)
        g = math.hypot(gu, gv)
        if g == 0.0:
            continue
        nx, ny = (gu * ct - gv * st) / g, (gu * st + gv * ct) / g  # back to inertial axes
        # the closing speed: the largest of the estimated bodies within the gate (the
        # conservative match when several are near), else a body at rest
        own_n = own_vel[0] * nx + own_vel[1] * ny
        vc = None
        for row in near:
            dx, dy = row[0] - px, row[2] - py
            if dx * dx + dy * dy < gate_r2:
                vj = -(row[1] * nx + row[3] * ny)
                vc = vj if vc is None or vj > vc else vc
        if x_it is not None:
            dx, dy = x_it[0] - px, x_it[2] - py
            if dx * dx + dy * dy < gate_t2:
                vj = -(x_it[1] * nx + x_it[3] * ny)
                vc = vj if vc is None or vj > vc else vc
        if vc is None:
            vc = own_n
        m = clearance - d0 - (vc * t_r + vc * vc / (2.0 * a_b) if vc > 0.0 else 0.0)
        if m >= 2.0 * band:
            continue
        an = ax * nx + ay * ny
        if an > 0.0:  # the law's acceleration towards the body: removed from m = 2 d_s to d_s
            f = min(1.0, 2.0 - m / band)
            ax -= f * an * nx
            ay -= f * an * ny
            hit = True
        if m >= band:
            continue
        w = min(2.0, 1.0 - m / band)
        a = c.safety_gain * w + (c.safety_brake * w * vc if vc > 0.0 else 0.0)
        ax -= a * nx
        ay -= a * ny
        hit = True
        if m < 0.0 and own_n > 0.0:
            hold = True
    return (ax, ay, hold) if hit else None


def torques(
    theta: float,
    v: float,
    phi: float,
    q_d_d: tuple[float, float],
    q_dd_d: tuple[float, float],
    c: ControlParams,
    r: RobotParams,
) -> tuple[float, float, dict]:
    """Eqs 25-35: ideal torques (u1, u2) that minimise ||q_dd - q_dd_d|| (Eq 20).

    theta, v, Phi: own proprioception. q_d_d: desired velocity (Eqs 28-29).
    Returns (u1, u2, info) with info = {"phi_d", "phi_d_dot"} for logging.
    """
    k1 = r.inertia / (r.d * r.m)
    ct, st = math.cos(theta), math.sin(theta)
    a = _coefficients_cs(ct, st, math.cos(phi), math.sin(phi), r.d, k1)
    return _torques_a(v, phi, q_d_d, q_dd_d, c, r, a, ct, st)


def _torques_a(v, phi, q_d_d, q_dd_d, c: ControlParams, r: RobotParams, a, ct: float, st: float,
               turn_side: float = 0.0, hold: bool = False):
    """`torques` given a = (a1..a7) at (theta, Phi) (model._coefficients_cs) and
    ct, st = cos, sin theta: the brain shares them with its own velocity (Eqs 4-5).
    hold: the safety layer's hold (a robot turning round brakes instead).
    turn_side: +1/-1, the side of the
    full lock chosen when the reference went behind (info["turn_side"] of the previous tick,
    0 = choose now from the sign of a9): kept while it stays behind, so that a reference
    straight behind, where the sign of a9 is noise, does not flip the lock every tick (the
    mean of the two locks is straight ahead: the robot would drive away from it)."""
    xd_d, yd_d = q_d_d
    xdd_d, ydd_d = q_dd_d
    a1, a2, a3, a4, a5, a6, a7 = a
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
    if c.steering_law == "paper":
        # Eq 31: principal-branch arctan (a robot may reverse); Eq 34
        phi_d = math.atan(2.0 * a9 / a10) if a10 != 0.0 else math.copysign(math.pi / 2, a9)
        den = a10 * a10 + 4.0 * a9 * a9
        phi_d_dot = 2.0 * (a9_dot * a10 - a10_dot * a9) / den if den > 0.0 else 0.0
        behind, w = False, 1.0
    else:
        phi_d, phi_d_dot, behind, w = _smooth_steering(a9, a10, a9_dot, a10_dot, c, r)
        if behind:
            if not turn_side:
                turn_side = 1.0 if a9 >= 0.0 else -1.0
            phi_d = turn_side * min(r.steer_limit, abs(phi_d / w) if w > 0.0 else r.steer_limit) * w
    if not behind:
        turn_side = 0.0

    tau1 = -c.k_phi * (phi - phi_d) + phi_d_dot  # Eq 35
    tau1_eff = max(-r.tau1_max, min(r.tau1_max, tau1)) if c.tau2_with_saturated_tau1 else tau1
    v_dot = (xdd_d * a1 + ydd_d * a2) / a8 + v * (a4 * a1 + a5 * a2) / a8 * tau1_eff  # Eq 25
    if c.steering_law != "paper" and c.forward_only:
        # never command reverse. A reference behind the body: if it is fast (a real need to
        # go there), turn round front-first at full lock and turn_speed; if it is slow (noise
        # around standstill), brake to a stop and wait. Otherwise brake instead of reversing.
        if behind:
            fast = a9 * a9 + a10 * a10 > c.turn_threshold * c.turn_threshold
            v_dot = ((c.turn_speed if fast and not hold else 0.0) - v) / c.brake_time_s
        else:
            v_dot = max(v_dot, -v / c.brake_time_s)
    tau2 = r.m * (v_dot * a6 + tau1_eff * v * a7)  # Eq 15 (= Eq 26 for the paper law)
    return tau1, tau2, {"phi_d": phi_d, "phi_d_dot": phi_d_dot, "turn_side": turn_side}


def _smooth_steering(a9, a10, a9_dot, a10_dot, c: ControlParams, r: RobotParams):
    """Ours (docs/PAPER.md, 'smooth steering'): Phi_d without the standstill singularity.

    * Phi_d_dot of Eq 34 scales like |q_dd_d| / |q_d_d|: its denominator is regularised
      with the squared speed floor, so it stays bounded as the reference speed goes to 0.
    * Phi_d and Phi_d_dot are blended towards 0 (straight wheels) by w = s^2 / (s^2 + floor^2),
      s the reference speed: at standstill there is no direction to steer for.
    * forward_only: a reference behind the body (a10 < 0) is steered to front-first at the
      atan2 branch, clipped to the steering stop, instead of the arctan branch that reverses.
    Returns (Phi_d, Phi_d_dot, behind, w).
    """
    floor2 = c.speed_floor * c.speed_floor
    speed2 = a9 * a9 + a10 * a10
    w = speed2 / (speed2 + floor2)
    lim = r.steer_limit
    behind = c.forward_only and a10 < 0.0
    if behind:
        phi_d = max(-lim, min(lim, math.atan2(2.0 * a9, a10)))
        phi_d_dot = 0.0
    else:
        phi_d = math.atan(2.0 * a9 / a10) if a10 != 0.0 else math.copysign(math.pi / 2, a9)
        phi_d_dot = 2.0 * (a9_dot * a10 - a10_dot * a9) / (a10 * a10 + 4.0 * a9 * a9 + floor2)
    return w * phi_d, w * phi_d_dot, behind, w
