"""`hunt router`: a zenoh router as a Python session in router mode (no zenohd, no Docker).

With `--dictionary FILE` it authenticates every session (usrpwd: one `user:password` per line)
and applies the default-deny access control of tools/acl.py, built from the file's user
names and `--run`; without it, anyone who reaches the endpoint may do anything.
"""

from __future__ import annotations

import json
import signal
import sys
import threading

from agent.transport import open_session
from tools.acl import access_control, read_dictionary


def auth_settings(dictionary: str, run: str) -> dict[str, str]:
    """The router's JSON5 settings for usrpwd authentication and the ACL (raises AclError)."""
    acl = access_control(read_dictionary(dictionary), run)
    return {
        "transport/auth/usrpwd/dictionary_file": json.dumps(str(dictionary)),
        "access_control": json.dumps(acl),
    }


def main(args) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    extra = auth_settings(args.dictionary, args.run) if args.dictionary else None
    try:
        # a router never presents credentials of its own: it does not connect anywhere
        session = open_session("router", listen=[args.listen], credentials=None, extra=extra)
    except Exception as exc:  # zenoh raises ZError for a busy or malformed endpoint
        print(f"hunt: error: cannot listen on {args.listen}: {exc}", file=sys.stderr)
        return 2
    scope = f"access control on (run {args.run!r})" if args.dictionary else "no access control"
    print(f"[router] listening on {args.listen}, {scope}", file=sys.stderr, flush=True)
    stop.wait()
    session.close()
    return 0
