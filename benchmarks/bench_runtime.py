"""Runtime benchmarks of issue 3, each as a ratio against a baseline measured in the same run.

    python3 -m benchmarks.bench_runtime [--quick] [--sizes 4,8,...] [--parts lockstep,floor,realtime] [--json FILE]

1. lockstep 4-robot 120 s hunt over Zenoh (`hunt up`) vs the in-process run (`tools.sim`):
   real-time factor and wall-time ratio;
2. lockstep ticks/s for N = 4, 8, 16, 32, 48 robots vs the transport floor (echo agents, no math,
   benchmarks.echo_floor) with the same N;
3. realtime clock at 20 Hz for N = 4, 8, 16, 32, 48: fraction of late commands and control-loop
   latency p50/p99 (world sends sense -> receives actuate).
wall times are the world's tick loop (Stats.wall_s), without process start-up.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from benchmarks._machine import machine


def hunt_up(robots: int, duration: float, clock: str, extra=()) -> dict:
    cmd = [sys.executable, "-m", "tools", "up", "hunt", "--robots", str(robots), "--duration", str(duration),
           "--clock", clock, "--json", "--no-record", *extra]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    if out.returncode != 0:
        raise SystemExit(f"hunt up failed ({out.returncode}):\n{out.stderr[-2000:]}")
    return json.loads(out.stdout)


def in_process(duration: float, repeat: int = 3) -> float:
    from agent.params import RunParams, Scenario
    from tools.sim import run

    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        run(Scenario(run=RunParams(duration_s=duration)))
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (for a smoke test)")
    ap.add_argument("--sizes", default="4,8,16,32,48", help="robot counts (default: 4,8,16,32,48)")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    ap.add_argument("--parts", default="lockstep,floor,realtime",
                    help="which of the three to run, comma-separated (default: all: lockstep,floor,realtime)")
    args = ap.parse_args(argv)
    sizes = [int(x) for x in args.sizes.split(",")]
    parts = set(args.parts.split(","))
    if not parts <= {"lockstep", "floor", "realtime"}:
        ap.error(f"--parts: unknown part(s) {sorted(parts - {'lockstep', 'floor', 'realtime'})}")
    dur = 30.0 if args.quick else 120.0
    res: dict = {"machine": machine(), "command": " ".join(["python3 -m benchmarks.bench_runtime", *(argv or sys.argv[1:])])}

    if "lockstep" in parts:
        lockstep_vs_inprocess(res, dur)
    if "floor" in parts:
        vs_floor(res, sizes, args.quick)
    if "realtime" in parts:
        realtime(res, sizes, args.quick)
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


def lockstep_vs_inprocess(res: dict, dur: float) -> None:
    """1. lockstep 4 robots vs in-process."""
    wall_in = in_process(dur)
    up = hunt_up(4, dur, "lockstep")
    res["lockstep_vs_inprocess"] = {
        "duration_s": dur,
        "inprocess_wall_s": wall_in,
        "inprocess_rtf": dur / wall_in,
        "lockstep_wall_s": up["wall_s"],
        "lockstep_rtf": up["realtime_factor"],
        "wall_ratio": up["wall_s"] / wall_in,
        "startup_s": up.get("startup_s"),
    }
    print(json.dumps(res["lockstep_vs_inprocess"]), file=sys.stderr)


def vs_floor(res: dict, sizes: list[int], quick: bool) -> None:
    """2. ticks/s vs the echo floor."""
    from benchmarks.echo_floor import measure

    floor_rows = []
    for n in sizes:
        ticks = 1000 if quick else 2000
        fl = measure(n, ticks)
        d = 10.0 if quick else 30.0
        r = hunt_up(n, d, "lockstep")
        tps = (round(d / 0.05) + 1) / r["wall_s"]
        row = {"robots": n, "floor_ticks_per_s": fl["ticks_per_s"], "floor_p50_ms": fl["p50_ms"],
               "floor_p99_ms": fl["p99_ms"], "runtime_ticks_per_s": tps, "ratio": tps / fl["ticks_per_s"],
               "runtime_latency_ms": r["messages"]["latency_ms"]}
        floor_rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    res["lockstep_vs_floor"] = floor_rows


def realtime(res: dict, sizes: list[int], quick: bool) -> None:
    """3. realtime 20 Hz."""
    rt_rows = []
    for n in sizes:
        d = 10.0 if quick else 30.0
        r = hunt_up(n, d, "realtime")
        ticks = round(d / 0.05) + 1
        row = {"robots": n, "duration_s": d, "late": r["messages"]["late"],
               "late_fraction": r["messages"]["late"] / (ticks * n),
               "latency_p50_ms": r["messages"]["latency_ms"]["p50"],
               "latency_p99_ms": r["messages"]["latency_ms"]["p99"]}
        rt_rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    res["realtime_20hz"] = rt_rows


if __name__ == "__main__":
    sys.exit(main())
