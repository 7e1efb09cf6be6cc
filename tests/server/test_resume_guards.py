"""Nothing moves that cannot be held (issue 12): resume, setpoints and recovery against
shut-down servos, non-finite readings and the e-stop from a latch — the real loop in
lock-step on the simulator."""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from controller.impedance import Stage, gains_for
from controller.model import ArmModel
from controller.park import ParkGains
from controller.tank import load_tank
from controller.target import Target, wall_target
from hardware.backend import JointReading
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.loop import (
    ControlLoop,
    EmergencyStop,
    InjectFault,
    LoopState,
    RecoverServo,
    Resume,
    SetTarget,
    Snapshot,
)

#: After a resume the controller holds the measured pose: no joint may move faster
#: than this in the first second [rad/s] (a joint dropping, or chasing a stale
#: setpoint, moves at 0.3–3 rad/s; a joint caught while it sags, at ≈ 0.05 rad/s).
RESUME_MAX_SPEED_RAD_S = 0.1


def make_loop() -> tuple[ControlLoop, SimulatedArm, ArmModel, Target]:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    loop = ControlLoop(sim, arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False)
    loop.open_lockstep()
    target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)
    return loop, sim, arm, target


def latch(loop: ControlLoop, target: Target) -> Snapshot:
    loop.submit(SetTarget(target=target, setpoint_id="wall"))
    last = loop.run_lockstep(20.0, on_tick=lambda s: s.stage is Stage.COMPLIANT and s.magnet_on)
    assert last is not None and last.magnet_on
    loop.run_lockstep(1.0)
    return loop.tick_once()


def events(loop: ControlLoop, since: int) -> list[dict[str, Any]]:
    return loop.events_since(since)[1]


def max_speed(loop: ControlLoop, sim: SimulatedArm, duration_s: float) -> float:
    fastest = [0.0]

    def watch(_: Snapshot) -> None:
        fastest[0] = max(fastest[0], float(np.abs(sim.truth().dq_rad_s).max()))

    loop.run_lockstep(duration_s, on_tick=watch)
    return fastest[0]


def test_resume_is_refused_while_a_j2_servo_is_down_and_the_pair_recovers_together() -> None:
    loop, sim, _, target = make_loop()
    latch(loop, target)
    loop.submit(InjectFault(kind="overheat", servo=1, value=85.0))  # J2 master
    loop.run_lockstep(3.0)
    snap = loop.tick_once()
    assert snap.state is LoopState.PROTECTIVE_STOP
    assert snap.reading is not None and snap.reading.torque_limit[1] == 0.0
    # The master cools; the slave is still too hot to be given torque back.
    sim.set_temperature(1, 40.0)
    sim.set_temperature(2, 85.0)
    loop.run_lockstep(1.0)
    mark = loop.events_since(0)[0]
    loop.submit(RecoverServo(servo=1))
    loop.tick_once()
    outcome = [e for e in events(loop, mark) if e["type"] == "recover"]
    assert outcome and outcome[-1]["outcome"] == "refused"
    assert "J2 slave" in outcome[-1]["reason"] and "cool" in outcome[-1]["reason"]
    assert sim.read().torque_limit[1] == 0.0  # not half a pair
    # Resume and a new setpoint are refused, naming the servo and what to do.
    mark = loop.events_since(0)[0]
    loop.submit(Resume())
    snap = loop.tick_once()
    assert snap.state is LoopState.PROTECTIVE_STOP
    refusals = [e for e in events(loop, mark) if e["type"] == "rejected"]
    assert refusals and "J2 slave" in refusals[-1]["reason"]
    assert {b.servo for b in snap.resume_blockers} >= {"J2 master", "J2 slave"}
    assert any(
        "recover the J2 pair" in b.action or "wait" in b.action for b in snap.resume_blockers
    )
    # Cooled: one recover restores both, and resume keeps the latch without a jump.
    sim.set_temperature(2, 40.0)
    loop.run_lockstep(1.0)
    mark = loop.events_since(0)[0]
    loop.submit(RecoverServo(servo=2))
    snap = loop.tick_once()
    done = [e for e in events(loop, mark) if e["type"] == "recover"]
    assert done and done[-1]["outcome"] == "done" and "J2 master and J2 slave" in done[-1]["servo"]
    assert snap.reading is not None and snap.reading.torque_limit[1:3].tolist() == [1.0, 1.0]
    assert snap.resume_blockers == ()
    loop.submit(Resume())
    snap = loop.tick_once()
    assert snap.state is LoopState.RUNNING
    assert snap.stage is Stage.COMPLIANT and snap.magnet_on and snap.target is target
    assert "latched" in snap.reason
    assert max_speed(loop, sim, 1.0) < RESUME_MAX_SPEED_RAD_S
    assert sim.truth().latched
    loop.close_lockstep()


def test_a_j4_overheat_recovered_without_cooling_is_refused_and_nothing_moves() -> None:
    loop, sim, _, target = make_loop()
    loop.run_lockstep(0.5)
    loop.submit(InjectFault(kind="overheat", servo=4, value=85.0))  # J4
    loop.run_lockstep(1.0)
    mark = loop.events_since(0)[0]
    loop.submit(RecoverServo(servo=4))  # still at 85 °C
    loop.submit(Resume())
    loop.submit(SetTarget(target=target, setpoint_id="too-soon"))
    q_before = sim.truth().q_rad
    snap = loop.tick_once()
    kinds = [(e["type"], e.get("outcome"), e.get("command")) for e in events(loop, mark)]
    assert ("recover", "refused", None) in kinds
    assert ("rejected", None, "resume") in kinds and ("rejected", None, "setpoint") in kinds
    assert snap.state is LoopState.PROTECTIVE_STOP and snap.target is None
    loop.run_lockstep(2.0)
    moved = np.abs(sim.truth().q_rad - q_before)
    assert moved[[0, 1, 2, 4]].max() < 0.05  # the joints with torque hold
    # Cooled, recovered, resumed: the arm holds where it is.
    sim.set_temperature(4, 40.0)
    loop.run_lockstep(1.0)
    loop.submit(RecoverServo(servo=4))
    loop.submit(Resume())
    snap = loop.tick_once()
    assert snap.state is LoopState.RUNNING and snap.stage is Stage.HOLD
    assert snap.reason.startswith("resumed") and snap.transitions[-1].reason == snap.reason
    assert max_speed(loop, sim, 1.0) < RESUME_MAX_SPEED_RAD_S
    loop.close_lockstep()


def test_a_non_finite_reading_is_a_failed_read_that_clears_and_is_not_logged_every_tick(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    loop, sim, _, _ = make_loop()
    loop.run_lockstep(0.5)
    real_read = sim.read
    poisoned = [True]

    def read() -> JointReading:
        reading = real_read()
        if not poisoned[0]:
            return reading
        temps = np.array(reading.temperature_c)
        temps[6] = np.inf
        return replace(reading, temperature_c=temps)

    monkeypatch.setattr(sim, "read", read)
    with caplog.at_level(logging.ERROR, logger="server.loop"):
        last = loop.run_lockstep(3.0)
    assert last is not None and last.state is LoopState.PROTECTIVE_STOP
    assert any(a["kind"] == "bus_fault" for a in last.alarms)
    assert last.resume_blockers and last.resume_blockers[0].cause == "no_reply"
    assert len(caplog.records) <= 1  # a failed read is an alarm, not a traceback per tick
    mark = loop.events_since(0)[0]
    loop.submit(Resume())
    loop.tick_once()
    assert any(e["type"] == "rejected" and "non-finite" in e["reason"] for e in events(loop, mark))
    poisoned[0] = False
    loop.run_lockstep(0.2)
    loop.submit(Resume())
    snap = loop.tick_once()
    assert snap.state is LoopState.RUNNING and snap.resume_blockers == ()
    loop.close_lockstep()


def test_a_repeating_tick_error_is_logged_once_then_summarised(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import server.loop as loop_module

    loop, _, _, _ = make_loop()

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(loop_module, "step", broken)
    monkeypatch.setattr(loop_module, "park_step", broken)  # the fault hold fails too
    with caplog.at_level(logging.ERROR, logger="server.loop"):
        loop.run_lockstep(25.0)  # 2 500 failing ticks
    assert loop.latest() is not None and loop.latest().state is LoopState.FAULTED  # type: ignore[union-attr]
    tracebacks = [r for r in caplog.records if r.exc_info]
    summaries = [r for r in caplog.records if "more times" in r.getMessage()]
    assert len(tracebacks) == 1
    assert 1 <= len(summaries) <= 3
    loop.close_lockstep()


def test_estop_while_latched_hands_over_before_letting_go_and_parks_at_its_speed() -> None:
    """The magnet keeps the latched arm still while the hold takes the torque over; it
    lets go after the handover, and the walk keeps near the park speed."""
    loop, sim, _, target = make_loop()
    latch(loop, target)
    loop.submit(EmergencyStop(reason="test"))
    first = loop.tick_once()
    assert first.state is LoopState.ESTOP_PARKING  # within one period
    assert first.park is not None and first.park["phase"] == "handover"
    assert sim.read().magnet_on  # not on the first tick
    phases: list[tuple[float, str, bool]] = []
    walking_speed = [0.0]

    def watch(s: Snapshot) -> bool:
        if s.park is not None:
            phases.append((s.t_s, s.park["phase"], bool(s.reading and s.reading.magnet_on)))
            if s.park["phase"] == "walking" and s.t_s - phases[0][0] > 0.7:
                walking_speed[0] = max(walking_speed[0], float(np.abs(sim.truth().dq_rad_s).max()))
        return s.state is LoopState.ESTOPPED

    last = loop.run_lockstep(40.0, on_tick=watch)
    assert last is not None and last.state is LoopState.ESTOPPED and not last.torque_on
    handover = [t for t, phase, _ in phases if phase == "handover"]
    assert 0.4 <= handover[-1] - first.t_s <= 0.6
    assert not any(magnet for _, phase, magnet in phases if phase == "walking")
    progress = [p for _, p, _ in phases]
    assert progress[-1] == "walking"
    # Stick-slip of the real joints lets one overshoot the reference's speed a little.
    assert walking_speed[0] <= 1.3 * ParkGains().speed_rad_s
    loop.close_lockstep()


def test_the_park_walks_at_its_documented_speed() -> None:
    loop, sim, _, target = make_loop()
    loop.submit(SetTarget(target=target, setpoint_id="wall"))
    loop.run_lockstep(1.2)  # mid-approach, moving
    loop.submit(EmergencyStop(reason="test"))
    loop.tick_once()
    loop.run_lockstep(0.5)  # braking from the approach's own speed
    fastest = [0.0]
    progress: list[float] = []

    def watch(s: Snapshot) -> bool:
        fastest[0] = max(fastest[0], float(np.abs(sim.truth().dq_rad_s).max()))
        if s.park is not None:
            progress.append(s.park["progress"])
        return s.state is LoopState.ESTOPPED

    last = loop.run_lockstep(30.0, on_tick=watch)
    assert last is not None and last.state is LoopState.ESTOPPED
    assert fastest[0] <= 1.3 * ParkGains().speed_rad_s
    assert progress and progress[-1] > 0.9
    assert min(np.diff(progress)) > -0.02  # progress only goes forward
    loop.close_lockstep()


def test_the_all_clear_shortcut_gives_the_servo_by_servo_verdict() -> None:
    """``servo_blockers`` answers the common all-clear case with array checks; on
    readings around every threshold (error bits, the temperature limit, a Torque Limit
    of 0, non-finite values) it gives exactly the servo-by-servo blockers."""
    from hardware.servos import N_SERVOS, SERVOS
    from server.guards import _each_servo_blockers, servo_blockers

    rng = np.random.default_rng(22)
    limits = np.array([s.spec.temperature_limit_c for s in SERVOS])
    seen_clear = seen_blocked = 0
    for _ in range(3000):
        temperature = limits + rng.choice(
            [-30.0, -1e-9, 0.0, 1.0], size=N_SERVOS, p=[0.97, 0.01, 0.01, 0.01]
        )
        voltage = np.full(N_SERVOS, 12.0)
        torque_limit = np.where(rng.random(N_SERVOS) < 0.01, 0.0, 1.0)
        errors = np.where(rng.random(N_SERVOS) < 0.02, rng.integers(0, 128, N_SERVOS), 0)
        if rng.random() < 0.02:
            [voltage, temperature, torque_limit][rng.integers(3)][rng.integers(N_SERVOS)] = np.nan
        reading = JointReading(
            t_s=0.0,
            q_rad=np.zeros(6),
            dq_rad_s=np.zeros(6),
            load=np.zeros(N_SERVOS),
            temperature_c=temperature,
            voltage_v=voltage,
            errors=errors.astype(np.int64),
            torque_limit=torque_limit,
            torque_enabled=True,
            magnet_on=False,
        )
        expected = _each_servo_blockers(reading)
        assert servo_blockers(reading) == expected
        seen_clear += not expected
        seen_blocked += bool(expected)
    assert seen_clear > 100 and seen_blocked > 100  # both branches were exercised


@pytest.mark.parametrize(
    "field", ["q_rad", "dq_rad_s", "temperature_c", "voltage_v", "load", "torque_limit"]
)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_value_fails_the_read_and_names_its_field(field: str, bad: float) -> None:
    """The loop's check of every reading: one non-finite value anywhere is a failed read
    that says which field; a reading of real numbers passes."""
    from hardware.errors import CommunicationError
    from hardware.servos import N_SERVOS
    from server.loop import _check_finite

    values: dict[str, Any] = {
        "q_rad": np.zeros(6),
        "dq_rad_s": np.zeros(6),
        "load": np.zeros(N_SERVOS),
        "temperature_c": np.full(N_SERVOS, 30.0),
        "voltage_v": np.full(N_SERVOS, 12.0),
        "torque_limit": np.ones(N_SERVOS),
    }

    def reading() -> JointReading:
        return JointReading(
            t_s=0.0,
            errors=np.zeros(N_SERVOS, dtype=np.int64),
            torque_enabled=True,
            magnet_on=False,
            **values,
        )

    _check_finite(reading())  # all real numbers: no error
    values[field] = values[field].copy()
    values[field][2] = bad
    with pytest.raises(CommunicationError, match=f"non-finite {field}:"):
        _check_finite(reading())
