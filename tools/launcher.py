"""`hunt up`: router, recorder, world and N agents as separate OS processes on this machine.

The launcher spawns the processes (each opens its own zenoh session after it started; the
recorder after the router and before the world, and waits for its liveliness token so the
recording misses nothing of tick 0),
listens to truth and estimates like a recorder would, rebuilds the RunLog when the world
says "done", prints the same summary as `hunt sim`, and ends every process it started: also
on Ctrl-C, SIGTERM, or a child that dies (children also get SIGTERM if the launcher dies).
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from agent import protocol as P
from agent.params import Scenario
from agent.transport import open_session
from tools.runlog import RunLog

PR_SET_PDEATHSIG = 1


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


PARENT_ENV = "HUNT_PARENT_PID"


def die_with_parent() -> None:
    """In a child of `hunt up` (HUNT_PARENT_PID set): get SIGTERM when the launcher dies.

    Called at the child's start (tools/__main__.py), not between fork and exec, so the
    launcher can spawn with posix_spawn while its zenoh threads run.
    """
    parent = os.environ.get(PARENT_ENV)
    if not parent:
        return
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != parent:  # the launcher died before we armed the signal
        os.kill(os.getpid(), signal.SIGTERM)


def endpoint_address(endpoint: str) -> tuple[str, int]:
    """'tcp/127.0.0.1:7447' -> ('127.0.0.1', 7447)."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto != "tcp" or not host or not port.isdigit():
        raise ValueError(f"endpoint must look like tcp/HOST:PORT, got {endpoint!r}")
    return host.strip("[]"), int(port)


def wait_listening(endpoint: str, timeout_s: float, proc: subprocess.Popen) -> bool:
    host, port = endpoint_address(endpoint)
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            return False
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


class Children:
    """Every process the launcher started, ended by PID (never anything else)."""

    def __init__(self):
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        p = subprocess.Popen(
            [sys.executable, "-m", "tools", *argv],
            stdin=subprocess.DEVNULL,
            stdout=sys.stderr.fileno(),
            stderr=sys.stderr.fileno(),
            env={**os.environ, PARENT_ENV: str(os.getpid())},
        )
        self.procs.append((name, p))
        return p

    def failed(self) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs if p.returncode not in (None, 0)]

    def end_all(self, grace_s: float = 3.0) -> None:
        for _, p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        t_end = time.monotonic() + grace_s
        for _, p in self.procs:
            try:
                p.wait(timeout=max(0.0, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


class Collector:
    """Truth, estimates and actuate commands of one run, as the messages arrive."""

    def __init__(self):
        self.lock = threading.Lock()
        self.truth: dict[int, P.Truth] = {}
        self.estimates: dict[tuple[int, int], P.Estimate] = {}
        self.done = threading.Event()
        self.stats: dict = {}
        self.world_wall_s: float | None = None
        self.rejected = 0

    def on_truth(self, sample) -> None:
        try:
            msg, _, _ = P.decode(sample.payload.to_bytes(), P.Truth)
        except P.ProtocolError:
            self.rejected += 1
            return
        with self.lock:
            self.truth[msg.k] = msg

    def on_estimate(self, sample) -> None:
        try:
            msg, _, _ = P.decode(sample.payload.to_bytes(), P.Estimate)
        except P.ProtocolError:
            self.rejected += 1
            return
        with self.lock:
            self.estimates[(msg.k, msg.robot)] = msg

    def on_stats(self, sample) -> None:
        try:
            msg, _, _ = P.decode(sample.payload.to_bytes(), P.Stats)
        except P.ProtocolError:
            self.rejected += 1
            return
        self.stats = {"rejected": msg.rejected, "late": msg.late,
                      "latency_ms": {"p50": msg.latency_p50_ms, "p99": msg.latency_p99_ms}}
        self.world_wall_s = msg.wall_s

    def on_clock(self, sample) -> None:
        try:
            msg, _, _ = P.decode(sample.payload.to_bytes(), P.Clock)
        except P.ProtocolError:
            return
        if msg.state == "done":
            self.done.set()

    def build(self, sc: Scenario, clock: str) -> RunLog:
        return runlog_from_messages(sc, clock, self.truth, self.estimates)


def runlog_from_messages(sc: Scenario, clock: str, truth: dict, estimates: dict) -> RunLog:
    """The RunLog of a distributed run from its Truth and Estimate messages (also the MCAP
    reader's path). Row layout as tools.sim builds it."""
    K = sc.run.steps + 1
    ids = {r for m in truth.values() for r in m.robots} | {r for (_, r) in estimates}
    N = (max(ids) + 1) if ids else 0
    nan = np.nan
    robots = np.full((K, N, 8), nan)
    target = np.full((K, 4), nan)
    u = np.full((K, N, 2), nan)
    tau = np.full((K, N, 2), nan)
    force = np.full((K, 2), nan)
    est_rel = np.full((K, N, N, 2), nan)
    est_target = np.full((K, N, 4), nan)
    est_force = np.full((K, N, 2), nan)
    membership = []
    for k in sorted(truth):
        if k >= K:
            continue
        m = truth[k]
        for n, r in enumerate(m.robots):
            robots[k, r] = m.states[n]
            u[k, r] = m.u[n]
            tau[k, r] = m.tau[n]
        target[k] = m.target
        force[k] = m.force
        for t_s, r, kind in m.events:
            membership.append({"t_s": t_s, "robot": r, "event": kind})
    for (k, r), e in estimates.items():
        if k >= K:
            continue
        for j, p in zip(e.teammates, e.rel_pos):
            if j < N:
                est_rel[k, r, j] = p
        est_target[k, r] = e.target
        est_force[k, r] = e.force
    return RunLog(
        t=np.arange(K) * sc.run.dt_s,
        robots=robots,
        target=target,
        u=u,
        tau=tau,
        force=force,
        est_rel=est_rel,
        est_target=est_target,
        est_force=est_force,
        membership=membership,
        scenario=sc.name,
        seed=sc.run.seed,
        clock=clock,
        window_s=tuple(sc.run.window_s),
        R_t=sc.control.R_t,
        L=sc.robot.L,
        tau1_max=sc.robot.tau1_max,
        tau2_max=sc.robot.tau2_max,
        k_t=sc.target.k_t,
        c_t=sc.target.c_t,
    )


def scenario_argv(args) -> list[str]:
    out = [args.scenario]
    for s in args.sets or ():
        out += ["--set", s]
    for flag, value in (("--robots", args.robots), ("--duration", args.duration), ("--seed", args.seed)):
        if value is not None:
            out += [flag, str(value)]
    return out


class Interrupted(Exception):
    pass


RECORDER_READY_TIMEOUT_S = 20.0  # s wall, recorder start -> its liveliness token is visible
RECORDER_QUIET_S = 10.0  # s wall after the run: the recorder normally ends by itself by then
RECORDER_DRAIN_TIMEOUT_S = 600.0  # s wall, SIGTERM -> the recorder wrote what it had received


def recording_path(args, sc: Scenario) -> str | None:
    """--record FILE, None for --no-record, else runs/<timestamp>-<scenario>.mcap (not taken)."""
    if getattr(args, "no_record", False):
        return None
    if getattr(args, "record", None):
        return args.record
    stem = f"runs/{time.strftime('%Y%m%d-%H%M%S')}-{sc.name}"
    path, n = f"{stem}.mcap", 1
    while os.path.exists(path):
        n += 1
        path = f"{stem}-{n}.mcap"
    return path


def wait_recorder(session, run: str, proc: subprocess.Popen, timeout_s: float) -> bool:
    """Until the recorder's liveliness token is visible (its subscriptions are declared)."""
    from tools.recorder import key_recorder_alive

    key = key_recorder_alive(run)
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            return False
        for reply in session.liveliness().get(key, timeout=0.5):
            if reply.ok is not None:
                return True
        time.sleep(0.05)
    return False


def end_recorder(proc: subprocess.Popen | None, run_ok: bool) -> None:
    """Let the recorder finish its file. It ends by itself shortly after the run is done; after
    a failed or interrupted run, or if it is still busy after RECORDER_QUIET_S (a backlog on a
    loaded machine), it gets SIGTERM: it then stops listening, writes everything it has
    received and ends with a complete file, which may take a while with a long backlog."""
    if proc is None or proc.poll() is not None:
        return
    if run_ok:
        try:
            proc.wait(timeout=RECORDER_QUIET_S)
            return
        except subprocess.TimeoutExpired:
            print("hunt up: the recorder is still writing; asking it to finish", file=sys.stderr, flush=True)
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=RECORDER_DRAIN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        print("hunt: error: the recorder did not finish its file", file=sys.stderr)


def up(args, sc: Scenario) -> tuple[int, RunLog | None, dict]:
    """Run the processes; return (exit status, RunLog or None, extra summary fields)."""
    listen = args.listen or f"tcp/127.0.0.1:{free_port()}"
    run = args.run or f"{sc.name}-{os.getpid()}-{int(time.time())}"
    print(f"hunt up: run '{run}', router on {listen}", file=sys.stderr, flush=True)
    print(f"hunt up: join from another shell with: hunt agent --connect {listen} --run {run}",
          file=sys.stderr, flush=True)
    children = Children()
    collector = Collector()
    got_signal = []
    record = recording_path(args, sc)
    recorder = None

    def _on_signal(signum, frame):
        got_signal.append(signum)
        raise Interrupted()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    session = None
    try:
        router = children.spawn("router", ["router", "--listen", listen])
        if not wait_listening(listen, 10.0, router):
            print(f"hunt: error: the router did not come up on {listen}", file=sys.stderr)
            return 1, None, {}
        session = open_session("client", connect=[listen])
        subs = [
            session.declare_subscriber(P.key_world(run, "truth"), collector.on_truth),
            session.declare_subscriber(P.key_robot(run, "*", "estimate"), collector.on_estimate),
            session.declare_subscriber(P.key_world(run, "clock"), collector.on_clock),
            session.declare_subscriber(P.key_world(run, "stats"), collector.on_stats),
        ]
        if record is not None:
            recorder = children.spawn(
                "recorder",
                ["record", record, *scenario_argv(args), "--connect", listen, "--run", run, "--clock", args.clock],
            )
            if not wait_recorder(session, run, recorder, RECORDER_READY_TIMEOUT_S):
                print(f"hunt: error: the recorder did not get ready (run '{run}', file {record})", file=sys.stderr)
                return 1, None, {}
        world = children.spawn(
            "world",
            ["world", *scenario_argv(args), "--connect", listen, "--run", run, "--clock", args.clock,
             "--deadline-s", str(args.deadline_s), "--rate", str(args.rate)],
        )
        for _ in range(sc.run.robots):
            children.spawn("agent", ["agent", "--connect", listen, "--run", run])
        t_start = time.monotonic()
        while world.poll() is None:
            dead = [(n, p.returncode) for n, p in children.procs if n == "router" and p.poll() is not None]
            if dead:
                print("hunt: error: the router exited during the run", file=sys.stderr)
                break
            time.sleep(0.05)
        wall = time.monotonic() - t_start
        collector.done.wait(timeout=2.0)
        time.sleep(0.3)  # the last estimates may trail the world's final message
        for n, p in children.procs:
            if n == "agent":
                try:
                    p.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    pass
        end_recorder(recorder, world.returncode == 0)
        for s in subs:
            s.undeclare()
        failed = [f for f in children.failed() if f[0] != "router"]
        status = 0 if world.returncode == 0 and not failed else 1
        for name, rc in failed:
            print(f"hunt: error: {name} exited with status {rc}", file=sys.stderr)
        missing = [k for k in range(sc.run.steps + 1) if k not in collector.truth]
        if world.returncode == 0 and missing:
            print(f"hunt: error: {len(missing)} ticks of truth never arrived (first: {missing[0]})",
                  file=sys.stderr)
            status = 1
        log = collector.build(sc, args.clock) if collector.truth else None
        # wall_s: the world's tick loop (what real-time factor means); startup_s: the rest
        tick_wall = collector.world_wall_s if collector.world_wall_s is not None else wall
        extra = {
            "wall_s": tick_wall,
            "startup_s": max(0.0, wall - tick_wall),
            "messages": collector.stats or {"rejected": None, "late": None},
            "recording": record if recorder is not None and recorder.returncode == 0 else None,
        }
        return status, log, extra
    except Interrupted:
        print(f"hunt: interrupted (signal {got_signal[-1]}); ending every process", file=sys.stderr)
        return 130 if got_signal[-1] == signal.SIGINT else 143, None, {}
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        try:
            end_recorder(recorder, run_ok=False)  # no-op after a normal end; else a complete file
        finally:
            children.end_all()
        if session is not None:
            session.close()
