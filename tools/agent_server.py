"""Agents of `hunt up` forked from one warm process (multiprocessing's forkserver).

An agent's start-up is mostly imports: Python, numpy, zenoh and the estimator kernels that
numba compiles once and then loads from its cache (~0.2 s of CPU for the imports, ~0.7 s for
numba; the first compile on a fresh machine takes seconds). N agents spawned as new
interpreters pay that N times over, on the same cores that run the recorder and the world:
32 agents took 15-30 s to start on 2 cores, and on a fresh machine 4 agents compiled the
kernels 4 times at once (~20 s).

So `hunt up` starts one server process that imports everything an agent needs and compiles
(or loads) the kernels once (`tools._agent_preload`); every agent, also a scheduled joiner,
is a fork of it, with nothing left to import. Only imports happen in the server: no zenoh
session is opened before the fork (zenoh is not fork-safe), and the server runs no thread
(OpenBLAS is held to one thread in it and its children; the agents' matrices are 8 x 8, far
below any size OpenBLAS would thread). An agent still opens its own session, has its own
estimator and controller and talks only through zenoh: the process layout is unchanged.

`AgentProcess` gives the launcher the part of subprocess.Popen it uses (pid, poll, wait,
send_signal, kill, returncode). An agent gets SIGTERM when the server dies, and the server
ends when the launcher does (its "alive" pipe closes), so no agent outlives `hunt up`.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile

PRELOAD = "tools._agent_preload"
# OpenBLAS starts a thread of its own at import, and fork() copies only the calling thread:
# the server and its agents run single-threaded BLAS (no agent matrix is large enough to
# thread; tools.sim / hunt sim give the same bits, tests/test_runtime.py)
SERVER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
PR_SET_PDEATHSIG = 1
PR_SET_NAME = 15


def name_process(name: bytes) -> None:
    """The name `ps -o comm` and `top` show (all forks would show the server's command line)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_NAME, ctypes.c_char_p(name[:15]), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def _child(argv: list[str], env: dict[str, str], drop: tuple[str, ...]) -> None:
    """The agent's main, in a fresh fork of the server."""
    name_process(b"hunt-agent")
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass
    os.dup2(2, 1)  # like every child of `hunt up`: its stdout is the launcher's stderr
    for key in drop:
        os.environ.pop(key, None)
    os.environ.update(env)
    from tools.cli import main

    sys.stdout.flush()
    status = main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(status)


def _noop() -> None:
    pass


class AgentProcess:
    """A forked agent, with the subprocess.Popen methods the launcher uses."""

    def __init__(self, proc: multiprocessing.process.BaseProcess):
        self._proc = proc
        self.pid = proc.pid
        self.args = ["agent"]

    @property
    def returncode(self) -> int | None:
        return self._proc.exitcode

    def poll(self) -> int | None:
        return self._proc.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._proc.join(timeout)
        if self._proc.exitcode is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self._proc.exitcode

    def send_signal(self, signum: int) -> None:
        if self._proc.exitcode is None:
            try:
                os.kill(self.pid, signum)
            except ProcessLookupError:
                pass

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


ENV_AGENT_SERVER = "HUNT_AGENT_SERVER"


def agent_server_enabled(env=None) -> bool:
    """False with HUNT_AGENT_SERVER=0 (or false/no/off): `hunt up` then starts every agent
    as a new interpreter, as before the server (the baseline of benchmarks/bench_startup.py,
    and a way out on a platform where forking a warm process misbehaves)."""
    env = os.environ if env is None else env
    return env.get(ENV_AGENT_SERVER, "1").strip().lower() not in ("0", "false", "no", "off")


class AgentServer:
    """The warm server; `start()` launches it (it preloads while the caller goes on),
    `spawn()` forks an agent from it. With `enabled` False every method but spawn is a
    no-op (the launcher spawns the agents itself)."""

    def __init__(self, drop_env: tuple[str, ...] = (), enabled: bool = True):
        self.enabled = enabled
        self.ctx = multiprocessing.get_context("forkserver")
        if enabled:
            self.ctx.set_forkserver_preload([PRELOAD])
        self.drop_env = tuple(drop_env)  # the launcher's credentials never reach an agent

    def start(self) -> None:
        """Start the server; if it cannot start (its socket lives in a fresh folder under
        TMPDIR, and an AF_UNIX path holds at most ~107 bytes), say so and fall back to one
        interpreter per agent (`enabled` becomes False: a slower start, the same run)."""
        if not self.enabled:
            return
        from multiprocessing import forkserver

        saved = {k: os.environ.get(k) for k in SERVER_ENV}
        os.environ.update(SERVER_ENV)
        try:
            forkserver.ensure_running()
        except OSError as exc:
            self.enabled = False
            from multiprocessing import resource_tracker

            resource_tracker._resource_tracker._stop()  # started first by ensure_running: end it
            print(f"hunt up: the agent server could not start ({exc}; the temporary folder is "
                  f"{tempfile.gettempdir()}): each agent starts its own interpreter (a slower start-up)",
                  file=sys.stderr, flush=True)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    def wait_ready(self) -> None:
        """Until the server has imported and prepared everything (a fork of it that does
        nothing has come and gone), so the agents spawned after this start at once."""
        if not self.enabled:
            return
        proc = self.ctx.Process(target=_noop, daemon=True)
        proc.start()
        proc.join()

    def close(self) -> None:
        """End the server (after its agents) and multiprocessing's resource tracker, and reap
        them: nothing of `hunt up` outlives it. (The two `_stop` methods are the ones
        CPython's own tests use.)"""
        if not self.enabled:
            return
        from multiprocessing import forkserver, resource_tracker

        server = forkserver._forkserver
        if server._forkserver_pid is not None:
            try:  # SIGKILL: it holds nothing worth saving, and a stopped one ends too
                os.kill(server._forkserver_pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            server._stop()
        resource_tracker._resource_tracker._stop()

    def spawn(self, argv: list[str], env: dict[str, str] | None = None) -> AgentProcess:
        proc = self.ctx.Process(target=_child, args=(list(argv), dict(env or {}), self.drop_env),
                                name=" ".join(argv[:1]), daemon=True)
        proc.start()
        return AgentProcess(proc)
