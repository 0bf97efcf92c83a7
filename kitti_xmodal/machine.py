"""The processor a figure was measured on: every timing the project reports names it."""

from __future__ import annotations

import platform
from pathlib import Path


def cpu_name(default: str | None = None) -> str:
    """The CPU's model name from /proc/cpuinfo; elsewhere ``default``, or the platform's processor name."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return default if default is not None else (platform.processor() or platform.machine())
