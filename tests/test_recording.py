"""Recording (issue 4): `hunt record`, `hunt report`, `hunt plot`, `hunt mcap recover`.

Unit tests write MCAP into io.BytesIO and read it back (STYLE.md 13). Integration tests start
the real processes (tests/runtime_helpers.Procs: explicit loopback endpoints, a unique run
name per test, every process ended by PID) and check the file against what was sent:
  * a recorded lockstep run: `hunt report --json` equals `hunt up --json` (but wall_s,
    realtime_factor, startup_s, recording) and the truth in the file equals `--trajectory`
    bit for bit;
  * every foxglove.* message validates against the official Foxglove schemas (the packaged
    copies, pinned by their SHA-256), every raw message against its channel's JSON Schema;
    one SceneUpdate per tick with every live robot;
  * a SIGKILLed recorder: `hunt mcap recover` keeps all but the last open chunk (<= 64 KiB);
  * robots joining and leaving while recording appear as new channels and in
    `hunt report`'s membership_events;
  * a recorder stopped by SIGTERM finishes a complete file; one that cannot write (a file
    size limit stands in for a full disk) says so and leaves a recoverable file;
  * bad input: one clear line on stderr, exit status 2.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
import tomllib
import uuid
from collections import defaultdict
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from agent import protocol as P
from agent.estimate import Reception
from agent.params import Scenario
from agent.scenario import scenario_to_dict
from tests.runtime_helpers import (
    Procs,
    client_session,
    loopback_endpoint,
    no_traceback,
    wait_for,
)
from tools import foxglove as F
from tools import mcap_io as M
from tools.plots import FIGURE_NAMES
from tools.scenario_files import BUILTINS, load_scenario

REPO = Path(__file__).resolve().parents[1]
# SHA-256 of the official Foxglove JSON schemas (foxglove-schemas, as published): the packaged
# copies in tools/foxglove_schemas/ must be these files byte for byte, so the tests validate
# against the official schemas without reading anything outside the repository.
OFFICIAL_SCHEMA_SHA256 = {
    "foxglove.FrameTransforms": "95a598789fd7e5a588448cd527fce6a90830a64613ed0daa514a954f7c597099",
    "foxglove.Log": "9602ec5df10d88c9da8b73b1979f9eeaa32802de744ba1f7887dfc3a09b4d932",
    "foxglove.SceneUpdate": "d06db9b671fee79f44bade5853a76e4ac3dce1902b6f619a241c802b7d06d138",
}

RUN_TIMEOUT_S = 90.0  # s wall, one recorded lockstep run of 20 simulated s (~5 s here)
REPORT_TIMEOUT_S = 60.0  # s wall, `hunt report` / `hunt mcap recover` of such a file
PLOT_TIMEOUT_S = 180.0  # s wall, seven PNGs and a GIF
EXIT_TIMEOUT_S = 20.0  # s wall, a process that should be ending
READY_TIMEOUT_S = 20.0  # s wall, until the recorder's liveliness token is visible
CLI_TIMEOUT_S = 30.0  # s wall, a `hunt` command on a bad file
IGNORED_KEYS = {"wall_s", "realtime_factor", "startup_s", "recording"}
KILL_AT_S = 3.0  # s simulated (realtime, rate 1): SIGKILL the recorder once the clock passes this
KILL_RUN_S = 6.0  # run.duration_s of that run
IN_FLIGHT_S = 0.3  # s wall: messages sent this close to the kill may still be on their way
CLOCK_SKEW_S = 0.1  # s wall: the observer and the recorder stamp one message this far apart at most
JOIN_AT_S = 3.0  # s simulated: start the 5th agent (realtime, rate 2)
LEAVE_AT_S = 8.0  # s simulated: SIGKILL robot 1
MEMBERSHIP_RUN_S = 16.0
DISK_LIMIT_KIB = 400  # "disk full" after 400 KiB: a few dozen chunks of a 4-robot run


def official_schemas() -> dict[str, dict]:
    """The official schemas, read from the package once their digests are checked."""
    out = {}
    for name, digest in OFFICIAL_SCHEMA_SHA256.items():
        data = F.schema_data(name)
        if hashlib.sha256(data).hexdigest() != digest:
            pytest.fail(f"the packaged schema of {name} is not the official one (SHA-256 differs)")
        out[name] = json.loads(data)
    return out


def validator(schema: dict):
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


# ------------------------------------------------------------------ examples of messages

NAN = math.nan


def examples() -> list:
    rec = (Reception(1, -41.5, 0.25, 0.1, 0.2, -0.05, 0.01, 0.3), Reception(7, -60.0, -3.1, 1.0, 0.0, 0.0, 0.0, 0.0))
    return [
        P.Sense(robot=0, k=3, t_s=0.15, theta=0.1, v=0.2, phi=-0.3, tau_prev=(0.1, 0.2), u_prev=(0.3, 0.4),
                camera=(5.5, 0.25), tracer=(1.0, -2.0), receptions=rec, n_alive=4),
        P.Sense(robot=2, k=0, t_s=0.0, theta=0.0, v=0.0, phi=0.0, tau_prev=(0.0, 0.0), u_prev=(0.0, 0.0),
                camera=None, tracer=None, receptions=(), n_alive=1),
        P.Actuate(robot=1, k=9, u=(1e-300, -5.0)),
        P.Radio(robot=3, k=2, theta=math.pi, v=0.1, phi=0.5, tau=(0.1, 1 / 3)),
        P.Estimate(robot=1, k=5, teammates=(0, 2), rel_pos=((1.0, 2.0), (NAN, NAN)), target=(NAN,) * 4,
                   force=(NAN, 0.5)),
        P.Clock(k=4, t_s=0.2, state="running", robots=(0, 1, 2)),
        P.Truth(k=400, t_s=20.0, robots=(0, 3), states=((0.1,) * 8, (-2.0,) * 8), u=((0.1, 0.2), (0.3, 0.4)),
                tau=((NAN, NAN), (0.5, -0.5)), target=(1.0, 0.1, 2.0, 0.2), force=(0.01, -0.02),
                events=((0.0, 0, "join"), (20.0, 3, "leave"))),
        P.Stats(rejected=1, late=2, rejected_commands=0, latency_p50_ms=NAN, latency_p99_ms=3.5, wall_s=NAN, ticks=5),
        P.LogLine(level="info", source="agent 3", text='joined "run" \u00e9 \u2713'),
        P.JoinRequest(robot=-1, nonce="abc"),
        P.JoinReply(accepted=True, robot=2, reason="", scenario=scenario_to_dict(Scenario()), clock="lockstep"),
    ]


def same(a, b) -> bool:
    """Equal bit for bit, NaN equal to NaN (as their JSON)."""
    return M.message_json(a) == M.message_json(b) and type(a) is type(b)


# ------------------------------------------------------------------------- unit tests


@pytest.mark.parametrize("msg", examples(), ids=lambda m: type(m).__name__)
def test_json_of_every_message_reads_back_exactly_and_validates(msg):
    data = M.message_json(msg)
    assert b"NaN" not in data and b"Infinity" not in data  # strict JSON: NaN is null
    back = M.message_from_json(P.schema_name(msg), data, 5, 123)
    assert same(back, msg)
    validator(M.json_schema(type(msg))).validate(json.loads(data))


def test_json_schemas_reject_wrong_shapes_and_unknown_fields():
    truth = next(m for m in examples() if isinstance(m, P.Truth))
    v = validator(M.json_schema(P.Truth))
    good = json.loads(M.message_json(truth))
    v.validate(good)
    for bad in (
        {**good, "states": [[0.0] * 7, [0.0] * 8]},  # a state of 7 numbers
        {**good, "extra": 1},
        {k: x for k, x in good.items() if k != "force"},
        {**good, "target": [None, 0.0, 0.0, 0.0]},  # the target may not be NaN
        {**good, "events": [[0.0, 1, "join", 5]]},
    ):
        assert not v.is_valid(bad), bad
    sense = validator(M.json_schema(P.Sense))
    s = json.loads(M.message_json(examples()[0]))
    sense.validate(s)
    assert not sense.is_valid({**s, "receptions": [[1, 0.0, 0.0]]})
    assert not sense.is_valid({**s, "receptions": [[-1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]})


def test_message_from_json_refuses_invalid_content():
    with pytest.raises(P.ProtocolError, match="states"):
        M.message_from_json("hunt.Truth", b'{"k": 0, "t_s": 0.0, "robots": [0], "states": [[1.0]], "u": [[0.0, 0.0]],'
                            b' "tau": [[0.0, 0.0]], "target": [0, 0, 0, 0], "force": [0, 0], "events": []}')
    with pytest.raises(P.ProtocolError):
        M.message_from_json("hunt.Actuate", b"not json")


def _write(chunk_bytes: int = M.CHUNK_BYTES, n: int = 3000, seed: int = 5, meta=None):
    """A recording in memory: n messages of random sizes on a few channels."""
    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    meta = M.recording_metadata("unit", Scenario(), "lockstep", started_ns=1) if meta is None else meta
    w = M.RecordingWriter(buf, meta, chunk_bytes=chunk_bytes)
    w.schema("hunt.LogLine", M.to_json(M.json_schema(P.LogLine)))
    sent = []
    for i in range(n):
        topic = f"hunt/unit/log/src{i % 3}"
        cid = w.channel(topic, "hunt.LogLine")
        text = "x" * int(rng.integers(0, 3000 if i % 97 else 20000))
        data = M.message_json(P.LogLine("info", f"src{i % 3}", text[:4096]))
        w.message(cid, 1_000 + i, data, publish_time=0 if i % 2 else 500 + i, sequence=i)
        sent.append((topic, 1_000 + i, 0 if i % 2 else 500 + i, i, data))
    w.finish({"ended_by": "unit"})
    return buf, sent


def test_writer_keeps_chunks_within_64k_writes_metadata_first_and_reads_back():
    buf, sent = _write()
    buf.seek(0)
    rec = M.read_recording(buf, "mem.mcap")
    s = rec.summary()
    assert s.statistics.message_count == len(sent)
    assert max(c.uncompressed_size for c in s.chunk_indexes) <= M.CHUNK_BYTES
    assert all(c.compression == "zstd" for c in s.chunk_indexes)
    assert all(c.message_index_offsets for c in s.chunk_indexes)  # full index
    first_chunk = min(c.chunk_start_offset for c in s.chunk_indexes)
    meta = {m.name: m.offset for m in s.metadata_indexes}
    assert meta[M.METADATA_NAME] < first_chunk, "the metadata record must precede every chunk"
    assert rec.end_metadata == {"ended_by": "unit"}
    got = [(m.topic, m.log_time, m.publish_time, m.sequence, m.data) for m in rec.messages()]
    want = [(t, lt, pt or lt, q, d) for t, lt, pt, q, d in sent]  # publish_time 0 -> log_time
    assert got == want
    assert rec.scenario() == Scenario()
    assert rec.clock == "lockstep"
    for key in ("package_version", "git_commit", "seed", "scenario_toml", "schema_version"):
        assert rec.metadata[key], key


def test_scenario_toml_text_reads_back_as_the_scenario_dict():
    for name in BUILTINS:
        d = scenario_to_dict(load_scenario(name))
        assert tomllib.loads(M.scenario_toml(d)) == d


def test_recover_keeps_every_complete_chunk_at_any_cut():
    buf, sent = _write(chunk_bytes=4096, n=400)
    data = buf.getvalue()
    buf.seek(0)
    s = M.read_recording(buf).summary()
    chunks = sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset)
    meta_end = {m.name: m.offset + m.length for m in s.metadata_indexes}[M.METADATA_NAME]
    rng = np.random.default_rng(1)
    cuts = sorted({*rng.integers(meta_end, len(data), size=60).tolist(), len(data) - 1, meta_end,
                   *(c.chunk_start_offset + c.chunk_length for c in chunks[:5])})
    for cut in cuts:
        out = io.BytesIO()
        result = M.recover(io.BytesIO(data[:cut]), out, "cut.mcap")
        out.seek(0)
        rec = M.read_recording(out, "recovered.mcap")  # readable, indexed, right version
        got = [(m.topic, m.log_time, m.sequence, m.data) for m in rec.messages()]
        want = [(t, lt, q, d) for t, lt, _, q, d in sent]
        assert got == want[: len(got)], f"cut {cut}: not a prefix of what was written"
        whole = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
        # each complete chunk holds ~4 KiB of messages: count them by their index ranges
        kept_at_least = sum(1 for m in sent if any(c.message_start_time <= m[1] <= c.message_end_time for c in whole))
        assert len(got) >= kept_at_least, f"cut {cut}: lost a complete chunk"
        assert result.chunks >= len(whole)
        assert max((c.uncompressed_size for c in rec.summary().chunk_indexes), default=0) <= M.CHUNK_BYTES
        complete = rec.other_metadata[M.RECOVERED_METADATA_NAME]["complete"]
        assert complete == ("true" if cut > len(data) - len(M.MAGIC) else "false")  # only the magic cut
    out = io.BytesIO()
    assert M.recover(io.BytesIO(data), out).complete


@pytest.mark.parametrize("case", ["empty", "not-mcap", "truncated", "format", "schema", "foreign"])
def test_read_recording_refuses_bad_input_with_one_line(case):
    good, _ = _write(n=20)
    if case == "empty":
        data, want = b"", "is empty"
    elif case == "not-mcap":
        data, want = b"# huntswarm\nnot an mcap file\n" * 10, "not an MCAP file"
    elif case == "truncated":
        data, want = good.getvalue()[:-100], "is truncated (recorder killed?); run `hunt mcap recover"
    elif case in ("format", "schema"):
        meta = M.recording_metadata("unit", Scenario(), "lockstep")
        meta["format_version" if case == "format" else "schema_version"] = "99"
        data, want = _write(n=5, meta=meta)[0].getvalue(), "version '99'"
    else:
        data, want = _write(n=5, meta={"format": "other"})[0].getvalue(), "not a huntswarm recording"
    with pytest.raises(M.RecordingError) as e:
        M.read_recording(io.BytesIO(data), "bad.mcap")
    assert want in str(e.value) and "\n" not in str(e.value)
    assert isinstance(e.value, M.TruncatedRecordingError) == (case == "truncated")


def test_packaged_foxglove_schemas_are_the_official_ones():
    assert set(F.SCHEMA_FILES) == set(OFFICIAL_SCHEMA_SHA256)
    for name, digest in OFFICIAL_SCHEMA_SHA256.items():
        assert hashlib.sha256(F.schema_data(name)).hexdigest() == digest, name


def _truth(k: int, robots: tuple[int, ...]) -> P.Truth:
    n = len(robots)
    states = tuple((float(r) + 0.1 * k, 0.0, -float(r), 0.0, 0.3 * r, 0.0, 0.5, 0.0) for r in robots)
    return P.Truth(k=k, t_s=0.05 * k, robots=robots, states=states, u=((0.0, 0.0),) * n, tau=((NAN, NAN),) * n,
                   target=(10.0, 0.1, 5.0, 0.0), force=(0.0, 0.0), events=())


def test_foxglove_messages_of_a_scene_validate_and_delete_robots_that_left():
    schemas = official_schemas()
    checks = {name: validator(schemas[name]) for name in F.SCHEMA_FILES}
    scene = F.SceneBuilder(F.SceneParams.from_scenario(Scenario()))
    msgs = []
    for k in range(30):
        robots = (0, 1, 2) if k < 12 else (0, 2, 5)
        for r in robots:
            scene.on_estimate(P.Estimate(r, k, tuple(x for x in robots if x != r),
                                         tuple((NAN, NAN) if k < 3 else (1.0, 2.0) for x in robots if x != r),
                                         (NAN,) * 4 if k < 3 else (3.0, 0.0, 4.0, 0.0), (0.0, 0.0)))
        msgs += [(k, t, m) for t, m in scene.on_truth(_truth(k, robots), 1_700_000_000_123_456_789 + k)]
    msgs.append((30, F.TOPIC_LOG, F.log_message(P.LogLine("error", "world", "boom"), 5)))
    for _, topic, m in msgs:
        checks[F.TOPICS[topic]].validate(json.loads(M.to_json(m)))
    per_tick = [m for k, t, m in msgs if t == F.TOPIC_SCENE]
    assert len(per_tick) == 30
    assert {e["id"] for e in per_tick[12]["entities"]} == {"robot/0", "robot/2", "robot/5", "target"}
    assert [d["id"] for d in per_tick[12]["deletions"]] == ["robot/1"]
    first_after = next(k for k, t, _ in msgs if t == F.TOPIC_TRAILS and k >= 12)
    trails = next(m for k, t, m in msgs if t == F.TOPIC_TRAILS and k == first_after)
    assert [d["id"] for d in trails["deletions"]] == ["trail/robot/1"]
    robot = per_tick[0]["entities"][1]
    assert robot["cubes"] and robot["arrows"] and robot["texts"][0]["text"] == "1"
    assert robot["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}


def test_default_recording_path_and_no_record():
    from types import SimpleNamespace

    from tools.launcher import recording_path

    sc = Scenario(name="hunt")
    assert recording_path(SimpleNamespace(record=None, no_record=True), sc) is None
    assert recording_path(SimpleNamespace(record="x.mcap", no_record=False), sc) == "x.mcap"
    path = recording_path(SimpleNamespace(record=None, no_record=False), sc)
    assert re.fullmatch(r"runs/\d{8}-\d{6}-hunt(-\d+)?\.mcap", path), path


# ------------------------------------------------------------------ a recorded lockstep run


def json_line(text: str) -> dict:
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    assert len(lines) == 1, f"expected one JSON line on stdout, got:\n{text}"
    return json.loads(lines[0])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One `hunt up hunt --duration 20 --record F --json --trajectory T.npz` and its report."""
    group = Procs(tmp_path_factory.mktemp("recorded"))
    d = group.out_dir
    f, t_up, t_rep = d / "run.mcap", d / "up.npz", d / "report.npz"
    run = f"recorded-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    try:
        up = group.start("up", "up", "hunt", "--duration", "20", "--clock", "lockstep", "--run", run,
                         "--record", f, "--json", "--trajectory", t_up)
        assert up.wait(RUN_TIMEOUT_S) == 0, up.stderr()[-3000:]
        rep = group.start("report", "report", f, "--json", "--trajectory", t_rep)
        assert rep.wait(REPORT_TIMEOUT_S) == 0, rep.stderr()[-3000:]
        yield {"up": up, "report": rep, "file": f, "npz_up": t_up, "npz_report": t_rep, "run": run, "dir": d}
    finally:
        group.close()


def read_all(path: Path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        return summary, [(s, c, m) for s, c, m in reader.iter_messages(log_time_order=True)]


@pytest.mark.slow
def test_report_of_the_recording_equals_hunt_up(recorded):
    up, rep = json_line(recorded["up"].stdout()), json_line(recorded["report"].stdout())
    print(f"\n[recorded run] file {recorded['file'].stat().st_size / 1e6:.2f} MB, up wall_s {up['wall_s']:.2f}, "
          f"startup_s {up['startup_s']:.2f}; report wall_s {rep['wall_s']:.2f}")
    assert up["recording"] == str(recorded["file"])
    assert rep["recording"] == str(recorded["file"])
    assert {k: v for k, v in rep.items() if k not in IGNORED_KEYS} == {
        k: v for k, v in up.items() if k not in IGNORED_KEYS}
    assert [k for k in rep if k not in IGNORED_KEYS] == [k for k in up if k not in IGNORED_KEYS]
    assert rep["wall_s"] == up["wall_s"]  # both are the world's tick-loop time from its Stats
    assert "hunt record: wrote" in recorded["up"].stderr()
    no_traceback(recorded["up"], recorded["report"])


@pytest.mark.slow
def test_truth_in_the_file_equals_the_trajectory_bit_for_bit(recorded):
    from tools.report import load_run

    a = np.load(recorded["npz_up"])
    log = load_run(str(recorded["file"])).log
    b = np.load(recorded["npz_report"])
    for key, arr in (("t", log.t), ("robots", log.robots), ("target", log.target)):
        assert a[key].dtype == arr.dtype and a[key].shape == arr.shape, key
        assert a[key].tobytes() == arr.tobytes(), f"{key} differs"
        assert b[key].tobytes() == a[key].tobytes(), f"{key} of `hunt report --trajectory` differs"


@pytest.mark.slow
def test_every_message_validates_and_every_tick_has_a_scene_with_every_robot(recorded):
    summary, msgs = read_all(recorded["file"])
    official = official_schemas()
    checks: dict[str, object] = {}
    counts: dict[str, int] = defaultdict(int)
    truth_by_seq: dict[int, tuple[int, ...]] = {}
    scene_by_seq: dict[int, list[dict]] = defaultdict(list)
    for schema, channel, m in msgs:
        if schema.name not in checks:
            checks[schema.name] = validator(official[schema.name] if schema.name.startswith("foxglove.")
                                            else json.loads(schema.data))
            if schema.name.startswith("foxglove."):  # the file carries the official schema
                assert json.loads(schema.data) == official[schema.name]
        body = json.loads(m.data)
        checks[schema.name].validate(body)
        counts[schema.name] += 1
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        if schema.name == "hunt.Truth":
            truth_by_seq[m.sequence] = tuple(body["robots"])
        elif channel.topic == F.TOPIC_SCENE:
            scene_by_seq[m.sequence].append(body)
    print(f"\n[recorded run] {dict(counts)}")
    assert set(counts) >= {"foxglove.SceneUpdate", "foxglove.FrameTransforms", "foxglove.Log", "hunt.Truth",
                           "hunt.Sense", "hunt.Actuate", "hunt.Radio", "hunt.Estimate", "hunt.Clock", "hunt.Stats",
                           "hunt.LogLine"}
    assert len(truth_by_seq) == 401
    for seq, robots in truth_by_seq.items():
        ids = [{e["id"] for e in s["entities"]} for s in scene_by_seq[seq]]
        assert any({f"robot/{r}" for r in robots} | {"target"} <= i for i in ids), f"tick seq {seq}: {ids}"
    # one channel per key and type; chunks within 64 KiB; metadata
    topics = [(c.topic, c.schema_id) for c in summary.channels.values()]
    assert len(topics) == len(set(topics))
    assert max(c.uncompressed_size for c in summary.chunk_indexes) <= M.CHUNK_BYTES
    with M.open_recording(recorded["file"]) as rec:
        meta = rec.metadata
        assert meta["run"] == recorded["run"] and meta["clock"] == "lockstep" and meta["seed"] == "1"
        assert json.loads(meta["scenario_json"]) == scenario_to_dict(load_scenario("hunt", duration=20.0))
        assert meta["package_version"] == M.package_version()
        assert re.fullmatch(r"[0-9a-f]{40}|unknown", meta["git_commit"])
        assert rec.end_metadata["ended_by"] == "the run is done"
        assert rec.end_metadata["rejected"] == "0"


@pytest.mark.slow
def test_sequence_and_publish_time_are_the_senders(recorded):
    _, msgs = read_all(recorded["file"])
    seqs: dict[str, list[int]] = defaultdict(list)
    for schema, channel, m in msgs:
        if schema.name in ("hunt.Sense", "hunt.Actuate", "hunt.Radio", "hunt.Estimate", "hunt.Truth"):
            seqs[channel.topic].append(m.sequence)
            assert 0 < m.publish_time <= m.log_time + int(1e9), channel.topic  # the sender's stamp
    for topic, s in seqs.items():
        assert s == list(range(s[0], s[0] + len(s))), f"{topic}: not contiguous"


@pytest.mark.slow
def test_plot_writes_the_figures_and_a_gif_from_the_recording(recorded):
    out = recorded["dir"] / "figures"
    group = Procs(recorded["dir"] / "plot")
    try:
        p = group.start("plot", "plot", recorded["file"], "--out", out, "--animate")
        assert p.wait(PLOT_TIMEOUT_S) == 0, p.stderr()[-3000:]
    finally:
        group.close()
    for name in FIGURE_NAMES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert (out / "run.gif").read_bytes()[:6] in (b"GIF87a", b"GIF89a")


# --------------------------------------------------------------- processes started by hand


class Observer:
    """Every message of a run as the test saw it: (key, seq, receive ns, JSON bytes)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.items: list[tuple[str, int, int, bytes]] = []

    def on_sample(self, sample) -> None:
        now = time.time_ns()
        with self.lock:
            self.items.append((str(sample.key_expr), now, sample.payload.to_bytes()))

    def decoded(self) -> list[tuple[str, str, int, int, int]]:
        """(key, schema, seq, receive ns, JSON size) of every valid message."""
        out = []
        with self.lock:
            items = list(self.items)
        for key, now, payload in items:
            try:
                msg, seq, _ = P.decode(payload)
            except P.ProtocolError:
                continue
            out.append((key, P.schema_name(msg), seq, now, len(M.message_json(msg))))
        return out


def wait_ready(session, run: str, timeout_s: float = READY_TIMEOUT_S) -> None:
    from tools.recorder import key_recorder_alive

    def ready():
        return any(r.ok is not None for r in session.liveliness().get(key_recorder_alive(run), timeout=0.5))

    wait_for(ready, timeout_s, "the recorder's liveliness token")


def latest_clock(session, run: str):
    box = {}

    def on_clock(sample):
        try:
            box["clock"] = P.decode(sample.payload.to_bytes(), P.Clock)[0]
        except P.ProtocolError:
            pass

    sub = session.declare_subscriber(P.key_world(run, "clock"), on_clock)
    return sub, box


@pytest.mark.slow
def test_sigkilled_recorder_loses_at_most_its_open_chunk(procs, run_name):
    ep = loopback_endpoint()
    procs.router(ep)
    d = procs.out_dir
    f, g = d / "killed.mcap", d / "recovered.mcap"
    session = client_session(ep)
    obs = Observer()
    subs = [session.declare_subscriber(f"{P.key_root(run_name)}/**", obs.on_sample)]
    try:
        sub, box = latest_clock(session, run_name)
        subs.append(sub)
        rec = procs.start("recorder", "record", f, "hunt", "--duration", str(KILL_RUN_S), "--connect", ep,
                          "--run", run_name, "--clock", "realtime")
        wait_ready(session, run_name)
        world = procs.start("world", "world", "hunt", "--duration", str(KILL_RUN_S), "--connect", ep, "--run",
                            run_name, "--clock", "realtime")
        for _ in range(4):
            procs.start("agent", "agent", "--connect", ep, "--run", run_name)
        wait_for(lambda: (c := box.get("clock")) is not None and c.state == "running" and c.t_s >= KILL_AT_S,
                 RUN_TIMEOUT_S, f"the clock to pass {KILL_AT_S} s")
        t_kill = time.time_ns()
        rec.signal(signal.SIGKILL)
        rec.wait(EXIT_TIMEOUT_S)
        assert world.wait(RUN_TIMEOUT_S) == 0, world.stderr()[-2000:]
    finally:
        for s in subs:
            s.undeclare()
        session.close()

    bad = procs.start("report-cut", "report", f)
    assert bad.wait(CLI_TIMEOUT_S) == 2
    lines = bad.stderr().strip().splitlines()
    assert len(lines) == 1 and "is truncated (recorder killed?); run `hunt mcap recover" in lines[0], lines
    fix = procs.start("recover", "mcap", "recover", f, g)
    assert fix.wait(REPORT_TIMEOUT_S) == 0, fix.stderr()
    no_traceback(bad, fix)

    summary, msgs = read_all(g)
    assert summary is not None and summary.chunk_indexes and all(c.message_index_offsets for c in summary.chunk_indexes)
    assert max(c.uncompressed_size for c in summary.chunk_indexes) <= M.CHUNK_BYTES
    with M.open_recording(g) as r:  # the metadata survived
        assert r.scenario() == load_scenario("hunt", duration=KILL_RUN_S) and r.run == run_name
    kept = {(c.topic, s.name, m.sequence) for s, c, m in msgs if s.name.startswith("hunt.") and m.sequence}
    last_ns = max(m.log_time for _, _, m in msgs)
    sent = [x for x in obs.decoded() if x[2]]  # messages with a sender sequence
    before_kill = [x for x in sent if x[3] <= t_kill]
    assert kept <= {(k, s, q) for k, s, q, _, _ in sent}, "the file holds messages that were never sent"
    missing_early = [x for x in before_kill if x[3] < last_ns - CLOCK_SKEW_S * 1e9 and (x[0], x[1], x[2]) not in kept]
    assert not missing_early, f"lost messages older than the last recovered one: {missing_early[:5]}"
    lost = [x for x in before_kill if (x[0], x[1], x[2]) not in kept]
    in_flight = sum(x[4] for x in before_kill if x[3] > t_kill - IN_FLIGHT_S * 1e9)
    lost_bytes = sum(x[4] for x in lost)
    print(f"\n[recorder SIGKILLed at t >= {KILL_AT_S} s] sent {len(before_kill)} before the kill, recovered "
          f"{len(kept)}, lost {len(lost)} ({lost_bytes} B JSON), last log_time {(t_kill - last_ns) / 1e6:.0f} ms "
          f"before the kill; {f.stat().st_size} B cut -> {g.stat().st_size} B recovered")
    assert lost_bytes <= M.CHUNK_BYTES + in_flight
    assert t_kill - last_ns <= (M.FLUSH_INTERVAL_S + IN_FLIGHT_S) * 1e9
    ok = procs.start("report-recovered", "report", g, "--json")
    assert ok.wait(REPORT_TIMEOUT_S) == 0, ok.stderr()
    assert "holds truth for" in ok.stderr()  # partial run, said once


@pytest.mark.slow
def test_joins_and_leaves_while_recording_appear_in_the_file_and_the_report(procs, run_name):
    ep = loopback_endpoint()
    procs.router(ep)
    f = procs.out_dir / "members.mcap"
    session = client_session(ep)
    sub, box = latest_clock(session, run_name)
    common = ["--connect", ep, "--run", run_name]
    try:
        rec = procs.start("recorder", "record", f, "hunt", "--duration", str(MEMBERSHIP_RUN_S), *common,
                          "--clock", "realtime")
        wait_ready(session, run_name)
        world = procs.start("world", "world", "hunt", "--duration", str(MEMBERSHIP_RUN_S), *common,
                            "--clock", "realtime", "--rate", "2")
        agents = {i: procs.start("agent", "agent", "--id", str(i), *common) for i in range(4)}
        wait_for(lambda: (c := box.get("clock")) is not None and c.t_s >= JOIN_AT_S, RUN_TIMEOUT_S, "the clock")
        procs.start("agent", "agent", "--id", "4", *common)
        wait_for(lambda: 4 in box["clock"].robots and box["clock"].t_s >= LEAVE_AT_S, RUN_TIMEOUT_S,
                 "robot 4 to join and the clock to pass the leave time")
        agents[1].signal(signal.SIGKILL)
        wait_for(lambda: 1 not in box["clock"].robots, RUN_TIMEOUT_S, "robot 1 to leave")
        assert world.wait(RUN_TIMEOUT_S) == 0, world.stderr()[-2000:]
        assert rec.wait(EXIT_TIMEOUT_S) == 0, rec.stderr()[-2000:]
    finally:
        sub.undeclare()
        session.close()
    assert "hunt record: wrote" in rec.stderr()
    no_traceback(rec)

    summary, msgs = read_all(f)
    first = defaultdict(lambda: None)
    for _, c, m in msgs:
        first[c.topic] = first[c.topic] or m.log_time
    t0 = min(first.values())
    newcomer = P.key_robot(run_name, 4, "sense")
    assert newcomer in first and first[newcomer] > t0 + int(1e9), "robot 4's channel should appear mid-recording"
    for topic in ("sense", "actuate", "radio", "estimate"):
        assert P.key_robot(run_name, 4, topic) in {c.topic for c in summary.channels.values()}
    dels = [d["id"] for s, c, m in msgs if c.topic == F.TOPIC_SCENE for d in json.loads(m.data)["deletions"]]
    assert dels == ["robot/1"], dels

    rep = procs.start("report", "report", f, "--json")
    assert rep.wait(REPORT_TIMEOUT_S) == 0, rep.stderr()
    events = json_line(rep.stdout())["membership_events"]
    print(f"\n[membership] {events}")
    joins = {e["robot"]: e["t_s"] for e in events if e["event"] == "join"}
    leaves = {e["robot"]: e["t_s"] for e in events if e["event"] == "leave"}
    assert joins.keys() == {0, 1, 2, 3, 4} and all(joins[i] == 0.0 for i in range(4)) and joins[4] >= JOIN_AT_S
    assert leaves.keys() == {1} and leaves[1] >= LEAVE_AT_S


@pytest.mark.slow
def test_recorder_ends_cleanly_on_sigterm_and_reports_a_missing_router(procs, run_name):
    ep = loopback_endpoint()
    procs.router(ep)
    f = procs.out_dir / "idle.mcap"
    session = client_session(ep)
    try:
        rec = procs.start("recorder", "record", f, "--connect", ep, "--run", run_name)
        wait_ready(session, run_name)
    finally:
        session.close()
    rec.signal(signal.SIGTERM)
    assert rec.wait(EXIT_TIMEOUT_S) == 0, rec.stderr()
    assert "ended: stopped by a signal" in rec.stderr()
    with M.open_recording(f) as r:
        assert r.end_metadata["ended_by"] == "stopped by a signal"
        with pytest.raises(M.RecordingError, match="holds no scenario"):
            r.scenario()
    nobody = procs.start("recorder-no-router", "record", procs.out_dir / "x.mcap", "--connect", loopback_endpoint(),
                         "--run", run_name)
    assert nobody.wait(EXIT_TIMEOUT_S) == 4
    assert "error: cannot reach the router" in nobody.stderr()
    no_traceback(rec, nobody)


@pytest.mark.slow
def test_disk_full_ends_the_recorder_with_a_clear_error_and_a_recoverable_file(procs, run_name):
    ep = loopback_endpoint()
    procs.router(ep)
    f, g = procs.out_dir / "full.mcap", procs.out_dir / "full-recovered.mcap"
    err = procs.out_dir / "recorder-full.err"
    session = client_session(ep)
    # a file size limit stands in for a full disk: writes past it fail with EFBIG (Python
    # ignores SIGXFSZ), as they would with ENOSPC
    cmd = (f"ulimit -f {DISK_LIMIT_KIB} && exec {shlex.quote(sys.executable)} -m tools record "
           f"{shlex.quote(str(f))} hunt --duration 20 --connect {ep} --run {run_name}")
    with open(err, "wb") as e:
        rec = subprocess.Popen(["bash", "-c", cmd], cwd=REPO, stdin=subprocess.DEVNULL, stdout=e, stderr=e)
    try:
        wait_ready(session, run_name)
        world = procs.start("world", "world", "hunt", "--duration", "20", "--connect", ep, "--run", run_name)
        for _ in range(4):
            procs.start("agent", "agent", "--connect", ep, "--run", run_name)
        assert rec.wait(RUN_TIMEOUT_S) == 1
        assert world.wait(RUN_TIMEOUT_S) == 0
    finally:
        session.close()
        if rec.poll() is None:
            rec.kill()
            rec.wait()
    text = err.read_text()
    assert "error: cannot write" in text and "hunt mcap recover" in text and "Traceback" not in text, text
    assert f.stat().st_size <= DISK_LIMIT_KIB * 1024
    fix = procs.start("recover", "mcap", "recover", f, g)
    assert fix.wait(REPORT_TIMEOUT_S) == 0, fix.stderr()
    rep = procs.start("report", "report", g, "--json")
    assert rep.wait(REPORT_TIMEOUT_S) == 0, rep.stderr()
    with M.open_recording(g) as recovered:  # the report covers the ticks the file holds (issue 11)
        last_k = max(json.loads(m.data)["k"] for m in recovered.messages() if m.schema == "hunt.Truth")
    assert 0 < last_k < 400
    assert json_line(rep.stdout())["steps"] == last_k


# ------------------------------------------------------------------------------ bad input


def bad_files(d: Path) -> dict[str, tuple[Path, str]]:
    out = {}
    (d / "text.mcap").write_text("this is not an mcap file\n")
    out["not-mcap"] = (d / "text.mcap", "is not an MCAP file")
    (d / "empty.mcap").write_bytes(b"")
    out["empty"] = (d / "empty.mcap", "is empty")
    for key in ("format_version", "schema_version"):
        meta = M.recording_metadata("old", Scenario(), "lockstep")
        meta[key] = "0"
        p = d / f"other-{key}.mcap"
        p.write_bytes(_write(n=5, meta=meta)[0].getvalue())
        out[key] = (p, "version '0'")
    p = d / "cut.mcap"
    p.write_bytes(_write(n=200)[0].getvalue()[:-3000])
    out["truncated"] = (p, "is truncated (recorder killed?)")
    return out


@pytest.mark.parametrize("command", ["report", "plot"])
@pytest.mark.parametrize("case", ["not-mcap", "empty", "format_version", "schema_version", "truncated"])
def test_bad_files_give_one_clear_line_and_status_2(procs, tmp_path, case, command):
    path, want = bad_files(tmp_path)[case]
    extra = ["--out", str(tmp_path / "fig")] if command == "plot" else []
    p = procs.start(f"{command}-{case}", command, path, *extra)
    assert p.wait(CLI_TIMEOUT_S) == 2
    lines = p.stderr().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hunt: error: ") and want in lines[0], lines
    assert p.stdout() == ""


@pytest.mark.parametrize("case", ["not-mcap", "empty"])
def test_recover_refuses_a_file_that_is_not_mcap(procs, tmp_path, case):
    path, want = bad_files(tmp_path)[case]
    p = procs.start(f"recover-{case}", "mcap", "recover", path, tmp_path / "out.mcap")
    assert p.wait(CLI_TIMEOUT_S) == 2
    lines = p.stderr().strip().splitlines()
    assert len(lines) == 1 and want in lines[0], lines
    assert not (tmp_path / "out.mcap").exists() and not (tmp_path / "out.mcap.part").exists()
