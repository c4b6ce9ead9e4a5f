"""In-process hunt benchmark (issue 2): wall time and real-time factor of `tools.sim.run`.

    python3 -m benchmarks.bench_sim [--repeat 3] [--duration 120] [--cpu 0 | --no-pin] [--json [FILE]]

Runs the default 4-robot hunt (`Scenario()`, 120 s of simulated time at dt = 0.05 s) in this
process `--repeat` times and reports the best wall time of `run()` (process start-up and
imports excluded) and the real-time factor duration / wall. Target: >= 100x on one core.

The process pins itself to one CPU (0, or `--cpu N`; os.sched_setaffinity) before numpy is
imported, so OpenBLAS's threads share that core too; `--no-pin` leaves the affinity alone. The output
names the machine (nproc, CPU model, python and numpy versions) and the OpenBLAS
environment variables as found (OPENBLAS_CORETYPE is left as the environment has it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from benchmarks._machine import machine as _machine

TARGET_RTF = 100.0
OPENBLAS_VARS = ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")


def pin_to_one_core(cpu: int = 0) -> str:
    """Pin this process to `cpu`; returns a description for the report."""
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (os.sched_setaffinity unavailable)"
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as e:
        return f"not pinned ({e})"
    return f"pinned to CPU {cpu} (os.sched_setaffinity)"


def machine(affinity_before: int | None) -> dict:
    return _machine(cpus_available_before_pinning=affinity_before,
                    env={k: os.environ.get(k) for k in OPENBLAS_VARS})  # None = unset


def bench(duration_s: float, repeat: int) -> tuple[list[float], list[float]]:
    """Wall and CPU times (s) of `repeat` in-process runs of the default hunt."""
    from agent.params import RunParams, Scenario
    from tools.sim import run

    sc = Scenario(run=RunParams(duration_s=duration_s))
    walls, cpus = [], []
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        run(sc)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return walls, cpus


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs; the best wall time counts (default 3)")
    ap.add_argument("--duration", type=float, default=120.0, help="simulated seconds (default 120)")
    ap.add_argument("--cpu", type=int, default=0, help="the CPU to pin to (default 0)")
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    ap.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                    help="also write the result as JSON to FILE (or stdout with no FILE)")
    args = ap.parse_args(argv)
    if args.repeat < 1 or not args.duration > 0:
        ap.error("--repeat must be >= 1 and --duration > 0")

    affinity_before = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    pinning = "not pinned (--no-pin)" if args.no_pin else pin_to_one_core(args.cpu)
    info = machine(affinity_before)  # imports numpy after pinning
    walls, cpus = bench(args.duration, args.repeat)
    best = min(walls)
    rtf = args.duration / best
    result = {
        "benchmark": "in-process hunt (issue 2)",
        "command": "python3 -m benchmarks.bench_sim" + ("" if argv is None else " " + " ".join(argv)),
        "scenario": f"Scenario() hunt, 4 robots, {args.duration:g} s simulated, dt 0.05 s",
        "pinning": pinning,
        "machine": info,
        "walls_s": walls,
        "cpu_s": cpus,  # process CPU time of each run (less sensitive to other load)
        "best_wall_s": best,
        "real_time_factor": rtf,
        "target_real_time_factor": TARGET_RTF,
        "target_met": rtf >= TARGET_RTF,
    }

    out = sys.stderr if args.json == "-" else sys.stdout
    print(f"in-process hunt: {args.duration:g} s simulated, best of {args.repeat}", file=out)
    print(f"  wall times   : {', '.join(f'{w:.3f}' for w in walls)} s", file=out)
    cpu = ", ".join(f"{c:.3f}" for c in cpus)
    print(f"  best wall    : {best:.3f} s   (CPU time of the runs: {cpu} s)", file=out)
    verdict = "met" if rtf >= TARGET_RTF else "NOT met"
    print(f"  real-time    : {rtf:.1f}x   (target >= {TARGET_RTF:g}x: {verdict})", file=out)
    print(f"  {pinning}", file=out)
    py, npv = info["python"], info["numpy"]
    print(f"  machine      : nproc {info['nproc']}, {info['cpu']}, python {py}, numpy {npv}", file=out)
    env = ", ".join(f"{k}={'(unset)' if v is None else repr(v)}" for k, v in info["env"].items())
    print(f"  environment  : {env}", file=out)
    if args.json == "-":
        json.dump(result, sys.stdout, indent=2)
        print()
    elif args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
