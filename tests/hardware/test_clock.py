"""The clocks: lock-step jumps, real time sleeps then spins and is never early."""

from __future__ import annotations

import random
import time

import pytest

from hardware.clock import Clock, LockstepClock, PacedClock, RealTimeClock

# Sleeps timed against the wall clock: run with the machine to itself (beside three
# pytest-xdist workers, 25 sleeps of 4 ms took 170 ms).
pytestmark = pytest.mark.alone


def test_lockstep_clock_jumps_and_never_goes_back() -> None:
    clock = LockstepClock(start_s=1.0)
    assert clock.now() == 1.0
    clock.sleep_until(1.5)
    assert clock.now() == 1.5
    clock.sleep_until(1.2)  # a deadline in the past: time does not go back
    assert clock.now() == 1.5


def test_both_clocks_are_clocks() -> None:
    clocks: list[Clock] = [LockstepClock(), RealTimeClock(), PacedClock(0.02)]
    for clock in clocks:
        t = clock.now()
        clock.sleep_until(t + 0.001)
        assert clock.now() >= t + 0.001


def test_real_time_starts_at_zero_and_is_monotonic() -> None:
    clock = RealTimeClock()
    a = clock.now()
    b = clock.now()
    assert 0.0 <= a <= b < 1.0


@pytest.mark.parametrize("spin_s", [0.0, 0.0005, 0.001])
def test_sleep_until_is_never_early(spin_s: float) -> None:
    clock = RealTimeClock(spin_s=spin_s)
    t = clock.now()
    for k in range(1, 21):
        deadline = t + k * 0.002
        clock.sleep_until(deadline)
        assert clock.now() >= deadline


def test_a_deadline_in_the_past_returns_at_once() -> None:
    clock = RealTimeClock()
    t0 = time.perf_counter()
    clock.sleep_until(clock.now() - 1.0)
    assert time.perf_counter() - t0 < 0.001


def test_the_default_margin_is_one_millisecond() -> None:
    assert RealTimeClock().spin_s == 0.001


def test_sleeps_to_the_margin_then_spins_without_sleep_zero(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """One coarse sleep that ends ``spin_s`` early, then no ``sleep(0)``: each of those
    would hand the GIL to another thread for up to a switch interval."""
    clock = RealTimeClock(spin_s=0.002)
    sleeps: list[float] = []
    real_sleep = time.sleep

    def recording_sleep(s: float) -> None:
        sleeps.append(s)
        real_sleep(s)

    monkeypatch.setattr(time, "sleep", recording_sleep)
    deadline = clock.now() + 0.02
    clock.sleep_until(deadline)
    assert clock.now() >= deadline
    assert sleeps, "the clock should sleep most of the way"
    assert all(s > 0.0 for s in sleeps)
    assert sum(sleeps) <= 0.02 - 0.002 + 1e-6


def test_spin_only_when_the_deadline_is_close(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = RealTimeClock(spin_s=0.005)
    sleeps: list[float] = []
    monkeypatch.setattr(time, "sleep", sleeps.append)
    deadline = clock.now() + 0.003  # within the margin: spin, never sleep
    clock.sleep_until(deadline)
    assert clock.now() >= deadline
    assert sleeps == []


@pytest.mark.parametrize("spin_s", [-0.001, 1.0, float("nan")])
def test_bad_spin_margin_is_refused(spin_s: float) -> None:
    with pytest.raises(ValueError, match="spin_s"):
        RealTimeClock(spin_s=spin_s)


def test_paced_time_keeps_real_time_while_the_loop_keeps_up() -> None:
    clock = PacedClock(max_lead_s=0.02)
    t0 = time.perf_counter()
    for k in range(1, 26):
        clock.sleep_until(k * 0.004)
        assert clock.now() >= k * 0.004
    wall = time.perf_counter() - t0
    assert clock.now() == pytest.approx(wall, abs=0.02)  # no lag but the sleeps' own
    assert clock.lag_s < 0.02


def test_a_late_process_does_not_make_simulated_time_jump() -> None:
    """A tick whose work takes 0.3 s of wall time advances simulated time by at most
    ``max_lead_s``; the next sleep resumes there, and the lag is what was lost."""
    clock = PacedClock(max_lead_s=0.02)
    clock.sleep_until(0.01)
    start = clock.now()
    time.sleep(0.3)  # the machine is busy / the VM is descheduled mid-tick
    end = clock.now()
    assert 0.01 < end - start <= 0.02 + 1e-9  # the overrun is still seen (> one period)
    clock.sleep_until(0.02)  # already past: time holds
    assert clock.now() == pytest.approx(end, abs=0.002)
    clock.sleep_until(end + 0.01)
    assert clock.now() == pytest.approx(end + 0.01, abs=0.003)
    assert clock.lag_s == pytest.approx(0.3 - 0.01, abs=0.05)


def test_a_sleep_that_wakes_late_resumes_at_its_deadline(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = PacedClock(max_lead_s=0.02)
    real_sleep = time.sleep
    monkeypatch.setattr(time, "sleep", lambda s: real_sleep(s + 0.25))  # woken 0.25 s late
    clock.sleep_until(0.05)
    monkeypatch.setattr(time, "sleep", real_sleep)
    assert 0.05 <= clock.now() < 0.05 + 0.02


def test_paced_time_never_goes_back() -> None:
    clock = PacedClock(max_lead_s=0.005)
    last = clock.now()
    rng = random.Random(4)
    t = 0.0
    for _ in range(200):
        t += rng.choice([0.001, 0.002, -0.003])
        if rng.random() < 0.1:
            time.sleep(0.01)
        clock.sleep_until(t)
        now = clock.now()
        assert now >= last
        last = now


def test_paced_lead_is_validated() -> None:
    with pytest.raises(ValueError, match="max_lead_s"):
        PacedClock(max_lead_s=0.0)
