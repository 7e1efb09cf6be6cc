"""The control loop's fault handling over the real driver and the emulated bus (a
separate process on a pty): a servo that goes missing and comes back, a servo that
overheats and is recovered too early (issue 12)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import pytest

from controller.impedance import gains_for
from hardware.clock import RealTimeClock
from hardware.config import HardwareConfig, load_hardware_config
from hardware.dynamixel.driver import DynamixelArm
from hardware.dynamixel.emulator import EmulatorProcess
from server.loop import ControlLoop, LoopState, RecoverServo, Resume, Snapshot
from server.simulate import Scenario, build

# Real-time bus traffic over a pty: run after the parallel tests, with the machine to itself
# (under three pytest-xdist workers at load 7 a closed loop over the bus saw timeouts).
pytestmark = pytest.mark.alone


def tolerant_config() -> HardwareConfig:
    """The SDK's default reply budget (16 ms): this shared machine stalls processes."""
    config = load_hardware_config()
    return replace(config, bus=replace(config.bus, latency_timer_ms=16.0))


@pytest.fixture
def loop_on_bus() -> Iterator[tuple[ControlLoop, EmulatorProcess]]:
    with EmulatorProcess(baud=1_000_000, seed=5) as emu:
        _, model, _ = build(Scenario(wall="inner_hull", u_m=0.9, v_m=0.75))
        clock = RealTimeClock()
        driver = DynamixelArm(tolerant_config(), port=emu.port, baud=emu.baud, clock=clock)
        loop = ControlLoop(
            driver,
            model,
            gains_for("improved"),
            clock,
            0.01,
            backend_name="dynamixel",
            park_on_shutdown=False,
        )
        loop.open_lockstep()
        try:
            yield loop, emu
        finally:
            loop.close_lockstep()


def new_events(loop: ControlLoop, mark: int) -> list[dict[str, Any]]:
    return loop.events_since(mark)[1]


def until(loop: ControlLoop, done: Any, timeout_s: float = 5.0) -> Snapshot:
    last = loop.run_lockstep(timeout_s, on_tick=done)
    assert last is not None
    return last


def test_a_missing_servo_refuses_resume_and_once_back_resume_works(
    loop_on_bus: tuple[ControlLoop, EmulatorProcess],
) -> None:
    loop, emu = loop_on_bus
    loop.run_lockstep(0.3)
    assert emu.command("missing 5")["missing"] == [5]  # J4
    stopped = until(loop, lambda s: s.state is LoopState.PROTECTIVE_STOP)
    assert stopped.state is LoopState.PROTECTIVE_STOP
    assert stopped.resume_blockers and stopped.resume_blockers[0].cause == "no_reply"
    mark = loop.events_since(0)[0]
    loop.submit(Resume())
    snap = loop.tick_once()
    assert snap.state is LoopState.PROTECTIVE_STOP  # refused, not faulted
    refused = [e for e in new_events(loop, mark) if e["type"] == "rejected"]
    assert refused and "did not answer" in refused[-1]["reason"]
    assert emu.command("present 5")["missing"] == []
    back = until(loop, lambda s: s.reading is not None and not s.resume_blockers)
    assert back.reading is not None and not back.resume_blockers
    loop.submit(Resume())
    assert loop.tick_once().state is LoopState.RUNNING
    loop.run_lockstep(0.3)
    assert loop.tick_once().state is LoopState.RUNNING


def test_an_overheated_servo_on_the_bus_blocks_resume_until_cooled_and_recovered(
    loop_on_bus: tuple[ControlLoop, EmulatorProcess],
) -> None:
    loop, emu = loop_on_bus
    loop.run_lockstep(0.3)
    assert emu.command("overheat 5 85")["ok"]  # J4
    stopped = until(loop, lambda s: s.state is LoopState.PROTECTIVE_STOP)
    assert any(b.servo == "J4" for b in stopped.resume_blockers)
    mark = loop.events_since(0)[0]
    loop.submit(RecoverServo(servo=4))
    loop.submit(Resume())
    snap = loop.tick_once()
    assert snap.state is LoopState.PROTECTIVE_STOP
    kinds = [(e["type"], e.get("outcome")) for e in new_events(loop, mark)]
    assert ("recover", "refused") in kinds and ("rejected", None) in kinds
    assert emu.command("overheat 5 40")["ok"]  # cooled
    loop.run_lockstep(0.2)
    mark = loop.events_since(0)[0]
    loop.submit(RecoverServo(servo=4))
    snap = until(loop, lambda s: not s.resume_blockers, 2.0)
    assert not snap.resume_blockers
    assert ("recover", "done") in [(e["type"], e.get("outcome")) for e in new_events(loop, mark)]
    loop.submit(Resume())
    assert loop.tick_once().state is LoopState.RUNNING
