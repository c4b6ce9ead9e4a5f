"""Probes of the compose services' entrypoint (run inside the image: `python3 /opt/hunt-docker/probe.py`).

  probe.py tcp HOST:PORT                      exit 0 if a TCP connection opens (the router;
                                              the entrypoint uses bash's /dev/tcp when it can)
  probe.py wait-alive KEY [--connect EP] [--timeout-s S]
                                              wait until the liveliness token KEY is visible
                                              through the router (exit 0) or S seconds passed
                                              (exit 1): the world waits for the recorder's token
                                              (declared once it has subscribed), the recorder
                                              for its own (then it is ready)

One session for the whole wait, credentials from the environment (HUNT_ZENOH_USER,
HUNT_ZENOH_PASSWORD_FILE). Exit status 2 for a bad command line.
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
    q = sub.add_parser("wait-alive")
    q.add_argument("key")
    q.add_argument("--connect", default=DEFAULT_CONNECT)
    q.add_argument("--timeout-s", type=float, default=30.0)
    args = p.parse_args(argv)
    if args.what == "tcp":
        return tcp(args.address)

    import zenoh  # only for the token probe

    from agent.transport import open_session

    t_end = time.monotonic() + args.timeout_s
    while True:
        try:
            session = open_session("client", connect=[args.connect])
            break
        except zenoh.ZError as exc:  # no router (yet)
            if time.monotonic() > t_end:
                print(f"probe: cannot reach the router at {args.connect}: {exc}", file=sys.stderr)
                return 1
            time.sleep(0.5)
    try:
        while time.monotonic() < t_end:
            if token_visible(session, args.key):
                return 0
            time.sleep(0.1)
        return 1
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
