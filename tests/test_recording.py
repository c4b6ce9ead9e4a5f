"""Recording (issue 4): `hunt record`, `hunt report`, `hunt plot`, `hunt mcap recover`.

Unit tests write MCAP into io.BytesIO and read it back (STYLE.md 13). Integration tests start
the real processes (tests/runtime_helpers.Procs: explicit loopback endpoints, a unique run
name per test, every process ended by PID) and check the file against what was sent:
  * a recorded lockstep run: `hunt report --json` equals `hunt up --json` (but wall_s,
    realtime_factor, startup_s, recording) and the truth in the file equals `--trajectory`
    bit for bit;
  * every message decodes with the protobuf schema the file carries (the official protobuf
    decoder): the foxglove.* schemas are foxglove-sdk's and have the official Foxglove fields,
    the hunt.* bodies decode to valid protocol messages; one SceneUpdate per tick with every
    live robot; every channel's sequence counts up, the log channel's log_time never goes back;
  * the recorded run's size per robot-minute within its measured value (issue 13); hunt.Sense's
    noisy values on the grid of their noise; a format-2 file still reads as it was written;
  * a SIGKILLed recorder: `hunt mcap recover` keeps all but the last open chunk (<= 64 KiB);
  * robots joining and leaving while recording appear as new channels and in
    `hunt report`'s membership_events;
  * a recorder stopped by SIGTERM finishes a complete file; one that cannot write (a file
    size limit stands in for a full disk) says so and leaves a recoverable file;
  * bad input: one clear line on stderr, exit status 2.
"""

from __future__ import annotations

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
from agent.estimate import Reception, Receptions
from agent.params import Scenario
from agent.scenario import scenario_to_dict
from tests.runtime_helpers import (
    Procs,
    client_session,
    loopback_endpoint,
    no_traceback,
    wait_for,
)
from tests.warm_agent import READY as WARM_READY
from tools import foxglove as F
from tools import hunt_pb as HPB
from tools import mcap_io as M
from tools.plots import FIGURE_NAMES
from tools.scenario_files import BUILTINS, load_scenario

REPO = Path(__file__).resolve().parents[1]
# fields of the official Foxglove message schemas (docs.foxglove.dev "Message schemas", as
# published): the schemas the files carry must have these, by name and type
OFFICIAL_FIELDS = {
    "foxglove.SceneUpdate": {"deletions": "foxglove.SceneEntityDeletion", "entities": "foxglove.SceneEntity"},
    "foxglove.SceneEntity": {
        "timestamp": "google.protobuf.Timestamp", "frame_id": "string", "id": "string",
        "lifetime": "google.protobuf.Duration", "frame_locked": "bool", "metadata": "foxglove.KeyValuePair",
        "arrows": "foxglove.ArrowPrimitive", "cubes": "foxglove.CubePrimitive", "spheres": "foxglove.SpherePrimitive",
        "cylinders": "foxglove.CylinderPrimitive", "lines": "foxglove.LinePrimitive",
        "triangles": "foxglove.TriangleListPrimitive", "texts": "foxglove.TextPrimitive",
        "models": "foxglove.ModelPrimitive"},
    "foxglove.SceneEntityDeletion": {"timestamp": "google.protobuf.Timestamp", "type": "enum", "id": "string"},
    "foxglove.FrameTransforms": {"transforms": "foxglove.FrameTransform"},
    "foxglove.FrameTransform": {"timestamp": "google.protobuf.Timestamp", "parent_frame_id": "string",
                                "child_frame_id": "string", "translation": "foxglove.Vector3",
                                "rotation": "foxglove.Quaternion"},
    "foxglove.Log": {"timestamp": "google.protobuf.Timestamp", "level": "enum", "message": "string",
                     "name": "string", "file": "string", "line": "fixed32"},
    "foxglove.Pose": {"position": "foxglove.Vector3", "orientation": "foxglove.Quaternion"},
    "foxglove.Vector3": {"x": "double", "y": "double", "z": "double"},
    "foxglove.Quaternion": {"x": "double", "y": "double", "z": "double", "w": "double"},
    "foxglove.Color": {"r": "double", "g": "double", "b": "double", "a": "double"},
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
MEMBERSHIP_RUN_S = 20.0  # 6 s wall after the leave time: a late 5th agent (slow start) still leaves room
# schemas whose every message carries its sender's sequence (the others get the channel's count)
SENDER_SEQUENCED = {"hunt.Sense", "hunt.Actuate", "hunt.Radio", "hunt.Estimate", "hunt.Truth"}
DISK_LIMIT_KIB = 400  # "disk full" after 400 KiB: a few dozen chunks of a 4-robot run
# size of the recorded run (4 robots, 20 s lockstep): 0.504 MB per robot-minute measured with
# recording format 3 (format 2: 0.65; issue 13's bound, 0.8 at 16 robots, is measured by
# benchmarks/bench_recording_size.py: 0.78, docs/BENCHMARKS.md); a recorder that sheds under
# load writes less, never more
RECORDED_MB_PER_ROBOT_MINUTE = 0.504
SIZE_TOLERANCE = 1.10  # message sizes vary a little with the run's noise and the live robots


def field_types(cls) -> dict[str, str]:
    """name -> type of every field of a protobuf class (message types by full name)."""
    from google.protobuf.descriptor import FieldDescriptor as FD

    names = {FD.TYPE_DOUBLE: "double", FD.TYPE_FLOAT: "float", FD.TYPE_BOOL: "bool", FD.TYPE_STRING: "string",
             FD.TYPE_ENUM: "enum", FD.TYPE_FIXED32: "fixed32", FD.TYPE_INT64: "int64", FD.TYPE_UINT32: "uint32"}
    return {f.name: f.message_type.full_name if f.type == FD.TYPE_MESSAGE else names.get(f.type, str(f.type))
            for f in cls.DESCRIPTOR.fields}


def check_official(schema_name: str, data: bytes) -> dict[str, type]:
    """The classes of a Foxglove schema as a file carries it, once it is checked to be the
    foxglove-sdk's and to have the official fields."""
    assert data == F.schema_data(schema_name), f"{schema_name}: not foxglove-sdk's schema"
    classes = HPB.message_classes(data)
    for name, fields in OFFICIAL_FIELDS.items():
        if name in classes:
            got = field_types(classes[name])
            assert {k: got.get(k) for k in fields} == fields, name
    return classes


def no_unknown_fields(msg) -> bool:
    """True if a decoded protobuf message (and each message inside) has no field its schema lacks."""
    from google.protobuf import unknown_fields

    if len(unknown_fields.UnknownFieldSet(msg)):
        return False
    for fd, value in msg.ListFields():
        if fd.message_type is not None:
            items = value if fd.is_repeated else [value]
            if not all(no_unknown_fields(v) for v in items):
                return False
    return True


_FOX_CLASSES: dict[str, type] = {}


def fox(topic: str, data: bytes):
    """A Foxglove channel's encoded message, decoded with the official protobuf decoder."""
    ch = F.CHANNELS[topic]
    if not _FOX_CLASSES:
        for c in F.CHANNELS.values():
            _FOX_CLASSES.update(check_official(c.schema_name, c.schema_data))
    msg = _FOX_CLASSES[ch.schema_name].FromString(data)
    assert no_unknown_fields(msg), topic
    return msg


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
        P.Sense(robot=5, k=7, t_s=0.35, theta=-7.5, v=3.25, phi=0.125, tau_prev=(-0.5, 2.0), u_prev=(0.0, -1.0),
                camera=None, tracer=(30.1, 4e-6), receptions=rec[1:], n_alive=2, proximity=((1.5, 0.3), (2.75, -1.0))),
        P.Sense(robot=2, k=0, t_s=0.0, theta=0.0, v=0.0, phi=0.0, tau_prev=(0.0, 0.0), u_prev=(0.0, 0.0),
                camera=None, tracer=None, receptions=(), n_alive=1),
        P.Actuate(robot=1, k=9, u=(1e-300, -5.0)),
        P.Actuate(robot=2, k=9, u=(0.5, -1.0), radio=(math.pi, 0.1, 0.5, 0.1, 1 / 3)),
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


def _f32(v):
    import struct as _s

    if isinstance(v, float):
        return _s.unpack("<f", _s.pack("<f", v))[0]
    if isinstance(v, tuple):
        return tuple(_f32(x) for x in v)
    if isinstance(v, Reception):
        return Reception(v.sender, *(_f32(getattr(v, f)) for f in ("rss", "psi", "theta", "v", "phi", "tau1", "tau2")))
    if isinstance(v, Receptions):
        return Receptions.of([_f32(r) for r in v])
    return v


MUTANTS_PER_TYPE = 150  # damaged protobuf bodies per message type (~1 s in all)
F32_RTOL = 2.0**-24  # relative rounding of a 64-bit float to 32 bits (normal range)


def numbers(value) -> list[float]:
    """Every number of a wire dict / list, flattened, as floats."""
    if isinstance(value, dict):
        return [x for v in value.values() for x in numbers(v)]
    if isinstance(value, (list, tuple)):
        return [x for v in value for x in numbers(v)]
    return [float(value)] if isinstance(value, (int, float)) and not isinstance(value, bool) else []


def as_stored(msg):
    """The message as a protobuf body holds it without a grid (HPB.NO_STEPS): floats of
    SINGLE_PRECISION types as 32 bits (but a Sense's t_s), and the SINGLE_FIELDS."""
    import dataclasses as _d

    name = type(msg).__name__
    if name not in HPB.SINGLE_PRECISION:
        single = {f for t, f in HPB.SINGLE_FIELDS if t == name and getattr(msg, f) is not None}
        return _d.replace(msg, **{f: _f32(getattr(msg, f)) for f in single}) if single else msg
    return _d.replace(msg, **{f.name: _f32(getattr(msg, f.name)) for f in _d.fields(msg)
                              if f.name not in ("robot", "k", "t_s")})


def sense_fields() -> list[str]:
    """hunt.Sense's protobuf fields, in order (tools/hunt_pb.py: by columns)."""
    return [name for name, _, _ in HPB.SENSE_HEAD] + [f for name, _ in HPB.NOISY_COLUMNS for f in (f"{name}_q", name)]


# ------------------------------------------------------------------------- unit tests


@pytest.mark.parametrize("msg", examples(), ids=lambda m: type(m).__name__)
def test_protobuf_of_every_message_reads_back_exactly_with_the_official_decoder(msg):
    data = HPB.encode(msg)
    back = HPB.decode(P.schema_name(msg), data, 5, 123)  # protobuf's decoder, then protocol.decode
    assert same(back, as_stored(msg))
    pb = HPB.message_classes(HPB.SCHEMA_DATA)[P.schema_name(msg)].FromString(data)
    assert no_unknown_fields(pb)
    fields = sense_fields() if isinstance(msg, P.Sense) else list(P.to_wire(msg))  # the protocol's, in order
    assert [f.name for f in pb.DESCRIPTOR.fields] == fields
    sent, stored = np.array(numbers(P.to_wire(msg))), np.array(numbers(P.to_wire(back)))
    if type(msg).__name__ in HPB.SINGLE_PRECISION or any(t == type(msg).__name__ for t, _ in HPB.SINGLE_FIELDS):
        # 32-bit floats: within a relative 2^-24 (6e-8); the 64-bit fields exactly (same())
        assert np.allclose(stored, sent, rtol=F32_RTOL, atol=1e-38, equal_nan=True)
    else:  # every bit
        assert stored.tobytes() == sent.tobytes()


def test_protobuf_refuses_what_it_cannot_hold_and_damaged_bodies():
    with pytest.raises(OverflowError):
        HPB.encode(P.Stats(rejected=2**64, late=0, rejected_commands=0, latency_p50_ms=1.0, latency_p99_ms=1.0,
                           wall_s=1.0, ticks=1))
    assert HPB.decode("hunt.Stats", HPB.encode(P.Stats(2**63 - 1, 0, 0, 1.0, 1.0, NAN, 1))).rejected == 2**63 - 1
    rng = np.random.default_rng(3)
    outcomes = {"ok": 0, "refused": 0}
    for msg in examples():  # damaged bodies: a clear ProtocolError or a valid message, nothing else
        name, good = P.schema_name(msg), HPB.encode(msg)
        for i in range(MUTANTS_PER_TYPE):
            b = bytearray(good) if i % 10 else bytearray(rng.integers(0, 256, size=len(good), dtype=np.uint8))
            for j in rng.integers(0, len(b), size=int(rng.integers(1, 4))):
                b[j] = int(rng.integers(0, 256))
            try:
                got = HPB.decode(name, bytes(b[: int(rng.integers(0, len(b) + 1))]))
            except P.ProtocolError:
                outcomes["refused"] += 1
                continue
            outcomes["ok"] += 1
            assert same(HPB.decode(name, HPB.encode(got)), got)  # what is accepted re-encodes to itself
    assert outcomes["refused"] > len(examples()) * MUTANTS_PER_TYPE // 3, outcomes
    with pytest.raises(P.ProtocolError, match="hunt.Nope"):
        HPB.decode("hunt.Nope", b"")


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
    w.schema("hunt.LogLine", HPB.SCHEMA_DATA, HPB.ENCODING)
    sent = []
    for i in range(n):
        topic = f"hunt/unit/log/src{i % 3}"
        cid = w.channel(topic, "hunt.LogLine")
        text = "x" * int(rng.integers(0, 3000 if i % 97 else 20000))
        data = HPB.encode(P.LogLine("info", f"src{i % 3}", text[:4096]))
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
    assert s.chunk_indexes and not any(c.message_index_offsets for c in s.chunk_indexes)  # no message indexes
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


def test_a_format_1_json_recording_still_reads_back_exactly():
    """Files of format version 1 (JSON bodies, JSON Schemas) decode as they did."""
    buf = io.BytesIO()
    meta = M.recording_metadata("old", Scenario(), "lockstep", started_ns=1)
    meta["format_version"] = "1"
    w = M.RecordingWriter(buf, meta)
    msgs = [m for m in examples() if not isinstance(m, (P.JoinRequest, P.JoinReply))]
    for i, msg in enumerate(msgs):
        name = P.schema_name(msg)
        if not w.has_schema(name):
            w.schema(name, M.to_json(M.json_schema(type(msg))), "jsonschema")
        w.message(w.channel(f"hunt/old/{i}", name, None, "json"), 10 + i, M.message_json(msg), 10 + i, i + 1)
    w.finish({})
    buf.seek(0)
    got = [M.decode_message(m) for m in M.read_recording(buf, "old.mcap").messages()]
    assert len(got) == len(msgs) and all(same(a, b) for a, b in zip(got, msgs))


FORMAT_2_SCHEMA = REPO / "tests" / "data" / "hunt-format2.txtpb"  # hunt.* of format 2, as its files carry it


def format_2_schema() -> bytes:
    from google.protobuf import descriptor_pb2, text_format

    fds = text_format.Parse(FORMAT_2_SCHEMA.read_text(), descriptor_pb2.FileDescriptorSet())
    return fds.SerializeToString(deterministic=True)


def format_2_body(msg, classes) -> bytes:
    """The body a format-2 recorder wrote for `msg`, made with the official protobuf encoder
    from the format-2 schema: every protocol field by number, receptions and rows as messages."""
    wire = P.to_wire(msg)
    pb = classes[P.schema_name(msg)]()
    for fd in pb.DESCRIPTOR.fields:
        v = wire[fd.name]
        if v is None:
            continue
        if fd.message_type is not None:
            for item in v:
                e = getattr(pb, fd.name).add()
                if fd.message_type.name in ("Row", "FloatRow"):
                    e.values.extend(item)
                else:
                    for f, x in zip(e.DESCRIPTOR.fields, item):
                        setattr(e, f.name, x)
        elif fd.is_repeated:
            getattr(pb, fd.name).extend(v)
        elif isinstance(v, dict):
            setattr(pb, fd.name, json.dumps(v, separators=(",", ":")))
        else:
            setattr(pb, fd.name, v)
    return pb.SerializeToString()


def test_a_format_2_recording_still_reads_back_exactly():
    """Files of format version 2 (every hunt.* type field by field, Sense and Radio floats at 32
    bits, Estimate at 64) decode with the schema they carry, as they did."""
    import dataclasses as _d

    schema = format_2_schema()
    classes = HPB.message_classes(schema)
    assert "hunt.FloatReception" in classes and schema != HPB.SCHEMA_DATA
    buf = io.BytesIO()
    meta = M.recording_metadata("old", Scenario(), "lockstep", started_ns=1)
    meta["format_version"] = "2"
    w = M.RecordingWriter(buf, meta)
    msgs = [m for m in examples() if not isinstance(m, (P.JoinRequest, P.JoinReply))]
    for i, msg in enumerate(msgs):
        name = P.schema_name(msg)
        if not w.has_schema(name):
            w.schema(name, schema, "protobuf")
        w.message(w.channel(f"hunt/old/{i}", name), 10 + i, format_2_body(msg, classes), 10 + i, i + 1)
    w.finish({})
    buf.seek(0)
    rec = M.read_recording(buf, "old.mcap")
    assert not M.estimates_at_32_bits(rec.metadata)  # `hunt report` of it: the run's 64-bit estimates
    got = [M.decode_message(m) for m in rec.messages()]

    def stored(msg):  # format 2: Sense (t_s too) and Radio floats at 32 bits, the rest every bit;
        # a field the protocol gained later is not in the file: it reads as its default
        held = classes[P.schema_name(msg)].DESCRIPTOR.fields_by_name
        msg = _d.replace(msg, **{f.name: f.default for f in _d.fields(msg) if f.name not in held})
        if type(msg).__name__ not in ("Sense", "Radio"):
            return msg
        return _d.replace(msg, **{f.name: _f32(getattr(msg, f.name)) for f in _d.fields(msg)
                                  if f.name not in ("robot", "k")})
    assert len(got) == len(msgs) and all(same(a, stored(b)) for a, b in zip(got, msgs))


def test_sense_noisy_values_are_stored_on_a_grid_below_their_noise():
    """hunt.Sense's noisy columns on the grid of the scenario's noise: a power-of-two step in
    (sigma/16, sigma/8], each value within half a step; the exact values (own state, commands)
    at 32 bits, t_s every bit; what reads back writes back to the same bytes."""
    sensors = Scenario().sensors
    steps = HPB.sense_steps(sensors)
    for (name, attr), step in zip(HPB.NOISY_COLUMNS, steps):
        sigma = getattr(sensors, attr)
        assert sigma / 16 < step <= sigma / HPB.NOISE_STEP_FRACTION and math.frexp(step)[0] == 0.5, name
    cls = HPB.message_classes(HPB.SCHEMA_DATA)["hunt.Sense"]
    for msg in (m for m in examples() if isinstance(m, P.Sense)):
        data = HPB.encode(msg, steps)
        pb = cls.FromString(data)
        assert no_unknown_fields(pb)
        back = HPB.decode("hunt.Sense", data)
        assert HPB.encode(back, steps) == data and same(HPB.decode("hunt.Sense", HPB.encode(back)), back)
        assert back.t_s == msg.t_s and (back.robot, back.k, back.n_alive) == (msg.robot, msg.k, msg.n_alive)
        exact = ("theta", "v", "phi", "tau_prev", "u_prev")
        assert all(getattr(back, f) == _f32(getattr(msg, f)) for f in exact)
        cols = dict(zip([n for n, _ in HPB.NOISY_COLUMNS], steps))
        pairs = [("camera_range", msg.camera, back.camera, 0), ("camera_bearing", msg.camera, back.camera, 1),
                 ("tracer_x", msg.tracer, back.tracer, 0), ("tracer_y", msg.tracer, back.tracer, 1)]
        for name, a, b, i in pairs:
            assert (a is None) == (b is None)
            if a is not None:
                assert abs(b[i] - a[i]) <= cols[name] / 2 and len(getattr(pb, f"{name}_q")) == 1, name
        assert [r.sender for r in back.receptions] == [r.sender for r in msg.receptions]
        for f in ("rss", "psi", "theta", "v", "phi", "tau1", "tau2"):
            name = f"reception_{f}"
            assert len(getattr(pb, f"{name}_q")) == len(msg.receptions) and not len(getattr(pb, name))
            for r, r2 in zip(msg.receptions, back.receptions):
                assert abs(getattr(r2, f) - getattr(r, f)) <= cols[name] / 2, name
        assert len(back.proximity) == len(msg.proximity)
        for (r, b), (r2, b2) in zip(msg.proximity, back.proximity):
            assert abs(r2 - r) <= cols["proximity_range"] / 2 and abs(b2 - b) <= cols["proximity_bearing"] / 2
    # no grid for noise-free sensors, without a scenario, or for a value beyond it: 32-bit floats
    import dataclasses as _d

    quiet = HPB.sense_steps(_d.replace(sensors, sigma_p=0.0, sigma_R=1e-7))
    names = [n for n, _ in HPB.NOISY_COLUMNS]
    assert quiet[names.index("reception_rss")] == 0.0 and quiet[names.index("camera_range")] == 0.0
    assert HPB.sense_steps(None) == HPB.NO_STEPS
    msg = examples()[0]
    far = _d.replace(msg, tracer=(3e6, msg.tracer[1]))  # 3e6 / 0.125 > MAX_Q
    for s, msg_ in ((quiet, msg), (steps, far)):
        pb = cls.FromString(HPB.encode(msg_, s))
        back = HPB.decode("hunt.Sense", HPB.encode(msg_, s))
        if s is quiet:
            assert pb.steps.reception_rss == 0.0 and not len(pb.reception_rss_q)
            assert [r.rss for r in back.receptions] == [_f32(r.rss) for r in msg_.receptions]
        else:
            assert pb.steps.tracer_x == 0.0 and pb.steps.tracer_y == cols["tracer_y"]
            assert back.tracer[0] == 3e6 and not len(pb.tracer_x_q) and len(pb.tracer_y_q) == 1
    # a body whose columns disagree, or whose step is not a power of two, is refused
    good = cls.FromString(HPB.encode(msg, steps))
    for damage in ("drop a sender", "odd step", "both"):
        bad = cls()
        bad.CopyFrom(good)
        if damage == "drop a sender":
            del bad.reception_sender[-1]
        elif damage == "odd step":
            bad.steps.reception_psi = 0.003
        else:
            bad.reception_v.extend([1.0] * len(bad.reception_v_q))
        with pytest.raises(P.ProtocolError):
            HPB.decode("hunt.Sense", bad.SerializeToString())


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


def test_foxglove_channels_carry_the_sdks_protobuf_schemas_with_the_official_fields():
    assert set(F.CHANNELS) == set(F.TOPICS)
    seen = set()
    for topic, ch in F.CHANNELS.items():
        assert (ch.topic, ch.schema_name, ch.schema_encoding, ch.message_encoding) == (
            topic, F.TOPICS[topic], "protobuf", "protobuf")
        seen |= set(check_official(ch.schema_name, ch.schema_data))
    assert set(OFFICIAL_FIELDS) <= seen


def _truth(k: int, robots: tuple[int, ...]) -> P.Truth:
    n = len(robots)
    states = tuple((float(r) + 0.1 * k, 0.0, -float(r), 0.0, 0.3 * r, 0.0, 0.5, 0.0) for r in robots)
    return P.Truth(k=k, t_s=0.05 * k, robots=robots, states=states, u=((0.0, 0.0),) * n, tau=((NAN, NAN),) * n,
                   target=(10.0, 0.1, 5.0, 0.0), force=(0.0, 0.0), events=())


def test_foxglove_messages_of_a_scene_decode_and_delete_robots_that_left():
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
    msgs = [(k, t, fox(t, m)) for k, t, m in msgs]
    assert fox(F.TOPIC_LOG, msgs[-1][2].SerializeToString()).level == 4  # ERROR
    per_tick = [m for k, t, m in msgs if t == F.TOPIC_SCENE]
    assert len(per_tick) == 30
    assert {e.id for e in per_tick[12].entities} == {"robot/0", "robot/2", "robot/5", "target"}
    assert [d.id for d in per_tick[12].deletions] == ["robot/1"]
    first_after = next(k for k, t, _ in msgs if t == F.TOPIC_TRAILS and k >= 12)
    trails = next(m for k, t, m in msgs if t == F.TOPIC_TRAILS and k == first_after)
    assert [d.id for d in trails.deletions] == ["trail/robot/1"]
    robot = per_tick[0].entities[1]
    assert robot.cubes and robot.arrows and robot.texts[0].text == "1"
    assert (robot.frame_id, robot.frame_locked) == ("robot/1", True)  # moved by /foxglove/tf
    assert (robot.timestamp.seconds, robot.timestamp.nanos) == (1_700_000_000, 123_456_789)
    tf = {t.child_frame_id: t for t in next(m for k, t, m in msgs if t == F.TOPIC_TF).transforms}
    assert set(tf) == {"robot/0", "robot/1", "robot/2", "target"}
    assert (tf["robot/1"].translation.x, tf["robot/1"].translation.y) == (1.0, -1.0)  # truth's x, y at k = 0
    # the quaternion on its grid: the angle within 4 grid steps
    assert math.isclose(2 * math.atan2(tf["robot/1"].rotation.z, tf["robot/1"].rotation.w), 0.3,
                        abs_tol=4 * F.QUATERNION_GRID)


def test_default_recording_path_and_no_record():
    from types import SimpleNamespace

    from tools.launcher import recording_path

    sc = Scenario(name="hunt")
    assert recording_path(SimpleNamespace(record=None, no_record=True), sc) is None
    assert recording_path(SimpleNamespace(record="x.mcap", no_record=False), sc) == "x.mcap"
    path = recording_path(SimpleNamespace(record=None, no_record=False), sc)
    assert re.fullmatch(r"runs/\d{8}-\d{6}-hunt(-\d+)?\.mcap", path), path


SLOW_HANDLER_S = 0.12  # s, a signal handler that outlasts the recorder's 50 ms poll
STOP_WITHIN_S = 1.0  # s wall, from the signal to the end of the recorder's main loop
RESCUE_AFTER_S = 5.0  # s wall: the test puts an item itself, else a hang would hang the suite


def test_a_signal_during_the_recorders_wait_stops_it(tmp_path):
    """CPython 3.11's SimpleQueue.get(timeout) blocks for good when a signal handler returns
    after the timeout has passed (the timeout it recomputes is negative, i.e. "forever"): the
    recorder then sat in its inbox after SIGTERM and `hunt up` waited for it (1 test in ~50 in
    CI, session 17). A handler slower than the poll makes that race certain: the stop must
    still end the main loop within STOP_WITHIN_S (with `stop.set()` alone it waits for the
    rescue, RESCUE_AFTER_S)."""
    from tools.recorder import WAKE_ITEM, Recorder

    rec = Recorder(str(tmp_path / "r.mcap"), "r", "tcp/127.0.0.1:1", None, None)
    rec.open_file()
    fired: list[float] = []

    def slow_stop(signum, frame):
        time.sleep(SLOW_HANDLER_S)
        fired.append(time.monotonic())
        rec.request_stop()

    rescued = threading.Event()

    def rescue():
        if not rescued.wait(RESCUE_AFTER_S):
            rec.inbox.put(WAKE_ITEM)

    old = signal.signal(signal.SIGALRM, slow_stop)
    threading.Thread(target=rescue, daemon=True).start()
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.2)
        rec._loop()
        ended = time.monotonic()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        rescued.set()
        rec.writer.finish({})
    assert fired, "the alarm never fired"
    assert ended - fired[0] < STOP_WITHIN_S, f"the loop ended {ended - fired[0]:.2f} s after the stop"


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
def test_the_recording_is_within_its_size(recorded):
    sc = load_scenario("hunt", duration=20.0)
    mb = recorded["file"].stat().st_size / 1e6 / (sc.run.robots * sc.run.duration_s / 60.0)
    print(f"\n[recorded run] {mb:.3f} MB per robot-minute")
    assert mb <= RECORDED_MB_PER_ROBOT_MINUTE * SIZE_TOLERANCE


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
def test_every_message_decodes_and_every_tick_has_a_scene_with_every_robot(recorded):
    summary, msgs = read_all(recorded["file"])
    classes: dict[int, dict[str, type]] = {}  # schema id -> the classes of the schema the file carries
    counts: dict[str, int] = defaultdict(int)
    truth_by_stamp: dict[int, tuple[int, ...]] = {}
    scene_by_stamp: dict[int, list] = defaultdict(list)
    for schema, channel, m in msgs:
        assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
        if schema.id not in classes:
            classes[schema.id] = (check_official(schema.name, schema.data) if schema.name.startswith("foxglove.")
                                  else HPB.message_classes(schema.data))
        body = classes[schema.id][schema.name].FromString(m.data)  # the official decoder, the file's schema
        assert no_unknown_fields(body), schema.name
        counts[schema.name] += 1
        if schema.name.startswith("hunt.") and schema.name != HPB.LIVELINESS:
            msg = HPB.decode(schema.name, m.data, m.sequence, m.publish_time, classes[schema.id])
            assert type(msg).__name__ == schema.name.removeprefix("hunt.")
        if schema.name == "hunt.Truth":
            truth_by_stamp[m.publish_time] = tuple(body.robots)
        elif channel.topic == F.TOPIC_SCENE:
            scene_by_stamp[m.publish_time].append(body)
    print(f"\n[recorded run] {dict(counts)}")
    assert set(counts) >= {"foxglove.SceneUpdate", "foxglove.FrameTransforms", "foxglove.Log", "hunt.Truth",
                           "hunt.Sense", "hunt.Actuate", "hunt.Estimate", "hunt.Clock", "hunt.Stats",
                           "hunt.LogLine"}
    assert len(truth_by_stamp) == 401
    for stamp, robots in truth_by_stamp.items():
        ids = [{e.id for e in s.entities} for s in scene_by_stamp[stamp]]
        assert any({f"robot/{r}" for r in robots} | {"target"} <= i for i in ids), f"tick stamp {stamp}: {ids}"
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
def test_foxgloves_own_protobuf_decoder_reads_every_message(recorded):
    """mcap-protobuf-support (Foxglove's decoder for protobuf MCAP, as its app decodes: from
    the schema in the file alone) decodes every message of the recording."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    counts: dict[str, int] = defaultdict(int)
    with open(recorded["file"], "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        total = reader.get_summary().statistics.message_count
        for schema, _, _, decoded in reader.iter_decoded_messages():
            assert type(decoded).__name__ == schema.name.rsplit(".", 1)[-1]
            counts[schema.name] += 1
    assert sum(counts.values()) == total and counts["foxglove.SceneUpdate"] >= 401 and counts["hunt.Sense"] > 401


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
def test_every_channel_counts_up_and_the_log_never_goes_back(recorded):
    """Issue 13's two defects: sequences repeated 0 (liveliness, log lines, the waiting clock,
    the recorder's notes) and the recorder's notes could go back in log_time in the file."""
    from mcap.reader import make_reader

    with open(recorded["file"], "rb") as fh:
        in_file = list(make_reader(fh).iter_messages(log_time_order=False))  # the order of the file
    seqs: dict[str, list[int]] = defaultdict(list)
    log_times = []
    for _, channel, m in in_file:
        seqs[channel.topic].append(m.sequence)
        if channel.topic == F.TOPIC_LOG:
            log_times.append(m.log_time)
    assert any(t.endswith("/alive") for t in seqs) and F.TOPIC_LOG in seqs
    for topic, s in seqs.items():
        assert all(b > a for a, b in zip(s, s[1:])) and s[0] > 0, f"{topic}: {s[:10]}"
    assert log_times == sorted(log_times) and len(log_times) >= 3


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
    """Every message of a run as the test saw it: (key, seq, receive ns, payload)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.items: list[tuple[str, int, int, bytes]] = []

    def on_sample(self, sample) -> None:
        now = time.time_ns()
        with self.lock:
            self.items.append((str(sample.key_expr), now, sample.payload.to_bytes()))

    def decoded(self) -> list[tuple[str, str, int, int, int]]:
        """(key, schema, seq, receive ns, protobuf size) of every valid message."""
        out = []
        with self.lock:
            items = list(self.items)
        for key, now, payload in items:
            try:
                msg, seq, _ = P.decode(payload)
            except P.ProtocolError:
                continue
            out.append((key, P.schema_name(msg), seq, now, len(HPB.encode(msg))))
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
    assert summary is not None and summary.chunk_indexes
    assert max(c.uncompressed_size for c in summary.chunk_indexes) <= M.CHUNK_BYTES
    with M.open_recording(g) as r:  # the metadata survived
        assert r.scenario() == load_scenario("hunt", duration=KILL_RUN_S) and r.run == run_name
    kept = {(c.topic, s.name, m.sequence) for s, c, m in msgs if s.name in SENDER_SEQUENCED}
    last_ns = max(m.log_time for _, _, m in msgs)
    sent = [x for x in obs.decoded() if x[1] in SENDER_SEQUENCED]  # each with its sender's sequence
    before_kill = [x for x in sent if x[3] <= t_kill]
    assert kept <= {(k, s, q) for k, s, q, _, _ in sent}, "the file holds messages that were never sent"
    missing_early = [x for x in before_kill if x[3] < last_ns - CLOCK_SKEW_S * 1e9 and (x[0], x[1], x[2]) not in kept]
    assert not missing_early, f"lost messages older than the last recovered one: {missing_early[:5]}"
    lost = [x for x in before_kill if (x[0], x[1], x[2]) not in kept]
    in_flight = sum(x[4] for x in before_kill if x[3] > t_kill - IN_FLIGHT_S * 1e9)
    lost_bytes = sum(x[4] for x in lost)
    print(f"\n[recorder SIGKILLed at t >= {KILL_AT_S} s] sent {len(before_kill)} before the kill, recovered "
          f"{len(kept)}, lost {len(lost)} ({lost_bytes} B protobuf), last log_time {(t_kill - last_ns) / 1e6:.0f} ms "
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
        # the 5th agent warm (tests/warm_agent.py: imports done, it joins on SIGUSR1), as `hunt up`
        # adds one: a cold interpreter's start-up under load is seconds of this run's 20
        newcomer = procs.start("agent", "--id", "4", *common, module="tests.warm_agent")
        wait_for(lambda: WARM_READY in newcomer.stdout() or newcomer.poll() is not None, RUN_TIMEOUT_S,
                 "the warm 5th agent", detail=lambda: newcomer.stderr()[-3000:])
        wait_for(lambda: (c := box.get("clock")) is not None and c.t_s >= JOIN_AT_S, RUN_TIMEOUT_S, "the clock")
        newcomer.signal(signal.SIGUSR1)
        wait_for(lambda: 4 in box["clock"].robots and box["clock"].t_s >= LEAVE_AT_S, RUN_TIMEOUT_S,
                 "robot 4 to join and the clock to pass the leave time")
        t_kill = box["clock"].t_s
        agents[1].signal(signal.SIGKILL)
        wait_for(lambda: 1 not in box["clock"].robots or world.poll() is not None, RUN_TIMEOUT_S,
                 "robot 1 to leave")
        assert 1 not in box["clock"].robots, (
            f"the run ended (t = {box['clock'].t_s:g} s) before robot 1, killed at t = {t_kill:g} s, left")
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
    for topic in ("sense", "actuate", "estimate"):  # actuate carries the radio broadcast
        assert P.key_robot(run_name, 4, topic) in {c.topic for c in summary.channels.values()}
    dels = [d.id for s, c, m in msgs if c.topic == F.TOPIC_SCENE for d in fox(F.TOPIC_SCENE, m.data).deletions]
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
        last_k = max(M.decode_message(m).k for m in recovered.messages() if m.schema == "hunt.Truth")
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
