"""Measure every interpretation of the paper: our default vs the literal reading, key by key.

    python3 -m benchmarks.interpretations [--seeds 1-5] [--modes hunt,cover] [--jobs 2]

For each scenario key of docs/PAPER.md, runs the built-in scenario with that one key set to
its literal-paper value (and "all literal" with every safe literal value at once) over the
seeds, and prints a Markdown table of the worst case over the seeds. This is the source of
the "measured effect" column of docs/PAPER.md.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys

from tools.metrics import summarize
from tools.scenario_files import load_scenario
from tools.sim import run

# the paper's point robots: bodies pass through each other, no proximity sensor, no safety
# layer, no ring slide (docs/PAPER.md rows 26-29)
BODIES_OFF = ["contact.response=none", "sensors.proximity_radius_m=0.0", "control.safety=false",
              "control.ring_slide=0.0"]
# (label, --set overrides selecting the literal paper reading)
LITERAL = [
    ("default (ours)", []),
    ("steering_law = paper (Eqs 31-35)", ["control.steering_law=paper"]),
    ("spacing = fixed (R_R = 5 sqrt 2)", ["control.spacing=fixed"]),
    ("hunt_slack = 1.0", ["control.hunt_slack=1.0"]),
    ("teammate_accel_noise = 0 (Eq 59)", ["estimator.teammate_accel_noise=0.0"]),
    ("tau2_with_saturated_tau1 = false", ["control.tau2_with_saturated_tau1=false"]),
    ("desired_velocity = integrated", ["control.desired_velocity=integrated"]),
    ("robot_spring = two_sided (Eq 100)", ["control.robot_spring=two_sided", "control.spring_accel_max=none"]),
    ("spring_accel_max = none (Eq 100 unbounded)", ["control.spring_accel_max=none"]),
    ("steering_stop = false", ["robot.steering_stop=false"]),
    ("gains of the Section 8 sentence", [
        "control.kp_t_far=3.0", "control.kd_t_far=3.0", "control.kp_t_near=0.5", "control.kd_t_near=4.0",
    ]),
    ("ring_slide = 0 (row 29 off)", ["control.ring_slide=0"]),
    ("safety = false (row 28 off)", ["control.safety=false"]),
    ("points (rows 26-29 off)", BODIES_OFF),
    ("all literal (safe set)", [
        "control.steering_law=paper", "control.spacing=fixed", "control.hunt_slack=1.0",
        "estimator.teammate_accel_noise=0.0", "control.tau2_with_saturated_tau1=false",
        "control.spring_accel_max=none", *BODIES_OFF,
    ]),
]


def one(job):
    label, sets, mode, seed = job
    try:
        sc = load_scenario(mode, sets=sets, seed=seed)
        s = summarize(run(sc))
    except Exception as exc:  # a diverging reading may overflow: report it, don't stop
        return label, mode, seed, {"error": f"{type(exc).__name__}: {exc}"}
    return label, mode, seed, s


def _worst(rows, mode):
    errs = [r for r in rows if "error" in r]
    if errs:
        return f"| failed: {errs[0]['error'][:40]} |" + " |" * 7
    R_t = 5.0
    dev = max(
        max(abs(d - R_t) for d in r["distance_to_target_m"]["per_robot_mean"] if d is not None) for r in rows
    )
    enc = max(r["encirclement_error"] for r in rows)
    gap = max(r["max_angular_gap_ratio"] for r in rows)
    mind = min(r["min_robot_distance_m"] for r in rows)
    sat = max(r["tau1_saturated_fraction"]["window"] for r in rows)
    rev = max(r["reversing_fraction_window"] for r in rows)
    rr = max(r["rmse"]["robot_robot_position_m"] for r in rows)
    rt = max(r["rmse"]["robot_target_position_m"] for r in rows)
    contacts = sum(len(r.get("collisions", ())) for r in rows)
    return (f"| {dev:.2f} | {enc:.3f} | {gap:.2f} | {mind:.2f} | {sat:.3f} | {rev:.3f} | {rr:.3f} | {rt:.3f} "
            f"| {contacts} |")


def parse_seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-5", help="seed range a-b or list a,b,c (default: 1-5)")
    ap.add_argument("--modes", default="hunt,cover", help="built-in scenarios (default: hunt,cover)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default: 2)")
    ap.add_argument("--only", default=None, help="run only labels containing this text")
    ap.add_argument("--json", metavar="FILE", help="also write every summary to FILE")
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    modes = args.modes.split(",")
    configs = [c for c in LITERAL if args.only is None or args.only in c[0] or c[0].startswith("default")]
    jobs = [(label, sets, mode, seed) for label, sets in configs for mode in modes for seed in seeds]
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        results = pool.map(one, jobs)
    table = {}
    for label, mode, seed, s in results:
        table.setdefault((label, mode), []).append(s)
    print(f"worst case over seeds {seeds[0]}..{seeds[-1]}; distances in m", file=sys.stderr)
    print("| reading | mode | max abs(mean d - R_t) | enc. error | gap ratio | min robot dist | "
          "tau1 sat. (window) | reversing | RMSE r-r | RMSE r-t | contacts (all seeds) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for label, _ in configs:
        for mode in modes:
            print(f"| {label} | {mode} " + _worst(table[(label, mode)], mode))
    if args.json:
        with open(args.json, "w") as f:
            json.dump([{"label": lb, "mode": m, "seed": sd, "summary": s} for lb, m, sd, s in results], f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
