"""Issue 17: a flood must not empty the swarm.

The attack of the issue, replayed during a lockstep 4-robot hunt (seed 48, 120 simulated s)
of separate processes: router, recorder, world and four agents, each with its own
credentials (or none). A flooder session of this test sends malformed payloads (random
bytes, truncated and mistyped msgpack, NaN fields, wrong versions: runtime_helpers.garbage)
with, one time in eight, a msgpack list of 100 000 integers (~300 KB):

* access control off: from an anonymous session, on robot/{1,2,3,4}/{sense,actuate}
  and world/clock, as in the issue (robot 4 is not in the run);
* access control on: with robot 1's own credentials, on robot 1's own keys
  (robot/1/{actuate,estimate,stats}, log/agent-1): a compromised robot.

The flood: at the issue's rate (BASE_HZ = 1 500/s) from t = 20 s to t = 60 s, then paced at
10x that rate (at least 3x reached: MIN_FAST_SHARE) for the first 20 s of the evaluation window
[60, 110] s (simulated seconds).
What must hold (with the router's size and rate bounds of tools/limits.py on, as `hunt up`
starts it): no robot but the flooding one is dropped, late commands < LATE_MAX of the
robot-ticks, the encirclement error over the window < ENCIRCLE_MAX, the recorder's largest
lag < LAG_MAX_S, and the router reports what its bounds cut (the 300 KB payloads at least).
The numbers come from `hunt report` of the recording, so the file is checked too.

The replay is a soak (two whole 120 s runs under ~1 500-15 000 payloads/s, ~30 s of CPU each
on 2 cores): it is in the CI group (`pytest -m integration -n 0`, run by `.ci/run`), not in
the README's default command; the counting test below is in both.
"""

from __future__ import annotations

import json
import re
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from agent import protocol as P
from agent.transport import Credentials, open_session
from tests.runtime_helpers import ClockWatch, loopback_endpoint, no_traceback, wait_for
from tools import mcap_io as M
from tools.acl import credential_users, write_credentials_dir
from tools.launcher import wait_listening

pytestmark = pytest.mark.slow  # real processes, a whole 120 s lockstep run each

SEED = 48  # the issue's run
FLOOD_SEED = 20261216  # garbage and its order
ROBOTS = 4
BASE_HZ = 1500.0  # payloads per second: the issue's ~12 000 over 8 s
FAST_FACTOR = 10.0  # the second phase: 10x the issue's rate
# the two phases, in simulated seconds (lockstep runs as fast as the machine: ~1 500 payloads
# per wall second of the first phase, not the issue's 8 s of them, fit before the window):
# the issue's rate from t = 20 s (its robots were dropped at t ~ 20 s) until the evaluation
# window [60, 110] s begins, then 10x that rate for its first 20 s
BASE_S = (20.0, 60.0)
FAST_S = (60.0, 80.0)
BIG_EVERY = 8  # one payload in eight is the ~300 KB list
BIG_ITEMS = 100_000
POOL = 300  # garbage payloads per key, cycled
LATE_MAX = 0.001  # late commands / robot-ticks
ENCIRCLE_MAX = 0.1  # encirclement error over the window
LAG_MAX_S = 2.0  # the recorder's largest receive -> written lag
MIN_RATE_SHARE = 0.5  # the base phase must reach at least this share of its target rate
# the fast phase is paced at 10x but runs as fast as the machine lets it: one payload in
# BIG_EVERY is ~300 KB (at 15 000/s, ~560 MB/s of garbage through the router) beside a lockstep
# run that fills both cores. CI on a slow day (session 17): 7 979/s with the ACL on, 5 609/s with
# it off (the garbage then reaches the world and the agents, who decode it). It must be at
# least 3x the issue's rate, a flood that no router bound may let through.
MIN_FAST_SHARE = 0.3
RUN_TIMEOUT_S = 240.0  # s wall, the flooded run
EXIT_TIMEOUT_S = 30.0
REPORT_TIMEOUT_S = 60.0
GARBAGE_TOPICS = ("sense", "actuate", "clock")


class Flooder:
    """Publishes garbage on `keys` at BASE_HZ while the run's clock is within BASE_S and at
    FAST_FACTOR x BASE_HZ within FAST_S. Counts what it sent per phase and the wall time each
    phase lasted."""

    def __init__(self, session, keys: list[tuple[str, str, int]], clock: ClockWatch, rng):
        from tests.runtime_helpers import garbage

        self.keys = [k for k, _, _ in keys]
        # estimate, stats and log keys get the garbage of an actuate message (the shapes the
        # helpers know): it fails their decoders all the same
        self.pools = {k: garbage(topic if topic in GARBAGE_TOPICS else "actuate", rid, rng, POOL)[:POOL]
                      for k, topic, rid in keys}
        self.big = msgpack.packb(list(range(BIG_ITEMS)))
        self.pubs = {k: session.declare_publisher(k) for k in self.keys}
        self.clock = clock
        self.stop = threading.Event()
        self.sent = {"base": 0, "fast": 0}
        self.wall = {"base": 0.0, "fast": 0.0}
        self.errors = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _phase(self) -> str | None:
        c = self.clock.latest()
        t = c.t_s if c is not None else 0.0
        if BASE_S[0] <= t < BASE_S[1]:
            return "base"
        if FAST_S[0] <= t < FAST_S[1]:
            return "fast"
        return None

    def _run(self) -> None:
        n = 0
        phase, t0, n0 = None, time.monotonic(), 0
        while not self.stop.is_set():
            now_phase = self._phase()
            if now_phase != phase:
                now = time.monotonic()
                if phase is not None:
                    self.wall[phase] += now - t0
                phase, t0, n0 = now_phase, now, 0
            if phase is None:
                time.sleep(0.005)
                continue
            hz = BASE_HZ * (FAST_FACTOR if phase == "fast" else 1.0)
            key = self.keys[n % len(self.keys)]
            data = self.big if n % BIG_EVERY == BIG_EVERY - 1 else self.pools[key][(n // len(self.keys)) % POOL]
            try:
                self.pubs[key].put(data)
            except zenoh.ZError:
                self.errors += 1
            n += 1
            n0 += 1
            self.sent[phase] += 1
            wait = t0 + n0 / hz - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        if phase is not None:
            self.wall[phase] += time.monotonic() - t0

    def rate(self, phase: str) -> float:
        return self.sent[phase] / self.wall[phase] if self.wall[phase] > 0 else 0.0


def _flood_keys(run: str, acl: bool) -> list[tuple[str, str, int]]:
    if acl:  # robot 1's own keys, as robot-1 may publish them (tools/acl.py)
        return ([(P.key_robot(run, 1, t), t, 1) for t in ("actuate", "estimate", "stats")]
                + [(P.key_log(run, "agent-1"), "log", 1)])
    keys = [(P.key_robot(run, rid, t), t, min(rid, 3)) for rid in (1, 2, 3, 4) for t in ("sense", "actuate")]
    return keys + [(P.key_world(run, "clock"), "clock", 0)]


@pytest.mark.integration  # a soak (a whole 120 s run under a flood): the CI group, not the default run
@pytest.mark.parametrize("acl", [True, False], ids=["acl-on", "acl-off"])
def test_a_flood_at_1x_and_10x_does_not_empty_the_swarm(procs, run_name, tmp_path, acl, capsys):
    run = run_name
    ep = loopback_endpoint()
    auth: list[str] = []
    creds = None
    if acl:
        creds = write_credentials_dir(tmp_path / "creds", credential_users(ROBOTS))
        auth = ["--dictionary", str(creds["users"]), "--run", run]

    def cred(user: str) -> list[str]:
        return [] if creds is None else ["--user", user, "--password-file", str(creds[user])]

    router = procs.start("router", "router", "--listen", ep, *auth)
    assert wait_listening(ep, 15.0, router.popen), router.stderr()
    rec_path = tmp_path / "flood.mcap"
    common = ["hunt", "--seed", str(SEED), "--connect", ep, "--run", run, "--clock", "lockstep"]
    recorder = procs.start("recorder", "record", str(rec_path), *common, *cred("recorder"))
    observer = open_session("client", connect=[ep], credentials=None if creds is None else Credentials(
        "launcher", creds["launcher"].read_text().strip()))
    clock = ClockWatch()
    subs = [observer.declare_subscriber(P.key_world(run, "clock"), clock.on_clock)]
    wait_for(lambda: any(r.ok is not None for r in observer.liveliness().get(f"{P.key_root(run)}/recorder/alive",
                                                                               timeout=0.5)),
             20.0, "the recorder's token")
    world = procs.start("world", "world", *common, "--robots", str(ROBOTS), *cred("world"))
    agents = [procs.start(f"agent{i}", "agent", "--connect", ep, "--run", run, "--id", str(i), *cred(f"robot-{i}"))
              for i in range(ROBOTS)]
    flood_session = open_session("client", connect=[ep], credentials=None if creds is None else Credentials(
        "robot-1", creds["robot-1"].read_text().strip()))
    try:
        clock.wait_until(lambda c: c.state == "running", 60.0, "the run to start")
        flooder = Flooder(flood_session, _flood_keys(run, acl), clock, np.random.default_rng(FLOOD_SEED))
        flooder.thread.start()
        try:
            assert world.wait(RUN_TIMEOUT_S) == 0, world.stderr()[-3000:]
        finally:
            flooder.stop.set()
            flooder.thread.join(5.0)
        for i, a in enumerate(agents):
            assert a.wait(EXIT_TIMEOUT_S) == 0, f"agent {i}: {a.stderr()[-2000:]}"
        assert recorder.wait(EXIT_TIMEOUT_S) == 0, recorder.stderr()[-2000:]
    finally:
        for s in subs:
            s.undeclare()
        flood_session.close()
        observer.close()
    router.signal(15)
    assert router.wait(EXIT_TIMEOUT_S) == 0, router.stderr()[-3000:]
    report = procs.start("report", "report", str(rec_path), "--json")
    assert report.wait(REPORT_TIMEOUT_S) == 0, report.stderr()[-2000:]
    no_traceback(router, recorder, world, report, *agents)
    summary = json.loads(report.stdout().strip().splitlines()[-1])

    dropped = sorted({int(m) for m in re.findall(r"robot (\d+) left at t = [0-9.]+ s: dropped", world.stderr())})
    late = summary["messages"]["late"]
    robot_ticks = ROBOTS * (summary["steps"] + 1)
    lag = summary["messages"]["recorder"]["max_lag_s"]
    shed = summary["messages"]["recorder"]["shed"]
    cuts = re.findall(r"\[router\] cut (\d+) message\(s\) of run '[^']+' in all: over the size bounds: ([^;]*);",
                      router.stderr())
    with capsys.disabled():
        print(f"\n[flood {'acl on' if acl else 'acl off'}] sent {flooder.sent['base']} at "
              f"{flooder.rate('base'):.0f}/s, then {flooder.sent['fast']} at {flooder.rate('fast'):.0f}/s "
              f"(targets {BASE_HZ:g}, {BASE_HZ * FAST_FACTOR:g}); dropped {dropped}; late {late} of {robot_ticks}; "
              f"encirclement {summary['encirclement_error']:.4f}; recorder lag {lag:.2f} s, shed {shed}; "
              f"router: {cuts}")
    assert flooder.errors == 0
    assert flooder.rate("base") >= MIN_RATE_SHARE * BASE_HZ, flooder.rate("base")
    assert flooder.rate("fast") >= MIN_FAST_SHARE * BASE_HZ * FAST_FACTOR, flooder.rate("fast")
    assert flooder.sent["base"] > 0 and flooder.sent["fast"] > 0
    assert set(dropped) <= ({1} if acl else set()), f"robots dropped: {dropped}\n{world.stderr()[-3000:]}"
    assert late < LATE_MAX * robot_ticks, f"{late} late commands of {robot_ticks} robot-ticks"
    assert summary["encirclement_error"] < ENCIRCLE_MAX, summary["encirclement_error"]
    assert lag < LAG_MAX_S, f"the recorder lagged {lag:.2f} s"
    assert cuts and int(cuts[0][0]) > 0, f"the router reported no cuts:\n{router.stderr()[-2000:]}"
    with M.open_recording(rec_path) as rec:  # the router's reports are in the file too
        reports = sum(1 for _ in rec.messages([P.key_log(run, "router")]))
    assert reports >= 1, "no report of the router's cuts in the recording"


SMALL_HZ = 100.0  # the rate bound of the counting test: 10 ms between two messages on a key
BURST = 200  # puts per key in a burst (far above SMALL_HZ)
OVERSIZE = 50  # puts over the size bound


def test_the_router_counts_exactly_what_its_bounds_cut(procs, run_name):
    """Every put the bounds cut is counted once: sent - received == size cuts + rate cuts,
    per family, as the router's final report says. The first cut is reported while the run
    goes on (on stderr and the run's log key), and the rest of the burst not line by line:
    one report within L.REPORT_S."""
    from tools import limits as L

    run = run_name
    ep = loopback_endpoint()
    router = procs.start("router", "router", "--listen", ep, "--max-rate", f"{SMALL_HZ:g}")
    assert wait_listening(ep, 15.0, router.popen), router.stderr()
    pub_s = open_session("client", connect=[ep])
    sub_s = open_session("client", connect=[ep])
    got: dict[str, int] = {}
    lock = threading.Lock()

    def on(sample) -> None:
        with lock:
            fam = L.family_of(str(sample.key_expr))
            got[fam] = got.get(fam, 0) + 1

    sub = sub_s.declare_subscriber(f"{P.key_root(run)}/**", on)
    try:
        time.sleep(0.5)  # the subscription reaches the router
        block = zenoh.CongestionControl.BLOCK
        act = pub_s.declare_publisher(P.key_robot(run, 2, "actuate"), congestion_control=block)
        act3 = pub_s.declare_publisher(P.key_robot(run, 3, "actuate"), congestion_control=block)
        sense = pub_s.declare_publisher(P.key_robot(run, 3, "sense"), congestion_control=block)
        est = pub_s.declare_publisher(P.key_robot(run, 2, "estimate"), congestion_control=block)
        limit = L.size_limits()["estimate"]
        for _ in range(BURST):  # rate: two actuate keys, far above SMALL_HZ; sense has no rate bound
            act.put(b"a")
            act3.put(b"r")
            sense.put(b"s")
        for _ in range(OVERSIZE):  # size: estimates over their bound (no rate bound on estimate)
            est.put(b"e" * (limit + 1))
        est.put(b"e" * limit)  # at the bound: passes
        time.sleep(1.0)
    finally:
        sub.undeclare()
        pub_s.close()
        sub_s.close()
    router.signal(15)
    assert router.wait(EXIT_TIMEOUT_S) == 0, router.stderr()
    no_traceback(router)
    m = re.search(r"cut (\d+) message\(s\) of run '[^']+' in all: over the size bounds: ([^;]*); over the rate "
                  r"bounds \(> 100 Hz per key\): (.*)$", router.stderr(), re.M)
    assert m, router.stderr()
    parse = lambda text: {f: int(n) for f, n in re.findall(r"([a-z-]+) (\d+)", text)}  # noqa: E731
    size_cut, rate_cut = parse(m.group(2)), parse(m.group(3))
    assert size_cut == {"estimate": OVERSIZE}
    assert got.get("estimate") == 1 and got.get("sense") == BURST and "sense" not in rate_cut
    assert 2 <= got.get("actuate", 0) < BURST, got  # the bound cut most of both bursts
    assert rate_cut.get("actuate", 0) == 2 * BURST - got["actuate"], (rate_cut, got)
    assert set(rate_cut) == {"actuate"}, rate_cut
    assert int(m.group(1)) == OVERSIZE + sum(rate_cut.values())
    so_far = re.findall(r"\[router\] cut \d+ message\(s\) of run '[^']+' so far", router.stderr())
    assert len(so_far) == 1, router.stderr()  # the test's puts take far less than L.REPORT_S
    assert got.get("log") == 1, got  # ... and that report reached the run's subscribers
