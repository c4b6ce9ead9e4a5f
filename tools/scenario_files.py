"""Scenario files: the built-ins shipped in tools/scenarios/*.toml, user files, overrides.

Order of precedence (later wins): the file, then each `--set table.key=value` in order, then
the CLI flags `--robots` (run.robots), `--duration` (run.duration_s), `--seed` (run.seed).

The built-in files are rendered from agent.params (every key at its default, plus the few
differences in BUILTIN_SPECS), so they cannot drift from the dataclasses unnoticed: a test
compares each file with `render_builtin`, and `python -m tools.scenario_files --write`
rewrites them after agent/params.py changed.
"""

from __future__ import annotations

import argparse
import ast
import importlib.resources
import inspect
import io
import json
import os
import re
import sys
import tokenize
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import agent.params
from agent.params import TABLES, Scenario
from agent.scenario import (
    ScenarioError,
    apply_overrides,
    load_toml_file,
    scenario_from_dict,
    scenario_to_dict,
)

BUILTINS = ("follow", "hunt", "cover", "crash")

# name -> (one-line description, differences from Scenario() in dict form, extra notes)
BUILTIN_SPECS: dict[str, tuple[str, dict, dict[str, str]]] = {
    "follow": (
        "one robot follows and pushes the escaping target (Fig 8)",
        {
            "run": {"mode": "follow", "robots": 1},
            "initial": {"robots": [[-15.0, 0.0, 0.0, 0.0, 0.0]]},
        },
        {},
    ),
    "hunt": (
        "four robots hunt and encircle the escaping target (Figs 9-16)",
        {"run": {"mode": "hunt", "robots": 4}, "initial": {"robots": []}},
        {"initial.robots": "empty: every robot starts by the seeded spawn rule"},
    ),
    "cover": (
        "four robots follow and cover the target, R_R = 0.7 * 5 sqrt 2 (Figs 17-18)",
        {
            "run": {"mode": "cover", "robots": 4},
            "initial": {"robots": [[-14.0, 3.0, 120.0, 0.0, 0.0]]},
        },
        {"initial.robots": "robot 0 starts at body angle 120 deg, the others by the spawn rule"},
    ),
    "crash": (
        "two robots driven head-on at 3 m/s with the safety layer off: one contact (issue 14)",
        {
            "run": {"mode": "follow", "robots": 2, "duration_s": 20.0, "window_s": [10.0, 20.0]},
            "control": {"safety": False},
            "initial": {
                "target": [0.0, 0.0, 40.0, 0.0],
                "robots": [[-4.0, 0.0, 0.0, 3.0, 0.0], [4.0, 0.0, 180.0, 3.0, 0.0]],
            },
        },
        {
            "initial.robots": "head-on 8 m apart (centres) at 3 m/s each: too close to stop (1 m/s^2) or swerve",
            "control.safety": "off (the crash is too close to avoid anyway: with it on they still touch)",
        },
    ),
}

# Comments with the paper symbol and unit for the keys of Table 1 and a few others; every key
# not listed here is commented with its agent/params.py comment, verbatim.
COMMENTS = {
    "run.robots": "N, number of robots at t = 0",
    "run.duration_s": "simulated time, s",
    "run.dt_s": "dt, discretisation step, s (Table 1)",
    "run.seed": "seed of all randomness (numpy SeedSequence), >= 0",
    "run.window_s": "evaluation window of the metrics [start, end], s",
    "robot.m": "m, robot mass, kg (Table 1)",
    "robot.d": "d, centre to axle distance, m (Table 1; L = 2d)",
    "robot.I": 'I, yaw inertia, kg m^2; "none" -> slender bar m L^2 / 12 (ours: not in Table 1)',
    "robot.tau1_max": "tau1_max, steering actuator limit, N m (tau1 = Phi dot) (Table 1)",
    "robot.tau2_max": "tau2_max, driving actuator limit, N m (tau2 = F1) (Table 1)",
    "robot.rho": "rho, actuator filter time constant, s (Eq 38, Table 1)",
    "robot.steer_limit": "Phi limit, rad: -pi/2 <= Phi <= pi/2 (Section 2)",
    "target.m_t": "m_t, target mass, kg (Table 1)",
    "target.c_t": "c_t, target damping, N s/m (Table 1)",
    "target.k_t": "k_t, escape force gain, N m (Eq 40, Table 1)",
    "target.sigma_t": "sigma_t, white force noise on the target, N sqrt(s) (Table 1)",
    "control.kp": "k_p, robot-robot spring, 1/s^2 (Eq 100, Table 1)",
    "control.kd": "k_d, robot-robot damping, 1/s (Eq 100, Table 1)",
    "control.kp_t_far": "k_p1^t, robot-target spring at long distances, 1/s^2 (Eq 103, Table 1)",
    "control.kd_t_far": "k_d1^t, robot-target damping at long distances, 1/s (Eq 103, Table 1)",
    "control.kp_t_near": "k_p2^t, robot-target spring at small distances, 1/s^2 (Eq 103, Table 1)",
    "control.kd_t_near": "k_d2^t, robot-target damping at small distances, 1/s (Eq 103, Table 1)",
    "control.delta": "delta, gain switching distance, m (Eq 101, Table 1)",
    "control.a": "a, gain switching rate, 1/sqrt(m) (Eq 102, Table 1)",
    "control.k_phi": "k_Phi, steering loop gain, 1/s (Eq 35, Table 1)",
    "control.R_t": "R_t, robot-target equilibrium distance, m (Table 1)",
    "control.R_R": 'R_R, robot-robot equilibrium distance, m (Table 1); "none" -> derived'
    " from mode, spacing and N (cover_factor, hunt_slack)",
    "sensors.p0": "p_0 of the RSS model p0 + alpha ln R, dB (Eq 43, Table 1)",
    "sensors.alpha": "alpha = 5 / ln 10, dB (Eq 43, Table 1)",
    "sensors.sigma_p": "sigma_p, RSS noise, dB (Table 1)",
    "sensors.sigma_psi": "sigma_Psi, radio bearing noise, rad (Eq 44, Table 1)",
    "sensors.sigma_theta": "sigma_theta, payload body-angle noise, rad (Eq 53, Table 1)",
    "sensors.sigma_v": "sigma_v, payload speed noise, m/s (Eq 53, Table 1)",
    "sensors.sigma_phi": "sigma_Phi, payload steering-angle noise, rad (Eq 53, Table 1)",
    "sensors.sigma_tau": 'nu_tau, payload torque noise, N m (Eq 68; ours: paper says "small")',
    "sensors.sigma_R": "sigma_R, camera range noise, m (Eq 73, Table 1)",
    "sensors.sigma_psi_cam": "sigma_Psi, camera bearing noise, rad (Eq 73, Table 1)",
    "sensors.sigma_tracer_x": "sigma_x, tracer noise, m (Eq 77, Table 1)",
    "sensors.sigma_tracer_y": "sigma_y, tracer noise, m (Eq 77, Table 1)",
    "radio.loss": "p_loss, probability that a packet (sender -> receiver) is lost, in [0, 1] (ours: faults)",
    "radio.delay_ticks": "D, extra delivery delay, ticks of dt: delivered with sense_{k+1+D} (ours: faults)",
    "radio.max_range_m": 'R_max, m: lost beyond this sender distance; "none" -> unlimited (ours: faults)',
    "radio.partitions": "each [t0 s, t1 s, [side A robot ids], [side B robot ids]] (ours: faults)",
    "initial.target": "target [x m, x_dot m/s, y m, y_dot m/s]",
    "initial.robots": "each robot [x m, y m, theta deg, v m/s, Phi deg]",
    "initial.spawn_center": "spawn rule: centre of the box [x, y], m",
    "initial.spawn_half_extent": "spawn rule: half extent of the uniform box [x, y], m",
    "initial.spawn_heading_spread_deg": "spawn rule: heading ~ U(-spread, spread) towards +x, deg",
    "initial.spawn_min_separation": "spawn rule: minimum distance between spawned robots, m",
    "schedule.events": 'each event [t s, "join" | "leave", robot index]',
}
VALUE_COLUMN = 30  # comments start after this many characters


# ------------------------------------------------------------------------------- rendering


def params_comments() -> dict[str, tuple[list[str], str]]:
    """ "table.key" -> (comment lines above the field, trailing comment) from agent/params.py."""
    source = inspect.getsource(agent.params)
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            text = tok.string.lstrip("#").split("# noqa")[0].strip()
            comments[tok.start[0]] = text
    tables = {cls.__name__: table for table, cls in TABLES.items()}
    out: dict[str, tuple[list[str], str]] = {}
    for node in ast.parse(source).body:
        if not (isinstance(node, ast.ClassDef) and node.name in tables):
            continue
        previous_end = node.body[0].end_lineno if node.body else node.lineno
        for item in node.body:
            if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
                above = [
                    comments[n]
                    for n in range(previous_end + 1, item.lineno)
                    if n in comments and comments[n]
                ]
                trailing = comments.get(item.end_lineno, "")
                out[f"{tables[node.name]}.{item.target.id}"] = (above, trailing)
            previous_end = item.end_lineno
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string for the plain text used here
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def _toml_comment(text: str) -> str:
    """A params.py comment in TOML words: None -> "none", True/False -> true/false."""
    for python, toml in (("None", '"none"'), ("True", "true"), ("False", "false")):
        text = re.sub(rf"\b{python}\b", toml, text)
    return text


def render_builtin(name: str) -> str:
    """The text of tools/scenarios/NAME.toml: every table and key of agent.params, commented."""
    if name not in BUILTIN_SPECS:
        raise ScenarioError(
            f"unknown built-in scenario {name!r} (built-ins: {', '.join(BUILTINS)})"
        )
    description, differences, notes = BUILTIN_SPECS[name]
    d = scenario_to_dict(Scenario(name=name))
    for table, values in differences.items():
        d[table].update(values)
    comments = params_comments()
    lines = [
        f'# Built-in scenario "{name}": {description}.',
        "# Every key is written out at its default (agent/params.py); copy this file, edit it",
        "# and run `hunt sim my.toml`, or change single values with `--set table.key=value`.",
        '# Optional keys take "none" (or "auto") for their derived default.',
        "# Generated by `python -m tools.scenario_files --write` from agent/params.py.",
    ]
    for table in TABLES:
        lines += ["", f"[{table}]"]
        for key, value in d[table].items():
            dotted = f"{table}.{key}"
            above, trailing = comments.get(dotted, ([], ""))
            lines += [f"# {_toml_comment(text)}" for text in above]
            parts = [notes.get(dotted), COMMENTS.get(dotted) or _toml_comment(trailing)]
            comment = "; ".join(p for p in parts if p) or key.replace("_", " ")
            lines.append(f"{f'{key} = {_toml_value(value)}':<{VALUE_COLUMN - 1}} # {comment}")
    return "\n".join(lines) + "\n"


def builtin_path(name: str) -> Path:
    """Where the built-in file lives in the source tree (for --write)."""
    return Path(__file__).resolve().parent / "scenarios" / f"{name}.toml"


def builtin_text(name: str) -> str:
    """The TOML text of built-in scenario `name` (one of BUILTINS)."""
    if name not in BUILTINS:
        raise ScenarioError(
            f"unknown built-in scenario {name!r} (built-ins: {', '.join(BUILTINS)})"
        )
    return (
        importlib.resources.files("tools")
        .joinpath("scenarios", f"{name}.toml")
        .read_text(encoding="utf-8")
    )


def _read(name_or_path: str) -> tuple[dict, str]:
    """(parsed TOML, scenario name) of a built-in name or a path to a .toml file."""
    if name_or_path in BUILTINS:
        try:
            return tomllib.loads(builtin_text(name_or_path)), name_or_path
        except tomllib.TOMLDecodeError as e:  # a packaging bug, still reported on one line
            raise ScenarioError(
                f"built-in scenario {name_or_path!r}: TOML syntax error: {e}"
            ) from None
    path = Path(name_or_path)
    looks_like_path = path.suffix == ".toml" or os.sep in name_or_path or "/" in name_or_path
    if not looks_like_path and not path.exists():
        raise ScenarioError(
            f"unknown scenario {name_or_path!r} (built-ins: {', '.join(BUILTINS)};"
            " or give a path to a .toml file)"
        )
    return load_toml_file(path), path.stem


def load_scenario(
    name_or_path: str,
    sets: Sequence[str] = (),
    robots: int | None = None,
    duration: float | None = None,
    seed: int | None = None,
) -> Scenario:
    """The validated Scenario of a built-in name or .toml path, with overrides applied.

    Scenario.name is the built-in name or the file stem (a top-level `name = "..."` in the
    file wins). Raises ScenarioError naming the file, key or value that is wrong.
    """
    d, name = _read(name_or_path)
    d = apply_overrides(d, list(sets))
    flags = {"robots": robots, "duration_s": duration, "seed": seed}
    run = d.setdefault("run", {})
    if not isinstance(run, dict):
        raise ScenarioError(f"[run] must be a table of key = value, got {type(run).__name__}")
    for key, value in flags.items():
        if value is not None:
            run[key] = value
    sc = scenario_from_dict(d, name=name)
    check_initial_bodies(sc)
    return sc


def check_initial_bodies(sc: Scenario) -> None:
    """With a contact response (contact.response = "stop"), no two footprints of
    [initial].robots and the target's disc may overlap at t = 0: the response stops bodies
    where they first touch, and a pair that starts inside each other has no such pose (the
    world leaves it to pass through). Raises ScenarioError naming the pair and the depth.
    The spawn rule never overlaps (world.core.World.spawn_state); this is for listed poses."""
    if sc.contact.response == "none":
        return
    import math

    from world import collide

    hl, hw, r = sc.robot.d, 0.5 * sc.robot.width_m, sc.target.radius_m
    ini = sc.initial
    bodies = [(f"initial.robots[{i}]", (p[0], p[1], math.radians(p[2]))) for i, p in enumerate(ini.robots)]
    target = ("the target", (ini.target[0], ini.target[2], None))
    for n, (name_a, pa) in enumerate(bodies):
        for name_b, pb in [target, *bodies[:n]]:
            gap = collide.signed_distance(pa, pb, hl, hw, r)
            if gap < 0.0:
                raise ScenarioError(
                    f"{name_a} at ({pa[0]:g}, {pa[1]:g}) overlaps {name_b} by {-gap:.3g} m at t = 0: the "
                    f"contact response (contact.response = \"{sc.contact.response}\") cannot part bodies "
                    "that start inside each other; move them apart (a car is "
                    f"{2 * hl:g} x {2 * hw:g} m, the target a disc of radius {r:g} m), or set "
                    "contact.response = \"none\"")


def _main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tools.scenario_files",
        description="Check (default) or rewrite tools/scenarios/*.toml from agent/params.py.",
    )
    parser.add_argument("--write", action="store_true", help="rewrite the files (default: check)")
    args = parser.parse_args(argv)
    stale = []
    for name in BUILTINS:
        path, text = builtin_path(name), render_builtin(name)
        if args.write:
            path.write_text(text, encoding="utf-8")
            print(f"wrote {path}")
        elif not path.exists() or path.read_text(encoding="utf-8") != text:
            stale.append(str(path))
    if stale:
        print(f"stale (run with --write): {', '.join(stale)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(_main())
