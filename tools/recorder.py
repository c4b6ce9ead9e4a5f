"""`hunt record FILE.mcap [SCENARIO ...]`: the recorder process. Thin shell around tools.mcap_io.

Life of the recorder:
  1. open a client session to the router, create FILE: header, the "huntswarm" metadata
     (scenario, seed, clock, version, git commit), the Foxglove schemas and channels, flushed;
  2. subscribe to hunt/<run>/** (truth included) and to the liveliness tokens under it, then
     declare its own token hunt/<run>/recorder/alive: whoever waits for that token (`hunt up`)
     knows that nothing published from then on is missed;
  3. zenoh callbacks only enqueue (receive time, key, payload); the main thread decodes each
     message (protocol.decode: a malformed one is counted and dropped), writes it as JSON on the
     channel of its key and type, and draws the Foxglove scene from each truth message;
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
import sys
import threading
import time
from collections import Counter

import zenoh

from agent import protocol as P
from agent.params import Scenario
from agent.transport import has_router, open_error, open_session
from tools import foxglove as F
from tools import mcap_io as M
from tools.live import has_deletions

EXIT_OK = 0
EXIT_WRITE_FAILED = 1
EXIT_NO_ROUTER = 4
WORLD_GRACE_S = 1.0  # s after the world's token vanished with the router still there: it left
GRACE_S = 0.5  # s wall after the run's end, for trailing estimates and stats
POLL_S = 0.05  # s, longest wait of the main loop for a message
BATCH = 2000  # messages handled between two checks of the end conditions
SCHEMA_META = {"schema_version": str(P.SCHEMA_VERSION)}
_DATA, _ALIVE = 0, 1


def key_recorder_alive(run: str) -> str:
    """The recorder's liveliness token, declared once its subscriptions are in place."""
    return f"{P.key_root(run)}/recorder/alive"


def log(text: str) -> None:
    print(f"[recorder] {text}", file=sys.stderr, flush=True)


class Recorder:
    def __init__(self, path: str, run: str, connect: str, scenario: Scenario | None, clock: str | None,
                 grace_s: float = GRACE_S, flush_interval_s: float = M.FLUSH_INTERVAL_S, live=None):
        self.path, self.run, self.connect = path, run, connect
        self.live = live  # None, or the tools.live.LiveServer the Foxglove channels are teed into
        self.scenario, self.clock = scenario, clock
        self.grace_s, self.flush_interval_s = grace_s, flush_interval_s
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.stop = threading.Event()  # set by SIGTERM / SIGINT
        self.scene = F.SceneBuilder(F.SceneParams.from_scenario(scenario))
        self.counts: Counter = Counter()  # schema name -> messages written
        self.rejected: Counter = Counter()  # key -> malformed messages dropped
        self.end_at: float | None = None
        self.ended_by = ""
        self.world_seen = False
        self.max_backlog = 0  # messages waiting in the inbox, at most
        self.max_lag_ns = 0  # receive -> written, at most
        self._fox: dict[str, int] = {}
        self.writer: M.RecordingWriter | None = None
        self._session = None
        self._world_gone_at: float | None = None  # the world's token vanished then (undecided)
        self._keys = {
            "truth": P.key_world(run, "truth"),
            "clock": P.key_world(run, "clock"),
            "world_alive": P.key_world(run, "alive"),
            "log": P.key_log(run, ""),
        }

    # ------------------------------------------------------------ callbacks (zenoh threads)
    def _on_sample(self, sample) -> None:
        self.inbox.put((_DATA, time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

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
        for name in F.SCHEMA_FILES:
            w.schema(name, F.schema_data(name))
        for topic, name in F.TOPICS.items():
            self._fox[topic] = w.channel(topic, name)
            if self.live is not None:  # the same channel, live: what the file says it holds
                self.live.channel(topic, name, M.SCHEMA_ENCODING, F.schema_data(name), M.MESSAGE_ENCODING)
        # a first message closes the first chunk (the Foxglove schemas) at once
        self._note(f"recording run '{self.run}' to {self.path}", time.time_ns())
        w.flush()
        return f

    def _note(self, text: str, now_ns: int, level: str = "info") -> None:
        """A log line of the recorder itself, on the Foxglove log channel only."""
        line = P.LogLine(level, "recorder", text)
        data = M.to_json(F.log_message(line, now_ns))
        self.writer.message(self._fox[F.TOPIC_LOG], now_ns, data, now_ns)
        if self.live is not None:
            self.live.log(F.TOPIC_LOG, data, now_ns)
        self.counts[F.LOG] += 1

    def _write_raw(self, key: str, schema: str, cls, data: bytes, log_ns: int, pub_ns: int, seq: int) -> None:
        w = self.writer
        if not w.has_schema(schema):
            w.schema(schema, M.to_json(M.json_schema(cls) if cls is not None else M.liveliness_schema()))
        cid = w.channel(key, schema, SCHEMA_META)
        w.message(cid, log_ns, data, pub_ns, seq)
        self.counts[schema] += 1

    def _write_fox(self, topic: str, msg: dict, log_ns: int, pub_ns: int, seq: int) -> None:
        data = M.to_json(msg)
        self.writer.message(self._fox[topic], log_ns, data, pub_ns, seq)
        self.counts[F.TOPICS[topic]] += 1
        if self.live is not None:  # the same bytes; at most its rate, but deletions always
            self.live.log(topic, data, log_ns, keep=has_deletions(msg))

    def handle(self, item) -> None:
        """Write one inbox item: (_DATA, receive ns, key, payload) or (_ALIVE, ns, key, (alive,
        lost_router)): lost_router = the token vanished with the router, not with its owner."""
        kind, log_ns, key, payload = item
        self.max_lag_ns = max(self.max_lag_ns, time.time_ns() - log_ns)
        if kind == _ALIVE:
            alive, lost_router = payload
            self._write_raw(key, M.LIVELINESS_SCHEMA, None, M.to_json({"alive": alive}), log_ns, log_ns, 0)
            if key == self._keys["world_alive"]:
                if alive:
                    self.world_seen = True
                    self._world_gone_at = None
                elif lost_router:
                    self._note("lost the router; recording on when it is back", time.time_ns(), "warning")
                elif self.world_seen and self._world_gone_at is None:
                    self._world_gone_at = time.monotonic()  # decided in _loop, WORLD_GRACE_S later
            return
        try:
            msg, seq, stamp = P.decode(payload)
        except P.ProtocolError:
            self.rejected[key] += 1
            return
        pub_ns = stamp if stamp > 0 else log_ns
        self._write_raw(key, P.schema_name(msg), type(msg), M.message_json(msg), log_ns, pub_ns, seq)
        if self.live is not None:  # the live-only numbers (not recorded)
            self.live.on_message(key, msg, log_ns)
        if isinstance(msg, P.Truth):
            if key == self._keys["truth"]:
                for topic, fox in self.scene.on_truth(msg, pub_ns):
                    self._write_fox(topic, fox, log_ns, pub_ns, seq)
        elif isinstance(msg, P.Estimate):
            if P.robot_from_key(key) == msg.robot:
                self.scene.on_estimate(msg)
        elif isinstance(msg, P.LogLine):
            if key.startswith(self._keys["log"]):
                self._write_fox(F.TOPIC_LOG, F.log_message(msg, pub_ns), log_ns, pub_ns, seq)
        elif isinstance(msg, P.Clock) and msg.state == "done" and key == self._keys["clock"]:
            self._end("the run is done")

    def _end(self, why: str) -> None:
        if self.end_at is None:
            self.end_at = time.monotonic() + self.grace_s
            self.ended_by = why
            self._note(f"{why}; ending in {self.grace_s:g} s", time.time_ns())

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
                    self._note("lost the router; recording on when it is back", time.time_ns(), "warning")
            if self.end_at is not None and time.monotonic() >= self.end_at:
                return
        self.ended_by = self.ended_by or "stopped by a signal"

    def _end_metadata(self) -> dict[str, str]:
        t = os.times()
        return {
            "ended_by": self.ended_by,
            "messages": str(self.writer.messages),
            "rejected": str(sum(self.rejected.values())),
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
        print(f"hunt record: wrote {self.path} ({size / 1e6:.2f} MB, {self.writer.chunks} chunks): "
              f"{self.writer.messages} messages ({parts}); rejected {bad}; max backlog {self.max_backlog} "
              f"messages, {self.max_lag_ns / 1e9:.2f} s; "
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
        rec.stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        return rec.serve()
    finally:
        if live is not None and not live.stop():
            log("a live client did not close in time (it stopped reading); it is cut off")
