"""The distributed runtime as real processes: `hunt router`, `hunt world`, `hunt agent`, `hunt up`.

Every test starts its own router on a free loopback port (multicast scouting is off in
agent.transport), uses a unique run name, and ends every process it started by PID
(tests/runtime_helpers.Procs: SIGTERM, then SIGKILL). The test process itself opens a zenoh
client session to observe the clock, truth and stats, and to publish garbage.

Acceptance list of the runtime issue:
  1. lockstep over Zenoh == in-process, bit for bit (trajectory .npz and JSON summary);
  2. robots join and leave a running world (a 4th agent joins, a SIGKILLed one leaves);
  3. no robot subscribes to truth (a publisher on it has no matching subscriber);
  4. thousands of malformed messages are counted and dropped, nothing crashes, the run is
     still bit for bit the in-process one;
  5. an agent with no world / no router / an id in use exits with a clear error;
  6. `hunt up` leaves no process behind (SIGTERM, SIGINT, a child that dies);
  7. realtime clock smoke test.
Tests that currently fail on a known library gap are at the end of the file so that
`pytest -x` runs everything else first.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import time
import uuid
from collections import Counter

import numpy as np
import pytest
import zenoh

from agent import protocol as P
from agent.params import RunParams, Scenario
from tests.runtime_helpers import (
    OVERSIZE_BYTES,
    ClockWatch,
    Procs,
    StatsWatch,
    alive,
    alive_robots,
    client_session,
    descendants_of,
    garbage,
    loopback_endpoint,
    no_traceback,
    proc_cmdline,
    proc_role,
    template,
    wait_for,
)
from tests.warm_agent import READY as WARM_READY
from tools.launcher import Collector, runlog_from_messages
from tools.scenario_files import load_scenario
from tools.sim import run as sim_run

# ----------------------------------------------------------------------------- constants

DT_S = 0.05  # s, run.dt_s of the built-in scenarios
RUN_TIMEOUT_S = 90.0  # s wall, for one lockstep run of <= 40 simulated s
FULL_RUN_TIMEOUT_S = 120.0  # s wall, for the full 120 s hunt (measured ~15 s here)
JOIN_TIMEOUT_S = 20.0  # s wall, from starting agents until their tokens are visible
EXIT_TIMEOUT_S = 15.0  # s wall, a process that should be ending
LEAVE_TOL_S = 0.5  # s simulated, from the SIGKILL of an agent to its leave event
BUILD_PEAK_FACTOR = 3.0  # Collector.build's peak memory: the arrays (twice while they grow, once cropped) ...
SPOOL_CHUNK_MARGIN_B = 3 * (1 << 22)  # ... plus a few spool chunks and one decoded message
JOIN_NEWCOMER_AT_S = 5.0  # s simulated, start the 4th agent once the clock passes this
REALTIME_PACE_TOL = 0.02  # fraction: a realtime run may end at most this much early (last tick)
KILL_AT_S = 15.0  # s simulated, SIGKILL an agent once the clock passes this
MATCH_TIMEOUT_S = 5.0  # s wall, for a declared subscriber to be seen as matching
NO_MATCH_OBSERVE_S = 1.0  # s wall, how long "no subscriber on truth" is watched per phase
FLOOD_SETTLE_S = 1.5  # s wall, after the flood, before the run is allowed to start
NO_WORLD_JOIN_TIMEOUT_S = 2.0  # --join-timeout-s of the agent that finds no world
NO_WORLD_GIVE_UP_SLACK_S = 1.5  # s wall, --join-timeout-s after its first try -> exit, on a loaded one
UP_STARTED_TIMEOUT_S = 30.0  # s wall, until `hunt up` printed "starting"
UP_EXIT_MAX_S = 10.0  # s wall, `hunt up` must end within this after a signal / a dead child
# every process of a 4-robot `hunt up`: router, recorder, world, the agent server and
# multiprocessing's resource tracker (tools/agent_server.py), and the 4 agents
ROLES_OF_UP = {"router": 1, "record": 1, "world": 1, "agent-server": 1, "resource-tracker": 1, "agent": 4}
GARBAGE_SEED = 20240601  # rng of the garbage payloads
GARBAGE_PER_WORLD_KEY = 300  # payloads per actuate key
GARBAGE_PER_SENSE_KEY = 400  # payloads per agent sense key
GARBAGE_CLOCK = 300  # payloads on the clock
LOCKSTEP_CASES = [(3, 30.0), (2, None)]  # (seed, duration s); None: the scenario's 120 s
IGNORED_SUMMARY_KEYS = {
    "wall_s", "realtime_factor", "clock", "messages", "membership_events", "startup_s", "recording",
}

ROBOTS_HUNT = 4  # run.robots of the hunt scenario


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture
def endpoint(procs, request):
    """A router on a free port; `@pytest.mark.router_args(...)` passes it options."""
    mark = request.node.get_closest_marker("router_args")
    ep = loopback_endpoint()
    procs.router(ep, *(mark.args if mark else ()))
    return ep


@pytest.fixture
def session(endpoint):
    s = client_session(endpoint)
    yield s
    s.close()


def world_args(run: str, ep: str, *extra: str) -> list[str]:
    return ["world", "hunt", "--connect", ep, "--run", run, *extra]


def agent_args(run: str, ep: str, *extra: str) -> list[str]:
    return ["agent", "--connect", ep, "--run", run, *extra]


def json_line(text: str) -> dict:
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    assert len(lines) == 1, f"expected one JSON line on stdout, got:\n{text}"
    return json.loads(lines[0])


# ------------------------------------------------------------- 1. lockstep == in-process


@pytest.fixture(scope="module")
def lockstep_runs(tmp_path_factory):
    """(seed, duration) -> the `hunt up --clock lockstep` and `hunt sim` outputs, run once."""
    group = Procs(tmp_path_factory.mktemp("lockstep"))
    cache: dict = {}

    def get(seed: int, duration: float | None) -> dict:
        if (seed, duration) in cache:
            return cache[(seed, duration)]
        tag = f"s{seed}-d{duration or 'default'}"
        common = ["hunt", "--seed", str(seed)] + ([] if duration is None else ["--duration", str(duration)])
        a, b = group.out_dir / f"{tag}-up.npz", group.out_dir / f"{tag}-sim.npz"
        timeout = RUN_TIMEOUT_S if duration is not None else FULL_RUN_TIMEOUT_S
        up = group.start(f"up-{tag}", "up", *common, "--no-record", "--clock", "lockstep", "--run",
                         f"lockstep-{tag}-{os.getpid()}-{uuid.uuid4().hex[:6]}",
                         "--trajectory", str(a), "--json")
        rc_up = up.wait(timeout)
        sim = group.start(f"sim-{tag}", "sim", *common, "--trajectory", str(b), "--json")
        rc_sim = sim.wait(timeout)
        out = {"up": up, "sim": sim, "rc_up": rc_up, "rc_sim": rc_sim, "npz_up": a, "npz_sim": b}
        cache[(seed, duration)] = out
        return out

    yield get
    group.close()


@pytest.mark.parametrize(
    ("seed", "duration"),
    # the 120 s hunt in the README's command; the second seed (30 s) in the CI group
    [pytest.param(s, d, marks=[pytest.mark.slow] if d is None else [pytest.mark.integration],
                  id=f"seed{s}-{d or 120:g}s")
     for s, d in LOCKSTEP_CASES],
)
@pytest.mark.slow
def test_lockstep_over_zenoh_equals_in_process_bit_for_bit(lockstep_runs, seed, duration):
    r = lockstep_runs(seed, duration)
    assert r["rc_up"] == 0, r["up"].stderr()[-3000:]
    assert r["rc_sim"] == 0, r["sim"].stderr()[-3000:]
    no_traceback(r["up"], r["sim"])
    with np.load(r["npz_up"]) as a, np.load(r["npz_sim"]) as b:
        assert sorted(a.files) == sorted(b.files) == ["robots", "t", "target"]
        for name in a.files:
            assert a[name].dtype == b[name].dtype and a[name].shape == b[name].shape, name
            assert np.array_equal(a[name], b[name], equal_nan=True), (
                f"{name} differs: max |diff| {np.nanmax(np.abs(a[name] - b[name]))}"
            )
    up, sim = json_line(r["up"].stdout()), json_line(r["sim"].stdout())
    assert up["clock"] == "lockstep" and sim["clock"] == "inprocess"
    assert up["steps"] == sim["steps"] == round((duration or 120.0) / DT_S)
    assert {k: v for k, v in up.items() if k not in IGNORED_SUMMARY_KEYS} == {
        k: v for k, v in sim.items() if k not in IGNORED_SUMMARY_KEYS
    }
    assert up["messages"]["rejected"] == 0 and up["messages"]["late"] == 0, up["messages"]


# -------------------------------------------------------- 2. membership with real processes


@pytest.mark.slow
def test_robots_join_and_leave_a_running_world(procs, endpoint, session, run_name):
    run, ep = run_name, endpoint
    watch, collector, stats = ClockWatch(), Collector(), StatsWatch()
    event_wall: dict[tuple[int, str], float] = {}
    latest_truth_t = [0.0]  # simulated time of the newest truth: the clock comes once per second

    def on_truth(sample):
        collector.on_truth(sample)
        msg, _, _ = P.decode(sample.payload.to_bytes(), P.Truth)
        latest_truth_t[0] = max(latest_truth_t[0], msg.t_s)
        for _, rid, kind in msg.events:
            event_wall.setdefault((rid, kind), time.monotonic())

    subs = [
        session.declare_subscriber(P.key_world(run, "clock"), watch.on_clock),
        session.declare_subscriber(P.key_world(run, "truth"), on_truth),
        session.declare_subscriber(P.key_world(run, "stats"), stats.on_stats),
    ]
    duration = 40.0
    # the newcomer is warm (imports and kernels loaded, as `hunt up` forks a joiner from its
    # warm server) and asks to join only on SIGUSR1: a cold interpreter's 1-3 s of imports
    # (more under CI load) let the lockstep world run past its 40 s before the join (CI, once)
    newcomer = procs.start("agent3", *agent_args(run, ep)[1:], module="tests.warm_agent")
    world = procs.start("world", *world_args(run, ep, "--robots", "3", "--duration", str(duration),
                                              "--clock", "lockstep"))
    first = {i: procs.start(f"agent{i}", *agent_args(run, ep, "--id", str(i))) for i in range(3)}
    wait_for(lambda: WARM_READY in newcomer.stdout() or newcomer.poll() is not None, JOIN_TIMEOUT_S,
             "the warm newcomer to be ready", detail=lambda: newcomer.stderr()[-3000:])
    assert newcomer.poll() is None, newcomer.stderr()[-3000:]
    watch.wait_until(lambda c: c.state == "running" and c.t_s >= JOIN_NEWCOMER_AT_S, RUN_TIMEOUT_S,
                     f"the clock to pass {JOIN_NEWCOMER_AT_S} s")
    t_newcomer = watch.latest().t_s
    newcomer.signal(signal.SIGUSR1)
    go_wall = time.monotonic()
    wait_for(lambda: (3, "join") in event_wall, JOIN_TIMEOUT_S, "the 4th agent's join event",
             detail=lambda: f"newcomer's stderr:\n{newcomer.stderr()[-3000:]}\nworld's stderr:\n{world.stderr()[-3000:]}")
    join_wall_s = event_wall[(3, "join")] - go_wall
    watch.wait_until(lambda c: c.t_s >= KILL_AT_S, RUN_TIMEOUT_S, f"the clock to pass {KILL_AT_S} s")
    victim = 1
    # the simulated time at the kill, a lower bound: the newest truth the test has (tick k-1's
    # truth leaves during tick k) or the newest clock, whichever is later. The clock comes once
    # per simulated second (a lockstep world at 20-40x real time is up to a second past it);
    # the truth is a tick or two behind it when this process is slow to read its subscription
    t_kill = max(latest_truth_t[0], watch.latest().t_s)
    first[victim].signal(signal.SIGKILL)
    kill_wall = time.monotonic()

    assert world.wait(RUN_TIMEOUT_S) == 0, world.stderr()[-3000:]
    survivors = {i: p for i, p in first.items() if i != victim} | {3: newcomer}
    for rid, p in survivors.items():
        assert p.wait(EXIT_TIMEOUT_S) == 0, f"agent {rid}: {p.stderr()[-2000:]}"
    assert first[victim].wait(EXIT_TIMEOUT_S) == -signal.SIGKILL
    no_traceback(world, *survivors.values())
    wait_for(lambda: stats.get(P.key_world(run, "stats")), EXIT_TIMEOUT_S, "the world's stats")
    for s in subs:
        s.undeclare()

    steps = round(duration / DT_S)
    assert sorted(collector.truth) == list(range(steps + 1)), "truth is missing ticks"
    events = [(t, r, kind) for k in sorted(collector.truth) for (t, r, kind) in collector.truth[k].events]
    assert events[:3] == [(0.0, 0, "join"), (0.0, 1, "join"), (0.0, 2, "join")], events
    joins3 = [t for t, r, kind in events if r == 3 and kind == "join"]
    leaves = [(t, r) for t, r, kind in events if kind == "leave"]
    assert len(joins3) == 1 and joins3[0] >= t_newcomer >= JOIN_NEWCOMER_AT_S, (joins3, t_newcomer)
    assert leaves == [(leaves[0][0], victim)], f"exactly one leave, of robot {victim}: {events}"
    t_leave = leaves[0][0]
    leave_wall_s = event_wall[(victim, "leave")] - kill_wall
    print(f"\n[membership] newcomer started at t = {t_newcomer:.2f} s, joined at t = {joins3[0]:.2f} s "
          f"({join_wall_s:.2f} s wall after it was told to join); SIGKILL at t = {t_kill:.2f} s, "
          f"leave at t = {t_leave:.2f} s ({t_leave - t_kill:.2f} s simulated, {leave_wall_s:.2f} s wall); "
          f"longest clock gap {max(g for g, _ in watch.gaps_s):.2f} s wall; stats {stats.get(P.key_world(run, 'stats'))}")
    assert t_kill >= KILL_AT_S
    assert t_kill <= t_leave <= t_kill + LEAVE_TOL_S, (t_kill, t_leave)
    assert f"robot {victim} left at t = " in world.stderr() and "liveliness token vanished" in world.stderr()
    assert "dropped, missed" not in world.stderr(), "removed for missed deadlines, not by liveliness"
    k_join, k_leave = round(joins3[0] / DT_S), round(t_leave / DT_S)
    for k, m in collector.truth.items():
        assert (3 in m.robots) == (k >= k_join), k
        assert (victim in m.robots) == (k < k_leave), k
        assert {0, 2} <= set(m.robots), k


# ------------------------------------------------------------------ zenoh's shared memory stays off


SHM_SENSE_ROBOTS = 48  # issue 15's largest realtime run
SHM_PUTS = 10
SHM_PUT_GAP_S = 0.02
SHM_THREAD_PREFIX = "Watchdog"  # zenoh's shared-memory watchdog threads ("Watchdog Confir", "Watchdog Valida")


def _threads(pid: int | str = "self") -> list[str]:
    out = []
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{t}/comm") as f:
                out.append(f.read().strip())
        except OSError:  # the thread ended meanwhile
            pass
    return out


def test_no_session_sets_up_zenohs_shared_memory(procs):
    """A sense of 48 robots is larger than zenoh's default shared-memory threshold; had our
    sessions left zenoh's shared memory on, its first such put would make the router and both
    ends set it up (a 16 MiB pool mapped, watchdog threads): measured ~3 ms of CPU in every
    process at once in ticks 1-3 of a 48-robot realtime run, which left those ticks late for
    nearly every robot (agent/transport.py, issue 15). Real router, real sessions: the sense
    arrives intact and no process runs a shared-memory watchdog."""
    default = json.loads(zenoh.Config().get_json("transport/shared_memory"))
    threshold = default["transport_optimization"]["message_size_threshold"]
    receptions = [(float(j), -40.0, 0.1 * j, 0.0, 0.5, 0.0, 0.0, 0.0) for j in range(1, SHM_SENSE_ROBOTS)]
    sense = P.Sense(robot=0, k=1, t_s=0.05, theta=0.0, v=0.0, phi=0.0, tau_prev=(0.0, 0.0), u_prev=(0.0, 0.0),
                    camera=(10.0, 0.1), tracer=(9.0, 1.0), receptions=receptions, n_alive=SHM_SENSE_ROBOTS)
    data = P.encode(sense, 1, 0)
    assert default["enabled"] and len(data) > threshold, (default, len(data))  # what the setting is for

    ep = loopback_endpoint()
    router = procs.router(ep)
    pub_s, sub_s = client_session(ep), client_session(ep)
    got = []
    try:
        key = f"hunt/shm-{uuid.uuid4().hex[:8]}/robot/0/sense"
        sub = sub_s.declare_subscriber(key, lambda sample: got.append(sample.payload.to_bytes()))
        pub = pub_s.declare_publisher(key)
        wait_for(lambda: pub.matching_status.matching, MATCH_TIMEOUT_S, "the subscriber to match")
        for _ in range(SHM_PUTS):  # at a robot's pace (zenoh sets its pool up lazily, off the put)
            pub.put(data)
            time.sleep(SHM_PUT_GAP_S)
        wait_for(lambda: len(got) == SHM_PUTS, MATCH_TIMEOUT_S, f"{SHM_PUTS} senses to arrive")
        assert all(g == data for g in got)
        here, there = _threads(), _threads(router.pid)
        sub.undeclare()
    finally:
        pub_s.close()
        sub_s.close()
    assert not [t for t in here + there if t.startswith(SHM_THREAD_PREFIX)], (here, there)


# ------------------------------------------------------------------ 3. robots never see truth


@pytest.mark.slow
def test_no_robot_subscribes_to_truth(procs, endpoint, session, run_name):
    run, ep = run_name, endpoint
    watch = ClockWatch()
    sub_clock = session.declare_subscriber(P.key_world(run, "clock"), watch.on_clock)
    truth_pub = session.declare_publisher(P.key_world(run, "truth"))
    sense_pub = session.declare_publisher(P.key_robot(run, 0, "sense"))  # control: agent 0 listens here
    procs.start("world", *world_args(run, ep, "--robots", "3", "--duration", "60", "--clock", "lockstep"))
    for i in range(2):
        procs.start(f"agent{i}", *agent_args(run, ep, "--id", str(i)))
    wait_for(lambda: alive_robots(session, run) >= {0, 1}, JOIN_TIMEOUT_S, "agents 0 and 1 to join")
    wait_for(lambda: sense_pub.matching_status.matching, MATCH_TIMEOUT_S,
             "agent 0's sense subscription to be visible (control: agents' subscriptions do reach us)")

    def never_matches(phase: str) -> None:
        t_end = time.monotonic() + NO_MATCH_OBSERVE_S
        while time.monotonic() < t_end:
            assert not truth_pub.matching_status.matching, f"someone subscribes to truth ({phase})"
            time.sleep(0.05)

    never_matches("agents joined, world waiting")
    procs.start("agent2", *agent_args(run, ep, "--id", "2"))
    c = watch.wait_until(lambda c: c.state == "running" and c.k > 10, RUN_TIMEOUT_S, "the run to start")
    never_matches("run in progress")
    assert watch.latest().k > c.k and watch.latest().state == "running", "the run must still be going"

    other = client_session(ep)  # positive control: a real subscriber is detected
    try:
        sub = other.declare_subscriber(P.key_world(run, "truth"), lambda sample: None)
        wait_for(lambda: truth_pub.matching_status.matching, MATCH_TIMEOUT_S, "a truth subscriber to match")
        sub.undeclare()
        wait_for(lambda: not truth_pub.matching_status.matching, MATCH_TIMEOUT_S, "the match to go away")
    finally:
        other.close()
    sub_clock.undeclare()


# ------------------------------------------------------------------------------ 4. garbage


@pytest.mark.slow
@pytest.mark.router_args("--no-limits")  # every garbage message must reach the world and agents
def test_garbage_is_counted_and_dropped_and_the_run_stays_bit_for_bit(procs, endpoint, session, run_name):
    run, ep = run_name, endpoint
    duration, seed = 20.0, 5
    rng = np.random.default_rng(GARBAGE_SEED)
    collector, stats, watch = Collector(), StatsWatch(), ClockWatch()
    subs = [
        session.declare_subscriber(P.key_world(run, "truth"), collector.on_truth),
        session.declare_subscriber(P.key_robot(run, "*", "estimate"), collector.on_estimate),
        session.declare_subscriber(P.key_world(run, "stats"), stats.on_stats),
        session.declare_subscriber(P.key_robot(run, "*", "stats"), stats.on_stats),
        session.declare_subscriber(P.key_world(run, "clock"), watch.on_clock),
    ]
    world = procs.start("world", *world_args(run, ep, "--robots", str(ROBOTS_HUNT), "--duration", str(duration),
                                              "--seed", str(seed), "--clock", "lockstep"))
    agents = {i: procs.start(f"agent{i}", *agent_args(run, ep, "--id", str(i))) for i in range(3)}
    wait_for(lambda: alive_robots(session, run) == {0, 1, 2}, JOIN_TIMEOUT_S, "agents 0, 1, 2 to join")
    assert watch.latest() is not None and watch.latest().state == "waiting"

    def flood(key: str, payloads: list[bytes]) -> int:
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        for data in payloads:
            pub.put(data)
        pub.undeclare()
        return len(payloads)

    sent_world = 0
    for rid in (0, 1, 2, 3, 99, "x"):
        for topic in ("actuate",):
            as_robot = rid if isinstance(rid, int) else 0
            payloads = garbage(topic, as_robot, rng, GARBAGE_PER_WORLD_KEY)
            if rid in (99, "x"):  # valid messages, but from no robot of the run
                payloads.append(P.encode(template(topic, as_robot)))
            if rid == 0:
                payloads.append(rng.bytes(OVERSIZE_BYTES))  # larger than the protocol accepts
            sent_world += flood(P.key_robot(run, rid, topic), payloads)
    sent_sense = {}
    for rid in agents:
        payloads = garbage("sense", rid, rng, GARBAGE_PER_SENSE_KEY)
        if rid == 0:
            payloads.append(rng.bytes(OVERSIZE_BYTES))
        sent_sense[rid] = flood(P.key_robot(run, rid, "sense"), payloads)
    sent_clock = flood(P.key_world(run, "clock"), garbage("clock", 0, rng, GARBAGE_CLOCK))
    join_payloads = garbage("join", 0, rng, 0) + [None]
    join_errors = 0
    for data in join_payloads:
        replies = list(session.get(P.key_join(run, None), payload=data, timeout=5.0))
        join_errors += sum(1 for r in replies if r.err is not None and b"malformed" in r.err.payload.to_bytes())
        assert all(r.ok is None for r in replies), "a garbage join request was accepted"
    sent_join = len(join_payloads)
    total = sent_world + sum(sent_sense.values()) + sent_clock + sent_join
    assert total >= 3000
    assert join_errors == sent_join, (join_errors, sent_join)
    time.sleep(FLOOD_SETTLE_S)
    assert world.poll() is None and all(p.poll() is None for p in agents.values()), "a process died of garbage"
    assert alive_robots(session, run) == {0, 1, 2}

    agents[3] = procs.start("agent3", *agent_args(run, ep, "--id", "3"))
    assert world.wait(RUN_TIMEOUT_S) == 0, world.stderr()[-3000:]
    for rid, p in agents.items():
        assert p.wait(EXIT_TIMEOUT_S) == 0, f"agent {rid}: {p.stderr()[-2000:]}"
    no_traceback(world, *agents.values())
    keys = [P.key_world(run, "stats")] + [P.key_robot(run, i, "stats") for i in agents]
    wait_for(lambda: all(stats.get(k) for k in keys), EXIT_TIMEOUT_S, "the final stats of the world and agents")
    for s in subs:
        s.undeclare()

    w = stats.get(P.key_world(run, "stats"))
    got = {i: stats.get(P.key_robot(run, i, "stats")).rejected for i in agents}
    print(f"\n[garbage] sent {total}: world keys {sent_world}, join {sent_join}, sense {sent_sense}, clock "
          f"{sent_clock}; world stats {w}; agents rejected {got}")
    # malformed join requests count as rejected too (world/node.py WorldNode._on_join)
    assert w.rejected == sent_world + sent_join, (
        f"world rejected {w.rejected} != {sent_world} actuate + {sent_join} join garbage")
    assert w.late == 0 and w.rejected_commands == 0, w
    want = {i: sent_sense[i] + sent_clock for i in sent_sense} | {3: 0}
    assert got == want, "agent rejected = garbage on its sense key + garbage on the clock"

    sc = load_scenario("hunt", sets=[], robots=None, duration=duration, seed=seed)
    ref = sim_run(sc)
    log = runlog_from_messages(sc, "lockstep", collector.truth, collector.estimates)
    assert sorted(collector.truth) == list(range(sc.run.steps + 1))
    for name in ("robots", "target", "u", "tau", "force", "est_rel", "est_target", "est_force"):
        a, b = getattr(log, name), getattr(ref, name)
        assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True), f"{name} differs from hunt sim"


# ------------------------------------------------------------------ 5. agents that cannot join


@pytest.mark.slow
def test_agent_without_a_world_exits_3_naming_the_join_key(procs, endpoint, run_name):
    t0 = time.monotonic()
    agent = procs.start("agent", *agent_args(run_name, endpoint, "--join-timeout-s", str(NO_WORLD_JOIN_TIMEOUT_S)))
    wait_for(lambda: "waiting for the world" in agent.stderr() or agent.poll() is not None, EXIT_TIMEOUT_S,
             "the agent's first join attempt")
    t_try = time.monotonic()  # its start-up (imports, kernels) is done: the join timeout runs
    rc = agent.wait(EXIT_TIMEOUT_S)
    elapsed, give_up = time.monotonic() - t0, time.monotonic() - t_try
    err = agent.stderr()
    print(f"\n[no world] exit {rc} after {elapsed:.2f} s wall ({give_up:.2f} s after its first try)")
    assert rc == 3, err
    # start to exit takes ~2.8 s on an idle machine; the suite shares the cores (-n auto) and
    # the start-up (imports, kernels) with them, so the bound held is the join timeout's
    assert give_up <= NO_WORLD_JOIN_TIMEOUT_S + NO_WORLD_GIVE_UP_SLACK_S, f"took {give_up:.2f} s after its first try"
    assert "waiting for the world" in err, err
    error_lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(error_lines) == 1 and P.key_join(run_name, None) in error_lines[0], err
    no_traceback(agent)


def test_agent_asking_for_an_id_in_use_is_refused(procs, endpoint, session, run_name):
    run, ep = run_name, endpoint
    procs.start("world", *world_args(run, ep, "--robots", "2", "--duration", "10"))
    first = procs.start("agent0", *agent_args(run, ep, "--id", "0"))
    wait_for(lambda: alive_robots(session, run) == {0}, JOIN_TIMEOUT_S, "agent 0 to join")
    second = procs.start("agent0-again", *agent_args(run, ep, "--id", "0"))
    rc = second.wait(EXIT_TIMEOUT_S)
    err = second.stderr()
    assert rc == 4, err
    assert re.search(r"error:.*\bid 0\b", err), err
    no_traceback(second)
    assert first.poll() is None and alive_robots(session, run) == {0}, "the refused agent disturbed robot 0"
    # the id in the key and in the request must agree (the key is what the router's ACL checks)
    for key_id, asked in ((1, 0), (1, -1), (None, 1)):
        req = P.encode(P.JoinRequest(robot=asked, nonce="mismatch"))
        replies = list(session.get(P.key_join(run, key_id), payload=req, timeout=5.0))
        assert [r.ok for r in replies] == [None], (key_id, asked)
        assert b"malformed join request: asked on key" in replies[0].err.payload.to_bytes()
    assert alive_robots(session, run) == {0}


# --------------------------------------------------------------- 6. hunt up leaves nothing


def start_up_and_collect_children(procs: Procs, run: str, *args: str):
    # recorded (the recorder is one of the children) into the test's folder: `hunt up`'s
    # default, runs/ of the checkout, would gain a file each time the tests run
    up = procs.start("up", "up", "hunt", "--run", run, "--record", str(procs.out_dir / f"{run}.mcap"), *args)
    kids: dict[int, int] = {}

    def started() -> bool:
        kids.update(descendants_of(up.pid))
        procs.adopt(kids)  # the cleanup ends them too if hunt up did not
        assert up.poll() is None, f"hunt up exited early: {up.stderr()[-2000:]}"
        return "starting" in up.stderr() and roles(kids) == ROLES_OF_UP

    wait_for(started, UP_STARTED_TIMEOUT_S, "hunt up to start its run")
    kids.update(descendants_of(up.pid))
    return up, kids


def roles(kids: dict[int, int]) -> dict[str, int]:
    """How many of each role among the processes of `kids` that still run (the agent
    server's short-lived readiness fork has come and gone)."""
    return dict(Counter(role for role in map(proc_role, kids) if role))


def assert_all_gone(kids: dict[int, int], up) -> None:
    left = [(pid, proc_cmdline(pid)) for pid, start in kids.items() if alive(pid, start)]
    assert not left, f"hunt up left processes behind: {left}\n{up.stderr()[-2000:]}"


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_hunt_up_ends_every_child_on_a_signal(procs, run_name, signum):
    up, kids = start_up_and_collect_children(procs, run_name, "--duration", "60", "--clock", "realtime",
                                             "--rate", "4")
    assert roles(kids) == ROLES_OF_UP, [proc_cmdline(p) for p in kids]
    t0 = time.monotonic()
    up.signal(signum)
    rc = up.wait(UP_EXIT_MAX_S)
    print(f"\n[hunt up {signal.Signals(signum).name}] exit {rc} after {time.monotonic() - t0:.2f} s")
    assert rc == 128 + signum, up.stderr()[-2000:]
    assert_all_gone(kids, up)
    no_traceback(up)


@pytest.mark.slow
def test_hunt_up_ends_when_a_child_dies(procs, run_name):
    up, kids = start_up_and_collect_children(procs, run_name, "--duration", "60", "--clock", "realtime",
                                             "--rate", "4")
    worlds = [pid for pid in kids if proc_role(pid) == "world"]
    assert len(worlds) == 1, [proc_cmdline(p) for p in kids]
    t0 = time.monotonic()
    os.kill(worlds[0], signal.SIGKILL)
    rc = up.wait(UP_EXIT_MAX_S)
    print(f"\n[hunt up, world killed] exit {rc} after {time.monotonic() - t0:.2f} s")
    assert rc != 0
    assert_all_gone(kids, up)
    assert "the world died (killed by SIGKILL)" in up.stderr(), up.stderr()[-2000:]


# ----------------------------------------------------------------------- 7. realtime smoke


@pytest.mark.slow
def test_realtime_clock_smoke(procs, run_name):
    t0 = time.monotonic()
    up = procs.start("up", "up", "hunt", "--no-record", "--run", run_name, "--duration", "10", "--clock", "realtime",
                     "--rate", "2", "--json")
    assert up.wait(RUN_TIMEOUT_S) == 0, up.stderr()[-3000:]
    summary = json_line(up.stdout())
    print(f"\n[realtime] {time.monotonic() - t0:.2f} s wall, messages {summary['messages']}, "
          f"wall_s {summary['wall_s']:.2f}")
    assert summary["clock"] == "realtime"
    assert summary["steps"] == 200
    # the realtime world keeps its period however fast the robots answer: 10 s at rate 2
    assert summary["wall_s"] >= 10.0 / 2 * (1 - REALTIME_PACE_TOL), summary["wall_s"]
    assert isinstance(summary["messages"]["late"], int), summary["messages"]
    no_traceback(up)


def test_a_realtime_world_behind_its_own_schedule_moves_it_instead_of_counting_robots_late():
    """world.node.realtime_deadline: a tick sent on schedule ends at origin + (k + 1) period;
    one the world itself sent more than OVERRUN_FRACTION of a period late (its start-up, a
    stall) ends a whole period after it left, and later ticks keep the period from there."""
    from world.node import OVERRUN_FRACTION, realtime_deadline

    period, origin = 0.05, 100.0
    assert OVERRUN_FRACTION == 0.5
    # on schedule (the world's own work takes 7 ms of each period): nothing moves
    until, o, moved = realtime_deadline(origin, 3, period, origin + 3 * period + 0.007)
    assert (until, o, moved) == (pytest.approx(origin + 4 * period), origin, False)
    # exactly half a period left: still the schedule's
    until, o, moved = realtime_deadline(origin, 3, period, origin + 4 * period - 0.025)
    assert not moved and o == origin
    # sent 180 ms late (the world's first ticks at 48 robots): a whole period from now on
    sent = origin + 3 * period + 0.180
    until, o, moved = realtime_deadline(origin, 3, period, sent)
    assert moved and until == pytest.approx(sent + period)
    assert o == pytest.approx(origin + 0.180)
    # the next tick, sent 7 ms after that one closed, is on the moved schedule
    until2, o2, moved2 = realtime_deadline(o, 4, period, until + 0.007)
    assert (until2, o2, moved2) == (pytest.approx(until + period), o, False)


STALE_PERIOD_NS = 50_000_000  # 20 Hz
STALE_SKEW_NS = -123_456_789_012  # the agent's clock behind the world's by ~2 min (another host)
STALE_TRANSIT_NS = 400_000  # least world -> agent transit


def test_a_realtime_robot_behind_its_world_knows_which_commands_come_too_late():
    """agent.node.StaleCommands: the period from the world's stamps, the clock offset from
    the least (receipt - stamp), whatever the two clocks read; a command is stale past
    (1 + STALE_MARGIN) periods of age, never before two senses were seen, and a world that
    moved its schedule or a robot behind for a whole window make it keep commands."""
    from agent.node import STALE_MARGIN, StaleCommands

    P_, sk, tr = STALE_PERIOD_NS, STALE_SKEW_NS, STALE_TRANSIT_NS
    st = StaleCommands(window=40)  # the least transit is kept over the last 20-40 senses
    stamp0 = 1_797_000_000_000_000_000
    assert not st.stale(stamp0, stamp0 + sk + 10 * P_)  # nothing seen: nothing is stale
    st.seen(0, stamp0, stamp0 + sk + tr)
    assert not st.stale(stamp0, stamp0 + sk + 10 * P_)  # one sense: no period yet
    for k in range(1, 20):  # on time, the transit varying between 0.4 and 2.4 ms
        st.seen(k, stamp0 + k * P_, stamp0 + k * P_ + sk + tr + (k % 5) * 500_000)
    stamp = stamp0 + 19 * P_
    limit = (1 + STALE_MARGIN) * P_
    assert not st.stale(stamp, stamp + sk + tr + 5_000_000)  # answered in 5 ms
    assert not st.stale(stamp, stamp + sk + tr + int(limit) - 1_000)  # just inside
    assert st.stale(stamp, stamp + sk + tr + int(limit) + 1_000)  # just past: the tick has closed
    # a stall: the senses queued for 1 s arrive at once, each answered 0.3 ms after the last
    t = stamp0 + 20 * P_ + sk + tr + 1_000_000_000
    verdicts = []
    for j, k in enumerate(range(20, 40)):
        st.seen(k, stamp0 + k * P_, t + j * 300_000)
        verdicts.append(st.stale(stamp0 + k * P_, t + j * 300_000 + 200_000))
    # all but the newest few are older than 1.25 periods (the last ones were sent < 62.5 ms ago)
    n_stale = sum(verdicts)
    assert verdicts[:15] == [True] * 15 and not verdicts[-1], verdicts
    assert 15 <= n_stale <= 19, n_stale
    # a robot behind for the whole window: the least delay is its lag, so it keeps sending
    st2 = StaleCommands(window=10)
    for k in range(10):
        st2.seen(k, stamp0 + k * P_, stamp0 + k * P_ + sk + 3 * P_)
    assert not st2.stale(stamp0 + 9 * P_, stamp0 + 9 * P_ + sk + 3 * P_ + 1_000_000)
    # a world that moved its schedule by 180 ms within the window: the period reads longer
    st3 = StaleCommands(window=10)
    for k in range(10):
        s_k = stamp0 + k * P_ + (180_000_000 if k >= 5 else 0)
        st3.seen(k, s_k, s_k + sk + tr)
    s9 = stamp0 + 9 * P_ + 180_000_000
    assert not st3.stale(s9, s9 + sk + tr + int(limit) + 1_000)
    with pytest.raises(ValueError, match="window"):
        StaleCommands(window=1)


# ------------------------------------------------- membership events: lockstep == in-process


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "duration"), [LOCKSTEP_CASES[1]], ids=["seed2-120s"])
def test_lockstep_membership_events_equal_in_process(lockstep_runs, seed, duration):
    r = lockstep_runs(seed, duration)
    up, sim = json_line(r["up"].stdout()), json_line(r["sim"].stdout())
    assert up["membership_events"] == sim["membership_events"], (
        "membership_events differ: `hunt sim` must list the initial joins at t = 0 as `hunt up` does; "
        f"up {up['membership_events']} vs sim {sim['membership_events']}"
    )


def test_agent_without_a_router_exits_with_a_clear_error(procs, run_name):
    ep = loopback_endpoint()  # nobody listens there
    agent = procs.start("agent", *agent_args(run_name, ep, "--join-timeout-s", str(NO_WORLD_JOIN_TIMEOUT_S)))
    rc = agent.wait(EXIT_TIMEOUT_S)
    err = agent.stderr()
    print(f"\n[no router] exit {rc}; stderr: {err.strip()[-300:]!r}")
    assert rc != 0
    assert "Traceback" not in err, f"a traceback instead of a clear error:\n{err}"
    assert any("error:" in ln and ep in ln for ln in err.splitlines()), err


def test_the_launcher_spools_what_it_keeps_to_disk_in_order_and_counts_a_full_disk():
    """hunt up keeps every truth and estimate payload for its summary; they go to a temporary
    file (its memory stays flat however long the run: docs/BENCHMARKS.md, soak). Round trip
    in order, binary-safe; on a full disk (/dev/full, ENOSPC) each append is counted, not raised."""
    import threading

    from tools.launcher import Spool

    spool = Spool(threading.Lock())
    payloads = [bytes([i % 256]) * (i * 37 % 5000) for i in range(2000)] + [b"", b"\x00" * 70000]
    for data in payloads:
        spool.append(data)
    assert len(spool) == len(payloads) and spool.lost == 0
    assert spool.read() == payloads
    spool.append(b"after a read")
    assert spool.read() == payloads + [b"after a read"]
    spool.close()

    with open("/dev/full", "r+b", buffering=0) as full:
        spool = Spool(threading.Lock(), file=full)
        for data in payloads[:10]:
            spool.append(data)
        assert (len(spool), spool.lost) == (0, 10)
        spool.extend(payloads[:7])  # a batch (one write, a drain's estimates) is lost whole
        assert (len(spool), spool.lost) == (0, 17)

    spool = Spool(threading.Lock())  # batches and single appends interleave, in order
    spool.extend(payloads[:5])
    spool.append(b"one")
    spool.extend([])
    spool.extend(payloads[5:2002])
    assert len(spool) == len(payloads) + 1 and spool.lost == 0
    assert spool.read() == payloads[:5] + [b"one"] + payloads[5:]
    spool.close()


def test_the_launcher_spools_a_drain_of_estimates_in_batches_in_order(session, run_name):
    """Collector's drain: what the FIFO channel holds goes to the spool ESTIMATE_BATCH
    payloads a write (one system call each), every payload once, in the order zenoh
    delivered them. 700 estimates put through a real router while the drain thread is
    stopped: one drain hands them on as 256 + 256 + 188."""
    import threading

    from tools import launcher as L

    collector = L.Collector()
    collector.subscribe_estimates(session, P.key_robot(run_name, "*", "estimate"))
    collector._est_stop.set()
    collector._est_thread.join(timeout=5.0)
    batches = []
    real = collector.raw_estimates.extend

    def extend(datas):
        batches.append(len(datas))
        real(datas)

    collector.raw_estimates.extend = extend
    payloads = [P.encode(P.Estimate(k % 4, k, (), (), (1.0, 0.0, float(k), 0.0), (0.0, 0.1)), k, k) for k in range(700)]
    seen = []  # a second subscriber of the same key: once it has all 700, so has the channel
    lock = threading.Lock()

    def count(sample):
        with lock:
            seen.append(1)

    counter = session.declare_subscriber(P.key_robot(run_name, "*", "estimate"), count)
    pub = session.declare_publisher(P.key_robot(run_name, 0, "estimate"))
    for data in payloads:
        pub.put(data)
    wait_for(lambda: len(seen) == len(payloads), 10.0, "700 estimates delivered")
    time.sleep(0.2)  # the channel's delivery beside the callback's
    assert collector._drain_estimates() == len(payloads)
    assert batches == [L.ESTIMATE_BATCH, L.ESTIMATE_BATCH, len(payloads) - 2 * L.ESTIMATE_BATCH], batches
    assert collector.raw_estimates.read() == payloads
    counter.undeclare()
    collector._est_thread = None
    collector._est_sub.undeclare()
    collector.close()


def _synthetic_messages(K: int, late_id: int = 5, late_from: int = 50):
    """Truth and Estimate messages of a K-tick run: robots 0-3 throughout, robot `late_id`
    from tick `late_from` (a join), numbers that differ per field."""
    truths, ests = [], []
    for k in range(K):
        ids = (0, 1, 2, 3) + ((late_id,) if k >= late_from else ())
        truths.append(P.Truth(
            k=k, t_s=k * DT_S, robots=ids,
            states=tuple(tuple(float(k + r + 0.125 * c) for c in range(8)) for r in ids),
            u=tuple((float(k), float(r)) for r in ids), tau=tuple((0.5 * k, -0.5 * r) for r in ids),
            target=(float(k), 1.0, -float(k), 2.0), force=(0.25, float(k)),
            events=(((k * DT_S, late_id, "join"),) if k == late_from else ()),
        ))  # fmt: skip
        for r in ids:
            mates = tuple(j for j in ids if j != r)
            ests.append(P.Estimate(
                robot=r, k=k, teammates=mates, rel_pos=tuple((float(j - r), float(k)) for j in mates),
                target=(float(r), float(k), 0.0, 1.0), force=(float(r), 0.5),
            ))  # fmt: skip
    return truths, ests


def _assert_same_log(a, b):
    for name in ("t", "robots", "target", "u", "tau", "force", "est_rel", "est_target", "est_force"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.membership == b.membership


def test_the_runlog_builder_is_order_free_and_a_repeat_replaces_the_earlier_message():
    import random

    from tools.launcher import RunLogBuilder

    sc = Scenario(run=RunParams(duration_s=5.0))
    truths, ests = _synthetic_messages(sc.run.steps + 1)
    ref = runlog_from_messages(sc, "lockstep", {m.k: m for m in truths}, {(e.k, e.robot): e for e in ests})
    assert ref.robots.shape == (101, 6, 8) and np.isnan(ref.robots[:50, 5]).all() and not np.isnan(ref.robots[50:, 5]).any()
    assert ref.membership == [{"t_s": 50 * DT_S, "robot": 5, "event": "join"}]
    rng = random.Random(7)
    msgs = [("t", m) for m in truths] + [("e", e) for e in ests]
    rng.shuffle(msgs)
    # stale copies first: different numbers, an extra robot row, that the real ones must replace
    stale = [("t", dataclasses.replace(truths[60], robots=(0, 1), states=((9.0,) * 8,) * 2, u=((9.0, 9.0),) * 2,
                                        tau=((9.0, 9.0),) * 2)),
             ("e", dataclasses.replace(ests[300], teammates=(0,), rel_pos=((9.0, 9.0),)))]
    b = RunLogBuilder(sc, "lockstep")
    for kind, m in stale + msgs:
        (b.add_truth if kind == "t" else b.add_estimate)(m)
    _assert_same_log(b.build(), ref)
    assert b.ticks == set(range(101))


@pytest.mark.slow
def test_the_launcher_builds_its_summary_without_holding_every_message():
    """hunt up used to decode every kept payload at once for the summary (808 MB after 30
    minutes at 8 robots); Collector.build decodes one at a time into the arrays."""
    import tracemalloc

    sc = Scenario(run=RunParams(duration_s=150.0, robots=4))
    truths, ests = _synthetic_messages(sc.run.steps + 1)
    c = Collector()
    for m in truths:
        c.raw_truth.append(P.encode(m))
    for e in ests:
        c.raw_estimates.append(P.encode(e))
    c.raw_estimates.append(b"\xc1 not msgpack")
    tracemalloc.start()
    try:
        built = c.build(sc, "lockstep")
        log = built.build()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    arrays = sum(getattr(log, n).nbytes for n in ("robots", "target", "u", "tau", "force", "est_rel", "est_target", "est_force"))
    ref = runlog_from_messages(sc, "lockstep", {m.k: m for m in truths}, {(e.k, e.robot): e for e in ests})
    _assert_same_log(log, ref)
    assert c.rejected == 1
    print(f"\n[collector] {len(truths)} truth + {len(ests)} estimates: peak {peak / 1e6:.1f} MB, arrays {arrays / 1e6:.1f} MB")
    assert peak < BUILD_PEAK_FACTOR * arrays + SPOOL_CHUNK_MARGIN_B, (peak, arrays)
    c.close()


def test_hunt_up_warns_when_its_recorder_shed_messages():
    """The summary's shed count is easy to miss: hunt up says it in a line of its own, with
    the count and what to do; nothing when the recorder shed nothing or left no end record."""
    from tools.launcher import recorder_warning

    assert recorder_warning(None, "lockstep") is None  # no end record (a cut-short file)
    assert recorder_warning({"shed": 0, "max_lag_s": 0.01}, "lockstep") is None
    line = recorder_warning({"shed": 162740, "max_lag_s": 1.04}, "lockstep")
    assert line.startswith("hunt up: warning: the recorder shed 162740 messages") and "outran it" in line
    assert "--clock realtime" in line
    line = recorder_warning({"shed": 7, "max_lag_s": 1.0}, "realtime")
    assert "shed 7 messages" in line and "could not keep up" in line and "outran" not in line
