"""Parameters of the paper (Table 1) as frozen dataclasses, one per scenario TOML table.

Every default is the paper's Table 1 value unless marked "ours" (see docs/PAPER.md, the
interpretation ledger). Derived quantities are properties, never stored defaults.

| symbol     | field                 | meaning                                   | unit      | source        |
|------------|-----------------------|-------------------------------------------|-----------|---------------|
| dt         | run.dt_s              | discretisation step                       | s         | Table 1       |
| m          | robot.m               | robot mass                                | kg        | Table 1       |
| d          | robot.d               | centre to axle distance, L = 2d           | m         | Table 1       |
| I          | robot.I               | yaw inertia about the centre              | kg m^2    | ours: m L^2/12|
| tau1_max   | robot.tau1_max        | steering actuator limit (tau1 = Phi dot)  | N m (rad/s normalised) | Table 1 |
| tau2_max   | robot.tau2_max        | driving actuator limit (tau2 = F1)        | N m (N normalised) | Table 1 |
| rho        | robot.rho             | actuator filter time constant, Eq 38      | s         | Table 1       |
| m_t        | target.m_t            | target mass                               | kg        | Table 1       |
| c_t        | target.c_t            | target damping                            | N s/m     | Table 1       |
| k_t        | target.k_t            | escape force gain, Eq 40                  | N m       | Table 1       |
| sigma_t    | target.sigma_t        | force noise on target dynamics            | N sqrt(s) | Table 1       |
| k_p, k_d   | control.kp, kd        | robot-robot spring / damper, Eq 100       | 1/s^2, 1/s| Table 1       |
| a_s, R_s   | control.spring_accel_max, spring_bound_radius | bound on the Eq 100 springs near the ring | m/s^2, m | ours |
| d_g        | control.spring_guard_m | collision guard under the spring bound    | m         | ours          |
| k_sl, R_sl | control.ring_slide, ring_slide_range_m, ring_slide_cone_deg | ring slide: a radial stack pushed along the ring | -, m, deg | ours (bodies) |
| k_p1^t ... | control.kp_t_far ...  | robot-target gains far / near, Eq 103     | 1/s^2, 1/s| Table 1       |
| delta, a   | control.delta, a      | gain switching, Eqs 101-102               | m, 1/sqrt(m) | Table 1    |
| k_Phi      | control.k_phi         | steering loop gain, Eq 35                 | 1/s       | Table 1       |
| R_t        | control.R_t           | robot-target equilibrium distance         | m         | Table 1       |
| R_R        | control.R_R           | robot-robot equilibrium distance          | m         | Table 1 / derived |
| p_0, alpha | sensors.p0, alpha     | RSS model p0 + alpha ln R, Eq 43          | dB        | Table 1       |
| sigma_p    | sensors.sigma_p       | RSS noise                                 | dB        | Table 1       |
| sigma_Psi  | sensors.sigma_psi     | radio bearing noise                       | rad       | Table 1       |
| sigma_theta,v,Phi | sensors.sigma_theta ... | payload noise, Eq 53              | rad, m/s, rad | Table 1   |
| nu_tau     | sensors.sigma_tau     | payload torque noise, Eq 68               | N m       | ours (paper: "small") |
| sigma_R    | sensors.sigma_R       | camera range noise, Eq 73                 | m         | Table 1       |
| sigma_Psi  | sensors.sigma_psi_cam | camera bearing noise, Eq 73               | rad       | Table 1       |
| sigma_x,y  | sensors.sigma_tracer_x/y | tracer noise, Eq 77                    | m         | Table 1       |
| p_loss     | radio.loss            | probability that a packet is lost         | -         | ours (faults) |
| D          | radio.delay_ticks     | extra delivery delay of every packet      | ticks (dt)| ours (faults) |
| R_max      | radio.max_range_m     | no reception beyond this sender distance  | m         | ours (faults) |
| -          | radio.partitions      | (t0, t1, side A, side B): A and B deaf to each other | s, ids | ours (faults) |
| W          | robot.width_m         | car footprint width (L x W rectangle)     | m         | ours (bodies) |
| r_t        | target.radius_m       | target footprint radius (disc)            | m         | ours (bodies) |
| -          | contact.response      | stop (inelastic halt at first touch) / none | -       | ours (bodies) |
| R_p        | sensors.proximity_radius_m | proximity sensor range                | m         | ours (bodies) |
| d_0, d_s, a_b, t_r, k_s, k_b | control.safety_* | safety layer: kept clearance, band, assumed deceleration, reaction time, push, brake | m, m, m/s^2, s, m/s^2, 1/s | ours (bodies) |
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

MODES = ("follow", "hunt", "cover")


@dataclass(frozen=True)
class RunParams:
    """[run]: what is simulated and for how long."""

    mode: str = "hunt"  # follow | hunt | cover
    robots: int = 4  # number of robots at t = 0
    duration_s: float = 120.0
    dt_s: float = 0.05  # dt, Table 1
    seed: int = 1
    window_s: tuple[float, float] = (60.0, 110.0)  # evaluation window of the metrics

    @property
    def steps(self) -> int:
        return int(round(self.duration_s / self.dt_s))


@dataclass(frozen=True)
class RobotParams:
    """[robot]: the car of Eqs 1-18 and its actuators (Eqs 37-39)."""

    m: float = 5.0  # kg, Table 1
    d: float = 1.0  # m, Table 1 (L = 2d)
    I: float | None = None  # kg m^2; None -> slender bar m L^2 / 12 (ours: not in Table 1)  # noqa: E741
    tau1_max: float = 1.0  # Table 1
    tau2_max: float = 5.0  # Table 1
    rho: float = 0.2  # s, Table 1
    steer_limit: float = math.pi / 2  # rad, Section 2: -pi/2 <= Phi <= pi/2
    steering_stop: bool = True  # ours: mechanical stop at +-steer_limit (paper: none)
    width_m: float = 1.0  # m, footprint width: a car is an L x width_m rectangle about its centre (ours: the paper gives none)

    @property
    def L(self) -> float:  # noqa: N802 - paper symbol
        return 2.0 * self.d

    @property
    def inertia(self) -> float:
        return self.m * self.L**2 / 12.0 if self.I is None else self.I


@dataclass(frozen=True)
class TargetParams:
    """[target]: the escaping point mass of Eqs 40-42."""

    m_t: float = 1.0  # kg
    c_t: float = 1.0  # N s/m
    k_t: float = 1.0  # N m
    sigma_t: float = 0.05  # N sqrt(s): white force noise injected by the world
    radius_m: float = 0.5  # m, footprint: the target is a disc of this radius (ours: the paper's target is a point)


@dataclass(frozen=True)
class ControlParams:
    """[control]: single-robot law (Eqs 20-36) and group law (Eqs 100-103)."""

    kp: float = 6.0  # k_p robot-robot spring, Table 1
    kd: float = 1.0  # k_d robot-robot damping, Table 1
    kp_t_far: float = 0.5  # k_p1^t, Table 1 ("long distances")
    kd_t_far: float = 4.0  # k_d1^t
    kp_t_near: float = 3.0  # k_p2^t ("small distances")
    kd_t_near: float = 3.0  # k_d2^t
    delta: float = 2.0  # m, Eq 101
    a: float = 2.0  # Eq 102
    k_phi: float = 0.5  # 1/s, Eq 35
    R_t: float = 5.0  # m
    R_R: float | None = None  # m; None -> derived from mode (hunt 5 sqrt 2, cover 0.7 * that)
    cover_factor: float = 0.7  # Section 10: covering R_R = 0.7 * 5 sqrt 2
    hunt_slack: float = 0.95  # ours: hunting R_R = slack * 2 R_t sin(pi/N) (literal: 1.0)
    # interpretations (docs/PAPER.md); each has a value that selects the literal paper reading
    spacing: str = "by_count"  # by_count (ours: 2 R_t sin(pi/N), N = 1 + teammates heard) | fixed (paper)
    group_memory_s: float = 30.0  # s: a teammate whose filter timed out still counts in N (by_count) this long after its last packet (ours: a radio outage is not a departure; 0 = off)
    robot_spring: str = "one_sided"  # one_sided (text after Eq 103) | two_sided (Eq 100 literal)
    spring_accel_max: float | None = 1.0  # a_s, m/s^2: |sum of the Eq 100 springs| <= a_s while R_it < spring_bound_radius (ours, 1.0 = tau2_max / m; "none": unbounded, Eq 100 literal)
    spring_guard_m: float | None = 2.5  # d_g, m: with the bound, a teammate closer than d_g and closing gets k_p (R_ij - d_g) e_ij on top, unbounded (ours, L + 0.5 m; "none": no guard)
    spring_bound_radius: float = 11.0  # R_s, m: the spring bound applies while R_it < R_s (= R_t + 3 delta; beyond, the full spring keeps approaching robots apart)
    ring_slide: float = 0.7  # ours (issue 14): the outer robot of a pair nearly on one ray from the target is pushed along the ring at this fraction of k_p (R_slide - R_ij) (0: off, Eq 100)
    ring_slide_range_m: float = 3.5  # R_sl, m: the ring slide acts on teammates closer than max(R_R, this) (ours: L + 1.5 m, where the safety layer holds bodies apart)
    ring_slide_cone_deg: float = 30.0  # deg: "nearly on one ray": the teammate within this angle of the line through the own centre and the target; the push fades to 0 at its edge (ours)
    desired_velocity: str = "own_plus_accel"  # own_plus_accel | integrated (literal)
    steering_law: str = "smooth"  # smooth (ours) | paper (Eqs 31-35 literal)
    tau2_with_saturated_tau1: bool = True  # ours; False: Eq 26 with the ideal tau1 (literal)
    # parameters of the "smooth" law (ours, docs/PAPER.md); unused by steering_law = "paper"
    speed_floor: float = 0.3  # m/s: reference speed below which Phi_d is blended to 0
    horizon_s: float = 1.0  # s: steering reference = own velocity + q_dd_d * horizon_s
    forward_only: bool = True  # never command reverse: brake to 0 and turn front-first
    brake_time_s: float = 0.5  # s: v_dot >= -v / brake_time_s when forward_only
    turn_threshold: float = 2.5  # m/s: a reference behind faster than this -> turn round
    turn_speed: float = 0.5  # m/s: forward speed while turning round at full lock
    # safety layer (ours, issue 14): keeps a clearance from what the proximity sensor sees
    safety: bool = True  # false: no safety layer (the paper's controller)
    safety_min_clearance_m: float = 0.5  # d_0, m: the clearance the layer keeps to every body it sees
    safety_clearance_m: float = 0.3  # d_s, m: acts within d_0 + stopping distance + d_s of a return
    safety_decel: float = 0.7  # a_b, m/s^2: deceleration assumed in the stopping distance (tau2_max / m = 1)
    safety_reaction_s: float = 1.0  # t_r, s: reaction time in the stopping distance v_c t_r + v_c^2 / (2 a_b)
    safety_gate_m: float = 0.7  # m: a return within a car's half-diagonal + this of a teammate's estimated centre (the target's: r_t + this) takes that body's estimated velocity
    safety_gain: float = 1.5  # k_s, m/s^2: push away at k_s w per return, w = 1 - m / d_s in [0, 2]
    safety_brake: float = 2.0  # k_b, 1/s: and brake the closing speed v_c at k_b w v_c

    def R_R_for(self, mode: str, n_robots: int) -> float:  # noqa: N802
        """Robot-robot equilibrium distance for `mode` with `n_robots` in the group."""
        if self.R_R is not None and self.spacing == "fixed":
            return self.R_R
        if self.spacing == "fixed" or n_robots < 2:
            n = 4
        else:
            n = n_robots
        base = 2.0 * self.R_t * math.sin(math.pi / n)  # = 5 sqrt 2 for n = 4
        if mode == "cover":
            base *= self.cover_factor
        elif mode == "hunt":
            base *= self.hunt_slack
        return base


@dataclass(frozen=True)
class SensorParams:
    """[sensors]: noise of every sensor (Eqs 43-44, 53, 68, 73-77), Table 1."""

    p0: float = 1.0  # dB, Eq 43
    alpha: float = 5.0 / math.log(10.0)  # dB, Eq 43
    sigma_p: float = 0.2  # dB
    sigma_psi: float = 0.05  # rad, radio bearing
    sigma_theta: float = 0.01  # rad, payload
    sigma_v: float = 0.01  # m/s, payload
    sigma_phi: float = 0.01  # rad, payload
    sigma_tau: float = 0.01  # payload torques (ours: paper says "small")
    sigma_R: float = 0.1  # m, camera range
    sigma_psi_cam: float = 0.05  # rad, camera bearing
    sigma_tracer_x: float = 1.0  # m
    sigma_tracer_y: float = 1.0  # m
    # proximity sensor (ours, issue 14): range and bearing of the nearest point of every body
    # (robot or target) within proximity_radius_m of the robot's centre, no ids, no radio
    proximity_radius_m: float = 4.0  # m; 0 = no proximity sensor
    sigma_prox_R: float = 0.05  # m, proximity range noise
    sigma_prox_psi: float = 0.02  # rad, proximity bearing noise


@dataclass(frozen=True)
class EstimatorParams:
    """[estimator]: the EKF bank of Eqs 45-96."""

    # continuous white-noise spectral density on teammate accelerations / angle rates.
    # Eq 59 sets R_1^ij = 0 (literal: 0.0); ours is small but non-zero (PAPER-NOTES).
    teammate_accel_noise: float = 0.0005  # (m/s^2)^2 s on x_dot, y_dot and v; rad^2/s on theta_dot, Phi
    target_sigma_t: float = 0.05  # sigma_t used in Eq 93
    teammate_timeout_s: float = 1.0  # drop a teammate filter after this long without a packet
    initial_velocity_sigma: float = 1.0  # m/s, prior on relative velocities at filter start


@dataclass(frozen=True)
class RadioParams:
    """[radio]: faults of the world's radio medium (ours, not in the paper; all off by default,
    docs/RELIABILITY.md). A broadcast of tick k is measured on the geometry of t_k; faults
    decide whether and when each receiver gets it."""

    loss: float = 0.0  # p_loss, probability that one packet (sender -> receiver) is lost, in [0, 1]
    delay_ticks: int = 0  # D, extra ticks in flight: delivered with sense_{k+1+D} (the filter fuses it as of t_{k+D})
    max_range_m: float | None = None  # R_max, m: lost when sender and receiver are farther apart; None -> unlimited
    # each partition: (t0_s, t1_s, side A ids, side B ids): a packet sent at t0 <= t_k < t1
    # between a robot of A and one of B (either direction) is lost
    partitions: tuple[tuple[float, float, tuple[int, ...], tuple[int, ...]], ...] = ()


@dataclass(frozen=True)
class ContactParams:
    """[contact]: the world's response to touching bodies (ours, issue 14; world/collide.py).
    Contacts are detected and recorded whatever the response."""

    response: str = "stop"  # stop: the two bodies halt where they first touch (inelastic) | none: they pass through (the paper)
    release_m: float = 0.05  # m: a contact ends when the bodies are this far apart again (a new touch after that is a new contact)


@dataclass(frozen=True)
class InitialParams:
    """[initial]: initial conditions. Empty robot list -> the seeded spawn rule."""

    target: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # x, x_dot, y, y_dot
    # each robot: (x, y, theta_deg, v, Phi_deg); robots beyond the list use the spawn rule
    robots: tuple[tuple[float, float, float, float, float], ...] = ()
    spawn_center: tuple[float, float] = (-16.0, 0.0)  # m
    spawn_half_extent: tuple[float, float] = (5.0, 8.0)  # m, uniform box around the centre
    spawn_heading_spread_deg: float = 45.0  # heading ~ U(-spread, spread) towards +x
    spawn_min_separation: float = 3.0  # m
    # robots that join after t = 0 (ours): the same rule in this box instead, nearer the target
    # ("none": spawn_center / spawn_half_extent as at t = 0)
    join_spawn_center: tuple[float, float] | None = (-9.0, 0.0)  # m, relative to the target
    join_spawn_half_extent: tuple[float, float] | None = (2.0, 4.0)  # m


@dataclass(frozen=True)
class ScheduleParams:
    """[schedule]: deterministic membership changes for the in-process runner."""

    # each event: (t_s, "join" | "leave", robot index); joins spawn by the spawn rule
    events: tuple[tuple[float, str, int], ...] = ()


@dataclass(frozen=True)
class Scenario:
    name: str = "hunt"
    run: RunParams = field(default_factory=RunParams)
    robot: RobotParams = field(default_factory=RobotParams)
    target: TargetParams = field(default_factory=TargetParams)
    control: ControlParams = field(default_factory=ControlParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    radio: RadioParams = field(default_factory=RadioParams)
    contact: ContactParams = field(default_factory=ContactParams)
    initial: InitialParams = field(default_factory=InitialParams)
    schedule: ScheduleParams = field(default_factory=ScheduleParams)


TABLES = {
    "run": RunParams,
    "robot": RobotParams,
    "target": TargetParams,
    "control": ControlParams,
    "sensors": SensorParams,
    "estimator": EstimatorParams,
    "radio": RadioParams,
    "contact": ContactParams,
    "initial": InitialParams,
    "schedule": ScheduleParams,
}
