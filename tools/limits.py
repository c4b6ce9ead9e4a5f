"""Bounds the router enforces on every message of a run (issue 17): size per key family and
rate per key, with zenoh's own interceptors (`low_pass_filter`, `downsampling`), and a
monitor that counts what they cut.

Sizes. Each key family of the protocol gets the size of its largest legitimate message at
`max_robots` robots (a worst case built from the protocol's own dataclasses: every float a
float64, every id the largest allowed), times SIZE_MARGIN, plus SIZE_SLACK_B; a put on any
other key under hunt/** gets the largest put bound, a query or reply the join reply's. What
zenoh measures is payload + attachment: the bytes protocol.decode sees.

Rates. The key robots publish once a tick to the world, robot/<i>/actuate for i < max_robots,
get a minimum interval of 1 / max_hz between two messages of one session on one key
(zenoh's downsampling on the router's ingress: per session, so a flooder on a key cannot use
up the budget of the key's legitimate publisher; no burst allowance: zenoh's downsampling
keeps one timestamp per key and session). A robot sends one actuate per sense message, and
between two lies at least its Brain step (>= ~0.2 ms), so the default DEFAULT_MAX_HZ (50 us)
cuts only a flood faster than that per key, with one exception: puts that queue up (the
agent's or the router's process without the CPU for a while) reach the router back to back,
and all but the first of them are cut. In lockstep that cannot happen (one sense in flight
per robot). In realtime the queued ones are commands for ticks that have closed, which an
agent no longer sends (agent.node.StaleCommands); what is left is rare: 0-27 cuts in a
30 s realtime run of 48 robots on a loaded 2-core host (6-59 before), each counted late by
the world, against 260-5400 late commands in all there (docs/BENCHMARKS.md, session 14). The world's keys (sense,
clock, truth) get none: it legitimately sends them in bursts (a realtime world catching up,
a lockstep tick with no robot takes microseconds), and the ACL keeps them the world's.

Counting. The size filters act on the router's egress (towards each session), so the
router's own subscribers still see every put and `CutMonitor` applies the same bound to count
what was cut, exactly (its subscribers fill ring buffers that one thread drains, DRAIN_BATCH
samples a pass, every DRAIN_S when idle: no thread wakes per message, issue 15; a flood
faster than that thread counts for long enough to overrun MONITOR_RING samples is
undercounted: the counts are then a lower bound); the rate filter acts on ingress (it must be per session), and
`RateCutTap` counts zenoh's own trace line for each message it drops. Both per run and key
family: printed by the router as soon as something new is cut (at most one report per
REPORT_S, so a flood makes one line every REPORT_S, not one per message) and at its exit, and
published as a warning LogLine on hunt/<run>/log/router, which the recorder writes into the
file (hunt.LogLine and /foxglove/log). zenoh's own drop counters exist only in builds with its
`stats` feature, which the PyPI wheel lacks (its router/metrics holds the build info alone,
measured).
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from collections import Counter

from agent import protocol as P
from agent.estimate import Reception
from agent.transport import drain

MAX_ROBOTS = 256  # robots a run may have for the default size bounds (`hunt router --max-robots`)
DEFAULT_MAX_HZ = 20_000.0  # per robot key and session: 50 us between two actuates
SIZE_MARGIN = 2.0  # bound = margin x largest legitimate message + slack
SIZE_SLACK_B = 1024
REPORT_S = 10.0  # s wall, least time between two reports of the monitor (each says something new
# was cut; the first cut after a quiet spell is reported within a drain pass, ~DRAIN_S)
MONITOR_RING = 1 << 16  # samples the monitor's subscribers hold between two drains
DRAIN_S = 0.02  # s between two drains of the monitor's subscribers when they were empty
DRAIN_BATCH = 1024  # samples per subscriber and pass: the reports come on time under any flood

# (family, key under hunt/<run>/, zenoh message kinds the size bound applies to)
FAMILIES = (
    ("sense", "robot/*/sense", ("put", "delete")),
    ("actuate", "robot/*/actuate", ("put", "delete")),
    ("estimate", "robot/*/estimate", ("put", "delete")),
    ("stats", "robot/*/stats", ("put", "delete")),
    ("clock", "world/clock", ("put", "delete")),
    ("truth", "world/truth", ("put", "delete")),
    ("world-stats", "world/stats", ("put", "delete")),
    ("log", "log/*", ("put", "delete")),
    ("join", "world/join/*", ("query",)),
    ("join-reply", "world/join/*", ("reply",)),
)
RATE_TOPICS = ("actuate",)  # robot/<i>/<topic>: one a tick from its robot
MONITORED = ("hunt/*/robot/**", "hunt/*/log/**", "hunt/*/world/clock", "hunt/*/world/stats")
JOIN_REPLY_B = 1 << 20  # a join reply carries the scenario (initial poses, schedule): 1 MiB
_F = -1.2345678901234567e8  # a float64 that msgpack cannot shorten
_ID = P.MAX_ROBOT_ID
_K = 2**62


def worst_case_sizes(max_robots: int) -> dict[str, int]:
    """Encoded bytes of the largest legitimate message of each family at `max_robots`."""
    n = max_robots
    ids = tuple(range(_ID - n + 1, _ID + 1))
    rec = Reception(_ID, _F, _F, _F, _F, _F, _F, _F)
    seq, stamp = _K, -(2**63)
    msgs = {
        # a proximity return per other body (robots and the target), a contact per robot
        "sense": P.Sense(_ID, _K, _F, _F, _F, _F, (_F, _F), (_F, _F), (_F, _F), (_F, _F), (rec,) * (n - 1), _ID,
                         proximity=((_F, _F),) * n),
        "actuate": P.Actuate(_ID, _K, (_F, _F), radio=(_F,) * 5),
        "estimate": P.Estimate(_ID, _K, ids[:-1], ((_F, _F),) * (n - 1), (_F,) * 4, (_F, _F)),
        "stats": P.Stats(_K, _K, _K, _F, _F, _F, _K),
        "clock": P.Clock(_K, _F, "running", ids),
        "truth": P.Truth(_K, _F, ids, ((_F,) * 8,) * n, ((_F, _F),) * n, ((_F, _F),) * n, (_F,) * 4, (_F, _F),
                         ((_F, _ID, "leave"),) * n, contacts=((_F, _ID, _ID, _F),) * n),
        "world-stats": P.Stats(_K, _K, _K, _F, _F, _F, _K),
        "log": P.LogLine("warning", "x" * 64, "\U0001F916" * 4096),  # 4096 characters of 4 bytes
        "join": P.JoinRequest(_ID, "x" * 256),
    }
    sizes = {name: len(P.encode(m, seq, stamp)) for name, m in msgs.items()}
    sizes["join-reply"] = JOIN_REPLY_B
    return sizes


def size_limits(max_robots: int = MAX_ROBOTS) -> dict[str, int]:
    """Bytes per family: the largest legitimate message x SIZE_MARGIN + SIZE_SLACK_B."""
    if max_robots < 1:
        raise ValueError(f"max_robots must be >= 1 (got {max_robots})")
    return {name: int(math.ceil(b * SIZE_MARGIN)) + SIZE_SLACK_B for name, b in worst_case_sizes(max_robots).items()}


def any_put_limit(sizes: dict[str, int]) -> int:
    """The bound of a put on a key of no family: the largest put bound."""
    return max(b for name, b in sizes.items() if name not in ("join", "join-reply"))


def rate_keys(max_robots: int) -> list[str]:
    """Keys (under hunt/*/) with a per-key rate bound."""
    return [f"robot/{i}/{t}" for t in RATE_TOPICS for i in range(max_robots)]


def router_settings(max_robots: int = MAX_ROBOTS, max_hz: float = DEFAULT_MAX_HZ) -> dict[str, str]:
    """zenoh config keys -> JSON5 values for the router: the size and rate bounds."""
    if not max_hz > 0:
        raise ValueError(f"max_hz must be > 0 (got {max_hz})")
    sizes = size_limits(max_robots)
    lpf = [
        {"id": f"hunt-size-{name}", "flows": ["egress"], "messages": list(kinds),
         "key_exprs": [f"hunt/*/{key}"], "size_limit": sizes[name]}
        for name, key, kinds in FAMILIES
    ]
    lpf.append({"id": "hunt-size-any", "flows": ["egress"], "messages": ["put", "delete"],
                "key_exprs": ["hunt/**"], "size_limit": any_put_limit(sizes)})
    lpf.append({"id": "hunt-size-any-query", "flows": ["egress"], "messages": ["query", "reply"],
                "key_exprs": ["hunt/**"], "size_limit": sizes["join-reply"]})
    ds = [{"id": "hunt-rate", "flows": ["ingress"], "messages": ["put"],
           "rules": [{"key_expr": f"hunt/*/{key}", "freq": float(max_hz)} for key in rate_keys(max_robots)]}]
    return {"low_pass_filter": json.dumps(lpf), "downsampling": json.dumps(ds)}


def family_of(key: str) -> str | None:
    """The family of a key hunt/<run>/..., None outside the protocol's keys."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != "hunt":
        return None
    a, b = parts[2], parts[3]
    if a == "robot" and len(parts) == 5:
        return parts[4] if parts[4] in ("sense", "actuate", "estimate", "stats") else None
    if a == "world" and len(parts) == 4:
        return "world-stats" if b == "stats" else (b if b in ("clock", "truth") else None)
    if a == "log" and len(parts) == 4:
        return "log"
    return None


class CutMonitor:
    """Counts, per run and family, what the bounds cut. Sizes: the router's own subscribers
    (MONITORED: every put key of the protocol but world/truth) see every put before the egress
    filters and apply the same bound (exact).
    Rates: zenoh's downsampling acts on ingress, per session and key (a flooder on a key
    cannot use up the rate of the key's legitimate publisher), so nothing of it reaches this
    process; RateCutTap reads the trace line zenoh writes for each message it drops."""

    def __init__(self, max_robots: int = MAX_ROBOTS, max_hz: float = DEFAULT_MAX_HZ,
                 out=None, report_s: float = REPORT_S):
        self.session, self.out, self.report_s = None, out, report_s
        self.sizes = size_limits(max_robots)
        self.any_size = any_put_limit(self.sizes)
        self.min_interval = 1.0 / max_hz
        self.lock = threading.Lock()
        self.size_cut: Counter = Counter()  # (run, family) -> messages over the size bound
        self.rate_cut: Counter = Counter()  # (run, family) -> messages over the rate bound
        self.reported: Counter = Counter()
        self.stop = threading.Event()
        self.subs: list = []
        self.thread = None

    def attach(self, session) -> None:
        """Start counting with the router's session: its subscriber and the report thread."""
        self.session = session
        # every put key of the protocol but the truth: a truth publisher's matching status says
        # whether anyone reads it (tests/test_runtime.py checks no robot does); the size bound on
        # truth still holds, only its cuts go uncounted (with the ACL only the world sends truth)
        import zenoh

        # ring buffers, drained by one thread (_loop): a callback per put woke a Python thread
        # for each of the run's messages (router CPU per tick at 32 robots 5.1 -> 3.6-4.3 ms
        # with the drain, issue 15)
        self.subs = [session.declare_subscriber(key, zenoh.handlers.RingChannel(MONITOR_RING)) for key in MONITORED]
        self.thread = threading.Thread(target=self._loop, name="cut-monitor", daemon=True)
        self.thread.start()

    def _drain(self, most: int | None = None) -> int:
        """Count what the subscribers hold, at most `most` samples of each (so that a flood
        faster than this thread cannot keep it from its reports)."""
        return sum(drain(sub, self._on_sample, most) for sub in self.subs)

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        fam = family_of(key)
        size = len(sample.payload)
        limit = self.sizes.get(fam, self.any_size) if fam is not None else self.any_size
        if size > limit:
            with self.lock:
                self.size_cut[(key.split("/")[1], fam or "other")] += 1

    def rate_cut_seen(self, key: str) -> None:
        """One message zenoh's downsampling dropped (from its trace line, see RateCutTap)."""
        fam = family_of(key)
        parts = key.split("/")
        run = parts[1] if len(parts) > 1 else "?"
        with self.lock:
            self.rate_cut[(run, fam or "other")] += 1

    def totals(self) -> dict[str, dict[str, dict[str, int]]]:
        """{run: {"size": {family: n}, "rate": {family: n}}}."""
        out: dict = {}
        with self.lock:
            for what, counts in (("size", self.size_cut), ("rate", self.rate_cut)):
                for (run, fam), n in counts.items():
                    out.setdefault(run, {"size": {}, "rate": {}})[what][fam] = n
        return out

    def _line(self, run: str, t: dict[str, dict[str, int]], final: bool) -> str:
        def part(d: dict[str, int]) -> str:
            return ", ".join(f"{f} {n}" for f, n in sorted(d.items())) or "none"

        n = sum(t["size"].values()) + sum(t["rate"].values())
        when = "in all" if final else "so far"
        return (f"cut {n} message(s) of run '{run}' {when}: over the size bounds: {part(t['size'])}; "
                f"over the rate bounds (> {1 / self.min_interval:g} Hz per key): {part(t['rate'])}")

    def report(self, final: bool = False) -> bool:
        """Print and publish a line per run with new cuts (every run's with `final`); True when
        it said anything."""
        said = False
        for run, t in sorted(self.totals().items()):
            n = sum(t["size"].values()) + sum(t["rate"].values())
            if n == self.reported[run] and not final:
                continue
            self.reported[run], said = n, True
            text = self._line(run, t, final)
            print(f"[router] {text}", file=self.out or sys.stderr, flush=True)
            if self.session is None:
                continue
            try:
                self.session.put(P.key_log(run, "router"),
                                 P.encode(P.LogLine("warning", "router", text[:4096]), 0, time.time_ns()))
            except Exception:  # the session is closing: the line above said it
                pass
        return said

    def _loop(self) -> None:
        # a report is due once something new was cut and REPORT_S passed since the last one: a
        # short flood is in the run's log (and so in its recording) while the run goes on,
        # not only at the router's exit, when the recorder may be gone (a fast lockstep run
        # ends in less than REPORT_S)
        next_report = time.monotonic()
        while not self.stop.is_set():
            n = self._drain(DRAIN_BATCH)
            if time.monotonic() >= next_report and self.report():
                next_report = time.monotonic() + self.report_s
            if not n:
                self.stop.wait(DRAIN_S)

    def close(self) -> None:
        self.stop.set()
        if self.thread is not None:
            self.thread.join(timeout=1.0)
        self._drain()
        for sub in self.subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self.report(final=True)


DROP_MARK = "Message dropped by the downsampling interceptor: "
TRACE_FILTER = "off,zenoh::net::routing::interceptor::downsampling=trace"


class RateCutTap:
    """zenoh's log (it writes to file descriptor 1, stdout) through a pipe: a trace line for a
    message the downsampling interceptor dropped is counted (`on_cut(key)`), every other line
    that warns or errs goes on to the real stdout, as does this process's own sys.stdout. Call before zenoh is
    initialised; only its downsampling module logs (TRACE_FILTER), so other lines are rare."""

    FD = 1

    def __init__(self, on_cut):
        import zenoh

        self.on_cut = on_cut
        sys.stdout.flush()
        self.real_fd = os.dup(self.FD)
        sys.stdout = os.fdopen(self.real_fd, "w", buffering=1, closefd=False)  # Python's own output
        r, w = os.pipe()
        os.dup2(w, self.FD)
        os.close(w)
        self.reader = os.fdopen(r, "rb", buffering=1 << 16)
        self.thread = threading.Thread(target=self._loop, name="rate-cut-tap", daemon=True)
        self.thread.start()
        zenoh.init_log_from_env_or(TRACE_FILTER)

    def _loop(self) -> None:
        mark = DROP_MARK.encode()
        for line in self.reader:
            i = line.find(mark)
            if i >= 0:
                rest = line[i + len(mark):]
                a, b = rest.find(b"("), rest.find(b")")
                if 0 <= a < b:
                    self.on_cut(rest[a + 1:b].decode(errors="replace"))
                    continue
            if b"WARN" not in line and b"ERROR" not in line:
                continue  # the module's debug and info lines (a rule list per session)
            try:
                os.write(self.real_fd, line)
            except OSError:
                pass
