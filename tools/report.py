"""`hunt report`, `hunt plot` and `hunt mcap recover`: everything computed from a recording.

`load_run` rebuilds the Truth, Estimate and Stats messages from the raw channels (protobuf,
or JSON in a format-1 file; each validated by protocol.decode), the scenario from
the "huntswarm" metadata, and the RunLog with tools.launcher.RunLogBuilder (one message at a
time into the arrays), the builder `hunt up` uses: `hunt report` then prints through the
same code as `hunt sim` and `hunt up` (tools.cli._finish), so a run and its recording give
the same numbers. What only
the process knew (start-up time) is absent; wall_s is the world's tick-loop time from its
final Stats, as `hunt up` reports it.

A file that holds only ticks 0..k of its run (recovered after a killed recorder, or the world
died) gives the RunLog of those ticks: `hunt report` then prints the steps, duration and
window the file holds (tools.cli._finish) and `warn_partial` says so in one line.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

from agent import protocol as P
from agent.params import Scenario
from tools import mcap_io as M
from tools.launcher import RunLogBuilder
from tools.runlog import RunLog


@dataclass
class RunData:
    scenario: Scenario
    clock: str
    log: RunLog
    wall_s: float
    extra: dict  # summary keys beyond summarize(): messages, recording
    ticks: int  # truth messages found
    truncated_run: bool  # the run did not reach its last tick in this file


def _wanted(run: str, topic: str, schema: str) -> bool:
    if schema == "hunt.Truth":
        return topic == P.key_world(run, "truth")
    if schema == "hunt.Stats":
        return topic == P.key_world(run, "stats")
    if schema == "hunt.Estimate":
        return topic.startswith(f"{P.key_root(run)}/robot/") and topic.endswith("/estimate")
    return False


def recorder_load(end: dict[str, str] | None) -> dict | None:
    """What the recorder said of its own load in the file's end metadata: messages it shed
    (its backlog was full) and its largest lag; None without an end record (a cut-short file)."""
    if not end:
        return None
    try:
        return {"shed": int(end.get("shed", "0")), "max_lag_s": float(end["max_lag_s"])}
    except (KeyError, ValueError):
        return None


def load_run(path: str) -> RunData:
    """The run held by the recording at `path`. Raises mcap_io.RecordingError (one line)."""
    with M.open_recording(path) as rec:
        load = recorder_load(rec.end_metadata)
        sc = rec.scenario()
        run = rec.run
        topics = sorted({t for t, s in rec.channels() if _wanted(run, t, s)})
        clock = rec.clock
        # one message at a time into the arrays: a long recording is not held as objects
        # a file of format 3 holds its estimates at 32 bits, as its run computed with them; an
        # earlier one every bit, as its run did: either way `hunt report` prints what the run did
        builder = RunLogBuilder(sc, clock, estimates_32=M.estimates_at_32_bits(rec.metadata))
        stats: P.Stats | None = None
        span_ns: list[int] = []  # [first, last] log_time of a truth message
        for m in rec.messages(topics) if topics else ():
            try:
                msg = M.decode_message(m)
            except P.ProtocolError as exc:
                raise M.RecordingError(f"{path}: a message on {m.topic} is not a valid {m.schema}: {exc}") from None
            if isinstance(msg, P.Truth):
                builder.add_truth(msg)
                span_ns[:] = [span_ns[0] if span_ns else m.log_time, m.log_time]
            elif isinstance(msg, P.Estimate):
                if P.robot_from_key(m.topic) == msg.robot:
                    builder.add_estimate(msg)
            elif isinstance(msg, P.Stats):
                stats = msg
    if not builder.ticks:
        raise M.RecordingError(f"{path} holds no truth messages of run '{run}' (nothing to report)")
    steps = sc.run.steps
    truncated_run = max(builder.ticks) < steps
    # a run cut short holds ticks 0..last only: its log (steps, duration, metrics) is that
    log = builder.build().first(max(builder.ticks) + 1)
    if stats is not None:
        messages = {"rejected": stats.rejected, "late": stats.late,
                    "latency_ms": {"p50": stats.latency_p50_ms, "p99": stats.latency_p99_ms}}
    else:
        messages = {"rejected": None, "late": None}
    messages["recorder"] = load
    if stats is not None and math.isfinite(stats.wall_s):
        wall_s = stats.wall_s
    else:  # no final Stats (the world was killed): the span of the truth messages received
        wall_s = (span_ns[1] - span_ns[0]) / 1e9
    return RunData(scenario=sc, clock=clock, log=log, wall_s=wall_s,
                   extra={"messages": messages, "recording": str(path)}, ticks=len(builder.ticks),
                   truncated_run=truncated_run)


def warn_partial(data: RunData, path: str, prog: str = "hunt") -> None:
    """One warning line for a file without every tick: what it holds and what is reported."""
    run = data.scenario.run
    if not data.truncated_run and data.ticks >= run.steps + 1:
        return
    text = f"{prog}: warning: {path} holds truth for {data.ticks} of {run.steps + 1} ticks"
    if not data.truncated_run:
        print(f"{text} (some ticks are missing)", file=sys.stderr)
        return
    t_end = float(data.log.t[-1])
    (w0, w1) = run.window_s
    text += (f" (the run did not finish while recording): steps, duration_s and the metrics are "
             f"of the {t_end:g} s it holds")
    if w0 <= t_end < w1:
        text += f"; window_s cut to [{w0:g}, {t_end:g}] of run.window_s [{w0:g}, {w1:g}]"
    elif t_end < w0:
        text += f"; it ends before run.window_s [{w0:g}, {w1:g}], so no window metrics"
    print(text, file=sys.stderr)


def plot(path: str, out_dir: str, animate: bool = False, status=None) -> list[Path]:
    """The figures of `hunt sim --plots` (and with `animate` the GIF) from a recording."""
    from tools import plots

    data = load_run(path)
    warn_partial(data, path)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    written = list(plots.write_figures(data.log, out_dir))
    if animate:
        written.append(plots.animate(data.log, Path(out_dir) / "run.gif", status=status))
    return written
