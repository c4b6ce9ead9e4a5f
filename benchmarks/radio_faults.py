"""Measure the hunt under radio faults ([radio] keys): loss, delay, range and a partition.

    python3 -m benchmarks.radio_faults [--seeds 1-3] [--jobs 2] [--json FILE]

Prints the Markdown tables of docs/RELIABILITY.md: per configuration and seed, the
encirclement error over the evaluation window, the estimation RMSEs (t >= 10 s) and, for the
partitions, how the teammate filters re-converge after the partition ends (the first tick at
which every robot has a filter for every teammate again, and the robot-robot position RMSE
over 5 s spans after it).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys

import numpy as np

from benchmarks.interpretations import parse_seeds
from tools.metrics import robot_robot_rmse, summarize
from tools.scenario_files import load_scenario
from tools.sim import run

PARTITION = (40.0, 60.0)  # s, two robots cut off from the other two
LAST_40_S = "run.window_s=[80.0, 120.0]"  # the last 40 s of the 120 s hunt
CUT = f"radio.partitions=[[{PARTITION[0]}, {PARTITION[1]}, [0, 1], [2, 3]]]"
RECONVERGE_SPANS_S = ((60.0, 65.0), (65.0, 70.0), (70.0, 80.0))

# (table, label, --set overrides)
CONFIGS = [
    ("loss", "loss 0 %", ["radio.loss=0.0"]),
    ("loss", "loss 10 %", ["radio.loss=0.1"]),
    ("loss", "loss 30 %", ["radio.loss=0.3"]),
    ("loss", "loss 50 %", ["radio.loss=0.5"]),
    ("other", "delay 2 ticks", ["radio.delay_ticks=2"]),
    ("other", "delay 10 ticks", ["radio.delay_ticks=10"]),
    ("other", "loss 30 % + delay 2", ["radio.loss=0.3", "radio.delay_ticks=2"]),
    ("other", "range 12 m", ["radio.max_range_m=12.0"]),
    ("partition", "no partition", [LAST_40_S]),
    ("partition", "{0,1} vs {2,3}, 40-60 s", [LAST_40_S, CUT]),
    ("partition", "same, group_memory_s = 0 (off)", [LAST_40_S, CUT, "control.group_memory_s=0.0"]),
]


def one(job):
    table, label, sets, seed = job
    sc = load_scenario("hunt", sets=sets, seed=seed)
    log = run(sc)
    s = summarize(log)
    row = {
        "enc": s["encirclement_error"],
        "rr": s["rmse"]["robot_robot_position_m"],
        "rt": s["rmse"]["robot_target_position_m"],
    }
    if table == "partition":
        t = log.t
        n = log.robots.shape[1]
        filters = np.isfinite(log.est_rel[..., 0]).sum(axis=2)  # (K, N) teammates with a filter
        full = (filters >= n - 1).all(axis=1) & (t >= PARTITION[1])
        row["all_filters_s"] = float(t[np.argmax(full)] - PARTITION[1]) if full.any() else None
        row["during_filters"] = int(filters[int(round(50.0 / sc.run.dt_s))].max())
        row["rr_spans"] = [robot_robot_rmse(log.robots, log.est_rel, (t >= a) & (t < b)) for a, b in RECONVERGE_SPANS_S]
    return table, label, seed, row


def _f(x, fmt=".3f"):
    return "-" if x is None else format(x, fmt)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-3", help="seed range a-b or list a,b,c (default: 1-3)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default: 2)")
    ap.add_argument("--json", metavar="FILE", help="also write every row to FILE")
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    jobs = [(table, label, sets, seed) for table, label, sets in CONFIGS for seed in seeds]
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        results = pool.map(one, jobs)
    rows = {(label, seed): row for _, label, seed, row in results}

    print("| radio | seed | encirclement error | RMSE r-r (m) | RMSE r-t (m) |")
    print("|---|---|---|---|---|")
    for table, label, _ in CONFIGS:
        if table == "partition":
            continue
        for seed in seeds:
            r = rows[(label, seed)]
            print(f"| {label} | {seed} | {_f(r['enc'])} | {_f(r['rr'])} | {_f(r['rt'])} |")
    print()
    spans = " | ".join(f"RMSE r-r {a:g}-{b:g} s" for a, b in RECONVERGE_SPANS_S)
    print(f"| partition (window 80-120 s) | seed | encirclement error | filters per robot at 50 s | "
          f"all filters back after (s) | {spans} |")
    print("|---|---|---|---|---|" + "---|" * len(RECONVERGE_SPANS_S))
    for table, label, _ in CONFIGS:
        if table != "partition":
            continue
        for seed in seeds:
            r = rows[(label, seed)]
            cells = " | ".join(_f(x) for x in r["rr_spans"])
            print(f"| {label} | {seed} | {_f(r['enc'])} | {r['during_filters']} | "
                  f"{_f(r['all_filters_s'], '.2f')} | {cells} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump([{"table": t, "label": lb, "seed": sd, "row": r} for t, lb, sd, r in results], f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
