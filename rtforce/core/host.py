"""What a timing measurement records about the machine it ran on (a figure names its machine and load)."""

from __future__ import annotations

import os
import platform
from typing import Any

__all__ = ["describe_host", "load_average"]


def load_average() -> list[float] | None:
    """The 1-, 5- and 15-minute load averages (runnable processes), to 2 decimals; None where the
    system has none."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def describe_host() -> dict[str, Any]:
    """Machine, kernel, Python, CPU count and effective user id (None off POSIX)."""
    return {
        "machine": platform.machine(),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "euid": os.geteuid() if hasattr(os, "geteuid") else None,
    }
