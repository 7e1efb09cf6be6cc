"""The commands other threads send the control loop (immutable; through its queue).

The loop takes them at the start of its next tick (:meth:`server.loop.ControlLoop.submit`);
each gets a verdict: it acts, or a ``rejected`` event says why not.
"""

from __future__ import annotations

from dataclasses import dataclass

from controller.impedance import Gains
from controller.target import Target
from server.alarms import AlarmKind, Severity


@dataclass(frozen=True)
class SetTarget:
    """Pursue a validated wall setpoint; ``carriage_m``: the carriage stop it was
    checked at [m] (refused if the carriage stands elsewhere by the time it arrives;
    ``None``: not checked against a stop)."""

    target: Target
    setpoint_id: str
    carriage_m: float | None = None


@dataclass(frozen=True)
class ClearTarget:
    """Drop the setpoint and hold the pose."""


@dataclass(frozen=True)
class ProtectiveStop:
    """Hold (latched) until resume."""

    reason: str


@dataclass(frozen=True)
class EmergencyStop:
    """Hold now, park slowly, then torque off (latched)."""

    reason: str


@dataclass(frozen=True)
class Resume:
    """Leave a stop: re-seed from the measured pose and hold; never moves by itself."""


@dataclass(frozen=True)
class ReleaseLatch:
    """Release of the magnet latch; ``by`` says who (``operator``, ``mission``)."""

    by: str = "operator"


@dataclass(frozen=True)
class SetGains:
    """New controller gains, applied between ticks."""

    gains: Gains


@dataclass(frozen=True)
class AckAlarm:
    """Acknowledge a latched alarm."""

    alarm_id: int


@dataclass(frozen=True)
class RecoverServo:
    """Rewrite a shut-down servo's Torque Limit (only once its cause has cleared); a J2
    servo recovers the J2 pair (:func:`server.guards.recover_group`)."""

    servo: int


@dataclass(frozen=True)
class InjectFault:
    """Simulator only: force ``overload``/``overheat`` on a servo or set the supply voltage."""

    kind: str
    servo: int = 0
    value: float = 0.0


@dataclass(frozen=True)
class ExternalAlarm:
    """Raise (``active``) or clear an alarm found by another thread (the recorder, say);
    the loop thread owns the alarm book, so others report through the queue."""

    kind: AlarmKind
    source: str
    message: str = ""
    severity: Severity = Severity.WARNING
    active: bool = True


@dataclass(frozen=True)
class AckAllAlarms:
    """Acknowledge every latched alarm."""


@dataclass(frozen=True)
class Park:
    """Drop the setpoint and walk the arm to the rest pose (along the last plan's checked
    path, as the e-stop's park does), then hold it there; refused while latched."""


@dataclass(frozen=True)
class MoveCarriage:
    """Move the carriage to ``position_m`` [m] along the rail: only with the arm parked
    and the magnet off (else a ``rejected`` event says why)."""

    position_m: float


@dataclass(frozen=True)
class ConfirmCarriage:
    """A manual carriage stands at ``position_m`` [m] (the operator says so)."""

    position_m: float


Command = (
    SetTarget
    | ClearTarget
    | ProtectiveStop
    | EmergencyStop
    | Resume
    | ReleaseLatch
    | SetGains
    | AckAlarm
    | RecoverServo
    | InjectFault
    | ExternalAlarm
    | AckAllAlarms
    | Park
    | MoveCarriage
    | ConfirmCarriage
)
