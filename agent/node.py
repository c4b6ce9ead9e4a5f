"""`hunt agent`: one robot as its own process. The thin shell around agent.brain.Brain.

Life of an agent:
  1. open a client session to the router, subscribe to the world's clock and liveliness;
  2. ask the world to join (query hunt/<run>/world/join/<id>, or .../join/any), retrying with a log line while no
     world answers, giving up with a clear error after --join-timeout-s;
  3. subscribe to its own sense topic, then declare the liveliness token hunt/<run>/alive/robot/<id>: the world adds the body at
     its next tick and sends sense messages from then on;
  4. for every sense message: Brain.step, publish actuate (the command and the radio's
     broadcast: one message a tick to the world) and estimate (for the recorder); with a
     realtime clock, a robot that fell behind leaves out the actuate of a tick the world has
     already closed (StaleCommands);
  5. exit 0 when the clock says "done"; exit 1 with a clear message if the world vanishes.
It never subscribes to truth. Malformed messages are counted and dropped.
"""

from __future__ import annotations

import math
import os
import queue
import signal
import sys
import threading
import time
import uuid
from collections import deque

import zenoh

from agent import kernels
from agent import protocol as P
from agent.brain import Brain
from agent.scenario import ScenarioError, scenario_from_dict
from agent.transport import has_router, open_error, open_session

EXIT_OK = 0
EXIT_WORLD_LOST = 1
EXIT_NO_WORLD = 3
EXIT_REFUSED = 4

_CLOCK, _WORLD_GONE, _WORLD_BACK = "clock", "world_gone", "world_back"
WORLD_GRACE_S = 1.0  # s after the world's token vanished: still no router -> an outage, wait;
# the router there and the token not back -> the world left the run


STALE_WINDOW = 200  # realtime: senses the period and the clock offset are taken over (10 s at 20 Hz)
STALE_MARGIN = 0.25  # realtime: a command is stale once its sense is this part of a period past one period old


class StaleCommands:
    """Realtime: whether the world has closed a tick by the time its command would leave, so
    that a robot which fell behind (a stall, the CPU taken) does not send commands the world
    can only discard. The world closes tick k one period after it sent it (earlier when it is
    behind its own schedule; world.node.realtime_deadline) and files nothing for it later.

    From the world's stamps (its wall clock when it encoded each sense) and this process's
    clock, without assuming the two agree (several hosts): over the last `window` senses the
    period is the stamps' slope per tick, and the offset between the clocks is the least
    (receipt - stamp), i.e. the offset plus the least transit (kept over two blocks of half a
    window each: O(1) a tick). A command is stale when its sense is older than
    (1 + margin) periods beyond that least transit. Both err on the safe side: a world that
    moved its schedule stretches the slope, and a robot behind for the whole window raises
    the least transit, so a command is kept rather than dropped when in doubt. Until two
    senses were seen nothing is stale."""

    def __init__(self, window: int = STALE_WINDOW, margin: float = STALE_MARGIN):
        if window < 2 or not margin >= 0:
            raise ValueError(f"window must be >= 2 and margin >= 0 (got {window}, {margin})")
        self.factor = 1.0 + margin
        self._stamps: deque = deque(maxlen=window)  # (k, stamp_ns)
        self._block = max(1, window // 2)
        self._n = 0  # senses in the current block
        self._cur = self._prev = None  # least receipt - stamp of the current and the last block

    def seen(self, k: int, stamp_ns: int, receipt_ns: int) -> None:
        """A sense of tick k, stamped stamp_ns by the world, arrived at receipt_ns (this clock)."""
        self._stamps.append((k, stamp_ns))
        d = receipt_ns - stamp_ns
        if self._n >= self._block:
            self._prev, self._cur, self._n = self._cur, d, 0
        elif self._cur is None or d < self._cur:
            self._cur = d
        self._n += 1

    def stale(self, stamp_ns: int, now_ns: int) -> bool:
        """Whether a command answering the sense stamped stamp_ns, sent at now_ns (this clock),
        reaches a tick the world has already closed."""
        stamps = self._stamps
        if len(stamps) < 2:
            return False
        (k0, s0), (k1, s1) = stamps[0], stamps[-1]
        if k1 <= k0 or s1 <= s0:
            return False
        least = self._cur if self._prev is None or self._cur < self._prev else self._prev
        return (now_ns - stamp_ns - least) * (k1 - k0) > (s1 - s0) * self.factor


_LOG_SINK: list = []  # (session, run) once the session is open: log lines also go to zenoh


def log(robot, text: str) -> None:
    who = f"agent {robot}" if robot is not None and robot >= 0 else "agent"
    print(f"[{who}] {text}", file=sys.stderr, flush=True)
    if _LOG_SINK:
        session, run = _LOG_SINK[0]
        level = "error" if text.startswith("error") else "info"
        try:
            session.put(P.key_log(run, who.replace(" ", "-")), P.encode(P.LogLine(level, who, text[:4096]), 0, time.time_ns()))
        except zenoh.ZError:
            pass


class AgentNode:
    def __init__(self, connect: str, run: str, robot: int | None, join_timeout_s: float, world_timeout_s: float,
                 world_grace_s: float = WORLD_GRACE_S):
        self.connect, self.run = connect, run
        # behind a link between hosts (a mesh) the world's token also vanishes while the link is
        # down, with this agent's own router still there: wait this long before deciding it left
        self.world_grace_s = world_grace_s
        self.requested = -1 if robot is None else robot
        self.robot = self.requested
        self.join_timeout_s = join_timeout_s
        self.world_timeout_s = world_timeout_s
        self.inbox: queue.Queue = queue.Queue()
        self.rejected = 0
        self.outages = 0  # router connections lost (and waited for)
        self._session = None
        self.rejoins = 0  # times the world dropped this robot and took it back
        self.brain = None
        self.brain_errors = 0  # sense messages the estimator/controller raised on (counted in rejected)
        self.publish_errors = 0  # ticks whose outputs zenoh refused to send (session trouble)
        self.stale_skipped = 0  # realtime: commands not sent, their tick had closed (StaleCommands)
        self.seq = 0
        self.last_k = -1
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.step = None  # set once joined: bytes -> None
        self.last_msg = time.monotonic()

    def reject(self) -> None:
        with self.lock:
            self.rejected += 1

    # zenoh callbacks run on zenoh's threads. The sense callback does the robot's work right
    # there (decode, Brain.step, publish): one thread hop less per tick than a queue; zenoh
    # calls one subscriber's callback sequentially, the lock makes that explicit.
    def _on_sense(self, sample) -> None:
        step = self.step
        if step is None:
            return
        with self.lock:
            self.last_msg = time.monotonic()
            try:
                step(sample.payload.to_bytes())
            except zenoh.ZError:
                # a tick in flight while the agent shuts down finds the session closing: the
                # command no longer matters. Any other time it is a lost command: counted.
                if not self.stop.is_set() and self.step is not None:
                    self.publish_errors += 1

    def _on_clock(self, sample) -> None:
        self.inbox.put((_CLOCK, "", sample.payload.to_bytes()))

    def _on_world_alive(self, sample) -> None:
        # decided WORLD_GRACE_S later by the main loop: a router that shuts down cleanly
        # undeclares the world's token while this session still counts it as connected
        self.inbox.put((_WORLD_GONE if sample.kind == zenoh.SampleKind.DELETE else _WORLD_BACK, "", b""))

    def join(self, session, robot: int | None = None) -> P.JoinReply | None:
        """Ask the world for a body (id `robot`, default the one asked on the command line)."""
        robot = self.requested if robot is None else robot
        req = P.encode(P.JoinRequest(robot=robot, nonce=f"{os.getpid()}-{uuid.uuid4().hex[:8]}"))
        deadline = time.monotonic() + self.join_timeout_s
        announced = False
        while not self.stop.is_set():
            for reply in session.get(P.key_join(self.run, robot), payload=req, timeout=1.0):
                if reply.ok is None:
                    continue
                try:
                    msg, _, _ = P.decode(reply.ok.payload.to_bytes(), P.JoinReply)
                except P.ProtocolError as exc:
                    log(self.robot, f"dropped a malformed join reply: {exc}")
                    continue
                return msg
            if time.monotonic() > deadline:
                return None
            if not announced:
                log(self.robot, f"waiting for the world of run '{self.run}' at {self.connect} (retrying) ...")
                announced = True
            time.sleep(0.5)
        return None

    def serve(self) -> int:
        try:
            session = open_session("client", connect=[self.connect])
        except zenoh.ZError as exc:
            log(self.robot, f"error: {open_error(exc, self.connect)}")
            return EXIT_NO_WORLD
        try:
            return self._serve(session)
        finally:
            _LOG_SINK.clear()
            session.close()

    def _serve(self, session) -> int:
        self._session = session
        run = self.run
        _LOG_SINK[:] = [(session, run)]
        subs = [
            session.declare_subscriber(P.key_world(run, "clock"), self._on_clock),
            session.liveliness().declare_subscriber(P.key_world(run, "alive"), self._on_world_alive),
        ]
        # compile / load the estimator's kernels before asking for a body: the first compile
        # takes seconds, and a lockstep world would count those ticks as missed
        took, compiled = kernels.prepare()
        if compiled:
            log(self.robot, f"compiled the estimator kernels in {took:.1f} s (cached for later runs)")
        elif took > 1.0:
            log(self.robot, f"loaded the estimator kernels from numba's cache in {took:.1f} s")
        if not kernels.available():
            log(self.robot, f"estimator kernels off, using the numpy path: {kernels.why_not()}")
        reply = self.join(session)
        if reply is None:
            if self.stop.is_set():
                return EXIT_OK
            log(self.robot, f"error: no world answered on {P.key_join(run, self.requested)} within "
                f"{self.join_timeout_s:g} s (is `hunt world --run {run}` running and connected to {self.connect}?)")
            return EXIT_NO_WORLD
        if not reply.accepted:
            log(self.robot, f"error: the world refused to let us join: {reply.reason}")
            return EXIT_REFUSED
        self.robot = reply.robot
        try:
            sc = scenario_from_dict(reply.scenario)
        except ScenarioError as exc:
            log(self.robot, f"error: the world sent a scenario this build cannot read: {exc}")
            return EXIT_REFUSED
        self.brain = Brain(sc, self.robot)
        block = zenoh.CongestionControl.BLOCK  # a lost command would stall or skew the run
        pub_act = session.declare_publisher(P.key_robot(run, self.robot, "actuate"), congestion_control=block)
        pub_est = session.declare_publisher(P.key_robot(run, self.robot, "estimate"), congestion_control=block)
        my_key = P.key_robot(run, self.robot, "sense")
        # realtime: a command whose tick closed while this robot was behind is not sent (the
        # world would discard it; after a stall, a run of them in one batch made the router's
        # no-burst rate bound cut the one fresh command behind them)
        stale = StaleCommands() if reply.clock == "realtime" else None

        def step(data: bytes) -> None:  # runs on zenoh's thread, under self.lock
            receipt = time.time_ns()
            try:
                sense, _, stamp = P.decode(data, P.Sense)
            except P.ProtocolError:
                self.rejected += 1
                return
            if sense.robot != self.robot or sense.k <= self.last_k:
                self.rejected += 1
                return
            self.last_k = sense.k
            if stale is not None:
                stale.seen(sense.k, stamp, receipt)
            try:
                act, _, est = self.brain.step(sense, radio=False)  # act carries the radio's broadcast
            except (ArithmeticError, ValueError) as exc:  # decoded, yet poison for the filters
                self.rejected += 1
                self.brain_errors += 1
                if self.brain_errors == 1:
                    log(self.robot, f"error: tick {sense.k} dropped, the estimator failed on it: "
                        f"{type(exc).__name__}: {exc}")
                return
            now = time.time_ns()
            self.seq += 1
            if stale is not None and stale.stale(stamp, now):
                self.stale_skipped += 1  # the estimate still goes to the recorder
            else:
                pub_act.put(P.encode(act, self.seq, now))
            pub_est.put(P.encode(est, self.seq, now))

        self.step = step
        # subscribe before the token: the world sends the first sense only after seeing it
        subs.append(session.declare_subscriber(my_key, self._on_sense))
        token = session.liveliness().declare_token(P.key_alive(run, self.robot))
        log(self.robot, f"joined run '{run}' as robot {self.robot} ({reply.clock} clock)")
        self.last_msg = time.monotonic()
        status = EXIT_OK
        gone_at = None  # when the world's token vanished, until decided (see WORLD_GRACE_S)
        # a clock that does not list this robot means "dropped" only once one has listed it
        # since its last join: clocks queued while it hung (SIGSTOP) predate the re-join
        listed = False
        try:
            while not self.stop.is_set():
                if gone_at is not None and time.monotonic() - gone_at >= self.world_grace_s:
                    gone_at = None
                    if has_router(session):
                        log(self.robot, "error: the world left the run (its liveliness token vanished); exiting")
                        status = EXIT_WORLD_LOST
                        break
                    self.outages += 1
                    log(self.robot, f"lost the router (outage {self.outages}); waiting for it to come back "
                        f"(at most {self.world_timeout_s:g} s without a word from the world)")
                try:
                    kind, key, data = self.inbox.get(timeout=0.1 if gone_at is not None else 0.5)
                except queue.Empty:
                    if time.monotonic() - self.last_msg > self.world_timeout_s:
                        log(self.robot, f"error: nothing from the world for {self.world_timeout_s:g} s; exiting")
                        status = EXIT_WORLD_LOST
                        break
                    continue
                if kind == _CLOCK:
                    self.last_msg = time.monotonic()
                    try:
                        clock, _, _ = P.decode(data, P.Clock)
                    except P.ProtocolError:
                        self.reject()
                        continue
                    if clock.state == "done":
                        log(self.robot, f"run '{run}' is done at t = {clock.t_s:g} s")
                        break
                    if self.robot in clock.robots:
                        listed = True
                    elif (listed and clock.state == "running" and self.last_k >= 0
                            and clock.k > self.last_k + 1):
                        # the world dropped us (missed deadlines: hung, stopped, starved): ask
                        # to come back with the same id and start from fresh filters
                        log(self.robot, f"the world dropped this robot (t = {clock.t_s:g} s, last tick "
                            f"{self.last_k}); re-joining")
                        again = self.join(session, self.robot)
                        if again is None or not again.accepted:
                            why = "no answer" if again is None else again.reason
                            log(self.robot, f"the world did not take this robot back ({why}); leaving")
                            break
                        with self.lock:
                            self.brain = Brain(sc, self.robot)
                        listed = False
                        self.rejoins += 1
                        log(self.robot, f"re-joined run '{run}' as robot {self.robot}")
                elif kind == _WORLD_GONE:
                    gone_at = time.monotonic() if gone_at is None else gone_at
                elif kind == _WORLD_BACK and gone_at is not None:
                    gone_at = None  # the token came back within the grace: nothing happened
        finally:
            self.step = None
            # let a tick already inside the sense callback finish before the session goes
            # (bounded: a publisher blocked on a dead link must not hold the exit)
            if self.lock.acquire(timeout=1.0):
                self.lock.release()
            # final counts on hunt/<run>/robot/<id>/stats (tests and the recorder read them)
            # late: the commands this robot did not send because their tick had closed
            stats = P.Stats(self.rejected, self.stale_skipped, self.brain.nonfinite_commands, math.nan, math.nan,
                            math.nan, self.last_k + 1)
            session.put(P.key_robot(run, self.robot, "stats"), P.encode(stats, self.seq + 1, time.time_ns()))
            token.undeclare()
            for s in subs:
                s.undeclare()
            if self.rejected:
                log(self.robot, f"rejected {self.rejected} malformed or out-of-order messages")
            if self.stale_skipped:
                log(self.robot, f"did not send {self.stale_skipped} command(s) whose tick the world had already "
                    "closed (realtime: this robot fell behind)")
            if self.publish_errors:
                log(self.robot, f"{self.publish_errors} tick(s) whose outputs zenoh could not send")
        return status


def main(args) -> int:
    node = AgentNode(args.connect, args.run, args.id, args.join_timeout_s, args.world_timeout_s,
                     getattr(args, "world_grace_s", WORLD_GRACE_S))

    def _stop(signum, frame):
        node.stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    return node.serve()
