"""What every benchmark records about the machine it ran on (docs/BENCHMARKS.md)."""

from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "unknown")
    except OSError:
        return "unknown"


def machine(**extra) -> dict:
    """nproc, CPU model, Python, numpy and kernel versions, plus `extra`."""
    import numpy

    return {"nproc": os.cpu_count(), "cpu": cpu_model(), "python": platform.python_version(),
            "numpy": numpy.__version__, "kernel": platform.release(), **extra}
