"""A client of the Foxglove WebSocket protocol for the live-view tests: a plain `websockets`
client (no foxglove code), as the published protocol describes it:

  connect with subprotocol foxglove.sdk.v1 -> text "serverInfo" -> text "advertise" (channels
  with id, topic, encoding, schemaName, schema, schemaEncoding) -> we send "subscribe" ->
  binary frames: opcode 0x01, u32 subscription id, u64 log time (little-endian), payload.

Messages are decoded with the schema the server advertised: "jsonschema" (json + the JSON
Schema, validated on request) or "protobuf" (a FileDescriptorSet, base64 in the advertise
message, through google.protobuf when installed).
"""

from __future__ import annotations

import base64
import json
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01
CLOSE_TIMEOUT_S = 1.0  # the close handshake (websockets defaults to 10 s)
_HEAD = struct.Struct("<BIQ")


@dataclass
class Received:
    topic: str
    log_time: int
    wall: float  # time.monotonic() at receipt
    data: bytes


_UNKNOWN_CHANNEL = re.compile(r"Unknown channel ID: (\d+)")  # the server's status on such a subscription


@dataclass
class LiveClient:
    url: str
    topics: tuple[str, ...] | None = None  # subscribe to these (None: every one advertised
    # before connect() returns, and, while reading, every one advertised later)
    read: bool = True  # False: subscribe, then never read again (a stalled client)
    rcvbuf: int | None = None  # SO_RCVBUF of the socket (small: a stall fills it fast)
    server_info: dict | None = None
    channels: dict[int, dict] = field(default_factory=dict)  # channel id -> advertised channel
    subs: dict[int, int] = field(default_factory=dict)  # subscription id -> channel id
    got: list[Received] = field(default_factory=list)
    error: str | None = None
    resubscribed: int = 0  # subscriptions the server refused as an unknown channel and made again

    def connect(self, timeout_s: float = 30.0) -> LiveClient:
        """Connect (retrying until the server is up), read serverInfo and advertise, subscribe."""
        t_end = time.monotonic() + timeout_s
        host, port = self.url.removeprefix("ws://").rsplit(":", 1)
        while True:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            if self.rcvbuf:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
            try:
                sock.connect((host, int(port)))
                break
            except OSError:
                sock.close()
                if time.monotonic() > t_end:
                    raise AssertionError(f"no live server on {self.url} within {timeout_s:g} s") from None
                time.sleep(0.05)
        # entered as a context manager (websockets >= 17.1 warns otherwise); close() leaves it
        # ping_interval None: a stalled client stays connected; close_timeout: a client that
        # stopped reading never sees the server's close frame (or its end of the connection)
        # behind the backlog it left unread, and close() gives up on the handshake after this
        self.ws = connect(self.url, sock=sock, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=10,
                          ping_interval=None, close_timeout=CLOSE_TIMEOUT_S).__enter__()
        assert self.ws.subprotocol == SUBPROTOCOL, self.ws.subprotocol
        wanted = None if self.topics is None else set(self.topics)
        while True:  # serverInfo, then advertise (possibly several); subscribe once all wanted are in
            try:
                msg = json.loads(self.ws.recv(timeout=max(1.0, t_end - time.monotonic())))
            except TimeoutError:
                have = sorted(c["topic"] for c in self.channels.values())
                raise AssertionError(f"{self.url} advertised {have}, not all of {self.topics}") from None
            if msg["op"] == "serverInfo":
                self.server_info = msg
            elif msg["op"] == "advertise":
                for ch in msg["channels"]:
                    self.channels[ch["id"]] = ch
                have = {c["topic"] for c in self.channels.values()}
                if wanted is None or wanted <= have:
                    break
        self._subscribe_new()
        if self.read:
            self.thread = threading.Thread(target=self._reader, daemon=True)
            self.thread.start()
        return self

    def _subscribe_new(self) -> None:
        """Subscribe to every wanted channel advertised and not subscribed yet."""
        wanted = None if self.topics is None else set(self.topics)
        have = set(self.subs.values())
        new = [cid for cid, c in self.channels.items()
               if cid not in have and (wanted is None or c["topic"] in wanted)]
        if not new:
            return
        first = max(self.subs, default=0) + 1
        subs = {first + n: cid for n, cid in enumerate(new)}
        self.subs.update(subs)
        self.ws.send(json.dumps({"op": "subscribe",
                                 "subscriptions": [{"id": s, "channelId": c} for s, c in subs.items()]}))

    def _reader(self) -> None:
        try:
            while True:
                frame = self.ws.recv()
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":  # channels made after we connected
                        for ch in msg["channels"]:
                            self.channels[ch["id"]] = ch
                        self._subscribe_new()
                    elif msg.get("op") == "status" and (m := _UNKNOWN_CHANNEL.search(str(msg.get("message")))):
                        # foxglove-sdk 0.30, under load: a subscription to a channel it had just
                        # advertised, made while the channel was still being added, is refused
                        # as an unknown channel id; subscribe again, as a client that wants it does
                        cid = int(m.group(1))
                        if cid in self.channels:
                            self.subs = {s: c for s, c in self.subs.items() if c != cid}
                            self.resubscribed += 1
                            time.sleep(0.05)
                            self._subscribe_new()
                    continue
                self._binary(frame)
        except ConnectionClosed:
            return
        except Exception as exc:  # noqa: BLE001 - reported by the test
            self.error = repr(exc)

    def _binary(self, frame: bytes) -> None:
        op, sub, log_time = _HEAD.unpack_from(frame)
        if op != MESSAGE_DATA:
            return
        topic = self.channels[self.subs[sub]]["topic"]
        self.got.append(Received(topic, log_time, time.monotonic(), bytes(frame[_HEAD.size:])))

    def drain(self, timeout_s: float = 0.5) -> None:
        """A stalled client reads what reached it (after the run)."""
        try:
            while True:
                frame = self.ws.recv(timeout=timeout_s)
                if isinstance(frame, bytes):
                    self._binary(frame)
        except (TimeoutError, ConnectionClosed):
            return

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:  # noqa: BLE001
            pass

    def vanish(self) -> None:
        """Drop the TCP connection without a WebSocket close."""
        self.ws.socket.shutdown(socket.SHUT_RDWR)
        self.ws.socket.close()

    def channel(self, topic: str) -> dict:
        return next(c for c in self.channels.values() if c["topic"] == topic)

    def of(self, topic: str) -> list[Received]:
        return [r for r in self.got if r.topic == topic]


class Decoder:
    """Decode a channel's payloads with the schema it advertised."""

    def __init__(self, channel: dict):
        self.channel = channel
        enc, senc = channel["encoding"], channel.get("schemaEncoding", "")
        if enc == "json":
            assert senc == "jsonschema", channel
            self.schema = json.loads(channel["schema"])
            self.decode = json.loads
        elif enc == "protobuf":
            assert senc == "protobuf", channel
            from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

            fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
            pool = descriptor_pool.DescriptorPool()
            for fd in fds.file:
                pool.Add(fd)
            cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))
            self.schema = None

            def decode(data: bytes) -> dict:
                return json_format.MessageToDict(cls.FromString(data), preserving_proto_field_name=True)

            self.decode = decode
        else:
            raise AssertionError(f"unexpected encoding {enc!r} of {channel['topic']}")

    def validate(self, data: bytes) -> dict:
        msg = self.decode(data)
        if self.schema is not None:
            import jsonschema

            jsonschema.validate(msg, self.schema)
        return msg
