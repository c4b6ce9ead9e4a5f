"""Health probes of the compose services (run inside the image: `python3 /opt/hunt-docker/probe.py`).

  probe.py tcp HOST:PORT                      exit 0 if a TCP connection opens (the router)
  probe.py alive KEY [--connect EP]           exit 0 if the liveliness token KEY is visible
                                              through the router (the recorder: its token is
                                              declared once its subscriptions are in place)
  probe.py wait-gone KEY [--connect EP] [--timeout-s S]
                                              wait until the token KEY vanished (exit 0) or S
                                              seconds passed (exit 1)

Exit status 2 for a bad command line.
"""

from __future__ import annotations

import argparse
import socket
import sys
import time

DEFAULT_CONNECT = "tcp/router:7447"


def tcp(address: str) -> int:
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=2.0):
            return 0
    except (OSError, ValueError):
        return 1


def token_visible(session, key: str) -> bool:
    return any(reply.ok is not None for reply in session.liveliness().get(key, timeout=1.0))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="probe.py")
    sub = p.add_subparsers(dest="what", required=True)
    t = sub.add_parser("tcp")
    t.add_argument("address", metavar="HOST:PORT")
    for name in ("alive", "wait-gone"):
        q = sub.add_parser(name)
        q.add_argument("key")
        q.add_argument("--connect", default=DEFAULT_CONNECT)
        q.add_argument("--timeout-s", type=float, default=30.0)
    args = p.parse_args(argv)
    if args.what == "tcp":
        return tcp(args.address)

    import zenoh  # only for the token probes

    from agent.transport import open_session

    try:
        session = open_session("client", connect=[args.connect])
    except zenoh.ZError as exc:  # no router
        print(f"probe: cannot reach the router at {args.connect}: {exc}", file=sys.stderr)
        return 1
    try:
        if args.what == "alive":
            return 0 if token_visible(session, args.key) else 1
        t_end = time.monotonic() + args.timeout_s
        while time.monotonic() < t_end:
            if not token_visible(session, args.key):
                return 0
            time.sleep(0.2)
        return 1
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
