"""One robot's mind: estimators + controller, one step per Sense message. No I/O.

The same object runs inside `hunt sim` (in-process) and inside `hunt agent` (a process over
Zenoh), so a lockstep distributed run equals the in-process run bit for bit.
It sees only its Sense messages: proprioception, camera, tracer, radio receptions.
"""

from __future__ import annotations

import math

import numpy as np

from agent import control, kernels, model
from agent.estimate import TargetFilter, TeammateBank, _escape_force_xy, _target_z_list
from agent.params import Scenario
from agent.protocol import Actuate, Estimate, Radio, Sense


_NO_PROXIMITY = np.zeros((0, 2))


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
        self._coef = None  # (sense, coefficients at its state), see _coefficients
        self._R_R: dict[int, float] = {}  # R_R by group size
        self._turn_side = 0.0  # full-lock side while the reference is behind (see control)
        # the compiled safety layer's constants (kernels.safety); None: the reference only
        self._safety_k = (control.safety_constants(sc.control, sc.robot, sc.target.radius_m)
                          if kernels.available() else None)
        # the usual tick in one compiled call (kernels.brain_tick, see _tick); None: off
        self._tick_k = kernels.brain_constants(sc) if kernels.available() else None
        # ... and with own motion, torques and actuator too (kernels.brain_step, see _fused);
        # None: brain_tick and the Python around it (tests compare the two)
        self._step_k = kernels.torque_constants(sc) if self._tick_k is not None else None

    def _safety(self, sense: Sense, own_vel, rel_team, x_it, q_dd_d):
        """control.safety_acceleration, compiled when the kernels run (kernels.safety, the
        same arithmetic on arrays); a result that is not finite, or kernels that are off,
        run the reference, so a poisoned tick behaves as it always did."""
        if self._safety_k is not None:
            out = kernels.safety(np.array(sense.proximity, dtype=float), float(sense.theta), float(own_vel[0]),
                                 float(own_vel[1]), np.ascontiguousarray(self.bank.x, dtype=float), self.target.x,
                                 True, float(q_dd_d[0]), float(q_dd_d[1]), self._safety_k)
            if out is not None and math.isfinite(out[0]) and math.isfinite(out[1]):
                return (out[0], out[1], out[2]) if out[3] else None
        sc = self.sc
        return control.safety_acceleration(sense.proximity, sense.theta, own_vel, rel_team, x_it, q_dd_d, sc.control,
                                           sc.robot, sc.target.radius_m)

    def own_velocity(self, theta: float, v: float, phi: float) -> tuple[float, float]:
        """Eqs 4-5 from proprioception."""
        x_dot, y_dot, _ = model._velocity_scalar(float(theta), float(v), float(phi), self.sc.robot.d, self.k1)
        return x_dot, y_dot

    def _coefficients(self, sense: Sense):
        """(a, cos theta, sin theta, cos Phi) at sense's (theta, Phi), a = a1..a7 (Eqs 3, 9,
        13); kept for the next tick, whose _own_motion_prev needs them at the same state."""
        ct, st, cp = math.cos(sense.theta), math.sin(sense.theta), math.cos(sense.phi)
        a = model._coefficients_cs(ct, st, cp, math.sin(sense.phi), self.sc.robot.d, self.k1)
        self._coef = (sense, (a, ct, st, cp))
        return a, ct, st, cp

    def _own_motion_prev(self, sense: Sense):
        """Own centre velocity and acceleration over [t_{k-1}, t_k].

        The state at t_{k-1} on the constraints (Eqs 4-6) and f of Eq 17 there with the
        applied torque: only x_dot, y_dot (Eqs 4-5) and x_ddot, y_ddot (rows 1, 3) are
        needed, and they depend on (theta, v, Phi, tau) alone: computed on floats.
        """
        p = self.prev
        if p is None:
            return self.own_velocity(sense.theta, sense.v, sense.phi), (0.0, 0.0)
        rp = self.sc.robot
        v = float(p.v)
        cached = self._coef is not None and self._coef[0] is p  # computed last tick
        a, _, _, cp = self._coef[1] if cached else self._coefficients(p)
        tau1, tau2 = float(sense.tau_prev[0]), float(sense.tau_prev[1])
        x_dd, y_dd, _, _ = model._rates_a(a, cp, v, tau1, tau2, rp.m, rp.d)
        return (v * a[0], v * a[1]), (x_dd, y_dd)  # Eqs 4-5: v (a1, a2)

    def step(self, sense: Sense, radio: bool = True) -> tuple[Actuate, Radio | None, Estimate]:
        """One tick: (Actuate, Radio, Estimate) for `sense`. radio=False leaves the Radio out
        (None in its place): a robot over zenoh sends its broadcast inside the Actuate
        (Actuate.radio, the same floats), and building the message it does not send costs
        ~4 us a tick (issue 15)."""
        declined = False  # kernels.brain_step declined this tick: brain_tick would as well
        if self._step_k is not None and self._tick_k is not None and self.prev is not None:
            done = self._fused(sense, radio)
            if done:
                return done
            declined = done is False
        sc = self.sc
        c, rp, tp = sc.control, sc.robot, sc.target
        vel_prev, acc_prev = self._own_motion_prev(sense)
        t_prev = sense.t_s - self.dt
        a, ct, st, _ = self._coefficients(sense)
        own_vel = (sense.v * a[0], sense.v * a[1])  # = self.own_velocity(theta, v, Phi), Eqs 4-5
        have_z = sense.camera is not None and sense.tracer is not None
        z = None
        if have_z:  # Eqs 74, 77 (target_z)
            z = _target_z_list(sense.camera[0], sense.camera[1], sense.tracer[0], sense.tracer[1])

        # the usual tick (target known and measured, one packet from every teammate, in
        # order, none new): estimation and group law in one compiled call (_tick)
        ticked = None
        if (not declined and self._tick_k is not None and have_z and self.target.x is not None and self.bank.compiled
                and self.target.compiled and self._safety_k is not None and sense.receptions
                and sense.receptions.senders() == self.bank.ids):
            ticked = self._tick(sense, t_prev, vel_prev, acc_prev, own_vel, z)
        if ticked is not None:
            x_it, rel_pos, F_hat, q_dd_d, hold = ticked
        else:
            # target: predict to t_k (Eqs 94-96); its update with camera + tracer of t_k is
            # handed to the bank, which runs it together with its own (independent filters)
            target_update = None
            if self.target.x is not None:
                self.target.predict(self.F_hat, vel_prev, acc_prev)
                if have_z:
                    target_update = (self.target, z)

            # teammates: update with tick k-1 receptions, predict to t_k (Eqs 69-71)
            self.bank._step(t_prev, sense.receptions, vel_prev, acc_prev, target_update)

            if self.target.x is None:
                if not have_z:
                    return self._idle(sense, radio)
                self.target.initialize(z, own_vel)
            x_it = self.target.x.tolist()
            bank_x = self.bank.x.tolist()
            rel_team = [row[:4] for row in bank_x]  # = self.bank.relative()
            rel_pos = tuple([(r[0], r[2]) for r in bank_x])

            # escape force and target acceleration (Eq 90, Eq 40 with estimates)
            F_hat = _escape_force_xy(x_it[0], x_it[2], rel_team, iy=2)
            self.F_hat = np.array(F_hat)
            vt = (x_it[1] + own_vel[0], x_it[3] + own_vel[1])
            a_t = (
                (tp.k_t * F_hat[0] - tp.c_t * vt[0]) / tp.m_t,
                (tp.k_t * F_hat[1] - tp.c_t * vt[1]) / tp.m_t,
            )

            # group law (Eqs 100-103)
            q_dd_d = control.desired_acceleration(rel_team, x_it, a_t, self._group_R_R(t_prev), c)
            hold = False
            if c.safety and sense.proximity:  # the safety layer (ours): nothing near, no effect
                safe = self._safety(sense, own_vel, rel_team, x_it, q_dd_d)
                if safe is not None:
                    q_dd_d, hold = (safe[0], safe[1]), safe[2]
        # torques (Eqs 25-35)
        if c.desired_velocity == "integrated":
            base = own_vel if self.q_d_d is None else self.q_d_d
        else:
            base = own_vel
        h = c.horizon_s if c.steering_law == "smooth" else self.dt
        q_d_d = (base[0] + q_dd_d[0] * h, base[1] + q_dd_d[1] * h)
        self.q_d_d = q_d_d
        # control.torques with the coefficients computed above
        u1, u2, info = control._torques_a(sense.v, sense.phi, q_d_d, q_dd_d, c, rp, a, ct, st,
                                          self._turn_side, hold)
        self._turn_side = info["turn_side"]
        if not (math.isfinite(u1) and math.isfinite(u2)):
            self.nonfinite_commands += 1
            u1, u2 = 0.0, 0.0
        self.last_info = info
        self.prev = sense
        return self._messages(sense, (u1, u2), x_it, rel_pos, F_hat, radio)

    def _fused(self, sense: Sense, radio: bool):
        """The usual tick (target known and measured, one packet from every teammate, in
        order, none new, a last tick to take the own motion from) as one compiled call,
        kernels.brain_step: own motion, coefficients, brain_tick, desired velocity, torques,
        actuator. Issue 15: the Python around brain_tick was ~50 us a robot-tick with cold
        caches. Returns step's messages; None when the tick is not the usual one, False when
        the kernel declined (brain_tick would too: the same inputs, bit for bit); nothing
        changed then, and step's separate steps run."""
        cam, tr = sense.camera, sense.tracer
        bank, target = self.bank, self.target
        if (cam is None or tr is None or target.x is None or not bank.compiled or not target.compiled
                or self._safety_k is None or not sense.receptions or sense.receptions.senders() != bank.ids):
            return None
        c, p = self.sc.control, self.prev
        z = _target_z_list(cam[0], cam[1], tr[0], tr[1])  # Eqs 74, 77
        t_prev = sense.t_s - self.dt
        M = len(bank.ids)
        on = c.safety and bool(sense.proximity)
        prox = np.array(sense.proximity, dtype=float) if on else _NO_PROXIMITY
        f = self.F_hat.tolist()
        qd = self.q_d_d if c.desired_velocity == "integrated" else None
        tp, up = sense.tau_prev, sense.u_prev
        inp = np.array((sense.theta, sense.v, sense.phi, p.theta, p.v, p.phi, tp[0], tp[1], up[0], up[1], f[0], f[1],
                        z[0], z[1], z[2], z[3], self._group_R_R(t_prev), 1.0 if on else 0.0,
                        0.0 if qd is None else 1.0, 0.0 if qd is None else qd[0], 0.0 if qd is None else qd[1],
                        self._turn_side), dtype=float)
        bx, bP, tau = np.empty((M, 8)), np.empty((M, 8, 8)), np.empty((M, 2))
        tx, tP, out = np.empty(4), np.empty((4, 4)), np.empty(kernels.STEP_OUT_SIZE)
        status = kernels.brain_step(
            np.ascontiguousarray(bank.x), np.ascontiguousarray(bank.P),
            np.ascontiguousarray(sense.receptions.array, dtype=np.float64), np.ascontiguousarray(target.x),
            np.ascontiguousarray(target.P), prox, inp, self._tick_k, self._step_k, bank.Q, target.phi, target.B,
            target.Q, bx, bP, tau, tx, tP, out)
        if status != 0:
            return None if status < 0 else False  # -1: the kernels went off (a compile failure)
        o = out.tolist()
        F_hat = self._take_filters(bx, bP, tau, tx, tP, o, t_prev)
        u1, u2, side, t1, t2 = o[6], o[7], o[10], o[13], o[14]
        self.q_d_d = (o[11], o[12])
        self._turn_side = side
        if o[15] > 0.0:
            self.nonfinite_commands += 1
        self.last_info = {"phi_d": o[8], "phi_d_dot": o[9], "turn_side": side}
        self.prev = sense
        rel_pos = tuple(zip(bx[:, 0].tolist(), bx[:, 2].tolist()))
        return self._messages(sense, (u1, u2), tx.tolist(), rel_pos, F_hat, radio, tau=(t1, t2))

    def _group_R_R(self, t_prev: float) -> float:
        """R_R for the group as this robot sees it: itself, the filters it holds and the
        teammates lost within group_memory_s."""
        c = self.sc.control
        n_group = len(self.bank.ids) + 1 + self.bank.recently_lost(t_prev, c.group_memory_s)
        R_R = self._R_R.get(n_group)
        if R_R is None:  # c.R_R_for depends on the group size only (params are frozen)
            R_R = self._R_R[n_group] = c.R_R_for(self.sc.run.mode, n_group)
        return R_R

    def _tick(self, sense: Sense, t_prev: float, vel_prev, acc_prev, own_vel, z):
        """(Since session 18 _fused runs the usual tick whenever the kernels are on; this stays
        the reference that tests hold kernels.brain_step to, bit for bit, with _step_k off.)
        The usual tick's target predict, bank step, target update, escape force, group law
        and safety layer in one compiled call (kernels.brain_tick; the same equations as the
        separate steps of `step`, held to them by tests/test_kernels.py): issue 15, each
        separate step's Python and numba dispatch cost 2-4 times its hot time when the caches are
        cold, as in a run of 30-odd processes. (x_it, rel_pos, F_hat, q_dd_d, hold) as
        lists and floats, or None (nothing changed) when the kernel declines: then the
        separate steps run."""
        bank, target, c = self.bank, self.target, self.sc.control
        M = len(bank.ids)
        on = c.safety and bool(sense.proximity)
        prox = np.array(sense.proximity, dtype=float) if on else _NO_PROXIMITY
        f = self.F_hat.tolist()
        inp = np.array((acc_prev[0], acc_prev[1], vel_prev[0], vel_prev[1], f[0], f[1], z[0], z[1], z[2], z[3],
                        own_vel[0], own_vel[1], sense.theta, self._group_R_R(t_prev), 1.0 if on else 0.0),
                       dtype=float)
        bx, bP, tau = np.empty((M, 8)), np.empty((M, 8, 8)), np.empty((M, 2))
        tx, tP, out = np.empty(4), np.empty((4, 4)), np.empty(6)
        status = kernels.brain_tick(
            np.ascontiguousarray(bank.x), np.ascontiguousarray(bank.P),
            np.ascontiguousarray(sense.receptions.array, dtype=np.float64), np.ascontiguousarray(target.x),
            np.ascontiguousarray(target.P), prox, inp, self._tick_k, bank.Q, target.phi, target.B, target.Q,
            bx, bP, tau, tx, tP, out)
        if status != 0:
            return None
        o = out.tolist()
        F_hat = self._take_filters(bx, bP, tau, tx, tP, o, t_prev)
        # the teammates' (x_ij, y_ij) as pairs: zip of the two columns (~3x cheaper than
        # tuple(map(tuple, ...)) of the (M, 2) slice's rows, the same floats)
        return tx.tolist(), tuple(zip(bx[:, 0].tolist(), bx[:, 2].tolist())), F_hat, (o[0], o[1]), o[2] > 0.0

    def _take_filters(self, bx, bP, tau, tx, tP, o, t_prev: float):
        """Keep what brain_tick / brain_step wrote: the bank's and the target's new states,
        the NIS and the escape force (o: the kernel's `out` as a list, its first six items
        brain_tick's). Returns F_hat as a pair."""
        bank, target = self.bank, self.target
        bank.x, bank.P, bank.tau = bx, bP, tau
        bank.last_heard[:] = t_prev
        target.x, target.P, target.nis = tx, tP, o[5]
        F_hat = (o[3], o[4])
        self.F_hat = np.array(F_hat)
        return F_hat

    def _idle(self, sense: Sense, radio: bool = True):
        self.prev = sense
        return self._messages(sense, (0.0, 0.0), radio=radio)

    def _messages(self, sense: Sense, u: tuple[float, float], x_it=None, rel_pos=None, F_hat=None,
                  radio: bool = True, tau=None):
        """Actuate, Radio (None with radio=False), Estimate for tick k; x_it, rel_pos, F_hat:
        self.target.x as a list, the teammates' (x_ij, y_ij) as a tuple of pairs, self.F_hat
        as a list, if the caller has them; tau: the actuator's torques for u, if the caller
        has them (brain_step computes them)."""
        u1, u2 = float(u[0]), float(u[1])
        if tau is None:  # model.actuator_step (Eqs 37-39) for the two channels, on floats
            rp, tp, up = self.sc.robot, sense.tau_prev, sense.u_prev
            tau = model._actuator_pair(float(tp[0]), float(up[0]), u1, float(tp[1]), float(up[1]), u2, rp.tau1_max,
                                       rp.tau2_max, self.dt, rp.rho)
        radio = Radio(robot=self.robot, k=sense.k, theta=sense.theta, v=sense.v, phi=sense.phi, tau=tau) if radio else None
        act = Actuate(robot=self.robot, k=sense.k, u=(u1, u2), radio=(sense.theta, sense.v, sense.phi, tau[0], tau[1]))
        if x_it is None:
            x_it = self.target.x.tolist() if self.target.x is not None else [math.nan] * 4
        if rel_pos is None:
            bx = self.bank.x
            rel_pos = tuple(zip(bx[:, 0].tolist(), bx[:, 2].tolist()))
        if F_hat is None:
            F_hat = self.F_hat.tolist()
        est = Estimate(
            robot=self.robot,
            k=sense.k,
            teammates=tuple(self.bank.ids),
            rel_pos=rel_pos,
            target=tuple(x_it),
            force=(F_hat[0], F_hat[1]),
        )
        return act, radio, est
