"""Fixtures shared by the tests that start real processes (tests/runtime_helpers.py)."""

from __future__ import annotations

import os
import re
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
