"""Issue 6: a running agent and world take 100 000 malformed messages with zero crashes
(here: the world and each of two agents take >= 100 000 each, 270 000 in all).

A real router, a lockstep world (`--robots 3`), two real agents (robots 0 and 1) and, as
robot 2, a "gate" robot played by this test's own zenoh session. The gate joins like an
agent (join query, sense subscriber, liveliness token) and answers each sense message with a
valid actuate (command and radio broadcast), but only once the test has released that tick. The test floods
garbage in chunks and releases one tick per chunk, so the whole flood lands while the world
and both agents are ticking, and the run cannot end before the flood is done, however fast
or slow the machine is. (A realtime run ends on wall time whether the flood is done or not,
and under a flood on 2 cores its commands go late, so its counts would depend on the machine.)

Garbage (tests/runtime_helpers.garbage, seeded): random bytes, msgpack of wrong types, wrong
or missing schema and version, NaN/inf in every float, lists of HUGE_ITEMS, truncated
encodings, valid messages of another type, impersonation (another robot's id on a robot's
key), ticks from the far future, valid messages from robots not in the run, payloads larger
than protocol.MAX_BYTES. Keys: the world's actuate of the live robots 0, 1, 2 and
of the unknown ids 99 and "x"; each agent's sense; the clock (both agents decode it); the
world's join queryable (session.get with a malformed payload).

The router runs with --no-limits: this test counts what the nodes' decoders reject, so every
garbage message must reach them (tests/test_flood_bounds.py floods through the bounds).

Why every message can be counted exactly: every put uses BLOCK congestion control (the
transport and the router never drop them), and the test's session reaches the router over
one link, router to each process over one link, all at the same priority, so messages keep
their order. The gate's release of tick k is sent after every garbage message of the chunks
before it; the world closes tick k, and sends sense k+1 to the agents, only after receiving
that release, hence after that garbage. So by the time the world ends (and builds its
Stats) and the agents see the "done" clock (and build theirs), every garbage message has
been decoded and counted: world.rejected == garbage on actuate + malformed join
requests; agent i.rejected == garbage on its sense key + garbage on the clock. (Measured
exception: on an overloaded machine zenoh loses a few hundredths of a percent of the flood
on its way to an agent, so the agents' counts are held to TRANSPORT_LOSS_MAX below exact.)

A soak (~20 s of CPU on 2 cores): in the CI group (`pytest -m integration -n 0`, run by
`.ci/run`), not in the README's default command, which keeps the smaller garbage test of
tests/test_runtime.py (3 000+ malformed messages, bit for bit).
"""

from __future__ import annotations

import signal
import threading
import time

import numpy as np
import pytest
import zenoh

from agent import protocol as P
from tests.runtime_helpers import (
    OVERSIZE_BYTES,
    StatsWatch,
    alive_robots,
    client_session,
    garbage,
    loopback_endpoint,
    no_traceback,
    template,
    wait_for,
)

pytestmark = pytest.mark.slow  # every test starts real processes

SEED = 20260606  # rng of the garbage payloads and of their order
DURATION_S = 10.0  # simulated; 201 ticks of 0.05 s
TICKS = 201  # run.steps + 1 at DURATION_S / dt
AGENTS = (0, 1)  # real agent processes
GATE = 2  # robot id played by the test session
WORLD_IDS = (0, 1, GATE, 99, "x")  # actuate keys flooded: live robots and unknown ids
PER_WORLD_KEY = 20_000  # payloads per actuate key (5 keys)
PER_SENSE_KEY = 70_000  # payloads per agent sense key
ON_CLOCK = 30_000  # payloads on the clock (each agent decodes every one)
JOIN_QUERIES = 300  # malformed join requests (one round trip each)
MIN_PER_PROCESS = 100_000  # issue 6: malformed messages the world and each agent take
DEADLINE_S = 60.0  # lockstep --deadline-s: a command is late only after this (never, here)
JOIN_TIMEOUT_S = 30.0  # s wall, agents started -> their tokens visible
QUERY_TIMEOUT_S = 10.0  # s wall, one join query
RUN_TIMEOUT_S = 240.0  # s wall, the flood and the run
EXIT_TIMEOUT_S = 20.0  # s wall, a process that should be ending
WALL_BUDGET_S = 180.0  # s wall for the whole test (measured 10-11 s on 2 shared cores)
# Messages zenoh itself may lose on the way to an agent when the machine is overloaded (two
# floods at once on 2 cores): the agent's subscriber callbacks were counted, and in 2 of 12
# such runs they saw 55 of 70 202 sense and 17 of 30 031 clock messages fewer than were sent,
# BLOCK and RELIABLE notwithstanding; the count was exact in every run on a machine with one
# flood. So an agent must reject no more than was sent (no valid message refused) and no
# fewer than this share below it.
TRANSPORT_LOSS_MAX = 0.002


class Gate:
    """Robot GATE played by the test: a valid actuate (with its broadcast) for each sense message, sent
    only for ticks <= released. Every sense it got is kept (its k must run 0..TICKS-1)."""

    def __init__(self, session, run: str, rid: int):
        block = zenoh.CongestionControl.BLOCK
        self.rid = rid
        self.pub_act = session.declare_publisher(P.key_robot(run, rid, "actuate"), congestion_control=block)
        self.lock = threading.Lock()
        self.released = -1
        self.pending: dict[int, P.Sense] = {}
        self.seen: list[int] = []
        self.bad = 0  # sense messages for the gate that did not decode (must stay 0)
        self.seq = 0

    def _answer(self, senses: list[P.Sense]) -> None:
        for s in senses:
            self.seq += 1
            now = time.time_ns()
            self.pub_act.put(P.encode(P.Actuate(self.rid, s.k, (0.0, 0.0), (s.theta, s.v, s.phi, *s.tau_prev)),
                                      self.seq, now))

    def on_sense(self, sample) -> None:
        try:
            s, _, _ = P.decode(sample.payload.to_bytes(), P.Sense)
        except P.ProtocolError:
            self.bad += 1
            return
        with self.lock:
            self.seen.append(s.k)
            if s.k > self.released:
                self.pending[s.k] = s
                return
            self._answer([s])

    def release(self, k: int) -> None:
        with self.lock:
            self.released = max(self.released, k)
            due = [self.pending.pop(j) for j in sorted(self.pending) if j <= self.released]
            self._answer(due)

    def last_seen(self) -> int:
        with self.lock:
            return self.seen[-1] if self.seen else -1


@pytest.mark.integration  # a soak (270 000 messages at running processes): the CI group, not the default run
def test_agents_and_world_take_100k_malformed_messages(procs, run_name, capsys):
    t_test = time.monotonic()
    run = run_name
    rng = np.random.default_rng(SEED)
    ep = loopback_endpoint()
    router = procs.router(ep, "--no-limits")  # every garbage message must reach the nodes
    session = client_session(ep)
    try:
        stats = StatsWatch()
        subs = [session.declare_subscriber(P.key_world(run, "stats"), stats.on_stats),
                session.declare_subscriber(P.key_robot(run, "*", "stats"), stats.on_stats)]
        world = procs.start("world", "world", "hunt", "--connect", ep, "--run", run, "--clock", "lockstep",
                            "--robots", str(len(AGENTS) + 1), "--duration", f"{DURATION_S:g}",
                            "--deadline-s", f"{DEADLINE_S:g}")
        agents = {i: procs.start(f"agent{i}", "agent", "--connect", ep, "--run", run, "--id", str(i))
                  for i in AGENTS}
        wait_for(lambda: alive_robots(session, run) >= set(AGENTS), JOIN_TIMEOUT_S, "agents 0 and 1 to join")

        # the gate joins like an agent: join query, sense subscriber, then the token
        req = P.encode(P.JoinRequest(robot=GATE, nonce="flood-gate"))
        replies = [r for r in session.get(P.key_join(run, GATE), payload=req, timeout=QUERY_TIMEOUT_S)
                   if r.ok is not None]
        assert len(replies) == 1, "the world did not answer the gate's join"
        reply, _, _ = P.decode(replies[0].ok.payload.to_bytes(), P.JoinReply)
        assert reply.accepted and reply.robot == GATE, reply
        gate = Gate(session, run, GATE)
        subs.append(session.declare_subscriber(P.key_robot(run, GATE, "sense"), gate.on_sense))
        token = session.liveliness().declare_token(P.key_alive(run, GATE))
        wait_for(lambda: gate.last_seen() >= 0, JOIN_TIMEOUT_S, "the first sense of the gate (tick 0)")

        # ---- the garbage, per key, then one seeded order across keys
        items: list[tuple[str, bytes]] = []
        sent: dict[str, int] = {}

        def add(key: str, payloads: list[bytes]) -> None:
            items.extend((key, p) for p in payloads)
            sent[key] = sent.get(key, 0) + len(payloads)

        for rid in WORLD_IDS:
            for topic in ("actuate",):
                as_robot = rid if isinstance(rid, int) else 0
                payloads = garbage(topic, as_robot, rng, PER_WORLD_KEY)
                if rid in (99, "x"):  # valid messages, but from no robot of the run
                    payloads += [P.encode(template(topic, as_robot))] * 10
                if rid == 0:
                    payloads.append(rng.bytes(OVERSIZE_BYTES))  # larger than the protocol accepts
                add(P.key_robot(run, rid, topic), payloads)
        for rid in AGENTS:
            payloads = garbage("sense", rid, rng, PER_SENSE_KEY)
            payloads.append(rng.bytes(OVERSIZE_BYTES))
            add(P.key_robot(run, rid, "sense"), payloads)
        add(P.key_world(run, "clock"), garbage("clock", 0, rng, ON_CLOCK))
        order = rng.permutation(len(items))
        joins = garbage("join", 0, rng, JOIN_QUERIES - 1) + [None]  # None: a query with no payload

        block = zenoh.CongestionControl.BLOCK
        pubs = {key: session.declare_publisher(key, congestion_control=block, reliability=zenoh.Reliability.RELIABLE)
                for key in sent}
        chunks = np.array_split(order, TICKS - 1)  # one chunk, then one released tick
        join_errors = join_sent = 0

        def query_join(data) -> None:
            nonlocal join_errors, join_sent
            rs = list(session.get(P.key_join(run, None), payload=data, timeout=QUERY_TIMEOUT_S))
            assert all(r.ok is None for r in rs), "a malformed join request was accepted"
            join_errors += sum(1 for r in rs if r.err is not None and b"malformed" in r.err.payload.to_bytes())
            join_sent += 1

        t_flood = time.monotonic()
        for i, chunk in enumerate(chunks):
            for j in chunk:
                key, data = items[int(j)]
                pubs[key].put(data)
            while join_sent < -(-(i + 1) * len(joins) // len(chunks)):  # spread evenly over the chunks
                query_join(joins[join_sent])
            gate.release(i)  # tick i may close; the world then sends sense i+1
            assert world.poll() is None and all(p.poll() is None for p in agents.values()), (
                f"a process died during the flood (chunk {i}): world {world.poll()}, "
                f"agents {[p.poll() for p in agents.values()]}")
        assert join_sent == len(joins)
        t_flood = time.monotonic() - t_flood
        gate.release(TICKS)  # every remaining tick
        for p in pubs.values():
            p.undeclare()

        assert world.wait(RUN_TIMEOUT_S) == 0, world.stderr()[-3000:]
        for rid, p in agents.items():
            assert p.wait(EXIT_TIMEOUT_S) == 0, f"agent {rid}: {p.stderr()[-3000:]}"
        keys = [P.key_world(run, "stats")] + [P.key_robot(run, i, "stats") for i in AGENTS]
        wait_for(lambda: all(stats.get(k) for k in keys), EXIT_TIMEOUT_S, "the final stats of the world and agents")
        token.undeclare()
        for s in subs:
            s.undeclare()
    finally:
        session.close()
    router.signal(signal.SIGTERM)
    assert router.wait(EXIT_TIMEOUT_S) == 0, router.stderr()[-3000:]
    no_traceback(router, world, *agents.values())
    wall = time.monotonic() - t_test

    sent_world = sum(n for k, n in sent.items() if k.endswith("/actuate"))
    sent_sense = {i: sent[P.key_robot(run, i, "sense")] for i in AGENTS}
    sent_clock = sent[P.key_world(run, "clock")]
    total = sent_world + sum(sent_sense.values()) + sent_clock + join_sent
    w = stats.get(P.key_world(run, "stats"))
    got = {i: stats.get(P.key_robot(run, i, "stats")) for i in AGENTS}
    with capsys.disabled():
        print(f"\n[flood] {total} malformed messages in {t_flood:.1f} s ({total / t_flood:.0f}/s); test wall {wall:.1f} s")
        for key, n in sent.items():
            print(f"[flood]   {key.split('/', 2)[2]}: {n}")
        print(f"[flood]   world/join (queries): {join_sent}, answered 'malformed': {join_errors}")
        print(f"[flood] world: rejected {w.rejected} (sent {sent_world} actuate + {join_sent} join), "
              f"late {w.late}, ticks {w.ticks}, latency p50/p99 {w.latency_p50_ms:.1f}/{w.latency_p99_ms:.1f} ms")
        for i in AGENTS:
            print(f"[flood] agent {i}: rejected {got[i].rejected} (sent {sent_sense[i]} sense + {sent_clock} clock), "
                  f"ticks {got[i].ticks}")

    assert sent_world + join_sent >= MIN_PER_PROCESS, sent_world + join_sent
    assert all(sent_sense[i] + sent_clock >= MIN_PER_PROCESS for i in AGENTS), (sent_sense, sent_clock)
    assert join_errors == join_sent, (join_errors, join_sent)
    assert gate.bad == 0 and gate.seen == list(range(TICKS)), "the gate did not see every tick once, in order"
    assert w.ticks == TICKS and all(got[i].ticks == TICKS for i in AGENTS), (w, got)
    assert w.late == 0 and w.rejected_commands == 0, w  # DEADLINE_S is never reached
    assert w.rejected == sent_world + join_sent, (
        f"world rejected {w.rejected} != {sent_world} actuate + {join_sent} join garbage")
    for i in AGENTS:
        flood = sent_sense[i] + sent_clock
        assert flood * (1 - TRANSPORT_LOSS_MAX) <= got[i].rejected <= flood, (
            f"agent {i} rejected {got[i].rejected} of {sent_sense[i]} sense + {sent_clock} clock garbage")
        assert got[i].rejected_commands == 0, got[i]
    assert wall < WALL_BUDGET_S, f"the test took {wall:.0f} s wall (budget {WALL_BUDGET_S:g} s)"
