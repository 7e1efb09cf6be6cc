"""The clocks: lock-step jumps, real time sleeps then spins and is never early."""

from __future__ import annotations

import time

import pytest

from hardware.clock import Clock, LockstepClock, RealTimeClock


def test_lockstep_clock_jumps_and_never_goes_back() -> None:
    clock = LockstepClock(start_s=1.0)
    assert clock.now() == 1.0
    clock.sleep_until(1.5)
    assert clock.now() == 1.5
    clock.sleep_until(1.2)  # a deadline in the past: time does not go back
    assert clock.now() == 1.5


def test_both_clocks_are_clocks() -> None:
    clocks: list[Clock] = [LockstepClock(), RealTimeClock()]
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
