"""The status line of long commands (`hunt up`, `hunt sim`, `hunt plot --animate`).

On a terminal (stderr is a tty): one self-updating line, redrawn at most every REDRAW_S (4 a
second), erased before any other line is printed and when the command ends, so the lines of the
launcher and of its children, and the summary, are never mixed with it. Elsewhere (compose
logs, CI, a file): the same text as a plain line every PLAIN_EVERY_S of wall time. `--quiet`:
neither.

`hunt up`'s children write to the launcher's stderr; while the line is on a terminal, the
launcher points its file descriptor 2 (which every child inherits) at a pipe (StderrRelay) and
one thread copies each complete line to the terminal, erasing and redrawing the status around
it. The relay never stops reading, so a child never waits on it longer than on the terminal.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time

REDRAW_S = 0.25  # s wall between two redraws on a terminal (>= 2 a second, as asked)
PLAIN_EVERY_S = 10.0  # s wall between two plain lines when stderr is not a terminal
_ERASE = "\r\x1b[K"


class StatusLine:
    """One status line on `stream`: `show(text)` as often as you like; `print(line)` for any
    other line; `close()` at the end."""

    def __init__(self, stream=None, *, enabled: bool = True, tty: bool | None = None, prefix: str = "",
                 redraw_s: float = REDRAW_S, plain_every_s: float = PLAIN_EVERY_S, clock=time.monotonic,
                 fd: int | None = None):
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = self.stream.isatty() if tty is None else tty
        self.prefix = prefix
        self.redraw_s, self.plain_every_s = redraw_s, plain_every_s
        self._clock = clock
        self._fd = fd  # write here with os.write instead of the stream (the relay's terminal)
        self._lock = threading.RLock()
        self._text = ""
        self._drawn = False
        self._last = -math.inf
        self._started = clock()
        self.redraws = 0

    def _write(self, s: str) -> None:
        if self._fd is not None:
            data = s.encode(errors="replace")
            while data:
                try:
                    n = os.write(self._fd, data)
                except InterruptedError:
                    continue
                except OSError:
                    return
                data = data[n:]
        else:
            try:
                self.stream.write(s)
                self.stream.flush()
            except (OSError, ValueError):
                pass

    def due(self) -> bool:
        """True when a show() now would print (so the caller can skip making the text)."""
        if not self.enabled:
            return False
        gap = self.redraw_s if self.tty else self.plain_every_s
        now = self._clock()
        if not self.tty and self._last == -math.inf:  # the first plain line after a full period
            return now - self._started >= gap
        return now - self._last >= gap

    def show(self, text: str, force: bool = False) -> None:
        if not self.enabled:
            return
        with self._lock:
            self._text = text
            if not force and not self.due():
                return
            self._last = self._clock()
            if self.tty:
                width = _width(self.stream if self._fd is None else self._fd)
                self._write(_ERASE + (self.prefix + text)[: max(10, width - 1)])
                self._drawn = True
            else:
                self._write(f"{self.prefix}{text}\n")
            self.redraws += 1

    def print(self, line: str) -> None:
        """Another line (ends with a newline or not), the status redrawn after it."""
        with self._lock:
            if self._drawn:
                self._write(_ERASE)
            self._write(line if line.endswith("\n") else line + "\n")
            if self._drawn and self.enabled:
                width = _width(self.stream if self._fd is None else self._fd)
                self._write((self.prefix + self._text)[: max(10, width - 1)])

    def clear(self) -> None:
        """Erase the line (it comes back at the next show())."""
        with self._lock:
            if self._drawn:
                self._write(_ERASE)
                self._drawn = False
                self._last = -math.inf

    def close(self) -> None:
        self.clear()
        self.enabled = False


def _width(stream_or_fd) -> int:
    try:
        fd = stream_or_fd if isinstance(stream_or_fd, int) else stream_or_fd.fileno()
        cols = os.get_terminal_size(fd).columns
    except (OSError, ValueError, AttributeError):
        return 120
    return cols if cols > 0 else 120  # a pseudo-terminal nobody sized


class StderrRelay:
    """Point this process's fd 2 (inherited by every child started from now on) at a pipe;
    a thread copies each complete line to the real stderr through `status.print`."""

    def __init__(self):
        self.term = os.dup(2)  # the terminal, for the status line and the relayed lines
        self._r, self._w = os.pipe()
        self.status: StatusLine | None = None
        self._thread: threading.Thread | None = None

    def start(self, status: StatusLine) -> None:
        self.status = status
        sys.stderr.flush()
        os.dup2(self._w, 2)
        self._thread = threading.Thread(target=self._run, name="stderr-relay", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._r, 65536)
            except InterruptedError:
                continue
            except OSError:
                break
            if not chunk:
                break
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                self.status.print(line.decode(errors="replace"))
        if buf:
            self.status.print(buf.decode(errors="replace"))

    def stop(self, timeout_s: float = 1.0) -> None:
        """Give fd 2 back to the terminal; relay what the children still wrote (until every
        holder of the pipe closed it, or timeout_s)."""
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os.dup2(self.term, 2)
        os.close(self._w)
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._thread is None or not self._thread.is_alive():
            os.close(self._r)
        os.close(self.term)


class Encirclement:
    """RMS of d_it / R_t - 1 over the robot-samples of the window so far (the summary's
    encirclement_error, tick by tick), and the value at the latest tick."""

    def __init__(self, R_t: float, window_s: tuple[float, float]):
        self.R_t, self.w0, self.w1 = float(R_t), float(window_s[0]), float(window_s[1])
        self._sq, self._n = 0.0, 0
        self.now: float | None = None

    def add(self, t_s: float, target_xy, robot_xys) -> None:
        tx, ty = target_xy
        sq, n = 0.0, 0
        for x, y in robot_xys:
            e = math.hypot(tx - x, ty - y) / self.R_t - 1.0
            if math.isfinite(e):
                sq += e * e
                n += 1
        self.now = math.sqrt(sq / n) if n else None
        if self.w0 <= t_s <= self.w1:
            self._sq += sq
            self._n += n

    @property
    def window(self) -> float | None:
        return math.sqrt(self._sq / self._n) if self._n else None

    def text(self, t_s: float) -> str:
        if self.window is not None:
            return f"encirclement {self.window:.3f} (window)"
        if self.now is not None:
            return f"encirclement {self.now:.3f} (now; window from {self.w0:g} s)"
        return "encirclement -"


def run_text(t_s: float, duration_s: float, robots: int | None, rtf: float | None, late: int | None,
             enc: str) -> str:
    """`t=12.3/120.0 s  4 robots  1.00x real time  late 0  encirclement 0.031 (window)`."""
    parts = [f"t={t_s:.1f}/{duration_s:.1f} s"]
    if robots is not None:
        parts.append(f"{robots} robots")
    parts.append(f"{rtf:.2f}x real time" if rtf is not None and math.isfinite(rtf) else "-x real time")
    if late is not None:
        parts.append(f"late {late}")
    parts.append(enc)
    return "  ".join(parts)


class RunWatch:
    """What `hunt up`'s status line shows, from the raw truth and progress payloads the
    launcher receives (msgpack read directly: ~30 us a truth at 32 robots, no validation;
    a payload that does not read is skipped, the summary counts it)."""

    def __init__(self, duration_s: float, R_t: float, window_s: tuple[float, float], clock=time.monotonic):
        self.duration_s = float(duration_s)
        self.enc = Encirclement(R_t, window_s)
        self._clock = clock
        self._lock = threading.Lock()
        self.k = -1
        self.t_s = 0.0
        self.robots: int | None = None
        self.late: int | None = None
        self.waiting: tuple[int, int] | None = None  # (joined, wanted) while the world waits
        self._first: tuple[float, float] | None = None  # (t_s, wall) of the first tick seen
        self._latest_wall = None

    def on_truth(self, data: bytes) -> None:
        import msgpack

        try:
            d = msgpack.unpackb(data)
            k, t_s, states, target = int(d["k"]), float(d["t_s"]), d["states"], d["target"]
            xys = [(float(s[0]), float(s[2])) for s in states]
            txy = (float(target[0]), float(target[2]))
        except (ValueError, TypeError, KeyError, IndexError, msgpack.UnpackException):
            return
        now = self._clock()
        with self._lock:
            if k <= self.k:  # a repeated or reordered tick
                return
            self.k, self.t_s, self.robots = k, t_s, len(xys)
            if self._first is None:
                self._first = (t_s, now)
            self._latest_wall = now
            self.enc.add(t_s, txy, xys)

    def on_progress(self, data: bytes) -> None:
        import msgpack

        try:
            late = msgpack.unpackb(data)["late"]
        except (ValueError, TypeError, KeyError, msgpack.UnpackException):
            return
        if isinstance(late, int) and not isinstance(late, bool):
            self.late = late if self.late is None else max(self.late, late)

    def text(self, wanted_robots: int, clock_msg=None) -> str:
        with self._lock:
            if self.k < 0:
                joined = len(clock_msg.robots) if clock_msg is not None else 0
                return f"t=0.0/{self.duration_s:.1f} s  waiting for robots: {joined} of {wanted_robots} joined"
            rtf = None
            if self._first is not None and self._latest_wall is not None:
                wall = self._latest_wall - self._first[1]
                if wall > 0.2:
                    rtf = (self.t_s - self._first[0]) / wall
            return run_text(self.t_s, self.duration_s, self.robots, rtf, self.late, self.enc.text(self.t_s))
