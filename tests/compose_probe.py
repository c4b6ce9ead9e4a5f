"""Security probe run inside the image on a compose stack's network (tests/test_compose.py).

    python3 /probe.py --connect tcp/router:7447 --run RUN --user robot-1 --password-file F
        [--other 0] [--join-other 0] [--seconds 5]

With the given (robot) credentials it subscribes to `**`, `hunt/**` and the truth, watches
every liveliness token, queries `hunt/**` and `**`, and publishes bytes no decoder accepts on
another robot's actuate/sense (only with --other) and on the world's truth, clock and
stats. It also tries to open a session without credentials and with a wrong password. With
--join-other N it asks the world's join for robot N and for any id (a robot-<i> user may ask
for <i> only: no reply may come) and for its own id, with bytes no decoder accepts (the world
answers that one with an error and counts it rejected: the positive control).
Prints one JSON object: what it received and what was refused.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import zenoh

from agent.transport import Credentials, open_session, read_password_file

SPOOF = b"\xc1spoofed"  # 0xc1 is never valid msgpack: any receiver counts it as rejected


def refused(connect: str, credentials) -> bool:
    try:
        open_session("client", connect=[connect], credentials=credentials).close()
    except zenoh.ZError:
        return True
    return False


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--connect", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--user", required=True)
    p.add_argument("--password-file", required=True)
    p.add_argument("--other", type=int, default=None)
    p.add_argument("--join-other", type=int, default=None)
    p.add_argument("--seconds", type=float, default=5.0)
    a = p.parse_args()
    password = read_password_file(a.password_file)
    out = {"refused_without_credentials": refused(a.connect, None),
           "refused_wrong_password": refused(a.connect, Credentials(a.user, password + "x"))}
    # two sessions: a session delivers its own puts to its own subscribers without the router
    s = open_session("client", connect=[a.connect], credentials=Credentials(a.user, password))
    spoofer = open_session("client", connect=[a.connect], credentials=Credentials(a.user, password))
    lock, keys = threading.Lock(), {}

    def on(sample):
        with lock:
            keys[str(sample.key_expr)] = keys.get(str(sample.key_expr), 0) + 1

    root = f"hunt/{a.run}"
    # the clock: a positive control (a robot may receive it); the rest must stay silent
    subs = [s.declare_subscriber(k, on) for k in ("**", "hunt/**", f"{root}/world/truth", f"{root}/world/clock")]
    if a.user.startswith("robot-"):
        subs.append(s.declare_subscriber(f"{root}/robot/{a.user[6:]}/sense", on))  # positive control
    tokens: list[str] = []
    subs.append(s.liveliness().declare_subscriber("**", lambda smp: tokens.append(str(smp.key_expr)), history=True))
    targets = [f"{root}/world/truth", f"{root}/world/clock", f"{root}/world/stats"]
    if a.other is not None:
        targets += [f"{root}/robot/{a.other}/{t}" for t in ("actuate", "sense")]
    t_end = time.monotonic() + a.seconds
    puts = 0
    while time.monotonic() < t_end:
        for key in targets:
            spoofer.put(key, SPOOF)
            puts += 1
        time.sleep(0.05)
    replies = sum(1 for key in ("hunt/**", "**", f"{root}/**") for r in s.get(key, timeout=1.0) if r.ok is not None)
    if a.join_other is not None:
        out["join_other_replies"] = sum(1 for key in (f"{root}/world/join/{a.join_other}", f"{root}/world/join/any")
                                        for _ in s.get(key, payload=SPOOF, timeout=1.0))
        if a.user.startswith("robot-"):
            out["join_own_replies"] = [r.err.payload.to_bytes().decode(errors="replace") if r.err is not None else "ok"
                                       for r in s.get(f"{root}/world/join/{a.user[6:]}", payload=SPOOF, timeout=3.0)]
    time.sleep(0.5)
    with lock:
        out.update(received=dict(keys), tokens=sorted(set(tokens)), query_replies=replies, spoofed_puts=puts)
    for sub in subs:
        sub.undeclare()
    spoofer.close()
    s.close()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
