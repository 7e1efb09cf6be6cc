"""The immutable snapshot the control loop publishes after every tick (read by the
API, the WebSocket, the recorder and the 3D view; its JSON form is
:func:`server.wire.frame_dict`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from controller.impedance import Diagnostics, Stage, Transition
from controller.target import Target
from hardware.backend import JointReading
from server.guards import ServoBlocker
from server.safety import LoopState


@dataclass(frozen=True, kw_only=True)
class Timing:
    """Loop timing.

    Attributes:
        period_s: Nominal period [s].
        last_period_s: Measured period of the last tick [s].
        last_work_s: Time the last tick's work took [s].
        cycles: Ticks so far.
        overruns: Ticks whose work exceeded the period.
        consecutive_overruns: Overruns in a row now.
        comm_failures: Failed backend reads so far.
        period_p50_s: Median measured period over the last minute [s].
        period_p99_s: 99th percentile of the measured period over the last minute [s].
        period_max_s: Longest measured period over the last minute [s].
        sim_lag_s: How far the simulated world is behind the wall clock [s]: it waits
            for a late loop (:class:`~hardware.clock.PacedClock`); 0 on the servos.
    """

    period_s: float
    last_period_s: float
    last_work_s: float
    cycles: int
    overruns: int
    consecutive_overruns: int
    comm_failures: int
    period_p50_s: float = 0.0
    period_p99_s: float = 0.0
    period_max_s: float = 0.0
    sim_lag_s: float = 0.0


@dataclass(frozen=True, kw_only=True)
class Snapshot:
    """Everything the world may know after one tick. Immutable; replaced every tick.

    Attributes:
        seq: Tick number.
        t_s: Loop clock time [s].
        wall_time: Unix time of the tick [s] (for clients' latency figures).
        state: Loop state and ``reason`` for it.
        reason: Why the loop is in that state.
        reading: The backend reading of this tick (``None`` if the read failed).
        diagnostics: The controller's diagnostics (``None`` when parking or torque off).
        stage: Controller stage.
        transitions: The last stage changes, newest last.
        setpoint_id: Id of the setpoint being pursued.
        target: The setpoint being pursued.
        magnet_on: Magnet commanded on.
        alarms: Latched alarms (JSON-able dicts).
        collisions: Simulator collisions now (JSON-able dicts; empty on a real arm).
        timing: Loop timing.
        backend: ``sim`` or ``dynamixel``.
        options: The controller's optional terms and whether each acts: ``avoidance``
            (enabled in the gains *and* an obstacle model given to the loop),
            ``avoidance_requested`` (enabled in the gains), ``redundancy``,
            ``load_sharing``.
        resume_blockers: Servo conditions that refuse resume and setpoints now
            (:func:`server.guards.servo_blockers`); empty when every servo is fit.
        torque_on: Whether the servos have torque (the last reading's; false after a
            completed e-stop park and once stopped).
        park: During ``estop_parking``: ``progress`` (0..1 of the travel), ``remaining_rad``
            (the largest joint distance to the rest pose), ``worst_joint``, ``phase``
            (``handover`` while a latched arm hands over to the hold, then ``walking``).
        stalled: The verdict on the last setpoint when the loop gave up on it
            (:class:`controller.stall.StallVerdict` as a dict, with ``setpoint_id`` and
            ``wall``/``u_m``/``v_m``); the arm then holds and ``stage`` is ``stalled``,
            until a new setpoint, a clear or a stop.
        planning: While the planner works for the loop: ``setpoint_id``, ``purpose``
            (``setpoint`` or ``replan``), ``wall``, ``u_m``, ``v_m``, ``since_s`` (loop
            clock); the arm holds meanwhile. The plan itself, once there, is
            ``target.plan``.
        carriage_m: Where the arm is mounted now [m along the rail]: the stop the model,
            the obstacles and the planner are built for (during a move: the stop it left).
        carriage: The carriage: ``position_m`` (now, also while moving), ``target_m``,
            ``moving``, ``awaiting`` (what a manual drive asks the operator), ``parked``
            (the arm at the rest pose with the magnet off: a move may start), ``drive``
            (``sim`` or ``manual``); ``None`` without a carriage drive.
        joint2: Joint 2's servo pair in its degraded mode
            (:meth:`server.degraded.J2Pair.status`: the mode, which servo is lost and
            which carries the joint, its load against what that servo gives, and in
            words what is held, what is not and what to do); ``None`` while the pair
            is normal.
    """

    seq: int
    t_s: float
    wall_time: float
    state: LoopState
    reason: str
    reading: JointReading | None
    diagnostics: Diagnostics | None
    stage: Stage
    transitions: tuple[Transition, ...]
    setpoint_id: str | None
    target: Target | None
    magnet_on: bool
    alarms: tuple[dict[str, Any], ...]
    collisions: tuple[dict[str, Any], ...]
    timing: Timing
    backend: str
    options: dict[str, bool] = field(default_factory=dict)
    resume_blockers: tuple[ServoBlocker, ...] = ()
    torque_on: bool = True
    park: dict[str, Any] | None = None
    stalled: dict[str, Any] | None = None
    planning: dict[str, Any] | None = None
    carriage_m: float | None = None
    carriage: dict[str, Any] | None = None
    joint2: dict[str, Any] | None = None
