"""How many processes a command starts by default: every core this process may run on."""

from __future__ import annotations

import os

DEFAULT_WORKERS = "all usable cores"  # how --help shows the default (typer's show_default=)


def usable_cores() -> int:
    """The CPUs this process may use (its affinity mask: `taskset`, cgroups' cpusets, a batch scheduler's share),
    falling back to `os.cpu_count()` where the platform has no affinity; at least 1."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, n)
