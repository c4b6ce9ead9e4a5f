"""The live view: a Foxglove WebSocket server inside the recorder (`--live [HOST:]PORT`).

The recorder tees the bytes it writes on each Foxglove channel of the recording (scene,
trails, estimates, transforms, log: tools/foxglove.py TOPICS) into a foxglove-sdk channel
of the same topic, schema name, schema encoding, schema data and message encoding, so the
Foxglove app shows live what it shows when it opens the file. Next to them, one live-only
channel of numbers worth plotting (LIVE_TOPIC: per-robot distance to the target and
estimate errors, encirclement error, late commands), JSON with a JSON Schema; it is not in
the recording (the recording has a size budget).

Cost and isolation:
  - the server is foxglove-sdk's (a Rust core): each client has its own outbox of at most
    BACKLOG messages that drops its oldest when full, so a client that connects and never
    reads, or vanishes, never blocks `log` and so never slows the recorder or the run;
  - each channel sends at most `rate_hz` frames a second (a token bucket of BURST frames,
    so the 20 Hz ticks of a realtime run pass whole despite jitter; a lockstep run that
    ticks 200 times a second is thinned to 20). A frame is every message of one log time:
    the estimates channel sends one message per robot for one tick, all or none. Messages
    that delete entities (a robot that left) always pass, else the app would draw it on;
    a log channel has a burst of LOG_BURST lines (the start-up lines of 32 robots);
  - dropping is the only policy: nothing is queued in this process;
  - with no client subscribed, `log` costs a dictionary look-up and the live-only numbers
    are not computed.
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass

from agent import protocol as P

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765  # the Foxglove app's default WebSocket connection
DEFAULT = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
RATE_HZ = 20.0  # frames per second per channel, at most
BURST = 3  # frames a channel may send back to back after a quiet spell
LOG_BURST = 64  # the same for a log channel: start-up lines come in bursts (32 robots join)
LOG_SCHEMAS = ("foxglove.Log",)
BACKLOG = 128  # messages queued per client before its oldest are dropped (foxglove-sdk)
STOP_TIMEOUT_S = 1.0  # s, the clients' graceful close at the end, at most
LIVE_TOPIC = "/live/metrics"
LIVE_SCHEMA = "huntswarm.LiveMetrics"
_ROBOT_ROW = {
    "type": "object",
    "properties": {
        "robot": {"type": "integer"},
        "distance_to_target_m": {"type": "number", "description": "true |p_t - p_i|"},
        "target_estimate_error_m": {"type": ["number", "null"],
                                    "description": "|estimated - true target position relative to i|"},
        "teammate_estimate_error_m": {"type": ["number", "null"],
                                      "description": "RMS over teammates of the relative-position error"},
    },
    "required": ["robot", "distance_to_target_m", "target_estimate_error_m", "teammate_estimate_error_m"],
}
LIVE_JSON_SCHEMA = {
    "title": LIVE_SCHEMA,
    "description": "Numbers of a running hunt, one message per tick sent (live view only).",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "k": {"type": "integer"},
        "t_s": {"type": "number"},
        "live_robots": {"type": "integer"},
        "encirclement_error": {"type": ["number", "null"],
                               "description": "RMS over live robots of d_it / R_t - 1 at this tick"},
        "encirclement_error_window": {"type": ["number", "null"],
                                      "description": "RMS of d_it / R_t - 1 over the window so far "
                                      "(null before run.window_s starts)"},
        "distance_to_target_mean_m": {"type": ["number", "null"]},
        "late_commands": {"type": ["integer", "null"], "description": "so far (the world's progress)"},
        "robots": {"type": "array", "items": _ROBOT_ROW},
    },
    "required": ["k", "t_s", "live_robots", "encirclement_error", "robots"],
}


class LiveError(Exception):
    """The live server cannot start (bad address, port in use): one line."""


def parse_address(text: str) -> tuple[str, int]:
    """'[HOST:]PORT' -> (host, port); HOST defaults to 127.0.0.1. ValueError names the problem."""
    text = text.strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = DEFAULT_HOST, text
    host = host.strip("[]") or DEFAULT_HOST
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"expected [HOST:]PORT with PORT in 0..65535, got {text!r}")
    return host, int(port)


def has_deletions(msg) -> bool:
    """A foxglove.SceneUpdate (a dict or a message object) that deletes entities."""
    dels = msg.get("deletions") if isinstance(msg, dict) else getattr(msg, "deletions", None)
    return bool(dels)


class RateLimit:
    """Token bucket of `burst` frames refilled at `rate_hz`; a frame is one log time."""

    __slots__ = ("period", "burst", "tokens", "at", "frame")

    def __init__(self, rate_hz: float, burst: int = BURST):
        self.period = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.burst = float(burst)
        self.tokens = float(burst)
        self.at = -math.inf
        self.frame: int | None = None  # log time of the frame last let through

    def allow(self, frame: int, now: float) -> bool:
        if frame == self.frame:
            return True
        if self.period:
            self.tokens = min(self.burst, self.tokens + (now - self.at) / self.period)
            self.at = now
            if self.tokens < 1.0:
                return False
            self.tokens -= 1.0
        self.frame = frame
        return True


@dataclass
class _Chan:
    channel: object  # foxglove.Channel
    limit: RateLimit
    sent: int = 0
    dropped: int = 0


class LiveServer:
    """foxglove-sdk WebSocket server with channels declared by the recorder."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, rate_hz: float = RATE_HZ,
                 name: str = "huntswarm", clock=time.monotonic):
        self.host, self.requested_port, self.rate_hz, self.name = host, port, rate_hz, name
        self._clock = clock
        self._chans: dict[str, _Chan] = {}
        self._server = None
        self._ctx = None
        self.metrics: LiveMetrics | None = None

    # ------------------------------------------------------------ life
    def start(self) -> LiveServer:
        import foxglove  # the Rust core; imported only when the live view is asked for

        self._fox = foxglove
        self._ctx = foxglove.Context()  # its own: nothing else of the process logs to it
        try:
            self._server = foxglove.start_server(name=self.name, host=self.host, port=self.requested_port,
                                                 context=self._ctx, message_backlog_size=BACKLOG)
        except RuntimeError as exc:
            why = str(exc).split("FoxgloveError: ", 1)[-1]
            raise LiveError(f"cannot serve the live view on {self.host}:{self.requested_port}: {why}") from None
        return self

    @property
    def port(self) -> int:
        return self._server.port if self._server is not None else self.requested_port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> bool:
        """Stop serving; False if a client did not close within timeout_s. foxglove-sdk's stop()
        waits for every client to close gracefully, which a client that stopped reading never
        does: it waits in a thread, and the process exit (foxglove's atexit shutdown of its
        runtime) drops what is left."""
        server, self._server = self._server, None
        if server is None:
            return True
        t = threading.Thread(target=server.stop, name="live-stop", daemon=True)
        t.start()
        t.join(timeout_s)
        return not t.is_alive()

    # ------------------------------------------------------------ channels
    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str) -> None:
        """Declare `topic` as the recording declares it (advertised to every client)."""
        if topic in self._chans or self._server is None:
            return
        schema = self._fox.Schema(name=schema_name, encoding=schema_encoding, data=bytes(schema_data))
        ch = self._fox.Channel(topic, schema=schema, message_encoding=message_encoding, context=self._ctx)
        burst = LOG_BURST if schema_name in LOG_SCHEMAS else BURST
        self._chans[topic] = _Chan(ch, RateLimit(self.rate_hz, burst))

    def log(self, topic: str, data: bytes, log_time_ns: int, keep: bool = False) -> bool:
        """Send `data` on `topic` to its subscribers, unless the channel's rate says drop
        (`keep`: a message that must pass, e.g. deletions). True when sent."""
        c = self._chans.get(topic)
        if c is None or not c.channel.has_sinks():
            return False
        if not c.limit.allow(log_time_ns, self._clock()) and not keep:
            c.dropped += 1
            return False
        c.channel.log(data, log_time=max(0, int(log_time_ns)))
        c.sent += 1
        return True

    def counts(self) -> dict[str, tuple[int, int]]:
        """topic -> (sent, dropped by the rate limit)."""
        return {t: (c.sent, c.dropped) for t, c in self._chans.items()}

    # ------------------------------------------------------------ live-only numbers
    def watch(self, R_t: float, window_s: tuple[float, float], run: str) -> None:
        """Declare LIVE_TOPIC and compute its numbers from the run's messages (on_message)."""
        self.channel(LIVE_TOPIC, LIVE_SCHEMA, "jsonschema", json.dumps(LIVE_JSON_SCHEMA).encode(), "json")
        self.metrics = LiveMetrics(R_t, window_s, run)

    def on_message(self, key: str, msg, log_time_ns: int) -> None:
        """Every decoded message of the run, from the recorder's main thread."""
        m = self.metrics
        if m is None:
            return
        if isinstance(msg, P.Truth) and key == m.truth_key:
            c = self._chans.get(LIVE_TOPIC)
            m.on_truth(msg)  # the window's RMS needs every tick, sent or not
            if c is not None and c.channel.has_sinks() and c.limit.allow(log_time_ns, self._clock()):
                c.channel.log(json.dumps(m.row(msg, log_time_ns)).encode(), log_time=max(0, int(log_time_ns)))
                c.sent += 1
        elif isinstance(msg, P.Estimate):
            if P.robot_from_key(key) == msg.robot:
                m.estimates[msg.robot] = msg
        elif isinstance(msg, P.Stats) and key in m.stats_keys:
            m.late = msg.late


class LiveMetrics:
    """The numbers of LIVE_TOPIC, from truth, estimates and the world's progress."""

    HISTORY = 64  # ticks of true positions kept to score estimates of earlier ticks

    def __init__(self, R_t: float, window_s: tuple[float, float], run: str):
        self.R_t, self.window_s = float(R_t), (float(window_s[0]), float(window_s[1]))
        self.truth_key = P.key_world(run, "truth")
        self.stats_keys = {P.key_world(run, "stats"), P.key_world(run, "progress")}
        self.estimates: dict[int, P.Estimate] = {}
        self.late: int | None = None
        self._pos: dict[int, tuple[dict[int, tuple[float, float]], tuple[float, float]]] = {}
        self._sq_sum = 0.0
        self._n = 0

    def on_truth(self, t: P.Truth) -> None:
        pos = {r: (s[0], s[2]) for r, s in zip(t.robots, t.states)}
        self._pos[t.k] = (pos, (t.target[0], t.target[2]))
        self._pos.pop(t.k - self.HISTORY, None)
        if self.window_s[0] <= t.t_s <= self.window_s[1]:
            tx, ty = t.target[0], t.target[2]
            for x, y in pos.values():
                e = math.hypot(tx - x, ty - y) / self.R_t - 1.0
                if math.isfinite(e):
                    self._sq_sum += e * e
                    self._n += 1

    def window_rms(self) -> float | None:
        return math.sqrt(self._sq_sum / self._n) if self._n else None

    def row(self, t: P.Truth, stamp_ns: int) -> dict:
        tx, ty = t.target[0], t.target[2]
        rows, sq = [], []
        for r, s in zip(t.robots, t.states):
            d = math.hypot(tx - s[0], ty - s[2])
            sq.append((d / self.R_t - 1.0) ** 2)
            target_err = mate_err = None
            est = self.estimates.get(r)
            then = self._pos.get(est.k) if est is not None else None
            if then is not None and r in then[0]:
                pos, (ttx, tty) = then
                px, py = pos[r]
                ex, ey = est.target[0], est.target[2]
                if math.isfinite(ex) and math.isfinite(ey):
                    target_err = _num(math.hypot(ex - (ttx - px), ey - (tty - py)))
                errs = [((dx - (pos[j][0] - px)) ** 2 + (dy - (pos[j][1] - py)) ** 2)
                        for j, (dx, dy) in zip(est.teammates, est.rel_pos)
                        if j in pos and math.isfinite(dx) and math.isfinite(dy)]
                if errs:
                    mate_err = _num(math.sqrt(sum(errs) / len(errs)))
            rows.append({"robot": r, "distance_to_target_m": _num(d), "target_estimate_error_m": target_err,
                         "teammate_estimate_error_m": mate_err})
        dists = [row["distance_to_target_m"] for row in rows if row["distance_to_target_m"] is not None]
        return {
            "timestamp": {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000},
            "k": t.k,
            "t_s": t.t_s,
            "live_robots": len(t.robots),
            "encirclement_error": _num(math.sqrt(sum(sq) / len(sq))) if sq else None,
            "encirclement_error_window": self.window_rms(),
            "distance_to_target_mean_m": _num(sum(dists) / len(dists)) if dists else None,
            "late_commands": self.late,
            "robots": rows,
        }


def _num(x: float) -> float | None:
    return round(x, 6) if math.isfinite(x) else None
