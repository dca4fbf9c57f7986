"""What every benchmark shares: the machine it ran on.

Benchmarks print medians and ratios against a baseline timed in the same process, and name the
CPU: machines of one kind differ by 2x or more in speed.
"""

from __future__ import annotations

import platform


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as file:
            for line in file:
                if line.startswith("model name"):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


__all__ = ["cpu_name"]
