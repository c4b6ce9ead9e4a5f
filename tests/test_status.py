"""The status line (tools/status.py): `hunt up`, `hunt sim`, `hunt plot --animate`.

The pieces with a fake clock; then a real `hunt up` and a real `hunt sim` with stderr on a
pseudo-terminal (pty), read back through a small terminal model (erase-line, carriage return,
newline), so what a person would see is what is checked: one line that updates, never mixed
with the launcher's, the children's or the summary's lines.
"""

from __future__ import annotations

import io
import os
import pty
import re
import select
import subprocess
import sys
import time

import pytest

from tools import status as S
from tests.runtime_helpers import REPO

ERASE = "\r\x1b[K"
STATUS_RE = re.compile(r"^t=\d+\.\d/\d+\.\d s  \d+ robots  (\d+\.\d\d|-)x real time  (late \d+  )?encirclement ")
MIN_UPDATES_PER_S = 2.0  # the floor on a terminal
RUN_TIMEOUT_S = 120.0


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class FakeTty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_terminal_line_redraws_at_most_every_redraw_s_and_clears_around_other_lines():
    clock, out = FakeClock(), FakeTty()
    line = S.StatusLine(out, clock=clock)
    for i in range(1000):  # 10 s of calls every 0.01 s: one redraw per REDRAW_S (+ one call)
        clock.t = i * 0.01
        line.show(f"t={i}")
    assert 10.0 / (S.REDRAW_S + 0.01) <= line.redraws <= 10.0 / S.REDRAW_S + 1
    assert line.redraws >= MIN_UPDATES_PER_S * 10.0
    line.print("[world] something")
    line.close()
    text = out.getvalue()
    # the other line starts on an erased line and ends with a newline; the status comes back
    assert f"{ERASE}[world] something\nt=999" in text
    assert text.endswith(ERASE)


def test_plain_line_every_10_s_elsewhere_and_quiet_prints_nothing():
    clock, out = FakeClock(), io.StringIO()
    line = S.StatusLine(out, tty=False, prefix="hunt up: ", clock=clock)
    for i in range(350):  # 35 s of calls every 0.1 s
        clock.t = i * 0.1
        line.show(f"t={i / 10:.1f}")
    lines = out.getvalue().splitlines()
    assert lines == ["hunt up: t=10.0", "hunt up: t=20.0", "hunt up: t=30.0"]
    quiet = io.StringIO()
    q = S.StatusLine(quiet, enabled=False)
    q.show("x", force=True)
    q.print("y")
    assert quiet.getvalue() == "y\n"


def test_encirclement_so_far_is_the_rms_over_the_window():
    enc = S.Encirclement(5.0, (1.0, 2.0))
    enc.add(0.5, (0.0, 0.0), [(10.0, 0.0)])  # before the window: now only
    assert enc.window is None and enc.now == pytest.approx(1.0)
    assert "(now" in enc.text(0.5)
    enc.add(1.0, (0.0, 0.0), [(6.0, 0.0), (0.0, 4.0)])  # errors 0.2, -0.2
    enc.add(2.0, (0.0, 0.0), [(5.0, 0.0)])  # 0
    assert enc.window == pytest.approx((0.08 / 3) ** 0.5)
    enc.add(2.5, (0.0, 0.0), [(50.0, 0.0)])  # after the window: not counted
    assert enc.window == pytest.approx((0.08 / 3) ** 0.5)


# ------------------------------------------------------------------ real commands on a pty


def screen(raw: str) -> tuple[list[str], list[str]]:
    """(committed lines, status texts drawn) of a byte stream as a terminal shows it."""
    lines, drawn, cur = [], [], ""
    i = 0
    raw = raw.replace("\r\n", "\n")
    while i < len(raw):
        if raw.startswith(ERASE, i):
            if cur.startswith("t="):
                drawn.append(cur)
            cur = ""
            i += len(ERASE)
            continue
        ch = raw[i]
        if ch == "\n":
            lines.append(cur)
            cur = ""
        elif ch == "\r":
            cur = ""
        else:
            cur += ch
        i += 1
    if cur.startswith("t="):
        drawn.append(cur)
    return lines, drawn


def on_pty(*argv: str, stdout_to_pty: bool = True) -> tuple[str, list[tuple[float, str]], int]:
    """Run `hunt ARGV` with stderr (and stdout) on a pty; (all output, (time, chunk) read, rc)."""
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "tools", *argv], cwd=REPO, stdin=subprocess.DEVNULL,
                            stdout=slave if stdout_to_pty else subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    chunks: list[tuple[float, str]] = []
    t_end = time.monotonic() + RUN_TIMEOUT_S
    try:
        while time.monotonic() < t_end:
            r, _, _ = select.select([master], [], [], 0.2)
            if r:
                try:
                    data = os.read(master, 65536)
                except OSError:  # EIO: every writer closed the pty
                    break
                if not data:
                    break
                chunks.append((time.monotonic(), data.decode(errors="replace")))
            elif proc.poll() is not None:
                break
        rc = proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    return "".join(c for _, c in chunks), chunks, rc


@pytest.mark.slow
def test_hunt_up_status_line_on_a_terminal():
    """A realtime `hunt up` with stderr on a pty: the status line updates >= 2 times a second
    in the issue's form, and every other line (launcher, router, world, agents, summary) is
    whole: never joined to a status text."""
    raw, chunks, rc = on_pty("up", "hunt", "--robots", "2", "--duration", "4", "--clock", "realtime", "--no-record",
                             "--set", "run.window_s=[1, 4]")
    assert rc == 0, raw[-3000:]
    lines, drawn = screen(raw)
    running = [d for d in drawn if STATUS_RE.match(d)]
    assert running, drawn[:5]
    times = [t for t, c in chunks if re.search(r"t=\d+\.\d/4\.0 s  2 robots", c)]
    span = times[-1] - times[0]
    print(f"\n[status] {len(running)} run updates over {span:.2f} s; last: {running[-1]!r}")
    assert len(running) / max(span, 1e-9) >= MIN_UPDATES_PER_S
    assert any("(window)" in d for d in running)  # the window [1, 4] s started
    assert all("late " in d for d in running)
    for line in lines:
        assert "t=" not in line or "x real time" not in line, f"a status text was left in a line: {line!r}"
    assert any(line.startswith("[world] run ") and "done:" in line for line in lines), lines
    summary = [line for line in lines if re.match(r"^(scenario|robots|realtime_factor) +\S", line)]
    assert len(summary) == 3, lines[-40:]
    assert raw.rstrip().endswith(lines[-1].rstrip())  # nothing drawn after the summary


@pytest.mark.slow
def test_hunt_sim_status_line_on_a_terminal_and_quiet():
    raw, _, rc = on_pty("sim", "follow", "--robots", "2", "--duration", "30", "--json", stdout_to_pty=True)
    assert rc == 0, raw[-2000:]
    lines, drawn = screen(raw)
    assert any(re.match(r"^t=\d+\.\d/30\.0 s  2 robots  \d+\.\d\dx real time  encirclement ", d) for d in drawn), drawn
    assert lines[-1].startswith("{"), lines[-3:]  # the JSON summary on a line of its own
    raw, _, rc = on_pty("sim", "follow", "--robots", "2", "--duration", "30", "--json", "--quiet")
    assert rc == 0
    assert ERASE not in raw and "t=" not in raw.replace('"t_s"', "")


def test_hunt_writes_each_line_whole_even_unbuffered():
    """The children of `hunt up` share one pipe to the launcher's stderr (the relay above). Run
    unbuffered (PYTHONUNBUFFERED=1, as CI machines often are), print() writes a line's text and
    its newline as two writes, and two processes ending at once can splice their lines (the
    likely cause of the pty test above once missing the world's "done" line in a local CI run:
    the world and the agents log "done" at the same moment). `hunt`'s main makes
    stdout and stderr line-buffered, so a line leaves in one write."""
    code = ("import sys\nfrom tools.cli import main\nmain(['--help'])\n"
            "print(sys.stderr.write_through, sys.stderr.line_buffering, sys.stdout.write_through, "
            "sys.stdout.line_buffering)")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-4:] == ["False", "True", "False", "True"], out.stdout[-300:]
