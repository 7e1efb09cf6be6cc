"""Clocks injected into the loop and the simulator: one loop, two clocks.

The control law never reads time; the loop asks its clock. ``LockstepClock``
runs as fast as the CPU allows (tests, ``simulate``, benchmarks);
``RealTimeClock`` follows ``time.perf_counter``.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """Source of time for the loop and the simulator [s]."""

    def now(self) -> float:
        """Current time [s] since the clock started."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Block until ``now() >= t_s`` (a lock-step clock jumps there at once)."""
        ...


class LockstepClock:
    """Simulated time that advances only when the loop sleeps."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t_s = start_s

    def now(self) -> float:
        return self._t_s

    def sleep_until(self, t_s: float) -> None:
        self._t_s = max(self._t_s, t_s)


class RealTimeClock:
    """Wall-clock time from ``time.perf_counter``, starting at zero."""

    def __init__(self) -> None:
        self._t0 = time.perf_counter()

    def now(self) -> float:
        return time.perf_counter() - self._t0

    def sleep_until(self, t_s: float) -> None:
        # Sleep most of the way, then spin: time.sleep overshoots by ~0.1 ms on Linux.
        while True:
            remaining = t_s - self.now()
            if remaining <= 0.0:
                return
            if remaining > 0.002:
                time.sleep(remaining - 0.001)
            else:
                time.sleep(0)
