"""Scenario dicts (parsed TOML tables) <-> the frozen `Scenario` of agent.params, validated.

The boundary where a scenario enters the program: every value a user wrote is checked here,
by type (against the dataclass annotations) and by meaning (dt > 0, known modes, ...), and
a wrong one raises `ScenarioError` with a one-line message naming the key and the value.
Pure functions; the only I/O is `load_toml_file`.

Dict form: {"name": str (optional), table: {key: value}} with tables and keys as in
agent.params.TABLES. Tuples are lists, `None` is the string "none" (TOML has no null).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

from agent.params import MODES, TABLES, Scenario

NONE_WORDS = ("none", "auto")  # strings read as None for `X | None` fields
SPACINGS = ("fixed", "by_count")
ROBOT_SPRINGS = ("one_sided", "two_sided")
DESIRED_VELOCITIES = ("own_plus_accel", "integrated")
STEERING_LAWS = ("smooth", "paper")
EVENTS = ("join", "leave")
CONTACT_RESPONSES = ("stop", "none")


class ScenarioError(ValueError):
    """A scenario file, dict or override is wrong. The message is one line naming the culprit."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


# ---------------------------------------------------------------------------------- typing


class _TypeMismatchError(ScenarioError):
    """Wrong type (as opposed to a wrong value of the right type): unions try the next type."""


def _show(value: Any) -> str:
    """`value` for an error message: its type and a short repr."""
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{type(value).__name__} {text}"


def _type_name(tp: Any) -> str:
    if tp is type(None):
        return "none"
    if isinstance(tp, type) and not typing.get_args(tp):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """`value` converted to annotation `tp` (lists -> tuples, int -> float), else ScenarioError."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if type(None) in args and (
            value is None or (isinstance(value, str) and value.lower() in NONE_WORDS)
        ):
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arg, where)
            except _TypeMismatchError:
                continue
        words = " or ".join(_type_name(a) for a in args if a is not type(None))
        if type(None) in args:
            words += ' or "none"'
        raise _TypeMismatchError(f"{where} must be {words}, got {_show(value)}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise _TypeMismatchError(f"{where} must be a list, got {_show(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise _TypeMismatchError(
                f"{where} must be a list of {len(args)} elements"
                f" ({', '.join(_type_name(a) for a in args)}), got {len(value)}: {list(value)!r}"
            )
        pairs = enumerate(zip(value, args, strict=True))
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in pairs)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _TypeMismatchError(f"{where} must be a float, got {_show(value)}")
        try:
            f = float(value)
        except OverflowError:  # an int beyond the float range
            raise ScenarioError(f"{where} must be finite, got {_show(value)}") from None
        if not math.isfinite(f):
            raise ScenarioError(f"{where} must be finite, got {value!r}")
        return f
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _TypeMismatchError(f"{where} must be an integer, got {_show(value)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise _TypeMismatchError(f"{where} must be true or false, got {_show(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise _TypeMismatchError(f"{where} must be a string, got {_show(value)}")
        return value
    raise TypeError(f"{where}: unsupported annotation {tp!r} in agent.params")  # a bug, not input


def _unknown(kind: str, name: str, known: list[str]) -> ScenarioError:
    close = difflib.get_close_matches(name.split(".")[-1], known, n=1)
    hint = f"did you mean '{close[0]}'? " if close else ""
    return ScenarioError(f"unknown {kind} '{name}' ({hint}known: {', '.join(known)})")


# --------------------------------------------------------------------------------- meaning


# Range rules on single scalar keys "table.key" (None values of optional keys are skipped).
# Every key with a word "sigma" (sigma_p, target_sigma_t, ...) must also be >= 0. The rules
# are data so that a test can check that each names a field of agent.params (a renamed field
# must not go unchecked silently).
POSITIVE = (
    "run.dt_s", "run.duration_s",
    "robot.m", "robot.d", "robot.I", "robot.tau1_max", "robot.tau2_max", "robot.rho",
    "robot.steer_limit", "robot.width_m",
    "target.m_t",
    "control.k_phi", "control.R_t", "control.R_R", "control.cover_factor",
    "control.hunt_slack", "control.horizon_s", "control.brake_time_s",
    "control.spring_accel_max", "control.spring_bound_radius", "control.spring_guard_m",
    "control.safety_clearance_m", "control.safety_decel", "control.ring_slide_range_m",
    "estimator.teammate_timeout_s",
    "radio.max_range_m",
)  # fmt: skip
NON_NEGATIVE = (
    "run.seed",
    "target.c_t", "target.k_t",
    "control.kp", "control.kd", "control.kp_t_far", "control.kd_t_far",
    "control.kp_t_near", "control.kd_t_near", "control.delta", "control.a",
    "control.speed_floor", "control.turn_threshold", "control.turn_speed",
    "estimator.teammate_accel_noise",
    "radio.loss", "radio.delay_ticks",
    "target.radius_m", "sensors.proximity_radius_m", "control.safety_gain", "control.safety_brake",
    "control.safety_min_clearance_m", "control.safety_reaction_s", "control.safety_gate_m",
    "control.ring_slide",
    "contact.release_m",
    "initial.spawn_heading_spread_deg", "initial.spawn_min_separation",
)  # fmt: skip
AT_LEAST_ONE = ("run.robots",)
CHOICES = {
    "run.mode": MODES,
    "control.spacing": SPACINGS,
    "control.robot_spring": ROBOT_SPRINGS,
    "control.desired_velocity": DESIRED_VELOCITIES,
    "control.steering_law": STEERING_LAWS,
    "contact.response": CONTACT_RESPONSES,
}


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ScenarioError(message)


def _is_sigma(key: str) -> bool:
    return "sigma" in key.split("_")


def _values(s: Scenario, keys: tuple[str, ...] | dict) -> list[tuple[str, Any]]:
    """(key, value) of each "table.key" in `keys` that exists in `s` and is not None."""
    out = []
    for dotted in keys:
        table, key = dotted.split(".")
        value = getattr(getattr(s, table), key, None)
        if value is not None:
            out.append((dotted, value))
    return out


def _validate(s: Scenario) -> None:
    """Checks of meaning on a fully typed scenario; raises ScenarioError on the first failure."""
    for key, value in _values(s, CHOICES):
        allowed = CHOICES[key]
        _check(value in allowed, f"{key} must be one of {', '.join(allowed)}, got {value!r}")
    for key, value in _values(s, POSITIVE):
        _check(value > 0, f"{key} must be > 0, got {value!r}")
    for key, value in _values(s, AT_LEAST_ONE):
        _check(value >= 1, f"{key} must be >= 1, got {value!r}")
    for key, value in _values(s, NON_NEGATIVE):
        _check(value >= 0, f"{key} must be >= 0, got {value!r}")
    for table in TABLES:
        params = getattr(s, table)
        for f in dataclasses.fields(params):
            value = getattr(params, f.name)
            if _is_sigma(f.name) and isinstance(value, float):
                _check(value >= 0, f"{table}.{f.name} must be >= 0, got {value!r}")

    run = s.run
    _check(
        run.dt_s <= run.duration_s,
        f"run.dt_s must be <= run.duration_s ({run.duration_s!r}), got {run.dt_s!r}",
    )
    w0, w1 = run.window_s
    _check(w0 >= 0, f"run.window_s[0] must be >= 0, got {w0!r}")
    _check(w0 < w1, f"run.window_s must have start < end, got {list(run.window_s)!r}")

    ctl = s.control
    _check(
        ctl.R_R is None or ctl.spacing == "fixed",
        f"control.R_R = {ctl.R_R!r} has no effect with control.spacing = \"{ctl.spacing}\" (R_R is derived"
        f" from the group size there); set control.spacing = \"fixed\" to use it, or R_R = \"none\"",
    )

    _check(
        0.0 < ctl.ring_slide_cone_deg < 90.0,
        f"control.ring_slide_cone_deg must be in (0, 90), got {ctl.ring_slide_cone_deg!r}",
    )

    init = s.initial
    for axis, half in zip("xy", init.spawn_half_extent, strict=True):
        _check(half >= 0, f"initial.spawn_half_extent ({axis}) must be >= 0, got {half!r}")
    for axis, half in zip("xy", init.join_spawn_half_extent or (0.0, 0.0), strict=True):
        _check(half >= 0, f"initial.join_spawn_half_extent ({axis}) must be >= 0, got {half!r}")
    _check(
        len(init.robots) <= run.robots,
        f"initial.robots lists {len(init.robots)} robots but run.robots = {run.robots}",
    )
    limit_deg = math.degrees(s.robot.steer_limit)
    for i, pose in enumerate(init.robots):
        # the escape force (Eq 41) is 1/|r|: a robot on the target makes it undefined
        _check(
            math.hypot(pose[0] - init.target[0], pose[1] - init.target[2]) > 0.0,
            f"initial.robots[{i}] is at the target's position ({pose[0]!r}, {pose[1]!r})",
        )
        phi_deg = pose[4]
        _check(
            abs(phi_deg) <= limit_deg,
            f"initial.robots[{i}] Phi_deg must be within +-{limit_deg:.6g}"
            f" (robot.steer_limit), got {phi_deg!r}",
        )

    _check(s.radio.loss <= 1.0, f"radio.loss must be <= 1, got {s.radio.loss!r}")
    for i, (t0, t1, side_a, side_b) in enumerate(s.radio.partitions):
        where = f"radio.partitions[{i}]"
        _check(t0 >= 0, f"{where} t0_s must be >= 0, got {t0!r}")
        _check(t0 < t1, f"{where} must have t0_s < t1_s, got {t0!r}, {t1!r}")
        for side, ids in (("A", side_a), ("B", side_b)):
            _check(all(j >= 0 for j in ids), f"{where} side {side} robot ids must be >= 0, got {list(ids)!r}")
        both = sorted(set(side_a) & set(side_b))
        _check(not both, f"{where} sides A and B must be disjoint, both list {both!r}")

    for i, (t_s, event, index) in enumerate(s.schedule.events):
        where = f"schedule.events[{i}]"
        _check(t_s >= 0, f"{where} t_s must be >= 0, got {t_s!r}")
        _check(event in EVENTS, f"{where} event must be one of {', '.join(EVENTS)}, got {event!r}")
        _check(index >= 0, f"{where} robot index must be >= 0, got {index!r}")


# ------------------------------------------------------------------------------ public API


def scenario_from_dict(d: dict, name: str = "custom") -> Scenario:
    """A validated Scenario from {table: {key: value}}; missing tables and keys take defaults.

    A top-level "name" string in `d` (as written by `scenario_to_dict`) overrides `name`.
    Raises ScenarioError naming the first unknown table/key or wrong value.
    """
    if not isinstance(d, dict):
        raise ScenarioError(f"a scenario must be a table of tables, got {_show(d)}")
    name = d.get("name", name)
    if not isinstance(name, str) or not name:
        raise ScenarioError(f"scenario name must be a non-empty string, got {_show(name)}")
    known_tables = list(TABLES)
    parts: dict[str, Any] = {}
    for table, values in d.items():
        if table == "name":
            continue
        if table not in TABLES:
            raise _unknown("table", str(table), known_tables)
        if not isinstance(values, dict):
            raise ScenarioError(f"[{table}] must be a table of key = value, got {_show(values)}")
        cls = TABLES[table]
        hints = typing.get_type_hints(cls)
        known_keys = [f.name for f in dataclasses.fields(cls)]
        kwargs = {}
        for key, value in values.items():
            if key not in hints:
                raise _unknown("key", f"{table}.{key}", known_keys)
            kwargs[key] = _coerce(value, hints[key], f"{table}.{key}")
        parts[table] = cls(**kwargs)
    scenario = Scenario(name=name, **parts)
    _validate(scenario)
    return scenario


def _plain(value: Any) -> Any:
    if value is None:
        return NONE_WORDS[0]
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def scenario_to_dict(s: Scenario) -> dict:
    """The dict form of `s` (tuples -> lists, None -> "none"): from_dict(to_dict(s)) == s."""
    d: dict[str, Any] = {"name": s.name}
    for table in TABLES:
        params = getattr(s, table)
        d[table] = {f.name: _plain(getattr(params, f.name)) for f in dataclasses.fields(params)}
    return d


def _parse_value(text: str) -> Any:
    """A TOML value (`0.1`, `true`, `[1, 2]`, `"x"`), or the bare text if it is not one."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(d: dict, sets: list[str]) -> dict:
    """A deep copy of `d` with each "table.key=value" of `sets` applied, in order."""
    out = copy.deepcopy(d)
    for item in sets:
        lhs, eq, text = item.partition("=")
        table, dot, key = lhs.strip().partition(".")
        table, key = table.strip(), key.strip()
        if not eq or not dot or not table or not key or "." in key:
            raise ScenarioError(f"malformed --set {item!r}: expected table.key=value")
        section = out.setdefault(table, {})
        if not isinstance(section, dict):
            raise ScenarioError(f"--set {item!r}: '{table}' is not a table")
        section[key] = _parse_value(text.strip())
    return out


def load_toml_file(path: str | Path) -> dict:
    """The parsed TOML of `path`; ScenarioError if it is missing, unreadable or not TOML."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ScenarioError(f"scenario file not found: {path}") from None
    except IsADirectoryError:
        raise ScenarioError(f"scenario file is a directory: {path}") from None
    except OSError as e:
        raise ScenarioError(f"cannot read scenario file {path}: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise ScenarioError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: TOML syntax error: {e}") from None
