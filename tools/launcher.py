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
import errno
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
from agent.transport import ENV_KEYS, drain, open_session
from tools.acl import RunCredentials, robot_user
from tools.agent_server import AgentProcess, AgentServer, agent_server_enabled
from tools.runlog import RunLog, contact_dict, round_estimates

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


def endpoint_address(endpoint: str, protocols: tuple[str, ...] = ("tcp",)) -> tuple[str, int]:
    """'tcp/127.0.0.1:7447' -> ('127.0.0.1', 7447); `protocols`: the ones accepted."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto not in protocols or not host or not port.isdigit():
        raise ValueError(f"endpoint must look like {' or '.join(f'{p}/HOST:PORT' for p in protocols)}, got {endpoint!r}")
    return host.strip("[]"), int(port)


def port_in_use(endpoint: str) -> bool:
    """True when something already listens on the tcp endpoint (as a router would bind it:
    SO_REUSEADDR, so a port in TIME_WAIT is free)."""
    host, port = endpoint_address(endpoint)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def exit_text(rc: int) -> str:
    """'exit status 3' or 'killed by SIGKILL'."""
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit status {rc}"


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


def recorder_counts(path: str) -> dict | None:
    """The recorder's load from the file's end metadata (tools.report.recorder_load)."""
    from tools import mcap_io as M
    from tools.report import recorder_load

    try:
        with M.open_recording(path) as rec:
            return recorder_load(rec.end_metadata)
    except Exception:  # a file hunt report cannot read says so itself; the summary goes on
        return None


def recorder_warning(load: dict | None, clock: str) -> str | None:
    """The line `hunt up` prints when its recorder shed messages (None when it shed none):
    the summary's count alone is easy to miss, and a fast lockstep run outruns the recorder
    (a 32-robot lockstep run at ~57 ticks/s shed half its messages, docs/BENCHMARKS.md)."""
    if not load or not load.get("shed"):
        return None
    why = ("a lockstep run does not wait for the recorder, and this one outran it" if clock == "lockstep"
           else "it could not keep up")
    return (f"hunt up: warning: the recorder shed {load['shed']} messages its backlog had no room for "
            f"({why}; its line above counts them by family, the world's truth and clock go last); "
            f"a slower run (--clock realtime, fewer robots) leaves it room")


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
        return self.add(name, p)

    def add(self, name: str, p):
        """A process started elsewhere (an agent forked by tools.agent_server)."""
        self.procs.append((name, p))
        return p

    def failed(self) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs if p.returncode not in (None, 0)]

    def end_all(self, grace_s: float = 3.0, first: list[subprocess.Popen] | None = None) -> None:
        """SIGTERM to every process still running (or only to `first`), SIGKILL to those
        still there `grace_s` later."""
        procs = [p for _, p in self.procs] if first is None else first
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        t_end = time.monotonic() + grace_s
        for p in procs:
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
        self.extend((data,))

    def extend(self, datas) -> None:
        """Append every byte string of `datas` with one write: a drain of N estimates is one
        system call, not N (32 records of 769 bytes: ~21 us against ~96, issue 15). A write
        that fails loses the whole batch, counted in `lost`, and leaves the file as it was."""
        pack = self._LEN.pack
        parts = []
        for data in datas:
            parts.append(pack(len(data)))
            parts.append(data)
        if not parts:
            return
        record, n = b"".join(parts), len(parts) // 2
        with self.lock:
            try:
                written = self.file.write(record)
            except OSError:
                written = -1
            if written == len(record):
                self.end += written
                self.count += n
                return
            self.lost += n
            try:  # drop a partial batch, so the records after it still line up
                self.file.truncate(self.end)
                self.file.seek(self.end)
            except OSError:
                pass

    def __len__(self) -> int:
        return self.count

    def read(self) -> list[bytes]:
        return list(self.records())

    CHUNK = 1 << 22  # bytes read from the file at a time by records()

    def records(self):
        """The kept byte strings in order, read from the file CHUNK bytes at a time (memory
        stays at one chunk, or one record if larger, however long the run)."""
        size = self._LEN.size
        with self.lock:
            end = self.end  # records appended from now on are not part of this pass
        pos, buf, buf_at = 0, b"", 0  # buf holds the file's bytes [buf_at, buf_at + len(buf))
        while pos + size <= end:
            if pos + size > buf_at + len(buf):
                buf, buf_at = self._read_at(pos, max(self.CHUNK, size), end), pos
                if len(buf) < size:
                    return
            (length,) = self._LEN.unpack_from(buf, pos - buf_at)
            stop = pos + size + length
            if stop > end:  # (cannot happen: append keeps only whole records)
                return
            if stop > buf_at + len(buf):
                buf, buf_at = self._read_at(pos, max(self.CHUNK, size + length), end), pos
                if len(buf) < size + length:
                    return
            yield buf[pos - buf_at + size : stop - buf_at]
            pos = stop

    def _read_at(self, offset: int, n: int, end: int) -> bytes:
        with self.lock:
            self.file.seek(offset)
            data = self.file.read(min(n, end - offset))
            self.file.seek(self.end)
        return data

    def close(self) -> None:
        self.file.close()


ESTIMATE_FIFO = 1 << 16  # estimates the launcher's channel holds between two drains
ESTIMATE_DRAIN_S = 0.02  # s between two drains of an empty estimate channel
ESTIMATE_BATCH = 256  # estimates spooled with one write at most (bounds the batch's memory)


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
        self.watch = None  # a tools.status.RunWatch (the status line) or None

    def on_truth(self, sample) -> None:
        data = sample.payload.to_bytes()
        self.raw_truth.append(data)
        if self.watch is not None:
            self.watch.on_truth(data)

    def on_progress(self, sample) -> None:
        if self.watch is not None:
            self.watch.on_progress(sample.payload.to_bytes())

    def on_estimate(self, sample) -> None:
        self.raw_estimates.append(sample.payload.to_bytes())

    def subscribe_estimates(self, session, key: str):
        """The estimates (N a tick) into a FIFO channel that one thread drains every
        ESTIMATE_DRAIN_S, instead of a callback that wakes a Python thread for each (issue 15).
        A full channel holds zenoh's delivery back (nothing lost); stop_estimates() drains
        what is left."""
        import zenoh

        self._est_sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(ESTIMATE_FIFO))
        self._est_stop = threading.Event()
        self._est_thread = threading.Thread(target=self._drain_loop, name="estimates", daemon=True)
        self._est_thread.start()

    def _drain_estimates(self) -> int:
        """Spool what the channel holds, up to ESTIMATE_BATCH payloads a write."""
        total = 0
        while True:
            batch: list[bytes] = []
            n = drain(self._est_sub, lambda sample: batch.append(sample.payload.to_bytes()), ESTIMATE_BATCH)
            self.raw_estimates.extend(batch)
            total += n
            if n < ESTIMATE_BATCH:
                return total

    def _drain_loop(self) -> None:
        while not self._est_stop.is_set():
            if not self._drain_estimates():
                self._est_stop.wait(ESTIMATE_DRAIN_S)

    def stop_estimates(self) -> None:
        if getattr(self, "_est_thread", None) is None:
            return
        self._est_stop.set()
        self._est_thread.join(timeout=5.0)
        self._drain_estimates()
        self._est_sub.undeclare()
        self._est_thread = None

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

    def build(self, sc: Scenario, clock: str) -> RunLogBuilder:
        """Decode the kept payloads one at a time into a RunLogBuilder (the launcher's path:
        its memory is the arrays, not every message as Python objects; 30 minutes at 8
        robots took 808 MB the other way). Malformed payloads are counted in self.rejected."""
        builder = RunLogBuilder(sc, clock)
        rejected = 0
        for spool, kind, add in ((self.raw_truth, P.Truth, builder.add_truth),
                                 (self.raw_estimates, P.Estimate, builder.add_estimate)):
            for data in spool.records():
                try:
                    msg, _, _ = P.decode(data, kind)
                except P.ProtocolError:
                    rejected += 1
                    continue
                add(msg)
        self.rejected = rejected
        return builder


class RunLogBuilder:
    """A RunLog filled message by message (Truth, Estimate), in any order; a repeated tick
    (or (tick, robot) for an estimate) replaces the earlier one, as a dict by key would.
    Arrays grow when a higher robot id appears. Row layout as tools.sim builds it."""

    def __init__(self, sc: Scenario, clock: str, estimates_32: bool = True):
        self.sc, self.clock = sc, clock
        self.estimates_32 = estimates_32  # False: a recording's 64-bit estimates (format <= 2)
        self.K = sc.run.steps + 1
        self.N = 0
        self.ticks: set[int] = set()  # ticks with a truth message
        self.ids: set[int] = set()  # robots of any truth or estimate message
        self.events: dict[int, tuple] = {}  # k -> that tick's membership events
        self.contacts: dict[int, tuple] = {}  # k -> the contacts that began in its step
        self.last_robots: tuple[int, ...] = ()  # the robots of the latest tick seen
        self._last_k = -1  # that tick
        self._beyond: dict[tuple[int, int], list] = {}  # (k, r) -> [(j, p)] with j past the arrays
        self._arrays: dict[str, np.ndarray] = {}
        self._alloc(0)

    _SHAPES = {  # name -> (per-tick shape given N, axes that are robot indices)
        "robots": (lambda N: (N, 8), (1,)),
        "u": (lambda N: (N, 2), (1,)),
        "tau": (lambda N: (N, 2), (1,)),
        "target": (lambda N: (4,), ()),
        "force": (lambda N: (2,), ()),
        "est_rel": (lambda N: (N, N, 2), (1, 2)),
        "est_target": (lambda N: (N, 4), (1,)),
        "est_force": (lambda N: (N, 2), (1,)),
    }

    def _alloc(self, N: int) -> None:
        old, self.N = self._arrays, N
        self._arrays = {}
        for name, (shape, axes) in self._SHAPES.items():
            a = np.full((self.K, *shape(N)), np.nan)
            if name in old:
                b = old[name]
                a[tuple(slice(0, b.shape[ax]) if ax in axes else slice(None) for ax in range(b.ndim))] = b
            self._arrays[name] = a

    def _fit(self, robot_ids) -> None:
        top = max(robot_ids, default=-1) + 1
        if top > self.N:
            self._alloc(max(top, 2 * self.N))

    def add_truth(self, m: P.Truth) -> None:
        k = m.k
        self.ids.update(m.robots)
        if k >= self.K:
            return
        self._fit(m.robots)
        a = self._arrays
        for name in ("robots", "u", "tau"):
            a[name][k] = np.nan
        for n, r in enumerate(m.robots):
            a["robots"][k, r] = m.states[n]
            a["u"][k, r] = m.u[n]
            a["tau"][k, r] = m.tau[n]
        a["target"][k] = m.target
        a["force"][k] = m.force
        if k >= self._last_k:  # (not max(self.ticks): that is O(ticks) per message)
            self._last_k, self.last_robots = k, tuple(m.robots)
        self.ticks.add(k)
        self.events[k] = m.events
        self.contacts[k] = m.contacts

    def add_estimate(self, e: P.Estimate) -> None:
        k, r = e.k, e.robot
        self.ids.add(r)
        if k >= self.K:
            return
        self._fit((r,))
        a = self._arrays
        a["est_rel"][k, r] = np.nan
        self._beyond.pop((k, r), None)
        for j, p in zip(e.teammates, e.rel_pos):
            if j < self.N:
                a["est_rel"][k, r, j] = p
            else:  # a teammate id no message has used as a robot id (yet): kept aside
                self._beyond.setdefault((k, r), []).append((j, p))
        a["est_target"][k, r] = e.target
        a["est_force"][k, r] = e.force

    def build(self) -> RunLog:
        N = max(self.ids, default=-1) + 1  # the arrays may have grown past it
        self._fit(self.ids)
        for (k, r), rows in self._beyond.items():
            for j, p in rows:
                if j < N:
                    self._arrays["est_rel"][k, r, j] = p
        a = {}  # each array cropped to N along its robot axes
        for name, arr in self._arrays.items():
            robot_axes = self._SHAPES[name][1]
            a[name] = arr[(slice(None),) + (slice(0, N),) * len(robot_axes)]
        membership = [{"t_s": t_s, "robot": r, "event": kind}
                      for k in sorted(self.events) for t_s, r, kind in self.events[k]]
        contacts = [contact_dict(c) for k in sorted(self.contacts) for c in self.contacts[k]]
        a = {name: np.ascontiguousarray(v) for name, v in a.items()}
        if self.estimates_32:  # as a recording holds them
            round_estimates(a["est_rel"], a["est_target"], a["est_force"])
        return RunLog(
            t=np.arange(self.K) * self.sc.run.dt_s,
            membership=membership,
            contacts=contacts,
            **a,
            **RunLog.facts(self.sc, self.clock),
        )


def runlog_from_messages(sc: Scenario, clock: str, truth: dict, estimates: dict) -> RunLog:
    """The RunLog of a distributed run from its Truth messages (by k) and Estimate messages
    (by (k, robot)); also the MCAP reader's path. Row layout as tools.sim builds it."""
    builder = RunLogBuilder(sc, clock)
    for k in sorted(truth):
        builder.add_truth(truth[k])
    for e in estimates.values():
        builder.add_estimate(e)
    return builder.build()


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


def live_argv(args) -> list[str]:
    """The recorder's --live options of `hunt up --live` (none without it)."""
    if getattr(args, "live", None) is None:
        return []
    return ["--live", args.live, "--live-rate", str(args.live_rate)]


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


class LaunchError(Exception):
    """A part of `hunt up` that cannot start: one line, exit status 1."""


def phase(clock: P.Clock | None) -> str:
    """Where the run was, from the world's latest clock, for a message."""
    if clock is None or (clock.state == "waiting" and clock.k == 0):
        return "while waiting for robots to join"
    if clock.state == "done":
        return "after the run ended"
    return f"during the run (t = {clock.t_s:.1f} s)"


def held(builder: RunLogBuilder) -> RunLog | None:
    """The RunLog of the ticks the run got to (a run that ended early reports what it held)."""
    if not builder.ticks:
        return None
    return builder.build().first(max(builder.ticks) + 1)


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


def up(args, sc: Scenario, status=None) -> tuple[int, RunLog | None, dict]:
    """Run the processes; return (exit status, RunLog or None, extra summary fields).
    `status`: a tools.status.StatusLine to keep up to date (None: none)."""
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

    server = AgentServer(drop_env=ENV_KEYS, enabled=agent_server_enabled())

    def agent(rid: int) -> AgentProcess | subprocess.Popen:
        argv = ["agent", "--connect", listen, "--run", run, "--id", str(rid)]
        if not server.enabled:  # HUNT_AGENT_SERVER=0: a new interpreter per agent
            return children.spawn("agent", argv, env=cred(robot_user(rid)))
        try:
            p = server.spawn(argv, env=cred(robot_user(rid)))
        except (OSError, EOFError) as exc:  # the server is gone (killed?)
            raise LaunchError(f"cannot start agent {rid}: the agent server is gone ({exc})") from None
        return children.add("agent", p)
    # ---- end of access control setup
    children = Children()
    collector = Collector()
    if status is not None:
        from tools.status import RunWatch

        collector.watch = RunWatch(sc.run.duration_s, sc.control.R_t, tuple(sc.run.window_s))

    def show_status() -> None:
        if status is not None and status.due():
            status.show(collector.watch.text(sc.run.robots, collector.clock))
    got_signal = []
    record = recording_path(args, sc)
    recorder = None

    def _on_signal(signum, frame):
        got_signal.append(signum)
        raise Interrupted()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    session = None
    world = None
    t_launch = time.monotonic()
    try:
        if port_in_use(listen):  # else the router fails after we connected to whoever is there
            print(f"hunt: error: cannot listen on {listen}: address in use", file=sys.stderr)
            return 2, None, {}
        router = children.spawn("router", ["router", "--listen", listen]
                                + ([] if auth is None else ["--dictionary", str(auth.dictionary), "--run", run]))
        if not wait_listening(listen, 10.0, router):
            if router.poll() is not None:  # it said why (e.g. the address is in use)
                return 2, None, {}
            print(f"hunt: error: the router did not come up on {listen}", file=sys.stderr)
            return 1, None, {}
        session = open_session("client", connect=[listen],
                               credentials=None if auth is None else auth.credentials("launcher"))
        subs = [
            session.declare_subscriber(P.key_world(run, "truth"), collector.on_truth),
            session.declare_subscriber(P.key_world(run, "clock"), collector.on_clock),
            session.declare_subscriber(P.key_world(run, "stats"), collector.on_stats),
        ]
        collector.subscribe_estimates(session, P.key_robot(run, "*", "estimate"))
        if status is not None:
            subs.append(session.declare_subscriber(P.key_world(run, "progress"), collector.on_progress))
        server.start()  # imports and the kernels, once for every agent, while the recorder starts
        if record is not None:
            recorder = children.spawn(
                "recorder",
                ["record", record, *scenario_argv(args), "--connect", listen, "--run", run, "--clock", args.clock,
                 *live_argv(args)],
                env=cred("recorder"),
            )
        if recorder is not None and not wait_recorder(session, run, recorder, RECORDER_READY_TIMEOUT_S):
            print(f"hunt: error: the recorder did not get ready (run '{run}', file {record})", file=sys.stderr)
            return 1, None, {}
        world = children.spawn(  # starts while the agent server may still be compiling
            "world",
            ["world", *scenario_argv(args), "--connect", listen, "--run", run, "--clock", args.clock,
             "--deadline-s", str(args.deadline_s), "--rate", str(args.rate)],
            env=cred("world"),
        )
        agents: dict[int, AgentProcess] = {}  # robot id -> its process
        spawn_errors: list[str] = []

        def start_agents() -> None:  # off the loop below: it keeps watching the world meanwhile
            try:
                server.wait_ready()  # imports and kernels done: every agent starts at once
            except (OSError, EOFError) as exc:
                spawn_errors.append(f"the agent server is gone ({exc})")
                return
            # forks start in milliseconds: let the world's join queryable be up first
            while collector.clock is None and world.poll() is None and router.poll() is None:
                time.sleep(0.01)
            if world.poll() is not None or router.poll() is not None:
                return
            for rid in range(sc.run.robots):  # ids as tools.sim gives them
                try:
                    agents[rid] = agent(rid)
                except LaunchError as exc:
                    spawn_errors.append(str(exc))
                    return

        threading.Thread(target=start_agents, name="start-agents", daemon=True).start()
        schedule = Schedule(sc)
        while world.poll() is None:
            if router.poll() is not None:
                print("hunt: error: the router exited during the run", file=sys.stderr)
                break
            if spawn_errors:
                raise LaunchError(spawn_errors[0])
            for kind, rid in schedule.due(collector.clock, args.clock):
                if kind == "join":
                    agents[rid] = agent(rid)
                elif rid in agents and agents[rid].poll() is None:
                    agents[rid].send_signal(signal.SIGTERM)  # the world removed it at its tick
            show_status()
            time.sleep(0.01 if schedule.pending else 0.05)
        wall = time.monotonic() - t_launch
        world_ok = world.returncode == 0
        if world.returncode is not None and not world_ok:
            what = "died" if world.returncode < 0 else "failed"  # killed, or ended with its own error
            print(f"hunt: error: the world {what} ({exit_text(world.returncode)}) {phase(collector.clock)}; "
                  "ending every process", file=sys.stderr, flush=True)
            children.end_all(grace_s=1.5, first=[p for n, p in children.procs if n != "recorder"])
        else:
            collector.done.wait(timeout=2.0)
            time.sleep(0.3)  # the last estimates may trail the world's final message
            t_end = time.monotonic() + 5.0  # agents end by themselves once the run is done
            for n, p in children.procs:
                if n == "agent":
                    try:
                        p.wait(timeout=max(0.0, t_end - time.monotonic()))
                    except subprocess.TimeoutExpired:
                        pass
        end_recorder(recorder, world_ok)
        collector.stop_estimates()
        for s in subs:
            s.undeclare()
        failed = [f for f in children.failed() if f[0] not in ("router", "world")]
        if world_ok:  # after a world failure its agents' statuses say nothing more
            for name, rc in failed:
                print(f"hunt: error: {name} exited with status {rc}", file=sys.stderr)
        status = 0 if world_ok and not failed else 1
        built = collector.build(sc, args.clock)
        if collector.lost:
            print(f"hunt: warning: {collector.lost} truth/estimate messages could not be kept "
                  f"(temporary directory full?); the summary misses them", file=sys.stderr)
        missing = [k for k in range(sc.run.steps + 1) if k not in built.ticks]
        if world_ok and missing:
            print(f"hunt: error: {len(missing)} ticks of truth never arrived (first: {missing[0]})",
                  file=sys.stderr)
            status = 1
        scheduled_left = sum(1 if e[1] == "join" else -1 for e in sc.schedule.events)
        if world_ok and built.ticks and not built.last_robots and sc.run.robots + scheduled_left > 0:
            print(f"hunt: error: the run lost every robot (none was left at its last tick, "
                  f"t = {max(built.ticks) * sc.run.dt_s:g} s); see the leaves above", file=sys.stderr)
            status = 1
        log = held(built)
        collector.close()
        # wall_s: the world's tick loop (what real-time factor means); startup_s: the rest
        tick_wall = collector.world_wall_s if collector.world_wall_s is not None else wall
        extra = {
            "wall_s": tick_wall,
            "startup_s": max(0.0, wall - tick_wall),
            "messages": {**(collector.stats or {"rejected": None, "late": None}),
                         "recorder": recorder_counts(record) if recorder is not None and recorder.returncode == 0
                         else None},
            "recording": record if recorder is not None and recorder.returncode == 0 else None,
        }
        warning = recorder_warning(extra["messages"]["recorder"], args.clock)
        if warning:
            print(warning, file=sys.stderr, flush=True)
        return status, log, extra
    except LaunchError as exc:
        print(f"hunt: error: {exc}", file=sys.stderr, flush=True)
        return 1, None, {}
    except Interrupted:
        signame = signal.Signals(got_signal[-1]).name
        print(f"hunt: interrupted ({signame}) {phase(collector.clock)}; ending every process", file=sys.stderr,
              flush=True)
        status = 130 if got_signal[-1] == signal.SIGINT else 143
        for s in (signal.SIGINT, signal.SIGTERM):  # a second Ctrl-C must not cut the file short
            signal.signal(s, signal.SIG_IGN)
        children.end_all(grace_s=1.5, first=[p for n, p in children.procs if n != "recorder"])
        end_recorder(recorder, run_ok=False)
        collector.stop_estimates()
        log = held(collector.build(sc, args.clock)) if len(collector.raw_truth) else None
        collector.close()
        wall = time.monotonic() - t_launch
        tick_wall = collector.world_wall_s if collector.world_wall_s is not None else wall
        extra = {
            "wall_s": tick_wall,
            "startup_s": None,
            "messages": collector.stats or {"rejected": None, "late": None},
            "recording": record if recorder is not None and recorder.returncode == 0 else None,
            "interrupted": True,
        }
        return status, log, extra
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        try:
            end_recorder(recorder, run_ok=False)  # no-op after a normal end; else a complete file
        finally:
            children.end_all()
            server.close()
        if session is not None:
            session.close()
        if auth is not None:
            auth.remove()
