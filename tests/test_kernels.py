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


def test_the_world_side_never_imports_numba():
    """world, protocol and the recorder import agent.estimate (Reception) but must not pay
    for numba's start-up."""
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
