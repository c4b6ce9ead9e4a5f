"""The transport floor: the runtime's process layout with trivial echo agents (no math).

    python3 -m benchmarks.echo_floor --robots 4 --ticks 2000

A Python zenoh router, one ticker process (the world's role: per tick it publishes one
sense-sized message to every robot key and waits for one reply from each) and N echo
processes (the agents' role: reply to every message at once). Prints ticks/s and the
per-tick round-trip p50/p99. `benchmarks.bench_runtime` divides the runtime's ticks/s by this.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time

import numpy as np

SENSE_BYTES = 430  # size of a 4-robot Sense message
REPLY_BYTES = 60  # size of an Actuate message


def _session(endpoint: str):
    from agent.transport import open_session

    return open_session("client", connect=[endpoint])


def echo_main(endpoint: str, run: str, robot: int) -> int:
    import zenoh

    s = _session(endpoint)
    pub = s.declare_publisher(f"echo/{run}/robot/{robot}/actuate", congestion_control=zenoh.CongestionControl.BLOCK)
    reply = b"a" * REPLY_BYTES
    stop = threading.Event()
    s.declare_subscriber(f"echo/{run}/robot/{robot}/sense", lambda smp: pub.put(reply))
    s.declare_subscriber(f"echo/{run}/stop", lambda smp: stop.set())
    tok = s.liveliness().declare_token(f"echo/{run}/alive/{robot}")
    stop.wait(600)
    tok.undeclare()
    s.close()
    return 0


def ticker(endpoint: str, run: str, n: int, ticks: int) -> dict:
    import zenoh

    s = _session(endpoint)
    cond = threading.Condition()
    got = [0]

    def on_reply(sample):
        with cond:
            got[0] += 1
            cond.notify()

    s.declare_subscriber(f"echo/{run}/robot/*/actuate", on_reply)
    block = zenoh.CongestionControl.BLOCK
    pubs = [s.declare_publisher(f"echo/{run}/robot/{i}/sense", congestion_control=block) for i in range(n)]
    t_end = time.monotonic() + 60
    while len(list(s.liveliness().get(f"echo/{run}/alive/*", timeout=1.0))) < n:
        if time.monotonic() > t_end:
            raise SystemExit("echo agents did not come up")
        time.sleep(0.1)
    time.sleep(0.5)
    payload = b"s" * SENSE_BYTES
    lat = np.empty(ticks)
    t0 = time.perf_counter()
    for k in range(ticks):
        ts = time.perf_counter()
        with cond:
            got[0] = 0
        for p in pubs:
            p.put(payload)
        with cond:
            while got[0] < n:
                if not cond.wait(timeout=2.0):
                    raise SystemExit(f"tick {k}: only {got[0]} of {n} replies")
        lat[k] = time.perf_counter() - ts
    wall = time.perf_counter() - t0
    s.put(f"echo/{run}/stop", b"")
    time.sleep(0.2)
    s.close()
    return {
        "robots": n,
        "ticks": ticks,
        "ticks_per_s": ticks / wall,
        "p50_ms": float(np.percentile(lat, 50) * 1e3),
        "p99_ms": float(np.percentile(lat, 99) * 1e3),
    }


def measure(n: int, ticks: int) -> dict:
    """Start router + N echo processes, run the ticker here, end every process started."""
    from tools.launcher import free_port, wait_listening

    ep = f"tcp/127.0.0.1:{free_port()}"
    run = f"floor{n}"
    procs = []
    try:
        router = subprocess.Popen([sys.executable, "-m", "tools", "router", "--listen", ep], stderr=subprocess.DEVNULL)
        procs.append(router)
        if not wait_listening(ep, 10, router):
            raise SystemExit("router did not start")
        for i in range(n):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "benchmarks.echo_floor", "--echo", str(i), "--endpoint", ep, "--run", run]
            ))
        return ticker(ep, run, n, ticks)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--echo", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--run", default="floor", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.echo is not None:
        return echo_main(args.endpoint, args.run, args.echo)
    print(json.dumps(measure(args.robots, args.ticks)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
