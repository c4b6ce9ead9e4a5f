"""Compiled kernels (numba) for the robot's per-tick hot path: the teammate bank's update and
prediction of every filter on the usual tick (every teammate heard once, none new), the
safety layer (`safety`, control.safety_acceleration on arrays), and the target filter's
update (`ekf_update`, the same Joseph form on 4 states and 4 outputs: ~2 us against ~11 us
for the numpy products of estimate._ekf_update_inv on one small filter, where numpy's
per-call overhead is the cost; it was the largest part of Brain.step at 4 robots), the
check of a Sense's receptions block (`receptions_check`, in the processes that load the
kernels), and `brain_tick`: the usual tick's target predict, bank step, target update,
escape force, group law and safety layer in one call, since with cold caches (a run of
30-odd processes on 2 cores) each separate step's Python and dispatch cost 2-4 times its hot time
(issue 15; docs/ARCHITECTURE.md "The usual tick in one call"), and `brain_step`: brain_tick
with the own motion before it and the desired velocity, torques and actuator after it
(control._torques_a, model._actuator_pair: Brain.step's whole usual tick).

Why compiled: a robot runs one 8-state EKF per teammate every tick. In Python, even with
per-filter terms on floats and the matrix products batched in numpy (TeammateBank's
reference path), a filter costs ~7 us (hot caches) to ~15 us (cold), so at 32 robots (31
filters) the bank was ~75 % of Brain.step (docs/BENCHMARKS.md). Here one filter is ~1-2 us
of straight-line float arithmetic.

Same equations as TeammateBank's reference path (`_update_predict` with `_gain` and
`_joseph_predict`, i.e. `ekf_update` then `ekf_predict`, Eqs 52-71): Joseph-form update
x+ = x + K y, P+ = (I - K H) P (I - K H)' + K R K', then the prediction at the posterior
x' = x+ + f(x+, tau_j) dt, P' = F P+ F' + Q with F = I + df/dX dt. Only the rounding differs
(loop order; S^-1 by Cholesky instead of LU): tests/test_kernels.py holds the two paths
together to 1e-10, and both to filterpy.

The kernel spells out the formulas of model._coefficients_cs, model._rates_a,
model._jacobian_a, estimate._teammate_terms, control.desired_acceleration (group_law) and
control._torques_a (torques) instead of compiling and calling them: numba
can compile them, but its on-disk cache only notices changes to the file of the function it
caches, so an edit of agent/model.py would leave a stale kernel. The copies are held to the
originals by the step-by-step equality tests (any drift fails them at 1e-11).

HUNT_JIT=0 in the environment selects the reference path (numpy) everywhere; so does a
machine where numba cannot be imported. `available()` says which one runs. The kernels are
compiled on first use and cached on disk (numba's cache: __pycache__ beside this file, or
NUMBA_CACHE_DIR), so later processes load them in milliseconds.
"""

from __future__ import annotations

import math
import os

ENV_JIT = "HUNT_JIT"
# the compiled functions, by their names in agent._kernels_jit and in _state
KERNELS = ("bank_update_predict_raw", "bank_predict", "ekf_update", "safety", "receptions_check", "brain_tick",
           "brain_step")
_OFF = ("0", "false", "no", "off")

_state: dict = {}  # KERNELS once built; "ok"; "reason" why not


def switched_off() -> str:
    """'HUNT_JIT=0' (the variable as set) when the environment turns every compiled kernel off,
    the robots' and the world's physics step alike; '' otherwise."""
    if os.environ.get(ENV_JIT, "1").strip().lower() in _OFF:
        return f"{ENV_JIT}={os.environ[ENV_JIT]}"
    return ""


def _load():
    """Import numba and define the kernels, once (the router and recorder import this module
    through agent.protocol and never pay for numba; the world loads it for its physics
    kernel, world.physics.step_bodies_kernel, and decodes no Sense)."""
    if "ok" in _state:
        return _state["ok"]
    off = switched_off()
    if off:
        _state.update(ok=False, reason=off)
        return False
    try:
        from agent import _kernels_jit
    except ImportError as exc:  # the reference path runs
        _state.update(ok=False, reason=f"numba cannot be imported: {exc}")
        return False
    _state.update(ok=True, reason="", **{name: getattr(_kernels_jit, name) for name in KERNELS})
    return True


def _call(name: str, fail, *args):
    """_state[name](*args); `fail` when the kernels are off or the kernel cannot compile
    (which turns the kernels off for the process, see why_not)."""
    if not _load():
        return fail
    try:
        return _state[name](*args)
    except Exception as exc:
        from numba.core.errors import NumbaError

        if not isinstance(exc, NumbaError):
            raise
        _state.update(ok=False, reason=f"the kernel failed to compile: {type(exc).__name__}: {str(exc)[:300]}")
        return fail


def available() -> bool:
    """True when the compiled kernels run (numba importable and HUNT_JIT not 0); imports
    numba on the first call."""
    return _load()


def loaded() -> bool:
    """True when this process has already loaded the kernels (`available()` or `prepare()`
    ran and they are on); never imports numba. agent.protocol asks this, so that the world,
    router and recorder, which decode with numpy, never load them (the world loads them for its
    physics step; it decodes Actuate messages only, which have no receptions block)."""
    return _state.get("ok", False)


def why_not() -> str:
    """Why the kernels do not run ('' when they do)."""
    _load()
    return _state["reason"]


def bank_update_predict_raw(x, P, raw, ax, ay, sensor, robot, dt, Q, x_out, P_out, tau_out) -> bool:
    """The compiled teammate-bank step (agent._kernels_jit) from the receptions' fields as
    they came (raw (M, 8), as estimate.Reception): the measurements and torques are formed in
    the kernel (the same floats as estimate._teammate_z_list), the torques written to tau_out
    (M, 2). False: the caller runs the reference path (an innovation covariance the kernel
    cannot factor, or kernels that are off; a kernel numba fails to compile turns them off
    for the process, see why_not)."""
    return _call("bank_update_predict_raw", False, x, P, raw, ax, ay, sensor, robot, dt, Q, x_out, P_out, tau_out)


def bank_predict(x, P, tau, ax, ay, robot, dt, Q, x_out, P_out) -> bool:
    """The compiled prediction alone of every teammate filter (agent._kernels_jit.bank_predict;
    the ticks that are not the usual one, e.g. a run's first, which starts N - 1 filters):
    writes x_out, P_out; False when the kernels are off (the caller runs numpy)."""
    return _call("bank_predict", False, x, P, tau, ax, ay, robot, dt, Q, x_out, P_out) is not False


def ekf_update(x, P, y, H, R, x_out, P_out) -> float:
    """One compiled Joseph-form EKF update (the target filter's, Eqs 89-92): writes x_out,
    P_out and returns the NIS. NaN: the caller runs the reference path (S not positive
    definite, something not finite, or kernels that are off)."""
    return _call("ekf_update", math.nan, x, P, y, H, R, x_out, P_out)


def safety(prox, theta, ovx, ovy, team, x_it, has_target, ax, ay, k):
    """The compiled safety layer (control.safety_acceleration on arrays, see
    agent._kernels_jit.safety): (ax, ay, hold, hit), or None when the kernels are off."""
    return _call("safety", None, prox, theta, ovx, ovy, team, x_it, has_target, ax, ay, k)


def receptions_check(a, lim) -> int | None:
    """The compiled check of a receptions block (agent._kernels_jit.receptions_check): the
    first bad packet of a (M, 8), or -1 when every packet is good; None when the kernels are
    off (the caller checks with numpy)."""
    return _call("receptions_check", None, a, lim)


# brain_tick's inputs of a tick, `inp`: own acceleration and velocity over the last step,
# the escape force of the last tick, the target measurement z (Eqs 74, 77), the own velocity
# now, theta, R_R, and whether the safety layer runs (1.0) or not (0.0)
IN_SIZE = 15
# its constants, `kon` (brain_constants): dt; the bank's sensor (7) and robot (3) constants;
# -c_t / m_t; sigma_psi_cam, sigma_R, the tracer's two variances; k_t, c_t, m_t; the group
# law's 16 (GL_*: k_p, k_d, two-sided, a_s or -1, R_s, d_g or 0, k_sl, sin(cone), R_sl
# range, R_t, delta, a, k_p^t far, near, k_d^t far, near); the safety layer's 10
K_SIZE = 45


def brain_constants(sc) -> np.ndarray:
    """brain_tick's `kon` for a Scenario (see K_SIZE)."""
    import numpy as np

    from agent import control, model

    r, s, tp, c = sc.robot, sc.sensors, sc.target, sc.control
    gl = [c.kp, c.kd, 1.0 if c.robot_spring == "two_sided" else 0.0,
          -1.0 if c.spring_accel_max is None else c.spring_accel_max, c.spring_bound_radius,
          0.0 if c.spring_guard_m is None else c.spring_guard_m, c.ring_slide,
          math.sin(math.radians(c.ring_slide_cone_deg)), c.ring_slide_range_m, c.R_t, c.delta, c.a,
          c.kp_t_far, c.kp_t_near, c.kd_t_far, c.kd_t_near]
    kon = np.array([sc.run.dt_s, s.p0, s.alpha, s.sigma_psi, s.sigma_p, s.sigma_theta, s.sigma_v, s.sigma_phi,
                    *model._constants(r), -tp.c_t / tp.m_t, s.sigma_psi_cam, s.sigma_R,
                    s.sigma_tracer_x**2, s.sigma_tracer_y**2, tp.k_t, tp.c_t, tp.m_t, *gl,
                    *control.safety_constants(c, r, tp.radius_m)], dtype=float)
    assert kon.shape == (K_SIZE,), kon.shape
    return kon


def brain_tick(bx, bP, raw, tx, tP, prox, inp, kon, Q, tphi, tB, tQ, bx_out, bP_out, tau_out, tx_out, tP_out,
               out) -> int:
    """Brain.step's estimation and group law on the usual tick in one compiled call
    (agent._kernels_jit.brain_tick): 0 when it ran; 1, 2, 3 (outputs undefined) when the bank,
    the target update or the safety layer declined, and -1 when the kernels are off: the
    caller then runs the separate steps."""
    return _call("brain_tick", -1, bx, bP, raw, tx, tP, prox, inp, kon, Q, tphi, tB, tQ, bx_out, bP_out, tau_out,
                 tx_out, tP_out, out)


# brain_step's inputs of a tick, `inp`: theta, v, Phi now; theta, v, Phi of the last tick's
# sense; tau_prev (2), u_prev (2); the escape force of the last tick (2); z (4, Eqs 74, 77);
# R_R; whether the safety layer runs (1.0); whether the desired velocity of the last tick is
# the base (1.0: desired_velocity = "integrated" and one exists) and it (2); the turn side
STEP_IN_SIZE = 22
# its outputs, `out`: brain_tick's 6 (q_dd_x, q_dd_y, hold, F_x, F_y, nis), then u1, u2,
# Phi_d, Phi_d_dot, the turn side, the desired velocity (2), the actuator's tau1, tau2, and
# 1.0 when the command was not finite (replaced by 0, 0)
STEP_OUT_SIZE = 16
# the torques' constants, `kt` (torque_constants): the paper's steering law (1.0) or ours,
# k_phi, tau1_max, tau2_max, tau2_with_saturated_tau1, forward_only, turn_threshold,
# turn_speed, brake_time_s, speed_floor, steer_limit, the horizon h, rho, m
T_SIZE = 14


def torque_constants(sc) -> np.ndarray:
    """brain_step's `kt` for a Scenario (see T_SIZE)."""
    import numpy as np

    c, r = sc.control, sc.robot
    paper = c.steering_law == "paper"
    h = c.horizon_s if c.steering_law == "smooth" else sc.run.dt_s
    kt = np.array([1.0 if paper else 0.0, c.k_phi, r.tau1_max, r.tau2_max, 1.0 if c.tau2_with_saturated_tau1 else 0.0,
                   1.0 if c.forward_only else 0.0, c.turn_threshold, c.turn_speed, c.brake_time_s, c.speed_floor,
                   r.steer_limit, h, r.rho, r.m], dtype=float)
    assert kt.shape == (T_SIZE,), kt.shape
    return kt


def brain_step(bx, bP, raw, tx, tP, prox, inp, kon, kt, Q, tphi, tB, tQ, bx_out, bP_out, tau_out, tx_out, tP_out,
               out) -> int:
    """All of Brain.step's usual tick in one compiled call (agent._kernels_jit.brain_step): own
    motion, brain_tick, desired velocity, torques, the actuator's torques for the radio. 0
    when it ran; brain_tick's 1, 2, 3 (outputs undefined), or -1 when the kernels are off:
    the caller then runs the separate steps."""
    return _call("brain_step", -1, bx, bP, raw, tx, tP, prox, inp, kon, kt, Q, tphi, tB, tQ, bx_out, bP_out,
                 tau_out, tx_out, tP_out, out)


def warm() -> float:
    """Compile (or load from numba's cache) every kernel now, so that no tick pays for it:
    the first compile takes seconds, far past a lockstep deadline. Returns the seconds it
    took (0 without the kernels)."""
    if not _load():
        return 0.0
    import time

    import numpy as np

    t0 = time.perf_counter()
    x = np.array([[3.0, 0.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    P = np.eye(8)[None].copy()
    bank_update_predict_raw(x, P, np.array([[1.0, 0.5, 0.1, 0.0, 0.5, 0.0, 0.0, 0.0]]), 0.0, 0.0,
                            np.array([-40.0, -20.0, 0.1, 1.0, 0.1, 0.1, 0.1]), np.array([1.0, 0.5, 0.1]), 0.05,
                            np.zeros((8, 8)), np.empty((1, 8)), np.empty((1, 8, 8)), np.empty((1, 2)))
    bank_predict(x, P, np.zeros((1, 2)), 0.0, 0.0, np.array([1.0, 0.5, 0.1]), 0.05, np.zeros((8, 8)),
                 np.empty((1, 8)), np.empty((1, 8, 8)))
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    ekf_update(np.zeros(4), np.eye(4), np.zeros(4), H, np.eye(4), np.empty(4), np.empty((4, 4)))
    safety(np.array([[1.0, 0.0]]), 0.0, 0.0, 0.0, x, np.zeros(4), True, 0.0, 0.0, np.ones(10))
    receptions_check(np.zeros((1, 8)), np.ones(8))
    brain_tick(x, P, np.array([[1.0, -40.0, 0.1, 0.0, 0.5, 0.0, 0.0, 0.0]]), np.array([3.0, 0.0, 4.0, 0.0]),
               np.eye(4), np.ones((1, 2)), np.zeros(IN_SIZE), np.ones(K_SIZE), np.zeros((8, 8)), np.eye(4),
               np.zeros((4, 2)), np.zeros((4, 4)), np.empty((1, 8)), np.empty((1, 8, 8)), np.empty((1, 2)),
               np.empty(4), np.empty((4, 4)), np.empty(6))
    brain_step(x, P, np.array([[1.0, -40.0, 0.1, 0.0, 0.5, 0.0, 0.0, 0.0]]), np.array([3.0, 0.0, 4.0, 0.0]),
               np.eye(4), np.ones((1, 2)), np.zeros(STEP_IN_SIZE), np.ones(K_SIZE), np.ones(T_SIZE), np.zeros((8, 8)),
               np.eye(4), np.zeros((4, 2)), np.zeros((4, 4)), np.empty((1, 8)), np.empty((1, 8, 8)), np.empty((1, 2)),
               np.empty(4), np.empty((4, 4)), np.empty(STEP_OUT_SIZE))
    return time.perf_counter() - t0 if _state["ok"] else 0.0


def prepare() -> tuple[float, bool]:
    """warm(), and whether it compiled (True) or loaded numba's cache (False): (seconds,
    compiled). (0.0, False) without the kernels."""
    if not _load():
        return 0.0, False
    def misses() -> int:  # a fork inherits its parent's counts
        return sum(sum(_state[k].stats.cache_misses.values()) for k in KERNELS)

    before = misses()
    took = warm()
    if not _state.get("ok"):
        return 0.0, False
    return took, misses() > before
