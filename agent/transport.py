"""Zenoh session settings shared by every process shell (agent, world, tools).

Clients use explicit tcp endpoints, multicast scouting and gossip off (docs/ARCHITECTURE.md):
a robot reaches the others only through the router, never by a peer link.
"""

from __future__ import annotations

import json

import zenoh


def settings(mode: str, connect: list[str] | tuple[str, ...] = (), listen: list[str] | tuple[str, ...] = ()):
    """The JSON5 settings of a session: key -> JSON5 value text."""
    out = {
        "mode": json.dumps(mode),
        "scouting/multicast/enabled": "false",
        "scouting/gossip/enabled": "false",
    }
    if connect:
        out["connect/endpoints"] = json.dumps(list(connect))
    if listen:
        out["listen/endpoints"] = json.dumps(list(listen))
    return out


def open_session(mode: str, connect=(), listen=()) -> zenoh.Session:
    """Open a zenoh session (only ever after the process has started: zenoh is not fork-safe)."""
    cfg = zenoh.Config()
    for key, value in settings(mode, connect, listen).items():
        cfg.insert_json5(key, value)
    return zenoh.open(cfg)


def payload_bytes(sample) -> bytes:
    return sample.payload.to_bytes()
