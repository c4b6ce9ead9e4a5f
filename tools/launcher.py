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
import struct
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from agent import protocol as P
from agent.params import Scenario
from agent.transport import ENV_KEYS, open_session
from tools.acl import RunCredentials, robot_user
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

    def spawn(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
        """`env`: more environment for this child (its credentials); credentials of the
        launcher's own environment are never passed on."""
        base = {k: v for k, v in os.environ.items() if k not in ENV_KEYS}
        p = subprocess.Popen(
            [sys.executable, "-m", "tools", *argv],
            stdin=subprocess.DEVNULL,
            stdout=sys.stderr.fileno(),
            stderr=sys.stderr.fileno(),
            env={**base, PARENT_ENV: str(os.getpid()), **(env or {})},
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


class Spool:
    """Byte strings appended to an anonymous temporary file (length-prefixed) and read back
    in order: what the launcher keeps of a run lives on disk, not in its memory, so its
    resident size stays flat however long the run (8 robots: ~4.4 MB per minute of file).

    An append that fails (disk full) is counted in `lost`, not raised: the run goes on and
    the summary says what it could not see."""

    _LEN = struct.Struct("<I")

    def __init__(self, lock: threading.Lock, file=None):
        self.lock = lock
        # unbuffered: a failed write fails here, not at some later flush
        self.file = tempfile.TemporaryFile(prefix="hunt-up-", buffering=0) if file is None else file
        self.end = 0  # bytes of complete records
        self.count = 0
        self.lost = 0

    def append(self, data: bytes) -> None:
        record = self._LEN.pack(len(data)) + data
        with self.lock:
            try:
                written = self.file.write(record)
            except OSError:
                written = -1
            if written == len(record):
                self.end += written
                self.count += 1
                return
            self.lost += 1
            try:  # drop a partial record, so the ones after it still line up
                self.file.truncate(self.end)
                self.file.seek(self.end)
            except OSError:
                pass

    def __len__(self) -> int:
        return self.count

    def read(self) -> list[bytes]:
        with self.lock:
            self.file.seek(0)
            blob = self.file.read(self.end)
            self.file.seek(self.end)
        out, pos, n = [], 0, len(blob)
        size = self._LEN.size
        while pos + size <= n:
            (length,) = self._LEN.unpack_from(blob, pos)
            pos += size
            if pos + length > n:  # a write cut short by a full disk
                break
            out.append(blob[pos : pos + length])
            pos += length
        return out

    def close(self) -> None:
        self.file.close()


class Collector:
    """Truth, estimates and actuate commands of one run. The callbacks only keep the raw
    payloads, spooled to a temporary file (the launcher shares the CPU with the run it
    watches and must not grow with its length); decoded() reads and decodes them."""

    def __init__(self):
        self.lock = threading.Lock()
        self.raw_truth = Spool(self.lock)
        self.raw_estimates = Spool(self.lock)
        self.done = threading.Event()
        self.stats: dict = {}
        self.world_wall_s: float | None = None
        self.rejected = 0
        self._decoded = None  # ((len raw_truth, len raw_estimates), (truth, estimates))
        self.clock: P.Clock | None = None  # the latest clock message

    def on_truth(self, sample) -> None:
        self.raw_truth.append(sample.payload.to_bytes())

    def on_estimate(self, sample) -> None:
        self.raw_estimates.append(sample.payload.to_bytes())

    def close(self) -> None:
        """Free the spool files (decoded() keeps answering from its last result)."""
        self.raw_truth.close()
        self.raw_estimates.close()

    @property
    def lost(self) -> int:
        """Payloads the spool could not keep (disk full)."""
        return self.raw_truth.lost + self.raw_estimates.lost

    def decoded(self) -> tuple[dict, dict]:
        """(truth by k, estimates by (k, robot)) from the payloads kept so far; malformed
        ones are counted in self.rejected."""
        sizes = (len(self.raw_truth), len(self.raw_estimates))
        if self._decoded is not None and self._decoded[0] == sizes:
            return self._decoded[1]
        raw_truth, raw_est = self.raw_truth.read(), self.raw_estimates.read()
        sizes = (len(raw_truth), len(raw_est))
        truth: dict[int, P.Truth] = {}
        estimates: dict[tuple[int, int], P.Estimate] = {}
        rejected = 0
        for data in raw_truth:
            try:
                msg, _, _ = P.decode(data, P.Truth)
            except P.ProtocolError:
                rejected += 1
                continue
            truth[msg.k] = msg
        for data in raw_est:
            try:
                msg, _, _ = P.decode(data, P.Estimate)
            except P.ProtocolError:
                rejected += 1
                continue
            estimates[(msg.k, msg.robot)] = msg
        self.rejected = rejected
        self._decoded = (sizes, (truth, estimates))
        return truth, estimates

    @property
    def truth(self) -> dict:
        return self.decoded()[0]

    @property
    def estimates(self) -> dict:
        return self.decoded()[1]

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
        self.clock = msg
        if msg.state == "done":
            self.done.set()

    def build(self, sc: Scenario, clock: str) -> RunLog:
        truth, estimates = self.decoded()
        return runlog_from_messages(sc, clock, truth, estimates)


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
        **RunLog.facts(sc, clock),
    )


class Schedule:
    """[schedule] events for real processes. A leave: the world removes the robot at its
    tick; the launcher then ends that agent. A join: the lockstep world holds the tick with
    a "waiting" clock until the newcomer's token appears, so the join lands on the same tick
    as in `hunt sim`; the realtime world does not wait (the join lands when the new process
    is up, ~1-2 s later). Joiners get ids run.robots, run.robots + 1, ... as in tools.sim."""

    def __init__(self, sc: Scenario):
        self.pending = sorted(sc.schedule.events, key=lambda e: e[0])
        self.next_id = sc.run.robots

    def due(self, clock: P.Clock | None, mode: str) -> list[tuple[str, int]]:
        out = []
        if clock is None or clock.state == "done":
            return out
        started = clock.state == "running" or clock.k > 0 or clock.robots
        while self.pending and started and self.pending[0][0] <= clock.t_s + 1e-9:
            t_ev, kind, robot = self.pending[0]
            if kind == "join":
                if mode == "lockstep" and clock.state != "waiting":
                    break  # the world asks for it by holding the tick
                out.append(("join", self.next_id))
                self.next_id += 1
            else:
                out.append(("leave", robot))
            self.pending.pop(0)
        return out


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
    # ---- access control (issue 6, docs/SECURITY.md): per-process credentials, default on
    auth = None if getattr(args, "no_auth", False) else RunCredentials(
        sc.run.robots + sum(1 for e in sc.schedule.events if e[1] == "join"))
    if auth is None:
        print(f"hunt up: no access control; join from another shell with: hunt agent --connect {listen} --run {run}",
              file=sys.stderr, flush=True)
    else:
        print("hunt up: access control on, credentials for its own processes only "
              "(--no-auth lets agents from another shell join)", file=sys.stderr, flush=True)

    def cred(user: str) -> dict | None:  # a child's environment: its user and password
        return None if auth is None else auth.env(user)

    def agent(rid: int) -> subprocess.Popen:
        return children.spawn("agent", ["agent", "--connect", listen, "--run", run, "--id", str(rid)],
                              env=cred(robot_user(rid)))
    # ---- end of access control setup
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
        router = children.spawn("router", ["router", "--listen", listen]
                                + ([] if auth is None else ["--dictionary", str(auth.dictionary), "--run", run]))
        if not wait_listening(listen, 10.0, router):
            print(f"hunt: error: the router did not come up on {listen}", file=sys.stderr)
            return 1, None, {}
        session = open_session("client", connect=[listen],
                               credentials=None if auth is None else auth.credentials("launcher"))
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
                env=cred("recorder"),
            )
            if not wait_recorder(session, run, recorder, RECORDER_READY_TIMEOUT_S):
                print(f"hunt: error: the recorder did not get ready (run '{run}', file {record})", file=sys.stderr)
                return 1, None, {}
        world = children.spawn(
            "world",
            ["world", *scenario_argv(args), "--connect", listen, "--run", run, "--clock", args.clock,
             "--deadline-s", str(args.deadline_s), "--rate", str(args.rate)],
            env=cred("world"),
        )
        agents: dict[int, subprocess.Popen] = {}  # robot id -> its process
        for rid in range(sc.run.robots):  # ids as tools.sim gives them
            agents[rid] = agent(rid)
        schedule = Schedule(sc)
        t_start = time.monotonic()
        while world.poll() is None:
            dead = [(n, p.returncode) for n, p in children.procs if n == "router" and p.poll() is not None]
            if dead:
                print("hunt: error: the router exited during the run", file=sys.stderr)
                break
            for kind, rid in schedule.due(collector.clock, args.clock):
                if kind == "join":
                    agents[rid] = agent(rid)
                elif rid in agents and agents[rid].poll() is None:
                    agents[rid].send_signal(signal.SIGTERM)  # the world removed it at its tick
            time.sleep(0.01 if schedule.pending else 0.05)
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
        truth, estimates = collector.decoded()
        if collector.lost:
            print(f"hunt: warning: {collector.lost} truth/estimate messages could not be kept "
                  f"(temporary directory full?); the summary misses them", file=sys.stderr)
        missing = [k for k in range(sc.run.steps + 1) if k not in truth]
        if world.returncode == 0 and missing:
            print(f"hunt: error: {len(missing)} ticks of truth never arrived (first: {missing[0]})",
                  file=sys.stderr)
            status = 1
        log = runlog_from_messages(sc, args.clock, truth, estimates) if truth else None
        collector.close()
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
        if auth is not None:
            auth.remove()
