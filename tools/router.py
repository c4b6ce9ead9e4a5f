"""`hunt router`: a zenoh router as a Python session in router mode (no zenohd, no Docker).

With `--dictionary FILE` it authenticates every session (usrpwd: one `user:password` per line)
and applies the default-deny access control of tools/acl.py, built from the file's user
names and `--run`; without it, anyone who reaches the endpoint may do anything.

With `--connect EP` (repeatable) it also links to other routers, a mesh: it retries while one
is away (every CONNECT_RETRY_MAX_MS at most) and prints each link that comes and goes. With
access control every router of the mesh has the same dictionary and run; the link between two
routers must be tls/ (mutual TLS with certificates of the run's CA, tools/tls.py): the connecting
router presents user `router` (usrpwd), the other router's certificate names it (ACL subject
`router-tls`), so both ends give the link the `router` role and each router enforces the robots'
rules on its own clients. A tcp/ link to another host is refused unless `--insecure`.

With `--exit-after-run` it ends by itself when run `--run` is over (compose: the stack returns
when the run ends): status 0 once the world's clock said "done" and every liveliness token of
the run (world, recorder, robots) is gone; status 1 if the world left before its run was done,
or no world appeared within WORLD_WAIT_S.
"""

from __future__ import annotations

import ipaddress
import json
import os
import signal
import socket
import sys
import threading
import time

from agent.transport import Credentials, open_error, open_session
from tools import limits as L
from tools.acl import access_control, read_dictionary

CONNECT_RETRY_INIT_MS = 250  # ms, first wait before a router retries a link that failed
CONNECT_RETRY_MAX_MS = 1000  # ms, longest wait between its retries (zenoh's default: 4000)
MESH_LEASE_MS = 4000  # ms, lease a mesh router announces (zenoh: 10000): its links to other
# routers close this long after the last word, so a cut between hosts shows as a partition
# within ~4 s (robots behind it leave, then re-join once it is back) rather than racing the
# restore; its clients detect a dead router as fast (keep-alives every lease / 4 = 1 s)
# ms a mesh router's TCP socket to another host may hold unacknowledged data (TCP_USER_TIMEOUT)
# before the kernel aborts it, the lease's length: zenoh closes an expired TLS link by flushing
# it first, and with the far host cut off that flush waits for as long as TCP retransmits
# (minutes). Meanwhile this router keeps the dead transport, takes the far router's new link
# into it once the cut is over, and never re-declares its queryables and tokens to it: a robot
# joining over there gets no answer (seen in the mesh cut test, with the link up again)
LINK_UNACKED_MS = MESH_LEASE_MS
LINK_POLL_S = 0.5  # s, how often the router looks at its links to other routers (for its log)
# s a new link's line waits before it is published (stderr says it at once): the other side's
# subscribers (a recorder over there) are declared over the link only just after it is up
LINK_ANNOUNCE_DELAY_S = 1.0


def auth_settings(dictionary: str, run: str) -> dict[str, str]:
    """The router's JSON5 settings for usrpwd authentication and the ACL (raises AclError)."""
    acl = access_control(read_dictionary(dictionary), run)
    return {
        "transport/auth/usrpwd/dictionary_file": json.dumps(str(dictionary)),
        "access_control": json.dumps(acl),
    }


def mesh_settings(connect: list[str], listen: list[str] = ()) -> dict[str, str]:
    """A router of a mesh (it links to others, or listens on tls/ for them): a lease of
    MESH_LEASE_MS; with --connect, retry for ever, soon after a link failed (zenoh router
    defaults: infinite timeout, no exit on failure; the retry period is shortened)."""
    out = {"transport/link/tx/lease": str(MESH_LEASE_MS)} if connect or any(e.startswith("tls/") for e in listen) else {}
    if not connect:
        return out
    return {**out,
        "connect/timeout_ms": "-1",
        "connect/exit_on_failure": "false",
        "connect/retry": json.dumps({"period_init_ms": CONNECT_RETRY_INIT_MS,
                                     "period_max_ms": CONNECT_RETRY_MAX_MS, "period_increase_factor": 2}),
    }


def router_settings(args) -> dict[str, str]:
    """Every zenoh setting of `hunt router` beyond mode, endpoints and credentials, as one dict
    of zenoh config keys -> JSON5 text (raises AclError for a bad dictionary)."""
    from tools.tls import tls_settings

    out: dict[str, str] = {}
    if args.dictionary:
        out.update(auth_settings(args.dictionary, args.run))
    if getattr(args, "tls_cert", None):
        out.update(tls_settings(args.tls_ca, args.tls_cert, args.tls_key))
    out.update(mesh_settings(list(getattr(args, "connect", None) or []), list(getattr(args, "listen", None) or [])))
    return out


def _loopback(addr) -> bool:
    try:
        ip = ipaddress.ip_address(addr[0].split("%", 1)[0])
    except (ValueError, IndexError, AttributeError, TypeError):
        return False
    mapped = getattr(ip, "ipv4_mapped", None)  # ::ffff:127.0.0.1
    return (mapped or ip).is_loopback


class LinkSockets:
    """Bounds how long each of this process's connected TCP sockets to another host (zenoh
    opened them: accepted and connecting links; loopback ones and listeners are left alone) may
    hold unacknowledged data: TCP_USER_TIMEOUT of LINK_UNACKED_MS, set through a duplicate of
    the descriptor (zenoh has no setting for it). `poll()` looks at the sockets opened since
    the last look (a socket not yet connected then is looked at again next time)."""

    def __init__(self, unacked_ms: int = LINK_UNACKED_MS):
        self.unacked_ms = int(unacked_ms)
        self.seen: set[str] = set()  # socket inodes looked at
        self.bounded = 0  # sockets given the bound

    def poll(self) -> None:
        try:
            fds = os.listdir("/proc/self/fd")
        except OSError:  # not Linux: nothing to do
            return
        now = set()
        for name in fds:
            try:
                target = os.readlink(f"/proc/self/fd/{name}")
            except OSError:
                continue
            if not target.startswith("socket:"):
                continue
            now.add(target)
            if target in self.seen:
                continue
            verdict = self._bound(int(name))
            if verdict is None:
                now.discard(target)  # not connected yet: again next time
            elif verdict:
                self.bounded += 1
        self.seen = now  # a closed socket's inode may come back: look at it again

    def _bound(self, fd: int) -> bool | None:
        """True: bounded; False: not a link to another host; None: not connected (yet)."""
        try:
            dup = os.dup(fd)
        except OSError:  # closed meanwhile
            return False
        try:
            s = socket.socket(fileno=dup)
        except OSError:  # a socket Python cannot wrap: not one of zenoh's links
            os.close(dup)  # (or every poll would leak a descriptor)
            return False
        try:
            if s.type != socket.SOCK_STREAM or s.family not in (socket.AF_INET, socket.AF_INET6):
                return False
            try:
                far = s.getpeername()
            except OSError:  # a listener (its setting would pass to local clients) or not yet connected
                return None
            if _loopback(far):
                return False
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_USER_TIMEOUT, self.unacked_ms)
            return True
        except OSError:
            return False
        finally:
            s.close()


class LinkLog:
    """Prints each link to another router that comes up or goes (the mesh). With a run name
    (--run NAME, not '*') it also publishes the line on hunt/NAME/log/router, so the recordings
    say when the hosts were apart (a recorder on the far side hears it once the link is back
    only if it is this router's). A new link's line is published LINK_ANNOUNCE_DELAY_S after
    it was seen, so that it reaches the subscribers behind that link too."""

    def __init__(self, session, run: str | None = None, sockets: LinkSockets | None = None):
        self.session, self.known, self.seq = session, set(), 0
        self.sockets = sockets
        self.run = run if run and "*" not in run else None
        self._later: list[tuple[float, str, str]] = []  # (when, level, text) still to publish
        try:
            self.me = str(session.info.zid())
        except Exception:
            self.me = "?"

    def _say(self, level: str, text: str, delay_s: float = 0.0) -> None:
        print(f"[router] {text}", file=sys.stderr, flush=True)
        if self.run is None:
            return
        if delay_s > 0.0:
            self._later.append((time.monotonic() + delay_s, level, text))
        else:
            self._publish(level, text)

    def _publish(self, level: str, text: str) -> None:
        from agent import protocol as P

        self.seq += 1
        try:
            line = P.LogLine(level, f"router {self.me}", text)
            self.session.put(P.key_log(self.run, "router"), P.encode(line, self.seq, time.time_ns()))
        except Exception:  # a closing session: the line is on stderr
            pass

    def poll(self) -> None:
        if self.sockets is not None:
            self.sockets.poll()
        if self._later:
            t = time.monotonic()
            due = [x for x in self._later if x[0] <= t]
            self._later = [x for x in self._later if x[0] > t]
            for _, level, text in due:
                self._publish(level, text)
        try:
            now = {str(z) for z in self.session.info.routers_zid()}
        except Exception:  # a closing session
            return
        for z in sorted(now - self.known):
            self._say("info", f"linked to router {z}", LINK_ANNOUNCE_DELAY_S)
        for z in sorted(self.known - now):
            self._say("warning", f"lost the link to router {z} (retrying while it is away)")
        self.known = now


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

    def wait(self, stop: threading.Event, links: LinkLog | None = None) -> int | None:
        """Until the run is over (its status) or `stop` is set (None)."""
        t_start = time.monotonic()
        while not stop.is_set():
            self.changed.wait(0.5)
            self.changed.clear()
            if links is not None:
                links.poll()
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
    extra = router_settings(args)
    listen = list(args.listen)
    connect = list(getattr(args, "connect", None) or [])
    limits = not getattr(args, "no_limits", False)
    max_robots = getattr(args, "max_robots", None) or L.MAX_ROBOTS
    max_hz = getattr(args, "max_rate", None) or L.DEFAULT_MAX_HZ
    monitor = None
    if limits:
        extra.update(L.router_settings(max_robots, max_hz))
        monitor = L.CutMonitor(max_robots, max_hz)
        L.RateCutTap(monitor.rate_cut_seen)  # before zenoh starts logging
    # the router's own credentials are for its links to other routers (usrpwd is one-way: the
    # connecting side presents them); without --connect it presents none
    credentials: Credentials | None = getattr(args, "router_credentials", None) if connect else None
    try:
        session = open_session("router", listen=listen, connect=connect, credentials=credentials, extra=extra or None)
    except Exception as exc:  # zenoh raises ZError for a busy or malformed endpoint
        print(f"hunt: error: {open_error(exc, ', '.join(listen))}", file=sys.stderr)
        return 2
    scope = f"access control on (run {args.run!r})" if args.dictionary else "no access control"
    tls = ", mutual TLS on tls/ links" if getattr(args, "tls_cert", None) else ""
    mesh = f", linking to {', '.join(connect)}" if connect else ""
    bounds = (f"bounds: sizes for {max_robots} robots, {max_hz:g} Hz per robot key" if limits
              else "no size or rate bounds")
    print(f"[router] listening on {', '.join(listen)}, {scope}{tls}{mesh}, {bounds}", file=sys.stderr, flush=True)
    if monitor is not None:
        monitor.attach(session)
    linking = bool(mesh_settings(connect, listen))  # a router that links to other hosts
    links = LinkLog(session, args.run, LinkSockets() if linking else None)
    if getattr(args, "exit_after_run", False):
        status = RunWatch(session, args.run).wait(stop, links)
    else:
        status = None
        while not stop.wait(LINK_POLL_S):
            links.poll()
    if monitor is not None:
        monitor.close()
    session.close()
    return status or 0
