r"""What machine a measurement ran on, for the JSON that benchmarks and ``zoo bench`` write."""

__all__ = ["describe_machine"]

import os
import platform
from pathlib import Path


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
