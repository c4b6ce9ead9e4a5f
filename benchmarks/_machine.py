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


def processes() -> dict[int, dict]:
    """pid -> {ppid, comm, argv, cpu_ticks (utime + stime, os.sysconf('SC_CLK_TCK') a second)}
    of every process /proc shows now (those that vanish while it is read are left out)."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat = f.read()
            with open(f"/proc/{d}/cmdline", "rb") as f:
                argv = f.read().decode(errors="replace").split("\0")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        try:
            out[int(d)] = {"ppid": int(fields[1]), "comm": stat[stat.index("(") + 1:stat.rindex(")")],
                           "argv": argv, "cpu_ticks": int(fields[11]) + int(fields[12])}
        except (ValueError, IndexError):
            continue
    return out
