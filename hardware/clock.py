"""Clocks injected into the loop and the simulator: one loop, two clocks.

The control law never reads time; the loop asks its clock. ``LockstepClock``
runs as fast as the CPU allows (tests, ``simulate``, benchmarks);
``RealTimeClock`` follows ``time.perf_counter`` (a sleep, then a short spin);
``PacedClock`` is the served simulator's: real time while the loop keeps up, waiting
for the loop when it does not (a stalled machine slows the simulated world down
instead of throwing the simulated arm).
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


class PacedClock:
    """Simulated time paced by the wall clock: the served simulator's clock.

    While the loop keeps its deadlines it is :class:`RealTimeClock` (same sleep, same
    spin). When the process is late, simulated time waits for it instead of jumping:

    * a sleep that wakes late (the machine was busy or the VM was descheduled: a CI run
      once saw a 4.1 s gap) resumes simulated time at the deadline, not at the wall
      time;
    * between two sleeps simulated time advances at most ``max_lead_s`` past the last
      deadline, however long the tick's work takes on the wall clock.

    So the simulated arm never integrates one held torque for longer than
    ``max_lead_s`` (a real-time loop on a real arm would; that is what the overrun
    watchdog is for, and it still sees overruns: a tick's work is measured up to
    ``max_lead_s``, so keep that above the period). The price: when the machine is
    overloaded the simulated world runs slower than real time (:attr:`lag_s` says by
    how much in all). Only for a simulator: a real arm's physics does not wait, and the
    servo backends keep :class:`RealTimeClock`.

    Args:
        max_lead_s: How far simulated time may run past the last deadline [s], > 0.
        spin_s: Busy-wait margin before each deadline [s] (:class:`RealTimeClock`).
    """

    def __init__(self, max_lead_s: float, spin_s: float = 0.001) -> None:
        if not (max_lead_s > 0.0 and max_lead_s < 60.0):
            raise ValueError("max_lead_s must be in (0, 60) s")
        self.max_lead_s = max_lead_s
        self._wall = RealTimeClock(spin_s)
        self._lag_s = 0.0  # wall time minus simulated time
        self._deadline_s = 0.0  # the latest deadline slept to, simulated [s]

    @property
    def lag_s(self) -> float:
        """How far simulated time is behind the wall clock in all [s]."""
        return self._lag_s

    def now(self) -> float:
        return min(self._wall.now() - self._lag_s, self._deadline_s + self.max_lead_s)

    def sleep_until(self, t_s: float) -> None:
        now_s = self.now()
        if now_s >= t_s:  # late already: simulated time holds where it is
            self._lag_s = self._wall.now() - now_s
            self._deadline_s = max(self._deadline_s, now_s)
            return
        self._wall.sleep_until(t_s + self._lag_s)
        if self._wall.now() - self._lag_s > t_s + self.max_lead_s:
            self._lag_s = self._wall.now() - t_s  # woke late: resume at the deadline
        self._deadline_s = max(self._deadline_s, t_s)
