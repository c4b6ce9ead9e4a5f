"""Soak of issue 6: a long realtime `hunt up` run, resident memory of every process over time.

    python3 -m benchmarks.soak [--robots 8] [--minutes 30] [--json FILE]

Runs `hunt up hunt --robots N --duration <minutes*60> --clock realtime --json --no-record`,
finds its children (router, world, agents: processes whose parent is the `hunt up` process),
samples VmRSS from /proc/<pid>/status of each, and of the launcher itself, every --every-s
seconds, and reports per process the RSS --baseline-s (1 minute) after the world's first tick
and at the last sample before its last tick, and their ratio, plus the late commands and the
control-loop latency of the summary. Machine load (1-minute load average) is sampled too: the
realtime clock counts a command late when the machine is busy with something else. Criterion
of issue 6: no process of the swarm (router, world, agents) grows by more than GROWTH_LIMIT
after the first minute (the launcher keeps the run's data for its summary, by design: shown,
not judged); late commands within LATE_BUDGET of the robot-ticks (docs/BENCHMARKS.md, "Soak").
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import threading
import time

from benchmarks._machine import machine, processes

GROWTH_LIMIT = 0.10  # issue 6: at most +10 % resident memory after the first minute
LATE_BUDGET = 0.001  # fraction of robot-ticks late, 8 robots at 20 Hz on 2 cores (docs/BENCHMARKS.md)


def rss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for ln in f:
                if ln.startswith("VmRSS:"):
                    return int(ln.split()[1])
    except (OSError, ValueError):
        return None
    return None


def children_of(ppid: int) -> dict[int, str]:
    """pid -> a name (router, world, agent-<id>, recorder, ...) of every child of ppid."""
    out = {}
    for pid, proc in processes().items():
        if proc["ppid"] != ppid:
            continue
        argv = proc["argv"]
        name = "?"
        if "tools" in argv:
            i = argv.index("tools")
            name = argv[i + 1] if i + 1 < len(argv) else "?"
            if name == "agent" and "--id" in argv:
                name = f"agent-{argv[argv.index('--id') + 1]}"
        out[pid] = name
    return out


def zenoh_version() -> str:
    try:
        from importlib.metadata import version

        return version("eclipse-zenoh")
    except Exception:  # noqa: BLE001 - a report field only
        return "?"


def soak(robots: int, minutes: float, every_s: float, baseline_s: float, extra: list[str]) -> dict:
    duration = minutes * 60.0
    cmd = [sys.executable, "-m", "tools", "up", "hunt", "--robots", str(robots), "--duration", f"{duration:g}",
           "--clock", "realtime", "--json", "--no-record", *extra]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err_lines: list[str] = []
    marks: dict[str, float] = {}  # "start" / "done": when the world logged its first / last tick

    def read_err() -> None:
        for ln in proc.stderr:
            err_lines.append(ln)
            if ln.startswith("[world]") and "': starting," in ln:
                marks.setdefault("start", time.monotonic() - t0)
            elif ln.startswith("[world]") and "' done: " in ln:
                marks.setdefault("done", time.monotonic() - t0)

    t_err = threading.Thread(target=read_err, daemon=True)
    t_err.start()
    samples: list[dict] = []  # {"t_s": wall since start, "rss_kb": {name: kb}}
    names: dict[int, str] = {}
    while proc.poll() is None:
        now = time.monotonic() - t0
        kids = children_of(proc.pid)
        names.update(kids)
        row = {"launcher": rss_kb(proc.pid)}
        for pid, name in kids.items():
            row[name] = rss_kb(pid)
        with open("/proc/loadavg") as f:
            load1 = float(f.read().split()[0])
        samples.append({"t_s": round(now, 1), "load1": load1,
                        "rss_kb": {k: v for k, v in row.items() if v is not None}})
        print(f"soak: t={now:7.1f} s " + " ".join(f"{k}={v / 1024:.1f}MB" for k, v in sorted(row.items()) if v),
              file=sys.stderr, flush=True)
        # the first samples come quickly (start-up), then every every_s
        deadline = time.monotonic() + (1.0 if now < 10 else every_s)
        while proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
    out = proc.stdout.read()
    t_err.join(timeout=5)
    wall = time.monotonic() - t0
    summary = json.loads(out) if proc.returncode == 0 and out.strip() else None
    # baseline: the first sample baseline_s after the world's first tick; end: the last sample
    # before the world logged its last tick (after it the world builds its Stats: the latency
    # samples become a numpy array, a transient reported as "after" apart)
    t_start = marks.get("start", 0.0)
    t_done = marks.get("done", wall)
    procs = sorted({n for s in samples for n in s["rss_kb"]})
    table = {}
    for n in procs:
        series = [(s["t_s"], s["rss_kb"][n]) for s in samples if n in s["rss_kb"]]
        base = next(((t, v) for t, v in series if t >= t_start + baseline_s), None)
        during = [(t, v) for t, v in series if t < t_done]
        if base is None or not during:
            table[n] = {"rss_1min_kb": None, "rss_end_kb": None, "growth": None}
            continue
        end = during[-1]
        table[n] = {"rss_1min_kb": base[1], "t_1min_s": base[0], "rss_end_kb": end[1], "t_end_s": end[0],
                    "rss_peak_kb": max(v for t, v in during if t >= base[0]),
                    "rss_after_kb": max((v for t, v in series if t >= t_done), default=None),
                    "growth": end[1] / base[1] - 1.0}
    msgs = (summary or {}).get("messages", {})
    return {
        "command": " ".join(["hunt", *cmd[3:]]),
        "machine": {**machine(), "zenoh": zenoh_version(), "platform": platform.platform(terse=True)},
        "returncode": proc.returncode,
        "wall_s": wall,
        "t_world_start_s": marks.get("start"),
        "t_world_done_s": marks.get("done"),
        "load1_max": max((x["load1"] for x in samples), default=None),
        "summary": summary,
        "late": msgs.get("late"),
        "rejected": msgs.get("rejected"),
        "latency_ms": msgs.get("latency_ms"),
        "rss": table,
        "growth_limit": GROWTH_LIMIT,
        "late_budget": LATE_BUDGET,
        "samples": samples,
        "stderr_tail": err_lines[-40:],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=8, help="robots (default: 8)")
    ap.add_argument("--minutes", type=float, default=30.0, help="simulated = wall minutes at rate 1 (default: 30)")
    ap.add_argument("--every-s", type=float, default=10.0, help="RSS sampling period, s (default: 10)")
    ap.add_argument("--baseline-s", type=float, default=60.0, help="the reference sample, s after start (default: 60)")
    ap.add_argument("--json", metavar="FILE", help="also write the full result (with every sample) to FILE")
    ap.add_argument("extra", nargs="*", help="more `hunt up` arguments (after --)")
    args = ap.parse_args(argv)
    res = soak(args.robots, args.minutes, args.every_s, args.baseline_s, args.extra)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    print(f"command: {res['command']}")
    print(f"machine: {json.dumps(res['machine'])}")
    print(f"exit status {res['returncode']}, wall {res['wall_s']:.0f} s, world ticked from "
          f"{res['t_world_start_s']} s to {res['t_world_done_s']} s, 1-min load average up to {res['load1_max']}")
    robot_ticks = args.robots * (round(args.minutes * 60 / 0.05) + 1)  # the hunt scenario: dt = 0.05 s
    late_fraction = (res["late"] or 0) / robot_ticks
    print(f"late commands: {res['late']} = {late_fraction:.3%} of {robot_ticks} robot-ticks "
          f"(budget {LATE_BUDGET:.1%}), rejected: {res['rejected']}, "
          f"latency ms: {res['latency_ms']}")
    print(f"{'process':<12} {'RSS @1min MB':>13} {'RSS end MB':>11} {'peak MB':>8} {'growth':>8} {'after MB':>9}")
    over = []
    for n, r in res["rss"].items():
        if r["growth"] is None:
            print(f"{n:<12} {'-':>13} {'-':>11} {'-':>8} {'-':>8} {'-':>9}")
            continue
        flag = " > limit" if r["growth"] > GROWTH_LIMIT else ""
        if flag and n != "launcher":
            over.append(n)
        after = f"{r['rss_after_kb'] / 1024:9.1f}" if r["rss_after_kb"] else f"{'-':>9}"
        print(f"{n:<12} {r['rss_1min_kb'] / 1024:13.1f} {r['rss_end_kb'] / 1024:11.1f} "
              f"{r['rss_peak_kb'] / 1024:8.1f} {r['growth'] * 100:7.1f}% {after}{flag}")
    ok = res["returncode"] == 0 and not over and res["late"] is not None and late_fraction <= LATE_BUDGET
    print("soak: " + ("OK" if ok else f"NOT MET (grew: {over or 'none'}, late {res['late']})"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
