"""`hunt sim` with bad input, through the real entry point (`python -m tools`) in a subprocess.

Every case must exit 2 with exactly one stderr line "hunt: error: ..." naming the key, value
or file, and no traceback. Validation happens before tools.sim is imported, so these tests
need neither the runner nor the metrics. The last tests check the output contract of the
CLI in-process with stand-in runner/metrics modules.
"""

from __future__ import annotations

import json
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from tools import cli

REPO = Path(__file__).resolve().parents[1]


def hunt(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tools", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def assert_one_line_error(result: subprocess.CompletedProcess, *needles: str) -> str:
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    line = lines[0]
    assert line.startswith("hunt: error: "), line
    for needle in needles:
        assert needle in line, (needle, line)
    assert result.stdout == ""
    return line


def test_unknown_toml_key(tmp_path):
    path = tmp_path / "typo.toml"
    path.write_text("[control]\nkpp = 3.0\n")
    assert_one_line_error(hunt("sim", str(path)), "unknown key 'control.kpp'", "kp")


def test_unknown_toml_table(tmp_path):
    path = tmp_path / "typo.toml"
    path.write_text("[controls]\nkp = 3.0\n")
    assert_one_line_error(hunt("sim", str(path)), "unknown table 'controls'")


def test_wrong_type_in_toml(tmp_path):
    path = tmp_path / "types.toml"
    path.write_text('[run]\ndt_s = "fast"\n')
    assert_one_line_error(hunt("sim", str(path)), "run.dt_s", "'fast'")


def test_toml_syntax_error(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[run\n")
    assert_one_line_error(hunt("sim", str(path)), str(path), "TOML syntax error")


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--set", 'run.dt_s="abc"'], ["run.dt_s must be a float", "'abc'"]),
        (["--set", "run.dt_s=abc"], ["run.dt_s must be a float", "'abc'"]),
        (["--set", "run.robots=2.5"], ["run.robots must be an integer", "2.5"]),
        (["--set", "run.dt_s=-0.1"], ["run.dt_s must be > 0, got -0.1"]),
        (["--duration", "0"], ["run.duration_s must be > 0, got 0.0"]),
        (["--duration", "-5"], ["run.duration_s must be > 0, got -5.0"]),
        (["--robots", "0"], ["run.robots must be >= 1, got 0"]),
        (["--seed", "-1"], ["run.seed must be >= 0, got -1"]),
        (["--set", "run.mode=chase"], ["run.mode", "'chase'"]),
        (["--set", "nodot"], ["'nodot'"]),
        (["--set", "run.dt_s"], ["'run.dt_s'"]),
        (["--set", "control.kpp=1"], ["unknown key 'control.kpp'"]),
        (["--robots", "two"], ["--robots", "'two'"]),
        (["--bogus"], ["--bogus"]),
    ],
)
def test_bad_flags(args, needles):
    assert_one_line_error(hunt("sim", "hunt", *args), *needles)


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere.toml"
    assert_one_line_error(hunt("sim", str(path)), f"scenario file not found: {path}")


def test_unknown_scenario_name():
    assert_one_line_error(hunt("sim", "hnt"), "'hnt'", "follow, hunt, cover")


def test_no_subcommand():
    assert_one_line_error(hunt(), "COMMAND")


def test_help_exits_zero_and_names_every_flag():
    result = hunt("sim", "--help")
    assert result.returncode == 0
    for flag in (
        "--robots",
        "--duration",
        "--seed",
        "--set",
        "--json",
        "--plots",
        "--trajectory",
        "default",
    ):
        assert flag in result.stdout


def test_validation_precedes_import_of_the_runner(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tools.sim", None)  # any import of it would fail
    monkeypatch.setitem(sys.modules, "tools.metrics", None)
    assert cli.main(["sim", "hunt", "--robots", "0"]) == 2
    err = capsys.readouterr().err
    assert err == "hunt: error: run.robots must be >= 1, got 0\n"


# --------------------------------------------------------------- output contract (stand-ins)


class _FakeLog:
    def __init__(self, steps: int) -> None:
        self.t = np.arange(steps + 1) * 0.05
        self.saved: list[str] = []

    def save_trajectory(self, path) -> None:
        self.saved.append(str(path))


@pytest.fixture
def fake_run(monkeypatch):
    """Stand-in tools.sim / tools.metrics; returns the list of scenarios run."""
    calls = []

    def run(scenario, status=None):
        calls.append(scenario)
        return _FakeLog(scenario.run.steps)

    def summarize(log):
        return {
            "scenario": "hunt",
            "robots": 4,
            "seed": 3,
            "clock": "inprocess",
            "window_s": [60.0, 110.0],
            "distance_to_target_m": {
                "mean": 5.123456,
                "min": 4.0,
                "max": 6.0,
                "per_robot_mean": [5.0, None, 5.25, 5.5],
            },
            "encirclement_error": None,
            "membership_events": [],
        }

    monkeypatch.setitem(sys.modules, "tools.sim", types.SimpleNamespace(run=run))
    monkeypatch.setitem(sys.modules, "tools.metrics", types.SimpleNamespace(summarize=summarize))
    return calls


def test_json_is_one_object_in_the_documented_order(fake_run, capsys):
    assert cli.main(["sim", "hunt", "--duration", "2", "--seed", "3", "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    summary = json.loads(out)
    assert list(summary)[:7] == [
        "scenario",
        "robots",
        "seed",
        "duration_s",
        "steps",
        "clock",
        "window_s",
    ]
    assert list(summary)[-2:] == ["wall_s", "realtime_factor"]
    assert summary["duration_s"] == 2.0 and summary["steps"] == 40
    assert summary["realtime_factor"] == pytest.approx(2.0 / summary["wall_s"])
    assert fake_run[0].run.seed == 3


def test_trajectory_flag_saves(fake_run, tmp_path, capsys, monkeypatch):
    saved = []
    monkeypatch.setattr(_FakeLog, "save_trajectory", lambda self, p: saved.append(str(p)))
    path = tmp_path / "traj.npz"
    assert cli.main(["sim", "hunt", "--duration", "1", "--trajectory", str(path)]) == 0
    assert saved == [str(path)]


def test_format_summary_flattens_and_aligns():
    text = cli.format_summary(
        {
            "scenario": "hunt",
            "distance_to_target_m": {"mean": 5.123456, "per_robot_mean": [5.0, None, 12345.678]},
            "rmse": {"escape_force_n": 0.000123456},
            "membership_events": [{"t_s": 1.5, "robot": 2, "event": "join"}],
            "ok": True,
        }
    )
    lines = text.splitlines()
    width = len("distance_to_target_m.per_robot_mean")
    assert lines == [
        f"{key:<{width}}  {value}"
        for key, value in [
            ("scenario", "hunt"),
            ("distance_to_target_m.mean", "5.123"),
            ("distance_to_target_m.per_robot_mean", "[5, -, 1.235e+04]"),
            ("rmse.escape_force_n", "0.0001235"),
            ("membership_events", "[{t_s: 1.5, robot: 2, event: join}]"),
            ("ok", "true"),
        ]
    ]


def test_a_robot_user_cannot_ask_for_another_id(tmp_path):
    """The router lets robot-<i> query world/join/<i> only; the CLI says so before connecting."""
    secret = tmp_path / "robot-1"
    secret.write_text("not-a-real-password\n")
    result = hunt("agent", "--id", "2", "--user", "robot-1", "--password-file", str(secret),
                  "--connect", "tcp/127.0.0.1:9")
    assert_one_line_error(result, "--id 2", "'robot-1' may join as robot 1 only")


@pytest.mark.parametrize(("args", "needle"), [
    (["--max-robots", "0"], "--max-robots must be within 1..4096"),
    (["--max-robots", "5000"], "--max-robots must be within 1..4096"),
    (["--max-rate", "0"], "--max-rate must be > 0"),
    (["--max-rate", "nan"], "--max-rate must be > 0"),
    (["--no-limits", "--max-rate", "100"], "--no-limits cannot be combined"),
])
def test_router_bounds_options_are_checked(args, needle, capsys):
    """In-process (no router starts: the options are refused before zenoh is touched)."""
    assert cli.main(["router", "--listen", "tcp/127.0.0.1:1", *args]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("hunt: error: ") and needle in err and len(err.splitlines()) == 1, err


def test_router_size_bounds_hold_the_largest_legitimate_messages():
    """tools/limits.py: every family's bound is above its worst case at max_robots (2x + 1 KiB)
    and grows with max_robots; the 300 KB list of issue 17's flood is above every put bound."""
    import msgpack

    from tools import limits as L

    big = len(msgpack.packb(list(range(100_000))))
    for n in (1, 4, 256):
        worst, bound = L.worst_case_sizes(n), L.size_limits(n)
        assert all(bound[f] >= 2 * worst[f] for f in worst), (n, worst, bound)
        assert L.any_put_limit(bound) < big
    assert L.size_limits(256)["sense"] > L.size_limits(4)["sense"] > L.size_limits(1)["sense"]
    assert L.family_of("hunt/r/robot/3/sense") == "sense" and L.family_of("hunt/r/world/stats") == "world-stats"
    assert L.family_of("hunt/r/log/agent-1") == "log" and L.family_of("other/key") is None
