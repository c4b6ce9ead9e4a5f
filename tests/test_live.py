"""The live view (`--live`, tools/live.py): the Foxglove WebSocket server of the recorder.

Clients here are plain `websockets` clients of the published protocol (tests/live_client.py):
serverInfo -> advertise -> subscribe -> binary message data, decoded with the schema the server
advertised. The end-to-end test runs a real realtime `hunt up --live` with a robot that leaves
and one that joins, one client that reads, one that subscribes and never reads again and one
that vanishes.
"""

from __future__ import annotations

import json
import math
import re
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tests.live_client import Decoder, LiveClient
from tests.runtime_helpers import Procs
from tools import live as L
from tools.launcher import free_port

MIN_SCENE_HZ = 10.0  # the floor for foxglove.SceneUpdate during a realtime run
# LiveServer.log calls, whatever the clients do (it never waits on one): 99th percentile and
# all 2000 (a server that waited for the stalled client would never finish: 64 MB, 4 KiB buffer)
P99_LOG_CALL_S = 0.01
ALL_LOG_CALLS_S = 5.0
POSITION_TOL_M = 1e-3  # scene cube vs true position (the scene rounds to 0.1 mm)
RECORDER_MAX_LAG_S = 1.0  # the recorder's receive -> written, at most, with the stalled client
# late commands with a stalled and a vanished client: the run's own lateness on a loaded 2-core
# machine reaches ~12 % of robot-ticks without any client (measured: 79 of 644); a live server
# that held the recorder or ate the CPU would show far more
LATE_MAX_FRACTION = 0.25
RUN_TIMEOUT_S = 120.0
# the recording's Foxglove channels and the live numbers
TOPICS = ("/foxglove/scene", "/foxglove/tf", "/foxglove/trails", "/foxglove/estimates", "/foxglove/log", L.LIVE_TOPIC)


# ------------------------------------------------------------------ pieces, no process


def test_parse_address():
    assert L.parse_address("8765") == ("127.0.0.1", 8765)
    assert L.parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert L.parse_address("[::1]:9000") == ("::1", 9000)
    for bad in ("", "host:", "70000", "a:b"):
        with pytest.raises(ValueError, match="HOST:]PORT"):
            L.parse_address(bad)


def test_rate_limit_passes_jittered_ticks_and_thins_fast_ones():
    rng = np.random.default_rng(0)
    lim = L.RateLimit(20.0)
    t, passed = 0.0, 0
    for k in range(400):  # 20 Hz ticks with +-10 ms jitter: every one passes
        t = k * 0.05 + rng.uniform(-0.01, 0.01)
        passed += lim.allow(k, t)
    assert passed == 400
    lim = L.RateLimit(20.0)
    times = np.arange(2000) * 0.005  # 200 Hz (a lockstep run) over 10 s
    passed = sum(lim.allow(k, float(s)) for k, s in enumerate(times))
    assert passed <= 20.0 * 10.0 + L.BURST
    assert passed >= 20.0 * 10.0 - 2
    # the messages of one frame (one log time) pass together
    lim = L.RateLimit(20.0, burst=1)
    assert lim.allow(7, 0.0) and lim.allow(7, 0.001) and not lim.allow(8, 0.002)


def test_stalled_and_vanished_clients_never_block_the_server():
    """2000 messages of 32 KiB (64 MB) as fast as the server takes them: a client that
    subscribed and never reads (4 KiB receive buffer) and one whose connection vanished do
    not make a log call wait, and the reading client gets the last message."""
    server = L.LiveServer(port=0, rate_hz=0).start()  # rate 0: no limit, every message offered
    try:
        server.channel("/t", "t", "jsonschema", b'{"type": "object"}', "json")
        url = server.url
        reader = LiveClient(url, topics=("/t",)).connect()
        stalled = LiveClient(url, topics=("/t",), read=False, rcvbuf=4096).connect()
        gone = LiveClient(url, topics=("/t",), read=False).connect()
        time.sleep(0.3)  # subscriptions reach the server
        payload = b'{"x": "' + b"a" * 32_000 + b'"}'
        n, calls, t0 = 2000, [], time.perf_counter()
        for i in range(n):
            if i == n // 4:
                gone.vanish()
            t = time.perf_counter()
            server.log("/t", payload, i + 1)
            calls.append(time.perf_counter() - t)
        total = time.perf_counter() - t0
        worst, p99 = max(calls), float(np.percentile(calls, 99))
        server.log("/t", b'{"last": true}', n + 1)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any(r.log_time == n + 1 for r in reader.got):
            time.sleep(0.02)
        stalled.drain(timeout_s=0.5)
        print(f"\n[live] {n} x 32 KB: log call p99 {p99 * 1e3:.2f} ms, worst {worst * 1e3:.2f} ms, total "
              f"{total:.2f} s; reader got "
              f"{len(reader.got)}, stalled client {len(stalled.got)}")
        assert p99 < P99_LOG_CALL_S
        assert total < ALL_LOG_CALLS_S
        assert any(r.log_time == n + 1 for r in reader.got), "the reading client never got the last message"
        assert len(stalled.got) < n // 2, "the stalled client was not dropped for: the server queued for it"
        assert reader.error is None, reader.error
        reader.close()
        t = time.perf_counter()
        server.stop()  # foxglove-sdk's own stop would wait for the stalled client for ever
        assert time.perf_counter() - t < L.STOP_TIMEOUT_S + 1.0
        stalled.close()
    finally:
        server.stop()


def test_a_client_connected_before_the_channels_exist_gets_them():
    """The recorder starts its server before it declares its channels (it binds first, so a port
    in use fails before anything else): clients already there are told of them and subscribe."""
    server = L.LiveServer(port=0).start()
    try:
        box = {}
        early = threading.Thread(target=lambda: box.setdefault("c", LiveClient(server.url, topics=("/b",)).connect()))
        early.start()  # connected before any channel; waits for /b
        time.sleep(0.3)
        server.channel("/a", "a", "jsonschema", b'{"type": "object"}', "json")
        every = LiveClient(server.url).connect()  # /a now, /b when it comes
        server.channel("/b", "b", "jsonschema", b'{"type": "object"}', "json")
        early.join(10)
        waited = box["c"]
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (every.of("/a") and every.of("/b") and waited.of("/b")):
            now = time.time_ns()
            server.log("/a", b'{"a": 1}', now)
            server.log("/b", b'{"b": 1}', now)
            time.sleep(0.06)
        print(f"\n[live early] subscriptions made again after an unknown-channel refusal: "
              f"{every.resubscribed + waited.resubscribed}")
        assert every.of("/a") and every.of("/b"), every.channels
        assert waited.of("/b") and not waited.of("/a")
        every.close()
        waited.close()
    finally:
        server.stop()


# ------------------------------------------------------------------ a real run


@pytest.mark.slow
def test_live_view_of_a_realtime_run(tmp_path):
    """`hunt up --live PORT` (realtime, 4 robots; robot 1 leaves at 3 s, robot 4 joins at 4 s):
    the reading client gets foxglove.SceneUpdate at >= 10 Hz, each decodes with the advertised
    schema and holds every live robot where the truth has it and the target; the robot that
    left is deleted, the one that joined appears; with a stalled and a vanished client beside
    it, the run and the recording keep up."""
    from tools.report import load_run

    port = free_port()
    rec = tmp_path / "run.mcap"
    procs = Procs(tmp_path)
    with procs:
        up = procs.start("up", "up", "hunt", "--robots", "4", "--duration", "7", "--clock", "realtime",
                         "--set", 'schedule.events=[[3.0, "leave", 1], [4.0, "join", 0]]',
                         "--live", str(port), "--record", str(rec), "--json")
        url = f"ws://127.0.0.1:{port}"
        # the server is up before the recorder declares its channels: wait for all of them
        reader = LiveClient(url, topics=TOPICS).connect(timeout_s=60)
        stalled = LiveClient(url, topics=TOPICS, read=False, rcvbuf=4096).connect()
        gone = LiveClient(url, topics=(L.LIVE_TOPIC,), read=False).connect()
        time.sleep(1.0)
        gone.vanish()
        rc = up.wait(RUN_TIMEOUT_S)
        assert rc == 0, up.stderr()[-3000:]
        stalled.close()
    assert reader.error is None, reader.error
    summary = json.loads(up.stdout())
    data = load_run(str(rec))
    log = data.log

    # the advertised channels: the recording's Foxglove channels and the live numbers
    topics = {c["topic"] for c in reader.channels.values()}
    assert set(TOPICS) <= topics
    scene_dec = Decoder(reader.channel("/foxglove/scene"))
    live_dec = Decoder(reader.channel(L.LIVE_TOPIC))
    k_of = {}  # log time -> tick, from the live numbers (the same log time as that tick's scene)
    for r in reader.of(L.LIVE_TOPIC):
        m = live_dec.decode(r.data)
        k_of[r.log_time] = m["k"]
    live_dec.validate(reader.of(L.LIVE_TOPIC)[-1].data)

    scenes = reader.of("/foxglove/scene")
    assert scenes, "no scene message reached the client"
    span = scenes[-1].wall - scenes[0].wall
    rate = (len(scenes) - 1) / span
    print(f"\n[live] {len(scenes)} scene messages over {span:.2f} s: {rate:.1f} Hz; late "
          f"{summary['messages']['late']}")
    assert rate >= MIN_SCENE_HZ

    # robots are drawn in their own frames (tools/foxglove.py): where a robot is, the tick's
    # transforms say (same log time as its scene update)
    tf_dec = Decoder(reader.channel("/foxglove/tf"))
    frames_at = {}
    for r in reader.of("/foxglove/tf"):
        frames_at[r.log_time] = {t["child_frame_id"]: t.get("translation", {}) for t in
                                 tf_dec.decode(r.data).get("transforms", [])}
    checked, deleted_at, joined_at = 0, None, None
    X, Y = 0, 2
    for i, r in enumerate(scenes):
        msg = scene_dec.validate(r.data) if i % 20 == 0 else scene_dec.decode(r.data)
        ids = {e["id"] for e in msg.get("entities", [])}
        assert "target" in ids
        if any(d["id"] == "robot/1" for d in msg.get("deletions", [])):
            deleted_at = r.log_time
        if "robot/4" in ids and joined_at is None:
            joined_at = r.log_time
        k = k_of.get(r.log_time)
        if k is None:
            continue
        live = {int(j) for j in np.flatnonzero(np.isfinite(log.robots[k, :, X]))}
        assert ids == {f"robot/{j}" for j in live} | {"target"}, (k, ids, live)
        frames = frames_at.get(r.log_time)
        if frames is None:  # its transforms were rate-limited away: positions not checkable
            continue
        for e in msg["entities"]:
            if e["id"].startswith("robot/"):
                j = int(e["id"].split("/")[1])
                off = e["cubes"][0]["pose"].get("position", {})
                at = frames[e.get("frame_id", "world")]
                assert math.hypot(at.get("x", 0.0) + off.get("x", 0.0) - log.robots[k, j, X],
                                  at.get("y", 0.0) + off.get("y", 0.0) - log.robots[k, j, Y]) < POSITION_TOL_M
        checked += 1
    assert checked >= 0.8 * len(scenes), (checked, len(scenes))
    assert deleted_at is not None, "the scene never deleted robot/1 after it left"
    assert joined_at is not None, "robot/4 never appeared after it joined"
    after = [r for r in scenes if r.log_time > deleted_at]
    assert after and all("robot/1" not in {e["id"] for e in scene_dec.decode(r.data).get("entities", [])}
                         for r in after)

    # the stalled and the vanished client did not hold the run or the recording
    robot_ticks = float(np.count_nonzero(np.isfinite(log.robots[..., X])))
    late = summary["messages"]["late"]
    assert late <= LATE_MAX_FRACTION * robot_ticks, (late, robot_ticks)
    lag = re.search(r"max backlog \d+ messages, ([0-9.]+) s", up.stderr())
    assert lag, up.stderr()[-2000:]
    assert float(lag.group(1)) <= RECORDER_MAX_LAG_S


def test_live_port_in_use_is_one_line_exit_2(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        for argv in (["up", "hunt", "--live", str(port)], ["record", str(tmp_path / "x.mcap"), "--live", str(port)]):
            r = subprocess.run([sys.executable, "-m", "tools", *argv], capture_output=True, text=True, timeout=60)
            assert r.returncode == 2, r.stderr
            assert r.stderr.strip().splitlines() == [f"hunt: error: --live 127.0.0.1:{port}: address in use "
                                                      "(another live view? pick a PORT with --live PORT)"]
            assert not (tmp_path / "x.mcap").exists()
