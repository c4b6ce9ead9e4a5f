"""Several hosts through a mesh of routers (issue 16), on hosts made of network namespaces.

Each test makes two hosts (tests/netns.py: namespaces joined by a veth pair, 192.0.2.1 and
192.0.2.2 of TEST-NET-1) and removes them at the end, also on failure (the `hosts` fixture;
the processes end first: `procs` is set up after `hosts`, so torn down before it). Host A runs
a router, the world, a recorder and robots 0 and 1; host B its own router, linked to A's over
mutual TLS with the certificates of `hunt credentials --router`, and robots 2 and 3. Every
process connects to the router of its own host (tcp/127.0.0.1:7447 there).

* a lockstep run across the mesh equals `hunt sim` bit for bit (the recordings of a recorder
  on A and of one on B, through `hunt report`); meanwhile a robot's credentials on host B are
  used to attack the run (tests/compose_probe.py, as for compose) and the veth's traffic is
  captured: it holds no password and no truth, while a capture of host A's loopback in the same
  run (plain tcp) does hold the truth (the control: the capture sees payloads);
* routers with a certificate of another CA, without credentials or with a wrong password are
  refused by the router they link to, and a correct one is linked (the control).

Marked `integration` (run by `.ci/run` with `-m integration -n 0`): they need root and
iproute2; without them they skip, except with CI=true, where that is a failure.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from tests.netns import Hosts, namespaces_left, read_capture, unavailable_reason
from tests.runtime_helpers import Procs, no_traceback, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the quick pass (-m "not slow") leaves them out too

REPO = Path(__file__).resolve().parents[1]
LOCAL = "tcp/127.0.0.1:7447"  # every host's router, for the processes of that host
TLS_PORT = 7448  # the routers' tls/ listener for the other routers
UP_TIMEOUT_S = 30.0  # s wall, a router listening / linked, a recorder subscribed, a world waiting
RUN_TIMEOUT_S = 120.0  # s wall, a lockstep run of DURATION_S simulated with 4 robots (~20 s here)
EXIT_TIMEOUT_S = 20.0  # s wall, a process that should be ending
REFUSED_OBSERVE_S = 3.0  # s wall, bad routers retry (every <= 1 s) and must still not be linked
DURATION_S, SEED = 20.0, 3
ROBOTS_A, ROBOTS_B = (0, 1), (2, 3)
PROBE_S = 2.0  # s wall, how long each attacking probe publishes
PROBE_DURING_S = 30.0  # s wall, the probe beside the running robots: longer than start-up + the run
IGNORED_SUMMARY_KEYS = {"wall_s", "realtime_factor", "clock", "messages", "startup_s", "recording"}
TRUTH_MARKERS = (b"hunt.Truth", b"world/truth")  # in every truth message / its key declaration


@pytest.fixture
def hosts():
    why = unavailable_reason()
    if why is not None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"{why} (CI=true: the mesh tests must run)")
        pytest.skip(why)
    h = Hosts()
    try:
        yield h
    finally:
        h.close()
    assert not namespaces_left(h.a.name.rsplit("-", 1)[0]), "a namespace of the test is left"


@pytest.fixture
def mesh_procs(hosts, tmp_path):
    """The processes of a test, ended (by PID) before its hosts are removed."""
    group = Procs(tmp_path / "procs")
    try:
        yield group
    finally:
        group.close()


def credentials(d: Path, robots: int = 4) -> Path:
    r = subprocess.run([sys.executable, "-m", "tools", "credentials", str(d), "--robots", str(robots),
                        "--router", "a=192.0.2.1", "--router", "b=192.0.2.2"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return d


def router(procs: Procs, host, name: str, creds: Path | None, run: str, *, cert: str | None = None,
           connect: str | None = None, user_from: Path | None = None, dictionary: bool = True,
           cert_from: Path | None = None, listen_tls: bool = False, local: str = LOCAL):
    """`hunt router` in `host`: local tcp listener, optional tls listener and link; waits until it listens."""
    args = ["router", "--listen", local, "--run", run]
    if listen_tls:
        args += ["--listen", f"tls/{host.ip}:{TLS_PORT}"]
    if creds is not None and dictionary:
        args += ["--dictionary", creds / "users"]
    if cert is not None:
        mine = (cert_from or creds) / "tls"
        args += ["--tls-ca", creds / "tls" / "ca.pem", "--tls-cert", mine / f"{cert}.pem", "--tls-key", mine / f"{cert}.key"]
    if connect is not None:
        args += ["--connect", connect]
        if user_from is not None:
            args += ["--user", "router", "--password-file", user_from / "router"]
    p = procs.start(name, *args, prefix=host.exec)
    wait_for(lambda: "[router] listening on" in p.stderr() or p.poll() is not None, UP_TIMEOUT_S, f"{name} to listen")
    assert p.poll() is None, f"{name} ended: {p.stderr()}"
    return p


def linked(p) -> int:
    return p.stderr().count("[router] linked to router")


def hunt_in(procs: Procs, host, name: str, creds: Path, user: str, *args: str):
    return procs.start(name, *args, "--connect", LOCAL, "--user", user, "--password-file", creds / user,
                       prefix=host.exec)


def json_line(text: str) -> dict:
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    assert len(lines) == 1, f"expected one JSON line, got:\n{text}"
    return json.loads(lines[0])


def world_ticks_per_s(world) -> float:
    m = re.search(r"done: (\d+) ticks in ([0-9.]+) s wall", world.stderr())
    assert m, world.stderr()[-2000:]
    return int(m.group(1)) / float(m.group(2))


@pytest.fixture
def run_id():
    return f"mesh-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def test_lockstep_across_two_hosts_equals_hunt_sim_and_nothing_leaves_a_host_in_clear(hosts, mesh_procs, tmp_path, run_id):
    procs, run, a, b = mesh_procs, run_id, hosts.a, hosts.b
    creds = credentials(tmp_path / "creds")
    caps = {"veth": tmp_path / "veth.cap", "lo-a": tmp_path / "lo-a.cap"}
    cap_b = procs.start("capture-veth", "capture", b.iface, caps["veth"], prefix=b.exec, module="tests.netns")
    cap_a = procs.start("capture-lo-a", "capture", "lo", caps["lo-a"], prefix=a.exec, module="tests.netns")
    for c in (cap_a, cap_b):
        wait_for(lambda c=c: "capturing on" in c.stderr() or c.poll() is not None, UP_TIMEOUT_S, f"{c.name}")
        assert c.poll() is None, c.stderr()

    ra = router(procs, a, "router-a", creds, run, cert="a", listen_tls=True)
    rb = router(procs, b, "router-b", creds, run, cert="b", connect=f"tls/{a.ip}:{TLS_PORT}", user_from=creds)
    wait_for(lambda: linked(ra) and linked(rb), UP_TIMEOUT_S, "routers a and b to link")

    scen = ["hunt", "--duration", str(DURATION_S), "--seed", str(SEED)]
    recs = {h.name: (tmp_path / f"rec-{tag}.mcap") for h, tag in ((a, "a"), (b, "b"))}
    recorders = [hunt_in(procs, h, f"recorder-{tag}", creds, "recorder", "record", recs[h.name], *scen,
                         "--clock", "lockstep", "--run", run) for h, tag in ((a, "a"), (b, "b"))]
    for r in recorders:
        wait_for(lambda r=r: "recording run" in r.stderr() or r.poll() is not None, UP_TIMEOUT_S, r.name)
        assert r.poll() is None, r.stderr()
    world = hunt_in(procs, a, "world", creds, "world", "world", *scen, "--clock", "lockstep", "--run", run)
    wait_for(lambda: "waiting for 4 robot" in world.stderr() or world.poll() is not None, UP_TIMEOUT_S, "the world")

    # attacks from host B while the world waits (it publishes its clock and answers joins)
    probes = {}
    for user, extra in (("robot-2", ("--other", "0", "--join-other", "0")), ("robot", ())):
        p = procs.start(f"probe-{user}", "--connect", LOCAL, "--run", run, "--user", user, "--password-file",
                        creds / user, "--seconds", str(PROBE_S), *extra, prefix=b.exec, module="tests.compose_probe")
        assert p.wait(60.0) == 0, p.stderr()
        probes[user] = json_line(p.stdout())
    root = f"hunt/{run}"
    for user, r in probes.items():
        assert r["refused_without_credentials"] and r["refused_wrong_password"], (user, r)
        assert r["query_replies"] == 0, (user, r)
        assert r["tokens"] == [], (user, r["tokens"])  # a liveliness watch on ** sees no token
        assert r["spoofed_puts"] > 0
        # the positive control: the world's clock crossed the mesh to B; nothing else did
        assert set(r["received"]) == {f"{root}/world/clock"}, (user, r["received"])
    # robot-2 cannot ask to join as robot 0 or as any id; its own join key reaches the world
    assert probes["robot-2"]["join_other_replies"] == 0, probes["robot-2"]
    assert len(probes["robot-2"]["join_own_replies"]) == 1 and "malformed" in probes["robot-2"]["join_own_replies"][0]

    # and while it runs: robot-2's credentials beside agent 2 on B, where robot 3's sense arrives
    # too (agent 3 is on B): only robot 2's own sense and the clock may reach this session
    during = procs.start("probe-during", "--connect", LOCAL, "--run", run, "--user", "robot-2", "--password-file",
                         creds / "robot-2", "--seconds", str(PROBE_DURING_S), "--other", "3", prefix=b.exec,
                         module="tests.compose_probe")
    agents = [hunt_in(procs, h, f"agent-{i}", creds, f"robot-{i}", "agent", "--run", run)
              for h, ids in ((a, ROBOTS_A), (b, ROBOTS_B)) for i in ids]
    assert world.wait(RUN_TIMEOUT_S) == 0, world.stderr()[-3000:]
    for p in [*agents, *recorders]:
        assert p.wait(EXIT_TIMEOUT_S) == 0, f"{p.name}: {p.stderr()[-2000:]}"
    assert during.wait(PROBE_DURING_S + 30.0) == 0, during.stderr()
    seen = json_line(during.stdout())["received"]
    assert set(seen) == {f"{root}/world/clock", f"{root}/robot/2/sense"}, seen  # no robot 3 sense, no truth
    assert seen[f"{root}/robot/2/sense"] >= round(DURATION_S / 0.05) // 2, seen  # it listened through the run
    # the one message the world rejected: robot-2's malformed join on its own key (the control);
    # the spoofed truth, clock, stats and robot 0's actuate/radio/sense never reached it
    assert re.search(r"rejected 1, late 0 ", world.stderr()), world.stderr()[-1500:]
    for c in (cap_a, cap_b):
        c.signal(signal.SIGTERM)
        assert c.wait(EXIT_TIMEOUT_S) == 0, c.stderr()
    no_traceback(ra, rb, world, *agents, *recorders)
    print(f"\n[mesh] lockstep across the mesh: {world_ticks_per_s(world):.0f} ticks/s "
          f"({int(DURATION_S / 0.05)} ticks, robots {ROBOTS_A} on A, {ROBOTS_B} on B)")

    sim = procs.start("sim", "sim", *scen, "--json", "--trajectory", tmp_path / "sim.npz")
    reports = {tag: procs.start(f"report-{tag}", "report", recs[h.name], "--json", "--trajectory",
                                tmp_path / f"report-{tag}.npz") for h, tag in ((a, "a"), (b, "b"))}
    assert sim.wait(RUN_TIMEOUT_S) == 0, sim.stderr()
    want = json_line(sim.stdout())
    for tag, rep in reports.items():
        assert rep.wait(RUN_TIMEOUT_S) == 0, rep.stderr()
        got = json_line(rep.stdout())
        assert got["messages"]["rejected"] == 1 and got["messages"]["late"] == 0, (tag, got["messages"])
        assert {k: v for k, v in got.items() if k not in IGNORED_SUMMARY_KEYS} == {
            k: v for k, v in want.items() if k not in IGNORED_SUMMARY_KEYS}, f"recorder on {tag}"
        with np.load(tmp_path / f"report-{tag}.npz") as x, np.load(tmp_path / "sim.npz") as y:
            assert sorted(x.files) == sorted(y.files) == ["robots", "t", "target"]
            for k in x.files:
                assert x[k].dtype == y[k].dtype and x[k].tobytes() == y[k].tobytes(), f"{k} of recorder {tag}"

    frames = {k: read_capture(v) for k, v in caps.items()}
    blobs = {k: b"".join(f) for k, f in frames.items()}
    passwords = [(creds / u).read_text().strip().encode() for u in os.listdir(creds) if (creds / u).is_file() and u != "users"]
    assert len(frames["veth"]) > 1000, "the veth capture saw too little: did the run cross the link?"
    for marker in TRUTH_MARKERS:
        assert marker in blobs["lo-a"], f"control: host A's loopback (plain tcp) holds {marker!r}"
        assert marker not in blobs["veth"], f"{marker!r} crossed between the hosts in clear"
    for pw in passwords:
        assert pw not in blobs["veth"] and pw not in blobs["lo-a"], "a password crossed a link in clear"
    assert b"robot-2" not in blobs["veth"]  # user names too: the TLS link hides the whole session
    print(f"[mesh] captured {len(frames['veth'])} frames ({len(blobs['veth'])} bytes) on the veth: "
          f"no password, no truth; {len(frames['lo-a'])} frames on A's loopback")


def test_a_router_with_another_ca_without_credentials_or_a_wrong_password_is_refused(hosts, mesh_procs, tmp_path, run_id):
    procs, run, a, b = mesh_procs, run_id, hosts.a, hosts.b
    creds, other = credentials(tmp_path / "creds"), credentials(tmp_path / "other")
    to_a = f"tls/{a.ip}:{TLS_PORT}"
    ra = router(procs, a, "router-a", creds, run, cert="a", listen_tls=True)
    bad = [
        # the right router password and dictionary, trusts the run's CA (so A's certificate
        # passes), but shows a certificate of another CA: A's mutual TLS refuses it
        router(procs, b, "other-ca", creds, run, cert="b", cert_from=other, connect=to_a, user_from=creds,
               local="tcp/127.0.0.1:7501"),
        # a certificate of the run's CA, but no credentials (an open router: no dictionary)
        router(procs, b, "no-credentials", creds, run, cert="b", connect=to_a, dictionary=False,
               local="tcp/127.0.0.1:7502"),
        # the run's CA, the wrong password (another run's router password)
        router(procs, b, "wrong-password", creds, run, cert="b", connect=to_a, user_from=other,
               local="tcp/127.0.0.1:7503"),
    ]
    time.sleep(REFUSED_OBSERVE_S)
    good = router(procs, b, "router-b", creds, run, cert="b", connect=to_a, user_from=creds)
    wait_for(lambda: linked(good), UP_TIMEOUT_S, "the good router to link (the control)")
    time.sleep(1.0)
    for p in bad:
        assert linked(p) == 0 and p.poll() is None, f"{p.name}: {p.stderr()}"
    assert linked(ra) == 1, ra.stderr()
    no_traceback(ra, good, *bad)


CUT_AT_S = 4.0  # s wall after the world started: the veth goes down ...
CUT_FOR_S = 10.0  # ... for this long, then up again
REALTIME_DURATION_S = 32.0  # s simulated = wall (rate 1)
PARTITION_AGENT_ARGS = ("--world-timeout-s", "30", "--world-grace-s", "30")  # above the cut: ride it out
LEAVE_WINDOW_S = (CUT_AT_S, CUT_AT_S + CUT_FOR_S)  # the lease (4 s) ends the link within the cut, on both sides
REJOIN_AFTER_RESTORE_S = 20.0  # s, the link re-made (retry <= 1 s) and the tokens back: ~1.4 s
# measured alone; one CI run after the compose tests took more than 10 s (not understood)
KILL_TOL_S = 2.0  # s, from the SIGKILL of an agent to its leave (realtime: ROUTER_GRACE_S + a tick)


def _events(report: dict) -> dict[int, list[tuple[str, float]]]:
    out: dict[int, list[tuple[str, float]]] = {}
    for e in report["membership_events"]:
        out.setdefault(e["robot"], []).append((e["event"], e["t_s"]))
    return out


def test_a_cut_between_the_hosts_is_ridden_out_and_membership_says_what_happened(hosts, mesh_procs, tmp_path, run_id):
    """Realtime run; the veth is down for 10 s, then up; afterwards robot 3 (on B) is killed and
    robot 4 added on B. Robots 2 and 3 leave when the link's lease ends, come back when it is
    re-made (their agents wait: --world-grace-s), 3 leaves at its kill, 4 joins; every process
    but the killed one ends with status 0 and the recording holds it all, the routers' log
    lines included."""
    from tools import mcap_io as M

    procs, run, a, b = mesh_procs, run_id, hosts.a, hosts.b
    creds = credentials(tmp_path / "creds", robots=5)
    ra = router(procs, a, "router-a", creds, run, cert="a", listen_tls=True)
    rb = router(procs, b, "router-b", creds, run, cert="b", connect=f"tls/{a.ip}:{TLS_PORT}", user_from=creds)
    wait_for(lambda: linked(ra) and linked(rb), UP_TIMEOUT_S, "routers a and b to link")
    scen = ["hunt", "--duration", str(REALTIME_DURATION_S), "--seed", str(SEED)]
    rec_path = tmp_path / "rec.mcap"
    rec = hunt_in(procs, a, "recorder", creds, "recorder", "record", rec_path, *scen, "--clock", "realtime", "--run", run)
    wait_for(lambda: "recording run" in rec.stderr() or rec.poll() is not None, UP_TIMEOUT_S, "the recorder")
    world = hunt_in(procs, a, "world", creds, "world", "world", *scen, "--clock", "realtime", "--run", run)
    agents = {i: hunt_in(procs, h, f"agent-{i}", creds, f"robot-{i}", "agent", "--run", run,
                         *(PARTITION_AGENT_ARGS if h is b else ()))
              for h, ids in ((a, ROBOTS_A), (b, ROBOTS_B)) for i in ids}
    wait_for(lambda: "starting" in world.stderr() or world.poll() is not None, RUN_TIMEOUT_S, "the run to start")
    t0 = time.monotonic()
    time.sleep(CUT_AT_S)
    hosts.cut()
    try:
        time.sleep(CUT_FOR_S)
    finally:
        hosts.restore()
    t_restore = time.monotonic() - t0

    def tails() -> str:  # what each side saw
        return "\n".join(f"--- {p.name}:\n{p.stderr()[-800:]}" for p in (world, ra, rb, *(agents[i] for i in ROBOTS_B)))

    # both routers saw the link go within the cut. Router A (the listener, sending the world's
    # traffic into the cut) once kept its dead transport until after the restore (zenoh flushes an
    # expired TLS link first: LINK_UNACKED_MS in tools/router.py), took B's new link into it and
    # never re-declared the world's join queryable to B: agent 4 below went unanswered
    for r in (ra, rb):
        assert "lost the link to router" in r.stderr(), f"{r.name} did not see the cut within {CUT_FOR_S:g} s\n{tails()}"
    try:
        wait_for(lambda: all(f"robot {i} joined at" in world.stderr() for i in ROBOTS_B) or world.poll() is not None,
                 REJOIN_AFTER_RESTORE_S, "robots 2 and 3 back in the world")
        assert world.poll() is None, "the world's run ended before robots 2 and 3 were back"
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n{tails()}") from None
    agents[3].popen.kill()
    t_kill = time.monotonic() - t0
    agents[4] = hunt_in(procs, b, "agent-4", creds, "robot-4", "agent", "--run", run, *PARTITION_AGENT_ARGS)
    assert world.wait(RUN_TIMEOUT_S) == 0, world.stderr()[-3000:]
    for i, p in agents.items():
        try:  # with the routers' own words (agent 4's join is a query B -> A over the re-made link)
            status: int | str = p.wait(EXIT_TIMEOUT_S)
        except AssertionError as exc:
            status = str(exc)
        assert status == (-signal.SIGKILL if i == 3 else 0), (
            f"agent {i}: {status}\n{p.stderr()[-2000:]}\n--- router-a:\n{ra.stderr()[-1500:]}\n--- router-b:\n{rb.stderr()[-1500:]}")
    assert rec.wait(EXIT_TIMEOUT_S) == 0, rec.stderr()[-2000:]
    no_traceback(ra, rb, world, rec, *agents.values())
    for r in (ra, rb):
        assert "lost the link to router" in r.stderr() and linked(r) == 2, r.stderr()

    rep = procs.start("report", "report", rec_path, "--json")
    assert rep.wait(RUN_TIMEOUT_S) == 0, rep.stderr()
    report = json_line(rep.stdout())
    ev = _events(report)
    print(f"\n[mesh cut] restore at {t_restore:.1f} s, kill at {t_kill:.1f} s; membership {ev}; "
          f"messages {report['messages']}")
    assert {r: [e for e, _ in v] for r, v in ev.items()} == {
        0: ["join"], 1: ["join"], 2: ["join", "leave", "join"], 3: ["join", "leave", "join", "leave"], 4: ["join"]}
    for r in (2, 3):
        (_, t_join0), (_, t_leave), (_, t_back) = ev[r][:3]
        assert t_join0 == 0.0
        assert LEAVE_WINDOW_S[0] < t_leave < LEAVE_WINDOW_S[1], (r, t_leave)
        assert t_restore - 1.0 < t_back < t_restore + REJOIN_AFTER_RESTORE_S, (r, t_back)
    assert t_kill - 1.0 < ev[3][3][1] < t_kill + KILL_TOL_S, ev[3]
    assert ev[4][0][1] > t_kill - 1.0
    assert report["messages"]["rejected"] == 0 and report["messages"]["late"] > 0  # the outage: held, counted late

    with M.open_recording(rec_path) as recording:
        assert recording.end_metadata is not None  # a complete file, not a recovered one
        lines = [M.decode_message(m) for m in recording.messages([f"hunt/{run}/log/router", f"hunt/{run}/log/world"])]
    texts = [ln.text for ln in lines]
    assert any(t.startswith("lost the link to router") for t in texts), texts
    # after the cut both routers say the link is back: A's line is local to the recorder, B's
    # crosses the re-made link (published LINK_ANNOUNCE_DELAY_S late, once A's subscribers are
    # declared over it); the lines of the first link predate the recorder
    relinked = {ln.source for ln in lines if ln.text.startswith("linked to router")}
    assert len(relinked) == 2, texts
    assert sum("its liveliness token vanished" in t for t in texts) == 3, texts  # 2, 3 (the cut), 3 (the kill)


LINK_SOCKETS_PROBE = """
import json, socket, sys
from tools.router import LinkSockets
far_ip, unacked_ms = sys.argv[1], int(sys.argv[2])
def pair(ip):
    srv = socket.socket(); srv.bind((ip, 0)); srv.listen()
    c = socket.create_connection(srv.getsockname()); a, _ = srv.accept()
    return srv, c, a
far, near = pair(far_ip), pair("127.0.0.1")
pending = socket.socket()  # not connected: looked at again on the next poll
ls = LinkSockets(unacked_ms)
ls.poll()
opt = lambda s: s.getsockopt(socket.IPPROTO_TCP, socket.TCP_USER_TIMEOUT)
late = socket.create_connection(far[0].getsockname())  # opened after the first look
pending.connect(far[0].getsockname())
ls.poll()
print(json.dumps({"far": [opt(s) for s in far], "near": [opt(s) for s in near], "late": opt(late),
                  "pending": opt(pending), "bounded": ls.bounded}))
"""


def test_a_mesh_router_bounds_unacknowledged_data_on_its_links_to_other_hosts_only(hosts):
    """tools.router.LinkSockets on real sockets in host A: connected TCP sockets to another
    address (192.0.2.1 here, not loopback) get TCP_USER_TIMEOUT, listeners and loopback ones
    keep the kernel's default (0), a socket connected after a look is caught by the next."""
    unacked_ms = 1234
    out = subprocess.run([*hosts.a.exec, sys.executable, "-c", LINK_SOCKETS_PROBE, hosts.a.ip, str(unacked_ms)],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    # far and near: listener, connecting side, accepted side (`late` and `pending` wait in the
    # listener's queue, never accepted: no descriptor on that side)
    assert got["far"] == [0, unacked_ms, unacked_ms], got
    assert got["near"] == [0, 0, 0], got
    assert got["late"] == unacked_ms and got["pending"] == unacked_ms, got
    assert got["bounded"] == 2 + 2, got
