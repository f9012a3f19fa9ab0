r"""What machine a measurement ran on, for the JSON that benchmarks and ``zoo bench`` write."""

__all__ = ["available_memory", "describe_machine"]

import os
import platform
from pathlib import Path

MEMINFO = Path("/proc/meminfo")


def describe_machine() -> dict[str, object]:
    r"""The CPU model (from ``/proc/cpuinfo`` where there is one), core count, platform and
    Python version."""
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
    }


def available_memory() -> int | None:
    r"""Bytes of memory a new allocation can have without swapping: ``MemAvailable`` of
    ``/proc/meminfo`` where there is one, else the free physical pages (``os.sysconf``), else
    ``None``."""
    try:
        for line in MEMINFO.read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        return None
