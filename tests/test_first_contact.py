"""A newcomer's first hour (issue 11): no traceback and no silence from any command.

* the world dying at any phase of `hunt up` (waiting for robots, running, after the run)
  ends it within WORLD_DEATH_MAX_S, non-zero, with one line saying the world died;
* environmental failures give one line and an exit status, never a traceback: a port in use
  (`hunt up --listen`, `hunt router`), no router there, a wrong password (world, agent,
  record);
* output paths (--plots, --trajectory, --record) that cannot be written: exit 2 in under
  OUTPUT_CHECK_MAX_S, before any process starts;
* a run that ends before (or inside) its evaluation window says so, naming run.window_s;
* the first run compiles the estimator kernels once (not once per agent) and says so; a
  later run loads them silently; agents are forked from one warm server;
* every leave is printed with its cause; Ctrl-C prints the summary of what ran and the path
  of a complete recording.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from agent import protocol as P
from tests.runtime_helpers import REPO, ClockWatch, Procs, client_session, descendants_of, loopback_endpoint, \
    no_traceback, proc_role, wait_for
from tools.acl import credential_users, write_credentials_dir
from tools.mcap_io import open_recording

WORLD_DEATH_MAX_S = 3.0  # s wall, the world dies -> `hunt up` has exited (issue 11)
OUTPUT_CHECK_MAX_S = 2.0  # s wall, a bad output path -> exit 2 (issue 11)
CLI_TIMEOUT_S = 60.0  # s wall, a command that should end by itself
START_TIMEOUT_S = 60.0  # s wall, `hunt up` until its world runs
# issue 11's start-up targets (empty cache <= 8 s, filled <= 3 s on 2 idle cores) are measured
# by benchmarks/bench_startup.py; here only a bound no loaded machine should pass by accident
START_SANITY_MAX_S = 30.0  # s, startup_s of a 4-robot `hunt up`, either cache
POLL_S = 0.005  # s, fast enough to freeze the agent server while it imports


def hunt(*args: str, env: dict | None = None, timeout_s: float = CLI_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout_s, env=env, stdin=subprocess.DEVNULL)


def one_error_line(err: str, needle: str) -> None:
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if needle in line]
    assert len(lines) == 1, err


# ------------------------------------------------------------------ the world dies at any phase


def _up(procs: Procs, run_name: str, *args: str):
    return procs.start("up", "up", "hunt", "--run", run_name, "--no-record", *args)


def _world_of(up, procs: Procs) -> int:
    def find():
        kids = descendants_of(up.pid)
        procs.adopt(kids)
        assert up.poll() is None, up.stderr()[-2000:]
        worlds = [p for p in kids if proc_role(p) == "world"]
        return worlds[0] if worlds else None

    return wait_for(find, START_TIMEOUT_S, "the world process", poll_s=POLL_S)


def _assert_ends_quickly(up, t_kill: float, phase: str) -> None:
    rc = up.wait(WORLD_DEATH_MAX_S + 10.0)
    elapsed = time.monotonic() - t_kill
    err = up.stderr()
    print(f"\n[world died {phase}] hunt up exit {rc} after {elapsed:.2f} s")
    assert rc != 0, err[-2000:]
    assert elapsed < WORLD_DEATH_MAX_S, err[-2000:]
    one_error_line(err, "the world died")
    assert f"the world died (killed by SIGKILL) {phase}" in err, err[-2000:]
    no_traceback(up)


@pytest.mark.slow
def test_the_world_dying_while_robots_join_ends_hunt_up_at_once(procs, run_name):
    # the agent server is frozen while it imports (it forks agents only once ready, ~1 s):
    # no robot can come, the world waits for them, and hunt up must not hang on the frozen
    # server either
    up = _up(procs, run_name, "--duration", "20")

    def server():
        found = [p for p in descendants_of(up.pid) if proc_role(p) == "agent-server"]
        return found[0] if found else None

    servers = [wait_for(server, START_TIMEOUT_S, "the agent server", poll_s=POLL_S)]
    os.kill(servers[0], signal.SIGSTOP)
    world = _world_of(up, procs)
    try:
        wait_for(lambda: "waiting for 4 robot(s)" in up.stderr(), START_TIMEOUT_S, "the world to wait for robots")
        time.sleep(0.5)
        assert "starting," not in up.stderr(), up.stderr()[-2000:]
        t_kill = time.monotonic()
        os.kill(world, signal.SIGKILL)
        _assert_ends_quickly(up, t_kill, "while waiting for robots to join")
    finally:
        try:
            os.kill(servers[0], signal.SIGCONT)
        except ProcessLookupError:
            pass


@pytest.mark.slow
def test_the_world_dying_during_the_run_ends_hunt_up_at_once(procs, run_name):
    up = _up(procs, run_name, "--duration", "60", "--clock", "realtime", "--rate", "4")
    world = _world_of(up, procs)
    wait_for(lambda: "starting," in up.stderr(), START_TIMEOUT_S, "the run to start")
    time.sleep(1.0)
    t_kill = time.monotonic()
    os.kill(world, signal.SIGKILL)
    _assert_ends_quickly(up, t_kill, "during the run (t = ")


@pytest.mark.slow
def test_the_world_dying_after_the_run_ends_hunt_up_at_once(procs, run_name):
    # the world is frozen as soon as its final clock ("done") has left it (it then lingers
    # 0.2 s), and killed. Its "done" log line alone is not enough: the clock is put just
    # before it, and a world frozen at once under load had not yet sent it (CI, once)
    ep = loopback_endpoint()
    up = _up(procs, run_name, "--duration", "5", "--listen", ep, "--no-auth")
    world = _world_of(up, procs)
    session = wait_for(lambda: _session_or_none(ep), START_TIMEOUT_S, "a session on hunt up's router")
    try:
        watch = ClockWatch()
        sub = session.declare_subscriber(P.key_world(run_name, "clock"), watch.on_clock)
        watch.wait_until(lambda c: c.state == "done", START_TIMEOUT_S, "the run's final clock")
        wait_for(lambda: f"run '{run_name}' done:" in up.stderr(), START_TIMEOUT_S, "the run to end", poll_s=POLL_S)
        os.kill(world, signal.SIGSTOP)
        sub.undeclare()
    finally:
        session.close()
    time.sleep(0.5)  # the launcher has seen the final clock
    t_kill = time.monotonic()
    os.kill(world, signal.SIGKILL)
    _assert_ends_quickly(up, t_kill, "after the run ended")


def _session_or_none(endpoint: str):
    try:
        return client_session(endpoint)
    except zenoh.ZError:  # the router is not listening yet
        return None


# ------------------------------------------------------------------ environmental failures


@pytest.fixture
def taken_endpoint():
    """An endpoint whose port something else listens on."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.mark.parametrize("command", ["up", "router"])
def test_a_port_in_use_is_one_line_and_exit_2(taken_endpoint, command):
    args = (["up", "hunt", "--duration", "2", "--no-record", "--listen", taken_endpoint] if command == "up"
            else ["router", "--listen", taken_endpoint])
    t0 = time.monotonic()
    r = hunt(*args)
    print(f"\n[{command} on a taken port] exit {r.returncode} after {time.monotonic() - t0:.2f} s: {r.stderr.strip()}")
    assert r.returncode == 2, r.stderr
    one_error_line(r.stderr, f"cannot listen on {taken_endpoint}: address in use")
    assert "router.rs" not in r.stderr and ".cargo" not in r.stderr  # zenoh's own source paths stay out


EXIT_NO_ROUTER = {"world": 4, "agent": 3, "record": 4}


def _client_args(command: str, endpoint: str, tmp_path) -> list[str]:
    if command == "world":
        return ["world", "hunt", "--connect", endpoint, "--run", "nobody"]
    if command == "agent":
        return ["agent", "--connect", endpoint, "--run", "nobody", "--join-timeout-s", "5"]
    return ["record", str(tmp_path / "x.mcap"), "--connect", endpoint, "--run", "nobody"]


@pytest.mark.parametrize("command", sorted(EXIT_NO_ROUTER))
def test_no_router_there_is_one_line_and_an_exit_status(command, tmp_path):
    endpoint = loopback_endpoint()  # nothing listens there
    r = hunt(*_client_args(command, endpoint, tmp_path))
    assert r.returncode == EXIT_NO_ROUTER[command], r.stderr
    one_error_line(r.stderr, f"error: cannot reach the router at {endpoint}: no router listens there")


@pytest.fixture(scope="module")
def guarded_router(tmp_path_factory):
    """A router with access control; the users of a 1-robot run and their password files."""
    d = tmp_path_factory.mktemp("guarded") / "creds"
    write_credentials_dir(d, credential_users(1), 0o600)
    endpoint = loopback_endpoint()
    with Procs(d / "procs") as procs:
        p = procs.start("router", "router", "--listen", endpoint, "--dictionary", str(d / "users"),
                        "--run", "guarded")
        wait_for(lambda: "listening on" in p.stderr(), 30.0, "the router")
        yield endpoint, d


@pytest.mark.parametrize("command", sorted(EXIT_NO_ROUTER))
def test_a_wrong_password_is_one_line_and_an_exit_status(guarded_router, command, tmp_path):
    endpoint, _ = guarded_router
    wrong = tmp_path / "wrong"
    wrong.write_text("not-the-password\n")
    user = {"world": "world", "agent": "robot-0", "record": "recorder"}[command]
    args = [a.replace("nobody", "guarded") for a in _client_args(command, endpoint, tmp_path)]
    r = hunt(*args, "--user", user, "--password-file", str(wrong))
    assert r.returncode == EXIT_NO_ROUTER[command], r.stderr
    one_error_line(r.stderr, f"cannot reach the router at {endpoint}: no router listens there, "
                             f"or it refused user '{user}' (wrong password?)")


# ------------------------------------------------------------------ outputs checked first


@pytest.mark.parametrize(("command", "flag"), [("sim", "--plots"), ("sim", "--trajectory"), ("up", "--plots"),
                                             ("up", "--trajectory"), ("up", "--record")])
def test_an_unwritable_output_fails_before_the_run(command, flag, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    path = str(blocker / ("figs" if flag == "--plots" else "out.npz" if flag == "--trajectory" else "run.mcap"))
    t0 = time.monotonic()
    r = hunt(command, "hunt", flag, path)
    elapsed = time.monotonic() - t0
    assert r.returncode == 2, r.stderr
    one_error_line(r.stderr, f"error: {flag} {path}:")
    assert elapsed < OUTPUT_CHECK_MAX_S, elapsed
    assert "router" not in r.stderr and "[world]" not in r.stderr  # nothing was started


# ------------------------------------------------------------------ the evaluation window


@pytest.mark.slow
def test_a_run_that_ends_before_its_window_says_so_once():
    r = hunt("sim", "hunt", "--duration", "3", "--json")
    assert r.returncode == 0, r.stderr
    one_error_line(r.stderr, "warning: the run ends at 3 s, before its evaluation window run.window_s = [60, 110]")
    assert "--set 'run.window_s=" in r.stderr
    assert json.loads(r.stdout)["encirclement_error"] is None
    inside = hunt("sim", "hunt", "--duration", "80", "--json")
    one_error_line(inside.stderr, "the window metrics cover [60, 80] s only")
    full = hunt("sim", "follow", "--duration", "110", "--json")
    assert "warning" not in full.stderr, full.stderr


# ------------------------------------------------------------------ the first run


def _startup(cache_dir, run_name: str) -> tuple[float, str]:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir)}
    r = hunt("up", "hunt", "--duration", "2", "--no-record", "--json", "--run", run_name, env=env,
             timeout_s=180.0)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout)["startup_s"], r.stderr


@pytest.mark.slow
def test_the_first_run_compiles_the_kernels_once_and_later_runs_load_them(tmp_path, run_name):
    cache = tmp_path / "numba-cache"
    cold_s, cold = _startup(cache, run_name + "-cold")
    warm_s, warm = _startup(cache, run_name + "-warm")
    print(f"\n[start-up, 4 robots] empty cache {cold_s:.2f} s, filled cache {warm_s:.2f} s")
    one_error_line(cold, "compiled the estimator kernels once for all agents")
    assert "[agent" not in "".join(line for line in cold.splitlines() if "compiled" in line), cold
    assert "compiled" not in warm and "loaded" not in warm, warm
    assert any(cache.rglob("*.nbi")), "the kernels were not cached"
    assert cold_s <= START_SANITY_MAX_S and warm_s <= START_SANITY_MAX_S, (cold_s, warm_s)


# ------------------------------------------------------------------ the console


@pytest.mark.slow
def test_every_leave_is_printed_with_its_cause_and_ctrl_c_prints_what_ran(procs, run_name, tmp_path):
    rec = tmp_path / "run.mcap"
    up = procs.start("up", "up", "hunt", "--run", run_name, "--duration", "120", "--clock", "realtime",
                     "--rate", "4", "--record", str(rec))
    wait_for(lambda: "starting," in up.stderr(), START_TIMEOUT_S, "the run to start")
    kids = descendants_of(up.pid)
    procs.adopt(kids)
    victim = sorted(p for p in kids if proc_role(p) == "agent")[0]
    os.kill(victim, signal.SIGKILL)
    wait_for(lambda: "left at t = " in up.stderr(), 10.0, "the leave to be printed")
    one_error_line(up.stderr(), "left at t = ")
    assert "its liveliness token vanished" in up.stderr()
    time.sleep(1.0)
    up.signal(signal.SIGINT)
    rc = up.wait(30.0)
    err = up.stderr()
    assert rc == 130, err[-2000:]
    no_traceback(up)
    rows = dict(line.split(None, 1) for line in up.stdout().splitlines() if line.strip())
    steps = int(rows["steps"])
    assert 0 < steps < 2400, rows
    assert float(rows["duration_s"]) == pytest.approx(steps * 0.05)
    assert rows["recording"].strip() == str(rec)
    one_error_line(err, "interrupted at t = ")
    assert f"recording {rec}" in err
    with open_recording(rec) as recording:  # complete: opens without recovery
        n_truth = sum(1 for m in recording.messages() if m.schema == "hunt.Truth")
    assert n_truth >= steps, (n_truth, steps)


@pytest.mark.slow
def test_forked_agents_equal_agents_started_as_new_interpreters(tmp_path, run_name):
    """HUNT_AGENT_SERVER=0 starts every agent as its own interpreter (the old way): the same
    lockstep run, bit for bit (forking changes where an agent comes from, not what it does).
    Compared with `hunt sim`, which the forked agents of the default `hunt up` equal bit for
    bit (tests/test_runtime.py): the in-process run is the cheaper reference."""
    up, sim = tmp_path / "interpreters.npz", tmp_path / "sim.npz"
    r = hunt("up", "hunt", "--duration", "10", "--no-record", "--run", f"{run_name}-0", "--trajectory", str(up),
             env={**os.environ, "HUNT_AGENT_SERVER": "0"}, timeout_s=180.0)
    assert r.returncode == 0, r.stderr[-3000:]
    r = hunt("sim", "hunt", "--duration", "10", "--trajectory", str(sim))
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = np.load(up), np.load(sim)
    for key in ("t", "robots", "target"):
        assert a[key].tobytes() == b[key].tobytes(), key


LONG_TMPDIR_CHARS = 110  # a temporary folder whose socket paths exceed AF_UNIX's ~107 bytes


@pytest.mark.slow
def test_a_temporary_folder_too_long_for_the_agent_servers_socket_is_one_line(tmp_path, run_name):
    """The agent server's socket lives in a fresh folder under TMPDIR; with a long TMPDIR its
    path is too long for AF_UNIX and `hunt up` died with a traceback (CI, session 17: a
    test's tmp_path under pytest-142). Now one line says so and the agents start as their own
    interpreters: the run ends normally."""
    tmp = tmp_path / ("t" * (LONG_TMPDIR_CHARS - len(str(tmp_path)) - 1))
    tmp.mkdir()
    r = hunt("up", "hunt", "--duration", "2", "--no-record", "--run", run_name,
             env={**os.environ, "TMPDIR": str(tmp)}, timeout_s=180.0)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    lines = [ln for ln in r.stderr.splitlines() if "the agent server could not start" in ln]
    assert len(lines) == 1 and str(tmp) in lines[0], r.stderr[-3000:]


@pytest.mark.slow
def test_a_run_that_lost_every_robot_exits_non_zero_and_says_so(procs, run_name):
    up = procs.start("up", "up", "hunt", "--run", run_name, "--duration", "12", "--clock", "realtime",
                     "--rate", "4", "--no-record")
    wait_for(lambda: "starting," in up.stderr(), START_TIMEOUT_S, "the run to start")
    kids = descendants_of(up.pid)
    procs.adopt(kids)
    for pid in kids:
        if proc_role(pid) == "agent":
            os.kill(pid, signal.SIGKILL)
    rc = up.wait(60.0)
    err = up.stderr()
    assert rc == 1, err[-2000:]
    one_error_line(err, "error: the run lost every robot")
    assert err.count("liveliness token vanished") == 4, err[-2000:]
