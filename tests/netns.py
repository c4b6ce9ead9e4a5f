"""Hosts made of Linux network namespaces, for the mesh tests (tests/test_mesh.py) and the mesh
benchmark: two namespaces joined by a veth pair with addresses of TEST-NET-1 (192.0.2.0/24,
RFC 5737: never routed), each with its own loopback. Needs root and `ip` (iproute2).

    with Hosts() as hosts:          # namespaces hs-<pid>-<tag>-a / -b, removed on exit
        hosts.a.ip, hosts.a.exec    # '192.0.2.1', ('ip', 'netns', 'exec', NAME)
        hosts.cut(); hosts.restore()   # the veth link down / up

`python -m tests.netns capture IFACE FILE` (run inside a namespace) writes every frame seen on
IFACE (an AF_PACKET raw socket) to FILE until SIGTERM, at most CAPTURE_MAX_BYTES.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import uuid
from dataclasses import dataclass

NET = "192.0.2"  # TEST-NET-1
PREFIX = 24
CAPTURE_MAX_BYTES = 256 << 20  # a capture stops writing beyond this (a full hunt is ~ tens of MB)
ETH_P_ALL = 0x0003


class NetnsUnavailable(RuntimeError):
    """This machine cannot make network namespaces (not root, no iproute2, no permission)."""


def _checked(cmd: list[str]) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr.strip()}")
    return r


def unavailable_reason() -> str | None:
    """None if namespaces can be made here, else why not."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no ip command (iproute2)"
    probe = f"hs-probe-{os.getpid()}-{uuid.uuid4().hex[:4]}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=30)
    return None


@dataclass
class Host:
    name: str  # the namespace
    ip: str  # its address on the veth
    iface: str  # its end of the veth

    @property
    def exec(self) -> tuple[str, ...]:
        return ("ip", "netns", "exec", self.name)


class Hosts:
    """Two hosts a (192.0.2.1) and b (192.0.2.2) on one veth pair; `close()` removes both
    namespaces (and so the veth), whatever state the test left them in."""

    def __init__(self):
        tag = uuid.uuid4().hex[:6]
        base = f"hs-{os.getpid()}-{tag}"
        self.a = Host(f"{base}-a", f"{NET}.1", f"hva{tag}")  # interface names: <= 15 characters
        self.b = Host(f"{base}-b", f"{NET}.2", f"hvb{tag}")
        self.made: list[str] = []
        try:
            for h in (self.a, self.b):
                _checked(["ip", "netns", "add", h.name])
                self.made.append(h.name)
            _checked(["ip", "link", "add", self.a.iface, "netns", self.a.name, "type", "veth",
                      "peer", "name", self.b.iface, "netns", self.b.name])
            for h in (self.a, self.b):
                _checked(["ip", "-n", h.name, "addr", "add", f"{h.ip}/{PREFIX}", "dev", h.iface])
                _checked(["ip", "-n", h.name, "link", "set", "lo", "up"])
                _checked(["ip", "-n", h.name, "link", "set", h.iface, "up"])
        except BaseException:
            self.close()
            raise

    def cut(self) -> None:
        """The link between the hosts goes down (both ends: no carrier, frames are dropped)."""
        _checked(["ip", "-n", self.a.name, "link", "set", self.a.iface, "down"])

    def restore(self) -> None:
        _checked(["ip", "-n", self.a.name, "link", "set", self.a.iface, "up"])

    def close(self) -> None:
        for name in reversed(self.made):
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)
        self.made = []

    def __enter__(self) -> Hosts:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def namespaces_left(prefix: str) -> list[str]:
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=30)
    return [ln.split()[0] for ln in r.stdout.splitlines() if ln.startswith(prefix)]


# ------------------------------------------------------------------------------ capture


def capture(iface: str, path: str) -> int:
    """Every frame on `iface` into `path` (4-byte big-endian length + frame) until SIGTERM."""
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
    s.bind((iface, 0))
    s.settimeout(0.2)
    written = frames = 0
    print(f"capturing on {iface}", file=sys.stderr, flush=True)
    with open(path, "wb") as f:
        while not stop:
            try:
                frame = s.recv(65535)
            except TimeoutError:
                continue
            except InterruptedError:
                continue
            frames += 1
            if written < CAPTURE_MAX_BYTES:
                f.write(len(frame).to_bytes(4, "big") + frame)
                written += 4 + len(frame)
        f.flush()
    print(f"captured {frames} frames, {written} bytes", file=sys.stderr, flush=True)
    return 0


def read_capture(path) -> list[bytes]:
    data = open(path, "rb").read()
    out, i = [], 0
    while i + 4 <= len(data):
        n = int.from_bytes(data[i:i + 4], "big")
        out.append(data[i + 4:i + 4 + n])
        i += 4 + n
    return out


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "capture":
        sys.exit(capture(sys.argv[2], sys.argv[3]))
    print("usage: python -m tests.netns capture IFACE FILE", file=sys.stderr)
    sys.exit(2)
