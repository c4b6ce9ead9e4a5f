"""The compiled teammate-bank kernel (agent.kernels) against the numpy reference path.

Both paths implement Eqs 52-71 (Joseph-form update, then the prediction at the posterior);
they differ only in rounding. test_estimate.py runs the filterpy comparisons on both paths;
here: the kernel step by step on random filters, a whole hunt, the failure path, and the
switch (HUNT_JIT=0).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from agent import kernels
from agent.brain import Brain
from agent.estimate import Reception, TargetFilter, TeammateBank, _teammate_z_list, target_z
from agent.params import EstimatorParams, RobotParams, RunParams, Scenario, SensorParams, TargetParams
from tools.metrics import summarize
from tools.sim import run

S, RP, EP, DT = SensorParams(), RobotParams(), EstimatorParams(), 0.05
STEP_TOL = 1e-11  # one step, relative to max(1, |value|) per array
RUN_TOL = 1e-9  # a 120 s hunt's metrics, relative: rounding differences must not grow

pytestmark = pytest.mark.skipif(
    not kernels.available() and os.environ.get("CI") != "true",
    reason=f"compiled kernels off: {kernels.why_not()}",
)


def test_the_kernels_run_in_ci():
    assert kernels.available(), kernels.why_not()
    assert kernels.warm() >= 0.0


def random_bank(rng, M: int, compiled: bool) -> TeammateBank:
    bank = TeammateBank(RP, S, EP, DT)
    bank.compiled = compiled
    bank.ids = list(range(1, M + 1))
    pos = rng.uniform(2.0, 15.0, M) * np.exp(1j * rng.uniform(-np.pi, np.pi, M))
    bank.x = np.column_stack([
        pos.real, rng.normal(0, 0.3, M), pos.imag, rng.normal(0, 0.3, M),
        rng.uniform(-np.pi, np.pi, M), rng.normal(0, 0.2, M), rng.uniform(0, 1.2, M), rng.uniform(-0.5, 0.5, M),
    ])  # fmt: skip
    A = rng.normal(0, 0.1, (M, 8, 8))
    bank.P = A @ A.swapaxes(1, 2) + 1e-3 * np.eye(8)
    bank.tau = np.zeros((M, 2))
    bank.last_heard = np.zeros(M)
    return bank


def assert_close(a, b, tol):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    if not b.size:
        return
    scale = max(1.0, float(np.max(np.abs(b))))
    assert float(np.max(np.abs(a - b))) <= tol * scale


def outcome(step, state):
    """What `step()` left (copies of the arrays `state()` returns), or the type of the error
    it raised."""
    with np.errstate(all="ignore"):
        try:
            step()
        except (ArithmeticError, ValueError) as exc:
            return type(exc)
    return tuple(np.array(a, copy=True) for a in state())


def assert_same_outcome(got, ref) -> None:
    if isinstance(ref, type):
        assert got is ref
    else:
        assert not isinstance(got, type), got
        for g, r in zip(got, ref):
            np.testing.assert_array_equal(g, r)


@pytest.mark.parametrize("M", [1, 3, 7, 31])
def test_one_step_of_the_kernel_equals_the_reference_path(M):
    """The usual tick (every teammate heard once, in order) through bank._step: the compiled
    path (bank_update_predict_raw) against the numpy reference path (_update_predict)."""
    rng = np.random.default_rng(100 + M)
    for _ in range(20):
        ref, jit = random_bank(rng, M, False), random_bank(np.random.default_rng(0), M, True)
        jit.x, jit.P = ref.x.copy(), ref.P.copy()
        recs = receptions_for(rng, ref)
        acc = (float(rng.normal(0, 0.2)), float(rng.normal(0, 0.2)))
        ref._step(1.0, recs, (0.0, 0.0), acc, None)
        jit._step(1.0, recs, (0.0, 0.0), acc, None)
        assert_close(jit.x, ref.x, STEP_TOL)
        assert_close(jit.P, ref.P, STEP_TOL)
        np.testing.assert_array_equal(jit.tau, ref.tau)
        # the covariance stays exactly symmetric on the compiled path
        np.testing.assert_array_equal(jit.P, jit.P.swapaxes(1, 2))


def receptions_for(rng, bank) -> list[Reception]:
    out = []
    for j, row in zip(bank.ids, bank.x):
        R = float(np.hypot(row[0], row[2])) * (1 + 0.05 * rng.normal())
        out.append(Reception(j, S.p0 + S.alpha * float(np.log(R)), float(np.arctan2(row[2], row[0]) + 0.05 * rng.normal()),
                             float(row[4] + 0.05 * rng.normal()), float(row[6]), float(row[7]),
                             float(rng.normal(0, 0.3)), float(rng.normal(0, 0.4))))
    return out


@pytest.mark.parametrize("M", [1, 31])
def test_the_usual_tick_from_the_receptions_equals_the_kernel_on_z_bit_for_bit(M):
    """bank._step's usual tick hands the receptions' fields to the kernel as they came
    (bank_update_predict_raw forms z and tau there): the same floats as forming z with
    _teammate_z_list in Python, as the reference path does, and calling the kernel's inner
    step (_kernels_jit.bank_update_predict) on it."""
    rng = np.random.default_rng(300 + M)
    for _ in range(10):
        a = random_bank(rng, M, True)
        b = random_bank(np.random.default_rng(0), M, True)
        b.x, b.P = a.x.copy(), a.P.copy()
        recs = receptions_for(rng, a)
        acc = (float(rng.normal(0, 0.2)), float(rng.normal(0, 0.2)))
        a._step(1.0, recs, (0.0, 0.0), acc, None)
        from agent import _kernels_jit  # numba: only where the kernels run (see pytestmark)

        zs = np.array([_teammate_z_list(r.rss, r.psi, r.theta, r.v, r.phi) for r in recs])
        tau = np.array([(r.tau1, r.tau2) for r in recs])
        x_out, P_out = np.empty((M, 8)), np.empty((M, 8, 8))
        assert _kernels_jit.bank_update_predict(b.x, b.P, zs, tau, acc[0], acc[1], b._k_sensor, b._k_robot, DT,
                                                b.Q, x_out, P_out)
        np.testing.assert_array_equal(a.x, x_out)
        np.testing.assert_array_equal(a.P, P_out)
        np.testing.assert_array_equal(a.tau, tau)


@pytest.mark.parametrize("M", [1, 7, 47])
def test_the_prediction_alone_compiled_equals_the_reference_path(M):
    """A tick that updates no filter (here: no packet; also the prediction after a tick with
    newcomers) predicts every filter with kernels.bank_predict, the numpy path's equations."""
    rng = np.random.default_rng(200 + M)
    for _ in range(20):
        ref, jit = random_bank(rng, M, False), random_bank(np.random.default_rng(0), M, True)
        jit.x, jit.P, jit.tau = ref.x.copy(), ref.P.copy(), rng.normal(0, 1, (M, 2))
        ref.tau = jit.tau.copy()
        acc = (float(rng.normal(0, 0.2)), float(rng.normal(0, 0.2)))
        ref._step(0.01, [], (0.0, 0.0), acc, None)
        jit._step(0.01, [], (0.0, 0.0), acc, None)
        assert_close(jit.x, ref.x, STEP_TOL)
        assert_close(jit.P, ref.P, STEP_TOL)
        np.testing.assert_array_equal(jit.P, jit.P.swapaxes(1, 2))


def test_a_usual_tick_the_kernel_declines_runs_the_reference_path():
    """A teammate estimated at range 0: the raw kernel declines and the tick runs the numpy
    reference, exactly as a bank without kernels."""
    out = []
    for compiled in (False, True):
        bank = random_bank(np.random.default_rng(5), 2, compiled)
        recs = receptions_for(np.random.default_rng(6), bank)
        bank.x[1, 0] = bank.x[1, 2] = 0.0
        out.append(outcome(lambda: bank._step(1.0, recs, (0.0, 0.0), (0.1, -0.1), None), lambda: (bank.x, bank.P)))
    assert_same_outcome(out[1], out[0])
    # exactly what it was before the kernels existed: here NaN for that filter (S is NaN),
    # which the Brain then counts as a non-finite command
    assert isinstance(out[0], type) or not np.isfinite(out[0][0]).all()


def random_target_filter(rng, compiled: bool) -> TargetFilter:
    tf = TargetFilter(TargetParams(), S, EP, DT)
    tf.compiled = compiled
    r, a = rng.uniform(1.0, 20.0), rng.uniform(-np.pi, np.pi)
    tf.x = np.array([r * np.cos(a), rng.normal(0, 0.5), r * np.sin(a), rng.normal(0, 0.5)])
    A = rng.normal(0, 0.3, (4, 4))
    tf.P = A @ A.T + 1e-3 * np.eye(4)
    return tf


def target_measurement(rng, tf: TargetFilter) -> np.ndarray:
    x, y = float(tf.x[0]), float(tf.x[2])
    return target_z(np.hypot(x, y) * (1 + 0.02 * rng.normal()), np.arctan2(y, x) + 0.02 * rng.normal(),
                    x + rng.normal(0, 1.0), y + rng.normal(0, 1.0))


def test_the_target_filter_update_compiled_equals_the_reference_path():
    rng = np.random.default_rng(21)
    for _ in range(200):
        state = rng.bit_generator.state
        ref = random_target_filter(rng, False)
        rng.bit_generator.state = state
        jit = random_target_filter(rng, True)
        z = target_measurement(rng, ref)
        ref.update(z)
        jit.update(z)
        assert_close(jit.x, ref.x, STEP_TOL)
        assert_close(jit.P, ref.P, STEP_TOL)
        assert jit.nis == pytest.approx(ref.nis, rel=STEP_TOL)
        np.testing.assert_array_equal(jit.P, jit.P.T)  # exactly symmetric on the compiled path


def test_a_target_update_the_kernel_declines_runs_the_reference_path():
    """A target estimated at range 0 (the camera block of R divides by it: both paths raise
    the same error) or a NaN measurement (the kernel returns NaN and the numpy reference
    runs): bit for bit what the reference path always did."""
    for case in ("range 0", "nan z"):
        out = []
        for compiled in (False, True):
            tf = random_target_filter(np.random.default_rng(8), compiled)
            z = target_measurement(np.random.default_rng(9), tf)
            if case == "range 0":
                tf.x[0] = tf.x[2] = 0.0
            else:
                z[1] = np.nan
            out.append(outcome(lambda: tf.update(z), lambda: (tf.x, tf.P, tf.nis)))
        assert_same_outcome(out[1], out[0])
        assert isinstance(out[0], type) or not np.isfinite(out[0][0]).all(), case


def test_the_compiled_safety_layer_equals_the_reference():
    """kernels.safety against control.safety_acceleration on random crowds: returns all
    round the robot, teammate and target estimates near some of them (matched) or not, own
    velocities towards and away, with and without a target estimate."""
    from agent import control
    from agent.params import ControlParams

    c, rp, r_t = ControlParams(), RobotParams(), TargetParams().radius_m
    k = control.safety_constants(c, rp, r_t)
    rng = np.random.default_rng(31)
    hits = holds = 0
    for n in range(3000):
        K, M = int(rng.integers(1, 8)), int(rng.integers(0, 10))
        prox = [(float(rng.uniform(0.05, 4.0)), float(rng.uniform(-np.pi, np.pi))) for _ in range(K)]
        team = np.zeros((M, 8))
        for j in range(M):  # half of them at a return (noise within the gate), half anywhere
            if j < K and rng.random() < 0.5:
                rho, psi = prox[j]
                team[j, [0, 2]] = rho * np.cos(psi), rho * np.sin(psi)
                team[j, [0, 2]] += rng.normal(0, 0.3, 2)
            else:
                team[j, [0, 2]] = rng.uniform(-8, 8, 2)
            team[j, [1, 3]] = rng.normal(0, 1.5, 2)
        team[:, 4:] = rng.normal(0, 1, (M, 4))
        x_it = np.array([*rng.uniform(-3, 3, 1), *rng.normal(0, 1, 1), *rng.uniform(-3, 3, 1), *rng.normal(0, 1, 1)])
        has_t = n % 3 != 0
        theta = float(rng.uniform(-np.pi, np.pi))
        own_vel, q = rng.normal(0, 1.2, 2), rng.normal(0, 2.0, 2)
        ref = control.safety_acceleration(prox, theta, tuple(own_vel.tolist()), team[:, :4].tolist(),
                                          x_it.tolist() if has_t else None, tuple(q.tolist()), c, rp, r_t)
        ax, ay, hold, hit = kernels.safety(np.array(prox), theta, float(own_vel[0]), float(own_vel[1]), team, x_it,
                                           has_t, float(q[0]), float(q[1]), k)
        assert hit == (ref is not None), n
        if ref is not None:
            hits += 1
            holds += hold
            assert (ax, ay) == pytest.approx(ref[:2], rel=STEP_TOL, abs=STEP_TOL), n
            assert hold == ref[2], n
    print(f"\n[safety kernel] {hits} of 3000 crowds acted on, {holds} holds")
    assert hits > 500 and holds > 20 and 3000 - hits > 100, (hits, holds)  # every branch, and "nothing near"


@pytest.mark.slow
def test_a_hunt_on_the_compiled_path_equals_the_reference_path(monkeypatch):
    sc = Scenario(run=RunParams(duration_s=120.0, seed=4))
    fast = summarize(run(sc))
    for cls in (TeammateBank, TargetFilter):
        orig_init = cls.__init__

        def init_reference(self, *a, _orig=orig_init, **k):
            _orig(self, *a, **k)
            self.compiled = False

        monkeypatch.setattr(cls, "__init__", init_reference)
    orig_brain = Brain.__init__

    def brain_reference(self, *a, **k):
        orig_brain(self, *a, **k)
        self._safety_k = None  # the safety layer's reference (control.safety_acceleration)

    monkeypatch.setattr(Brain, "__init__", brain_reference)
    slow = summarize(run(sc))
    for key in ("encirclement_error", "max_angular_gap_ratio"):
        assert fast[key] == pytest.approx(slow[key], rel=RUN_TOL)
    for key in ("robot_robot_position_m", "robot_target_position_m", "escape_force_n"):
        assert fast["rmse"][key] == pytest.approx(slow["rmse"][key], rel=RUN_TOL)
    np.testing.assert_allclose(
        fast["distance_to_target_m"]["per_robot_mean"], slow["distance_to_target_m"]["per_robot_mean"], rtol=RUN_TOL
    )


def test_hunt_jit_0_selects_the_reference_path_and_says_why():
    code = ("import json; from agent import kernels; "
            "print(json.dumps([kernels.available(), kernels.why_not(), kernels.warm()]))")
    env = {**os.environ, kernels.ENV_JIT: "0"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60, check=True)
    ok, why, took = json.loads(out.stdout)
    assert ok is False and "HUNT_JIT=0" in why and took == 0.0
    # the world's physics step too: it declines, says why, and the Python step runs
    code = ("import json, numpy as np; from world import physics; from agent.params import RobotParams, TargetParams; "
            "got = physics.step_bodies_kernel(np.zeros((1, 8)), np.zeros((1, 2)), np.ones(4), np.zeros(2), 0.05, "
            "RobotParams(), TargetParams()); print(json.dumps([got is None, physics.kernel_why_not(), "
            "physics.prepare_kernel()[0]]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60, check=True)
    declined, why, took = json.loads(out.stdout)
    assert declined and "HUNT_JIT=0" in why and took == 0.0


def test_the_world_side_never_imports_numba():
    """world, protocol and the recorder import agent.estimate (Reception) but must not pay
    for numba's start-up on import (a world loads it when it serves a run: its physics step,
    world.physics.prepare_kernel)."""
    code = "import sys, world.node, tools.recorder, agent.protocol; print('numba' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "False"


def test_a_kernel_numba_cannot_compile_turns_the_kernels_off_and_the_bank_still_runs(monkeypatch):
    from numba.core.errors import TypingError

    def broken(*args):
        raise TypingError("stand-in for a compile failure")

    monkeypatch.setitem(kernels._state, "bank_update_predict_raw", broken)
    monkeypatch.setitem(kernels._state, "ok", True)
    monkeypatch.setitem(kernels._state, "reason", "")
    rng = np.random.default_rng(11)
    jit, ref = random_bank(rng, 4, True), random_bank(np.random.default_rng(0), 4, False)
    ref.x, ref.P = jit.x.copy(), jit.P.copy()
    recs = receptions_for(rng, ref)
    jit._step(1.0, recs, (0.0, 0.0), (0.1, -0.1), None)
    ref._step(1.0, recs, (0.0, 0.0), (0.1, -0.1), None)
    np.testing.assert_array_equal(jit.x, ref.x)  # the reference path ran
    np.testing.assert_array_equal(jit.P, ref.P)
    assert not kernels.available() and "failed to compile" in kernels.why_not()
    assert kernels.warm() == 0.0


def _spy_brain_tick(monkeypatch) -> list:
    """Wrap kernels.brain_tick and kernels.brain_step (which runs brain_tick inside): the list
    gets (status, M, hold, proximity returns) per call of either."""
    calls = []

    def wrap(real):
        def spy(bx, bP, raw, tx, tP, prox, inp, *rest):
            status = real(bx, bP, raw, tx, tP, prox, inp, *rest)
            calls.append((status, len(bx), rest[-1][2] if status == 0 else 0.0, len(prox)))
            return status
        return spy

    monkeypatch.setattr(kernels, "brain_tick", wrap(kernels.brain_tick))
    monkeypatch.setattr(kernels, "brain_step", wrap(kernels.brain_step))
    return calls


@pytest.mark.parametrize("scenario, robots, duration", [("hunt", 8, 25.0), ("cover", 6, 20.0), ("hunt", 32, 4.0)])
def test_the_fused_tick_equals_the_separate_steps(scenario, robots, duration, monkeypatch):
    """Brain.step on the usual tick runs the target predict, the bank, the target update,
    the escape force, the group law and the safety layer as one kernel (kernels.brain_tick).
    At every robot-tick of a run, a copy of the brain with the fused call off steps the same
    Sense: commands, estimates and every filter's state agree to STEP_TOL, and the runs go
    on from the fused brains. The fused call must carry nearly every tick, with the safety
    layer acting on some."""
    import copy

    from tools.scenario_files import load_scenario
    from world.core import World

    sc = load_scenario(scenario, robots=robots, duration=duration)
    world = World(sc)
    brains = {}
    for i in range(robots):
        world.add_robot(i)
        brains[i] = Brain(sc, i)
    calls = _spy_brain_tick(monkeypatch)
    ticks = 0
    for _ in range(sc.run.steps):
        commands, radios = {}, []
        for i, sense in sorted(world.sense().items()):
            ref = copy.deepcopy(brains[i])
            ref._tick_k = None  # the separate steps
            act, _, est = brains[i].step(sense)
            act_r, _, est_r = ref.step(sense)
            ticks += 1
            b, r = brains[i], ref
            assert_close(act.u, act_r.u, STEP_TOL)
            assert_close(act.radio, act_r.radio, STEP_TOL)  # proprioception and the new torques
            assert est.teammates == est_r.teammates
            for got, want in ((est.target, est_r.target), (est.force, est_r.force), (est.rel_pos, est_r.rel_pos)):
                got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
                assert got.shape == want.shape
                np.testing.assert_array_equal(np.isnan(got), np.isnan(want))  # no target yet: NaN
                if got.size and not np.isnan(want).all():
                    assert_close(np.nan_to_num(got), np.nan_to_num(want), STEP_TOL)
            assert_close(b.bank.x, r.bank.x, STEP_TOL)
            assert_close(b.bank.P, r.bank.P, STEP_TOL)
            np.testing.assert_array_equal(b.bank.tau, r.bank.tau)
            np.testing.assert_array_equal(b.bank.last_heard, r.bank.last_heard)
            if r.target.x is not None:
                assert_close(b.target.x, r.target.x, STEP_TOL)
                assert_close(b.target.P, r.target.P, STEP_TOL)
                assert b.target.nis == pytest.approx(r.target.nis, rel=1e-9, abs=STEP_TOL, nan_ok=True)
            assert b._turn_side == r._turn_side
            commands[i] = act.u
            radio = act.broadcast()
            if radio is not None:
                radios.append(radio)
        world.radio(radios)
        world.step(commands)
    ran = [c for c in calls if c[0] == 0]
    near = sum(1 for c in ran if c[3] > 0)
    holds = sum(1 for c in ran if c[2] > 0.0)
    print(f"\n[fused tick] {scenario} {robots}: {len(ran)} of {ticks} robot-ticks fused, "
          f"{near} with returns near, {holds} holds; declined: {len(calls) - len(ran)}")
    assert len(ran) >= 0.85 * ticks
    assert all(c[1] == robots - 1 for c in ran)
    assert near > 0.5 * len(ran)  # the safety layer runs inside the fused call
    if robots == 32:  # and holds bodies apart there: 22 robot-ticks since the spawn keeps
        assert holds >= 10  # bodies apart (session 17; before, overlapping spawns gave > 50)


@pytest.mark.parametrize("scenario, robots, duration, sets", [
    ("hunt", 8, 25.0, ()), ("cover", 6, 20.0, ()), ("hunt", 32, 3.0, ()),
    ("hunt", 6, 20.0, ("control.steering_law=paper",)),
    ("hunt", 6, 20.0, ("control.desired_velocity=integrated", "control.tau2_with_saturated_tau1=false")),
], ids=["hunt8", "cover6", "hunt32", "paper-steering", "integrated"])
def test_the_whole_step_in_one_call_equals_brain_tick_and_its_python_bit_for_bit(scenario, robots, duration, sets,
                                                                                 monkeypatch):
    """kernels.brain_step (own motion, coefficients, brain_tick, desired velocity, torques,
    actuator: Brain._fused) against brain_tick with Brain.step's Python around it (the
    brain's copy with _step_k off), at every robot-tick of a run: the same floats (commands,
    the radio's torques, estimates, filters, desired velocity, turn side, last_info), not
    merely close, so that a run is the same whichever path a tick takes. It must carry
    nearly every tick."""
    import copy

    from tools.scenario_files import load_scenario
    from world.core import World

    sc = load_scenario(scenario, sets, robots=robots, duration=duration)
    world = World(sc)
    brains = {}
    for i in range(robots):
        world.add_robot(i)
        brains[i] = Brain(sc, i)
    ran = [0]
    real = kernels.brain_step

    def count(*args):
        status = real(*args)
        ran[0] += status == 0
        return status

    monkeypatch.setattr(kernels, "brain_step", count)
    ticks = 0
    for _ in range(sc.run.steps):
        commands, radios = {}, []
        for i, sense in sorted(world.sense().items()):
            ref = copy.deepcopy(brains[i])
            ref._step_k = None  # brain_tick and the Python around it
            b = brains[i]
            act, radio, est = b.step(sense)
            act_r, radio_r, est_r = ref.step(sense)
            ticks += 1
            assert (act, radio) == (act_r, radio_r)
            assert (est.teammates, est.rel_pos, est.force) == (est_r.teammates, est_r.rel_pos, est_r.force)
            np.testing.assert_array_equal(est.target, est_r.target)  # NaN before the target is seen
            for got, want in ((b.bank.x, ref.bank.x), (b.bank.P, ref.bank.P), (b.bank.tau, ref.bank.tau),
                              (b.target.x, ref.target.x), (b.target.P, ref.target.P), (b.F_hat, ref.F_hat)):
                np.testing.assert_array_equal(got, want)
            assert (b.q_d_d, b._turn_side, b.last_info, b.nonfinite_commands) == \
                (ref.q_d_d, ref._turn_side, ref.last_info, ref.nonfinite_commands)
            commands[i] = act.u
            radios.append(radio)
        world.radio(radios)
        world.step(commands)
    print(f"\n[brain_step] {scenario} {robots} {sets}: {ran[0]} of {ticks} robot-ticks in one call")
    assert ran[0] >= 0.85 * ticks


def _brains_after(sc, ticks: int, bank_compiled: bool = True, target_compiled: bool = True):
    """World and brains of `sc` after `ticks` in-process ticks, and the next senses; with a
    path off, the brains run its reference (and no fused tick) from the start."""
    from world.core import World

    world = World(sc)
    brains = {i: Brain(sc, i) for i in range(sc.run.robots)}
    for i, b in brains.items():
        world.add_robot(i)
        b.bank.compiled, b.target.compiled = bank_compiled, target_compiled
        if not (bank_compiled and target_compiled):
            b._tick_k = None
    for _ in range(ticks):
        commands, radios = {}, []
        for i, sense in sorted(world.sense().items()):
            act, _, _ = brains[i].step(sense)
            commands[i] = act.u
            radios.append(act.broadcast())
        world.radio([r for r in radios if r is not None])
        world.step(commands)
    return brains, world.sense()


@pytest.mark.parametrize("poison, status", [("teammate at range 0", 1), ("target covariance not PD", 2),
                                            ("safety layer not finite", 3)])
def test_a_tick_the_fused_kernel_declines_runs_the_separate_steps(poison, status, monkeypatch):
    """When the fused kernel declines (the bank's or the target's innovation covariance
    cannot be factored, or the safety layer's acceleration is not finite), nothing it
    computed is kept and the separate steps run: the same outcome as a brain without the
    fused call (the separate kernels decline too, and the numpy reference paths run, exactly
    as before the fused call existed)."""
    import copy
    import dataclasses

    sc = Scenario(run=RunParams(duration_s=5.0, robots=4, seed=2))
    brains, senses = _brains_after(sc, 40)
    calls = _spy_brain_tick(monkeypatch)
    b, sense = brains[0], senses[0]
    if status == 1:
        b.bank.x[1, 0] = b.bank.x[1, 2] = 0.0
    elif status == 2:
        b.target.P = -np.eye(4)
    else:  # a return 1 m off and a teammate's velocity infinite: the group law is not finite
        assert sc.control.safety
        sense = dataclasses.replace(sense, proximity=((1.0, 0.3),))
        b.bank.x[1, 1] = np.inf
    ref = copy.deepcopy(b)
    ref._tick_k = None
    got = outcome(lambda: b.step(sense), lambda: (b.bank.x, b.bank.P, b.target.x, b.target.P))
    want = outcome(lambda: ref.step(sense), lambda: (ref.bank.x, ref.bank.P, ref.target.x, ref.target.P))
    assert [c[0] for c in calls] == [status]
    assert_same_outcome(got, want)


@pytest.mark.parametrize("bank_compiled", [False, True])
def test_a_copied_brain_steps_as_the_original_on_the_reference_paths(bank_compiled):
    """copy.deepcopy of a Brain (the tests above compare against copies) keeps the numpy
    reference paths' buffers working: their views into one flat buffer must look into the
    copy's own (a plain copy kept views of stale arrays: the copy's target update used the
    residual of the tick before the copy)."""
    import copy

    sc = Scenario(run=RunParams(duration_s=5.0, robots=4, seed=2))
    brains, senses = _brains_after(sc, 40, bank_compiled=bank_compiled, target_compiled=False)
    b = brains[0]
    twin = copy.deepcopy(b)
    act, _, est = b.step(senses[0])
    act_t, _, est_t = twin.step(senses[0])
    assert act == act_t and est == est_t
    for got, want in ((twin.bank.x, b.bank.x), (twin.bank.P, b.bank.P), (twin.target.x, b.target.x),
                      (twin.target.P, b.target.P)):
        np.testing.assert_array_equal(got, want)
