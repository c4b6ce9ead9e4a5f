"""`hunt record FILE.mcap [SCENARIO ...]`: the recorder process. Thin shell around tools.mcap_io.

Life of the recorder:
  1. open a client session to the router, create FILE: header, the "huntswarm" metadata
     (scenario, seed, clock, version, git commit), the Foxglove schemas and channels, flushed;
  2. subscribe to hunt/<run>/** (truth included) and to the liveliness tokens under it, then
     declare its own token hunt/<run>/recorder/alive: whoever waits for that token (`hunt up`)
     knows that nothing published from then on is missed;
  3. zenoh callbacks only enqueue (receive time, key, payload), into a bounded backlog (MAX_QUEUE
     messages, MAX_QUEUE_BYTES): what arrives while it is full is shed and counted per key
     family (`shed` in the end metadata and the summary line; the world's truth and clock
     only at twice the bound), and so is a message that waited longer than MAX_AGE_S (not
     truth or clock), so the recorder's lag and memory stay bounded under a flood;
     the main thread decodes each message (protocol.decode: a malformed one is counted and
     dropped), writes it as protobuf (tools/hunt_pb.py; hunt.Sense's noisy values on the grid
     of the scenario's noise, `sense_steps`) on the channel of its key and type,
     and draws the Foxglove scene from each truth message (tools/foxglove.py; every Foxglove
     message goes through `_write_fox`);
  4. ends `grace_s` after the world's Clock says "done" (trailing estimates and stats), or
     after the world's liveliness token vanished, or on SIGTERM/SIGINT: then it writes what it
     has received, the end metadata and the summary, and prints the path and counts on stderr.
With `--live [HOST:]PORT` it also serves the run over the Foxglove WebSocket protocol
(tools/live.py): the bytes of every Foxglove channel it writes, teed as written, and the
live-only /live/metrics; the server binds before anything else starts.
Exit status: 0 a complete file, 1 the file could not be written (it is then cut short:
`hunt mcap recover` keeps every complete chunk), 2 the live view's address cannot be served,
4 no router.
"""

from __future__ import annotations

import math
import os
import queue
import signal
import struct
import sys
import threading
import time
from collections import Counter

import zenoh

from agent import protocol as P
from agent.params import Scenario
from agent.transport import has_router, open_error, open_session
from tools import foxglove as F
from tools import hunt_pb as HPB
from tools import limits as L
from tools import mcap_io as M

EXIT_OK = 0
EXIT_WRITE_FAILED = 1
EXIT_NO_ROUTER = 4
WORLD_GRACE_S = 1.0  # s after the world's token vanished with the router still there: it left
GRACE_S = 0.5  # s wall after the run's end, for trailing estimates and stats
POLL_S = 0.05  # s, longest wait of the main loop for a message
BATCH = 2000  # messages handled between two checks of the end conditions
MAX_QUEUE = 10_000  # messages waiting to be written, at most (the lag it allows is MAX_QUEUE over
# the recorder's write rate: docs/BENCHMARKS.md); beyond it what arrives is shed, counted
MAX_QUEUE_BYTES = 32 << 20  # and their payload bytes, at most
MAX_AGE_S = 1.0  # s: a message that waited longer is shed instead of written (but truth, clock)
SCHEMA_META = {"schema_version": str(P.SCHEMA_VERSION)}
_DATA, _ALIVE, _WAKE = 0, 1, 2
# SimpleQueue.get(timeout) of CPython 3.11 can block for good when a signal lands in its wait
# (the timeout it recomputes goes negative, i.e. "forever"): measured, a 50 ms poll hung after
# 265 polls under a stream of signals, and `hunt up` waited for its recorder after Ctrl-C.
# A stop therefore also puts this item (put is reentrant: safe in a signal handler).
WAKE_ITEM = (_WAKE, 0, "", b"")


def key_recorder_alive(run: str) -> str:
    """The recorder's liveliness token, declared once its subscriptions are in place."""
    return f"{P.key_root(run)}/recorder/alive"


def log(text: str) -> None:
    print(f"[recorder] {text}", file=sys.stderr, flush=True)


class Recorder:
    def __init__(self, path: str, run: str, connect: str, scenario: Scenario | None, clock: str | None,
                 grace_s: float = GRACE_S, flush_interval_s: float = M.FLUSH_INTERVAL_S,
                 max_queue: int = MAX_QUEUE, max_queue_bytes: int = MAX_QUEUE_BYTES,
                 max_age_s: float = MAX_AGE_S, live=None):
        self.path, self.run, self.connect = path, run, connect
        self.live = live  # None, or the tools.live.LiveServer the Foxglove channels are teed into
        self.scenario, self.clock = scenario, clock
        self.grace_s, self.flush_interval_s = grace_s, flush_interval_s
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.stop = threading.Event()  # set by SIGTERM / SIGINT
        self.scene = F.SceneBuilder(F.SceneParams.from_scenario(scenario))
        # the grid of hunt.Sense's noisy values, from the scenario's noise (none without one)
        self.sense_steps = HPB.sense_steps(scenario.sensors if scenario is not None else None)
        self.counts: Counter = Counter()  # schema name -> messages written
        self.rejected: Counter = Counter()  # key -> malformed messages dropped
        self.end_at: float | None = None
        self.ended_by = ""
        self.world_seen = False
        self.max_backlog = 0  # messages waiting in the inbox, at most
        self.max_queue, self.max_queue_bytes = max_queue, max_queue_bytes
        self.max_age_ns = int(max_age_s * 1e9)
        self.shed: Counter = Counter()  # family -> messages not recorded: the backlog was full
        self._intake_lock = threading.Lock()
        self._queued = self._queued_bytes = 0  # data messages (and their bytes) in the inbox
        self.max_lag_ns = 0  # receive -> written, at most
        self._fox: dict[str, int] = {}  # Foxglove topic -> channel id
        self._seq: dict[int, int] = {}  # channel id -> last MCAP sequence written
        self._last_log_ns = 0  # log_time of the last message written
        self.writer: M.RecordingWriter | None = None
        self._session = None
        self._world_gone_at: float | None = None  # the world's token vanished then (undecided)
        self._keys = {
            "truth": P.key_world(run, "truth"),
            "clock": P.key_world(run, "clock"),
            "world_alive": P.key_world(run, "alive"),
            "log": P.key_log(run, ""),
        }
        self._vital = {self._keys["truth"], self._keys["clock"]}

    def request_stop(self) -> None:
        """Stop recording (SIGTERM / SIGINT; safe in a signal handler): the main loop ends, the
        backlog is written and the file finished. The wake item ends a wait in the inbox."""
        self.stop.set()
        self.inbox.put(WAKE_ITEM)

    # ------------------------------------------------------------ callbacks (zenoh threads)
    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        size = len(sample.payload)
        with self._intake_lock:
            # bounded backlog: under overload shed what arrives (counted per family), except the
            # world's truth and clock (the run's record), which only the hard bound sheds
            n, nbytes = self._queued, self._queued_bytes
            if n >= self.max_queue or nbytes + size > self.max_queue_bytes:
                keep = key in self._vital and n < 2 * self.max_queue and nbytes + size <= 2 * self.max_queue_bytes
                if not keep:
                    self.shed[L.family_of(key) or "other"] += 1
                    return
            self._queued, self._queued_bytes = n + 1, nbytes + size
        self.inbox.put((_DATA, time.time_ns(), key, sample.payload.to_bytes()))

    def _on_alive(self, sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        # a token that vanishes while the session has no router went with the router
        lost_router = not alive and self._session is not None and not has_router(self._session)
        self.inbox.put((_ALIVE, time.time_ns(), str(sample.key_expr), (alive, lost_router)))

    # ------------------------------------------------------------ writing
    def open_file(self):
        """Create the file: header, metadata, Foxglove schemas and channels, flushed."""
        parent = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(parent, exist_ok=True)
        f = open(self.path, "wb")  # noqa: SIM115 - closed in serve()
        meta = M.recording_metadata(self.run, self.scenario, self.clock)
        self.writer = w = M.RecordingWriter(f, meta, flush_interval_s=self.flush_interval_s)
        for topic, ch in F.CHANNELS.items():
            w.schema(ch.schema_name, ch.schema_data, ch.schema_encoding)
            self._fox[topic] = w.channel(topic, ch.schema_name, encoding=ch.message_encoding)
            if self.live is not None:  # the same channel, live: what the file says it holds
                self.live.channel(topic, ch.schema_name, ch.schema_encoding, ch.schema_data, ch.message_encoding)
        # a first message closes the first chunk (the Foxglove schemas) at once
        self._note(f"recording run '{self.run}' to {self.path}")
        w.flush()
        return f

    def _sequence(self, cid: int, seq: int) -> int:
        """The MCAP sequence of the next message on channel `cid`: the sender's seq when it
        gives one above the channel's last, else the channel's last + 1 (liveliness, log
        lines, the waiting-phase and final clocks, the recorder's own channels), so every
        channel counts up."""
        last = self._seq.get(cid, 0)
        seq = seq if seq > last else last + 1
        self._seq[cid] = seq
        return seq

    def _note(self, text: str, level: str = "info") -> None:
        """A log line of the recorder itself, on the Foxglove log channel only. Its log_time is
        that of the last message written (the point of the stream it speaks about: a receive
        time later than that could precede messages still queued), its publish_time and text
        timestamp the wall clock now."""
        now_ns = time.time_ns()
        log_ns = self._last_log_ns or now_ns
        self._write_fox(F.TOPIC_LOG, F.log_message(P.LogLine(level, "recorder", text), now_ns), log_ns, now_ns, 0)

    def _write_raw(self, key: str, schema: str, data: bytes, log_ns: int, pub_ns: int, seq: int) -> None:
        """One message on the raw channel of (key, schema): protobuf, schema hunt_pb's."""
        w = self.writer
        if not w.has_schema(schema):
            w.schema(schema, HPB.SCHEMA_DATA, HPB.ENCODING)
        cid = w.channel(key, schema, SCHEMA_META, HPB.ENCODING)
        w.message(cid, log_ns, data, pub_ns, self._sequence(cid, seq))
        self._last_log_ns = max(self._last_log_ns, log_ns)
        self.counts[schema] += 1

    def _write_fox(self, topic: str, data: bytes, log_ns: int, pub_ns: int, seq: int = 0,
                   keep: bool = False) -> None:
        """The one way into the file of every Foxglove channel's message: `data` is the encoded
        message (F.CHANNELS[topic] says how), written as it is, and teed to the live view
        (`keep`: it must pass the live rate limit, e.g. a scene update that deletes robots)."""
        cid = self._fox[topic]
        self.writer.message(cid, log_ns, data, pub_ns, self._sequence(cid, seq))
        self._last_log_ns = max(self._last_log_ns, log_ns)
        if self.live is not None:
            self.live.log(topic, data, log_ns, keep=keep)
        self.counts[F.TOPICS[topic]] += 1

    def handle(self, item) -> None:
        """Write one inbox item: (_DATA, receive ns, key, payload) or (_ALIVE, ns, key, (alive,
        lost_router)): lost_router = the token vanished with the router, not with its owner."""
        kind, log_ns, key, payload = item
        if kind == _WAKE:  # request_stop's: nothing to write
            return
        lag_ns = time.time_ns() - log_ns
        if kind == _DATA:
            stale = lag_ns > self.max_age_ns and key not in self._vital
            with self._intake_lock:  # shed is also counted by the zenoh callback
                self._queued -= 1
                self._queued_bytes -= len(payload)
                if stale:
                    # fallen behind: what waited longer than max_age_s is shed, not written
                    # late, so the backlog drains at the cost of a dict update per message
                    self.shed[L.family_of(key) or "other"] += 1
            if stale:
                return
        self.max_lag_ns = max(self.max_lag_ns, lag_ns)
        if kind == _ALIVE:
            alive, lost_router = payload
            self._write_raw(key, HPB.LIVELINESS, HPB.encode_liveliness(alive), log_ns, log_ns, 0)
            if key == self._keys["world_alive"]:
                if alive:
                    self.world_seen = True
                    self._world_gone_at = None
                elif lost_router:
                    self._note("lost the router; recording on when it is back", "warning")
                elif self.world_seen and self._world_gone_at is None:
                    self._world_gone_at = time.monotonic()  # decided in _loop, WORLD_GRACE_S later
            return
        try:
            msg, seq, stamp = P.decode(payload)
        except P.ProtocolError:
            self.rejected[key] += 1
            return
        try:
            data = HPB.encode(msg, self.sense_steps)
        except (OverflowError, ValueError, struct.error):  # valid on the wire, not in protobuf (an int > 64 bits)
            self.rejected[key] += 1
            return
        pub_ns = stamp if stamp > 0 else log_ns
        self._write_raw(key, P.schema_name(msg), data, log_ns, pub_ns, seq)
        if self.live is not None:  # the live-only numbers (not recorded)
            self.live.on_message(key, msg, log_ns)
        if isinstance(msg, P.Truth):
            if key == self._keys["truth"]:
                # a tick whose robots changed (a scene update that deletes or adds robots)
                # always reaches the live view, whatever its rate limit
                changed = self.scene.live != set(msg.robots)
                for topic, fox in self.scene.on_truth(msg, pub_ns):
                    self._write_fox(topic, fox, log_ns, pub_ns, keep=changed)
        elif isinstance(msg, P.Estimate):
            if P.robot_from_key(key) == msg.robot:
                self.scene.on_estimate(msg)
        elif isinstance(msg, P.LogLine):
            if key.startswith(self._keys["log"]):
                self._write_fox(F.TOPIC_LOG, F.log_message(msg, pub_ns), log_ns, pub_ns)
        elif isinstance(msg, P.Clock) and msg.state == "done" and key == self._keys["clock"]:
            self._end("the run is done")

    def _end(self, why: str) -> None:
        if self.end_at is None:
            self.end_at = time.monotonic() + self.grace_s
            self.ended_by = why
            self._note(f"{why}; ending in {self.grace_s:g} s")

    def _drain(self, limit: int | None = None) -> int:
        n = 0
        while limit is None or n < limit:
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                break
            self.handle(item)
            n += 1
        return n

    # ------------------------------------------------------------ the process
    def serve(self) -> int:
        try:
            session = self._session = open_session("client", connect=[self.connect])
        except zenoh.ZError as exc:
            log(f"error: {open_error(exc, self.connect)}")
            return EXIT_NO_ROUTER
        f = None
        decl = []
        status = EXIT_OK
        try:
            try:
                f = self.open_file()
            except OSError as exc:
                log(f"error: cannot write {self.path}: {exc.strerror}")
                return EXIT_WRITE_FAILED
            root = f"{P.key_root(self.run)}/**"
            decl.append(session.declare_subscriber(root, self._on_sample))
            decl.append(session.liveliness().declare_subscriber(root, self._on_alive, history=True))
            decl.append(session.liveliness().declare_token(key_recorder_alive(self.run)))
            log(f"recording run '{self.run}' to {self.path} (subscribed to {root})")
            self._loop()
            for d in reversed(decl):
                d.undeclare()
            decl = []
            self._drain()
            if not self.ended_by:
                self.ended_by = "stopped by a signal"
            self.writer.finish(self._end_metadata())
            self._summary()
        except OSError as exc:
            log(f"error: cannot write {self.path}: {exc.strerror or exc}; the file is cut short: "
                f"`hunt mcap recover {self.path} OUT` keeps every complete chunk")
            status = EXIT_WRITE_FAILED
        finally:
            for d in reversed(decl):
                d.undeclare()
            if f is not None:
                try:
                    f.close()
                except OSError:
                    status = EXIT_WRITE_FAILED
            session.close()
        return status

    def _loop(self) -> None:
        while not self.stop.is_set():
            try:
                item = self.inbox.get(timeout=POLL_S)
            except queue.Empty:
                item = None
            if item is not None:
                self.max_backlog = max(self.max_backlog, self.inbox.qsize() + 1)
                self.handle(item)
                self._drain(BATCH)
            self.writer.maybe_flush()
            if self._world_gone_at is not None and time.monotonic() - self._world_gone_at >= WORLD_GRACE_S:
                # a router that shuts down cleanly undeclares the world's token first
                self._world_gone_at = None
                if has_router(self._session):
                    self._end("the world left the run")
                else:
                    self._note("lost the router; recording on when it is back", "warning")
            if self.end_at is not None and time.monotonic() >= self.end_at:
                return
        self.ended_by = self.ended_by or "stopped by a signal"

    def _end_metadata(self) -> dict[str, str]:
        t = os.times()
        return {
            "ended_by": self.ended_by,
            "messages": str(self.writer.messages),
            "rejected": str(sum(self.rejected.values())),
            "shed": str(sum(self.shed.values())),
            **{f"shed.{k}": str(v) for k, v in sorted(self.shed.items())},
            "max_backlog": str(self.max_backlog),
            "max_lag_s": f"{self.max_lag_ns / 1e9:.3f}",
            "cpu_s": f"{t.user + t.system:.3f}",
            "ended_ns": str(time.time_ns()),
            **{f"count.{k}": str(v) for k, v in sorted(self.counts.items())},
        }

    def _summary(self) -> None:
        size = os.path.getsize(self.path)
        parts = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items()))
        bad = sum(self.rejected.values())
        shed = sum(self.shed.values())
        shed_text = f"shed {shed} ({', '.join(f'{k} {v}' for k, v in sorted(self.shed.items()))})" if shed else "shed 0"
        print(f"hunt record: wrote {self.path} ({size / 1e6:.2f} MB, {self.writer.chunks} chunks): "
              f"{self.writer.messages} messages ({parts}); rejected {bad}; {shed_text}; max backlog "
              f"{self.max_backlog} messages, {self.max_lag_ns / 1e9:.2f} s; "
              f"ended: {self.ended_by}", file=sys.stderr, flush=True)


EXIT_LIVE = 2  # the live view's address cannot be served (in use): nothing was started


def start_live(address: str | None, rate_hz: float, scenario: Scenario | None, run: str):
    """The live server of `--live [HOST:]PORT` (None without it); LiveError if it cannot bind."""
    if address is None:
        return None
    from tools import live as L

    host, port = L.parse_address(address)
    server = L.LiveServer(host, port, rate_hz).start()
    if scenario is not None:
        server.watch(scenario.control.R_t, tuple(scenario.run.window_s), run)
    else:
        server.watch(5.0, (math.inf, math.inf), run)
    log(f"live view on {server.url} (Foxglove app: open connection, Foxglove WebSocket, that URL)")
    return server


def main(args, scenario: Scenario | None) -> int:
    from tools.live import LiveError

    try:
        live = start_live(getattr(args, "live", None), getattr(args, "live_rate", 20.0), scenario, args.run)
    except LiveError as exc:
        log(f"error: {exc}")
        return EXIT_LIVE
    rec = Recorder(args.file, args.run, args.connect, scenario, args.clock, args.grace_s, args.flush_interval_s,
                   live=live)

    def _stop(signum, frame):
        rec.request_stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        return rec.serve()
    finally:
        if live is not None and not live.stop():
            log("a live client did not close in time (it stopped reading); it is cut off")
