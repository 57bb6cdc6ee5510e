"""What the benchmarks share (the scripts and ``conftest.py``, so that no benchmark module
imports another): the machine they ran on, and the sizes they run at."""

from __future__ import annotations

import platform


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (``platform.processor()`` elsewhere)."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


# PWC-Net feature pyramid of a 1024x320 input: level -> (C, H, W).
PWC_LEVELS = {
    "L6": (196, 5, 16),
    "L5": (128, 10, 32),
    "L4": (96, 20, 64),
    "L3": (64, 40, 128),
    "L2": (32, 80, 256),
}
