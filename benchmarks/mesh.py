"""Lockstep ticks/s across a mesh of two hosts vs one router (issue 16), same invocation.

    sudo python3 -m benchmarks.mesh [--duration S] [--repeat N] [--json FILE]

Hosts are network namespaces (tests/netns.py, root needed). Both layouts run the 4-robot hunt
with access control, the world and robots 0, 1 on host A:
  one router   robots 2 and 3 on host A too: every process on A's router;
  mesh         robots 2 and 3 on host B, behind B's router, linked to A's by mutual TLS.
No recorder. ticks/s and latency (world sends sense -> receives actuate) from the world's
final log line: its tick loop only, without start-up. The layouts alternate, N times each.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import tempfile
import uuid
from pathlib import Path

from benchmarks._machine import machine
from tests.netns import Hosts
from tests.runtime_helpers import Procs
from tests.test_mesh import TLS_PORT, credentials, hunt_in, linked, router, wait_for

_DONE = re.compile(r"done: (\d+) ticks in ([0-9.]+) s wall.*latency p50 ([0-9.]+) ms p99 ([0-9.]+) ms")


def one_run(hosts: Hosts, creds: Path, out: Path, mesh: bool, duration: float, seed: int) -> dict:
    run = f"bench-{uuid.uuid4().hex[:6]}"
    a, b = hosts.a, hosts.b
    with Procs(out / run) as procs:
        ra = router(procs, a, "router-a", creds, run, cert="a", listen_tls=True)
        if mesh:
            rb = router(procs, b, "router-b", creds, run, cert="b", connect=f"tls/{a.ip}:{TLS_PORT}", user_from=creds)
            wait_for(lambda: linked(ra) and linked(rb), 30.0, "the routers to link")
        scen = ["hunt", "--duration", str(duration), "--seed", str(seed)]
        world = hunt_in(procs, a, "world", creds, "world", "world", *scen, "--clock", "lockstep", "--run", run)
        for i in range(4):
            hunt_in(procs, b if mesh and i >= 2 else a, f"agent-{i}", creds, f"robot-{i}", "agent", "--run", run)
        if world.wait(600.0) != 0:
            raise SystemExit(f"the world failed:\n{world.stderr()[-2000:]}")
        m = _DONE.search(world.stderr())
        ticks, wall, p50, p99 = int(m.group(1)), float(m.group(2)), float(m.group(3)), float(m.group(4))
    return {"ticks": ticks, "wall_s": wall, "ticks_per_s": ticks / wall, "latency_p50_ms": p50, "latency_p99_ms": p99}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds per run (default 60)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per layout (default 3)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    res = {"machine": machine(), "command": " ".join(["python3 -m benchmarks.mesh", *(argv or sys.argv[1:])]),
           "one_router": [], "mesh": []}
    with tempfile.TemporaryDirectory() as tmp, Hosts() as hosts:
        creds = credentials(Path(tmp) / "creds")
        for _ in range(args.repeat):
            for layout in ("one_router", "mesh"):
                r = one_run(hosts, creds, Path(tmp), layout == "mesh", args.duration, args.seed)
                res[layout].append(r)
                print(f"{layout:10s} {r['ticks_per_s']:7.1f} ticks/s  latency p50 {r['latency_p50_ms']:.2f} "
                      f"p99 {r['latency_p99_ms']:.2f} ms", flush=True)
    for layout in ("one_router", "mesh"):
        res[f"{layout}_median_ticks_per_s"] = statistics.median(r["ticks_per_s"] for r in res[layout])
    res["ratio_mesh_vs_one_router"] = res["mesh_median_ticks_per_s"] / res["one_router_median_ticks_per_s"]
    print(json.dumps({k: v for k, v in res.items() if k not in ("one_router", "mesh")}, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
