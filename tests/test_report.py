"""`hunt report` / `hunt plot` of a recording that holds only part of its run (issue 11, 10).

A synthetic 4-robot run of 60 s (tests.test_plots.circling_log, dt 0.25 s, window [30, 55] s)
is written as Truth, Estimate and Stats messages into an MCAP file with small chunks, the
file is cut at 60 % of its bytes and rebuilt by `hunt mcap recover`, as after a killed
recorder. `hunt report` of the rebuilt file reports the steps, the duration and the window it
holds (the warning says so), and its metrics are those of the held ticks. Everything runs in
this process (tools.cli.main), no router or world: a few seconds.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent import protocol as P
from tests.test_plots import DT_S, K, circling_log
from tools import cli
from tools import hunt_pb as HPB
from tools import mcap_io as M
from tools.metrics import summarize
from tools.plots import FIGURE_NAMES
from tools.scenario_files import load_scenario

RUN = "partial"
WINDOW_S = (30.0, 55.0)
CUT_AT = 0.6  # share of the file's bytes kept before `hunt mcap recover`
CHUNK_BYTES = 8192  # small chunks: the cut loses little
T0_NS = 1_000_000_000


def scenario():
    return load_scenario("hunt", duration=(K - 1) * DT_S,
                         sets=[f"run.dt_s={DT_S}", f"run.window_s=[{WINDOW_S[0]}, {WINDOW_S[1]}]"])


def _messages(log):
    """(topic, schema name, log_time ns, message) of the run in `log`, in tick order."""
    present = np.isfinite(log.robots[..., 0])
    was = np.zeros(log.n_slots, dtype=bool)
    for k, t_s in enumerate(log.t):
        ids = tuple(int(r) for r in np.flatnonzero(present[k]))
        events = tuple((float(t_s), int(r), "join" if present[k, r] else "leave")
                       for r in np.flatnonzero(present[k] != was))
        was = present[k]
        ns = T0_NS + int(round(t_s * 1e9))
        yield P.key_world(RUN, "truth"), "hunt.Truth", ns, P.Truth(
            k, float(t_s), ids, tuple(tuple(log.robots[k, r]) for r in ids),
            tuple(tuple(log.u[k, r]) for r in ids), tuple(tuple(log.tau[k, r]) for r in ids),
            tuple(log.target[k]), tuple(log.force[k]), events)
        for r in ids:
            mates = tuple(j for j in ids if j != r)
            yield P.key_robot(RUN, r, "estimate"), "hunt.Estimate", ns + 1000, P.Estimate(
                r, k, mates, tuple(tuple(log.est_rel[k, r, j]) for j in mates),
                tuple(log.est_target[k, r]), tuple(log.est_force[k, r]))
    yield P.key_world(RUN, "stats"), "hunt.Stats", ns + 2000, P.Stats(0, 0, 0, 1.0, 2.0, 3.0, k + 1)


def write_recording(path, log, sc) -> None:
    with open(path, "wb") as fh:
        w = M.RecordingWriter(fh, M.recording_metadata(RUN, sc, "lockstep", started_ns=T0_NS),
                              chunk_bytes=CHUNK_BYTES)
        for cls in (P.Truth, P.Estimate, P.Stats):
            w.schema(f"hunt.{cls.__name__}", HPB.SCHEMA_DATA, HPB.ENCODING)
        for seq, (topic, schema, ns, msg) in enumerate(_messages(log)):
            w.message(w.channel(topic, schema), ns, HPB.encode(msg), publish_time=ns, sequence=seq)
        w.finish({"ended_by": "the run is done"})


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    status = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return status, out.out, out.err


def truth_ticks(path) -> list[int]:
    with M.open_recording(path) as rec:
        return sorted(M.decode_message(m).k for m in rec.messages([P.key_world(RUN, "truth")]))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """{"log", "full", "recovered"}: the run, its complete recording, the cut + recovered one."""
    d = tmp_path_factory.mktemp("partial")
    log = circling_log(4)
    full, cut, recovered = d / "full.mcap", d / "cut.mcap", d / "recovered.mcap"
    write_recording(full, log, scenario())
    data = full.read_bytes()
    cut.write_bytes(data[: int(CUT_AT * len(data))])
    assert cli.main(["mcap", "recover", str(cut), str(recovered)]) == 0
    return {"log": log, "full": full, "recovered": recovered, "dir": d}


def test_report_of_the_complete_file_is_the_whole_run(files, capsys):
    status, out, err = run_cli(capsys, "report", files["full"], "--json")
    assert status == 0, err
    rep = json.loads(out)
    assert (rep["steps"], rep["duration_s"], rep["window_s"]) == (K - 1, (K - 1) * DT_S, list(WINDOW_S))
    assert "warning" not in err, err


def test_report_of_a_recovered_file_reports_the_steps_duration_and_window_it_holds(files, capsys):
    ticks = truth_ticks(files["recovered"])
    last = ticks[-1]
    t_end = last * DT_S
    assert ticks == list(range(last + 1)) and WINDOW_S[0] < t_end < WINDOW_S[1], (last, t_end)

    status, out, err = run_cli(capsys, "report", files["recovered"], "--json")
    assert status == 0, err
    rep = json.loads(out)
    print(f"\n[recovered] holds ticks 0..{last} of 0..{K - 1}: steps {rep['steps']}, duration_s "
          f"{rep['duration_s']}, window_s {rep['window_s']}; {err.strip()}")
    assert rep["steps"] == last
    assert rep["duration_s"] == pytest.approx(t_end)
    assert rep["window_s"] == [WINDOW_S[0], pytest.approx(t_end)]
    assert rep["realtime_factor"] == pytest.approx(rep["duration_s"] / rep["wall_s"])
    (line,) = err.strip().splitlines()
    assert f"holds truth for {last + 1} of {K} ticks" in line
    assert f"the {t_end:g} s it holds" in line and f"window_s cut to [30, {t_end:g}]" in line

    # the metrics are the held ticks' (with the window they cover), not NaN-padded to 60 s
    held = files["log"].first(last + 1)
    held.window_s = (WINDOW_S[0], t_end)
    want = summarize(held)
    for key in ("distance_to_target_m", "encirclement_error", "max_angular_gap_ratio",
                "target_speed_final_mps", "reversing_fraction_window", "robots"):
        assert rep[key] == want[key], key
    assert rep["max_angular_gap_ratio"] is not None and rep["target_speed_final_mps"] is not None

    status, out, _ = run_cli(capsys, "report", files["recovered"])  # the table says the same
    assert status == 0
    rows = dict(ln.split(None, 1) for ln in out.splitlines() if ln.strip())
    assert rows["steps"] == str(last) and rows["duration_s"] == f"{t_end:.4g}"


def test_report_of_a_file_that_ends_before_the_window(files, capsys):
    """Cut before the window starts: no window metrics, window_s as run.window_s, and the
    warning says the file ends before it."""
    short = files["dir"] / "short.mcap"
    data = files["full"].read_bytes()
    (files["dir"] / "short-cut.mcap").write_bytes(data[: int(0.3 * len(data))])
    assert cli.main(["mcap", "recover", str(files["dir"] / "short-cut.mcap"), str(short)]) == 0
    capsys.readouterr()
    last = truth_ticks(short)[-1]
    assert last * DT_S < WINDOW_S[0]
    status, out, err = run_cli(capsys, "report", short, "--json")
    assert status == 0, err
    rep = json.loads(out)
    assert rep["steps"] == last and rep["duration_s"] == pytest.approx(last * DT_S)
    assert rep["window_s"] == list(WINDOW_S) and rep["encirclement_error"] is None
    assert "ends before run.window_s [30, 55]" in err


def test_plot_of_a_recovered_file_lists_every_file_it_wrote(files, capsys):
    out_dir = files["dir"] / "figures"
    status, out, err = run_cli(capsys, "plot", files["recovered"], "--out", out_dir)
    assert status == 0, err
    written = sorted(p.name for p in out_dir.iterdir())
    assert written == sorted(FIGURE_NAMES)
    (line,) = [ln for ln in err.splitlines() if str(out_dir) in ln]
    assert line.startswith("hunt plot: wrote 7 files to") and all(n in line for n in written), line
