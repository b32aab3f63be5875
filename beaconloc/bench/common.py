"""What the benchmarks share: pinning this process to one core, and the CPU time of a
process (from ``/proc``)."""

from __future__ import annotations

import os
from pathlib import Path


def pin_one_core() -> str:
    """Pin this process to its lowest allowed CPU; returns what was done, for the report."""
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to cpu {cpu}"
    except (AttributeError, OSError):  # not Linux
        return "not pinned"


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc/<pid>/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime
