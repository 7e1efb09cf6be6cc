"""Clocks injected into the loop and the simulator: one loop, two clocks.

The control law never reads time; the loop asks its clock. ``LockstepClock``
runs as fast as the CPU allows (tests, ``simulate``, benchmarks);
``RealTimeClock`` follows ``time.perf_counter`` (a sleep, then a short spin).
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
    """Wall-clock time from ``time.perf_counter``, starting at zero.

    ``sleep_until`` sleeps until ``spin_s`` before the deadline, then busy-waits on
    ``perf_counter`` without letting go of the GIL. The margin absorbs the wake-up
    latency of the sleep (timer slack, a short wait for a CPU or for the GIL). It never
    calls ``time.sleep(0)``: each one hands the GIL to a waiting thread, which the loop
    may then wait a whole switch interval to get back. Measured in the console under
    WebSocket load (``bench/bench_server.py``): the loop thread blocked 3.9-7.4 times a
    tick with ``sleep(0)`` in the last millisecond, 1.1-1.6 times with this spin (one of
    them is the sleep itself); median period jitter 0.01 ms against 0.6-0.9 ms sleeping
    all the way on the loaded VM. The tail (p99) is the machine's, whatever the sleep.
    It costs up to ``spin_s`` of CPU per sleep, as the ``sleep(0)`` loop did.

    Args:
        spin_s: Busy-wait margin before each deadline [s]; 0 sleeps all the way.
    """

    def __init__(self, spin_s: float = 0.001) -> None:
        if not (spin_s >= 0.0 and spin_s < 1.0):
            raise ValueError("spin_s must be in [0, 1) s")
        self.spin_s = spin_s
        self._t0 = time.perf_counter()

    def now(self) -> float:
        return time.perf_counter() - self._t0

    def sleep_until(self, t_s: float) -> None:
        deadline = self._t0 + t_s
        while True:
            remaining = deadline - time.perf_counter()
            if remaining <= 0.0:
                return
            if remaining <= self.spin_s:
                break
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < deadline:
            pass  # hold the GIL and the CPU: the deadline is less than spin_s away
