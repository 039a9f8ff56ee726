"""Warnings at a bounded rate, cheap when they are suppressed.

rclpy's own ``logger.warning(..., throttle_duration_sec=...)`` decides in Python, from the
caller's frame, on every call: 0.6 ms per suppressed call measured on this project's
2-core machine. A node that warns once per bad message therefore spent most of a core
on warnings it did not print during a 1 kHz flood of bad commands, and the plant's tick
loop fell 1.4-1.7 s behind (issue 11). :class:`ThrottledWarnings` checks the time first.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


class ThrottledWarnings:
    """``warning(key, message)``: logged at most once per ``period`` [s] of monotonic
    time per ``key``; the next logged line says how many were suppressed meanwhile."""

    def __init__(self, logger: Any, period: float = 1.0,
                 now: Callable[[], float] = time.monotonic) -> None:
        self._logger, self._period, self._now = logger, period, now
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, key: str, message: str) -> bool:
        """Log ``message`` unless ``key`` was logged less than ``period`` ago; True if
        it was logged."""
        now = self._now()
        last = self._last.get(key)
        if last is not None and now - last < self._period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return False
        suppressed = self._suppressed.pop(key, 0)
        if suppressed:
            message += f" (and {suppressed} more like it since the last such line)"
        self._last[key] = now
        self._logger.warning(message)
        return True
