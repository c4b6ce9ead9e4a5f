"""Protobuf encoding of the hunt.* raw channels of a recording (MCAP message encoding and
schema encoding "protobuf", the schema a FileDescriptorSet built at import from the protocol's
dataclasses; no protoc, no generated code). This is recording format 3 (tools/mcap_io.py);
files of format 2 carry their own FileDescriptorSet and are read with it (`decode(...,
classes)`; their hunt.Sense has a list of hunt.FloatReception, read by the generic path below).

One file "hunt.proto", package "hunt", syntax proto3; one message per protocol type
(hunt.Sense, hunt.Truth, ...) plus hunt.Liveliness (made by the recorder) and the helper
messages below. Field numbers follow the dataclass field order (1, 2, ...), except in
hunt.Sense (below). Type mapping:
    int                     int64
    float                   double, or float (32 bit) in the types of SINGLE_PRECISION
    bool / str              bool / string
    dict                    string holding the JSON text (JoinReply.scenario)
    tuple[float, ...]       repeated double (packed); a fixed pair that may be None is empty
                            when None
    tuple[int, ...]         repeated int64 (packed)
    tuple[tuple[float..]..] repeated hunt.Row {repeated double values = 1}
                            (hunt.FloatRow {repeated float values = 1} in SINGLE_PRECISION types)
    Truth.events            repeated hunt.Event {double t_s = 1; int64 robot = 2; string kind = 3}
    Truth.contacts          repeated hunt.Contact {double t_s = 1; int64 a = 2; int64 b = 3; double speed = 4}
                            (a or b = -1: the target)
Every scalar field is written, zeros too (a reader sees exactly the value sent, -0.0 and NaN
included). The writer is hand-rolled (struct; hunt.Sense's reception columns go through the
protobuf package's encoder); the reader is the protobuf package's decoder, so every read
checks the writer against the official implementation.

hunt.Sense is stored by columns, its noisy values as scaled integers (SENSE_HEAD, NOISY_COLUMNS):
    robot 1, k 2, t_s 3 (double), theta 4, v 5, phi 6 (float: the robot's own state, exact),
    tau_prev 7, u_prev 8 (repeated float), n_alive 9, steps 10 (hunt.SenseSteps),
    reception_sender 11 (repeated int64), then for each noisy column NAME of NOISY_COLUMNS
    (camera_range, camera_bearing, tracer_x, tracer_y, reception_rss ... reception_tau2,
    proximity_range, proximity_bearing) two fields: NAME_q (repeated sint64) and NAME
    (repeated float). The i-th value of column NAME is NAME_q[i] x steps.NAME when
    steps.NAME > 0, else NAME[i] (a 32-bit float); the other field is empty. Receptions are
    row i of the reception_* columns (sender reception_sender[i]); the camera and the tracer
    are columns of 0 or 1 value (None: 0); proximity returns are rows of proximity_range,
    proximity_bearing.

Precision (a recording choice; the wire between processes is float64 throughout):
  * quantized: the noisy sensor values of hunt.Sense (radio receptions, camera, tracer,
    proximity: true value + Table 1 noise drawn by the world). Column NAME is stored on a
    grid of step = the largest power of two <= sigma / NOISE_STEP_FRACTION (sigma: its
    [sensors] noise standard deviation in the recorder's scenario), i.e. between sigma/16 and
    sigma/8: the rounding's rms error is <= step / sqrt(12) <= sigma / 27.7, which adds at
    most 0.07 % to the noise's standard deviation. A column whose sigma gives a step below
    MIN_STEP (sigma < 7.6e-6: noise-free sensors), a recorder without a scenario, or a
    message whose value would need |NAME_q| > MAX_Q, is stored as 32-bit floats instead
    (steps.NAME = 0). Every stored value is a 32-bit float exactly (|q| <= 2^24).
  * 32-bit floats (SINGLE_PRECISION): the rest of hunt.Sense (the robot's own theta, v, phi,
    tau_prev, u_prev), hunt.Radio and Actuate.radio (an agent's broadcast payload) and hunt.Estimate (the filter
    outputs: relative step 6e-8, the filters' errors are ~1e-2 m). The run's estimate errors
    are defined on the estimates rounded to 32 bits (tools/runlog.round_estimates), so
    `hunt sim`, `hunt up` and `hunt report` print the same numbers.
  * 64-bit, every bit: Truth, Actuate (but its radio), Clock, Stats (`hunt report` computes from Truth,
    Estimate and Stats alone).
(docs/ARCHITECTURE.md "Recording"; docs/BENCHMARKS.md "Recording size" has the sizes.)
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
import types
import typing

import msgpack
import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from agent import protocol as P
from agent.estimate import Reception, Receptions

PACKAGE = "hunt"
FILE_NAME = "hunt.proto"
ENCODING = "protobuf"
LIVELINESS = "hunt.Liveliness"
SINGLE_PRECISION = frozenset({"Sense", "Radio", "Estimate"})
# single fields at 32 bits in a type that is otherwise 64-bit: Actuate's radio broadcast (the
# payload hunt.Radio held at 32 bits before issue 15 moved it into the actuate message)
SINGLE_FIELDS = frozenset({("Actuate", "radio")})
SENSE_STEPS = "SenseSteps"
NOISE_STEP_FRACTION = 8  # a noisy column's step: the largest power of two <= sigma / this
MIN_STEP = 2.0**-20  # a smaller step (sigma < 7.6e-6): the column is stored as 32-bit floats
MAX_STEP = 2.0**20  # a reader refuses steps outside [MIN_STEP, MAX_STEP] or not a power of two
MAX_Q = 1 << 24  # |scaled integer| at most: every stored value is then a 32-bit float exactly
# hunt.Sense's noisy columns (name, [sensors] noise sigma of its values), in field order
NOISY_COLUMNS = (
    ("camera_range", "sigma_R"), ("camera_bearing", "sigma_psi_cam"),
    ("tracer_x", "sigma_tracer_x"), ("tracer_y", "sigma_tracer_y"),
    ("reception_rss", "sigma_p"), ("reception_psi", "sigma_psi"), ("reception_theta", "sigma_theta"),
    ("reception_v", "sigma_v"), ("reception_phi", "sigma_phi"), ("reception_tau1", "sigma_tau"),
    ("reception_tau2", "sigma_tau"),
    ("proximity_range", "sigma_prox_R"), ("proximity_bearing", "sigma_prox_psi"),
)
# hunt.Sense: (name, number, type) of its fields before the noisy columns
SENSE_HEAD = (("robot", 1, "int64"), ("k", 2, "int64"), ("t_s", 3, "double"), ("theta", 4, "float"),
              ("v", 5, "float"), ("phi", 6, "float"), ("tau_prev", 7, "floats"), ("u_prev", 8, "floats"),
              ("n_alive", 9, "int64"), ("steps", 10, "steps"), ("reception_sender", 11, "ints"))
_FIRST_COLUMN = 12  # column i: NAME_q = 12 + 2 i, NAME = 13 + 2 i
NO_STEPS = (0.0,) * len(NOISY_COLUMNS)  # every noisy column as 32-bit floats
_U64 = (1 << 64) - 1
_RECEPTION_FIELDS = Reception._fields
_EVENT_FIELDS = (("t_s", "double"), ("robot", "int64"), ("kind", "string"))
_CONTACT_FIELDS = (("t_s", "double"), ("a", "int64"), ("b", "int64"), ("speed", "double"))
_ROW_FIELDS = {("Truth", "events")}  # heterogeneous tuples: hunt.Event
_CONTACT_ROWS = {("Truth", "contacts")}  # (t_s, body a, body b, relative speed): hunt.Contact

# field kinds
_INT, _BOOL, _FLOAT, _STR, _JSON, _FLOATS, _OPT_FLOATS, _INTS, _ROWS, _RECEPTIONS, _EVENTS, _CONTACTS = range(12)
_FD = descriptor_pb2.FieldDescriptorProto


def _kind(type_name: str, name: str, tp) -> int:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and _kind(type_name, name, args[0]) == _FLOATS:
            return _OPT_FLOATS
        raise TypeError(f"no protobuf mapping for {type_name}.{name}: {tp!r}")
    if origin is tuple:
        args = typing.get_args(tp)
        item = args[0]
        if len(args) == 2 and args[1] is Ellipsis:
            if item is float:
                return _FLOATS
            if item is int:
                return _INTS
            if item is Reception:
                return _RECEPTIONS
            if (type_name, name) in _ROW_FIELDS:
                return _EVENTS
            if (type_name, name) in _CONTACT_ROWS:
                return _CONTACTS
            if typing.get_origin(item) is tuple and all(a in (float, Ellipsis) for a in typing.get_args(item)):
                return _ROWS
        elif all(a is float for a in args):
            return _FLOATS
        raise TypeError(f"no protobuf mapping for {type_name}.{name}: {tp!r}")
    if tp is Receptions:
        return _RECEPTIONS
    simple = {int: _INT, bool: _BOOL, float: _FLOAT, str: _STR, dict: _JSON}
    if tp in simple:
        return simple[tp]
    raise TypeError(f"no protobuf mapping for {type_name}.{name}: {tp!r}")


def _fields(cls) -> list[tuple[str, int]]:
    hints = typing.get_type_hints(cls)
    return [(f.name, _kind(cls.__name__, f.name, hints[f.name])) for f in dataclasses.fields(cls)]


# (type name -> [(field, kind)]) of every protocol type, and the recorder's liveliness message
KINDS: dict[str, list[tuple[str, int]]] = {name: _fields(cls) for name, cls in P.MESSAGE_TYPES.items()}
KINDS["Liveliness"] = [("alive", _BOOL)]


# ------------------------------------------------------------------------------ the schema


def _field(msg, name: str, number: int, ftype: int, label: int = _FD.LABEL_OPTIONAL, type_name: str = "") -> None:
    f = msg.field.add(name=name, number=number, type=ftype, label=label)
    if type_name:
        f.type_name = type_name


def _file() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name=FILE_NAME, package=PACKAGE, syntax="proto3")
    rep, dbl, flt = _FD.LABEL_REPEATED, _FD.TYPE_DOUBLE, _FD.TYPE_FLOAT
    for row, ftype in (("Row", dbl), ("FloatRow", flt)):
        _field(fd.message_type.add(name=row), "values", 1, ftype, rep)
    st = fd.message_type.add(name=SENSE_STEPS)
    for i, (name, _) in enumerate(NOISY_COLUMNS, start=1):
        _field(st, name, i, dbl)
    ev = fd.message_type.add(name="Event")
    for i, (name, t) in enumerate(_EVENT_FIELDS, start=1):
        _field(ev, name, i, {"double": dbl, "int64": _FD.TYPE_INT64, "string": _FD.TYPE_STRING}[t])
    ct = fd.message_type.add(name="Contact")
    for i, (name, t) in enumerate(_CONTACT_FIELDS, start=1):
        _field(ct, name, i, {"double": dbl, "int64": _FD.TYPE_INT64}[t])
    for type_name, kinds in KINDS.items():
        single = type_name in SINGLE_PRECISION
        real = flt if single else dbl
        m = fd.message_type.add(name=type_name)
        if type_name == "Sense":
            types_ = {"int64": (_FD.TYPE_INT64, 0), "double": (dbl, 0), "float": (flt, 0), "floats": (flt, rep),
                      "ints": (_FD.TYPE_INT64, rep)}
            for name, number, t in SENSE_HEAD:
                if t == "steps":
                    _field(m, name, number, _FD.TYPE_MESSAGE, type_name=f".{PACKAGE}.{SENSE_STEPS}")
                else:
                    ftype, label = types_[t]
                    _field(m, name, number, ftype, label or _FD.LABEL_OPTIONAL)
            for i, (name, _) in enumerate(NOISY_COLUMNS):
                _field(m, f"{name}_q", _FIRST_COLUMN + 2 * i, _FD.TYPE_SINT64, rep)
                _field(m, name, _FIRST_COLUMN + 2 * i + 1, flt, rep)
            continue
        for number, (name, kind) in enumerate(kinds, start=1):
            if kind == _INT:
                _field(m, name, number, _FD.TYPE_INT64)
            elif kind == _BOOL:
                _field(m, name, number, _FD.TYPE_BOOL)
            elif kind == _FLOAT:
                _field(m, name, number, real)
            elif kind in (_STR, _JSON):
                _field(m, name, number, _FD.TYPE_STRING)
            elif kind in (_FLOATS, _OPT_FLOATS):
                _field(m, name, number, flt if (type_name, name) in SINGLE_FIELDS else real, rep)
            elif kind == _INTS:
                _field(m, name, number, _FD.TYPE_INT64, rep)
            elif kind == _ROWS:
                _field(m, name, number, _FD.TYPE_MESSAGE, rep, ".hunt.FloatRow" if single else ".hunt.Row")
            elif kind == _EVENTS:
                _field(m, name, number, _FD.TYPE_MESSAGE, rep, ".hunt.Event")
            elif kind == _CONTACTS:
                _field(m, name, number, _FD.TYPE_MESSAGE, rep, ".hunt.Contact")
    return fd


FILE = _file()
SCHEMA_DATA = descriptor_pb2.FileDescriptorSet(file=[FILE]).SerializeToString(deterministic=True)


def schema_name(type_name: str) -> str:
    return f"{PACKAGE}.{type_name}"


def message_classes(schema_data: bytes) -> dict[str, type]:
    """Full message name -> protobuf class, of every message of a FileDescriptorSet."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    out = {}
    for f in fds.file:
        for m in f.message_type:
            full = f"{f.package}.{m.name}" if f.package else m.name
            out[full] = message_factory.GetMessageClass(pool.FindMessageTypeByName(full))
    return out


_CLASSES = message_classes(SCHEMA_DATA)


# ------------------------------------------------------------------------------ writing

_BYTES = [bytes((i,)) for i in range(128)]


def _varint(n: int) -> bytes:
    if 0 <= n < 128:
        return _BYTES[n]
    if not -(1 << 63) <= n < (1 << 64):
        raise OverflowError(f"integer {n} does not fit in 64 bits")
    n &= _U64
    out = bytearray()
    while n >= 128:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _len_field(tag: bytes, body: bytes) -> bytes:
    return tag + _varint(len(body)) + body


def _field_writer(kind: int, name: str, number: int, single: bool):
    """A function value -> bytes for one field (b"" for an empty repeated field)."""
    fmt = "f" if single else "d"
    wire = 5 if single else 1  # 32-bit / 64-bit
    ltag = _BYTES[(number << 3) | 2]  # length-delimited
    if kind == _FLOAT:
        scalar, tag = struct.Struct("<B" + fmt), (number << 3) | wire
        return lambda v: scalar.pack(tag, v)
    if kind == _INT:
        vtag = _BYTES[number << 3]
        return lambda v: vtag + _varint(v)
    if kind == _BOOL:
        yes, no = _BYTES[number << 3] + b"\x01", _BYTES[number << 3] + b"\x00"
        return lambda v: yes if v else no
    if kind in (_FLOATS, _OPT_FLOATS):
        size = struct.calcsize(fmt)
        return lambda v: ltag + _varint(size * len(v)) + struct.pack(f"<{len(v)}{fmt}", *v) if v else b""
    if kind == _INTS:
        return lambda v: _len_field(ltag, b"".join(map(_varint, v))) if v else b""
    if kind == _STR:
        return lambda v: _len_field(ltag, v.encode())
    if kind == _JSON:
        return lambda v: _len_field(ltag, json.dumps(v, allow_nan=False, separators=(",", ":")).encode())
    if kind == _ROWS:
        size = struct.calcsize(fmt)
        heads: dict[int, tuple[bytes, struct.Struct]] = {}  # row length -> (its tags and lengths, packer)

        def head(n: int) -> tuple[bytes, struct.Struct]:
            if n not in heads:
                inner = size * n + 1 + len(_varint(size * n)) if n else 0
                heads[n] = (ltag + _varint(inner) + (b"\x0a" + _varint(size * n) if n else b""),
                            struct.Struct(f"<{n}{fmt}"))
            return heads[n]

        def rows(v) -> bytes:
            out = []
            for row in v:
                h = heads.get(len(row)) or head(len(row))
                out.append(h[0] + h[1].pack(*row))
            return b"".join(out)
        return rows
    if kind == _EVENTS:
        head = struct.Struct("<Bd")

        def events(v) -> bytes:
            return b"".join(_len_field(ltag, head.pack(0x09, t_s) + b"\x10" + _varint(robot)
                                       + _len_field(b"\x1a", what.encode())) for t_s, robot, what in v)
        return events
    if kind == _CONTACTS:
        first, last = struct.Struct("<Bd"), struct.Struct("<Bd")

        def contacts(v) -> bytes:
            return b"".join(_len_field(ltag, first.pack(0x09, t_s) + b"\x10" + _varint(a) + b"\x18" + _varint(b)
                                       + last.pack(0x21, speed)) for t_s, a, b, speed in v)
        return contacts
    raise TypeError(f"no writer for field {name} of kind {kind}")


def sense_steps(sensors=None) -> tuple[float, ...]:
    """The step of each of hunt.Sense's NOISY_COLUMNS for a scenario's [sensors] (an
    agent.params.SensorParams): the largest power of two <= sigma / NOISE_STEP_FRACTION, or 0
    (32-bit floats) where that is below MIN_STEP, and everywhere without sensors (None)."""
    if sensors is None:
        return NO_STEPS
    out = []
    for _, attr in NOISY_COLUMNS:
        sigma = float(getattr(sensors, attr))
        step = 2.0 ** math.floor(math.log2(sigma / NOISE_STEP_FRACTION)) if sigma > 0 and math.isfinite(sigma) else 0.0
        out.append(step if MIN_STEP <= step <= MAX_STEP else 0.0)
    return tuple(out)


def _packed_sint(tag: bytes, qs: list[int]) -> bytes:
    body = b"".join([_varint((q << 1) ^ (q >> 63)) for q in qs])  # zigzag
    return tag + _varint(len(body)) + body


def _packed_float(tag: bytes, vals) -> bytes:
    return tag + _varint(4 * len(vals)) + struct.pack(f"<{len(vals)}f", *vals)


def _tag(number: int, wire: int) -> bytes:
    return _varint((number << 3) | wire)


def _compile_sense():
    """A function (Sense, steps) -> bytes (hunt.Sense by columns, module docstring)."""
    head = struct.Struct("<BdBfBfBf")  # t_s (3), theta (4), v (5), phi (6)
    t3, t4, t5, t6 = (3 << 3) | 1, (4 << 3) | 5, (5 << 3) | 5, (6 << 3) | 5
    tau_w, u_w = _field_writer(_FLOATS, "tau_prev", 7, True), _field_writer(_FLOATS, "u_prev", 8, True)
    steps_tag = _tag(10, 2)
    q_tags = [_tag(_FIRST_COLUMN + 2 * i, 2) for i in range(len(NOISY_COLUMNS))]
    f_tags = [_tag(_FIRST_COLUMN + 2 * i + 1, 2) for i in range(len(NOISY_COLUMNS))]
    step_fmt = struct.Struct("<" + "Bd" * len(NOISY_COLUMNS))
    step_tags = [(i << 3) | 1 for i in range(1, len(NOISY_COLUMNS) + 1)]
    steps_body_cache: dict[tuple, bytes] = {}
    names = _RECEPTION_FIELDS[1:]
    assert names == ("rss", "psi", "theta", "v", "phi", "tau1", "tau2"), names

    def steps_field(steps: tuple) -> bytes:
        out = steps_body_cache.get(steps)
        if out is None:
            body = step_fmt.pack(*(x for pair in zip(step_tags, steps) for x in pair))
            out = steps_body_cache[steps] = steps_tag + _varint(len(body)) + body
            if len(steps_body_cache) > 64:
                steps_body_cache.clear()
        return out

    cls = _CLASSES[f"{PACKAGE}.Sense"]  # the receptions' columns: quantized by numpy, written by upb
    first_rx = [n for n, _ in NOISY_COLUMNS].index("reception_rss")
    rx = range(first_rx, first_rx + len(names))
    rx_q = [f"{NOISY_COLUMNS[i][0]}_q" for i in rx]
    rx_f = [NOISY_COLUMNS[i][0] for i in rx]
    inv_cache: dict[tuple, np.ndarray] = {}

    f1 = struct.Struct("<Bf")  # the body of a 1-value float column: length 4, the float

    def small(i: int, vals, steps: tuple, parts: list) -> bool:
        """Column i (camera, tracer, proximity: a few values) into parts; False: it was to be
        quantized but did not fit, it is floats."""
        step = steps[i]
        if step:
            if len(vals) == 1:
                q = round(vals[0] / step)
                if -MAX_Q <= q <= MAX_Q:
                    z = _varint((q << 1) ^ (q >> 63))
                    parts.append(q_tags[i] + _BYTES[len(z)] + z)
                    return True
            else:
                inv = 1.0 / step
                qs = [round(x * inv) for x in vals]
                if max(qs) <= MAX_Q and min(qs) >= -MAX_Q:
                    parts.append(_packed_sint(q_tags[i], qs))
                    return True
        parts.append(f_tags[i] + f1.pack(4, vals[0]) if len(vals) == 1 else _packed_float(f_tags[i], vals))
        return not step

    def encode(msg, steps: tuple = NO_STEPS) -> bytes:
        cam, tr, prox = msg.camera, msg.tracer, msg.proximity
        used = list(steps)
        parts = []
        smalls = []
        if cam is not None:
            smalls += [(0, (cam[0],)), (1, (cam[1],))]
        if tr is not None:
            smalls += [(2, (tr[0],)), (3, (tr[1],))]
        if prox:
            smalls += [(len(NOISY_COLUMNS) - 2, [p[0] for p in prox]), (len(NOISY_COLUMNS) - 1, [p[1] for p in prox])]
        for i, vals in smalls:
            if not small(i, vals, steps, parts):
                used[i] = 0.0  # too large for the grid: 32-bit floats
        rs = msg.receptions
        if rs:
            a = rs.array[:, 1:]  # rss, psi, theta, v, phi, tau1, tau2 (estimate.Receptions)
            key = steps[first_rx:first_rx + len(names)]
            inv = inv_cache.get(key)
            if inv is None:
                inv = inv_cache[key] = np.array([1.0 / x if x else 0.0 for x in key])
                if len(inv_cache) > 64:
                    inv_cache.clear()
            q = np.rint(a * inv)
            fits = (np.abs(q).max(axis=0) <= MAX_Q).tolist()
            qcols = q.astype(np.int64).T.tolist()
            pb = cls(reception_sender=rs.senders())
            for j, i in enumerate(rx):
                if steps[i] and fits[j]:
                    getattr(pb, rx_q[j]).extend(qcols[j])
                else:
                    getattr(pb, rx_f[j]).extend(a[:, j].tolist())
                    used[i] = 0.0
            parts.append(pb.SerializeToString())
        out = [
            b"\x08", _varint(msg.robot), b"\x10", _varint(msg.k),
            head.pack(t3, msg.t_s, t4, msg.theta, t5, msg.v, t6, msg.phi),
            tau_w(msg.tau_prev), u_w(msg.u_prev), b"\x48", _varint(msg.n_alive), steps_field(tuple(used)),
        ]
        return b"".join(out + parts)

    return encode


def _compile(type_name: str):
    """A function msg -> bytes for protocol type `type_name`."""
    if type_name == "Sense":
        return _compile_sense()
    single = type_name in SINGLE_PRECISION
    getters = []
    writers = []
    for number, (name, kind) in enumerate(KINDS[type_name], start=1):
        getters.append(name)
        writers.append(_field_writer(kind, name, number, single or (type_name, name) in SINGLE_FIELDS))
    pairs = tuple(zip(getters, writers))

    def encode(msg, steps=None) -> bytes:
        return b"".join([w(getattr(msg, name)) for name, w in pairs])

    return encode


_ENCODERS = {name: _compile(name) for name in KINDS}


class _Alive:
    __slots__ = ("alive",)

    def __init__(self, alive: bool):
        self.alive = alive


def encode(msg, steps: tuple = NO_STEPS) -> bytes:
    """The protobuf bytes of a (decoded, valid) protocol message; `steps` (sense_steps) the
    grid of a hunt.Sense's noisy columns (default: none, 32-bit floats). OverflowError /
    ValueError for what protobuf cannot hold (an integer beyond 64 bits)."""
    return _ENCODERS[type(msg).__name__](msg, steps)


def encode_liveliness(alive: bool) -> bytes:
    return _ENCODERS["Liveliness"](_Alive(alive))


# ------------------------------------------------------------------------------ reading


def _bad(name: str, what: str) -> P.ProtocolError:
    return P.ProtocolError(f"field '{name}': {what}")


def _column(pb, steps, name: str) -> list[float]:
    """The values of noisy column `name` of a hunt.Sense (format 3)."""
    q, f = getattr(pb, f"{name}_q"), getattr(pb, name)
    if not len(q):
        return list(f)
    if len(f):
        raise _bad(name, "both scaled integers and floats")
    step = getattr(steps, name)
    if not (MIN_STEP <= step <= MAX_STEP and math.frexp(step)[0] == 0.5):
        raise _bad(f"steps.{name}", f"not a power of two in [2^-20, 2^20], got {step!r}")
    if max(q) > MAX_Q or min(q) < -MAX_Q:
        raise _bad(f"{name}_q", f"magnitude above {MAX_Q}")
    return [x * step for x in q]


def _sense_columns(pb) -> dict:
    """The wire body of a hunt.Sense stored by columns (format 3, module docstring)."""
    steps = pb.steps
    col = {name: _column(pb, steps, name) for name, _ in NOISY_COLUMNS}
    body = {name: getattr(pb, name) for name in ("robot", "k", "t_s", "theta", "v", "phi", "n_alive")}
    body["tau_prev"], body["u_prev"] = list(pb.tau_prev), list(pb.u_prev)
    for key, (a, b) in (("camera", ("camera_range", "camera_bearing")), ("tracer", ("tracer_x", "tracer_y"))):
        n = len(col[a])
        if n != len(col[b]) or n > 1:
            raise _bad(key, f"columns {a} and {b} of {n} and {len(col[b])} values (0 or 1 each)")
        body[key] = [col[a][0], col[b][0]] if n else None
    senders = list(pb.reception_sender)
    names = [f"reception_{f}" for f in _RECEPTION_FIELDS[1:]]
    for name in names:
        if len(col[name]) != len(senders):
            raise _bad(name, f"{len(col[name])} values for {len(senders)} senders")
    body["receptions"] = [list(r) for r in zip(senders, *(col[n] for n in names))]
    pr, pb_ = col["proximity_range"], col["proximity_bearing"]
    if len(pr) != len(pb_):
        raise _bad("proximity_bearing", f"{len(pb_)} values for {len(pr)} ranges")
    body["proximity"] = [[r, b] for r, b in zip(pr, pb_)]
    return body


# the defaults of the protocol's fields that have one: a field added after a file was written
# is absent from the schema that file carries, and reads as its default
_DEFAULTS = {name: {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}
             for name, cls in P.MESSAGE_TYPES.items()}


def _wire(type_name: str, pb) -> dict:
    present = pb.DESCRIPTOR.fields_by_name
    if type_name == "Sense" and "receptions" not in present:
        return _sense_columns(pb)
    body = {}
    for name, kind in KINDS[type_name]:
        if name not in present:  # a file older than the field
            defaults = _DEFAULTS.get(type_name, {})
            if name not in defaults:
                raise _bad(name, "not in the schema the file carries")
            d = defaults[name]
            body[name] = [list(x) if isinstance(x, tuple) else x for x in d] if isinstance(d, tuple) else d
            continue
        v = getattr(pb, name)
        if kind in (_INT, _BOOL, _FLOAT, _STR):
            body[name] = v
        elif kind == _FLOATS or kind == _INTS:
            body[name] = list(v)
        elif kind == _OPT_FLOATS:
            body[name] = list(v) if len(v) else None
        elif kind == _ROWS:
            body[name] = [list(r.values) for r in v]
        elif kind == _RECEPTIONS:
            body[name] = [[getattr(r, f) for f in _RECEPTION_FIELDS] for r in v]
        elif kind == _EVENTS:
            body[name] = [[e.t_s, e.robot, e.kind] for e in v]
        elif kind == _CONTACTS:
            body[name] = [[c.t_s, c.a, c.b, c.speed] for c in v]
        elif kind == _JSON:
            try:
                body[name] = json.loads(v) if v else None
            except (ValueError, RecursionError) as exc:
                raise P.ProtocolError(f"field '{name}': not JSON ({type(exc).__name__})") from None
    return body


def decode(schema: str, data: bytes, seq: int = 0, stamp_ns: int = 0, classes: dict | None = None):
    """The protocol message of a hunt.* protobuf body, validated by `protocol.decode` (the same
    checks as a message off the wire). Raises protocol.ProtocolError naming what is wrong."""
    type_name = schema.removeprefix(f"{PACKAGE}.")
    cls = (classes or _CLASSES).get(schema)
    if cls is None or type_name not in P.MESSAGE_TYPES:
        raise P.ProtocolError(f"field '<message>': no protocol message type {schema!r}")
    try:
        pb = cls.FromString(data)
    except Exception as exc:  # google.protobuf.message.DecodeError and what upb raises
        raise P.ProtocolError(f"field '<message>': not a valid {schema} ({type(exc).__name__}: {exc})"[:200]) from None
    body = _wire(type_name, pb)
    envelope = {"schema": schema, "version": P.SCHEMA_VERSION, "seq": int(seq), "stamp_ns": int(stamp_ns)}
    try:
        packed = msgpack.packb({**envelope, **body}, use_bin_type=True)
    except (OverflowError, ValueError, TypeError, RecursionError) as exc:
        raise P.ProtocolError(f"field '<message>': not a protocol value ({type(exc).__name__}: {exc})"[:200]) from None
    msg, _, _ = P.decode(packed)
    return msg


def decode_liveliness(data: bytes) -> bool:
    return bool(_CLASSES[LIVELINESS].FromString(data).alive)
