"""Access control of the router (zenoh `access_control` + usrpwd authentication).

The router authenticates every session against a dictionary file (one `user:password` per
line) and applies a default-deny ACL built here from the user names alone:

    user        may publish (put)                         may subscribe to / receive
    ----------  ----------------------------------------  ---------------------------------
    robot-<i>   robot/<i>/{actuate,estimate,stats}        robot/<i>/sense, world/clock,
                log/agent-<i>, log/agent                  liveliness of world/alive;
                liveliness token alive/robot/<i>          replies of world/join/<i> (query)
    robot       as robot-<i> for every id, and world/join/any (role-level: the robots of
                one scaled compose service share it, so they can impersonate each other)
    world       world/**, robot/*/sense, log/world;       robot/*/actuate, the
                the join queryable world/join/*, replies  liveliness of alive/robot/* and
                liveliness token world/alive              recorder/alive
    recorder    nothing but its token recorder/alive      every key and token of the run
    launcher    nothing                                   world/{truth,clock,stats,progress},
                                                          robot/*/estimate, recorder/alive
    router      everything of the run, both ways: another router of the mesh (its link carries
                what the clients behind it may send and receive; each router enforces the
                rules above on its own clients)

All keys are under hunt/<run>/ (`run` = "*": every run of one key chunk). Anything not
allowed is denied, in both directions (ingress: from the session into the router; egress:
from the router to the session). A declaration or query on a wider key than a rule names
(`**`, `hunt/**`) is denied: zenoh allows a message only if an allow rule's key expression
includes the message's key expression. docs/SECURITY.md has the reasoning and the tests.
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
import tempfile
from pathlib import Path

from agent.transport import ENV_PASSWORD, ENV_USER, Credentials

ROBOT_ROLE = "robot"
ROUTER_ROLE = "router"
FIXED_USERS = ("world", "recorder", "launcher", ROBOT_ROLE, ROUTER_ROLE)
# The common name of every router certificate `hunt credentials --router` makes (tools/tls.py).
# A router that connects to another authenticates with usrpwd, which is one-way: the router it
# reached proves nothing by it. Over TLS the reached router's certificate (signed by the run's
# CA, checked by the link) names it, so the ACL subject `router` also matches this name.
ROUTER_CERT_CN = "hunt-router"
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
_ROBOT_USER = re.compile(r"robot-(0|[1-9][0-9]{0,6})")
ROBOT_TOPICS_OUT = ("actuate", "estimate", "stats")  # actuate carries the radio broadcast

BOTH = ("ingress", "egress")
IN, OUT = ("ingress",), ("egress",)


class AclError(ValueError):
    """A dictionary file or user name the ACL cannot be built from; the text names it."""


def robot_user(robot: int) -> str:
    return f"robot-{robot}"


def user_role(user: str) -> tuple[str, int | None]:
    """'robot-3' -> ('robot', 3); 'robot' -> ('robot', None); 'world' -> ('world', None)."""
    if user in FIXED_USERS:
        return user, None
    m = _ROBOT_USER.fullmatch(user)
    if m is None:
        raise AclError(f"unknown user {user!r}: expected one of {', '.join(FIXED_USERS)} or robot-<id>")
    return ROBOT_ROLE, int(m.group(1))


def read_dictionary(path: str | Path) -> list[str]:
    """The user names of a usrpwd dictionary file (`user:password` per line), validated."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise AclError(f"cannot read the dictionary file {path}: {exc.strerror}") from None
    users = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise AclError(f"{path} line {n}: expected user:password")
        user_role(user)  # raises for an unknown name
        if user in users:
            raise AclError(f"{path} line {n}: user {user!r} appears twice")
        users.append(user)
    if not users:
        raise AclError(f"{path} holds no users")
    return users


def _rule(rule_id: str, flows, messages, keys) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": list(flows), "messages": list(messages),
            "key_exprs": list(keys)}


def _matching(p: str, who: str) -> dict:
    """Egress declarations of subscribers and queryables: a publisher of a client drops what
    no subscriber it knows of matches (write-side filtering), so the router must tell a
    publishing session that, e.g., the world subscribes to hunt/<run>/robot/*/actuate.
    Declarations carry key expressions only, never data."""
    return _rule(f"{who}-matching", OUT, ("declare_subscriber", "declare_queryable"), [f"{p}/**"])


def _robot_rules(p: str, rid: str, who: str) -> list[dict]:
    """Allow rules of one robot user; rid is its id or '*' (role-level)."""
    logs = [f"{p}/log/agent-{'$*' if rid == '*' else rid}", f"{p}/log/agent"]
    own_in = [f"{p}/robot/{rid}/sense", f"{p}/world/clock"]
    join = [f"{p}/world/join/*"] if rid == "*" else [f"{p}/world/join/{rid}"]
    return [
        _rule(f"{who}-put", IN, ("put",), [*(f"{p}/robot/{rid}/{t}" for t in ROBOT_TOPICS_OUT), *logs]),
        _rule(f"{who}-sub", IN, ("declare_subscriber",), own_in),
        _rule(f"{who}-recv", OUT, ("put",), own_in),
        # the id is in the key: robot-<i> may ask for <i> only; the role may ask for any id
        _rule(f"{who}-join", IN, ("query",), join),
        _rule(f"{who}-join-reply", OUT, ("reply",), join),
        _rule(f"{who}-token", IN, ("liveliness_token",), [f"{p}/alive/robot/{rid}"]),
        _rule(f"{who}-world-alive", IN, ("declare_liveliness_subscriber", "liveliness_query"), [f"{p}/world/alive"]),
        _rule(f"{who}-world-alive-recv", OUT, ("liveliness_token", "reply"), [f"{p}/world/alive"]),
        _matching(p, who),
    ]


def _world_rules(p: str) -> list[dict]:
    robot_in = [f"{p}/robot/*/actuate"]
    watch = [f"{p}/alive/robot/*", f"{p}/recorder/alive"]
    return [
        _rule("world-put", IN, ("put",), [f"{p}/world/**", f"{p}/robot/*/sense", f"{p}/log/world"]),
        _rule("world-sub", IN, ("declare_subscriber",), robot_in),
        _rule("world-recv", OUT, ("put",), robot_in),
        _rule("world-join", IN, ("declare_queryable", "reply"), [f"{p}/world/join/*"]),
        _rule("world-join-query", OUT, ("query",), [f"{p}/world/join/*"]),
        _rule("world-token", IN, ("liveliness_token",), [f"{p}/world/alive"]),
        _rule("world-watch", IN, ("declare_liveliness_subscriber", "liveliness_query"), watch),
        _rule("world-watch-recv", OUT, ("liveliness_token", "reply"), watch),
        _matching(p, "world"),
    ]


def _recorder_rules(p: str) -> list[dict]:
    return [
        _rule("recorder-sub", IN, ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"),
              [f"{p}/**"]),
        _rule("recorder-recv", OUT, ("put", "liveliness_token", "reply"), [f"{p}/**"]),
        _rule("recorder-token", IN, ("liveliness_token",), [f"{p}/recorder/alive"]),
    ]


def _launcher_rules(p: str) -> list[dict]:
    seen = [f"{p}/world/truth", f"{p}/world/clock", f"{p}/world/stats", f"{p}/world/progress",
            f"{p}/robot/*/estimate"]
    return [
        _rule("launcher-sub", IN, ("declare_subscriber",), seen),
        _rule("launcher-recv", OUT, ("put",), seen),
        _rule("launcher-recorder", IN, ("liveliness_query", "declare_liveliness_subscriber"), [f"{p}/recorder/alive"]),
        _rule("launcher-recorder-recv", OUT, ("liveliness_token", "reply"), [f"{p}/recorder/alive"]),
    ]


def _router_rules(p: str) -> list[dict]:
    """Another router of the mesh: every message of the run in both flows. The clients behind
    it are held by their own router's ACL (the same dictionary and rules on every router)."""
    return [_rule("router-all", BOTH, ALL_MESSAGES, [f"{p}/**"])]


def access_control(users, run: str = "*") -> dict:
    """The router's `access_control` JSON value for these users and run (default: any run)."""
    if not run or "/" in run or any(c in run for c in "?#$") or (run != "*" and "*" in run):
        raise AclError(f"run name {run!r} cannot scope the ACL (one key chunk, no wildcards)")
    p = f"hunt/{run}"
    rules, subjects, policies = [], [], []
    for user in users:
        role, rid = user_role(user)
        if role == ROBOT_ROLE:
            mine = _robot_rules(p, "*" if rid is None else str(rid), user)
        else:
            mine = {"world": _world_rules, "recorder": _recorder_rules, "launcher": _launcher_rules,
                    ROUTER_ROLE: _router_rules}[role](p)
        rules += mine
        subjects.append({"id": user, "usernames": [user]})
        who = [user]
        if role == ROUTER_ROLE:  # the router this one connected to: named by its certificate only
            subjects.append({"id": "router-tls", "cert_common_names": [ROUTER_CERT_CN]})
            who.append("router-tls")
        policies.append({"id": user, "rules": [r["id"] for r in mine], "subjects": who})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ---------------------------------------------------------------- credentials on disk


def new_password() -> str:
    """A random password: 32 url-safe characters (192 bits), never ':' or a newline."""
    return secrets.token_urlsafe(24)


def _write_private(path: Path, text: str, mode: int = 0o600) -> None:
    """Write `text` to a new file with `mode` (default readable by its owner only), set at
    creation, so it is never more open, even for an instant."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    os.fchmod(fd, mode)  # the umask may have removed bits of `mode`
    with os.fdopen(fd, "w") as f:
        f.write(text)


def dictionary_text(passwords: dict[str, str]) -> str:
    for user, password in passwords.items():
        user_role(user)
        if not password or any(c in password for c in ":\r\n"):
            raise AclError(f"the password of {user!r} is empty or holds ':' or a newline")
    return "".join(f"{u}:{p}\n" for u, p in passwords.items())


def credential_users(robots: int, per_robot: bool = True) -> list[str]:
    """world, recorder, launcher, the role-level robot user, router (for the links between
    routers of a mesh) and robot-0..robot-<N-1>."""
    return [*FIXED_USERS, *(robot_user(i) for i in range(robots if per_robot else 0))]


def write_credentials_dir(directory: str | Path, users: list[str], file_mode: int = 0o600) -> dict[str, Path]:
    """A new directory (mode 0700) with `users` (the router's dictionary) and one file per user
    holding its password (`hunt ... --user NAME --password-file DIR/NAME`), all `file_mode`
    (0600; compose: 0644, so a container's user, whatever its uid, can read the one secret
    mounted into it, while the 0700 directory keeps other users of the host out).
    Refuses a directory that exists. Returns {user or 'users': path}."""
    d = Path(directory)
    try:
        d.mkdir(mode=0o700, parents=False)
    except FileExistsError:
        raise AclError(f"{d} exists: choose a new directory (credentials are never overwritten)") from None
    except OSError as exc:
        raise AclError(f"cannot create {d}: {exc.strerror}") from None
    os.chmod(d, 0o700)  # mkdir's mode is masked by the umask
    passwords = {u: new_password() for u in users}
    paths = {"users": d / "users"}
    _write_private(paths["users"], dictionary_text(passwords), file_mode)
    for user, password in passwords.items():
        paths[user] = d / user
        _write_private(paths[user], password + "\n", file_mode)
    return paths


class RunCredentials:
    """The credentials `hunt up` makes for one run: a private temporary directory (0700) with
    the router's dictionary (0600), one random password per process, removed by `remove()`.
    Children get their user and password in the environment (never on a command line)."""

    def __init__(self, robots: int):
        """Users world, recorder, launcher and robot-0 .. robot-<robots - 1>."""
        self.dir = Path(tempfile.mkdtemp(prefix="hunt-auth-"))  # mode 0700
        self.passwords = {u: new_password() for u in credential_users(robots) if u not in (ROBOT_ROLE, ROUTER_ROLE)}
        self.dictionary = self.dir / "users"
        _write_private(self.dictionary, dictionary_text(self.passwords))

    def env(self, user: str) -> dict[str, str]:
        return {ENV_USER: user, ENV_PASSWORD: self.passwords[user]}

    def credentials(self, user: str) -> Credentials:
        return Credentials(user, self.passwords[user])

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
