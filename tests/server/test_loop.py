"""The control loop's safety behaviour, driven in lock-step (no thread, no wall clock)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import server.loop as loop_module
from controller.impedance import Stage, gains_for
from controller.model import ArmModel
from controller.tank import load_tank
from controller.target import wall_target
from hardware.backend import JointReading
from hardware.clock import LockstepClock
from hardware.errors import CommunicationError
from hardware.sim import SimConfig, SimulatedArm
from server.loop import (
    ControlLoop,
    EmergencyStop,
    InjectFault,
    LoopState,
    ProtectiveStop,
    RecoverServo,
    Resume,
    SetTarget,
)


def make_loop(**kw: Any) -> tuple[ControlLoop, SimulatedArm, ArmModel]:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    loop = ControlLoop(sim, arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False, **kw)
    loop.open_lockstep()
    return loop, sim, arm


def test_an_overload_alarm_comes_within_one_cycle_and_the_arm_does_not_fall() -> None:
    loop, sim, _ = make_loop()
    loop.run_lockstep(1.0)
    q_before = sim.truth().q_rad
    loop.submit(InjectFault(kind="overload", servo=4))  # J4, the forearm roll
    first = loop.tick_once()  # the command is applied at the start of this tick
    assert any(a["kind"] == "overload" and a["source"] == "J4" for a in first.alarms)
    assert first.state is LoopState.PROTECTIVE_STOP
    loop.run_lockstep(2.0)
    moved = np.abs(sim.truth().q_rad - q_before)
    assert moved[[0, 1, 2, 4]].max() < 0.05  # shoulder, elbow, wrist keep holding
    # Recovery once the cause is gone gives the joint back without a jump.
    loop.submit(RecoverServo(servo=4))
    snap = loop.tick_once()
    assert snap.reading is not None and snap.reading.torque_limit[4] == 1.0
    loop.close_lockstep()


def test_a_blocked_park_holds_with_torque_on_instead_of_dropping_the_arm() -> None:
    """A park pose the arm cannot reach (the upper arm would have to go through the rail
    and the carriage): the e-stop stops walking once the park is overdue, holds where it
    got with torque on and says why; resume takes it back from there."""
    into_the_carriage = (0.0, -1.3, 0.0, 0.0, 0.0, 0.0)
    loop, sim, _ = make_loop(park_q_rad=into_the_carriage)
    loop.run_lockstep(0.5)
    loop.submit(EmergencyStop(reason="test"))
    assert loop.tick_once().state is LoopState.ESTOP_PARKING
    last = loop.run_lockstep(60.0, on_tick=lambda s: s.state is LoopState.ESTOPPED)
    assert last is not None and last.state is LoopState.ESTOPPED
    assert "did not arrive" in last.reason and "torque on" in last.reason
    assert any(a["kind"] == "estop" and a["source"] == "park" for a in last.alarms)
    assert sim.read().torque_enabled
    q_blocked = sim.truth().q_rad
    assert np.abs(q_blocked - np.array(into_the_carriage)).max() > 0.2  # it never got there
    loop.run_lockstep(3.0)
    assert np.abs(sim.truth().q_rad - q_blocked).max() < 0.03  # held, not dropped
    loop.submit(Resume())
    resumed = loop.tick_once()
    assert resumed.state is LoopState.RUNNING and sim.read().torque_enabled
    assert not any(a["source"] == "park" and a["active"] for a in resumed.alarms)
    loop.close_lockstep()


def test_estop_acts_in_the_next_tick_then_parks_and_removes_torque() -> None:
    loop, sim, arm = make_loop()
    tank = load_tank()
    target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)
    loop.submit(SetTarget(target=target, setpoint_id="x"))
    loop.run_lockstep(1.0)
    loop.submit(EmergencyStop(reason="test"))
    snap = loop.tick_once()
    assert snap.state is LoopState.ESTOP_PARKING and snap.target is None
    last = loop.run_lockstep(30.0, on_tick=lambda s: s.state is LoopState.ESTOPPED)
    assert last is not None and last.state is LoopState.ESTOPPED
    assert not sim.read().torque_enabled
    # Parked where it was asked to, not dropped.
    assert np.abs(sim.truth().q_rad - np.array(loop_module.PARK_Q_RAD)).max() < 0.1
    # Latched: a setpoint is refused until resume; resume holds and does not move.
    loop.submit(SetTarget(target=target, setpoint_id="y"))
    assert loop.tick_once().target is None
    loop.submit(Resume())
    resumed = loop.tick_once()
    assert resumed.state is LoopState.RUNNING and resumed.stage is Stage.HOLD
    q = sim.truth().q_rad
    loop.run_lockstep(1.0)
    assert np.abs(sim.truth().q_rad - q).max() < 0.02
    loop.close_lockstep()


def test_a_controller_exception_gives_a_joint_hold_and_an_alarm(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    loop, sim, _ = make_loop()
    loop.run_lockstep(0.5)
    q = sim.truth().q_rad

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(loop_module, "step", broken)
    snap = loop.tick_once()
    assert snap.state is LoopState.FAULTED and "boom" in snap.reason
    assert any(a["kind"] == "controller_fault" for a in snap.alarms)
    loop.run_lockstep(1.0)
    assert np.abs(sim.truth().q_rad - q).max() < 0.05  # joint hold, no fall
    loop.close_lockstep()


def test_consecutive_bus_failures_stop_the_arm() -> None:
    loop, sim, _ = make_loop(comm_failure_limit=3)
    loop.run_lockstep(0.2)
    real_read = sim.read
    failures = {"left": 5}

    def flaky() -> JointReading:
        if failures["left"] > 0:
            failures["left"] -= 1
            raise CommunicationError("no status packet", servo_id=4)
        return real_read()

    sim.read = flaky  # type: ignore[method-assign]
    snaps = [loop.tick_once() for _ in range(5)]
    assert snaps[0].reading is None  # never a stale reading as fresh
    assert any(a["kind"] == "bus_fault" for a in snaps[-1].alarms)
    sim.read = real_read  # type: ignore[method-assign]
    after = loop.tick_once()
    assert after.state is LoopState.PROTECTIVE_STOP and after.reading is not None
    loop.close_lockstep()


def test_protective_stop_while_latched_stays_on_the_wall() -> None:
    loop, sim, arm = make_loop()
    target = wall_target(load_tank(), arm, arm.create_data(), "inner_hull", 0.9, 0.75)
    loop.submit(SetTarget(target=target, setpoint_id="x"))
    loop.run_lockstep(10.0, on_tick=lambda s: s.stage is Stage.COMPLIANT and s.magnet_on)
    loop.submit(ProtectiveStop(reason="test"))
    snap = loop.tick_once()
    assert snap.state is LoopState.PROTECTIVE_STOP and "latched" in snap.reason
    loop.run_lockstep(1.0)
    assert sim.truth().latched
    loop.close_lockstep()


def test_only_the_simulator_offers_sim_controls() -> None:
    """The loop asks ``isinstance(backend, SimControls)`` once; a real arm is never one."""
    from hardware.backend import SimControls
    from hardware.config import load_hardware_config
    from hardware.dynamixel.driver import DynamixelArm

    loop, sim, _ = make_loop()
    assert isinstance(sim, SimControls)
    assert not isinstance(DynamixelArm(load_hardware_config(), port="/dev/null"), SimControls)
    loop.close_lockstep()


def test_the_watchdog_stops_the_arm_after_k_overruns_in_a_row() -> None:
    """The loop's own thread on the real-time clock: a backend whose read takes longer
    than the period makes every tick overrun; after ``overrun_limit`` in a row the loop
    raises the watchdog alarm and stops protectively."""
    import time

    from hardware.clock import RealTimeClock

    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    clock = RealTimeClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    slow = [False]
    real_read = sim.read

    def read() -> JointReading:
        if slow[0]:
            time.sleep(0.015)  # longer than the 10 ms period
        return real_read()

    sim.read = read  # type: ignore[method-assign]
    loop = ControlLoop(
        sim, arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False, overrun_limit=5
    )
    loop.start()
    try:
        time.sleep(0.3)
        snap = loop.latest()
        assert snap is not None and snap.state is LoopState.RUNNING
        slow[0] = True
        t0 = time.monotonic()
        while time.monotonic() - t0 < 5.0:
            snap = loop.latest()
            if snap is not None and snap.state is LoopState.PROTECTIVE_STOP:
                break
            time.sleep(0.01)
        assert snap is not None and snap.state is LoopState.PROTECTIVE_STOP
        assert "watchdog" in snap.reason
        assert any(a["kind"] == "watchdog" for a in snap.alarms)
    finally:
        slow[0] = False
        loop.stop()


class _LateWrites:
    """The simulator with every command written ``delay_s`` after its reading (a late,
    loaded loop under the served simulator's PacedClock: up to 1.5 periods)."""

    def __init__(self, sim: SimulatedArm, clock: LockstepClock, delay_s: float) -> None:
        self._sim, self._clock, self._delay_s = sim, clock, delay_s

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sim, name)

    def write(self, command: Any) -> Any:
        self._clock.sleep_until(self._clock.now() + self._delay_s)
        return self._sim.write(command)


def test_the_hold_stays_still_with_commands_as_late_as_the_paced_clock_lets_them_be() -> None:
    """The served simulator's clock lets a late tick's command land at most 1.5 periods
    after its reading (server/app.py). The law must hold the arm still at that delay
    (at 2 periods it shakes by half a radian: the bound is not arbitrary)."""
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    late = _LateWrites(sim, clock, 1.5 * 0.01)
    loop = ControlLoop(
        late, arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False,  # type: ignore[arg-type]
        overrun_limit=10**6,
    )  # fmt: skip
    loop.open_lockstep()
    loop.run_lockstep(2.0)
    qs = []
    for _ in range(200):
        loop.tick_once()
        qs.append(sim.truth().q_rad.copy())
    loop.close_lockstep()
    assert np.ptp(np.array(qs), axis=0).max() < 0.01
