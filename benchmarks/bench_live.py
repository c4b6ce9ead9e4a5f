"""Live-view benchmark of issue 13: what does `--live` cost the recorder and the run?

    python3 -m benchmarks.bench_live [--robots 32] [--duration 30] [--repeat 1] [--json FILE]

Three realtime `hunt up` runs of the same scenario and seed, one after the other:
  off      no --live;
  idle     --live, no client;
  clients  --live with two clients of the Foxglove WebSocket protocol (tests/live_client.py):
           one that subscribes to every channel and reads, one that subscribes to every
           channel and never reads (a stalled client; 4 KiB receive buffer).
Measured per run: late commands and the real-time factor (hunt up's summary), the recorder's
CPU (its end metadata cpu_s, over the run's wall time: 1.0 = a core), its largest
receive-to-write lag, and for `clients` the scene messages the reading client got per second.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._machine import machine
from tests.live_client import LiveClient
from tools.launcher import free_port

REPO = Path(__file__).resolve().parents[1]


def end_metadata(path: Path) -> dict:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for rec in make_reader(f).iter_metadata():
            if rec.name == "huntswarm.end":
                return dict(rec.metadata)
    return {}


def one(mode: str, robots: int, duration: float, tmp: Path) -> dict:
    rec = tmp / f"{mode}.mcap"
    port = free_port()
    argv = [sys.executable, "-m", "tools", "up", "hunt", "--robots", str(robots), "--duration", str(duration),
            "--clock", "realtime", "--record", str(rec), "--json", "--quiet"]
    if mode != "off":
        argv += ["--live", str(port)]
    with open(tmp / f"{mode}.err", "wb") as err:
        up = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL)
        clients = []
        if mode == "clients":
            url = f"ws://127.0.0.1:{port}"
            clients = [LiveClient(url).connect(timeout_s=120), LiveClient(url, read=False, rcvbuf=4096).connect()]
        try:
            out, _ = up.communicate(timeout=duration * 4 + 120)
        except subprocess.TimeoutExpired:
            tree = subprocess.run(["ps", "-o", "pid,ppid,stat,etime,time,args", "--ppid", str(up.pid)],
                                  capture_output=True, text=True).stdout
            up.terminate()
            try:
                up.wait(60)
            except subprocess.TimeoutExpired:
                up.kill()
            raise SystemExit(f"{mode}: hunt up did not end; its children:\n{tree}\n"
                             f"{(tmp / f'{mode}.err').read_text()[-3000:]}") from None
    for c in clients:
        c.close()
    if up.returncode != 0:
        raise SystemExit(f"{mode}: hunt up exited {up.returncode}: {(tmp / f'{mode}.err').read_text()[-2000:]}")
    summary = json.loads(out)
    meta = end_metadata(rec)
    wall = summary["wall_s"]
    row = {
        "mode": mode,
        "late": summary["messages"]["late"],
        "robot_ticks": robots * (round(duration / 0.05) + 1),
        "realtime_factor": round(summary["realtime_factor"], 3),
        "recorder_cpu_s": float(meta.get("cpu_s", "nan")),
        "recorder_max_lag_s": float(meta.get("max_lag_s", "nan")),
        "wall_s": round(wall, 2),
    }
    row["recorder_cpu_share"] = round(row["recorder_cpu_s"] / (wall + summary.get("startup_s", 0.0)), 3)
    if clients:
        scenes = clients[0].of("/foxglove/scene")
        if len(scenes) > 1:
            row["client_scene_hz"] = round((len(scenes) - 1) / (scenes[-1].wall - scenes[0].wall), 1)
        row["client_messages"] = len(clients[0].got)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=32)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--repeat", type=int, default=1, help="rounds of the three runs, interleaved (default: 1)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        for mode in ("off", "idle", "clients") * args.repeat:
            load = os.getloadavg()[0]
            row = one(mode, args.robots, args.duration, Path(tmp))
            row["load_before"] = round(load, 2)
            rows.append(row)
            print(json.dumps(row), flush=True)
            time.sleep(2.0)
    result = {"machine": machine(), "robots": args.robots, "duration_s": args.duration, "runs": rows}
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
