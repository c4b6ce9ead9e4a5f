"""Helpers of the runtime tests (tests/test_runtime.py): real `hunt` processes and zenoh probes.

Every process is started from the repo root as `python -m tools ...` with its stdout and
stderr in files (no pipe can fill up and block it), and ended by PID: SIGTERM, then SIGKILL
after a grace period. Descendants (the children of `hunt up`) are remembered with their
/proc start time, so a reused PID is never signalled.

No preexec_fn anywhere: the test process holds zenoh sessions (threads), and Python code
between fork and exec is not safe in a threaded process.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Self

import msgpack

from agent import protocol as P
from agent.estimate import Reception
from agent.transport import open_session
from tools.launcher import free_port, wait_listening

REPO = Path(__file__).resolve().parents[1]
TERM_GRACE_S = 5.0  # s, SIGTERM -> SIGKILL in the cleanup
POLL_S = 0.02  # s, polling period of every wait loop
ROUTER_UP_TIMEOUT_S = 15.0  # s, until `hunt router` accepts TCP connections


def wait_for(predicate: Callable[[], object], timeout_s: float, what: str, poll_s: float = POLL_S,
             detail: Callable[[], str] | None = None):
    """Poll `predicate` until it returns something truthy; fail naming `what` on timeout (and
    with `detail()`, e.g. the stderr of the processes involved, when given)."""
    t_end = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > t_end:
            more = f"\n{detail()}" if detail is not None else ""
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}{more}")
        time.sleep(poll_s)


# ------------------------------------------------------------------------------ /proc


def proc_stat(pid: int) -> tuple[str, int, int] | None:
    """(state, ppid, start time in clock ticks) of a live PID from /proc, None if gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = text[text.rindex(")") + 2 :].split()  # fields after "pid (comm) "
    return fields[0], int(fields[1]), int(fields[19])


def proc_cmdline(pid: int) -> list[str]:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return []
    return [a.decode(errors="replace") for a in raw.split(b"\0") if a]


def children_of(pid: int) -> dict[int, int]:
    """{child pid: start time} of every process whose PPid is `pid`."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        st = proc_stat(int(entry))
        if st is not None and st[1] == pid:
            out[int(entry)] = st[2]
    return out


def descendants_of(pid: int) -> dict[int, int]:
    """{pid: start time} of every process below `pid` (children, their children, ...):
    `hunt up`'s agents are children of its agent server (tools/agent_server.py)."""
    out: dict[int, int] = {}
    todo = [pid]
    while todo:
        kids = children_of(todo.pop())
        out.update(kids)
        todo.extend(kids)
    return out


def proc_role(pid: int) -> str:
    """What a process of `hunt up` is: 'router', 'record', 'world', 'agent' (forked:
    its name says so), 'agent-server', 'resource-tracker' (multiprocessing's) or ''.
    Processes started as `python -m tools CMD` are CMD ('router', 'record', 'world')."""
    try:
        comm = Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""
    if comm == "hunt-agent":
        return "agent"
    if comm == "hunt-agent-srv":
        return "agent-server"
    argv = proc_cmdline(pid)
    if any("resource_tracker" in a for a in argv):
        return "resource-tracker"
    for i, a in enumerate(argv[:-1]):
        if a == "-m" and argv[i + 1] == "tools" and i + 2 < len(argv):
            return argv[i + 2]
    return ""


def alive(pid: int, start_ticks: int) -> bool:
    """True if that very process (same PID and start time) still runs (zombies count as dead)."""
    st = proc_stat(pid)
    return st is not None and st[2] == start_ticks and st[0] != "Z"


# ------------------------------------------------------------------------------ processes


class Proc:
    """One `hunt` process started by the test, output in files."""

    def __init__(self, name: str, args: list[str], out_dir: Path, prefix: tuple[str, ...] = (),
                 module: str = "tools"):
        """`prefix`: a command that runs the process, e.g. ('ip', 'netns', 'exec', NS), which
        execs it (the PID is the process's); `module`: what `python -m` runs."""
        self.name, self.args = name, args
        self.out_path = out_dir / f"{name}.out"
        self.err_path = out_dir / f"{name}.err"
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            self.popen = subprocess.Popen(
                [*prefix, sys.executable, "-m", module, *args],
                cwd=REPO,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=err,
            )
        self.t_start = time.monotonic()
        self.pid = self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    def wait(self, timeout_s: float) -> int:
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"{self.name} did not exit within {timeout_s:g} s; stderr:\n{self.stderr()[-3000:]}"
            ) from None

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def signal(self, signum: int) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signum)


class Procs:
    """The processes one test started; `close()` ends every one still running, by PID."""

    def __init__(self, out_dir: Path):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.items: list[Proc] = []
        self.adopted: dict[int, int] = {}  # descendants (pid -> start time), e.g. hunt up's children
        self._names: dict[str, int] = {}

    def start(self, name: str, *args: str, prefix: tuple[str, ...] = (), module: str = "tools") -> Proc:
        n = self._names.get(name, 0)
        self._names[name] = n + 1
        proc = Proc(name if n == 0 else f"{name}-{n}", [str(a) for a in args], self.out_dir, prefix, module)
        self.items.append(proc)
        return proc

    def adopt(self, children: dict[int, int]) -> None:
        self.adopted.update(children)

    def router(self, endpoint: str, *extra: str) -> Proc:
        proc = self.start("router", "router", "--listen", endpoint, *extra)
        if not wait_listening(endpoint, ROUTER_UP_TIMEOUT_S, proc.popen):
            raise AssertionError(f"hunt router did not come up on {endpoint}: {proc.stderr()}")
        return proc

    def close(self) -> None:
        running = [p for p in self.items if p.poll() is None]
        for p in running:
            p.signal(signal.SIGTERM)
        for pid, start in self.adopted.items():
            if alive(pid, start):
                os.kill(pid, signal.SIGTERM)
        t_end = time.monotonic() + TERM_GRACE_S
        for p in running:
            try:
                p.popen.wait(timeout=max(0.0, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.popen.kill()
                p.popen.wait()
        for pid, start in self.adopted.items():
            while alive(pid, start) and time.monotonic() < t_end:
                time.sleep(POLL_S)
            if alive(pid, start):
                os.kill(pid, signal.SIGKILL)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def loopback_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def client_session(endpoint: str):
    return open_session("client", connect=[endpoint])


# ------------------------------------------------------------------------------ observers


class ClockWatch:
    """Latest hunt/<run>/world/clock message, with a condition to wait on."""

    def __init__(self):
        self.cond = threading.Condition()
        self.clock: P.Clock | None = None
        self.count = 0
        self.gaps_s: list[tuple[float, int]] = []  # (wall gap before a running clock, its k)
        self._last_wall: float | None = None

    def on_clock(self, sample) -> None:
        try:
            msg, _, _ = P.decode(sample.payload.to_bytes(), P.Clock)
        except P.ProtocolError:
            return
        now = time.monotonic()
        with self.cond:
            if msg.state == "running" and self._last_wall is not None:
                self.gaps_s.append((now - self._last_wall, msg.k))
            self._last_wall = now
            self.clock = msg
            self.count += 1
            self.cond.notify_all()

    def latest(self) -> P.Clock | None:
        with self.cond:
            return self.clock

    def wait_until(self, predicate: Callable[[P.Clock], bool], timeout_s: float, what: str) -> P.Clock:
        t_end = time.monotonic() + timeout_s
        with self.cond:
            while self.clock is None or not predicate(self.clock):
                left = t_end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}; last clock {self.clock}")
                self.cond.wait(timeout=min(left, 0.1))
            return self.clock


class StatsWatch:
    """Final Stats per key (hunt/<run>/world/stats and hunt/<run>/robot/<id>/stats)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.by_key: dict[str, P.Stats] = {}
        self.malformed = 0

    def on_stats(self, sample) -> None:
        try:
            msg, _, _ = P.decode(sample.payload.to_bytes(), P.Stats)
        except P.ProtocolError:
            self.malformed += 1
            return
        with self.lock:
            self.by_key[str(sample.key_expr)] = msg

    def get(self, key: str) -> P.Stats | None:
        with self.lock:
            return self.by_key.get(key)


def alive_robots(session, run: str, timeout_s: float = 1.0) -> set[int]:
    """Robot ids whose liveliness token hunt/<run>/alive/robot/<id> exists now."""
    out = set()
    for reply in session.liveliness().get(P.key_alive(run, "*"), timeout=timeout_s):
        if reply.ok is not None:
            rid = P.robot_from_key(str(reply.ok.key_expr))
            if rid is not None:
                out.add(rid)
    return out


def no_traceback(*procs: Proc) -> None:
    for p in procs:
        err = p.stderr()
        assert "Traceback" not in err, f"{p.name} printed a traceback:\n{err[-3000:]}"


# ------------------------------------------------------------------------------ garbage

HUGE_ITEMS = 10_000  # > protocol.MAX_ITEMS
OVERSIZE_BYTES = P.MAX_BYTES + 512 * 1024  # > protocol.MAX_BYTES
_NAN, _INF = float("nan"), float("inf")


def _pack(value) -> bytes:
    return msgpack.packb(value, use_bin_type=True)


def _envelope(msg) -> dict:
    return {"schema": P.schema_name(msg), "version": P.SCHEMA_VERSION, "seq": 1, "stamp_ns": 1, **P.to_wire(msg)}


def template(topic: str, robot: int):
    """A valid message of the type that travels on `topic`, for robot `robot`."""
    if topic == "actuate":
        return P.Actuate(robot=robot, k=0, u=(0.1, -0.2), radio=(0.1, 0.2, -0.1, 0.1, 0.2))
    if topic == "radio":
        return P.Radio(robot=robot, k=0, theta=0.1, v=0.2, phi=-0.1, tau=(0.1, 0.2))
    if topic == "sense":
        rec = Reception(sender=robot + 1, rss=-40.0, psi=0.3, theta=0.1, v=0.2, phi=0.0, tau1=0.0, tau2=0.1)
        return P.Sense(robot=robot, k=0, t_s=0.0, theta=0.1, v=0.0, phi=0.0, tau_prev=(0.0, 0.0),
                       u_prev=(0.0, 0.0), camera=(5.0, 0.2), tracer=(1.0, 2.0), receptions=(rec,), n_alive=4)
    if topic == "clock":
        return P.Clock(k=0, t_s=0.0, state="running", robots=(0, 1, 2))
    if topic == "join":
        return P.JoinRequest(robot=-1, nonce="garbage")
    raise ValueError(f"unknown topic {topic!r}")


EXPECT = {"actuate": P.Actuate, "radio": P.Radio, "sense": P.Sense, "clock": P.Clock, "join": P.JoinRequest}


def _field_variants(d: dict) -> list[dict]:
    """Copies of the wire map `d` with one field (or one float inside a field) made invalid."""
    bad_values = ["x", None, [], {}, _NAN, _INF, -_INF, True, -1, 2**63, -(2**63), 1.5, [_NAN] * 3, b"\x00"]
    out = []
    for name, value in d.items():
        for bad in bad_values:
            out.append({**d, name: bad})
        out.append({k: v for k, v in d.items() if k != name})  # field missing
        if isinstance(value, list):
            out.append({**d, name: [0.0] * HUGE_ITEMS})
            out.append({**d, name: value + value + [0.0]})  # wrong length
            for i, item in enumerate(value):
                for bad in (_NAN, _INF, "x", None):
                    out.append({**d, name: value[:i] + [bad] + value[i + 1 :]})
                if isinstance(item, list):  # nested (receptions, rel_pos)
                    for j in range(len(item)):
                        for bad in (_NAN, -_INF, "x"):
                            out.append({**d, name: value[:i] + [item[:j] + [bad] + item[j + 1 :]] + value[i + 1 :]})
    return out


def malformed(topic: str, robot: int, rng) -> list[bytes]:
    """Payloads that protocol.decode(., EXPECT[topic]) must refuse, one of each kind of fault:
    random bytes, msgpack of the wrong type, wrong/absent schema, wrong version, bad envelope,
    another message type, every field wrong/missing/NaN/inf/huge, truncated encodings."""
    base = template(topic, robot)
    d = _envelope(base)
    cands: list[bytes] = []
    cands += [rng.bytes(int(n)) for n in rng.integers(0, 300, size=40)]
    cands += [_pack(x) for x in (None, True, 1, -1, 3.5, "hunt.Actuate", b"\x01", [], [1, 2, 3], {}, {"a": 1}, [d])]
    cands.append(b"\x81\x01\x02")  # {1: 2}: a map key that is not a string
    for s in ("hunt.Nope", "Actuate", "hunt.", "", 5, None, ["hunt.Actuate"]):
        cands.append(_pack({**d, "schema": s}))
    cands.append(_pack({k: v for k, v in d.items() if k != "schema"}))
    for v in (0, 2, -1, "1", None, 2**40, [1]):
        cands.append(_pack({**d, "version": v}))
    cands.append(_pack({k: v for k, v in d.items() if k != "version"}))
    for seq in (-1, "0", 1.5, True, None):
        cands.append(_pack({**d, "seq": seq}))
    for stamp in ("0", 1.5, None, True):
        cands.append(_pack({**d, "stamp_ns": stamp}))
    other = P.Clock(0, 0.0, "running", ()) if topic != "clock" else P.Actuate(0, 0, (0.0, 0.0))
    cands.append(P.encode(other))  # a valid message of another type
    body = {k: v for k, v in d.items() if k not in ("schema", "version", "seq", "stamp_ns")}
    head = {k: d[k] for k in ("schema", "version", "seq", "stamp_ns")}
    cands += [_pack({**head, **v}) for v in _field_variants(body)]
    # NaN / inf through the dataclass encoder itself (encode does not validate)
    for f in float_fields(base):
        for bad in (_NAN, _INF, -_INF):
            cands.append(P.encode(replace_float(base, f, bad)))
    full = P.encode(base)
    cands += [full[: int(c)] for c in rng.integers(0, len(full), size=20)]  # truncated
    kept = []
    for c in cands:
        try:
            P.decode(c, EXPECT[topic])
        except P.ProtocolError:
            kept.append(c)
    return kept


def float_fields(msg) -> list[str]:
    return [f.name for f in dataclasses.fields(msg) if isinstance(getattr(msg, f.name), (float, tuple))
            and f.name not in ("receptions", "robots")]


def replace_float(msg, name: str, bad: float):
    """`msg` with the float field `name` (or the first float of a tuple field) set to `bad`."""
    value = getattr(msg, name)
    if isinstance(value, tuple):
        value = (bad, *value[1:])
    else:
        value = bad
    return dataclasses.replace(msg, **{name: value})


def foreign(topic: str, robot: int) -> list[bytes]:
    """Messages that decode but that the receiver must refuse: another robot's id on this
    robot's key (impersonation), or a tick far in the future (world topics only)."""
    base = template(topic, robot)
    out = [P.encode(dataclasses.replace(base, robot=robot + 1)), P.encode(dataclasses.replace(base, robot=robot + 7))]
    if topic in ("actuate", "radio"):
        out.append(P.encode(dataclasses.replace(base, k=2**40)))
    return out


def garbage(topic: str, robot: int, rng, n: int) -> list[bytes]:
    """At least `n` refused payloads for `topic`: every kind of fault once, then random picks."""
    pool = malformed(topic, robot, rng)
    if topic in ("actuate", "radio", "sense"):
        pool += foreign(topic, robot)
    extra = [pool[int(i)] for i in rng.integers(0, len(pool), size=max(0, n - len(pool)))]
    return pool + extra
