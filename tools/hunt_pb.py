"""Protobuf encoding of the hunt.* raw channels of a recording (MCAP message encoding and
schema encoding "protobuf", the schema a FileDescriptorSet built at import from the protocol's
dataclasses; no protoc, no generated code).

One file "hunt.proto", package "hunt", syntax proto3; one message per protocol type
(hunt.Sense, hunt.Truth, ...) plus hunt.Liveliness (made by the recorder) and the helper
messages below. Field numbers follow the dataclass field order (1, 2, ...). Type mapping:
    int                     int64
    float                   double, or float (32 bit) in the types of SINGLE_PRECISION
    bool / str              bool / string
    dict                    string holding the JSON text (JoinReply.scenario)
    tuple[float, ...]       repeated double (packed); a fixed pair that may be None
                            (Sense.camera, Sense.tracer) is empty when None
    tuple[int, ...]         repeated int64 (packed)
    tuple[tuple[float..]..] repeated hunt.Row {repeated double values = 1}
                            (hunt.FloatRow {repeated float values = 1} in SINGLE_PRECISION types)
    tuple[Reception, ...]   repeated hunt.Reception {sender, rss, psi, theta, v, phi, tau1, tau2}
    Truth.events            repeated hunt.Event {double t_s = 1; int64 robot = 2; string kind = 3}
    Truth.contacts          repeated hunt.Contact {double t_s = 1; int64 a = 2; int64 b = 3; double speed = 4}
                            (a or b = -1: the target)
Every scalar field is written, zeros too (a reader sees exactly the value sent, -0.0 and NaN
included). The writer is hand-rolled (struct); the reader is the protobuf package's decoder,
so every read checks the writer against the official implementation.

Precision: SINGLE_PRECISION types are the sensor messages (hunt.Sense: what the world measured
for an agent, every value carrying sensor noise; hunt.Radio: an agent's noisy broadcast).
Their floats are stored as 32-bit floats: a relative step of 6e-8, i.e. at least 10^4 times
finer than the smallest noise standard deviation of the scenario ([sensors] sigma_* >= 0.01 on
values of order 1-100). Truth, Estimate, Actuate, Clock and Stats keep every bit (64-bit):
`hunt report` computes from Truth, Estimate and Stats alone, so it gives the numbers the run
gave. (docs/ARCHITECTURE.md "Recordings" has the measured sizes.)
"""

from __future__ import annotations

import dataclasses
import json
import struct
import types
import typing

import msgpack
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from agent import protocol as P
from agent.estimate import Reception

PACKAGE = "hunt"
FILE_NAME = "hunt.proto"
ENCODING = "protobuf"
LIVELINESS = "hunt.Liveliness"
SINGLE_PRECISION = frozenset({"Sense", "Radio"})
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
    for rec, ftype in (("Reception", dbl), ("FloatReception", flt)):
        m = fd.message_type.add(name=rec)
        _field(m, "sender", 1, _FD.TYPE_INT64)
        for i, name in enumerate(_RECEPTION_FIELDS[1:], start=2):
            _field(m, name, i, ftype)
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
                _field(m, name, number, real, rep)
            elif kind == _INTS:
                _field(m, name, number, _FD.TYPE_INT64, rep)
            elif kind == _ROWS:
                _field(m, name, number, _FD.TYPE_MESSAGE, rep, ".hunt.FloatRow" if single else ".hunt.Row")
            elif kind == _RECEPTIONS:
                _field(m, name, number, _FD.TYPE_MESSAGE, rep,
                       ".hunt.FloatReception" if single else ".hunt.Reception")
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

        def rows(v) -> bytes:
            out = []
            for row in v:
                n = size * len(row)
                inner = b"\x0a" + _varint(n) + struct.pack(f"<{len(row)}{fmt}", *row) if row else b""
                out.append(ltag + _varint(len(inner)) + inner)
            return b"".join(out)
        return rows
    if kind == _RECEPTIONS:
        # sender (field 1, varint), then rss, psi, theta, v, phi, tau1, tau2 (fields 2..8)
        assert len(_RECEPTION_FIELDS) == 8, _RECEPTION_FIELDS
        tags = [(i << 3) | wire for i in range(2, 9)]
        tail = struct.Struct("<" + ("B" + fmt) * 7)
        small = struct.Struct("<BBBB" + ("B" + fmt) * 7)  # the whole record of a sender < 128
        small_len = 2 + tail.size
        t2, t3, t4, t5, t6, t7, t8 = tags
        tag0 = ltag[0]

        def receptions(v) -> bytes:
            out = []
            for r in v:
                if 0 <= r.sender < 128:
                    out.append(small.pack(tag0, small_len, 0x08, r.sender, t2, r.rss, t3, r.psi, t4, r.theta,
                                          t5, r.v, t6, r.phi, t7, r.tau1, t8, r.tau2))
                else:
                    body = b"\x08" + _varint(r.sender) + tail.pack(t2, r.rss, t3, r.psi, t4, r.theta, t5, r.v,
                                                                   t6, r.phi, t7, r.tau1, t8, r.tau2)
                    out.append(ltag + _varint(len(body)) + body)
            return b"".join(out)
        return receptions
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


def _compile(type_name: str):
    """A function msg -> bytes for protocol type `type_name`."""
    single = type_name in SINGLE_PRECISION
    getters = []
    writers = []
    for number, (name, kind) in enumerate(KINDS[type_name], start=1):
        getters.append(name)
        writers.append(_field_writer(kind, name, number, single))
    pairs = tuple(zip(getters, writers))

    def encode(msg) -> bytes:
        return b"".join([w(getattr(msg, name)) for name, w in pairs])

    return encode


_ENCODERS = {name: _compile(name) for name in KINDS}


class _Alive:
    __slots__ = ("alive",)

    def __init__(self, alive: bool):
        self.alive = alive


def encode(msg) -> bytes:
    """The protobuf bytes of a (decoded, valid) protocol message. OverflowError / ValueError
    for what protobuf cannot hold (an integer beyond 64 bits)."""
    return _ENCODERS[type(msg).__name__](msg)


def encode_liveliness(alive: bool) -> bytes:
    return _ENCODERS["Liveliness"](_Alive(alive))


# ------------------------------------------------------------------------------ reading


def _wire(type_name: str, pb) -> dict:
    body = {}
    for name, kind in KINDS[type_name]:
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
