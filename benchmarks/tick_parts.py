"""Where a tick's time goes, in one process: the world's parts and each robot's, hot or with
the caches evicted between robots (docs/BENCHMARKS.md, issue 15, session 12).

    python3 -m benchmarks.tick_parts [--robots 32] [--duration 12] [--evict-mb 0]

Runs the built-in hunt with World and Brain objects as `tools.sim` wires them, but every
Sense goes through `protocol.encode` / `protocol.decode` as over zenoh. Prints medians over
the ticks after t = 1 s: per tick for the world (medium, sense, encoding the senses) and per
robot-tick for the robot (decode and its receptions block, Brain.step and its parts, the two
encodes; each part timed by a wrapper, which adds ~0.3 us a call). `--evict-mb M` touches
every cache line of an M MiB buffer before each robot's turn (2: the L2 of this machine's
cores; 64: the L3 too), the state a robot finds when 30-odd processes share the caches.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import time

import numpy as np

from agent import control, kernels
from agent import brain as B
from agent import estimate as E
from agent import protocol as P
from agent.brain import Brain
from tools.scenario_files import load_scenario
from world.core import World

WARMUP_S = 1.0  # s simulated: ticks before it are not counted


def _timed(acc: dict, obj, name: str, label: str) -> None:
    f = getattr(obj, name)

    def g(*args, **kw):
        t = time.perf_counter()
        out = f(*args, **kw)
        acc[label] += time.perf_counter() - t
        return out

    setattr(obj, name, g)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=32)
    ap.add_argument("--duration", type=float, default=12.0, help="simulated seconds (default: 12)")
    ap.add_argument("--evict-mb", type=float, default=0.0, help="MiB touched before each robot (default: 0)")
    a = ap.parse_args(argv)
    sc = load_scenario("hunt", robots=a.robots, duration=a.duration)
    kernels.prepare()
    acc: dict = collections.defaultdict(float)
    for obj, name, label in [
        (E.TargetFilter, "predict", "target predict"), (E.TargetFilter, "update", "target update"),
        (E.TeammateBank, "_step", "bank step"), (kernels, "bank_update_predict_raw", "bank kernel"),
        (B, "_escape_force_xy", "escape force"), (control, "desired_acceleration", "group law"),
        (Brain, "_safety", "safety"), (control, "_torques_a", "torques"), (Brain, "_messages", "messages"),
        (P, "_receptions", "decode: receptions block"), (kernels, "brain_tick", "tick kernel"),
        (Brain, "_tick", "tick (fused, its Python too)"),
    ]:
        _timed(acc, obj, name, label)
    world = World(sc)
    brains = {}
    for i in range(a.robots):
        world.add_robot(i)
        brains[i] = Brain(sc, i)
    buf = np.ones(int(a.evict_mb * 2**20 / 8)) if a.evict_mb > 0 else None
    robot_rows, world_rows = collections.defaultdict(list), collections.defaultdict(list)
    pc = time.perf_counter
    for k in range(sc.run.steps):
        t0 = pc()
        senses = world.sense()
        t1 = pc()
        wire = {i: P.encode(senses[i], k, 0) for i in senses}
        t2 = pc()
        commands, radios = {}, []
        counted = k * sc.run.dt_s >= WARMUP_S
        for i in sorted(brains):
            if buf is not None:
                buf[::8].sum()  # one float per 64-byte line
            acc.clear()
            r0 = pc()
            sense, _, _ = P.decode(wire[i], P.Sense)
            r1 = pc()
            act, _, est = brains[i].step(sense)
            r2 = pc()
            P.encode(act, k, 0)
            P.encode(est, k, 0)
            r3 = pc()
            if counted:
                for key, v in {**acc, "decode": r1 - r0, "Brain.step": r2 - r1, "encodes (2)": r3 - r2}.items():
                    robot_rows[key].append(v * 1e6)
            commands[i] = act.u
            radio = act.broadcast()
            if radio is not None:
                radios.append(radio)
        t3 = pc()
        world.radio(radios)
        t4 = pc()
        world.step(commands)
        t5 = pc()
        if counted:
            for key, v in (("sense", t1 - t0), ("encoding the senses", t2 - t1), ("medium (radio)", t4 - t3),
                           ("step", t5 - t4)):
                world_rows[key].append(v * 1e3)
    print(f"{a.robots} robots, {a.duration:g} s, evicting {a.evict_mb:g} MiB before each robot")
    print("world, ms a tick (median):")
    for key, v in world_rows.items():
        print(f"  {key:26s} {statistics.median(v):8.3f}")
    print("robot, us a robot-tick (median):")
    for key, v in sorted(robot_rows.items(), key=lambda kv: -statistics.median(kv[1])):
        print(f"  {key:26s} {statistics.median(v):8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
