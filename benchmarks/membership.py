"""Group size changes (issue 3): one of four leaves / a fifth joins at t = 40 s, scored over
80-120 s, with our spacing (R_R from the number of teammates heard) and the paper's fixed R_R.

    python3 -m benchmarks.membership [--seeds 1-5]

Prints a markdown table (docs/PAPER.md, "Group size changes"). In-process (`tools.sim`);
tests/test_membership.py checks the same runs with real processes.
"""

from __future__ import annotations

import argparse
import sys

from agent.params import Scenario
from agent.scenario import apply_overrides, scenario_from_dict, scenario_to_dict
from tools import sim
from tools.metrics import summarize

CASES = {
    "one of four leaves": 'schedule.events=[[40.0, "leave", 3]]',
    "a fifth joins": 'schedule.events=[[40.0, "join", 0]]',
}
SPACINGS = {"by_count (ours)": [], "fixed (paper)": ['control.spacing="fixed"']}


def seeds_arg(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-", 1)
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-5", help="seeds, e.g. 1-5 or 1,3 (default: 1-5)")
    args = ap.parse_args(argv)
    print("| event at t = 40 s | spacing | seed | encirclement error | gap ratio at the end | per-robot mean distance (m) |")
    print("|---|---|---|---|---|---|")
    for case, ev in CASES.items():
        for spacing, extra in SPACINGS.items():
            for seed in seeds_arg(args.seeds):
                d = apply_overrides(scenario_to_dict(Scenario()),
                                    [ev, "run.window_s=[80, 120]", "run.duration_s=120", f"run.seed={seed}", *extra])
                s = summarize(sim.run(scenario_from_dict(d)))
                dist = ", ".join(f"{m:.2f}" for m in s["distance_to_target_m"]["per_robot_mean"] if m is not None)
                print(f"| {case} | {spacing} | {seed} | {s['encirclement_error']:.3f} | "
                      f"{s['max_angular_gap_ratio']:.2f} | {dist} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
