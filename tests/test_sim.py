"""The whole in-process system (tools.sim.run): determinism, the paper's claims, layering.

The hunt/cover sweeps take ~5 s a run; they are marked `slow` but run by default
(pyproject does not deselect `slow`; use -m 'not slow' for a quick pass).
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from agent import model
from agent.brain import Brain
from agent.params import ControlParams, InitialParams, RobotParams, RunParams, Scenario, TargetParams
from tools.metrics import summarize
from tools.sim import run
from world.core import World
from world.physics import joint_derivative, step_bodies

ROOT = Path(__file__).resolve().parents[1]

# --------------------------------------------------------------------------- tolerances
FOLLOW_DISTANCE_TOL_M = 0.1  # mean robot-target distance over 60-110 s vs R_t
FOLLOW_SPEED_RTOL = 0.15  # final target speed vs k_t / (c_t R_t)
HUNT_DISTANCE_TOL_M = 0.5  # every per-robot mean distance vs R_t
COVER_DISTANCE_TOL_M = 0.3
ENCIRCLEMENT_MAX = 0.1  # RMS of d_it / R_t - 1
MIN_ROBOT_DISTANCE_M = 2.0  # L = 2 d: robots never overlap
TARGET_RMSE_MAX_M = 0.1  # robot-target position estimate, t >= 10 s
TAU1_SATURATED_MAX = 0.05  # fraction of window steps with |u1| >= tau1_max
REVERSING_MAX = 0.05  # fraction of window robot-steps with v < -0.05 m/s

PHYSICS_TOL = 1e-12  # world.physics (floats) vs agent.model / joint_derivative (arrays)

DETERMINISM_DURATION_S = 30.0
ARRAY_FIELDS = ("t", "robots", "target", "u", "tau", "force", "est_rel", "est_target", "est_force")


def hunt_scenario(seed: int, duration_s: float = 120.0) -> Scenario:
    return Scenario(name="hunt", run=RunParams(mode="hunt", robots=4, seed=seed, duration_s=duration_s))


def cover_scenario(seed: int) -> Scenario:
    return Scenario(
        name="cover",
        run=RunParams(mode="cover", robots=4, seed=seed),
        initial=InitialParams(robots=((-14.0, 3.0, 120.0, 0.0, 0.0),)),
    )


def follow_scenario(seed: int = 1) -> Scenario:
    return Scenario(
        name="follow",
        run=RunParams(mode="follow", robots=1, seed=seed),
        initial=InitialParams(robots=((-15.0, 0.0, 0.0, 0.0, 0.0),)),
    )


# --------------------------------------------------------------------------- determinism


def test_same_seed_same_log_different_seed_different_log():
    sc = hunt_scenario(seed=3, duration_s=DETERMINISM_DURATION_S)
    a, b = run(sc), run(sc)
    for name in ARRAY_FIELDS:
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert a.membership == b.membership
    c = run(dataclasses.replace(sc, run=dataclasses.replace(sc.run, seed=4)))
    differs = [n for n in ARRAY_FIELDS if not np.array_equal(getattr(a, n), getattr(c, n), equal_nan=True)]
    assert set(differs) >= {"robots", "target", "u", "est_rel", "est_target"}, differs


# --------------------------------------------------------------------------- following


def test_single_robot_following_settles_where_theory_says():
    sc = follow_scenario()
    log = run(sc)
    s = summarize(log)
    R_t = sc.control.R_t
    assert abs(s["distance_to_target_m"]["mean"] - R_t) < FOLLOW_DISTANCE_TOL_M, s["distance_to_target_m"]
    tp: TargetParams = sc.target
    v_theory = tp.k_t / (tp.c_t * R_t)  # F_t = 1 / R_t pushes against damping c_t: 0.2 m/s
    v_final = s["target_speed_final_mps"]
    assert abs(v_final - v_theory) < FOLLOW_SPEED_RTOL * v_theory, v_final


# --------------------------------------------------------------------------- hunting, covering


def check_group(s: dict, R_t: float, distance_tol: float) -> None:
    per_robot = s["distance_to_target_m"]["per_robot_mean"]
    assert len(per_robot) == 4 and all(d is not None for d in per_robot), per_robot
    assert all(abs(d - R_t) < distance_tol for d in per_robot), per_robot
    assert s["encirclement_error"] < ENCIRCLEMENT_MAX, s["encirclement_error"]
    assert s["min_robot_distance_m"] > MIN_ROBOT_DISTANCE_M, s["min_robot_distance_m"]
    assert s["rmse"]["robot_target_position_m"] < TARGET_RMSE_MAX_M, s["rmse"]
    assert s["tau1_saturated_fraction"]["window"] < TAU1_SATURATED_MAX, s["tau1_saturated_fraction"]
    assert s["reversing_fraction_window"] < REVERSING_MAX, s["reversing_fraction_window"]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_hunting_encircles_the_target(seed):
    sc = hunt_scenario(seed)
    check_group(summarize(run(sc)), sc.control.R_t, HUNT_DISTANCE_TOL_M)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_covering_encircles_the_target(seed):
    sc = cover_scenario(seed)
    check_group(summarize(run(sc)), sc.control.R_t, COVER_DISTANCE_TOL_M)


def test_scenario_defaults_used_above():
    """The sweeps rely on these defaults (Table 1 and the interpretation ledger)."""
    c = ControlParams()
    assert (c.R_t, c.robot_spring, c.steering_law) == (5.0, "one_sided", "smooth")
    assert Scenario().run.window_s == (60.0, 110.0)


# --------------------------------------------------------------------------- one copy of the physics


def test_world_step_bodies_is_rk4_of_the_agent_model():
    """world.physics.step_bodies = model.rk4_step (+ steering stop, clip) for the robots and
    RK4 of joint_derivative for the target (STYLE.md 2)."""
    rng = np.random.default_rng(2)
    rp, tp = RobotParams(), TargetParams()
    dt = 0.05
    for _ in range(200):
        n = int(rng.integers(1, 6))
        R = np.zeros((n, 8))
        R[:, 0] = rng.uniform(-20, -3, n)
        R[:, 2] = rng.uniform(-10, 10, n)
        R[:, 4] = rng.uniform(-np.pi, np.pi, n)
        R[:, 6] = rng.uniform(-3, 3, n)
        R[:, 7] = rng.uniform(-1.6, 1.6, n)
        R[:, 7][rng.random(n) < 0.3] = rp.steer_limit  # resting on the stop
        R = model.project_to_constraints(R, rp)
        T = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-1, 1)])
        tau = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-5, 5, n)])
        noise = rng.normal(size=2)
        R1, T1 = step_bodies(R, T, tau, noise, dt, rp, tp)
        tau_s = model.steering_stop_tau(R, tau, rp)
        ref = model.clip_steering(model.rk4_step(R, tau_s, dt, rp), rp)
        np.testing.assert_allclose(R1, ref, rtol=PHYSICS_TOL, atol=PHYSICS_TOL)
        k1r, k1t = joint_derivative(R, T, tau_s, noise, rp, tp)
        k2r, k2t = joint_derivative(R + dt / 2 * k1r, T + dt / 2 * k1t, tau_s, noise, rp, tp)
        k3r, k3t = joint_derivative(R + dt / 2 * k2r, T + dt / 2 * k2t, tau_s, noise, rp, tp)
        _, k4t = joint_derivative(R + dt * k3r, T + dt * k3t, tau_s, noise, rp, tp)
        T_ref = T + dt / 6 * (k1t + 2 * k2t + 2 * k3t + k4t)
        np.testing.assert_allclose(T1, T_ref, rtol=PHYSICS_TOL, atol=PHYSICS_TOL)


def _random_bodies(rng, n, rp):
    R = rng.normal(0.0, 4.0, (n, 8))
    R[:, 7] = rng.uniform(-1.6, 1.6, n)
    R[:, 7][rng.random(n) < 0.3] = rp.steer_limit * rng.choice([-1.0, 1.0])  # on a stop
    return R, rng.normal(0.0, 2.0, (n, 2)), rng.normal(0.0, 4.0, 4), rng.normal(size=2)


def test_the_compiled_physics_step_gives_the_same_floats_as_the_python_one():
    """world.physics.step_bodies_kernel (world._physics_jit) = _step_bodies_lists exactly: the
    cars' RK4 with the steering stop on tau1, the target's RK4 and its escape force, for 0 to
    40 cars, cars pushing into the stop either way, a car on the target (NaN force) and an
    infinite angle (NaN, as numpy's cos gives). It fails on any reordered operation."""
    from world import physics

    assert physics.kernel_why_not() == "", physics.kernel_why_not()
    rng = np.random.default_rng(15)
    rp, tp, dt = RobotParams(), TargetParams(), 0.05
    for trial in range(400):
        n = int(rng.integers(0, 41))
        R, tau, T, w = _random_bodies(rng, n, rp)
        if n and trial % 40 == 1:
            R[0, 0], R[0, 2] = T[0], T[2]
        if n and trial % 40 == 2:
            R[-1, 4] = np.inf
        got = physics.step_bodies_kernel(R, tau, T, w, dt, rp, tp)
        with np.errstate(invalid="ignore"):
            r_ref, t_ref = physics._step_bodies_lists(R.tolist(), T.tolist(), tau.tolist(), w.tolist(), dt, rp, tp)
        assert got[0].shape == (n, 8)
        assert got[0].tolist() == r_ref or np.array_equal(got[0], np.array(r_ref).reshape(n, 8), equal_nan=True), trial
        assert got[1].tolist() == t_ref or np.array_equal(got[1], np.array(t_ref), equal_nan=True), trial


def test_a_run_with_the_compiled_physics_step_equals_one_with_the_python_step(monkeypatch):
    """The whole in-process hunt (12 robots, 20 s: contacts' and sensors' inputs included) is
    the same array for array whichever physics step the world takes."""
    from tools.scenario_files import load_scenario
    from world import core

    sc = load_scenario("hunt", robots=12, duration=20.0, seed=3)
    fast = run(sc)
    monkeypatch.setattr(core, "step_bodies_kernel", lambda *a, **k: None)
    slow = run(sc)
    for name in ARRAY_FIELDS:
        assert np.array_equal(getattr(fast, name), getattr(slow, name), equal_nan=True), name


def test_a_physics_kernel_numba_cannot_compile_turns_it_off_and_the_world_still_steps(monkeypatch):
    """A compile failure (numba's error) is not a failed tick: the kernel declines from then on,
    says why, and World.step takes the Python step (the same run)."""
    from numba.core.errors import TypingError

    from world import physics

    def broken(*args):
        raise TypingError("stand-in for a compile failure")

    sc = hunt_scenario(seed=4, duration_s=2.0)
    ref = run(sc)
    physics._kernel()
    monkeypatch.setitem(physics._JIT, "fn", broken)
    got = run(sc)
    assert "failed to compile" in physics.kernel_why_not()
    assert physics.prepare_kernel() == (0.0, False)
    for name in ARRAY_FIELDS:
        assert np.array_equal(getattr(got, name), getattr(ref, name), equal_nan=True), name


def test_broadcast_torque_is_the_torque_the_world_applies():
    """Radio.tau (what teammates predict with, Eq 71) equals the world's applied torque."""
    sc = hunt_scenario(seed=2, duration_s=20.0)
    world = World(sc)
    brains = {}
    for i in range(4):
        world.add_robot(i)
        brains[i] = Brain(sc, i)
    for _ in range(sc.run.steps):
        senses = world.sense()
        commands, radios = {}, []
        for i, b in brains.items():
            act, radio, _ = b.step(senses[i])
            commands[i] = act.u
            radios.append(radio)
        world.radio(radios)
        world.step(commands)
        for r in radios:
            assert r.tau == tuple(world.tau[r.robot].tolist())
            np.testing.assert_array_equal(
                world.tau[r.robot],
                model.actuator_step(
                    np.asarray(senses[r.robot].tau_prev), np.asarray(senses[r.robot].u_prev), np.asarray(commands[r.robot]), sc.run.dt_s, sc.robot
                ),
            )


# --------------------------------------------------------------------------- layering


def imported_modules(path: Path) -> list[tuple[str, tuple[str, ...]]]:
    """(module, names) for every import statement anywhere in the file (names: from-imports)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.extend((a.name, ()) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import: resolve against the package
                pkg = path.parent.name
                mod = pkg + ("." + node.module if node.module else "")
            else:
                mod = node.module or ""
            names = tuple(a.name for a in node.names)
            out.append((mod, names))
            # `from agent import model` imports the module agent.model
            out.extend((f"{mod}.{n}", ()) for n in names if mod in ("agent", "world", "tools"))
    return out


def top(module: str) -> str:
    return module.split(".")[0]


ZENOH_SHELLS = {"node.py", "transport.py"}  # the process shells and their session settings


def test_agent_never_imports_world_or_tools_and_zenoh_only_in_node():
    files = sorted((ROOT / "agent").glob("*.py"))
    assert files
    violations = []
    for f in files:
        for mod, _ in imported_modules(f):
            if top(mod) in ("world", "tools"):
                violations.append((f.name, mod))
            if top(mod) == "zenoh" and f.name not in ZENOH_SHELLS:
                violations.append((f.name, mod))
    assert violations == []


# world may take from agent: the car (one copy of the physics), the parameters, the protocol
# and the Reception types of the radio medium; nothing else (no controller, no filters).
# Its process shell (world/node.py) also uses the scenario codec and the session settings.
ALLOWED_FROM_AGENT = {"agent.model", "agent.params", "agent.protocol", "agent.estimate"}
RECEPTION_NAMES = {"Reception", "Receptions", "NO_RECEPTIONS", "RECEPTION_FIELDS"}
ALLOWED_IN_SHELL = {"agent.scenario", "agent.transport"}
# and the compiled physics step follows the robots' kernel switch (HUNT_JIT), nothing else of it
ALLOWED_SWITCH = ("physics.py", "agent.kernels", ("switched_off",))


def test_world_uses_only_the_model_params_protocol_and_reception_from_agent():
    files = sorted((ROOT / "world").glob("*.py"))
    assert files
    violations = []
    for f in files:
        for mod, names in imported_modules(f):
            if top(mod) == "tools":
                violations.append((f.name, mod))
            if top(mod) != "agent" or mod == "agent":  # `from agent import x`: checked as agent.x
                continue
            if (f.name, mod, tuple(names)) == ALLOWED_SWITCH:
                continue
            if mod not in ALLOWED_FROM_AGENT and not (f.name == "node.py" and mod in ALLOWED_IN_SHELL):
                violations.append((f.name, mod))
            elif mod == "agent.estimate" and not set(names) <= RECEPTION_NAMES:
                violations.append((f.name, mod, names))
    assert violations == []
