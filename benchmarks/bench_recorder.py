"""Recorder benchmark of issue 4: does `hunt record` keep up with N robots at 20 Hz?

    python3 -m benchmarks.bench_recorder [--robots 32] [--duration 60] [--keep DIR] [--json FILE]

1. live: a router, the recorder, the world (realtime clock, dt = 0.05 s, rate 1: 20 ticks
   per wall second) and N agents as separate processes, like `hunt up` starts them;
2. replay: the raw messages of that recording published again, tick by tick at 20 Hz, by
   this one process to a fresh recorder (the same message mix and rate without N agent
   processes competing with the recorder for the cores);
3. handler cost: the recorder's per-message work (decode, protobuf, Foxglove, MCAP) replayed in
   this process with no network, µs per message.
Measured for 1 and 2:
  * dropped messages: per key, the senders' sequence numbers in the file must be contiguous
    (sense, actuate, radio, estimate, truth), every tick's truth is there, and each robot has
    one sense, actuate, radio and estimate per tick it was live (from the truth);
  * the recorder's CPU share: utime + stime from /proc/<pid>/stat over the run (first running
    clock to the "done" clock; replay: first to last tick), over its wall time (1.0 = a core);
  * lag: the recorder's largest inbox backlog and receive-to-write delay (end metadata);
  * the file: MB per simulated minute, chunks, largest chunk.
Exit status 1 if anything was dropped or rejected.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import defaultdict
from pathlib import Path

from agent import protocol as P
from benchmarks._machine import machine
from agent.transport import open_session
from tools import mcap_io as M
from tools.launcher import free_port, wait_listening
from tools.recorder import key_recorder_alive

CONTIGUOUS = ("sense", "actuate", "radio", "estimate", "truth")
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_ticks(pid: int) -> int | None:
    """utime + stime of `pid` in clock ticks, from /proc/<pid>/stat (None once it is gone)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return int(fields[11]) + int(fields[12])  # fields 14 and 15 of stat(5)


class Procs:
    def __init__(self, out: Path):
        self.out, self.items = out, []

    def start(self, name: str, *args) -> subprocess.Popen:
        err = open(self.out / f"{name}-{len(self.items)}.err", "wb")  # noqa: SIM115 - kept for the run
        p = subprocess.Popen([sys.executable, "-m", "tools", *map(str, args)], stdin=subprocess.DEVNULL,
                             stdout=err, stderr=err)
        self.items.append((name, p))
        return p

    def close(self) -> None:
        for _, p in self.items:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        t_end = time.monotonic() + 10
        for _, p in self.items:
            try:
                p.wait(timeout=max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def analyse(path: Path, duration_s: float) -> dict:
    with M.open_recording(path) as rec:
        seqs: dict[str, list[int]] = defaultdict(list)
        live_ticks: dict[int, int] = defaultdict(int)
        per_robot: dict[tuple[int, str], int] = defaultdict(int)
        truth = raw = 0
        late = None
        for m in rec.messages():
            raw += m.schema.startswith("hunt.") and m.schema != M.LIVELINESS_SCHEMA
            kind = m.topic.rsplit("/", 1)[-1]
            if m.schema.startswith("hunt.") and kind in CONTIGUOUS and m.schema != "hunt.Liveliness":
                seqs[m.topic].append(m.sequence)
                rid = P.robot_from_key(m.topic)
                if rid is not None:
                    per_robot[(rid, kind)] += 1
            if m.schema == "hunt.Truth":
                truth += 1
                for r in M.decode_message(m).robots:
                    live_ticks[r] += 1
            if m.schema == "hunt.Stats" and m.topic.endswith("/world/stats"):
                late = M.decode_message(m).late
        summary = rec.summary()
        end = rec.end_metadata or {}
        sc = rec.scenario()
    gaps = 0
    for s in seqs.values():
        s = sorted(s)
        gaps += (s[-1] - s[0] + 1 - len(set(s))) + (len(s) - len(set(s)))
    short = sum(max(0, live_ticks[r] - per_robot[(r, k)]) for r in live_ticks for k in ("sense", "actuate", "radio", "estimate"))
    size = path.stat().st_size
    return {
        "messages": summary.statistics.message_count,
        "raw_messages": raw,
        "channels": len(summary.channels),
        "chunks": len(summary.chunk_indexes),
        "largest_chunk_bytes": max(c.uncompressed_size for c in summary.chunk_indexes),
        "file_bytes": size,
        "mb_per_sim_minute": size / 1e6 / (duration_s / 60.0),
        "mb_per_robot_minute": size / 1e6 / (duration_s / 60.0) / max(1, len(live_ticks)),
        "truth_ticks": truth,
        "expected_ticks": sc.run.steps + 1,
        "sequence_gaps": gaps,
        "missing_per_robot_messages": short,
        "dropped": gaps + short + (sc.run.steps + 1 - truth),
        "recorder_rejected": int(end.get("rejected", "-1")),
        "recorder_max_backlog": int(end.get("max_backlog", "-1")),
        "recorder_max_lag_s": float(end.get("max_lag_s", "nan")),
        "recorder_cpu_s_total": float(end.get("cpu_s", "nan")),
        "world_late_commands": late,
    }


def handler_cost(path: Path, scratch: Path, limit: int = 40_000) -> dict:
    """CPU time of the recorder's per-message work alone (decode, protobuf, Foxglove, MCAP), by
    replaying the first `limit` raw messages of the recording through Recorder.handle on one
    core with nothing else running: what the recorder needs when it gets the CPU."""
    from tools.recorder import _DATA, Recorder

    items = []
    with M.open_recording(path) as rec:
        run, sc, clock = rec.run, rec.scenario(), rec.clock
        for m in rec.messages():
            if m.schema.startswith("hunt.") and m.schema != M.LIVELINESS_SCHEMA:
                msg = M.decode_message(m)
                items.append((_DATA, m.log_time, m.topic, P.encode(msg, m.sequence, m.publish_time)))
                if len(items) >= limit:
                    break
    # no age limit: the replayed receive times are old, every message would be shed as stale
    r = Recorder(str(scratch), run, "unused", sc, clock, max_age_s=1e9)
    f = r.open_file()
    t0 = time.process_time()
    for item in items:
        r.handle(item)
    r.writer.finish({})
    cpu = time.process_time() - t0
    f.close()
    scratch.unlink()
    return {"replayed_messages": len(items), "handler_us_per_message": cpu / len(items) * 1e6}


def replay_ticks(path: Path) -> tuple[list[list[tuple[str, bytes]]], str]:
    """The raw messages of a recording as msgpack payloads, grouped by tick (the `k` of each
    message; one without, e.g. a log line, goes with the tick of the message before it; the
    world sends its clock once per simulated second, so the clock cannot mark ticks), and the
    run name."""
    ticks: dict[int, list[tuple[str, object, int]]] = {}
    k = 0
    with M.open_recording(path) as rec:
        run = rec.run
        for m in rec.messages():
            if not m.schema.startswith("hunt.") or m.schema == M.LIVELINESS_SCHEMA:
                continue
            msg = M.decode_message(m)
            k = getattr(msg, "k", k)
            ticks.setdefault(k, []).append((m.topic, msg, m.sequence))
    return [ticks[k] for k in sorted(ticks)], run


def replay(path: Path, robots: int, duration_s: float, tmp: Path) -> dict:
    """The recorded traffic of a live run published again at 20 ticks per wall second by one
    process, to a fresh recorder: the recorder's own CPU share and lag at that message rate,
    without 32 agent processes competing for the cores."""
    import zenoh

    ticks, old_run = replay_ticks(path)
    run = f"replay-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    old_root, new_root = P.key_root(old_run), P.key_root(run)
    out_path = tmp / "replay.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    procs = Procs(tmp)
    session = None
    try:
        router = procs.start("router-replay", "router", "--listen", ep)
        if not wait_listening(ep, 15.0, router):
            raise SystemExit("the router did not come up")
        session = open_session("client", connect=[ep])
        rec = procs.start("recorder-replay", "record", out_path, "hunt", "--robots", robots, "--duration",
                          duration_s, "--connect", ep, "--run", run, "--clock", "realtime")
        t_end = time.monotonic() + 30
        while not any(r.ok is not None for r in session.liveliness().get(key_recorder_alive(run), timeout=0.5)):
            if time.monotonic() > t_end or rec.poll() is not None:
                raise SystemExit("the recorder did not get ready")
        pubs: dict[str, object] = {}
        period = 0.05
        c0 = cpu_ticks(rec.pid)
        t0 = time.monotonic()
        for k, tick in enumerate(ticks):
            now_ns = time.time_ns()
            for topic, msg, seq in tick:
                key = new_root + topic[len(old_root):]
                pub = pubs.get(key)
                if pub is None:
                    pub = pubs[key] = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                pub.put(P.encode(msg, seq, now_ns))
            delay = t0 + (k + 1) * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        t1 = time.monotonic()
        c1 = cpu_ticks(rec.pid)
        if rec.wait(timeout=120) != 0:
            raise SystemExit(f"the replay recorder failed ({rec.returncode}); see {tmp}")
        res = analyse(out_path, duration_s)
        return {
            "ticks": len(ticks),
            "wall_s": t1 - t0,
            "publisher_kept_20_hz": (t1 - t0) <= len(ticks) * period * 1.05,
            "recorder_cpu_share_of_one_core": (c1 - c0) / CLK_TCK / (t1 - t0),
            **{k: res[k] for k in ("raw_messages", "dropped", "sequence_gaps", "missing_per_robot_messages",
                                   "recorder_rejected", "recorder_max_backlog", "recorder_max_lag_s",
                                   "file_bytes", "mb_per_sim_minute", "mb_per_robot_minute",
                                   "largest_chunk_bytes")},
        }
    finally:
        if session is not None:
            session.close()
        procs.close()


def bench(robots: int, duration_s: float, rate: float, keep: Path | None) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench-recorder-")) if keep is None else keep
    tmp.mkdir(parents=True, exist_ok=True)
    ep = f"tcp/127.0.0.1:{free_port()}"
    run = f"bench-rec-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    path = tmp / "bench.mcap"
    procs = Procs(tmp)
    session = None
    try:
        router = procs.start("router", "router", "--listen", ep)
        if not wait_listening(ep, 15.0, router):
            raise SystemExit("the router did not come up")
        session = open_session("client", connect=[ep])
        marks: dict[str, tuple[float, int | None]] = {}
        rec_pid: list[int] = []
        done = threading.Event()

        def on_clock(sample):
            msg, _, _ = P.decode(sample.payload.to_bytes(), P.Clock)
            if msg.state == "running" and "start" not in marks:
                marks["start"] = (time.monotonic(), cpu_ticks(rec_pid[0]))
            elif msg.state == "done" and "end" not in marks:
                marks["end"] = (time.monotonic(), cpu_ticks(rec_pid[0]))
                done.set()

        sub = session.declare_subscriber(P.key_world(run, "clock"), on_clock)
        common = ["--connect", ep, "--run", run]
        rec = procs.start("recorder", "record", path, "hunt", "--robots", robots, "--duration", duration_s,
                          *common, "--clock", "realtime")
        rec_pid.append(rec.pid)
        t_end = time.monotonic() + 30
        while not any(r.ok is not None for r in session.liveliness().get(key_recorder_alive(run), timeout=0.5)):
            if time.monotonic() > t_end or rec.poll() is not None:
                raise SystemExit("the recorder did not get ready")
        world = procs.start("world", "world", "hunt", "--robots", robots, "--duration", duration_s, *common,
                            "--clock", "realtime", "--rate", rate, "--start-timeout-s", 180)
        for _ in range(robots):
            procs.start("agent", "agent", *common, "--join-timeout-s", 180)
        if world.wait(timeout=duration_s / rate + 600) != 0:
            raise SystemExit(f"the world failed ({world.returncode}); see {tmp}")
        done.wait(timeout=10)
        if rec.wait(timeout=120) != 0:
            raise SystemExit(f"the recorder failed ({rec.returncode}); see {tmp}")
        sub.undeclare()
        (t0, c0), (t1, c1) = marks["start"], marks["end"]
        out = analyse(path, duration_s)
        out.update(handler_cost(path, tmp / "replay.mcap"))
        out.update({
            "robots": robots,
            "duration_s": duration_s,
            "rate": rate,
            "tick_hz": rate / 0.05,
            "run_wall_s": t1 - t0,
            "recorder_cpu_s_run": (c1 - c0) / CLK_TCK,
            "recorder_cpu_share_of_one_core": (c1 - c0) / CLK_TCK / (t1 - t0),
            # what the per-message work alone needs at the run's message rate
            "handler_cpu_share_needed": out["handler_us_per_message"] * 1e-6 * out["raw_messages"] / (t1 - t0),
            "file": str(path),
        })
        return out
    finally:
        if session is not None:
            session.close()
        procs.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=32)
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default: 60)")
    ap.add_argument("--rate", type=float, default=1.0, help="simulated seconds per wall second (default: 1)")
    ap.add_argument("--keep", metavar="DIR", help="write the recording and logs into DIR (default: a temp dir)")
    ap.add_argument("--json", metavar="FILE", help="also write the result as JSON")
    args = ap.parse_args(argv)
    keep = Path(args.keep) if args.keep else None
    live = bench(args.robots, args.duration, args.rate, keep)
    result = {"machine": machine(), "live": live,
              "replay": replay(Path(live["file"]), args.robots, args.duration, Path(live["file"]).parent)}
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    ok = all(result[part]["dropped"] == 0 and result[part]["recorder_rejected"] == 0 for part in ("live", "replay"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
