"""The MCAP recording format of huntswarm: writing, reading back, checking and recovering.

No zenoh here (the recorder process is tools/recorder.py); everything works on a path or any
binary stream, so the tests write to io.BytesIO and read back (STYLE.md 13).

Layout of a recording (one run):
    header            profile "" (no well-known profile), library "huntswarm <v> / mcap-python <v>"
    metadata          "huntswarm": format, format_version, schema_version, package_version,
                      git_commit, run, clock, seed, scenario_name, scenario_json, scenario_toml,
                      started_ns  -- written right after the header, before any chunk
    chunks            zstd, at most CHUNK_BYTES (64 KiB) of records each (one record larger
                      than that gets a chunk of its own); a chunk is closed and flushed to the
                      OS when the next record would not fit, or FLUSH_INTERVAL_S after its
                      first message, so a killed recorder loses at most its open chunk
    metadata          "huntswarm.end": counts, written by a clean finish only
    summary           schemas, channels, statistics, chunk and metadata indexes (no message
                      indexes: optional in MCAP, 9 % of a 16-robot file)

Channels: one per (key expression, message type), topic = the zenoh key, message encoding
and schema encoding "protobuf", schema name = the protocol's `hunt.<Type>`, schema data the
FileDescriptorSet of tools/hunt_pb.py (format version 3: hunt.Sense by columns with its noisy
values on a grid finer than their noise, Sense, Radio and Estimate floats at 32 bits; format 2
files, protobuf with every hunt.* type field by field, are read with the schemas they carry;
version 1 files, JSON with JSON Schemas, are still read). log_time = receive time (ns since
the epoch), publish_time = the sender's stamp_ns (log_time when the sender put 0), sequence =
the sender's seq, or the channel's own count where the sender gives none (tools/recorder.py).
The Foxglove channels (tools/foxglove.py) carry the official foxglove-sdk protobuf schemas.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.metadata
import io
import json
import math
import os
import struct
import subprocess
import time
import types
import typing
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgpack
import orjson
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk
from mcap.writer import CompressionType, IndexType, Writer

from agent import protocol as P
from agent.estimate import Reception, Receptions
from agent.params import Scenario
from agent.scenario import scenario_from_dict, scenario_to_dict
from tools import hunt_pb as HPB

CHUNK_BYTES = 64 * 1024  # uncompressed records per chunk, at most
INDEX_TYPES = IndexType.ALL & ~IndexType.MESSAGE  # chunk, attachment, metadata indexes
FLUSH_INTERVAL_S = 1.0  # a chunk with messages is closed at the latest this long after its first
FORMAT = "huntswarm-recording"
FORMAT_VERSION = 3  # 1: JSON bodies with JSON Schemas, 2: protobuf (both read still), 3: protobuf
# with hunt.Sense by columns, its noisy values on a grid below their noise, Estimate at 32 bits
READ_FORMAT_VERSIONS = ("1", "2", "3")
ESTIMATES_32_BIT_FROM = 3  # the first format that stores hunt.Estimate at 32 bits
METADATA_NAME = "huntswarm"
END_METADATA_NAME = "huntswarm.end"
RECOVERED_METADATA_NAME = "huntswarm.recovered"
MESSAGE_ENCODING = "protobuf"
SCHEMA_ENCODING = "protobuf"
JSON_ENCODING = "json"  # format version 1 (and its schema encoding "jsonschema")
JSON_SCHEMA_DRAFT = "https://json-schema.org/draft/2020-12/schema"
LIVELINESS_SCHEMA = "hunt.Liveliness"  # made by the recorder: a liveliness token has no payload
MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
_MESSAGE_RECORD_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel, sequence, log, publish
_UINT32 = 0xFFFFFFFF


class RecordingError(ValueError):
    """A file that is not a readable huntswarm recording; the text is one line naming it."""


class TruncatedRecordingError(RecordingError):
    """An MCAP file cut short (recorder killed, disk full): `hunt mcap recover` rebuilds it."""


# ---------------------------------------------------------------------- JSON of messages


def _null_nan(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [_null_nan(v) for v in value]
    if isinstance(value, dict):
        return {k: _null_nan(v) for k, v in value.items()}
    return value


def to_json(value: Any) -> bytes:
    """Compact JSON of plain data, NaN and +-inf written as null (orjson does that itself; the
    recorder writes every message through here, and float formatting is most of its work)."""
    try:
        return orjson.dumps(value)
    except TypeError:  # what orjson refuses (an int beyond 64 bits, a non-str key): the json module
        pass
    try:
        text = json.dumps(value, allow_nan=False, separators=(",", ":"))
    except ValueError:  # a NaN somewhere: only then walk the value
        text = json.dumps(_null_nan(value), allow_nan=False, separators=(",", ":"))
    return text.encode()


def message_json(msg) -> bytes:
    """The JSON of a protocol message on its raw channel: `to_wire(msg)`, NaN -> null."""
    return to_json(P.to_wire(msg))


def _nan_fields(type_name: str) -> set[str]:
    # the protocol's list of fields whose floats may be NaN (agent/protocol.py, `_NAN_OK`)
    return set(P._NAN_OK.get(type_name, ()))


def _none_to_nan(value):
    if value is None:
        return math.nan
    if isinstance(value, list):
        return [_none_to_nan(v) for v in value]
    return value


# fields added after format-1 files were written (issue 14): absent there, empty lists then
_ADDED_FIELDS = {"Sense": ("proximity",), "Truth": ("contacts",)}


def message_from_json(schema: str, data: bytes, seq: int = 0, stamp_ns: int = 0):
    """The protocol message of a raw channel's JSON, validated by `protocol.decode` (null in a
    NaN field -> NaN). Raises protocol.ProtocolError naming the field."""
    try:
        body = json.loads(data)
    except (ValueError, RecursionError) as exc:  # not UTF-8 / JSON, an int of > 4300 digits, too deep
        raise P.ProtocolError(f"field '<message>': not JSON ({type(exc).__name__}: {exc})"[:200]) from None
    if not isinstance(body, dict):
        raise P.ProtocolError("field '<message>': expected a JSON object")
    name = schema.removeprefix("hunt.")
    envelope = {"schema": schema, "version": P.SCHEMA_VERSION, "seq": int(seq), "stamp_ns": int(stamp_ns)}
    for key in _ADDED_FIELDS.get(name, ()):  # a file older than the field: it held none
        body.setdefault(key, [])
    try:
        for key in _nan_fields(name) & set(body):
            body[key] = _none_to_nan(body[key])
        packed = msgpack.packb({**envelope, **body}, use_bin_type=True)
    except (OverflowError, ValueError, TypeError, RecursionError) as exc:
        # an integer beyond 64 bits, a lone surrogate in a string, nesting too deep for msgpack
        raise P.ProtocolError(f"field '<message>': not a protocol value ({type(exc).__name__}: {exc})"[:200]) from None
    msg, _, _ = P.decode(packed)
    return msg


# ------------------------------------------------------------------- JSON Schemas of messages


def _number(nan_ok: bool) -> dict:
    return {"type": ["number", "null"]} if nan_ok else {"type": "number"}


def _type_schema(tp, nan_ok: bool) -> dict:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        inner = [_type_schema(a, nan_ok) for a in args]
        return {"anyOf": [*inner, {"type": "null"}]}
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _type_schema(args[0], nan_ok), "maxItems": P.MAX_ITEMS}
        items = [_type_schema(a, nan_ok) for a in args]
        if all(i == items[0] for i in items):
            return {"type": "array", "items": items[0], "minItems": len(items), "maxItems": len(items)}
        return {"type": "array", "prefixItems": items, "items": False, "minItems": len(items)}
    if tp is Receptions:  # a block of packets: on JSON, a list of them, as it always was
        return _type_schema(tuple[Reception, ...], nan_ok)
    if tp is Reception:
        names = list(Reception._fields)
        return {
            "type": "array",
            "description": "a radio reception as [" + ", ".join(names) + "]",
            "prefixItems": [{"type": "integer", "minimum": 0}] + [{"type": "number"}] * (len(names) - 1),
            "items": False,
            "minItems": len(names),
        }
    if tp is float:
        return _number(nan_ok)
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is str:
        return {"type": "string"}
    if tp is dict or origin is dict:
        return {"type": "object"}
    raise TypeError(f"no JSON Schema for the annotation {tp!r}")  # a new field type: a bug here


# sizes that the annotations leave open but protocol.decode enforces: Truth.states is (N, 8)
_ROW_LENGTHS = {("Truth", "states"): 8}


def json_schema(cls) -> dict:
    """The JSON Schema (draft 2020-12) of the raw channel of protocol message type `cls`."""
    hints = typing.get_type_hints(cls)
    nan_ok = _nan_fields(cls.__name__)
    names = [f.name for f in dataclasses.fields(cls)]
    doc = " ".join((cls.__doc__ or "").split())
    props = {n: _type_schema(hints[n], n in nan_ok) for n in names}
    for (type_name, name), n in _ROW_LENGTHS.items():
        if type_name == cls.__name__:
            props[name]["items"].update(minItems=n, maxItems=n)
    return {
        "$schema": JSON_SCHEMA_DRAFT,
        "title": P.schema_name(cls),
        "description": (doc + " " if doc else "")
        + f"huntswarm message schema version {P.SCHEMA_VERSION}; the envelope's seq and stamp_ns "
        "are the MCAP message's sequence and publish_time; NaN is written as null.",
        "type": "object",
        "properties": props,
        "required": names,
        "additionalProperties": False,
    }


def liveliness_schema() -> dict:
    return {
        "$schema": JSON_SCHEMA_DRAFT,
        "title": LIVELINESS_SCHEMA,
        "description": "made by the recorder: a liveliness token (topic = its key) appeared "
        "(alive true) or vanished (alive false)",
        "type": "object",
        "properties": {"alive": {"type": "boolean"}},
        "required": ["alive"],
        "additionalProperties": False,
    }


# ---------------------------------------------------------------------------- metadata


def package_version() -> str:
    try:
        return importlib.metadata.version("huntswarm")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def git_commit() -> str:
    """`git rev-parse HEAD` of the source tree, "unknown" without git or outside a clone."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parents[1],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    text = out.stdout.strip()
    return text if out.returncode == 0 and text else "unknown"


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML for {value!r}")


def scenario_toml(d: dict) -> str:
    """TOML text of a scenario dict (agent.scenario.scenario_to_dict): tomllib reads it back."""
    lines = []
    if "name" in d:
        lines.append(f"name = {_toml_value(d['name'])}")
    for table, values in d.items():
        if table == "name":
            continue
        lines.append("")
        lines.append(f"[{table}]")
        lines.extend(f"{key} = {_toml_value(v)}" for key, v in values.items())
    return "\n".join(lines) + "\n"


def recording_metadata(run: str, scenario: Scenario | None, clock: str | None,
                       started_ns: int | None = None) -> dict[str, str]:
    """The "huntswarm" metadata record (MCAP metadata values are strings)."""
    d = scenario_to_dict(scenario) if scenario is not None else None
    return {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "schema_version": str(P.SCHEMA_VERSION),
        "package_version": package_version(),
        "git_commit": git_commit(),
        "run": run,
        "clock": clock or "unknown",
        "seed": str(scenario.run.seed) if scenario is not None else "",
        "scenario_name": scenario.name if scenario is not None else "",
        "scenario_json": json.dumps(d) if d is not None else "",
        "scenario_toml": scenario_toml(d) if d is not None else "",
        "started_ns": str(time.time_ns() if started_ns is None else started_ns),
    }


# ------------------------------------------------------------------------------ writing


def _record_size(record) -> int:
    rb = RecordBuilder()
    record.write(rb)
    return rb.count


class RecordingWriter:
    """An MCAP writer that keeps chunks <= chunk_bytes and flushes each closed chunk to the OS.

    The mcap Writer closes a chunk only after a record made it larger than its chunk_size; this
    class closes it *before* a record that would not fit (sizes computed exactly, as the mcap
    library writes them) and after flush_interval_s, and flushes the stream each time, so what
    a SIGKILL loses is the chunk still open in memory. The metadata record goes right after the
    header (Writer.add_metadata writes outside chunks, at once).
    """

    def __init__(self, stream: IO[bytes], metadata: dict[str, str] | None, *, chunk_bytes: int = CHUNK_BYTES,
                 flush_interval_s: float = FLUSH_INTERVAL_S, profile: str = "", library: str | None = None,
                 clock=time.monotonic):
        self.stream = stream
        self.chunk_bytes = int(chunk_bytes)
        self.flush_interval_s = float(flush_interval_s)
        self._clock = clock
        # no message indexes (optional in MCAP): at 16 robots they were 9 % of the file, a
        # reader finds a message through the chunk index and the chunk's own records
        self._w = Writer(stream, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD,
                         index_types=INDEX_TYPES)
        self._w.start(profile=profile, library=library or _library())
        if metadata is not None:
            self._w.add_metadata(METADATA_NAME, dict(metadata))
        self._pending = 0  # bytes of records in the open chunk
        self._pending_messages = 0
        self._opened_at: float | None = None  # clock of the open chunk's first message
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self.messages = 0
        self.chunks = 0
        self.stream.flush()

    # -- records
    def _reserve(self, size: int) -> None:
        if self._pending_messages and self._pending + size > self.chunk_bytes:
            self.flush()

    def schema(self, name: str, data: bytes, encoding: str = SCHEMA_ENCODING) -> int:
        """The id of schema `name`, registered on first use."""
        sid = self._schemas.get(name)
        if sid is None:
            size = _record_size(Schema(id=0, name=name, encoding=encoding, data=data))
            self._reserve(size)
            sid = self._w.register_schema(name=name, encoding=encoding, data=data)
            self._pending += size
            self._schemas[name] = sid
        return sid

    def has_schema(self, name: str) -> bool:
        return name in self._schemas

    def channel(self, topic: str, schema_name: str | None, metadata: dict[str, str] | None = None,
                encoding: str = MESSAGE_ENCODING) -> int:
        """The id of the channel (topic, schema_name), registered on first use; the schema must
        be registered already (None: a channel without schema)."""
        key = (topic, schema_name or "")
        cid = self._channels.get(key)
        if cid is None:
            sid = self._schemas[schema_name] if schema_name is not None else 0
            meta = dict(metadata or {})
            size = _record_size(Channel(id=0, topic=topic, message_encoding=encoding, metadata=meta, schema_id=sid))
            self._reserve(size)
            cid = self._w.register_channel(topic=topic, message_encoding=encoding, schema_id=sid, metadata=meta)
            self._pending += size
            self._channels[key] = cid
        return cid

    def message(self, channel_id: int, log_time: int, data: bytes, publish_time: int = 0,
                sequence: int = 0) -> None:
        size = _MESSAGE_RECORD_OVERHEAD + len(data)
        self._reserve(size)
        log_time = max(0, int(log_time))
        publish_time = int(publish_time) if publish_time and publish_time > 0 else log_time
        self._w.add_message(channel_id=channel_id, log_time=log_time, data=data,
                            publish_time=publish_time, sequence=int(sequence) & _UINT32)
        self._pending += size
        self._pending_messages += 1
        self.messages += 1
        if self._opened_at is None:
            self._opened_at = self._clock()
        if self._pending > self.chunk_bytes:  # one record larger than a chunk: close it now
            self.flush()

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, dict(data))

    # -- chunks
    def flush(self) -> None:
        """Close the open chunk (if it holds a message) and flush the stream to the OS."""
        if self._pending_messages:
            self.chunks += 1
            self._pending = 0
        self._pending_messages = 0
        self._opened_at = None
        self._w.flush()

    def maybe_flush(self) -> None:
        """flush() if the open chunk is older than flush_interval_s."""
        if self._opened_at is not None and self._clock() - self._opened_at >= self.flush_interval_s:
            self.flush()

    def finish(self, end_metadata: dict[str, str] | None = None) -> None:
        """Close the last chunk, write the end metadata and the summary (indexes, statistics)."""
        if self._pending_messages:
            self.chunks += 1
        if end_metadata is not None:
            self._w.add_metadata(END_METADATA_NAME, dict(end_metadata))
        self._w.finish()
        self.stream.flush()


def _library() -> str:
    try:
        mcap_version = importlib.metadata.version("mcap")
    except importlib.metadata.PackageNotFoundError:
        mcap_version = "unknown"
    return f"huntswarm {package_version()} / mcap-python {mcap_version}"


# ------------------------------------------------------------------------------ reading


@dataclass
class RawMessage:
    schema: str
    topic: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    encoding: str = MESSAGE_ENCODING  # the channel's message encoding
    schema_data: bytes | None = None  # the schema the file carries (None: this build's)


_CLASSES: dict[bytes, dict] = {}  # a file's FileDescriptorSet -> its message classes


def _classes(schema_data: bytes | None) -> dict | None:
    if schema_data is None or schema_data == HPB.SCHEMA_DATA:
        return None
    classes = _CLASSES.get(schema_data)
    if classes is None:
        try:
            classes = HPB.message_classes(schema_data)
        except Exception as exc:  # not a FileDescriptorSet (protobuf's DecodeError, TypeError, ...)
            raise P.ProtocolError(f"field '<schema>': not a protobuf schema ({type(exc).__name__})") from None
        if len(_CLASSES) >= 16:
            _CLASSES.clear()
        _CLASSES[schema_data] = classes
    return classes


def decode_message(m: RawMessage):
    """The protocol message of a raw channel's message (protobuf, or JSON in a version-1
    file), validated by `protocol.decode`: decoded with the schema the file carries, so a
    file of an earlier format (2) reads as it was written. Raises protocol.ProtocolError
    naming the field."""
    if m.encoding == JSON_ENCODING:
        return message_from_json(m.schema, m.data, m.sequence, m.publish_time)
    if m.encoding != MESSAGE_ENCODING:
        raise P.ProtocolError(f"field '<message>': message encoding {m.encoding!r} is not protobuf or json")
    return HPB.decode(m.schema, m.data, m.sequence, m.publish_time, _classes(m.schema_data))


@dataclass
class Recording:
    """An opened, checked recording. `messages()` iterates in log_time order."""

    name: str
    stream: IO[bytes]
    metadata: dict[str, str]
    end_metadata: dict[str, str] | None
    other_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    _reader: Any = None

    @property
    def run(self) -> str:
        return self.metadata.get("run", "")

    @property
    def clock(self) -> str:
        return self.metadata.get("clock", "unknown") or "unknown"

    def scenario(self) -> Scenario:
        text = self.metadata.get("scenario_json", "")
        if not text:
            raise RecordingError(
                f"{self.name} holds no scenario (record with `hunt record FILE SCENARIO ...`, as `hunt up` does)"
            )
        try:
            return scenario_from_dict(json.loads(text))
        except (ValueError, RecursionError) as exc:  # not JSON (or too deep / long ints), ScenarioError
            raise RecordingError(f"{self.name}: its scenario metadata is not readable: {exc}") from None

    def summary(self):
        return self._reader.get_summary()

    def channels(self) -> list[tuple[str, str]]:
        """(topic, schema name) of every channel."""
        s = self.summary()
        return [(c.topic, s.schemas[c.schema_id].name if c.schema_id else "") for c in s.channels.values()]

    def messages(self, topics: list[str] | None = None) -> Iterator[RawMessage]:
        try:
            for schema, channel, message in self._reader.iter_messages(topics=topics, log_time_order=True):
                yield RawMessage(schema.name if schema is not None else "", channel.topic, message.log_time,
                                 message.publish_time, message.sequence, message.data, channel.message_encoding,
                                 schema.data if schema is not None else None)
        except (McapError, struct.error, EOFError, zstandard.ZstdError) as exc:
            raise TruncatedRecordingError(_truncated_text(self.name, f"a chunk is unreadable: {exc}")) from None


def estimates_at_32_bits(metadata: dict[str, str]) -> bool:
    """True if a recording of this "huntswarm" metadata holds its estimates at 32 bits (and its
    run's estimate errors were computed from them: tools/runlog.round_estimates)."""
    try:
        return int(metadata.get("format_version", "")) >= ESTIMATES_32_BIT_FROM
    except ValueError:
        return True


def _truncated_text(name: str, why: str = "") -> str:
    detail = f" ({why})" if why else ""
    return f"{name} is truncated (recorder killed?){detail}; run `hunt mcap recover {name} OUT`"


def _size(stream: IO[bytes]) -> int:
    pos = stream.tell()
    stream.seek(0, io.SEEK_END)
    end = stream.tell()
    stream.seek(pos)
    return end


def read_recording(stream: IO[bytes], name: str = "<stream>") -> Recording:
    """Check and open a recording on a seekable binary stream; RecordingError with one line if
    it is empty, not MCAP, cut short, not a huntswarm recording, or of another version."""
    size = _size(stream)
    if size == 0:
        raise RecordingError(f"{name} is empty (not an MCAP recording)")
    stream.seek(0)
    if stream.read(MAGIC_SIZE) != MAGIC:
        raise RecordingError(f"{name} is not an MCAP file")
    stream.seek(max(0, size - MAGIC_SIZE))
    if size < 2 * MAGIC_SIZE or stream.read(MAGIC_SIZE) != MAGIC:
        raise TruncatedRecordingError(_truncated_text(name))
    stream.seek(0)
    try:
        reader = make_reader(stream)
        summary = reader.get_summary()
        metas = list(reader.iter_metadata())
    except (McapError, struct.error, EOFError, ValueError, zstandard.ZstdError) as exc:
        raise TruncatedRecordingError(_truncated_text(name, f"its summary is unreadable: {exc}")) from None
    if summary is None:
        raise RecordingError(f"{name} has no summary section (not written by `hunt record`)")
    by_name: dict[str, dict[str, str]] = {}
    for m in metas:
        by_name.setdefault(m.name, dict(m.metadata))
    meta = by_name.get(METADATA_NAME)
    if meta is None or meta.get("format") != FORMAT:
        raise RecordingError(f"{name} is not a huntswarm recording (no '{METADATA_NAME}' metadata of format {FORMAT})")
    if meta.get("format_version") not in READ_FORMAT_VERSIONS:
        raise RecordingError(
            f"{name} is a recording of format version {meta.get('format_version')!r}; "
            f"this build (huntswarm {package_version()}) reads versions {', '.join(READ_FORMAT_VERSIONS)}"
        )
    if meta.get("schema_version") != str(P.SCHEMA_VERSION):
        raise RecordingError(
            f"{name} holds messages of schema version {meta.get('schema_version')!r}; "
            f"this build (huntswarm {package_version()}) reads version {P.SCHEMA_VERSION}"
        )
    return Recording(name=name, stream=stream, metadata=meta, end_metadata=by_name.get(END_METADATA_NAME),
                     other_metadata=by_name, _reader=reader)


def _open_input(name: str) -> IO[bytes]:
    """`name` opened for reading; a missing file, a directory or an OS error -> RecordingError."""
    try:
        return open(name, "rb")  # noqa: SIM115 - the callers close it
    except FileNotFoundError:
        raise RecordingError(f"{name}: no such file") from None
    except IsADirectoryError:
        raise RecordingError(f"{name} is a directory, not a recording") from None
    except OSError as exc:
        raise RecordingError(f"cannot read {name}: {exc.strerror}") from None


@contextlib.contextmanager
def open_recording(path: str | os.PathLike) -> Iterator[Recording]:
    """`with open_recording(path) as rec:` -- read_recording on a file, closed afterwards."""
    name = str(path)
    with _open_input(name) as f:
        yield read_recording(f, name)


# ------------------------------------------------------------------------------ recovery


@dataclass
class RecoverResult:
    messages: int = 0
    chunks: int = 0
    metadata: int = 0
    complete: bool = False  # the input ended with its footer (nothing was lost)
    good_bytes: int = 0  # bytes of the input up to the end of its last readable record
    size: int = 0
    why: str = ""  # what stopped the reading of a cut-short input


class _Counting:
    """A read-only stream that counts the bytes consumed. Not an io.RawIOBase on purpose:
    StreamReader would wrap that in a BufferedReader, whose read-ahead spoils the count."""

    def __init__(self, f: IO[bytes]):
        self.f = f
        self.pos = 0

    def read(self, n: int = -1) -> bytes:
        data = self.f.read(n)
        self.pos += len(data)
        return data


# what a cut-short or damaged tail raises inside the mcap reader
_TAIL_ERRORS = (McapError, struct.error, EOFError, ValueError, zstandard.ZstdError, OverflowError, MemoryError)


class _Copier:
    """Schemas, channels and messages of one MCAP re-registered in a RecordingWriter."""

    def __init__(self, out: RecordingWriter):
        self.out = out
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.ids: dict[int, int] = {}  # input channel id -> output channel id
        self.messages = 0

    def add(self, record) -> None:
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Message):
            cid = self._channel(record.channel_id)
            if cid is not None:
                self.out.message(cid, record.log_time, record.data, record.publish_time, record.sequence)
                self.messages += 1

    def _channel(self, cid: int) -> int | None:
        if cid in self.ids:
            return self.ids[cid]
        c = self.channels.get(cid)
        if c is None:
            return None  # its channel record was lost: the message cannot be decoded anyway
        name = None
        if c.schema_id:
            s = self.schemas.get(c.schema_id)
            if s is None:
                return None
            name = s.name
            self.out.schema(s.name, s.data, s.encoding)
        self.ids[cid] = self.out.channel(c.topic, name, c.metadata, c.message_encoding)
        return self.ids[cid]


def recover(src: IO[bytes], dst: IO[bytes], name: str = "<input>") -> RecoverResult:
    """Copy every complete chunk and every metadata record of `src` (an MCAP file, possibly cut
    short) into a new indexed MCAP on `dst`, in the same order, chunked like the recorder.
    A "huntswarm.recovered" metadata record at the end says what was kept. Raises
    RecordingError if `src` is empty or not MCAP."""
    size = _size(src)
    if size == 0:
        raise RecordingError(f"{name} is empty (not an MCAP recording)")
    src.seek(0)
    if src.read(MAGIC_SIZE) != MAGIC:
        raise RecordingError(f"{name} is not an MCAP file")
    src.seek(0)
    counted = _Counting(src)
    reader = StreamReader(counted, emit_chunks=True, record_size_limit=size)
    result = RecoverResult(size=size)
    out: RecordingWriter | None = None
    copier: _Copier | None = None
    records = reader.records
    try:
        header = next(records)
        if not isinstance(header, Header):
            raise RecordingError(f"{name} does not start with an MCAP header")
        out = RecordingWriter(dst, None, profile=header.profile, library=header.library)
        copier = _Copier(out)
        result.good_bytes = counted.pos
        for record in records:
            if isinstance(record, Chunk):
                inner = breakup_chunk(record, validate_crc=True)  # all of it, or nothing
                for r in inner:
                    copier.add(r)
                result.chunks += 1
            elif isinstance(record, Metadata):
                out.metadata(record.name, record.metadata)
                result.metadata += 1
            elif isinstance(record, (Schema, Channel, Message)):
                copier.add(record)
            elif isinstance(record, Footer):
                result.complete = True
            result.good_bytes = counted.pos
    except _TAIL_ERRORS as exc:
        if isinstance(exc, RecordingError):
            raise
        result.why = " ".join(str(exc).split()) or type(exc).__name__
    except StopIteration:
        result.why = "no header"
    if out is None:
        raise RecordingError(f"{name} is cut short before the end of its MCAP header")
    result.messages = copier.messages
    out.metadata(RECOVERED_METADATA_NAME, {
        "source": str(name),
        "complete": "true" if result.complete else "false",
        "source_bytes": str(size),
        "good_bytes": str(result.good_bytes),
        "chunks": str(result.chunks),
        "messages": str(result.messages),
        "stopped_by": result.why,
    })
    out.finish(None)
    return result


def recover_files(in_path: str, out_path: str) -> RecoverResult:
    """recover() from file to file; OUT is written as OUT.part and renamed when complete."""
    if os.path.abspath(in_path) == os.path.abspath(out_path):
        raise RecordingError("IN and OUT must be different files")
    src = _open_input(in_path)
    tmp = f"{out_path}.part"
    with src:
        try:
            with open(tmp, "wb") as dst:
                result = recover(src, dst, in_path)
            os.replace(tmp, out_path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
    return result
