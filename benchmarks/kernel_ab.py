"""Compiled teammate-bank kernel vs numpy reference path in `hunt up`, interleaved pairs.

Pairs of `hunt up` runs with HUNT_JIT=0 (the reference path) and with the default (the kernel).

    python3 -m benchmarks.kernel_ab [--pairs 3]

Per pair and path: a lockstep 4-robot 120 s hunt (wall of the tick loop, real-time factor)
and a realtime 20 Hz 32-robot 30 s hunt (late fraction, latency p50/p99, start-up). Prints
every run as JSON and the medians per path. The in-process comparison is
`HUNT_JIT=0 python3 -m benchmarks.bench_sim` against `python3 -m benchmarks.bench_sim`.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from agent.kernels import ENV_JIT


def hunt_up(jit: str, *args: str) -> dict:
    cmd = [sys.executable, "-m", "tools", "up", "hunt", "--json", "--no-record", *args]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, ENV_JIT: jit}, timeout=900)
    if out.returncode != 0:
        raise SystemExit(f"hunt up failed ({out.returncode}):\n{out.stderr[-2000:]}")
    return json.loads(out.stdout)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=3, help="interleaved pairs of runs (default 3)")
    args = ap.parse_args(argv)
    rows: dict[str, list[dict]] = {"0": [], "1": []}
    for _ in range(args.pairs):
        for jit in ("0", "1"):
            a = hunt_up(jit, "--robots", "4", "--duration", "120", "--clock", "lockstep")
            b = hunt_up(jit, "--robots", "32", "--duration", "30", "--clock", "realtime")
            ticks = b["steps"] + 1
            r = {"lockstep4_wall_s": a["wall_s"], "lockstep4_rtf": a["realtime_factor"],
                 "realtime32_late_fraction": b["messages"]["late"] / (ticks * 32),
                 "realtime32_p50_ms": b["messages"]["latency_ms"]["p50"],
                 "realtime32_p99_ms": b["messages"]["latency_ms"]["p99"],
                 "realtime32_startup_s": b.get("startup_s")}
            rows[jit].append(r)
            print(json.dumps({"path": "reference" if jit == "0" else "kernel", **r}), flush=True)
    for jit, rs in rows.items():
        med = {k: round(statistics.median(r[k] for r in rs), 4) for k in rs[0]}
        print(json.dumps({"path": "reference" if jit == "0" else "kernel", "median": med}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
