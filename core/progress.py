"""Progress reporting and cooperative cancellation for long pipelines.

Every pipeline takes ``progress(fraction, message)``; calling it is also where cancellation
happens (the callback raises :class:`Cancelled`). :class:`Progress` wraps any such callable and
hands sub-ranges to the stages of a pipeline so each stage can report 0..1 of its own work.
"""
from __future__ import annotations

from typing import Callable, Optional

from .errors import Cancelled

ProgressFn = Callable[[float, str], None]


class Progress:
    """A progress sink mapping a stage's local 0..1 onto a slice of the parent's range."""

    def __init__(self, callback: Optional[ProgressFn] = None, cancelled: Optional[Callable[[], bool]] = None,
                 start: float = 0.0, end: float = 1.0):
        self._callback = callback
        self._cancelled = cancelled
        self.start, self.end = start, end

    def __call__(self, fraction: float, message: str = "") -> None:
        if self._cancelled is not None and self._cancelled():
            raise Cancelled(message or "cancelled")
        if self._callback is not None:
            f = min(max(float(fraction), 0.0), 1.0)
            self._callback(self.start + (self.end - self.start) * f, message)

    def sub(self, start: float, end: float) -> "Progress":
        """A child sink whose 0..1 covers [start, end] of this one."""
        span = self.end - self.start
        return Progress(self._callback, self._cancelled, self.start + span * start, self.start + span * end)


def as_progress(progress) -> Progress:
    """Accept ``None``, a plain ``(fraction, message)`` callable, or a :class:`Progress`."""
    if isinstance(progress, Progress):
        return progress
    return Progress(progress)
