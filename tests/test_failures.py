"""Failure handling with real processes (issue 6).

* a robot that hangs (SIGSTOP) is dropped by the lockstep world after `--max-misses`
  deadlines of `--deadline-s`; the run goes on; after SIGCONT it notices (the clock no longer
  lists it), asks to re-join with its id and gets a body again: membership shows leave, join;
* the world killed mid-run: every process of `hunt up` ends within 10 s, `hunt up` exits
  non-zero, and the recording opens (after `hunt mcap recover` if it was cut short).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from agent import protocol as P
from tools.mcap_io import open_recording
from tests.runtime_helpers import ClockWatch, Procs, alive, client_session, descendants_of, loopback_endpoint, \
    no_traceback, proc_cmdline, proc_role, wait_for

pytestmark = pytest.mark.slow  # every test starts real processes

STOP_AT_S = 30.0  # simulated s
RUN_DURATION_S = 60.0  # simulated s: 30 s past the stop; the re-join takes a tick or two (0.05 s measured)
DEADLINE_S = 0.2  # lockstep wall-clock deadline per tick
MAX_MISSES = 3
DROP_WALL_MAX_S = DEADLINE_S * MAX_MISSES + 2.0  # documented bound + scheduling slack
REJOIN_WALL_MAX_S = 10.0
RUN_TIMEOUT_S = 240.0
EXIT_TIMEOUT_S = 20.0
ALL_GONE_MAX_S = 10.0  # issue 6: no process hangs after the world dies
VICTIM = 2


def _truth_events(raw: list[bytes]) -> list[tuple[float, int, str]]:
    out = []
    for data in raw:
        msg, _, _ = P.decode(data, P.Truth)
        out.extend(msg.events)
    return sorted(out)


def test_a_stopped_robot_is_dropped_and_rejoins_after_sigcont(tmp_path):
    run = f"sigstop-{os.getpid()}"
    with Procs(tmp_path / "procs") as procs:
        ep = loopback_endpoint()
        procs.router(ep)
        session = client_session(ep)
        try:
            watch, raw_truth = ClockWatch(), []
            subs = [session.declare_subscriber(P.key_world(run, "clock"), watch.on_clock),
                    session.declare_subscriber(P.key_world(run, "truth"), lambda s: raw_truth.append(s.payload.to_bytes()))]
            world = procs.start("world", "world", "hunt", "--connect", ep, "--run", run, "--duration", str(RUN_DURATION_S),
                                "--clock", "lockstep", "--deadline-s", str(DEADLINE_S), "--max-misses", str(MAX_MISSES))
            agents = {i: procs.start(f"agent{i}", "agent", "--connect", ep, "--run", run, "--id", str(i))
                      for i in range(4)}
            watch.wait_until(lambda c: c.state == "running" and c.t_s >= STOP_AT_S, RUN_TIMEOUT_S,
                             f"the clock to pass {STOP_AT_S} s")
            agents[VICTIM].signal(signal.SIGSTOP)
            t_stop = time.monotonic()
            watch.wait_until(lambda c: c.state == "running" and VICTIM not in c.robots, DROP_WALL_MAX_S,
                             f"robot {VICTIM} to be dropped")
            drop_wall = time.monotonic() - t_stop
            agents[VICTIM].signal(signal.SIGCONT)
            t_cont = time.monotonic()
            watch.wait_until(lambda c: VICTIM in c.robots, REJOIN_WALL_MAX_S, f"robot {VICTIM} to re-join")
            rejoin_wall = time.monotonic() - t_cont
            assert world.wait(RUN_TIMEOUT_S) == 0, world.stderr()[-3000:]
            for i, p in agents.items():
                assert p.wait(EXIT_TIMEOUT_S) == 0, f"agent {i}: {p.stderr()[-2000:]}"
            no_traceback(world, *agents.values())
            time.sleep(0.3)
            for s in subs:
                s.undeclare()
        finally:
            session.close()
    events = [(t, r, kind) for t, r, kind in _truth_events(raw_truth) if r == VICTIM]
    print(f"\n[sigstop] dropped {drop_wall:.2f} s wall after SIGSTOP (bound {DEADLINE_S * MAX_MISSES:.1f} s + "
          f"slack), back {rejoin_wall:.2f} s after SIGCONT; robot {VICTIM} events {events}")
    assert [kind for _, _, kind in events] == ["join", "leave", "join"], events
    assert events[1][0] >= STOP_AT_S
    assert f"robot {VICTIM} left at t = " in world.stderr() and f"dropped, missed {MAX_MISSES} deadlines" in world.stderr()
    assert "re-joined run" in agents[VICTIM].stderr()


REJOIN_CYCLES = 20  # issue 17: dropped and back in, with its id, on the first try, 20 times in a row


# a soak (20 cycles, ~25 s): in the CI group (.ci/run: -m integration -n 0), not the README's
# command, which keeps the one-cycle test above
@pytest.mark.integration
def test_a_dropped_robot_gets_back_in_on_the_first_try_every_time(tmp_path):
    """SIGSTOP past the deadlines, SIGCONT, REJOIN_CYCLES times: every time the world drops the
    robot once and takes it back at its first request (clocks queued while it hung must not
    read as a second drop; issue 17 saw 'id already in use' and the agent leaving)."""
    run = f"rejoin-{os.getpid()}"
    with Procs(tmp_path / "procs") as procs:
        ep = loopback_endpoint()
        procs.router(ep)
        session = client_session(ep)
        try:
            watch = ClockWatch()
            sub = session.declare_subscriber(P.key_world(run, "clock"), watch.on_clock)
            world = procs.start("world", "world", "hunt", "--connect", ep, "--run", run, "--robots", "2",
                                "--duration", "3600", "--clock", "lockstep", "--deadline-s", str(DEADLINE_S),
                                "--max-misses", str(MAX_MISSES))
            agents = {i: procs.start(f"agent{i}", "agent", "--connect", ep, "--run", run, "--id", str(i))
                      for i in range(2)}
            watch.wait_until(lambda c: c.state == "running" and c.t_s >= 1.0, RUN_TIMEOUT_S, "the run to start")
            walls = []
            for cycle in range(REJOIN_CYCLES):
                agents[1].signal(signal.SIGSTOP)
                watch.wait_until(lambda c: c.state == "running" and 1 not in c.robots, DROP_WALL_MAX_S,
                                 f"robot 1 to be dropped (cycle {cycle})")
                time.sleep(0.2)  # more clocks queue up while it is stopped
                agents[1].signal(signal.SIGCONT)
                t_cont = time.monotonic()
                watch.wait_until(lambda c: c.state == "running" and 1 in c.robots, REJOIN_WALL_MAX_S,
                                 f"robot 1 to re-join (cycle {cycle})")
                walls.append(time.monotonic() - t_cont)
                time.sleep(0.2)  # it runs a while (hundreds of lockstep ticks) with its fresh filters
            assert agents[1].poll() is None and agents[0].poll() is None
            world.signal(signal.SIGTERM)
            world.wait(EXIT_TIMEOUT_S)
            for p in agents.values():
                p.wait(EXIT_TIMEOUT_S)
            sub.undeclare()
        finally:
            session.close()
    err = agents[1].stderr()
    print(f"\n[re-join x{REJOIN_CYCLES}] back {min(walls):.2f}-{max(walls):.2f} s wall after SIGCONT")
    assert err.count("the world dropped this robot") == REJOIN_CYCLES, err[-3000:]
    assert err.count("re-joined run") == REJOIN_CYCLES, err[-3000:]
    assert "did not take this robot back" not in err and "already in use" not in world.stderr(), err[-3000:]
    assert world.stderr().count("robot 1 left at t = ") == REJOIN_CYCLES
    assert "robot 0 left" not in world.stderr()
    no_traceback(world, *agents.values())


def test_world_killed_mid_run_everything_ends_and_the_recording_opens(tmp_path):
    rec = tmp_path / "run.mcap"
    up = subprocess.Popen([sys.executable, "-m", "tools", "up", "hunt", "--duration", "600", "--clock", "realtime",
                           "--rate", "4", "--record", str(rec)], stdin=subprocess.DEVNULL,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    kids: dict[int, int] = {}
    try:
        def running() -> bool:
            kids.update(descendants_of(up.pid))
            assert up.poll() is None, "hunt up exited early"
            return sum(proc_role(p) == "agent" for p in kids) == 4 and "world" in map(proc_role, kids) \
                and rec.exists()

        wait_for(running, 60.0, "hunt up to start its run")
        time.sleep(3.0)  # a few simulated seconds are recorded
        kids.update(descendants_of(up.pid))
        world = [p for p in kids if proc_role(p) == "world"][0]
        t0 = time.monotonic()
        os.kill(world, signal.SIGKILL)
        _, err = up.communicate(timeout=ALL_GONE_MAX_S + 20)
        elapsed = time.monotonic() - t0
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
    left = [(pid, proc_cmdline(pid)) for pid, start in kids.items() if alive(pid, start)]
    print(f"\n[world killed] hunt up exit {up.returncode} after {elapsed:.2f} s; left {left}")
    assert up.returncode != 0
    assert elapsed < ALL_GONE_MAX_S, err[-2000:]
    assert not left, left
    report = subprocess.run([sys.executable, "-m", "tools", "report", str(rec), "--json"],
                            capture_output=True, text=True, timeout=120)
    if report.returncode != 0:  # cut short: the report says so and names recover
        assert "recover" in report.stderr, report.stderr
        fixed = tmp_path / "fixed.mcap"
        rc = subprocess.run([sys.executable, "-m", "tools", "mcap", "recover", str(rec), str(fixed)],
                            capture_output=True, text=True, timeout=120)
        assert rc.returncode == 0, rc.stderr
        rec = fixed
    with open_recording(rec) as recording:
        truth = [m for m in recording.messages() if m.schema == "hunt.Truth"]
    print(f"[world killed] {len(truth)} truth messages in the recording")
    assert len(truth) > 10, "the recording holds the ticks before the kill"


STALL_AT_S = 3.0  # simulated s (realtime at rate 1: wall s after the start)
STALL_S = 1.0  # wall s the robot is stopped: 20 senses of 50 ms queue for it
STALL_TICKS = round(STALL_S / 0.05)
STALL_SLACK_TICKS = 4  # the senses of the last ~1.25 periods before SIGCONT are still answerable
STALE_SENT_MAX = 3  # stalled ticks whose command still comes after the tick (1 measured, 13-18 before)
# commands each robot that was not stopped may skip, of 160: those of ticks it really fell behind on
# (its first ticks, compiled code cold; robot 1's catch-up burst; the other tests' processes on the
# same 2 cores): 0-1 measured alone, 1 with a CPU hog beside, 3 in CI. A rule that misjudged the
# period or the clocks would skip most of them.
OTHERS_SKIPPED_MAX = 8
ALL_LATE_TICKS_MAX = 4  # ticks the world counts every robot late in (the stall is one robot's; 0 measured)


class _TickTimes:
    """When this test's session saw each robot's sense and actuate of each tick."""

    def __init__(self):
        self.lock = threading.Lock()
        self.sense: dict[tuple[int, int], float] = {}  # (robot, k) -> monotonic s
        self.actuate: dict[tuple[int, int], float] = {}

    def on(self, kind: str, cls):
        def cb(sample) -> None:
            now = time.monotonic()
            msg, _, _ = P.decode(sample.payload.to_bytes(), cls)
            with self.lock:
                getattr(self, kind).setdefault((msg.robot, msg.k), now)
        return cb

    def sent_after_close(self, robot: int, t0: float, t1: float) -> list[int]:
        """Ticks k of this robot whose sense came between t0 and t1 and whose command came
        after the world had sent tick k + 1 (tick k closed)."""
        with self.lock:
            return sorted(k for (i, k), t in self.actuate.items() if i == robot
                          and t0 <= self.sense.get((i, k), -1.0) <= t1
                          and (i, k + 1) in self.sense and t > self.sense[(i, k + 1)])

    def unanswered(self, robot: int) -> list[int]:
        """Ticks of this robot with a sense and no command (the last tick aside)."""
        with self.lock:
            ks = [k for (i, k) in self.sense if i == robot]
            return sorted(k for k in ks if k < max(ks) and (robot, k) not in self.actuate)


def test_a_realtime_robot_that_fell_behind_sends_no_command_the_world_must_discard(tmp_path):
    """A realtime robot stopped for STALL_S finds STALL_TICKS senses queued when it resumes.
    It answers each (its filters take every measurement) but sends only the commands whose
    tick is still open: the world counts the stalled ticks late and gets (almost) none of its
    commands after their tick. Before, it got one for every queued sense, all discarded, and
    their run in one batch could make the router's no-burst rate bound cut the fresh command
    behind them. This test's own session sees robot 1's senses and commands: a command of
    the stalled ticks that comes after the sense of the next tick came after its tick closed
    (without the skip: 13-18 of the 20, the router having cut the others)."""
    run = f"stall-{os.getpid()}"
    times = _TickTimes()
    with Procs(tmp_path / "procs") as procs:
        ep = loopback_endpoint()
        procs.router(ep)
        session = client_session(ep)
        try:
            watch = ClockWatch()
            subs = [session.declare_subscriber(P.key_world(run, "clock"), watch.on_clock),
                    *(session.declare_subscriber(P.key_robot(run, i, kind), times.on(kind, cls))
                      for i in range(3) for kind, cls in (("sense", P.Sense), ("actuate", P.Actuate)))]
            world = procs.start("world", "world", "hunt", "--connect", ep, "--run", run, "--robots", "3",
                                "--duration", "8", "--clock", "realtime")
            agents = {i: procs.start(f"agent{i}", "agent", "--connect", ep, "--run", run, "--id", str(i))
                      for i in range(3)}
            watch.wait_until(lambda c: c.state == "running" and c.t_s >= STALL_AT_S, RUN_TIMEOUT_S,
                             f"the clock to pass {STALL_AT_S} s")
            agents[1].signal(signal.SIGSTOP)
            t_stop = time.monotonic()
            time.sleep(STALL_S)
            agents[1].signal(signal.SIGCONT)
            t_cont = time.monotonic()
            assert world.wait(RUN_TIMEOUT_S) == 0, world.stderr()[-3000:]
            for i, p in agents.items():
                assert p.wait(EXIT_TIMEOUT_S) == 0, f"agent {i}: {p.stderr()[-2000:]}"
            for sub in subs:
                sub.undeclare()
        finally:
            session.close()
    no_traceback(world, *agents.values())
    done = re.search(r"late (\d+) \(stale arrivals (\d+)\) in (\d+) tick\(s\), (\d+) of them with every robot late",
                     world.stderr())
    assert done, world.stderr()[-2000:]
    late, stale_arrivals, late_ticks, all_late = map(int, done.groups())
    skipped = re.search(r"did not send (\d+) command\(s\) whose tick the world had already closed", agents[1].stderr())
    after_close = times.sent_after_close(1, t_stop, t_cont)  # the ticks robot 1 slept through
    others = {i: times.unanswered(i) for i in (0, 2)}
    print(f"\n[stall] robot 1 stopped {STALL_S:g} s ({STALL_TICKS} ticks): world late {late}, stale arrivals "
          f"{stale_arrivals}; robot 1 did not send {skipped.group(1) if skipped else 0}, sent {len(after_close)} "
          f"after their tick {after_close}; robots 0 and 2 left unanswered {others}; late in {late_ticks} "
          f"tick(s), every robot in {all_late}")
    assert skipped, agents[1].stderr()[-2000:]
    assert STALL_TICKS - STALL_SLACK_TICKS <= int(skipped.group(1)) <= STALL_TICKS + STALL_SLACK_TICKS
    assert len(after_close) <= STALE_SENT_MAX, after_close
    assert len(times.sense) >= 3 * 150, len(times.sense)  # the test saw the run (160 ticks)
    assert late >= STALL_TICKS - STALL_SLACK_TICKS  # the stalled ticks are still counted late
    # robot 1's stall is one robot's: its ticks are late ticks, and the others answered most of them
    assert STALL_TICKS - STALL_SLACK_TICKS <= late_ticks <= late, (late_ticks, late)
    assert all_late <= ALL_LATE_TICKS_MAX, all_late
    for i in (0, 2):  # the others kept up and sent (almost) every command
        other = re.search(r"did not send (\d+) command", agents[i].stderr())
        assert other is None or int(other.group(1)) <= OTHERS_SKIPPED_MAX, (others[i], agents[i].stderr()[-2000:])


ROUTER_DOWN_AT_WALL_S = 4.0  # s after the first running clock
ROUTER_DOWN_S = 1.0  # s between the router's end and its restart
RT_DURATION_S = 24.0  # simulated, realtime at rate 2: 12 s wall


# SIGKILL (no goodbye to any session) in the README's command; SIGTERM in the CI group too
@pytest.mark.parametrize("signum", [pytest.param(signal.SIGTERM, marks=pytest.mark.integration), signal.SIGKILL],
                         ids=["SIGTERM", "SIGKILL"])
def test_a_router_restart_during_a_realtime_run_is_survived(tmp_path, signum):
    """Kill the router mid-run and start it again on the same port: sessions reconnect (zenoh
    re-declares tokens and subscribers), no robot leaves, the run completes, and the gap is
    counted as late commands."""
    run = f"router-restart-{signum}-{os.getpid()}"
    with Procs(tmp_path / "procs") as procs:
        ep = loopback_endpoint()
        router = procs.router(ep)
        world = procs.start("world", "world", "hunt", "--connect", ep, "--run", run, "--robots", "2",
                            "--duration", str(RT_DURATION_S), "--clock", "realtime", "--rate", "2")
        agents = {i: procs.start(f"agent{i}", "agent", "--connect", ep, "--run", run, "--id", str(i))
                  for i in range(2)}
        wait_for(lambda: "starting" in world.stderr(), 60.0, "the world to start ticking")
        time.sleep(ROUTER_DOWN_AT_WALL_S)
        router.signal(signum)
        router.wait(EXIT_TIMEOUT_S)
        time.sleep(ROUTER_DOWN_S)
        procs.router(ep)
        assert world.wait(RUN_TIMEOUT_S) == 0, world.stderr()[-3000:]
        for i, p in agents.items():
            assert p.wait(EXIT_TIMEOUT_S) == 0, f"agent {i}: {p.stderr()[-2000:]}"
        no_traceback(world, *agents.values())
    done = [ln for ln in world.stderr().splitlines() if " done: " in ln][0]
    late = int(done.split("late ")[1].split()[0])
    kept = int(done.split("router outages ")[1].split(",")[0])
    print(f"\n[router restart] {done}")
    assert "dropped, missed" not in world.stderr()
    assert kept == 2, "both robots' tokens vanished with the router and were kept"
    assert late > 0, "the outage shows as late (held) commands"
    # a router that ends cleanly undeclares the world's token to the agents while they still
    # count it connected: they must not take that for the world leaving
    for p in agents.values():
        assert "error" not in p.stderr() and "is done at t = 24 s" in p.stderr(), p.stderr()


def test_latency_histogram_matches_numpy_percentiles_within_one_bin():
    """The world keeps latencies in fixed bins (constant memory over a 30-minute soak)."""
    import math

    import numpy as np

    from world.node import LatencyHistogram

    rng = np.random.default_rng(7)
    x = np.concatenate([rng.lognormal(math.log(2e-3), 0.6, 50_000), [5.0, 0.0]])  # one overflow, one zero
    h = LatencyHistogram()
    for v in x:
        h.add(float(v))
    for q in (50, 90, 99):
        assert abs(h.percentile_ms(q) - float(np.percentile(x, q)) * 1e3) <= LatencyHistogram.BIN_S * 1e3, q
    assert math.isnan(LatencyHistogram().percentile_ms(50))


class _Sample:
    """What a zenoh subscriber hands the sense callback: only `.payload.to_bytes()` is read."""

    def __init__(self, data: bytes):
        self.payload = self
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


def test_a_tick_in_flight_while_the_agent_shuts_down_is_no_traceback(capfd):
    """CI once saw `callback error ... zenoh.ZError: session closed` from an agent ended by
    SIGTERM: a sense callback already running published after the session closed. A real
    session is closed under the callback here; the shutdown case is silent and uncounted, the
    same failure while running counts as a publish error instead of escaping to zenoh."""
    from agent.node import AgentNode
    from agent.transport import open_session

    session = open_session("peer", connect=[])
    pub = session.declare_publisher("hunt/test/closed")
    session.close()
    node = AgentNode("tcp/127.0.0.1:1", "test", 0, join_timeout_s=1.0, world_timeout_s=1.0)
    node.step = lambda data: pub.put(data)
    node.stop.set()  # SIGTERM arrived
    node._on_sense(_Sample(b"tick"))
    assert node.publish_errors == 0
    node.stop.clear()  # the same while running: counted, not raised
    node._on_sense(_Sample(b"tick"))
    assert node.publish_errors == 1
    assert "Traceback" not in capfd.readouterr().err
