"""`hunt router`: a zenoh router as a Python session in router mode (no zenohd, no Docker)."""

from __future__ import annotations

import signal
import sys
import threading

from agent.transport import open_session


def main(args) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        session = open_session("router", listen=[args.listen])
    except Exception as exc:  # zenoh raises ZError for a busy or malformed endpoint
        print(f"hunt: error: cannot listen on {args.listen}: {exc}", file=sys.stderr)
        return 2
    print(f"[router] listening on {args.listen}", file=sys.stderr, flush=True)
    stop.wait()
    session.close()
    return 0
