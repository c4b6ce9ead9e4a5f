"""The group stays a group when its size changes (issue 3, "membership geometry").

One of four robots leaves at t = 40 s, or a fifth joins at t = 40 s, in a 120 s hunt scored
over 80-120 s:
  * in `hunt sim` ([schedule] events), seeds 1-5 (1-3 in the README's command): the remaining three have
    encirclement_error < 0.1 and max_angular_gap_ratio < 1.3 at the end; all five after a
    join have encirclement_error < 0.1;
  * in `hunt up` with real processes (the launcher ends the leaving agent and starts the
    joining one; the lockstep world holds the join tick until it is there): the same bars,
    and the run equals `hunt sim` of the same scenario bit for bit. The README's command runs
    a "swap" (robot 3 leaves at 30 s, a fifth robot joins at 50 s: four at the end, the
    leave's bars) in one run; the CI group runs the leave and the join on their own too.
The paper's fixed R_R beside it: `python3 -m benchmarks.membership` (docs/PAPER.md).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from agent.params import Scenario
from agent.scenario import apply_overrides, scenario_from_dict, scenario_to_dict
from tools import sim
from tools.metrics import summarize

ENCIRCLEMENT_MAX = 0.1  # issue 3
GAP_RATIO_MAX = 1.3  # issue 3 (after a leave)
EVENT_T_S = 40.0
SWAP_LEAVE_T_S, SWAP_JOIN_T_S = 30.0, 50.0  # the "swap" case: robot 3 leaves, a fifth robot joins
WINDOW = "run.window_s=[80, 120]"
CASES = {
    "leave": f'schedule.events=[[{EVENT_T_S}, "leave", 3]]',
    "join": f'schedule.events=[[{EVENT_T_S}, "join", 0]]',
    # both in one run (a robot replaced): the launcher ends one agent and starts another
    "swap": f'schedule.events=[[{SWAP_LEAVE_T_S}, "leave", 3], [{SWAP_JOIN_T_S}, "join", 0]]',
}
UP_TIMEOUT_S = 300
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def scenario(case: str, seed: int, *extra: str) -> Scenario:
    d = apply_overrides(scenario_to_dict(Scenario()),
                        [CASES[case], WINDOW, "run.duration_s=120", f"run.seed={seed}", *extra])
    return scenario_from_dict(d)


def check_bars(case: str, s: dict) -> None:
    live = [m for m in s["distance_to_target_m"]["per_robot_mean"] if m is not None]
    assert len(live) == {"leave": 3, "join": 5, "swap": 4}[case], s["distance_to_target_m"]
    assert s["encirclement_error"] < ENCIRCLEMENT_MAX, s["encirclement_error"]
    if case in ("leave", "swap"):
        assert s["max_angular_gap_ratio"] < GAP_RATIO_MAX, s["max_angular_gap_ratio"]
    events = [(e["t_s"], e["event"]) for e in s["membership_events"] if e["t_s"] > 0]
    expected = [(SWAP_LEAVE_T_S, "leave"), (SWAP_JOIN_T_S, "join")] if case == "swap" else [(EVENT_T_S, case)]
    assert events == expected, s["membership_events"]


@pytest.mark.slow  # a whole 120 s hunt each, as test_sim's hunts
# seeds 1-3 in the README's command, 4-5 in the CI group (-m integration) as well
@pytest.mark.parametrize("seed", [1, 2, 3, pytest.param(4, marks=pytest.mark.integration),
                                  pytest.param(5, marks=pytest.mark.integration)])
@pytest.mark.parametrize("case", ["leave", "join"])
def test_group_reforms_in_process(case, seed):
    s = summarize(sim.run(scenario(case, seed)))
    print(f"\n[membership sim] {case} seed {seed}: encirclement {s['encirclement_error']:.3f}, "
          f"gap ratio {s['max_angular_gap_ratio']:.2f}")
    check_bars(case, s)


def _cli(*argv: str, timeout: float = UP_TIMEOUT_S, stderr: list | None = None) -> dict:
    out = subprocess.run([sys.executable, "-m", "tools", *argv], cwd=ROOT, capture_output=True, text=True,
                         timeout=timeout, stdin=subprocess.DEVNULL)
    assert out.returncode == 0, out.stderr[-3000:]
    if stderr is not None:
        stderr.append(out.stderr)
    return json.loads(out.stdout)


@pytest.mark.slow
@pytest.mark.parametrize("case", [
    # the README's command runs the swap (one agent ended, one started, in one run); the CI
    # group runs the leave and the join on their own as well
    pytest.param("leave", marks=pytest.mark.integration),
    pytest.param("join", marks=pytest.mark.integration),
    "swap",
])
def test_group_reforms_with_real_processes_and_equals_sim(case, tmp_path):
    """`hunt up` ends / starts the agent processes at t = 40 s; lockstep makes it equal the
    in-process run of the same schedule."""
    common = ["hunt", "--seed", "1", "--duration", "120", "--set", CASES[case], "--set", WINDOW, "--json"]
    err: list[str] = []
    up = _cli("up", *common, "--clock", "lockstep", "--no-record", "--trajectory", str(tmp_path / "up.npz"),
              stderr=err)
    ref = _cli("sim", *common, "--trajectory", str(tmp_path / "sim.npz"))
    print(f"\n[membership up] {case}: encirclement {up['encirclement_error']:.3f}, "
          f"gap ratio {up['max_angular_gap_ratio']:.2f}, events {up['membership_events']}, "
          f"messages {up['messages']}")
    check_bars(case, up)
    a, b = np.load(tmp_path / "up.npz"), np.load(tmp_path / "sim.npz")
    for name in ("t", "robots", "target"):
        assert np.array_equal(a[name], b[name], equal_nan=True), f"{name} differs from hunt sim"
    skip = {"wall_s", "realtime_factor", "clock", "messages", "startup_s", "recording"}
    assert {k: v for k, v in up.items() if k not in skip} == {k: v for k, v in ref.items() if k not in skip}
    assert up["messages"]["rejected"] == 0 and up["messages"]["late"] == 0, up["messages"]
    if case in ("leave", "swap"):  # printed with its cause, like every leave (issue 11)
        t_leave = SWAP_LEAVE_T_S if case == "swap" else EVENT_T_S
        assert re.search(rf"robot \d+ left at t = {t_leave:g} s: scheduled leave", err[0]), err[0][-3000:]
