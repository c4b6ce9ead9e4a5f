"""Recording size of issue 13: bytes per robot-minute at 4, 16 and 32 robots, and what fills them.

    python3 -m benchmarks.bench_recording_size [--robots 4 16 32] [--duration 30] [--keep DIR] [--json FILE]
        [--clock lockstep|realtime] [--rate X]
    python3 -m benchmarks.bench_recording_size --replay FILE.mcap [...] [--keep DIR] [--json FILE]

For each N: `hunt up hunt --robots N --duration D --clock lockstep --record F`
(lockstep: the same run, message for message, on any build and machine load), then from F:
  * MB per robot-minute = file bytes / 1e6 / (N x D / 60), and per simulated minute;
  * per schema: messages, body bytes, and bytes after zstd in 64 KiB blocks of that schema
    alone (what each schema costs compressed; the file's mixed chunks compress a little worse);
  * the recorder's CPU seconds for the whole run (its end metadata, `os.times()`), per
    simulated minute, and what it shed (`shed`, `max_lag_s`): a lockstep run goes as fast as
    the agents allow, and a recorder starved of CPU (a loaded machine, 32 robots) sheds what
    waited longer than 1 s; such a file is not the whole run, its size says nothing (a
    warning on stderr). `--clock realtime --rate 0.5` paces the world instead (the runs then
    differ in their late commands, not in what is sent).
It reads the file with the mcap library only, so it measures files of any format version
(run it from a checkout of another commit to get that commit's numbers).

`--replay`: no run; each recording's messages (liveliness tokens and raw channels, in the
order they were written, with their receive times, stamps and sequences) go through this
build's `Recorder.handle` in this process, without its age limit, into a new file, which is
measured as above; `handler_cpu_s` is the process CPU time of that. The same messages on
two builds (run it with the other build's checkout first on PYTHONPATH): a file size that no
machine load spoils (a loaded machine starves a recorder at 32 robots; see above).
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
    shed = int(end.get("shed", "0"))
    return {
        "robots": robots,
        "duration_s": duration_s,
        "file_bytes": size,
        "mb_per_robot_minute": size / 1e6 / (robots * minutes),
        "mb_per_sim_minute": size / 1e6 / minutes,
        "recorder_cpu_s": cpu,
        "recorder_cpu_s_per_sim_minute": cpu / minutes,
        "recorder_shed": shed,
        "recorder_max_lag_s": float(end.get("max_lag_s", "nan")),
        "messages": sum(counts.values()),
        "per_schema": per_schema,
    }


def run(robots: int, duration_s: float, out: Path, clock: str = "lockstep", rate: float = 1.0) -> dict:
    path = out / f"size-{robots}.mcap"
    cmd = [sys.executable, "-m", "tools", "up", "hunt", "--robots", str(robots), "--duration", str(duration_s),
           "--clock", clock, "--record", str(path)]
    if clock == "realtime":
        cmd += ["--rate", str(rate)]
    t0 = time.monotonic()
    p = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=1800, check=False)
    if p.returncode != 0:
        raise SystemExit(f"`{' '.join(cmd)}` failed ({p.returncode}):\n{p.stderr[-2000:]}")
    res = measure(path, robots, duration_s)
    res["up_wall_s"] = time.monotonic() - t0
    res["file"] = str(path)
    res["clock"] = clock if clock == "lockstep" else f"realtime x{rate:g}"
    if res["recorder_shed"]:
        print(f"warning: {robots} robots: the recorder shed {res['recorder_shed']} messages (max lag "
              f"{res['recorder_max_lag_s']} s): the file is not the whole run", file=sys.stderr)
    return res


def replay(src: Path, out: Path) -> dict:
    """Re-record the messages of `src` with this build's Recorder (module docstring)."""
    from agent import protocol as P
    from tools import mcap_io as M
    from tools.recorder import _ALIVE, _DATA, Recorder

    items = []
    with M.open_recording(src) as rec:
        run_name, sc, clock = rec.run, rec.scenario(), rec.clock
        with open(src, "rb") as fh:  # the file's write order, not log_time order
            reader = make_reader(fh)
            raw = [(s.name if s else "", c.topic, m.log_time, m.publish_time, m.sequence, m.data,
                    c.message_encoding, s.data if s else None)
                   for s, c, m in reader.iter_messages(log_time_order=False)]
    for name, topic, log_ns, pub_ns, seq, data, enc, sdata in raw:
        if name == M.LIVELINESS_SCHEMA:
            alive = M.HPB.decode_liveliness(data) if enc == "protobuf" else json.loads(data)["alive"]
            items.append((_ALIVE, log_ns, topic, (alive, False)))
        elif name.startswith("hunt."):
            m = M.RawMessage(name, topic, log_ns, pub_ns, seq, data, enc)
            if sdata is not None and "schema_data" in M.RawMessage.__dataclass_fields__:
                m.schema_data = sdata
            msg = M.decode_message(m)
            items.append((_DATA, log_ns, topic, P.encode(msg, seq, pub_ns)))
    path = out / f"replay-{src.stem}.mcap"
    r = Recorder(str(path), run_name, "unused", sc, clock, max_age_s=1e9)
    f = r.open_file()
    t0 = time.process_time()
    for item in items:
        r.handle(item)
    r.writer.finish(r._end_metadata())
    cpu = time.process_time() - t0
    f.close()
    res = measure(path, sc.run.robots, sc.run.duration_s)
    res.update(source=str(src), file=str(path), handler_cpu_s=cpu, replayed_messages=len(items))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[4, 16, 32])
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds (default: 30)")
    ap.add_argument("--keep", metavar="DIR", help="write the recordings into DIR (default: a temp dir)")
    ap.add_argument("--json", metavar="FILE", help="also write the result as JSON")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--rate", type=float, default=1.0, help="realtime: simulated s per wall s (default: 1)")
    ap.add_argument("--replay", metavar="FILE", nargs="+", type=Path,
                    help="re-record these recordings with this build instead of running (module docstring)")
    args = ap.parse_args(argv)
    out = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-size-"))
    out.mkdir(parents=True, exist_ok=True)
    if args.replay:
        result = {"machine": machine(), "replays": [replay(src, out) for src in args.replay]}
    else:
        result = {"machine": machine(),
                  "runs": [run(n, args.duration, out, args.clock, args.rate) for n in args.robots]}
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
