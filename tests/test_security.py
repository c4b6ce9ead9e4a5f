"""Access control against a real router (issue 6, docs/SECURITY.md).

Every test starts `hunt router --dictionary FILE --run RUN` as its own process on a free
127.0.0.1 port and opens real zenoh sessions with the credentials of tools/acl.py users.
"Does not arrive" is always measured next to a positive control in the same window (the
same publisher reaches an allowed subscriber, the same subscriber gets its allowed keys),
so a silent network cannot pass a test. Publishers and subscribers are separate sessions:
a session delivers its own puts to its own subscribers without the router.
"""

from __future__ import annotations

import json
import os
import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import pytest
import zenoh

from agent import protocol as P
from agent.transport import Credentials, open_session
from tests.runtime_helpers import loopback_endpoint, no_traceback, wait_for
from tools.acl import (
    AclError,
    RunCredentials,
    access_control,
    credential_users,
    read_dictionary,
    user_role,
    write_credentials_dir,
)

BLOCK = zenoh.CongestionControl.BLOCK
ROBOTS = 3  # robot-0 .. robot-2
DELIVERY_S = 1.5  # s wall: after the last put, until every allowed sample arrived
MATCH_S = 0.5  # s wall: after declaring, for declarations to reach the router
QUERY_TIMEOUT_S = 1.5  # s
UP_TIMEOUT_S = 120.0  # s wall, a 5 s lockstep `hunt up`
IGNORED = {"wall_s", "realtime_factor", "clock", "messages", "startup_s", "recording"}


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture
def run_name():
    return f"sec-{os.getpid()}-{uuid.uuid4().hex[:6]}"


@pytest.fixture
def creds(tmp_path) -> dict[str, Path]:
    return write_credentials_dir(tmp_path / "creds", credential_users(ROBOTS))


@pytest.fixture
def endpoint(procs, creds, run_name) -> str:
    ep = loopback_endpoint()
    proc = procs.start("router", "router", "--listen", ep, "--dictionary", str(creds["users"]), "--run", run_name,
                        "--no-limits")  # these tests count bursts faster than any robot sends; bounds: test_flood_bounds
    from tools.launcher import wait_listening

    assert wait_listening(ep, 15.0, proc.popen), proc.stderr()
    return ep


class Sessions:
    def __init__(self, endpoint: str, creds: dict[str, Path]):
        self.endpoint, self.creds, self.items = endpoint, creds, []

    def __call__(self, user: str, mode: str = "client", **kw) -> zenoh.Session:
        password = self.creds[user].read_text().strip()
        s = open_session(mode, connect=[self.endpoint], credentials=Credentials(user, password), **kw)
        self.items.append(s)
        return s

    def close(self):
        for s in self.items:
            s.close()


@pytest.fixture
def sessions(endpoint, creds):
    group = Sessions(endpoint, creds)
    yield group
    group.close()


class Inbox:
    """Counts of samples per (name, key) from any number of subscribers."""

    def __init__(self):
        self.lock = threading.Lock()
        self.got: Counter = Counter()
        self.payloads: dict[str, list[bytes]] = {}

    def cb(self, name: str):
        def on(sample):
            with self.lock:
                self.got[(name, str(sample.key_expr))] += 1
                self.payloads.setdefault(name, []).append(sample.payload.to_bytes() if sample.payload else b"")
        return on

    def keys(self, name: str) -> set[str]:
        with self.lock:
            return {k for (n, k) in self.got if n == name}

    def count(self, name: str, key: str) -> int:
        with self.lock:
            return self.got[(name, key)]


def k(run: str, tail: str) -> str:
    return f"hunt/{run}/{tail}"


def join_queryable(world: zenoh.Session, run: str, answer: bytes) -> list[str]:
    """A stand-in for the world's join queryable on world/join/*: answers `answer` on the
    asked key; returns the list of the keys it was asked on (filled as queries arrive)."""
    queries: list[str] = []

    def on_query(query):
        queries.append(str(query.key_expr))
        query.reply(query.key_expr, answer)

    world.declare_queryable(k(run, "world/join/*"), on_query)
    return queries


# ------------------------------------------------------------------ the ACL as data


def test_acl_is_default_deny_and_names_only_known_users():
    acl = access_control(["world", "robot-3", "robot"], "r1")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    robot3 = {key for r in acl["rules"] if r["id"].startswith("robot-3-") for key in r["key_exprs"]}
    assert "hunt/r1/robot/3/actuate" in robot3 and "hunt/r1/alive/robot/3" in robot3
    assert not any("truth" in key for key in robot3)
    assert user_role("robot-12") == ("robot", 12) and user_role("world") == ("world", None)
    for bad in ("admin", "robot-", "robot-01", "robot-x", "Robot-1"):
        with pytest.raises(AclError, match="unknown user"):
            user_role(bad)
    for bad_run in ("a/b", "a*", "**", "", "x$*"):
        with pytest.raises(AclError):
            access_control(["world"], bad_run)


def test_dictionary_and_credential_files_are_private(tmp_path):
    paths = write_credentials_dir(tmp_path / "c", credential_users(2))
    assert (os.stat(tmp_path / "c").st_mode & 0o777) == 0o700
    assert all((os.stat(p).st_mode & 0o777) == 0o600 for p in paths.values())
    assert read_dictionary(paths["users"]) == ["world", "recorder", "launcher", "robot", "router", "robot-0", "robot-1"]
    with pytest.raises(AclError, match="exists"):
        write_credentials_dir(tmp_path / "c", ["world"])
    bad = tmp_path / "bad"
    for text, what in (("world\n", "user:password"), ("admin:x\n", "unknown user"),
                       ("world:a\nworld:b\n", "twice"), ("\n", "no users")):
        bad.write_text(text)
        with pytest.raises(AclError, match=what):
            read_dictionary(bad)
    run = RunCredentials(2)
    try:
        assert (os.stat(run.dir).st_mode & 0o777) == 0o700
        assert (os.stat(run.dictionary).st_mode & 0o777) == 0o600
        assert "robot" not in run.passwords and len(set(run.passwords.values())) == len(run.passwords)
        assert "***" in repr(run.credentials("world")) and run.passwords["world"] not in repr(run.credentials("world"))
    finally:
        run.remove()
    assert not run.dir.exists()


# ------------------------------------------------------------------ authentication


def test_no_credentials_and_a_wrong_password_are_refused_at_session_open(endpoint, creds, sessions):
    good = creds["robot-1"].read_text().strip()
    for credentials in (None, Credentials("robot-1", good + "x"), Credentials("robot-1", creds["robot-2"].read_text().strip()),
                        Credentials("intruder", "secret")):
        with pytest.raises(zenoh.ZError):  # the router closes the transport: open fails
            open_session("client", connect=[endpoint], credentials=credentials).close()
    sessions("robot-1")  # control: the right password opens


def test_agent_and_world_with_bad_credentials_exit_with_a_clear_error(procs, endpoint, creds, run_name, tmp_path):
    wrong = tmp_path / "wrong"
    wrong.write_text("not-the-password\n")
    agent = procs.start("agent", "agent", "--connect", endpoint, "--run", run_name, "--id", "1",
                        "--user", "robot-1", "--password-file", str(wrong))
    world = procs.start("world", "world", "hunt", "--connect", endpoint, "--run", run_name)  # no credentials
    assert agent.wait(20.0) == 3 and "cannot reach the router" in agent.stderr()
    assert world.wait(20.0) == 4 and "cannot reach the router" in world.stderr()
    no_traceback(agent, world)
    usage = procs.start("agent-usage", "agent", "--connect", endpoint, "--user", "robot-1")
    assert usage.wait(20.0) == 2 and "has no password" in usage.stderr()


# ------------------------------------------------------------------ truth stays with world/recorder


def test_a_robot_receives_no_truth_and_no_other_robots_sense(sessions, run_name):
    world, recorder, robot = sessions("world"), sessions("recorder"), sessions("robot-1")
    inbox = Inbox()
    for name, key in (("all", "**"), ("hunt", "hunt/**"), ("run", k(run_name, "**")),
                      ("truth", k(run_name, "world/truth")), ("senses", k(run_name, "robot/*/sense")),
                      ("own", k(run_name, "robot/1/sense")), ("clock", k(run_name, "world/clock"))):
        robot.declare_subscriber(key, inbox.cb(name))
    robot.liveliness().declare_subscriber("**", inbox.cb("tokens"), history=True)
    recorder.declare_subscriber(k(run_name, "**"), inbox.cb("recorder"))
    token = world.liveliness().declare_token(k(run_name, "world/alive"))
    other_token = sessions("robot-2").liveliness().declare_token(k(run_name, "alive/robot/2"))
    time.sleep(MATCH_S)
    pubs = {t: world.declare_publisher(k(run_name, t), congestion_control=BLOCK)
            for t in ("world/truth", "world/stats", "robot/1/sense", "robot/2/sense", "world/clock")}
    for _ in range(20):
        for pub in pubs.values():
            pub.put(b"x")
    time.sleep(DELIVERY_S)
    # positive controls: the recorder saw all of it, the robot its own sense and the clock
    for t in pubs:
        assert inbox.count("recorder", k(run_name, t)) == 20, t
    assert inbox.count("own", k(run_name, "robot/1/sense")) == 20
    assert inbox.count("clock", k(run_name, "world/clock")) == 20
    allowed = {k(run_name, "robot/1/sense"), k(run_name, "world/clock")}
    for name in ("all", "hunt", "run", "senses"):
        assert inbox.keys(name) <= allowed, (name, inbox.keys(name))
    assert inbox.keys("truth") == set()
    assert inbox.keys("tokens") == set(), "a robot saw liveliness tokens beyond world/alive"
    token.undeclare()
    other_token.undeclare()


def test_a_robot_query_on_wide_keys_gets_no_replies(sessions, run_name):
    world = sessions("world")
    queries = join_queryable(world, run_name, b"join-reply")
    world.declare_queryable(k(run_name, "world/**"), lambda q: q.reply(k(run_name, "world/truth"), b"truth"))
    token = world.liveliness().declare_token(k(run_name, "world/alive"))
    robot = sessions("robot-1")
    hijacker = sessions("robot-2")  # a robot may not answer the join either
    hijacker.declare_queryable(k(run_name, "world/join/*"), lambda q: q.reply(q.key_expr, b"hijack"))
    hijacker.declare_queryable(k(run_name, "**"), lambda q: q.reply(k(run_name, "world/join/1"), b"hijack"))
    time.sleep(MATCH_S)
    for key in ("**", "hunt/**", k(run_name, "**"), k(run_name, "world/*"), k(run_name, "world/truth"),
                k(run_name, "world/join"), k(run_name, "world/join/*")):
        replies = list(robot.get(key, timeout=QUERY_TIMEOUT_S))
        assert replies == [], (key, [r.ok.payload.to_bytes() if r.ok else r.err for r in replies])
    # control: the join query for its own id is answered, by the world only
    replies = [r.ok.payload.to_bytes() for r in robot.get(k(run_name, "world/join/1"), timeout=QUERY_TIMEOUT_S) if r.ok]
    assert replies == [b"join-reply"], replies
    assert queries == [k(run_name, "world/join/1")]
    # liveliness: only world/alive is visible to a robot
    tokens = {str(r.ok.key_expr) for r in robot.liveliness().get("**", timeout=QUERY_TIMEOUT_S) if r.ok}
    assert tokens == set()
    tokens = {str(r.ok.key_expr) for r in robot.liveliness().get(k(run_name, "world/alive"), timeout=QUERY_TIMEOUT_S) if r.ok}
    assert tokens == {k(run_name, "world/alive")}
    # the router's admin space is not readable: only the robot's own session answers @/**
    router_zid = str(next(iter(robot.info.routers_zid())))
    admin = [str(r.ok.key_expr) for r in robot.get("@/**", timeout=QUERY_TIMEOUT_S) if r.ok]
    assert not [a for a in admin if router_zid in a.split("/")[1]], admin
    token.undeclare()


# ------------------------------------------------------------------ no publishing beyond its own keys


def test_a_robot_cannot_publish_for_another_robot_or_the_world(sessions, run_name):
    world, recorder, launcher = sessions("world"), sessions("recorder"), sessions("launcher")
    attacker = sessions("robot-1")
    inbox = Inbox()
    world.declare_subscriber(k(run_name, "robot/*/actuate"), inbox.cb("world"))
    world.liveliness().declare_subscriber(k(run_name, "alive/robot/*"), inbox.cb("world-tokens"), history=True)
    recorder.declare_subscriber(k(run_name, "**"), inbox.cb("recorder"))
    launcher.declare_subscriber(k(run_name, "world/truth"), inbox.cb("launcher"))
    sessions("robot-2").declare_subscriber(k(run_name, "robot/2/sense"), inbox.cb("robot-2"))
    sessions("robot-2").declare_subscriber(k(run_name, "world/clock"), inbox.cb("robot-2"))
    time.sleep(MATCH_S)
    # robot/<i>/radio: retired, the broadcast travels in the actuate message (issue 15)
    forbidden = ["robot/2/actuate", "robot/1/radio", "robot/2/radio", "robot/2/estimate", "robot/2/stats", "robot/0/actuate",
                 "robot/1/sense", "robot/2/sense", "world/clock", "world/truth", "world/stats", "world/join/1",
                 "log/world", "log/agent-2", "alive/robot/1", "recorder/alive"]
    own = ["robot/1/actuate", "robot/1/estimate", "robot/1/stats", "log/agent-1"]
    pubs = {t: attacker.declare_publisher(k(run_name, t), congestion_control=BLOCK) for t in forbidden + own}
    for _ in range(10):
        for t, pub in pubs.items():
            pub.put(P.encode(P.Actuate(robot=2, k=0, u=(1.0, 1.0))))
            attacker.put(k(run_name, t), b"plain-put")
            attacker.delete(k(run_name, t))
    tokens = [attacker.liveliness().declare_token(k(run_name, t)) for t in ("alive/robot/2", "alive/robot/0", "world/alive")]
    own_token = attacker.liveliness().declare_token(k(run_name, "alive/robot/1"))
    time.sleep(DELIVERY_S)
    # positive control: its own keys arrive (20 puts each; a robot may not delete, even its own)
    for t in own:
        assert inbox.count("recorder", k(run_name, t)) == 20, t
    assert inbox.count("world", k(run_name, "robot/1/actuate")) == 20
    assert inbox.keys("world") == {k(run_name, "robot/1/actuate")}
    assert inbox.keys("recorder") == {k(run_name, t) for t in own}, inbox.keys("recorder")
    assert inbox.keys("world-tokens") == {k(run_name, "alive/robot/1")}
    assert inbox.keys("launcher") == set() and inbox.keys("robot-2") == set()
    for t in tokens + [own_token]:
        t.undeclare()


@pytest.mark.slow
def test_a_peer_mode_session_cannot_route_around_the_router(sessions, run_name, endpoint):
    world, recorder = sessions("world"), sessions("recorder")
    inbox = Inbox()
    world.declare_subscriber(k(run_name, "robot/*/actuate"), inbox.cb("world"))
    recorder.declare_subscriber(k(run_name, "**"), inbox.cb("recorder"))
    # gossip and multicast on, listening: everything a peer does to find others
    peer = sessions("robot-1", mode="peer", listen=[loopback_endpoint()],
                    extra={"scouting/multicast/enabled": "true", "scouting/gossip/enabled": "true"})
    for key in ("**", k(run_name, "world/truth"), k(run_name, "robot/*/sense")):
        peer.declare_subscriber(key, inbox.cb("peer"))
    time.sleep(MATCH_S + 1.0)  # gossip and multicast have had time to find someone
    pub_truth = world.declare_publisher(k(run_name, "world/truth"), congestion_control=BLOCK)
    pub_sense = world.declare_publisher(k(run_name, "robot/2/sense"), congestion_control=BLOCK)
    for _ in range(10):
        pub_truth.put(b"t")
        pub_sense.put(b"s")
        peer.put(k(run_name, "robot/2/actuate"), b"spoof")
        peer.put(k(run_name, "robot/1/actuate"), b"own")
    time.sleep(DELIVERY_S)
    routers = {str(z) for z in peer.info.routers_zid()}
    assert len(routers) == 1 and list(peer.info.peers_zid()) == [], "the peer found a link beside the router"
    assert list(world.info.peers_zid()) == []
    assert inbox.count("recorder", k(run_name, "world/truth")) == 10  # control
    assert inbox.keys("peer") <= {k(run_name, "robot/2/actuate"), k(run_name, "robot/1/actuate")}  # own puts, locally
    assert inbox.keys("world") == {k(run_name, "robot/1/actuate")}
    assert inbox.count("world", k(run_name, "robot/1/actuate")) == 10


def test_the_pitfall_a_direct_peer_link_bypasses_the_router_acl(run_name):
    """Why the world and the robots are clients: a world in peer mode that listens lets a
    robot that learns its address connect to it directly, and that link has no ACL."""
    world_ep = loopback_endpoint()
    world = open_session("peer", listen=[world_ep], credentials=None)
    intruder = open_session("peer", connect=[world_ep], credentials=None)
    try:
        got = []
        intruder.declare_subscriber(k(run_name, "world/truth"), lambda s: got.append(s))
        time.sleep(MATCH_S)
        pub = world.declare_publisher(k(run_name, "world/truth"), congestion_control=BLOCK)
        wait_for(lambda: pub.put(b"t") or got, 5.0, "truth over the direct peer link")
    finally:
        intruder.close()
        world.close()


def test_the_pitfall_a_deny_list_lets_a_wide_query_through(tmp_path, run_name):
    """Why the ACL is default-deny: with default "allow" and a rule denying put, subscribe and
    query on world/truth, a robot's query on hunt/** still reaches a world/** queryable and
    gets the truth back (only a deny of `reply` too would stop it). Our router denies by
    default, see test_a_robot_query_on_wide_keys_gets_no_replies. (The router here is an
    in-process session: `hunt router` has no option for a deny-list ACL.)"""
    users = tmp_path / "users"
    users.write_text("world:w-secret\nrobot-1:r-secret\n")
    truth = k(run_name, "world/truth")
    acl = {"enabled": True, "default_permission": "allow",
           "rules": [{"id": "deny-truth", "permission": "deny", "flows": ["ingress", "egress"],
                      "messages": ["put", "declare_subscriber", "query"], "key_exprs": [truth]}],
           "subjects": [{"id": "robots", "usernames": ["robot-1"]}],
           "policies": [{"rules": ["deny-truth"], "subjects": ["robots"]}]}
    ep = loopback_endpoint()
    router = open_session("router", listen=[ep], credentials=None, extra={
        "transport/auth/usrpwd/dictionary_file": json.dumps(str(users)), "access_control": json.dumps(acl)})
    world = open_session("client", connect=[ep], credentials=Credentials("world", "w-secret"))
    robot = open_session("client", connect=[ep], credentials=Credentials("robot-1", "r-secret"))
    try:
        world.declare_queryable(k(run_name, "world/**"), lambda q: q.reply(truth, b"TRUTH"))
        time.sleep(MATCH_S)
        direct = [r.ok.payload.to_bytes() for r in robot.get(truth, timeout=QUERY_TIMEOUT_S) if r.ok]
        wide = [r.ok.payload.to_bytes() for r in robot.get("hunt/**", timeout=QUERY_TIMEOUT_S) if r.ok]
        assert direct == [] and wide == [b"TRUTH"]
    finally:
        for s in (robot, world, router):
            s.close()


# ------------------------------------------------------------------ hunt up with auth on


@pytest.mark.slow
def test_hunt_up_with_access_control_equals_hunt_sim_and_leaves_no_credentials(procs, run_name, tmp_path,
                                                                             monkeypatch):
    common = ["hunt", "--robots", "4", "--duration", "5", "--json"]
    private_tmp = tmp_path / "tmp"
    private_tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(private_tmp))  # where hunt up makes its credentials directory
    up = procs.start("up", "up", *common, "--no-record", "--run", run_name)
    plain = procs.start("up-no-auth", "up", *common, "--no-record", "--no-auth", "--run", run_name + "-plain")
    assert up.wait(UP_TIMEOUT_S) == 0, up.stderr()[-3000:]
    assert plain.wait(UP_TIMEOUT_S) == 0, plain.stderr()[-3000:]
    sim = procs.start("sim", "sim", *common)
    assert sim.wait(UP_TIMEOUT_S) == 0, sim.stderr()[-3000:]
    no_traceback(up, plain, sim)
    assert "access control on" in up.stderr() and "access control on (run" in up.stderr()
    assert "no access control" in plain.stderr()
    a, b, c = (json.loads(p.stdout().strip().splitlines()[-1]) for p in (up, plain, sim))
    strip = lambda d: {key: v for key, v in d.items() if key not in IGNORED}  # noqa: E731
    assert strip(a) == strip(c) and strip(b) == strip(c)
    assert a["messages"]["rejected"] == 0 and a["messages"]["late"] == 0
    assert list(private_tmp.iterdir()) == [], "hunt up left its credentials directory behind"


def test_a_robot_cannot_ask_to_join_as_another_robot(sessions, run_name):
    """The id a robot asks for is in the join key, so the router's ACL decides: robot-1 may
    query world/join/1 only, not world/join/2 nor world/join/any (it cannot reserve another
    robot's id, nor be handed one); the role-level user of a scaled service may ask for any."""
    world = sessions("world")
    queries = join_queryable(world, run_name, b"ok")
    robot1, role = sessions("robot-1"), sessions("robot")
    time.sleep(MATCH_S)
    for key in ("world/join/2", "world/join/0", "world/join/any", "world/join/10"):
        assert list(robot1.get(k(run_name, key), timeout=QUERY_TIMEOUT_S)) == [], key
    assert queries == [], "a query for another id reached the world"
    assert [r.ok.payload.to_bytes() for r in robot1.get(k(run_name, "world/join/1"), timeout=QUERY_TIMEOUT_S)
            if r.ok] == [b"ok"]
    for key in ("world/join/2", "world/join/any"):
        assert [r.ok.payload.to_bytes() for r in role.get(k(run_name, key), timeout=QUERY_TIMEOUT_S) if r.ok] == [b"ok"]
    assert queries == [k(run_name, t) for t in ("world/join/1", "world/join/2", "world/join/any")]
