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
    if r.returncode != 0:  # e.g. the baseline's 32 cold agents: not all joined within the world's 60 s
        last = [ln for ln in r.stderr.splitlines() if "error" in ln][-2:]
        return {"startup_s": None, "late": None, "compile_lines": None, "failed": " / ".join(last)}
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
                        if r["startup_s"] is None:
                            print(f"[{rep}] {key}: FAILED: {r['failed']}", file=sys.stderr, flush=True)
                            continue
                        print(f"[{rep}] {key}: startup {r['startup_s']:.2f} s, late {r['late']}, "
                              f"compile lines {r['compile_lines']}", file=sys.stderr, flush=True)
    table = {}
    print(f"\nhunt up start-up (median of {args.repeat}; samples in s)")
    for robots in args.robots:
        for state in ("cold", "warm"):
            row = {}
            for mode in ("server", "baseline"):
                runs = results[f"N={robots} {state} {mode}"]
                samples = [r["startup_s"] for r in runs if r["startup_s"] is not None]
                row[mode] = {"median_s": statistics.median(samples) if samples else None, "samples_s": samples,
                             "failed": sum(r["startup_s"] is None for r in runs)}
            a, b = row["baseline"]["median_s"], row["server"]["median_s"]
            ratio = a / b if a is not None and b else None
            table[f"N={robots} {state}"] = {**row, "baseline_over_server": ratio}

            def fmt(m):
                med = "  n/a" if row[m]["median_s"] is None else f"{row[m]['median_s']:5.2f}"
                fail = f", {row[m]['failed']} failed" if row[m]["failed"] else ""
                return f"{med} s {[round(x, 2) for x in row[m]['samples_s']]}{fail}"

            print(f"  N={robots:>2} {state}: server {fmt('server')}, baseline {fmt('baseline')}"
                  + (f"  ({ratio:.1f}x)" if ratio else ""))
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine(), "startup": table}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
