"""When each robot's command of a realtime tick is sent, stamped by the router and seen by an
idle watcher, measured from the moment the tick's first sense left the world.

    python3 -m benchmarks.tick_arrivals --robots 48 --duration 6 --ticks 0-7,100-103

Starts a router, a realtime world and N agents as separate processes (as the tests do) and a
session of its own that subscribes to every sense and actuate of the run. Per tick it prints
min / median / max over the robots of three instants, in ms after the tick's first sense
left (the world's stamp):
  agent     the agent's stamp on its command (when it sent it);
  router    the router's timestamp of the sample (when the router took it in);
  watcher   when this process received it.
and the same for the senses (router, watcher). All clocks are this machine's. It also prints
the world's exit line on lateness. Issue 15 (docs/BENCHMARKS.md, session 15): with 48 agents on
2 cores, every receiver, an idle one included, gets a tick's commands in a burst well after
the router took them in: each waits for a core behind the agents that are computing.
"""

from __future__ import annotations

import argparse
import collections
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

from agent import protocol as P
from tests.runtime_helpers import Procs, client_session, loopback_endpoint


def ticks_arg(text: str) -> set[int]:
    """'0-7,100-103' -> {0..7, 100..103}."""
    out: set[int] = set()
    for part in text.split(","):
        a, _, b = part.partition("-")
        try:
            lo, hi = int(a), int(b or a)
        except ValueError:
            raise argparse.ArgumentTypeError(f"--ticks: {part!r} is not K or K-L") from None
        if lo < 0 or hi < lo:
            raise argparse.ArgumentTypeError(f"--ticks: {part!r} is not an increasing range of ticks >= 0")
        out.update(range(lo, hi + 1))
    return out


def _spread(values: list[float]) -> str:
    v = sorted(x for x in values if x == x)
    return f"{v[0]:.1f} / {v[len(v) // 2]:.1f} / {v[-1]:.1f}" if v else "-"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=48, help="agents (default 48)")
    ap.add_argument("--duration", type=float, default=6.0, help="simulated s, realtime at rate 1 (default 6)")
    ap.add_argument("--ticks", type=ticks_arg, default=ticks_arg("0-7,100-103"),
                    help="which ticks to report, e.g. 0-7,100-103 (the default)")
    args = ap.parse_args(argv)
    if args.robots < 1:
        ap.error("--robots must be at least 1")
    run, rows, lock = "arrivals", [], threading.Lock()

    def watch(kind: str, cls):
        def cb(sample) -> None:
            now = time.time_ns()
            msg, _, stamp = P.decode(sample.payload.to_bytes(), cls)
            if msg.k in args.ticks:
                ts = sample.timestamp
                at = ts.get_time().timestamp() * 1e9 if ts is not None else float("nan")
                with lock:
                    rows.append((kind, msg.k, stamp, at, now))
        return cb

    with tempfile.TemporaryDirectory() as tmp, Procs(Path(tmp)) as procs:
        ep = loopback_endpoint()
        procs.router(ep)
        session = client_session(ep)
        try:
            subs = [session.declare_subscriber(P.key_robot(run, "*", "sense"), watch("sense", P.Sense)),
                    session.declare_subscriber(P.key_robot(run, "*", "actuate"), watch("actuate", P.Actuate))]
            world = procs.start("world", "world", "hunt", "--connect", ep, "--run", run, "--robots", str(args.robots),
                                "--duration", f"{args.duration:g}", "--clock", "realtime")
            agents = [procs.start(f"agent{i}", "agent", "--connect", ep, "--run", run, "--id", str(i))
                      for i in range(args.robots)]
            if world.wait(120 + 2 * args.duration) != 0:
                print(world.stderr()[-2000:], file=sys.stderr)
                return 1
            for a in agents:
                a.wait(30)
            for sub in subs:
                sub.undeclare()
        finally:
            session.close()
        err = world.stderr()
    late = re.search(r"late \d+ \(stale arrivals \d+\)[^,]*(, \d+ of them with every robot late)?", err)
    print(f"world: {late.group(0) if late else 'no late line'} ({args.robots} robots, {args.duration:g} s)")
    first: dict[int, int] = {}
    for kind, k, stamp, _, _ in rows:
        if kind == "sense":
            first[k] = min(first.get(k, stamp), stamp)
    by = collections.defaultdict(list)
    for kind, k, stamp, at, now in rows:
        if k in first:
            t0 = first[k]
            by[(kind, k)].append(((stamp - t0) / 1e6, (at - t0) / 1e6, (now - t0) / 1e6))
    print("ms after the tick's first sense left: min / median / max over the robots")
    print(f"{'tick':>5} {'n':>3}  {'command: agent sent':>22}  {'router took':>22}  {'watcher got':>22}  "
          f"{'sense: router took':>22}  {'watcher got':>22}")
    for k in sorted(first):
        a, s = by[("actuate", k)], by[("sense", k)]
        print(f"{k:>5} {len(a):>3}  {_spread([x[0] for x in a]):>22}  {_spread([x[1] for x in a]):>22}  "
              f"{_spread([x[2] for x in a]):>22}  {_spread([x[1] for x in s]):>22}  {_spread([x[2] for x in s]):>22}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
