"""`hunt router`: a zenoh router as a Python session in router mode (no zenohd, no Docker).

With `--dictionary FILE` it authenticates every session (usrpwd: one `user:password` per line)
and applies the default-deny access control of tools/acl.py, built from the file's user
names and `--run`; without it, anyone who reaches the endpoint may do anything.

With `--exit-after-run` it ends by itself when run `--run` is over (compose: the stack returns
when the run ends): status 0 once the world's clock said "done" and every liveliness token of
the run (world, recorder, robots) is gone; status 1 if the world left before its run was done,
or no world appeared within WORLD_WAIT_S.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

from agent.transport import open_error, open_session
from tools import limits as L
from tools.acl import access_control, read_dictionary


def auth_settings(dictionary: str, run: str) -> dict[str, str]:
    """The router's JSON5 settings for usrpwd authentication and the ACL (raises AclError)."""
    acl = access_control(read_dictionary(dictionary), run)
    return {
        "transport/auth/usrpwd/dictionary_file": json.dumps(str(dictionary)),
        "access_control": json.dumps(acl),
    }


WORLD_WAIT_S = 300.0  # s, --exit-after-run: a world that never appears ends the router (status 1)
LEFT_WAIT_S = 30.0  # s, --exit-after-run: after the world left early, wait this long for the rest
LINGER_S = 0.5  # s, --exit-after-run: keep routing this long after the last token left


class RunWatch:
    """--exit-after-run: the run's clock and liveliness tokens, as the router's own session sees
    them (its local subscribers are not subject to the ACL, which filters the links)."""

    def __init__(self, session, run: str):
        from agent import protocol as P

        self._P, self.run = P, run
        self.lock = threading.Lock()
        self.changed = threading.Event()
        self.tokens: set[str] = set()
        self.done = self.world_seen = False
        self.world_left_at: float | None = None
        self.world_key = P.key_world(run, "alive")
        self.subs = [
            session.declare_subscriber(P.key_world(run, "clock"), self._on_clock),
            session.liveliness().declare_subscriber(f"{P.key_root(run)}/**", self._on_token, history=True),
        ]

    def _on_clock(self, sample) -> None:
        try:
            clock, _, _ = self._P.decode(sample.payload.to_bytes(), self._P.Clock)
        except Exception:  # anything undecodable is not the world's "done"
            return
        if clock.state == "done":
            with self.lock:
                self.done = True
            self.changed.set()

    def _on_token(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.tokens.add(key)
                if key == self.world_key:
                    self.world_seen, self.world_left_at = True, None
            else:
                self.tokens.discard(key)
                if key == self.world_key and not self.done:
                    self.world_left_at = time.monotonic()
        self.changed.set()

    def verdict(self, t_start: float) -> tuple[int, str] | None:
        """(status, why) once the router should end, else None."""
        now = time.monotonic()
        with self.lock:
            if self.done and not self.tokens:
                return 0, f"run '{self.run}' done and every participant left"
            if self.world_left_at is not None and (not self.tokens or now - self.world_left_at > LEFT_WAIT_S):
                return 1, f"the world left run '{self.run}' before it was done"
            if not self.world_seen and now - t_start > WORLD_WAIT_S:
                return 1, f"no world appeared in run '{self.run}' within {WORLD_WAIT_S:g} s"
        return None

    def wait(self, stop: threading.Event) -> int | None:
        """Until the run is over (its status) or `stop` is set (None)."""
        t_start = time.monotonic()
        while not stop.is_set():
            self.changed.wait(0.5)
            self.changed.clear()
            v = self.verdict(t_start)
            if v is not None:
                stop.wait(LINGER_S)
                print(f"[router] {v[1]}: exiting (status {v[0]})", file=sys.stderr, flush=True)
                return v[0]
        return None


def main(args) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    extra = auth_settings(args.dictionary, args.run) if args.dictionary else {}
    limits = not getattr(args, "no_limits", False)
    max_robots = getattr(args, "max_robots", None) or L.MAX_ROBOTS
    max_hz = getattr(args, "max_rate", None) or L.DEFAULT_MAX_HZ
    monitor = None
    if limits:
        extra.update(L.router_settings(max_robots, max_hz))
        monitor = L.CutMonitor(max_robots, max_hz)
        L.RateCutTap(monitor.rate_cut_seen)  # before zenoh starts logging
    try:
        # a router never presents credentials of its own: it does not connect anywhere
        session = open_session("router", listen=[args.listen], credentials=None, extra=extra or None)
    except Exception as exc:  # zenoh raises ZError for a busy or malformed endpoint
        print(f"hunt: error: {open_error(exc, args.listen)}", file=sys.stderr)
        return 2
    scope = f"access control on (run {args.run!r})" if args.dictionary else "no access control"
    bounds = (f"bounds: sizes for {max_robots} robots, {max_hz:g} Hz per key" if limits else "no size or rate bounds")
    print(f"[router] listening on {args.listen}, {scope}, {bounds}", file=sys.stderr, flush=True)
    if monitor is not None:
        monitor.attach(session)
    status = RunWatch(session, args.run).wait(stop) if getattr(args, "exit_after_run", False) else None
    if status is None:
        stop.wait()
    if monitor is not None:
        monitor.close()
    session.close()
    return status or 0
