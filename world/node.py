"""`hunt world SCENARIO`: the world process. Thin shell around world.core.World.

It owns the clock, membership and truth:
  * join queryable hunt/<run>/world/join/*: assigns ids (lowest free if none asked), refuses an
    id in use, replies with the scenario; the body is added at the first tick after the
    robot's liveliness token hunt/<run>/alive/robot/<id> appears;
  * a token that vanishes (process exited or killed) removes the body at the next tick;
  * lockstep clock: publish sense_k, wait for actuate_k (command and radio broadcast) of every live robot or
    the wall-clock deadline; a robot that misses `max_misses` deadlines in a row is dropped;
  * realtime clock: tick every dt / rate wall seconds; a command that is not there when the
    tick ends is held (zero-order hold) and counted late. A tick the world itself sends more
    than half a period behind its schedule (its own start-up, a stall of its process) moves
    the schedule instead (`realtime_deadline`): that tick still gets a whole period, and the
    world counts an overrun, not the robots late;
  * truth of every tick on hunt/<run>/world/truth (recorder and launcher only);
  * every PROGRESS_S wall seconds, the counts so far (a Stats: late commands, ticks, wall
    time; latencies NaN) on hunt/<run>/world/progress, for live views; the final Stats
    on world/stats when the run is done.
Malformed or foreign messages are counted as rejected and dropped. Non-finite torques never
reach the physics (protocol.decode refuses them; World.step holds the last command).
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time

import numpy as np
import zenoh

from agent import protocol as P
from agent.params import Scenario
from agent.scenario import scenario_to_dict
from agent.transport import has_router, open_error, open_session
from world import collide, physics
from world.core import World

EXIT_OK = 0
ROUTER_GRACE_S = 0.3  # s, realtime: a robot token that vanished is gone only if still gone then
EXIT_NO_ROBOTS = 3
EXIT_NO_ROUTER = 4
EXIT_STOPPED = 130
PROGRESS_S = 0.5  # s wall between two progress messages (Stats so far) on world/progress
OVERRUN_FRACTION = 0.5  # realtime: a tick sent later than this part of a period behind schedule moves it


def realtime_deadline(origin: float, k: int, period: float, sent_at: float) -> tuple[float, float, bool]:
    """Realtime clock: (until, origin, overrun) for tick k, whose senses left at sent_at; the
    schedule puts tick k's end at origin + (k + 1) period. When the world itself sent the
    tick more than OVERRUN_FRACTION of a period behind that schedule, the robots could not
    have answered in time: the schedule moves (a new origin) so that the tick ends a whole
    period after it was sent, and later ticks keep the period from there. (Before, every
    robot was counted late until the world had caught up: at 48 robots the world's first
    15-31 ticks, 3-5 % of the commands of a 30 s run.) The run then takes that much longer than real time, which
    its wall time and the overrun count report."""
    until = origin + (k + 1) * period
    if until - sent_at >= (1.0 - OVERRUN_FRACTION) * period:
        return until, origin, False
    origin = sent_at + period - (k + 1) * period
    return sent_at + period, origin, True


_LOG_SINK: list = []  # (session, run) once the session is open: log lines also go to zenoh


def log(text: str, level: str | None = None) -> None:
    print(f"[world] {text}", file=sys.stderr, flush=True)
    if _LOG_SINK:
        session, run = _LOG_SINK[0]
        if level is None:
            level = "error" if text.startswith("error") else "info"
        try:
            session.put(P.key_log(run, "world"), P.encode(P.LogLine(level, "world", text[:4096]), 0, time.time_ns()))
        except zenoh.ZError:
            pass


class LatencyHistogram:
    """Control-loop latencies in fixed bins (BIN_S wide, up to MAX_S, one overflow bin): the
    memory stays constant however long the run (a list grew by one float per command)."""

    BIN_S = 10e-6
    MAX_S = 2.0

    def __init__(self):
        self.counts = np.zeros(int(round(self.MAX_S / self.BIN_S)) + 1, dtype=np.int64)
        self.n = 0

    def add(self, seconds: float) -> None:
        b = int(seconds / self.BIN_S) if seconds > 0 else 0
        self.counts[min(b, len(self.counts) - 1)] += 1
        self.n += 1

    def percentile_ms(self, q: float) -> float:
        """The q-th percentile in ms, at the middle of its bin (NaN without samples)."""
        if self.n == 0:
            return math.nan
        b = int(np.searchsorted(np.cumsum(self.counts), q / 100.0 * self.n, side="left"))
        return (b + 0.5) * self.BIN_S * 1e3


class Membership:
    """Thread-safe join/leave bookkeeping shared by zenoh callbacks and the tick loop."""

    def __init__(self):
        self.lock = threading.Lock()
        self.assigned: set[int] = set()  # ids handed out by join and not yet gone
        self.tokens: set[int] = set()  # ids whose liveliness token is up
        self.gone: set[int] = set()  # tokens that vanished since the last tick
        self.dropped: set[int] = set()  # dropped for missed deadlines: ignored until they re-join
        self.retired: set[int] = set()  # removed by the scenario's schedule: never taken back

    def assign(self, requested: int) -> tuple[int | None, str]:
        with self.lock:
            if requested in self.retired:
                return None, f"robot id {requested} was removed by the run's schedule"
            if requested >= 0:
                if requested in self.dropped:  # a dropped robot asking to come back
                    self.dropped.discard(requested)
                    self.assigned.add(requested)
                    return requested, ""
                if requested in self.assigned:
                    return None, f"robot id {requested} is already in use"
                self.assigned.add(requested)
                return requested, ""
            rid = 0
            while rid in self.assigned or rid in self.retired:
                rid += 1
            self.assigned.add(rid)
            return rid, ""

    def token(self, robot: int, alive: bool) -> None:
        with self.lock:
            if alive:
                self.tokens.add(robot)
                self.gone.discard(robot)
            else:
                self.tokens.discard(robot)
                self.gone.add(robot)
                self.assigned.discard(robot)
                self.dropped.discard(robot)

    def drop(self, robot: int) -> None:
        with self.lock:
            self.assigned.discard(robot)
            if robot in self.tokens:
                self.dropped.add(robot)

    def retire(self, robot: int) -> None:
        with self.lock:
            self.retired.add(robot)
            self.assigned.add(robot)  # ids are not reused (tools.sim never reuses one)

    def any_alive(self, robots: set[int]) -> bool:
        with self.lock:
            return bool(robots & self.tokens)

    def snapshot(self) -> tuple[set[int], set[int]]:
        """(live tokens that may have a body, tokens gone since the last call)."""
        with self.lock:
            gone, self.gone = self.gone, set()
            return self.tokens - self.dropped - self.retired, gone


class WorldNode:
    def __init__(self, sc: Scenario, connect: str, run: str, clock: str, deadline_s: float,
                 max_misses: int, start_timeout_s: float, rate: float):
        self.sc, self.connect, self.run, self.clock = sc, connect, run, clock
        self.deadline_s, self.max_misses = deadline_s, max_misses
        self.start_timeout_s, self.rate = start_timeout_s, rate
        self.world = World(sc)
        self.members = Membership()
        self.stop = threading.Event()
        self._rejected = 0
        self._count_lock = threading.Lock()
        self.tokens_kept = 0  # robot tokens that vanished with the router and were kept
        self._token_gen: dict[int, int] = {}  # liveliness events seen per robot
        self._pending_gone: dict[int, tuple[float, int]] = {}  # realtime: rid -> (when, gen)
        self._session = None
        self.late = 0  # robot-ticks whose command was not there when the tick closed
        self.late_ticks = 0  # ticks with a late command; of them, with every live robot's late:
        self.all_late_ticks = 0  # a stall of the host or the world rather than of one robot
        self.overruns = 0  # realtime: ticks the world itself sent too late, which moved its schedule
        self.overrun_s = 0.0  # s wall the schedule moved by in all
        self.stale = 0  # actuate messages that arrived after their tick closed
        self.misses: dict[int, int] = {}
        self.events: list[tuple[float, int, str]] = []
        self.to_drop: set[int] = set()
        self.latency = LatencyHistogram()  # world sends sense -> receives actuate
        self.seq = 0
        self.scenario_dict = scenario_to_dict(sc)
        self._sched = sorted(sc.schedule.events, key=lambda e: e[0])  # as tools.sim orders them
        # the tick being collected, filled by the actuate callback (see _on_actuate)
        self._tick_lock = threading.Lock()
        self._tick_k = -1
        self._need: set[int] = set()
        self._live: set[int] = set()  # robots of the open (or last) tick: who may send
        self._commands: dict[int, tuple[float, float]] = {}
        self._radios: dict[int, P.Radio] = {}
        self._sent_at = 0.0
        self._complete = threading.Event()

    def reject(self) -> None:
        with self._count_lock:  # callbacks and the tick loop both count
            self._rejected += 1

    @property
    def rejected(self) -> int:
        return self._rejected

    # ------------------------------------------------------------ callbacks (zenoh threads)
    def _on_join(self, query) -> None:
        try:
            req, _, _ = P.decode(query.payload.to_bytes() if query.payload is not None else b"", P.JoinRequest)
        except P.ProtocolError as exc:
            self.reject()
            query.reply_err(f"malformed join request: {exc}".encode())
            return
        asked = str(query.key_expr).rsplit("/", 1)[-1]
        if asked != (P.JOIN_ANY if req.robot < 0 else str(req.robot)):
            # the key is what the router's ACL checked against the asker's user: it must agree
            self.reject()
            query.reply_err(f"malformed join request: asked on key .../join/{asked} for robot "
                            f"{req.robot}".encode())
            return
        rid, reason = self.members.assign(req.robot)
        reply = P.JoinReply(
            accepted=rid is not None,
            robot=-1 if rid is None else rid,
            reason=reason,
            scenario=self.scenario_dict,
            clock=self.clock,
        ) if rid is not None else P.JoinReply(False, 0, reason, {}, self.clock)
        try:
            query.reply(query.key_expr, P.encode(reply))
        except zenoh.ZError as exc:  # the session is closing, or the asker went away
            log(f"join request {req.nonce}: the reply could not be sent ({exc})")
            return
        if rid is not None:
            log(f"join request {req.nonce}: assigned robot {rid}")
        else:
            log(f"join request {req.nonce} refused: {reason}")

    def _on_alive(self, sample) -> None:
        rid = P.robot_from_key(str(sample.key_expr))
        if rid is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._count_lock:
            self._token_gen[rid] = self._token_gen.get(rid, 0) + 1
            if not alive and not has_router(self._session):
                # the token went with the router (restart, link loss), not with the robot: keep
                # the body; zenoh reconnects and re-declares it. Missed commands count late.
                self.tokens_kept += 1
                return
            if not alive and self.clock == "realtime":
                # a router that shuts down cleanly undeclares tokens while still connected:
                # decide ROUTER_GRACE_S later (_confirm_gone); lockstep decides at once (its
                # leaves land on the tick, tests/test_runtime.py)
                self._pending_gone[rid] = (time.monotonic(), self._token_gen[rid])
                return
        self.members.token(rid, alive)

    def _confirm_gone(self) -> None:
        """Realtime: tokens that vanished ROUTER_GRACE_S ago and did not come back are gone if
        the router is still there; without a router they went with it and are kept."""
        now = time.monotonic()
        with self._count_lock:
            due = [(rid, gen) for rid, (t, gen) in self._pending_gone.items() if now - t >= ROUTER_GRACE_S]
            for rid, _ in due:
                del self._pending_gone[rid]
            gens = dict(self._token_gen)
        if not due:
            return
        router = has_router(self._session)
        for rid, gen in due:
            if gens.get(rid) != gen:
                continue  # declared again meanwhile
            if router:
                self.members.token(rid, False)
            else:
                with self._count_lock:
                    self.tokens_kept += 1

    def _on_actuate(self, sample) -> None:
        """Decode and file an actuate message (command and radio broadcast) for the tick being
        collected, on the zenoh thread that delivers it; wake the tick loop once when the tick
        is complete (one thread hop per tick instead of one per message)."""
        t_rx = time.monotonic()
        key = str(sample.key_expr)
        try:
            msg, _, _ = P.decode(sample.payload.to_bytes(), P.Actuate)
        except P.ProtocolError:
            self.reject()
            return
        rid = P.robot_from_key(key)
        with self._tick_lock:
            k = self._tick_k
            if rid is None or msg.robot != rid or rid not in self._live:
                bad = True  # impersonation, unknown robot, or not live
            elif msg.k != k:
                bad = msg.k > k  # from the future: rejected
                if not bad:
                    self.stale += 1  # after its tick closed (that tick counted it late already)
            else:
                bad = False
                self._commands[rid] = msg.u
                radio = msg.broadcast()
                if radio is not None:  # None: its radio is silent this tick
                    self._radios[rid] = radio
                self.latency.add(t_rx - self._sent_at)
                if len(self._commands) == len(self._need) and self._need:
                    self._complete.set()
        if bad:
            self.reject()

    def _open_tick(self, k: int, live: list[int]) -> None:
        """Start collecting tick k: called before its sense messages leave."""
        with self._tick_lock:
            self._tick_k = k
            self._need = set(live)
            self._live = set(live)
            self._commands, self._radios = {}, {}
            self._complete.clear()
            if not live:
                self._complete.set()

    # ------------------------------------------------------------ tick loop
    def _scheduled_at(self, k: int) -> list[tuple[float, str, int]]:
        """[schedule] events due at tick k (t_ev <= t_k, as tools.sim applies them)."""
        t = k * self.sc.run.dt_s
        due = []
        while self._sched and self._sched[0][0] <= t + 1e-9:
            due.append(self._sched.pop(0))
        return due

    def _await_joins(self, n: int, k: int, live: list[int], pub_clock) -> None:
        """Lockstep: hold tick k until n new robots have a liveliness token (the launcher
        starts their agents when it sees this "waiting" clock), at most start_timeout_s."""
        deadline = time.monotonic() + self.start_timeout_s
        log(f"t = {k * self.sc.run.dt_s:g} s: scheduled join of {n} robot(s); waiting for them")
        while not self.stop.is_set():
            with self.members.lock:
                new = (self.members.tokens - self.members.dropped - self.members.retired) - set(self.world.robots)
            if len(new) >= n:
                return
            if time.monotonic() > deadline:
                log(f"scheduled join: only {len(new)} of {n} robot(s) arrived within "
                    f"{self.start_timeout_s:g} s; going on without them")
                return
            pub_clock.put(P.encode(P.Clock(k, k * self.sc.run.dt_s, "waiting", tuple(live))))
            time.sleep(0.01)

    def _membership_at_tick(self, leaves: tuple[int, ...] = ()) -> list[tuple[float, int, str]]:
        if self._pending_gone:
            self._confirm_gone()
        tokens, gone = self.members.snapshot()
        t = self.world.t
        out = []
        for rid in leaves:  # scheduled leaves: removed now; the launcher ends its agent
            if rid in self.world.robots:
                log(f"robot {rid} left at t = {t:g} s: scheduled leave ([schedule] events)")
                self.world.remove_robot(rid)
                self.misses.pop(rid, None)
                self.members.retire(rid)
                tokens.discard(rid)
                out.append((t, rid, "leave"))
        for rid in sorted(self.to_drop):
            if rid in self.world.robots:
                out.append(self._drop(rid, f"missed {self.max_misses} deadlines in a row"))
                tokens.discard(rid)
        self.to_drop = set()
        for rid in sorted(gone):
            if rid in self.world.robots:
                log(f"robot {rid} left at t = {t:g} s: its liveliness token vanished (the agent ended or was killed)")
                self.world.remove_robot(rid)
                self.misses.pop(rid, None)
                out.append((t, rid, "leave"))
        for rid in sorted(tokens):
            if rid not in self.world.robots:
                if t > 0:  # the joins at t = 0 are the start; later ones say so (the recording too)
                    log(f"robot {rid} joined at t = {t:g} s (its liveliness token is there)")
                self.world.add_robot(rid)
                self.misses[rid] = 0
                out.append((t, rid, "join"))
        return out

    def _drop(self, rid: int, why: str) -> tuple[float, int, str]:
        log(f"robot {rid} left at t = {self.world.t:g} s: dropped, {why} (it may re-join)")
        self.world.remove_robot(rid)
        self.misses.pop(rid, None)
        self.members.drop(rid)
        return (self.world.t, rid, "leave")

    def _collect(self, until: float, wait_all: bool):
        """Actuate (with the radio broadcast) of the open tick from the live robots, until all arrived
        (lockstep) or the wall-clock time `until`. Returns (commands, radios) and closes the
        tick: anything for it that arrives later counts as late."""
        while True:
            timeout = until - time.monotonic()
            if timeout <= 0:
                break
            if self._complete.wait(min(timeout, 0.02)):
                if not wait_all:  # realtime: the tick lasts its period however fast robots are
                    time.sleep(max(0.0, until - time.monotonic()))
                break
            if wait_all:
                with self._tick_lock:
                    waiting = self._need - set(self._commands)
                if waiting and not self.members.any_alive(waiting):
                    break  # the robots still missing are gone (token vanished): don't wait
        with self._tick_lock:
            commands, radios = self._commands, self._radios
            self._commands, self._radios = {}, {}
            self._tick_k += 1  # closed: later arrivals for it are late, not filed
            self._need = set()
        return commands, radios

    def serve(self) -> int:
        try:
            session = open_session("client", connect=[self.connect])
        except zenoh.ZError as exc:
            log(f"error: {open_error(exc, self.connect)}")
            return EXIT_NO_ROUTER
        try:
            return self._serve(session)
        finally:
            _LOG_SINK.clear()
            session.close()

    def _serve(self, session) -> int:
        self._session = session
        run, sc, w = self.run, self.sc, self.world
        _LOG_SINK[:] = [(session, run)]
        # the compiled physics step, before the robots may join: its first compile on a
        # machine takes ~2 s, later processes load it from numba's cache
        took, compiled = physics.prepare_kernel()
        if compiled:
            log(f"compiled the physics kernel in {took:.1f} s (cached for later runs)")
        elif physics.kernel_why_not():
            log(f"physics kernel off, stepping in Python: {physics.kernel_why_not()}")
        token = session.liveliness().declare_token(P.key_world(run, "alive"))
        decl = [
            session.declare_queryable(P.key_join(run, "*"), self._on_join),
            session.liveliness().declare_subscriber(P.key_alive(run, "*"), self._on_alive, history=True),
            session.declare_subscriber(P.key_robot(run, "*", "actuate"), self._on_actuate),
        ]
        block = zenoh.CongestionControl.BLOCK  # never drop a tick's messages silently
        pub_clock = session.declare_publisher(P.key_world(run, "clock"), congestion_control=block)
        pub_truth = session.declare_publisher(P.key_world(run, "truth"), congestion_control=block)
        sense_pubs: dict[int, zenoh.Publisher] = {}
        try:
            n0 = sc.run.robots
            log(f"run '{run}': waiting for {n0} robot(s) to join ({self.clock} clock)")
            t_end = time.monotonic() + self.start_timeout_s
            while True:
                tokens, _ = self.members.snapshot()
                if len(tokens) >= n0:
                    break
                if self.stop.is_set():
                    return EXIT_STOPPED
                if time.monotonic() > t_end:
                    log(f"error: only {len(tokens)} of {n0} robots joined within {self.start_timeout_s:g} s")
                    return EXIT_NO_ROBOTS
                pub_clock.put(P.encode(P.Clock(0, 0.0, "waiting", tuple(sorted(tokens)))))
                time.sleep(0.05)
            steps = sc.run.steps
            dt = sc.run.dt_s
            period = dt / self.rate if self.clock == "realtime" else None
            clock_every = max(1, round(1.0 / dt))  # the clock once per simulated second
            t0_wall = time.monotonic()
            next_progress = t0_wall
            pending_truth = None  # (Truth, seq, stamp) of the last tick, sent during the next
            log(f"run '{run}': starting, {steps} ticks of {dt:g} s")
            for k in range(steps + 1):
                if self.stop.is_set():
                    log("stopped by signal")
                    return EXIT_STOPPED
                due = self._scheduled_at(k)
                joins = sum(1 for e in due if e[1] == "join")
                if joins and self.clock == "lockstep":
                    # at k = 0 no body exists yet: the initial robots count as new too
                    self._await_joins(joins + (sc.run.robots if k == 0 else 0), k, w.ids(), pub_clock)
                events = self._membership_at_tick(tuple(e[2] for e in due if e[1] == "leave"))
                for _, rid, kind in events:
                    if kind == "leave" and rid in sense_pubs:
                        sense_pubs.pop(rid).undeclare()
                live = w.ids()
                for rid in live:
                    if rid not in sense_pubs:
                        sense_pubs[rid] = session.declare_publisher(
                            P.key_robot(run, rid, "sense"), congestion_control=block
                        )
                senses = w.sense()
                now_ns = time.time_ns()
                self.seq += 1
                # encode every sense first, then publish them back to back: zenoh batches
                # puts that follow each other, and robot N's sense does not wait for N - 1
                # encodings (at 32 robots that was ~2 ms on the control loop of the last)
                out = [(sense_pubs[rid], P.encode(senses[rid], self.seq, now_ns)) for rid in live]
                self._open_tick(k, live)  # before the first sense leaves
                sent_at = time.monotonic()
                self._sent_at = sent_at
                for pub, data in out:
                    pub.put(data)
                if k % clock_every == 0 or events or due:  # sense carries k and t every tick
                    pub_clock.put(P.encode(P.Clock(k, w.t, "running", tuple(live)), self.seq, now_ns))
                if pending_truth is not None:  # tick k-1's truth, while the robots think
                    pub_truth.put(P.encode(*pending_truth))
                    pending_truth = None
                if sent_at >= next_progress:  # the counts so far, for live views (hunt up's status)
                    next_progress = sent_at + PROGRESS_S
                    session.put(P.key_world(run, "progress"), P.encode(P.Stats(
                        self.rejected, self.late, w.rejected_commands, math.nan, math.nan,
                        sent_at - t0_wall, k), self.seq, now_ns))
                if self.clock == "lockstep":
                    until = sent_at + self.deadline_s
                else:
                    if k == 0:  # the schedule starts when tick 0 leaves
                        origin = sent_at
                    before = origin
                    until, origin, overrun = realtime_deadline(origin, k, period, sent_at)
                    if overrun:
                        self.overruns += 1
                        self.overrun_s += origin - before
                commands, radios = self._collect(until, self.clock == "lockstep")
                missing = [rid for rid in live if rid not in commands]
                for rid in commands:
                    self.misses[rid] = 0
                for rid in missing:
                    self.misses[rid] = self.misses.get(rid, 0) + 1
                self.late += len(missing)  # held (realtime) or waited for in vain (lockstep)
                if missing:
                    self.late_ticks += 1
                    self.all_late_ticks += len(missing) == len(live)
                force = w.true_force()
                states = [w.robots[rid].tolist() for rid in live]
                target = w.target.tolist()
                contacts = ()
                if k < steps:
                    w.radio([radios[r] for r in sorted(radios)])
                    w.step(commands)
                    taus = tuple(tuple(w.tau[rid].tolist()) for rid in live)
                    u = tuple(tuple(w.u_prev[rid].tolist()) for rid in live)
                    contacts = w.new_contacts
                    for t_c, a, b, speed in contacts:  # one warning per contact (Foxglove: /foxglove/log)
                        log(f"contact at t = {t_c:.2f} s: {collide.body_name(a)} and {collide.body_name(b)} "
                            f"touched at {speed:.2f} m/s relative speed ({sc.contact.response} response)", "warning")
                else:
                    taus = tuple((math.nan, math.nan) for _ in live)
                    u = tuple(commands.get(r, (0.0, 0.0)) for r in live)
                truth = P.Truth(
                    k=k,
                    t_s=k * dt,
                    robots=tuple(live),
                    states=tuple(tuple(x) for x in states),
                    u=u,
                    tau=taus,
                    target=tuple(target),
                    force=(float(force[0]), float(force[1])),
                    events=tuple(events),
                    contacts=contacts,
                )
                pending_truth = (truth, self.seq, now_ns)
                if self.clock == "lockstep":
                    self.to_drop = {r for r in live if self.misses.get(r, 0) >= self.max_misses}
                self.events.extend(events)
            if pending_truth is not None:
                pub_truth.put(P.encode(*pending_truth))
            wall = time.monotonic() - t0_wall
            p50, p99 = self.latency.percentile_ms(50), self.latency.percentile_ms(99)
            stats = P.Stats(self.rejected, self.late, w.rejected_commands, p50, p99, wall, steps + 1)
            session.put(P.key_world(run, "stats"), P.encode(stats))
            pub_clock.put(P.encode(P.Clock(steps, steps * dt, "done", tuple(w.ids()))))
            log(
                f"run '{run}' done: {steps} ticks in {wall:.2f} s wall ({steps * dt / wall:.1f}x real time), "
                f"rejected {self.rejected}, late {self.late} (stale arrivals {self.stale})"
                + (f" in {self.late_ticks} tick(s), {self.all_late_ticks} of them with every robot late"
                   if self.late else "") + ", "
                f"rejected commands {w.rejected_commands}, robot tokens kept through router outages "
                f"{self.tokens_kept}, "
                f"latency p50 {p50:.2f} ms p99 {p99:.2f} ms"
                + (f", world overruns {self.overruns} (its schedule moved {self.overrun_s:.2f} s in all: the "
                   f"world itself fell behind; those ticks still gave the robots a whole period)"
                   if self.overruns else "")
            )
            time.sleep(0.2)  # let the last truth and clock messages leave
            return EXIT_OK
        finally:
            for d in decl:
                d.undeclare()
            token.undeclare()


def main(args, sc: Scenario) -> int:
    node = WorldNode(sc, args.connect, args.run, args.clock, args.deadline_s, args.max_misses,
                     args.start_timeout_s, args.rate)

    def _stop(signum, frame):
        node.stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    return node.serve()
