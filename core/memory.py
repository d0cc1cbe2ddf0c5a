"""Memory guard: refuse a job before allocating, with the estimate and how to shrink it."""
from __future__ import annotations

import os
from typing import Optional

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


def usable_bytes() -> float:
    """The most a job may allocate: the available memory less the headroom."""
    return _HEADROOM * available_bytes()


def check_memory(estimate_bytes: float, what: str, how_to_reduce: str) -> None:
    """Raise InputError if ``estimate_bytes`` would not fit in the available memory."""
    avail = available_bytes()
    if estimate_bytes > _HEADROOM * avail:
        raise InputError(
            f"{what} needs about {estimate_bytes / 2**20:,.0f} MiB but only "
            f"{avail / 2**20:,.0f} MiB is available; {how_to_reduce}")


class PeakMemory:
    """The process's peak resident memory over a ``with`` block, in MiB (``mb``; None if unknown).

    Linux resets the high-water mark (VmHWM) on entry, so the peak is this block's even in a
    long-lived process such as Blender; elsewhere it falls back to the lifetime peak (ru_maxrss).
    """

    def __enter__(self):
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            pass
        return self

    def __exit__(self, *exc):
        return False

    @property
    def mb(self) -> Optional[float]:
        try:
            with open("/proc/self/status") as f:
                for line in f:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1]) / 1024
        except OSError:
            pass
        try:
            import resource
            import sys

            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss    # KiB (bytes on macOS)
            return peak / (2**20 if sys.platform == "darwin" else 1024)
        except (ImportError, OSError):
            return None
