"""The loop's safety state machine as a pure function: no backend, no clock, no law."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.safety import (
    Announce,
    CaptureJointHold,
    ClearStopAlarms,
    Closed,
    ControllerFailed,
    DropSetpoint,
    EstopAsked,
    Event,
    HandoverDone,
    Hold,
    LawStops,
    LoopState,
    Opened,
    Parked,
    ParkOverdue,
    RaiseAlarm,
    Reject,
    ReseedHold,
    ResumeAsked,
    Safety,
    StartHandover,
    StartPark,
    StopAsked,
    TorqueOff,
    TorqueOn,
    transition,
)

RUNNING = transition(Safety(), Opened())[0]


def run(*events: Event, start: Safety = RUNNING) -> tuple[Safety, list[object]]:
    state, done = start, []
    for event in events:
        state, actions = transition(state, event)
        done.extend(actions)
    return state, done


def kinds(actions: list[object]) -> list[type]:
    return [type(a) for a in actions]


def test_opened_runs_the_law() -> None:
    assert RUNNING.state is LoopState.RUNNING and RUNNING.hold is Hold.LAW


@pytest.mark.parametrize("latched", [False, True])
def test_a_protective_stop_drops_the_setpoint_unless_latched(latched: bool) -> None:
    state, actions = run(StopAsked("stop: operator", latched=latched))
    assert state.state is LoopState.PROTECTIVE_STOP and state.hold is Hold.LAW
    assert (DropSetpoint() in actions) is not latched
    assert ("staying latched" in state.reason) is latched
    assert any(isinstance(a, RaiseAlarm) and a.kind == "protective_stop" for a in actions)


@pytest.mark.parametrize(
    "before",
    [
        (EstopAsked("e-stop", latched=False),),
        (EstopAsked("e-stop", latched=False), Parked()),
        (ControllerFailed("boom"),),
    ],
    ids=["parking", "estopped", "faulted"],
)
def test_a_protective_stop_never_overrides_an_estop_or_a_fault(before: tuple[Event, ...]) -> None:
    stopped, _ = run(*before)
    after, actions = transition(stopped, StopAsked("watchdog", latched=False))
    assert after == stopped and actions == ()


def test_a_latched_estop_hands_over_then_parks_then_removes_torque() -> None:
    state, actions = run(EstopAsked("e-stop: operator", latched=True))
    assert state.state is LoopState.ESTOP_PARKING and state.hold is Hold.HANDOVER
    assert kinds(actions)[:3] == [DropSetpoint, LawStops, StartHandover]
    state, actions = run(HandoverDone(), start=state)
    assert state.hold is Hold.PARK and kinds(actions) == [StartPark]
    state, actions = run(Parked(), start=state)
    assert state.state is LoopState.ESTOPPED and state.hold is Hold.TORQUE_OFF
    assert kinds(actions) == [TorqueOff, Announce]


def test_an_unlatched_estop_parks_at_once_and_an_overdue_park_holds_with_torque_on() -> None:
    state, actions = run(EstopAsked("e-stop", latched=False))
    assert state.hold is Hold.PARK and StartPark() in actions and StartHandover() not in actions
    state, actions = run(ParkOverdue(joint="J2", short_deg=40.0), start=state)
    assert state.state is LoopState.ESTOPPED and state.hold is Hold.JOINT_HOLD
    assert TorqueOff() not in actions and CaptureJointHold() in actions
    assert "J2 40°" in state.reason


def test_an_estop_overrides_a_fault_and_is_not_restarted_by_a_second_one() -> None:
    state, _ = run(ControllerFailed("boom"), EstopAsked("e-stop", latched=False))
    assert state.state is LoopState.ESTOP_PARKING
    again, actions = transition(state, EstopAsked("again", latched=False))
    assert again == state and actions == ()


def test_a_fault_captures_the_hold_once() -> None:
    state, first = run(ControllerFailed("ZeroDivisionError: boom"))
    assert state.state is LoopState.FAULTED and state.hold is Hold.JOINT_HOLD
    _, second = run(ControllerFailed("ZeroDivisionError: boom"), start=state)
    assert CaptureJointHold() in first and CaptureJointHold() not in second


@pytest.mark.parametrize(
    "before",
    [
        (StopAsked("stop", latched=False),),
        (EstopAsked("e-stop", latched=False), Parked()),
        (ControllerFailed("boom"),),
    ],
    ids=["protective", "estopped", "faulted"],
)
def test_resume_is_refused_while_a_servo_blocks_and_changes_nothing(
    before: tuple[Event, ...],
) -> None:
    stopped, _ = run(*before)
    after, actions = transition(stopped, ResumeAsked(blockers=("J4: shut down",), latched=False))
    assert after == stopped
    assert len(actions) == 1 and isinstance(actions[0], Reject) and "J4" in actions[0].reason


def test_resume_from_a_parked_estop_turns_torque_on_before_the_law_holds() -> None:
    parked, _ = run(EstopAsked("e-stop", latched=False), Parked())
    state, actions = transition(parked, ResumeAsked(blockers=(), latched=False))
    assert state.state is LoopState.RUNNING and state.hold is Hold.LAW
    assert kinds(actions) == [TorqueOn, DropSetpoint, ReseedHold, ClearStopAlarms, Announce]


def test_resume_after_an_overdue_park_keeps_the_torque_that_is_on() -> None:
    held, _ = run(EstopAsked("e-stop", latched=False), ParkOverdue(joint="J1", short_deg=9.0))
    _, actions = transition(held, ResumeAsked(blockers=(), latched=False))
    assert TorqueOn() not in actions and ReseedHold() in actions


def test_resume_keeps_a_latch_the_stop_kept() -> None:
    stopped, _ = run(StopAsked("stop", latched=True))
    state, actions = transition(stopped, ResumeAsked(blockers=(), latched=True))
    assert state.state is LoopState.RUNNING and "latched" in state.reason
    assert DropSetpoint() not in actions and ReseedHold() not in actions


def test_resume_of_a_stopped_loop_is_refused() -> None:
    closed, _ = run(Closed())
    state, actions = transition(closed, ResumeAsked(blockers=(), latched=False))
    assert state.state is LoopState.STOPPED and isinstance(actions[0], Reject)


_EVENTS = st.one_of(
    st.builds(StopAsked, st.just("stop"), st.booleans()),
    st.builds(EstopAsked, st.just("e-stop"), st.booleans()),
    st.just(HandoverDone()),
    st.just(Parked()),
    st.builds(ParkOverdue, st.just("J3"), st.floats(0, 90)),
    st.builds(ControllerFailed, st.just("boom")),
    st.builds(ResumeAsked, st.sampled_from([(), ("J2 slave: shut down",)]), st.booleans()),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(_EVENTS, max_size=25))
def test_invariants_over_any_sequence_of_events(events: list[Event]) -> None:
    """Whatever happens: the law runs only in running and protective stop; torque goes
    off only when a park arrives; it comes back only by a resume with nothing blocking;
    a refused resume changes nothing; nothing leaves stopped."""
    state = RUNNING
    for event in events:
        new, actions = transition(state, event)
        if new.state in (LoopState.RUNNING, LoopState.PROTECTIVE_STOP):
            assert new.hold is Hold.LAW
        if TorqueOff() in actions:
            assert state.state is LoopState.ESTOP_PARKING and isinstance(event, Parked)
        if TorqueOn() in actions:
            assert state.hold is Hold.TORQUE_OFF and isinstance(event, ResumeAsked)
            assert not event.blockers
        if new.hold is not Hold.TORQUE_OFF and state.hold is Hold.TORQUE_OFF:
            assert TorqueOn() in actions  # torque never assumed on
        if isinstance(event, ResumeAsked) and event.blockers:
            assert new == state
        state = new
    closed, _ = transition(state, Closed())
    for event in events:
        assert transition(closed, event)[0].state is LoopState.STOPPED
