"""One robot's mind: estimators + controller, one step per Sense message. No I/O.

The same object runs inside `hunt sim` (in-process) and inside `hunt agent` (a process over
Zenoh), so a lockstep distributed run equals the in-process run bit for bit.
It sees only its Sense messages: proprioception, camera, tracer, radio receptions.
"""

from __future__ import annotations

import math

import numpy as np

from agent import control, model
from agent.estimate import TargetFilter, TeammateBank, escape_force_estimate, target_z
from agent.params import Scenario
from agent.protocol import Actuate, Estimate, Radio, Sense


class Brain:
    def __init__(self, sc: Scenario, robot: int):
        self.sc = sc
        self.robot = robot
        self.dt = sc.run.dt_s
        self.bank = TeammateBank(sc.robot, sc.sensors, sc.estimator, self.dt)
        self.target = TargetFilter(sc.target, sc.sensors, sc.estimator, self.dt)
        self.k1 = sc.robot.inertia / (sc.robot.d * sc.robot.m)
        self.prev: Sense | None = None
        self.F_hat = np.zeros(2)
        self.q_d_d: tuple[float, float] | None = None  # for desired_velocity = "integrated"
        self.nonfinite_commands = 0
        self.last_info: dict = {}

    def own_velocity(self, theta: float, v: float, phi: float) -> tuple[float, float]:
        """Eqs 4-5 from proprioception."""
        a1, a2, *_ = model.coefficients(theta, phi, self.sc.robot.d, self.k1)
        return float(v * a1), float(v * a2)

    def _own_motion_prev(self, sense: Sense):
        """Own centre velocity and acceleration over [t_{k-1}, t_k]."""
        p = self.prev
        if p is None:
            return self.own_velocity(sense.theta, sense.v, sense.phi), (0.0, 0.0)
        X = np.array([0.0, 0.0, 0.0, 0.0, p.theta, 0.0, p.v, p.phi])
        X = model.project_to_constraints(X, self.sc.robot)
        f = model.derivative(X, sense.tau_prev, self.sc.robot)
        return (float(X[1]), float(X[3])), (float(f[1]), float(f[3]))

    def step(self, sense: Sense) -> tuple[Actuate, Radio, Estimate]:
        sc = self.sc
        c, rp, tp = sc.control, sc.robot, sc.target
        vel_prev, acc_prev = self._own_motion_prev(sense)
        t_prev = sense.t_s - self.dt

        # teammates: update with tick k-1 receptions, predict to t_k (Eqs 69-71)
        self.bank.step(t_prev, list(sense.receptions), vel_prev, acc_prev)

        # target: predict to t_k, update with camera + tracer of t_k (Eqs 94-96)
        own_vel = self.own_velocity(sense.theta, sense.v, sense.phi)
        have_z = sense.camera is not None and sense.tracer is not None
        if self.target.x is None:
            if not have_z:
                return self._idle(sense)
            z = target_z(sense.camera[0], sense.camera[1], sense.tracer[0], sense.tracer[1])
            self.target.initialize(z, own_vel)
        else:
            self.target.predict(self.F_hat, vel_prev, acc_prev)
            if have_z:
                self.target.update(
                    target_z(sense.camera[0], sense.camera[1], sense.tracer[0], sense.tracer[1])
                )
        x_it = self.target.x
        rel_team = self.bank.relative()

        # escape force and target acceleration (Eq 90, Eq 40 with estimates)
        self.F_hat = escape_force_estimate(x_it[[0, 2]], rel_team[:, [0, 2]])
        vt = (x_it[1] + own_vel[0], x_it[3] + own_vel[1])
        a_t = (
            (tp.k_t * self.F_hat[0] - tp.c_t * vt[0]) / tp.m_t,
            (tp.k_t * self.F_hat[1] - tp.c_t * vt[1]) / tp.m_t,
        )

        # group law (Eqs 100-103) and torques (Eqs 25-35)
        R_R = c.R_R_for(sc.run.mode, len(self.bank.ids) + 1)
        q_dd_d = control.desired_acceleration(rel_team, x_it, a_t, R_R, c)
        if c.desired_velocity == "integrated":
            base = own_vel if self.q_d_d is None else self.q_d_d
        else:
            base = own_vel
        h = c.horizon_s if c.steering_law == "smooth" else self.dt
        q_d_d = (base[0] + q_dd_d[0] * h, base[1] + q_dd_d[1] * h)
        self.q_d_d = q_d_d
        u1, u2, info = control.torques(sense.theta, sense.v, sense.phi, q_d_d, q_dd_d, c, rp)
        if not (math.isfinite(u1) and math.isfinite(u2)):
            self.nonfinite_commands += 1
            u1, u2 = 0.0, 0.0
        self.last_info = info
        self.prev = sense
        return self._messages(sense, (u1, u2))

    def _idle(self, sense: Sense):
        self.prev = sense
        return self._messages(sense, (0.0, 0.0))

    def _messages(self, sense: Sense, u: tuple[float, float]):
        tau = model.actuator_step(
            np.asarray(sense.tau_prev), np.asarray(sense.u_prev), np.asarray(u), self.dt, self.sc.robot
        )
        act = Actuate(robot=self.robot, k=sense.k, u=(float(u[0]), float(u[1])))
        radio = Radio(
            robot=self.robot,
            k=sense.k,
            theta=sense.theta,
            v=sense.v,
            phi=sense.phi,
            tau=(float(tau[0]), float(tau[1])),
        )
        tx = self.target.x if self.target.x is not None else np.full(4, np.nan)
        est = Estimate(
            robot=self.robot,
            k=sense.k,
            teammates=tuple(self.bank.ids),
            rel_pos=tuple((float(r[0]), float(r[2])) for r in self.bank.x),
            target=tuple(float(v) for v in tx),
            force=(float(self.F_hat[0]), float(self.F_hat[1])),
        )
        return act, radio, est
