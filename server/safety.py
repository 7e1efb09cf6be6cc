"""The loop's safety state machine, as one pure function: ``transition(safety, event)
→ (safety, actions)``.

Stops, the emergency stop and its park, controller faults and resume are decided
here, from what the loop observed (the *event*, with the facts it needs: latched or
not, which servos block, how far the park is short); the loop then carries out the
*actions* (hold, park, torque on or off, alarms, events). No backend, no clock, no
controller memory: tested with none of them (``tests/server/test_safety.py``).

States (:class:`LoopState`) and what holds the arm in each (:class:`Hold`):

==================  =====================================================  =============
state               the arm                                                 leaves by
==================  =====================================================  =============
running             the impedance law                                       a stop
protective_stop     the law (setpoint dropped, or kept while latched)      resume
estop_parking       handover (latched: torque fades, magnet on), then the  park arrives /
                    slow joint-space park                                   overdue
estopped            torque off (parked), or a joint hold with torque on    resume
                    where an overdue park stopped
faulted             a joint hold of the pose at the fault (no law); torque  resume
                    stays off if it was off
stopped             torque off, backend closed                              —
==================  =====================================================  =============

Priorities: an e-stop overrides everything but ``stopped``; a protective stop does
not override an e-stop, a fault or ``stopped``; a fault overrides a protective stop.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

from server.alarms import AlarmKind, Severity


class LoopState(StrEnum):
    """What the loop is doing with the arm."""

    STARTING = "starting"
    RUNNING = "running"
    PROTECTIVE_STOP = "protective_stop"
    ESTOP_PARKING = "estop_parking"
    ESTOPPED = "estopped"
    FAULTED = "faulted"
    STOPPED = "stopped"
    #: The loop's process is gone (:mod:`server.loop_process`): nothing commands the arm.
    #: Only the console's side says it; the loop itself never enters it.
    LOST = "lost"


class Hold(StrEnum):
    """Where the arm's torque comes from."""

    LAW = "law"  #: the impedance law (running, protective stop)
    HANDOVER = "handover"  #: latched e-stop: fading to a joint hold, magnet still on
    PARK = "park"  #: the e-stop's slow joint-space park
    JOINT_HOLD = "joint_hold"  #: a joint-space hold of a captured pose (fault, overdue park)
    TORQUE_OFF = "torque_off"  #: no torque (parked, or closed)


@dataclass(frozen=True, kw_only=True)
class Safety:
    """The safety state: an explicit value, never mutated.

    Attributes:
        state: The loop state.
        reason: Why, for an operator.
        hold: Where the arm's torque comes from.
    """

    state: LoopState = LoopState.STARTING
    reason: str = ""
    hold: Hold = Hold.TORQUE_OFF


# --- events: what the loop observed ------------------------------------------------------------


@dataclass(frozen=True)
class Opened:
    """The backend is open, torque on, the law holds the measured pose."""


@dataclass(frozen=True)
class StopAsked:
    """A protective stop: asked (``POST /api/stop``) or forced (a servo shut down, the
    bus failed, the loop overran). ``latched``: the magnet holds the tool on the wall."""

    reason: str
    latched: bool


@dataclass(frozen=True)
class EstopAsked:
    """An emergency stop (or the console shutting down). ``latched`` as above."""

    reason: str
    latched: bool


@dataclass(frozen=True)
class HandoverDone:
    """The latched arm's torque is the joint hold's now; the magnet may let go."""


@dataclass(frozen=True)
class Parked:
    """The park arrived (every joint near the rest pose, slow)."""


@dataclass(frozen=True)
class ParkOverdue:
    """The park did not arrive in time: ``joint`` is ``short_deg`` from the rest pose."""

    joint: str
    short_deg: float


@dataclass(frozen=True)
class ParkHeld:
    """The park stops short of the rest pose: there is no collision-free route (further)
    from where the arm is; ``reason`` says where it holds and why."""

    reason: str


@dataclass(frozen=True)
class ControllerFailed:
    """A tick raised (the law, the park, the backend's write): ``text`` says what."""

    text: str


@dataclass(frozen=True)
class ResumeAsked:
    """``POST /api/resume``, with the facts resume is decided on.

    Attributes:
        blockers: Why servos cannot hold the arm (sentences; empty when all are fit).
        latched: The stop kept the latch and the magnet still holds the tool.
    """

    blockers: tuple[str, ...]
    latched: bool


@dataclass(frozen=True)
class Closed:
    """The backend is closed (torque off)."""


Event = (
    Opened
    | StopAsked
    | EstopAsked
    | HandoverDone
    | Parked
    | ParkOverdue
    | ParkHeld
    | ControllerFailed
    | ResumeAsked
    | Closed
)


# --- actions: what the loop must do ------------------------------------------------------------


@dataclass(frozen=True)
class RaiseAlarm:
    """Raise (or repeat) an alarm."""

    kind: AlarmKind
    source: str
    message: str
    severity: Severity


@dataclass(frozen=True)
class ClearStopAlarms:
    """Clear the alarms of the stops left (protective stop, e-stop, park, fault)."""


@dataclass(frozen=True)
class DropSetpoint:
    """Forget the setpoint (and a stall verdict): the law holds where the arm is."""


@dataclass(frozen=True)
class ReseedHold:
    """Restart the law from the measured pose (hold, no jump), with no setpoint."""


@dataclass(frozen=True)
class LawStops:
    """The law's stage becomes ``hold`` with this reason (the e-stop takes over)."""

    reason: str


@dataclass(frozen=True)
class StartHandover:
    """Latched e-stop: fade the last command into a joint hold, the magnet on."""


@dataclass(frozen=True)
class StartPark:
    """Walk to the rest pose from the measured pose (slow, then torque off)."""


@dataclass(frozen=True)
class CaptureJointHold:
    """Hold the pose of this moment with a joint-space spring and gravity."""


@dataclass(frozen=True)
class TorqueOff:
    """Remove torque (a brakeless arm falls: only once parked)."""


@dataclass(frozen=True)
class TorqueOn:
    """Enable torque (from the estopped, parked state)."""


@dataclass(frozen=True)
class Reject:
    """Refuse the command, with the reason."""

    command: str
    reason: str


@dataclass(frozen=True)
class Announce:
    """Tell the clients the new state and reason (a ``loop`` event)."""


Action = (
    RaiseAlarm
    | ClearStopAlarms
    | DropSetpoint
    | ReseedHold
    | LawStops
    | StartHandover
    | StartPark
    | CaptureJointHold
    | TorqueOff
    | TorqueOn
    | Reject
    | Announce
)
Actions = tuple[Action, ...]

_STOPS_THAT_OUTRANK_A_PROTECTIVE_STOP = frozenset(
    {LoopState.ESTOP_PARKING, LoopState.ESTOPPED, LoopState.FAULTED, LoopState.STOPPED}
)


def transition(safety: Safety, event: Event) -> tuple[Safety, Actions]:
    """The next safety state and what to do, for one observed event (pure)."""
    s = safety.state
    if isinstance(event, Opened):
        return Safety(
            state=LoopState.RUNNING,
            reason="holding the pose; waiting for a setpoint",
            hold=Hold.LAW,
        ), ()
    if isinstance(event, Closed):
        return Safety(state=LoopState.STOPPED, reason="stopped", hold=Hold.TORQUE_OFF), ()
    if s is LoopState.STOPPED:
        if isinstance(event, ResumeAsked):
            return safety, (Reject("resume", "the loop is stopped: nothing to resume"),)
        return safety, ()
    if isinstance(event, StopAsked):
        if s in _STOPS_THAT_OUTRANK_A_PROTECTIVE_STOP:
            return safety, ()
        reason = event.reason + (
            "; staying latched on the wall" if event.latched else "; holding the pose"
        )
        actions: Actions = () if event.latched else (DropSetpoint(),)
        return replace(safety, state=LoopState.PROTECTIVE_STOP, reason=reason, hold=Hold.LAW), (
            *actions,
            RaiseAlarm(AlarmKind.PROTECTIVE_STOP, "loop", reason, Severity.WARNING),
        )
    if isinstance(event, EstopAsked):
        if s in (LoopState.ESTOP_PARKING, LoopState.ESTOPPED):
            return safety, ()
        if safety.hold is Hold.TORQUE_OFF:
            # Torque is already off (after a park): nothing moves, nothing to park.
            reason = f"{event.reason}: torque is already off"
            return Safety(state=LoopState.ESTOPPED, reason=reason, hold=Hold.TORQUE_OFF), (
                RaiseAlarm(AlarmKind.ESTOP, "operator", reason, Severity.CRITICAL),
                Announce(),
            )
        reason = f"{event.reason}: holding, parking slowly, then torque off" + (
            " (latched: the magnet lets go once the hold has taken over)" if event.latched else ""
        )
        start: Action = StartHandover() if event.latched else StartPark()
        hold = Hold.HANDOVER if event.latched else Hold.PARK
        return Safety(state=LoopState.ESTOP_PARKING, reason=reason, hold=hold), (
            DropSetpoint(),
            LawStops("e-stop: the controller stops; the park holds, walks, then torque off"),
            start,
            RaiseAlarm(AlarmKind.ESTOP, "operator", reason, Severity.CRITICAL),
        )
    if isinstance(event, HandoverDone):
        if safety.hold is not Hold.HANDOVER:
            return safety, ()
        return replace(safety, hold=Hold.PARK), (StartPark(),)
    if isinstance(event, Parked):
        if s is not LoopState.ESTOP_PARKING:
            return safety, ()
        reason = "parked and torque off (emergency stop); resume to re-enable"
        return Safety(state=LoopState.ESTOPPED, reason=reason, hold=Hold.TORQUE_OFF), (
            TorqueOff(),
            Announce(),
        )
    if isinstance(event, ParkOverdue):
        if s is not LoopState.ESTOP_PARKING:
            return safety, ()
        reason = (
            f"emergency stop: the park did not arrive ({event.joint} {event.short_deg:.0f}° "
            "short, blocked?); holding here with torque on, since a brakeless arm would "
            "fall; clear the obstruction, then resume"
        )
        return Safety(state=LoopState.ESTOPPED, reason=reason, hold=Hold.JOINT_HOLD), (
            CaptureJointHold(),
            RaiseAlarm(AlarmKind.ESTOP, "park", reason, Severity.CRITICAL),
            Announce(),
        )
    if isinstance(event, ParkHeld):
        if s is not LoopState.ESTOP_PARKING:
            return safety, ()
        reason = (
            f"emergency stop: {event.reason}; holding here with torque on (a brakeless arm "
            "would fall); move the arm clear with a setpoint after resume"
        )
        return Safety(state=LoopState.ESTOPPED, reason=reason, hold=Hold.JOINT_HOLD), (
            CaptureJointHold(),
            RaiseAlarm(AlarmKind.ESTOP, "park", reason, Severity.CRITICAL),
            Announce(),
        )
    if isinstance(event, ControllerFailed):
        if safety.hold is Hold.TORQUE_OFF:
            # Parked with torque off: there is nothing to hold, and torque stays off.
            reason = f"controller fault: {event.text}; torque stays off"
            return Safety(state=LoopState.FAULTED, reason=reason, hold=Hold.TORQUE_OFF), (
                RaiseAlarm(AlarmKind.CONTROLLER_FAULT, "loop", reason, Severity.CRITICAL),
            )
        reason = f"controller fault: {event.text}; holding the joints"
        capture: Actions = () if s is LoopState.FAULTED else (CaptureJointHold(),)
        return Safety(state=LoopState.FAULTED, reason=reason, hold=Hold.JOINT_HOLD), (
            *capture,
            RaiseAlarm(AlarmKind.CONTROLLER_FAULT, "loop", reason, Severity.CRITICAL),
        )
    if isinstance(event, ResumeAsked):
        return _resume(safety, event)
    raise TypeError(f"not a safety event: {event!r}")


def _resume(safety: Safety, event: ResumeAsked) -> tuple[Safety, Actions]:
    s = safety.state
    if s is LoopState.RUNNING:
        return safety, ()
    if s is LoopState.STARTING:
        return safety, (Reject("resume", "the loop is starting: nothing to resume"),)
    if event.blockers:
        return safety, (
            Reject("resume", "a servo cannot hold the arm: " + "; ".join(event.blockers)),
        )
    torque: Actions = (TorqueOn(),) if safety.hold is Hold.TORQUE_OFF else ()
    if s is LoopState.PROTECTIVE_STOP and event.latched:
        # The stop kept the latch (the magnet holds the arm on the wall): so does resume.
        reason = "resumed: staying latched on the wall; release to move on"
        law: Actions = ()
    else:
        reason = "resumed: holding the measured pose; send a setpoint to move"
        law = (DropSetpoint(), ReseedHold())
    return Safety(state=LoopState.RUNNING, reason=reason, hold=Hold.LAW), (
        *torque,
        *law,
        ClearStopAlarms(),
        Announce(),
    )
