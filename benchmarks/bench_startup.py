"""Start-up of `hunt up` (issue 11): startup_s with an empty and a filled numba cache, for 4
and 32 robots, agents forked from the warm agent server (default) against the baseline of
one new interpreter per agent (HUNT_AGENT_SERVER=0), interleaved in one invocation.

    python3 -m benchmarks.bench_startup [--repeat 3] [--robots 4 32] [--json FILE]

startup_s is the summary's: the wall time of `hunt up` outside the world's tick loop, from
its start (router, recorder, agents, joins) to the world's first tick, plus the end of the
run. Each run is a recorded 2 s lockstep hunt; "cold" runs get a new, empty NUMBA_CACHE_DIR,
"warm" runs one that a previous run filled. Medians are printed with every sample.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks._machine import machine

DURATION_S = 2.0


def startup(robots: int, cache: Path, server: bool, out: Path) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "HUNT_AGENT_SERVER": "1" if server else "0"}
    cmd = [sys.executable, "-m", "tools", "up", "hunt", "--robots", str(robots), "--duration", str(DURATION_S),
           "--json", "--record", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    if r.returncode != 0:
        raise SystemExit(f"hunt up failed ({r.returncode}):\n{r.stderr[-3000:]}")
    summary = json.loads(r.stdout)
    return {"startup_s": summary["startup_s"], "late": summary["messages"]["late"],
            "compile_lines": sum("compiled the estimator kernels" in ln for ln in r.stderr.splitlines())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--robots", type=int, nargs="+", default=[4, 32])
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    results: dict[str, list] = {}
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as tmp:
        tmp = Path(tmp)
        n = 0
        for rep in range(args.repeat):
            for robots in args.robots:
                for server in (True, False):  # interleaved: both see the same machine
                    mode = "server" if server else "baseline"
                    n += 1
                    cache = tmp / f"cache-{n}"  # empty: the cold run compiles, the warm one loads
                    for state in ("cold", "warm"):
                        r = startup(robots, cache, server, tmp / f"run-{n}-{state}.mcap")
                        key = f"N={robots} {state} {mode}"
                        results.setdefault(key, []).append(r)
                        print(f"[{rep}] {key}: startup {r['startup_s']:.2f} s, late {r['late']}, "
                              f"compile lines {r['compile_lines']}", file=sys.stderr, flush=True)
    table = {}
    print(f"\nhunt up start-up (median of {args.repeat}; samples in s)")
    for robots in args.robots:
        for state in ("cold", "warm"):
            row = {}
            for mode in ("server", "baseline"):
                samples = [r["startup_s"] for r in results[f"N={robots} {state} {mode}"]]
                row[mode] = {"median_s": statistics.median(samples), "samples_s": samples}
            ratio = row["baseline"]["median_s"] / row["server"]["median_s"]
            table[f"N={robots} {state}"] = {**row, "baseline_over_server": ratio}
            print(f"  N={robots:>2} {state}: server {row['server']['median_s']:5.2f} s "
                  f"{[round(x, 2) for x in row['server']['samples_s']]}, baseline {row['baseline']['median_s']:5.2f} s "
                  f"{[round(x, 2) for x in row['baseline']['samples_s']]}  ({ratio:.1f}x)")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine(), "startup": table}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
