"""Every event the loop emits is one of the wire's :data:`server.wire.Event` models.

The real loop runs in lock-step on the simulator through scenarios that emit every event
type (a stall, a latch, a protective stop and resume, a release, a servo shutdown with
refused and done recovers, refused commands, acknowledgements, an e-stop park, a failed
bus); each event is validated against the discriminated union, so a new ad-hoc event dict
(a new ``type``, a missing or an extra field) fails here. The same run's snapshots feed
``test_wire_contract.py``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest

from controller.impedance import Stage, gains_for
from controller.model import ArmModel
from controller.tank import load_tank
from controller.target import wall_target
from hardware.backend import JointReading
from hardware.clock import LockstepClock
from hardware.errors import CommunicationError
from hardware.sim import SimConfig, SimulatedArm
from server.alarms import AlarmKind, Severity
from server.loop import (
    AckAlarm,
    AckAllAlarms,
    ClearTarget,
    ControlLoop,
    EmergencyStop,
    ExternalAlarm,
    InjectFault,
    LoopState,
    ProtectiveStop,
    RecoverServo,
    ReleaseLatch,
    Resume,
    SetTarget,
    Snapshot,
)
from server.planning import Planner
from server.wire import EVENT_TYPES, validate_event

#: The snapshots the contract test compares, by what they show.
SNAPSHOT_LABELS = (
    "hold",
    "approach",
    "integrate",
    "stalled",
    "compliant",
    "protective_stop_latched",
    "protective_stop_blockers",
    "estop_handover",
    "estop_walking",
    "estopped",
    "read_failure",
    "bus_fault_stop",
    "planning",
    "transit",
)


@dataclass(frozen=True)
class Run:
    """What one scripted lock-step run produced."""

    snapshots: dict[str, Snapshot]
    events: list[dict[str, Any]]


def _classify(s: Snapshot) -> list[str]:
    labels: list[str] = []
    if s.state is LoopState.RUNNING and s.diagnostics is not None:
        if s.stage is Stage.HOLD and s.target is None:
            labels.append("hold")
        elif s.stage is Stage.COMPLIANT and s.magnet_on:
            labels.append("compliant")
        elif s.stage is Stage.STALLED and s.stalled is not None:
            labels.append("stalled")
        elif s.stage in (Stage.APPROACH, Stage.INTEGRATE):
            labels.append(s.stage.value)
    if s.state is LoopState.PROTECTIVE_STOP:
        if s.stage is Stage.COMPLIANT and s.magnet_on:
            labels.append("protective_stop_latched")
        if any(b.index >= 0 for b in s.resume_blockers):
            labels.append("protective_stop_blockers")
        if any(b.servo == "bus" for b in s.resume_blockers):
            labels.append("bus_fault_stop")
    if s.park is not None:
        labels.append(f"estop_{s.park['phase']}")
    if s.state is LoopState.ESTOPPED:
        labels.append("estopped")
    if s.reading is None and s.state is not LoopState.STOPPED:
        labels.append("read_failure")
    if s.planning is not None:
        labels.append("planning")
    if s.diagnostics is not None and s.diagnostics.transit and s.target is not None:
        labels.append("transit")
    return labels


@functools.cache
def lockstep_run() -> Run:
    """One scripted run of the real loop (about 60 s of simulated time)."""
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    data = arm.create_data()
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    loop = ControlLoop(sim, arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False)
    seen: dict[str, Snapshot] = {}

    def note(s: Snapshot) -> None:
        for label in _classify(s):
            seen.setdefault(label, s)

    def run(duration_s: float, until: Callable[[Snapshot], bool] | None = None) -> Snapshot:
        def on_tick(s: Snapshot) -> bool:
            note(s)
            return until is not None and until(s)

        last = loop.run_lockstep(duration_s, on_tick=on_tick)
        assert last is not None
        return last

    def tick() -> Snapshot:
        s = loop.tick_once()
        note(s)
        return s

    def latched(s: Snapshot) -> bool:
        return s.stage is Stage.COMPLIANT and s.magnet_on

    note(loop.open_lockstep())
    run(0.3)
    # An alarm from another thread (the recorder), raised and cleared.
    loop.submit(ExternalAlarm(kind=AlarmKind.RECORDER, source="recorder", message="disk full"))
    tick()
    loop.submit(ExternalAlarm(kind=AlarmKind.RECORDER, source="recorder", active=False))
    tick()
    # `roboship simulate --wall ceiling --at 0.6,0.9`: approach, integrate, stalled.
    ceiling = wall_target(tank, arm, data, "ceiling", 0.6, 0.9)
    loop.submit(SetTarget(target=ceiling, setpoint_id="stall"))
    assert run(40.0, lambda s: s.stalled is not None).stalled is not None
    run(0.5)
    # A new setpoint clears the verdict and latches: compliant.
    inner = wall_target(tank, arm, data, "inner_hull", 0.9, 0.75)
    loop.submit(SetTarget(target=inner, setpoint_id="latch"))
    assert latched(run(40.0, latched))
    run(0.5)
    # Protective stop while latched, resume (stays latched), release.
    loop.submit(ProtectiveStop(reason="test"))
    run(0.5)
    loop.submit(Resume())
    run(0.5)
    loop.submit(ReleaseLatch(by="operator"))
    run(1.5)
    # A servo shutdown: protective stop with resume blockers, refusals, recovers.
    loop.submit(InjectFault(kind="overheat", servo=4, value=85.0))
    run(1.5)
    loop.submit(RecoverServo(servo=4))  # still hot: refused
    loop.submit(Resume())  # blocked: rejected
    loop.submit(SetTarget(target=inner, setpoint_id="too-soon"))  # rejected
    loop.submit(RecoverServo(servo=42))  # no such servo: rejected
    loop.submit(InjectFault(kind="voltage", value=99.0))  # out of range: rejected
    tick()
    sim.set_temperature(4, 40.0)
    run(1.5)
    loop.submit(RecoverServo(servo=4))  # done
    loop.submit(Resume())
    run(0.5)
    # Acknowledgements.
    snap = tick()
    loop.submit(AckAlarm(alarm_id=10**6))  # rejected
    if snap.alarms:
        loop.submit(AckAlarm(alarm_id=int(snap.alarms[0]["id"])))
    loop.submit(AckAllAlarms())
    tick()
    # Latch again, then an e-stop: handover, walk, parked (torque off), resume.
    loop.submit(SetTarget(target=inner, setpoint_id="latch-2"))
    assert latched(run(40.0, latched))
    run(0.5)
    loop.submit(EmergencyStop(reason="operator"))
    assert run(60.0, lambda s: s.state is LoopState.ESTOPPED).state is LoopState.ESTOPPED
    run(0.3)
    loop.submit(Resume())
    run(0.5)
    # The bus fails: snapshots without a reading, a bus fault, a command that finds no bus.
    real_read = sim.read
    failing = {"left": 8}

    def flaky() -> JointReading:
        if failing["left"] > 0:
            failing["left"] -= 1
            raise CommunicationError("no status packet", servo_id=4)
        return real_read()

    sim.read = flaky  # type: ignore[method-assign]
    try:
        for _ in range(6):
            tick()
        loop.submit(Resume())  # reads the bus: rejected (class name as the command)
        tick()
    finally:
        sim.read = real_read  # type: ignore[method-assign]
    run(0.5)
    loop.submit(Resume())
    run(0.5)
    # With the global planner: planning (the arm holds), planned and followed (transit), and
    # a request a clear drops before its answer is taken.
    planner = Planner(arm, tank)
    loop.planner = planner
    try:
        loop.submit(SetTarget(target=ceiling, setpoint_id="planned"))
        run(3.0)
        loop.submit(SetTarget(target=inner, setpoint_id="dropped"))
        tick()
        loop.submit(ClearTarget())
        run(0.5)
    finally:
        loop.planner = None
        planner.close()
    loop.close_lockstep()
    _, events = loop.events_since(0)
    return Run(snapshots=seen, events=events)


def test_every_event_of_a_real_run_is_a_wire_event_and_every_type_is_seen() -> None:
    run = lockstep_run()
    seen: set[str] = set()
    for record in run.events:
        event = validate_event(record)
        seen.add(event.type)
        # The model keeps exactly the event's fields and values.
        assert event.model_dump(mode="json", exclude_unset=True) == record
    assert seen == set(EVENT_TYPES), f"not seen: {set(EVENT_TYPES) - seen}"


def test_the_run_covers_the_commands_and_outcomes_the_page_reacts_to() -> None:
    events = lockstep_run().events
    rejected = {e["command"] for e in events if e["type"] == "rejected"}
    assert {"setpoint", "resume", "recover", "inject", "ack"} <= rejected
    # A command that found no bus is named by its verb too (the page matches on it).
    assert all(c == c.lower() for c in rejected), rejected
    assert {e["outcome"] for e in events if e["type"] == "recover"} == {"refused", "done"}
    stages = {e["stage"] for e in events if e["type"] == "stage"}
    assert {"approach", "integrate", "stalled", "compliant", "hold"} <= stages
    kinds = {e["kind"] for e in events if e["type"] == "alarm"}
    assert {"recorder", "stall", "protective_stop", "estop", "communication", "bus_fault"} <= kinds
    assert any(e["type"] == "loop" and e["state"] == "estopped" for e in events)


@pytest.mark.parametrize(
    "record",
    [
        {"t_s": 1.0, "type": "stage", "stage": "hold"},  # missing reason
        {"t_s": 1.0, "type": "stage", "stage": "hold", "reason": "x", "extra": 1},
        {"t_s": 1.0, "type": "stage", "stage": "flying", "reason": "x"},
        {"t_s": 1.0, "type": "recovered", "servo": "J4"},  # an unknown type
        {"t_s": 1.0, "type": "recover", "servo": "J4", "outcome": "maybe", "reason": ""},
        {"type": "loop", "state": "running", "reason": "x"},  # no t_s
    ],
)
def test_an_ad_hoc_event_dict_is_refused(record: dict[str, Any]) -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        validate_event(record)


def test_the_scripted_run_gave_every_snapshot_the_contract_test_compares() -> None:
    missing = set(SNAPSHOT_LABELS) - lockstep_run().snapshots.keys()
    assert not missing, f"the run never showed {missing}"


def test_severity_and_alarm_kind_values_are_the_wire_enums() -> None:
    # The event schema names them; a new kind appears there by construction.
    from server.wire import event_schema

    text = str(event_schema())
    assert all(k.value in text for k in AlarmKind)
    assert all(s.value in text for s in Severity)
