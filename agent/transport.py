"""Zenoh session settings shared by every process shell (agent, world, tools).

Clients use explicit tcp endpoints, multicast scouting and gossip off (docs/ARCHITECTURE.md):
a robot reaches the others only through the router, never by a peer link.

Credentials (usrpwd, docs/SECURITY.md) come from the environment, so that every shell gets
them without an argument of its own, and no password is ever on a command line:
    HUNT_ZENOH_USER           the user name
    HUNT_ZENOH_PASSWORD       its password, or
    HUNT_ZENOH_PASSWORD_FILE  a file holding it (first line; `hunt ... --password-file`)
No user: the session opens without credentials (a router with a dictionary refuses it).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import zenoh

ENV_USER = "HUNT_ZENOH_USER"
ENV_PASSWORD = "HUNT_ZENOH_PASSWORD"
ENV_PASSWORD_FILE = "HUNT_ZENOH_PASSWORD_FILE"
ENV_KEYS = (ENV_USER, ENV_PASSWORD, ENV_PASSWORD_FILE)


class CredentialsError(ValueError):
    """Credentials that cannot be used (a user without password, an unreadable file)."""


@dataclass(frozen=True)
class Credentials:
    user: str
    password: str = ""

    def __repr__(self) -> str:  # never print a password
        return f"Credentials(user={self.user!r}, password=***)"


def read_password_file(path: str | os.PathLike) -> str:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise CredentialsError(f"cannot read the password file {path}: {exc.strerror}") from None
    password = text.splitlines()[0].strip() if text.strip() else ""
    if not password:
        raise CredentialsError(f"the password file {path} is empty")
    return password


def credentials_from_env(env=None) -> Credentials | None:
    """Credentials of HUNT_ZENOH_USER and HUNT_ZENOH_PASSWORD(_FILE); None without a user."""
    env = os.environ if env is None else env
    user = env.get(ENV_USER, "")
    password, path = env.get(ENV_PASSWORD, ""), env.get(ENV_PASSWORD_FILE, "")
    if not user:
        if password or path:
            raise CredentialsError(f"{ENV_PASSWORD if password else ENV_PASSWORD_FILE} is set but {ENV_USER} is not")
        return None
    if not password:
        if not path:
            raise CredentialsError(f"user {user!r} has no password: set {ENV_PASSWORD} or {ENV_PASSWORD_FILE}")
        password = read_password_file(path)
    return Credentials(user, password)


def settings(mode: str, connect: list[str] | tuple[str, ...] = (), listen: list[str] | tuple[str, ...] = (),
             credentials: Credentials | None = None):
    """The JSON5 settings of a session: key -> JSON5 value text."""
    out = {
        "mode": json.dumps(mode),
        "scouting/multicast/enabled": "false",
        "scouting/gossip/enabled": "false",
        # zenoh's shared memory is on by default: a put above 3072 bytes between processes
        # of one host goes through a 16 MiB pool that each process maps, and watchdog threads,
        # on first use. A sense of 48 robots (47 packets of 64 bytes) is past that: every
        # process paid the set-up in ticks 1-3, ~3 ms of CPU each, and those ticks were late
        # for nearly every robot (issue 15). Messages of a few KB gain nothing from it.
        "transport/shared_memory/enabled": "false",
    }
    if connect:
        out["connect/endpoints"] = json.dumps(list(connect))
    if listen:
        out["listen/endpoints"] = json.dumps(list(listen))
    if credentials is not None:
        out["transport/auth/usrpwd/user"] = json.dumps(credentials.user)
        out["transport/auth/usrpwd/password"] = json.dumps(credentials.password)
    return out


FROM_ENV = "from the environment"  # open_session's default: credentials_from_env()


def open_session(mode: str, connect=(), listen=(), credentials: Credentials | None | str = FROM_ENV,
                 extra: dict[str, str] | None = None) -> zenoh.Session:
    """Open a zenoh session (only ever after the process has started: zenoh is not fork-safe).

    credentials: FROM_ENV (default) those of the environment, if any; None: none. `extra`:
    more JSON5 settings (key -> value text), e.g. the router's access control."""
    if credentials is FROM_ENV:
        credentials = credentials_from_env()
    cfg = zenoh.Config()
    for key, value in {**settings(mode, connect, listen, credentials), **(extra or {})}.items():
        cfg.insert_json5(key, value)
    return zenoh.open(cfg)


def open_error(exc: BaseException, endpoint: str, credentials: Credentials | None | str = FROM_ENV) -> str:
    """One line saying why a session on `endpoint` could not open, from zenoh's error (whose
    text names zenoh's own source files): for a listener "address in use"; for a client that
    no router answered, or that a router refused (zenoh does not tell the two apart)."""
    text = str(exc)
    if "Address already in use" in text or "os error 98" in text:
        return f"cannot listen on {endpoint}: address in use"
    if "Can not create a new TCP listener" in text or "cannot assign requested address" in text.lower():
        return f"cannot listen on {endpoint}: {text.split(' at /')[0].split(': [')[0]}"
    if "Unable to connect" in text:
        if credentials is FROM_ENV:
            try:
                credentials = credentials_from_env()
            except CredentialsError:
                credentials = None
        who = (f"or it refused user {credentials.user!r} (wrong password?)" if credentials is not None
               else "or it requires credentials (--user, --password-file)")
        return f"cannot reach the router at {endpoint}: no router listens there, {who}"
    return f"cannot open a zenoh session on {endpoint}: {text.split(' at /')[0]}"


def payload_bytes(sample) -> bytes:
    return sample.payload.to_bytes()


def has_router(session) -> bool:
    """True while `session` (a client) is connected to a router. A liveliness token that
    vanishes while this is False went with the lost router, not with its owner: zenoh
    reconnects (about 1-3 s after a router restart) and re-declares tokens and subscribers."""
    try:
        return any(True for _ in session.info.routers_zid())
    except Exception:  # a closed session: no router
        return False


def drain(sub, on_sample, most: int | None = None) -> int:
    """Hand what a channel subscriber (zenoh.handlers.FifoChannel / RingChannel) holds to
    `on_sample`, at most `most` samples (None: until it is empty); 0 once it is undeclared.
    For processes that only collect: one thread drains every few ms instead of a Python
    thread woken per message (issue 15). Returns the samples handed on."""
    n = 0
    while most is None or n < most:
        try:
            sample = sub.try_recv()
        except zenoh.ZError:  # undeclared while closing
            break
        if sample is None:
            break
        on_sample(sample)
        n += 1
    return n
