"""Issue 14's seed sweep: contacts and clearance before and after bodies, with issue 2's metrics.

    nice python3 -m benchmarks.bench_contacts [--seeds 1-20] [--partition-seeds 1-10]
        [--robots 4,6,8] [--modes hunt,cover] [--settings before,after] [--no-partition]
        [--jobs 2] [--json FILE]

For hunt and cover with 4, 6 and 8 robots (seeds 1-20) and the radio partition of
docs/RELIABILITY.md (hunt, 4 robots, {0,1} | {2,3} over 40-60 s, window 80-120 s; seeds
1-10), runs `tools.sim.run` twice per seed:

* before: `contact.response = none`, `control.safety = false`, `control.ring_slide = 0` -
  the trajectories of the code before bodies existed (bit for bit in the 4-robot hunt;
  docs/BENCHMARKS.md) (the proximity sensor draws from its own generator and
  nothing reads it); contacts are still detected, so "before" counts the overlaps that used
  to go unseen;
* after: the defaults (stop response, proximity sensor, safety layer).

Prints one Markdown row per (group, setting): runs with a contact, contacts, worst
min_clearance_m, worst min_robot_distance_m and the worst case of issue 2's metrics over the
seeds, plus the largest car speeds seen, for the tunnelling bound of world/collide.py
(V dt / 2 with V = 2 (max centre speed + max |theta_dot| * half-diagonal)).
Not a test: ~260 runs, ~10 min on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
import time

from benchmarks.interpretations import parse_seeds

BEFORE = ["contact.response=none", "control.safety=false", "control.ring_slide=0"]
PARTITION = ["run.window_s=[80.0, 120.0]", "radio.partitions=[[40.0, 60.0, [0, 1], [2, 3]]]"]


def one(job):
    group, setting, mode, n, seed, sets = job
    import numpy as np

    from tools.metrics import summarize
    from tools.scenario_files import load_scenario
    from tools.sim import run

    sc = load_scenario(mode, sets=sets, seed=seed, robots=n)
    log = run(sc)
    s = summarize(log)
    r = log.robots
    with np.errstate(invalid="ignore"):
        vc = float(np.nanmax(np.hypot(r[..., 1], r[..., 3])))
        om = float(np.nanmax(np.abs(r[..., 5])))
    s["_speeds"] = {"centre_mps": vc, "yaw_rate_rps": om,
                    "bound_m": (vc + om * math.hypot(sc.robot.d, 0.5 * sc.robot.width_m)) * sc.run.dt_s}
    return group, setting, seed, s


def row(group, setting, rows) -> str:
    R_t = 5.0
    hit = sum(1 for s in rows if s["collisions"])
    contacts = sum(len(s["collisions"]) for s in rows)
    clear = min(s["min_clearance_m"] for s in rows)
    mind = min(s["min_robot_distance_m"] for s in rows)
    dev = max(max(abs(d - R_t) for d in s["distance_to_target_m"]["per_robot_mean"] if d is not None) for s in rows)
    enc = max(s["encirclement_error"] for s in rows)
    gap = max(s["max_angular_gap_ratio"] for s in rows)
    sat = max(s["tau1_saturated_fraction"]["window"] for s in rows)
    rev = max(s["reversing_fraction_window"] for s in rows)
    rr = max(s["rmse"]["robot_robot_position_m"] for s in rows)
    rt = max(s["rmse"]["robot_target_position_m"] for s in rows)
    vc = max(s["_speeds"]["centre_mps"] for s in rows)
    bound = max(s["_speeds"]["bound_m"] for s in rows)
    return (f"| {group} | {setting} | {hit}/{len(rows)} | {contacts} | {clear:.3f} | {mind:.2f} | {dev:.2f} | "
            f"{enc:.3f} | {gap:.2f} | {sat:.3f} | {rev:.3f} | {rr:.3f} | {rt:.3f} | {vc:.2f} | {bound:.3f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-20", help="hunt/cover seeds, a-b or a,b,c (default: 1-20)")
    ap.add_argument("--partition-seeds", default="1-10", help="radio-partition seeds (default: 1-10)")
    ap.add_argument("--robots", default="4,6,8", help="group sizes (default: 4,6,8)")
    ap.add_argument("--modes", default="hunt,cover", help="built-in scenarios (default: hunt,cover)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default: 2)")
    ap.add_argument("--settings", default="before,after", help="which settings to run (default: before,after)")
    ap.add_argument("--no-partition", action="store_true", help="leave out the radio-partition group")
    ap.add_argument("--json", metavar="FILE", help="also write every summary to FILE")
    args = ap.parse_args(argv)
    seeds, pseeds = parse_seeds(args.seeds), parse_seeds(args.partition_seeds)
    groups = [(f"{m} {n}", m, n, seeds, []) for m in args.modes.split(",") for n in map(int, args.robots.split(","))]
    if not args.no_partition:
        groups.append(("partition (hunt 4)", "hunt", 4, pseeds, PARTITION))
    settings = [st for st in (("before", BEFORE), ("after", [])) if st[0] in args.settings.split(",")]
    jobs = [(g, setting, m, n, sd, extra + sets)
            for g, m, n, sds, extra in groups
            for setting, sets in settings
            for sd in sds]
    t0 = time.monotonic()
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        results = pool.map(one, jobs, chunksize=1)
    table: dict = {}
    for g, setting, seed, s in results:
        table.setdefault((g, setting), []).append(s)
    print(f"{len(jobs)} runs in {time.monotonic() - t0:.0f} s wall ({args.jobs} workers); worst case over the seeds, "
          "distances in m", file=sys.stderr)
    print("| group | setting | runs with a contact | contacts | min clearance | min robot dist | "
          "max abs(mean d - R_t) | enc. error | gap ratio | tau1 sat. (window) | reversing | RMSE r-r | RMSE r-t | "
          "max centre speed m/s | tunnelling bound V dt/2 m |")
    print("|---" * 15 + "|")
    for g, *_ in groups:
        for setting, _ in settings:
            print(row(g, setting, table[(g, setting)]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump([{"group": g, "setting": st, "seed": sd, "summary": s} for g, st, sd, s in results], f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
