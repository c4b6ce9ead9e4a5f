"""Recording size of issue 13: bytes per robot-minute at 4, 16 and 32 robots, and what fills them.

    python3 -m benchmarks.bench_recording_size [--robots 4 16 32] [--duration 30] [--keep DIR] [--json FILE]

For each N: `hunt up hunt --robots N --duration D --clock lockstep --record F`
(lockstep: the same run, message for message, on any build and machine load), then from F:
  * MB per robot-minute = file bytes / 1e6 / (N x D / 60), and per simulated minute;
  * per schema: messages, body bytes, and bytes after zstd in 64 KiB blocks of that schema
    alone (what each schema costs compressed; the file's mixed chunks compress a little worse);
  * the recorder's CPU seconds for the whole run (its end metadata, `os.times()`), per
    simulated minute.
It reads the file with the mcap library only, so it measures files of any format version
(run it from a checkout of another commit to get that commit's numbers).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import zstandard
from mcap.reader import make_reader

from benchmarks._machine import machine

BLOCK = 64 * 1024


def measure(path: Path, robots: int, duration_s: float) -> dict:
    bodies: dict[str, bytearray] = defaultdict(bytearray)
    counts: dict[str, int] = defaultdict(int)
    end = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, _, m in reader.iter_messages(log_time_order=False):
            name = schema.name if schema is not None else ""
            bodies[name] += m.data
            counts[name] += 1
        for md in reader.iter_metadata():
            if md.name == "huntswarm.end":
                end = dict(md.metadata)
    z = zstandard.ZstdCompressor()
    per_schema = {}
    for name, blob in sorted(bodies.items(), key=lambda kv: -len(kv[1])):
        zbytes = sum(len(z.compress(bytes(blob[i:i + BLOCK]))) for i in range(0, len(blob), BLOCK))
        per_schema[name] = {"messages": counts[name], "body_bytes": len(blob), "zstd_bytes": zbytes}
    size = path.stat().st_size
    minutes = duration_s / 60.0
    cpu = float(end.get("cpu_s", "nan"))
    return {
        "robots": robots,
        "duration_s": duration_s,
        "file_bytes": size,
        "mb_per_robot_minute": size / 1e6 / (robots * minutes),
        "mb_per_sim_minute": size / 1e6 / minutes,
        "recorder_cpu_s": cpu,
        "recorder_cpu_s_per_sim_minute": cpu / minutes,
        "messages": sum(counts.values()),
        "per_schema": per_schema,
    }


def run(robots: int, duration_s: float, out: Path) -> dict:
    path = out / f"size-{robots}.mcap"
    cmd = [sys.executable, "-m", "tools", "up", "hunt", "--robots", str(robots), "--duration", str(duration_s),
           "--clock", "lockstep", "--record", str(path)]
    t0 = time.monotonic()
    p = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=1800, check=False)
    if p.returncode != 0:
        raise SystemExit(f"`{' '.join(cmd)}` failed ({p.returncode}):\n{p.stderr[-2000:]}")
    res = measure(path, robots, duration_s)
    res["up_wall_s"] = time.monotonic() - t0
    res["file"] = str(path)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[4, 16, 32])
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds (default: 30)")
    ap.add_argument("--keep", metavar="DIR", help="write the recordings into DIR (default: a temp dir)")
    ap.add_argument("--json", metavar="FILE", help="also write the result as JSON")
    args = ap.parse_args(argv)
    out = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-size-"))
    out.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine(), "runs": [run(n, args.duration, out) for n in args.robots]}
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
