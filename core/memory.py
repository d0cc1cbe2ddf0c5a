"""Memory guard: refuse a job before allocating, with the estimate and how to shrink it."""
from __future__ import annotations

import os

from .errors import InputError

# Keep this share of the available memory for the OS, Blender and the rest of the process.
_HEADROOM = 0.8


def available_bytes() -> int:
    """Memory the system can still give us (MemAvailable on Linux, physical pages elsewhere)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def check_memory(estimate_bytes: float, what: str, how_to_reduce: str) -> None:
    """Raise InputError if ``estimate_bytes`` would not fit in the available memory."""
    avail = available_bytes()
    if estimate_bytes > _HEADROOM * avail:
        raise InputError(
            f"{what} needs about {estimate_bytes / 2**20:,.0f} MiB but only "
            f"{avail / 2**20:,.0f} MiB is available; {how_to_reduce}")
