"""Fixtures shared by the tests that start real processes (tests/runtime_helpers.py)."""

from __future__ import annotations

import os
import re
import sys
import threading
import time
import uuid

import pytest

from tests.runtime_helpers import Procs


@pytest.fixture
def procs(tmp_path):
    """Every process a test starts; the cleanup ends those still running, by PID."""
    group = Procs(tmp_path / "procs")
    yield group
    group.close()


@pytest.fixture
def run_name(request):
    """A run name unique to this test and process (runs on one router stay apart)."""
    stem = re.sub(r"[^A-Za-z0-9]+", "-", request.node.name).strip("-")[:40]
    return f"{stem}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


# ------------------------------------------------------------------ the kernels, compiled once


KERNELS_NOTICE_AFTER_S = 1.0  # loading a filled cache takes far less; compiling takes ~10 s


def pytest_configure(config):
    """Compile the estimator kernels (agent/kernels.py) before any test process starts, once
    for the whole session: in the controller of `-n auto`, or in the one process of `-n 0`.

    On a fresh checkout numba's cache is empty, and without this the first tests would each
    compile the kernels in every process that needs them at once (the two workers, the agents
    they start), ~10 s of CPU each: 30-50 s of a 2-core run measured. Every test process then
    loads the cache in milliseconds. Tests of the compile itself use a cache dir of their own."""
    if hasattr(config, "workerinput"):  # an xdist worker: the controller has done it
        return
    opt = config.option
    if getattr(opt, "help", False) or getattr(opt, "collectonly", False) or getattr(opt, "version", False):
        return  # nothing runs
    config.stash[_RUNS_BEFORE] = _runs_listing()
    from agent import kernels

    t0 = time.perf_counter()
    notice = threading.Timer(KERNELS_NOTICE_AFTER_S, lambda: print(
        "tests: compiling the estimator kernels for this checkout (once; ~12 s on 2 cores) ...",
        file=sys.stderr, flush=True))
    notice.start()
    try:
        _took, compiled = kernels.prepare()
        from world import physics  # the world's compiled step (~2 s)

        compiled = physics.prepare_kernel()[1] or compiled
    finally:
        notice.cancel()
    if compiled:
        print(f"tests: compiled the estimator kernels in {time.perf_counter() - t0:.1f} s; later runs load them",
              file=sys.stderr, flush=True)


# ------------------------------------------------------------------ the checkout stays clean


RUNS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "runs")
_RUNS_BEFORE = pytest.StashKey[dict]()


def _runs_listing() -> dict[str, tuple[int, int]]:
    """Everything under the checkout's runs/ (where `hunt up` records by default), however
    deep: relative path -> (mtime_ns, size), so that a file rewritten inside an existing
    folder counts too."""
    out = {}
    for root, dirs, files in os.walk(RUNS_DIR):
        for name in dirs + files:
            path = os.path.join(root, name)
            try:
                st = os.stat(path)
            except OSError:  # vanished meanwhile
                continue
            out[os.path.relpath(path, RUNS_DIR)] = (st.st_mtime_ns, st.st_size)
    return out


def pytest_sessionfinish(session, exitstatus):
    """Fail the session if tests wrote into the checkout's runs/: a test records into its own
    tmp_path (three tests left a recording there on every run until session 16)."""
    before = session.config.stash.get(_RUNS_BEFORE, None)
    if before is None:  # an xdist worker, or nothing ran
        return
    after = _runs_listing()
    touched = sorted(n for n, t in after.items() if before.get(n) != t)
    if touched:
        print(f"\ntests: the run wrote into the checkout's runs/: {', '.join(touched)} (a test must record "
              "into its tmp_path; a `hunt up` of your own running in this checkout meanwhile writes there too)",
              file=sys.stderr, flush=True)
        if session.exitstatus == 0:
            session.exitstatus = pytest.ExitCode.TESTS_FAILED


# ------------------------------------------------------------------ xdist: grouping and order


def _shared_fixtures(item) -> list[str]:
    """The module- (or wider-) scoped fixtures of the test modules that `item` uses."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return []
    out = []
    for name, defs in info.name2fixturedefs.items():
        d = defs[-1] if defs else None
        if d is not None and d.scope != "function" and getattr(d.func, "__module__", "").startswith("tests."):
            out.append(name)
    return sorted(out)


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config, items):
    """Two things for `-n auto --dist loadgroup` (pyproject addopts):

    * tests of one module that share a module-scoped fixture (one recorded run, one lockstep
      run) get one `xdist_group`: one worker runs them one after the other, so the fixture
      runs once in the whole session, not once per worker that happens to get one of them;
    * the `slow` tests (and any group holding one) come first, in collection order, and the
      quick ones after them: a long test does not start last while the other worker idles.
    """
    group_of: dict[str, str] = {}
    for item in items:
        if _shared_fixtures(item):
            group = f"{item.module.__name__}:shared-fixtures"
            item.add_marker(pytest.mark.xdist_group(group))
            group_of[item.nodeid] = group
    slow_groups = {group_of[i.nodeid] for i in items if i.nodeid in group_of and i.get_closest_marker("slow")}

    def quick(item) -> bool:
        group = group_of.get(item.nodeid)
        if group is not None:
            return group not in slow_groups
        return item.get_closest_marker("slow") is None

    items.sort(key=quick)  # stable: collection order within each class
