"""Runtime benchmarks of issue 3, each as a ratio against a baseline measured in the same run.

    python3 -m benchmarks.bench_runtime [--quick] [--sizes 4,8,...] [--parts lockstep,floor,realtime]
                                        [--pairs R] [--json FILE]

1. lockstep 4-robot 120 s hunt over Zenoh (`hunt up`) vs the in-process run (`tools.sim`):
   real-time factor and wall-time ratio;
2. lockstep ticks/s for N = 4, 8, 16, 32, 48 robots vs the transport floor (echo agents, no math,
   benchmarks.echo_floor) with the same N; with --pairs R, R floor/lockstep pairs per N, run
   alternately, each pair's ratio and their median (this host's speed drifts by a quarter
   within minutes: a pair measured back to back shares its minute);
3. realtime clock at 20 Hz for N = 4, 8, 16, 32, 48: fraction of late commands and control-loop
   latency p50/p99 (world sends sense -> receives actuate);
4. (`--parts cpu`, not in the default set) CPU per tick of every process of a lockstep and a
   realtime run, by kind (agents, world, router, launcher), over CPU_WINDOW_S of its steady
   state, from /proc: what the ticks/s and latencies above are made of, and a measure that
   moves less than they do with this host's speed.
wall times are the world's tick loop (Stats.wall_s), without process start-up.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from benchmarks._machine import machine, processes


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
    ap.add_argument("--pairs", type=int, default=1, metavar="R",
                    help="floor part: R floor/lockstep pairs per robot count, alternating; the ratio "
                         "is their median (default: 1)")
    ap.add_argument("--parts", default="lockstep,floor,realtime",
                    help="which to run, comma-separated (default: lockstep,floor,realtime; also: cpu)")
    args = ap.parse_args(argv)
    if args.pairs < 1:
        ap.error(f"--pairs must be >= 1 (got {args.pairs})")
    try:
        sizes = [int(x) for x in args.sizes.split(",")]
    except ValueError:
        ap.error(f"--sizes: expected robot counts separated by commas, e.g. 4,32 (got {args.sizes!r})")
    if any(n < 1 for n in sizes):
        ap.error(f"--sizes: every robot count must be >= 1 (got {args.sizes!r})")
    parts = set(args.parts.split(","))
    known = {"lockstep", "floor", "realtime", "cpu"}
    if not parts <= known:
        ap.error(f"--parts: unknown part(s) {sorted(parts - known)}")
    dur = 30.0 if args.quick else 120.0
    res: dict = {"machine": machine(), "command": " ".join(["python3 -m benchmarks.bench_runtime", *(argv or sys.argv[1:])])}

    if "lockstep" in parts:
        lockstep_vs_inprocess(res, dur)
    if "floor" in parts:
        vs_floor(res, sizes, args.quick, args.pairs)
    if "realtime" in parts:
        realtime(res, sizes, args.quick)
    if "cpu" in parts:
        cpu_per_tick(res, sizes, args.quick)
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


def vs_floor(res: dict, sizes: list[int], quick: bool, pairs: int = 1) -> None:
    """2. ticks/s vs the echo floor: `pairs` floor/lockstep pairs per size, each pair back to
    back; the row's ratio is the median of the pairs' ratios (with one pair: that pair's)."""
    from benchmarks.echo_floor import measure

    floor_rows = []
    for n in sizes:
        ticks = 1000 if quick else 2000
        d = 10.0 if quick else 30.0
        runs = []
        for _ in range(pairs):
            fl = measure(n, ticks)
            r = hunt_up(n, d, "lockstep")
            tps = (round(d / 0.05) + 1) / r["wall_s"]
            runs.append({"floor_ticks_per_s": fl["ticks_per_s"], "floor_p50_ms": fl["p50_ms"],
                         "floor_p99_ms": fl["p99_ms"], "runtime_ticks_per_s": tps,
                         "ratio": tps / fl["ticks_per_s"], "runtime_latency_ms": r["messages"]["latency_ms"]})
            print(json.dumps({"robots": n, **runs[-1]}), file=sys.stderr)
        mid = sorted(runs, key=lambda x: x["ratio"])[(len(runs) - 1) // 2]  # the lower median
        row = {"robots": n, **mid}
        if pairs > 1:
            row["pairs"] = [round(x["ratio"], 4) for x in runs]
        floor_rows.append(row)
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


CPU_WINDOW_S = 10.0  # s of steady state the CPU counters are read over (5 s with --quick)
CPU_SETTLE_S = 3.0  # s after the last agent appeared before the window opens


def _descendants(root: int) -> dict[int, tuple[str, int]]:
    """pid -> (kind, utime + stime in clock ticks) of every live descendant of `root` and of
    root itself (the launcher). Kinds by process name: hunt-agent, hunt-agent-srv, or the
    `tools <verb>` of the command line."""
    kids: dict[int, list[int]] = {}
    info: dict[int, tuple[str, int]] = {}
    for pid, proc in processes().items():
        kids.setdefault(proc["ppid"], []).append(pid)
        comm, words = proc["comm"], proc["argv"]
        if comm in ("hunt-agent", "hunt-agent-srv"):
            kind = "agent" if comm == "hunt-agent" else "agent-server"
        elif "tools" in words[:-1]:
            verb = words[words.index("tools") + 1]
            kind = "launcher" if verb == "up" else verb
        elif any("resource_tracker" in w for w in words):
            kind = "resource-tracker"  # multiprocessing's, beside the agents' fork server
        else:
            kind = comm
        info[pid] = (kind, proc["cpu_ticks"])
    out, todo = {}, [root]
    while todo:
        pid = todo.pop()
        if pid in info:
            out[pid] = info[pid]
        todo.extend(kids.get(pid, ()))
    return out


def cpu_run(robots: int, duration: float, clock: str, window_s: float) -> dict:
    """CPU ms per tick by process kind over `window_s` of a run's steady state."""
    cmd = [sys.executable, "-m", "tools", "up", "hunt", "--robots", str(robots), "--duration", str(duration),
           "--clock", clock, "--json", "--no-record"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    hz = os.sysconf("SC_CLK_TCK")
    deadline = time.monotonic() + 120  # every agent started (else the window check below says so)
    while time.monotonic() < deadline and p.poll() is None:
        if sum(1 for k, _ in _descendants(p.pid).values() if k == "agent") >= robots:
            break
        time.sleep(0.1)
    time.sleep(CPU_SETTLE_S)
    a, t_a = _descendants(p.pid), time.monotonic()
    time.sleep(window_s)
    b, t_b = _descendants(p.pid), time.monotonic()
    out, err = p.communicate(timeout=900)
    if p.returncode != 0:
        raise SystemExit(f"hunt up failed ({p.returncode}):\n{err[-2000:]}")
    r = json.loads(out)
    ticks_total = round(duration / 0.05) + 1
    if b.keys() - a.keys() or len(b) < robots + 3:
        raise SystemExit(f"cpu: the window of {window_s:g} s did not fall inside the run "
                         f"({len(b)} processes at its end); give it a longer --duration")
    rate = 20.0 if clock == "realtime" else ticks_total / r["wall_s"]
    ticks = (t_b - t_a) * rate
    kinds: dict[str, float] = {}
    for pid, (kind, cpu) in b.items():
        kinds[kind] = kinds.get(kind, 0.0) + (cpu - a[pid][1]) / hz
    n_agents = sum(1 for k, _ in b.values() if k == "agent")
    row = {"robots": robots, "clock": clock, "ticks_in_window": round(ticks),
           "ms_per_tick": {k: round(v / ticks * 1e3, 3) for k, v in sorted(kinds.items())},
           "total_ms_per_tick": round(sum(kinds.values()) / ticks * 1e3, 3),
           "agent_ms_per_tick_each": round(kinds.get("agent", 0.0) / ticks * 1e3 / max(1, n_agents), 3),
           "ticks_per_s": rate, "late": r["messages"]["late"], "latency_ms": r["messages"]["latency_ms"]}
    return row


def cpu_per_tick(res: dict, sizes: list[int], quick: bool) -> None:
    """4. CPU per tick by process kind, lockstep and realtime 20 Hz."""
    window = CPU_WINDOW_S / 2 if quick else CPU_WINDOW_S
    rows = []
    for n in sizes:
        # lockstep: start-up + settle + window twice over at ~1600 / N ticks/s on 2 cores
        lock_s = max(60.0, 0.05 * (window + 3 * CPU_SETTLE_S) * 3200.0 / n)
        for clock, dur in (("lockstep", lock_s), ("realtime", window + 3 * CPU_SETTLE_S + 2.0)):
            row = cpu_run(n, dur, clock, window)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
    res["cpu_per_tick"] = rows


if __name__ == "__main__":
    sys.exit(main())
