"""The wire contract: the state frame and the loop's events, as pydantic models.

What ``/ws/state``, ``GET /api/state`` and the recording's ``/state`` channel carry is a
:class:`StateFrame` built from a :class:`server.loop.Snapshot` by :func:`state_frame`
(:func:`frame_json` is its JSON text); what the loop's event deque, ``/ws/state?events=true``
(inside ``{"type": "event", "event": ...}``) and the recording's ``/events`` channel carry
is an :data:`Event`, a union discriminated on ``type`` (:func:`validate_event`).
Their JSON Schemas (:func:`state_schema`, :func:`event_schema`) are served at
``GET /api/schema/state`` and ``/api/schema/events`` (:mod:`server.routes.schema`), and
``web/js/frame.js`` lists the frame fields the page reads; a test checks each is in the
schema, so a renamed field breaks a test rather than the page.

Frames are built off the loop thread, at the rate a consumer wants them (the WebSocket
serialises one per tick seen, once for all clients; the recorder's feed thread one per
snapshot): the loop only swaps in an immutable :class:`~server.loop.Snapshot`.

Units are SI and radians unless a field says otherwise; ``t_s`` is the loop's clock [s]
(``wall_time`` maps it to Unix time). Vectors in ``*_world*`` fields are in tank axes.
"""

from __future__ import annotations

import functools
import json
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from controller.impedance import Stage
from controller.stall import StallCause
from hardware.servos import SERVOS, ServoError
from server.alarms import AlarmKind, Severity
from server.safety import LoopState

if TYPE_CHECKING:
    from controller.impedance import Diagnostics
    from controller.path import Plan
    from server.snapshot import Snapshot

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


class _Wire(BaseModel):
    """A wire message: no unknown fields (an ad-hoc key fails validation)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
#: Per joint J1..J6 (the J2 pair is one joint).
JointVector = Annotated[list[float], Field(min_length=6, max_length=6)]
#: Names of :class:`hardware.servos.ServoError` bits (a test keeps them in step).
ServoErrorName = Literal[
    "INPUT_VOLTAGE", "ANGLE_LIMIT", "OVERHEATING", "RANGE", "CHECKSUM", "OVERLOAD", "INSTRUCTION"
]
BlockerCause = Literal[
    "shutdown", "hot", "overheating", "voltage", "overload", "non_finite", "no_reply"
]


# --- the state frame -----------------------------------------------------------------------------


class LoopTiming(_Wire):
    """``loop``: what the loop does with the arm, and its timing."""

    state: LoopState = Field(description="Loop state")
    reason: str = Field(description="Why the loop is in that state, for an operator")
    period_s: float = Field(description="Nominal control period [s]")
    last_period_s: float = Field(description="Measured period of the last tick [s]")
    last_work_s: float = Field(description="Time the last tick's work took [s]")
    cycles: int = Field(description="Ticks so far")
    overruns: int = Field(description="Ticks whose work exceeded the period")
    comm_failures: int = Field(description="Failed backend reads so far")
    period_p50_s: float = Field(description="Median measured period over the last minute [s]")
    period_p99_s: float = Field(description="99th percentile of the period, last minute [s]")
    period_max_s: float = Field(description="Longest measured period over the last minute [s]")
    sim_lag_s: float = Field(
        description="How far the simulated world is behind the wall clock [s] (it waits for "
        "a late loop instead of jumping); 0 on the servos"
    )


class TransitionModel(_Wire):
    """One stage change (``transitions``, newest last)."""

    stage: Stage = Field(description="The stage entered")
    t_s: float = Field(description="When [s, loop clock], rounded to 1 ms")
    reason: str = Field(description="Why, for the operator's timeline")


class Setpoint(_Wire):
    """``setpoint``: the wall setpoint being pursued."""

    id: str | None = Field(description="Setpoint id (``sp-3``, ``mission-…``)")
    wall: str = Field(description="Wall name (``controller/models/tank.toml``)")
    u_m: float = Field(description="Across the wall, seen from inside: u to the right [m]")
    v_m: float = Field(description="Up the wall [m]")
    p_world_m: Vec3 = Field(description="The wall point, tank frame [m]")
    normal_world: Vec3 = Field(description="The wall's normal into the tank (unit)")
    p_desired_world_m: Vec3 = Field(description="The tool's goal (wall point + standoff) [m]")


class ResumeBlocker(_Wire):
    """One servo condition that refuses resume and setpoints (:mod:`server.guards`)."""

    servo: str = Field(description="Servo label (``J2 slave``), or ``bus`` when none answers")
    index: int = Field(description="Bus index 0..6, or -1 for the bus")
    cause: BlockerCause = Field(description="What blocks")
    reason: str = Field(description="What is wrong, for an operator")
    action: str = Field(description="What to do about it")


class Park(_Wire):
    """``park``: the e-stop park's progress (only during ``estop_parking``)."""

    phase: Literal["handover", "walking"] = Field(
        description="``handover`` while a latched arm hands its torque to the hold "
        "(magnet still on), then ``walking`` to the rest pose"
    )
    progress: float = Field(description="Fraction of the travel done, 0..1")
    remaining_rad: float = Field(description="Largest joint distance to the rest pose [rad]")
    worst_joint: str = Field(description="The joint farthest from the rest pose (``J3``)")


class StalledVerdict(_Wire):
    """``stalled``: the verdict on the last setpoint when the loop gave up on it."""

    setpoint_id: str | None = Field(description="The setpoint given up")
    wall: str = Field(description="Its wall")
    u_m: float = Field(description="Its u [m]")
    v_m: float = Field(description="Its v [m]")
    t_s: float = Field(description="When the stall was decided [s, loop clock]")
    cause: StallCause = Field(description="What holds the arm back")
    detail: str = Field(description="One sentence for the operator")
    position_error_m: float = Field(description="Position error at the verdict [m]")
    orientation_error_deg: float = Field(description="Orientation error at the verdict [°]")
    stalled_for_s: float = Field(description="Time since the last improvement [s]")
    joint: str | None = Field(description="Joint at its limit or saturated (``J2``)")
    pair: str | None = Field(description="Obstacle pair active longest (``link4/shell``)")
    pairs: list[str] = Field(description="Every pair active during the stall, longest first")
    integral_components: list[str] = Field(
        description="Integral components at their clamp (``J2`` or ``x``, ``rz``)"
    )


#: Keys some alarms carry in ``details`` (others may come; ``details`` is open).
_ALARM_DETAILS_SCHEMA: dict[str, Any] = {
    "properties": {
        "temperature_c": {"type": ["number", "null"], "description": "Servo temperature [°C]"},
        "slope_c_per_s": {"type": ["number", "null"], "description": "Temperature slope [°C/s]"},
        "time_to_limit_s": {
            "type": ["number", "null"],
            "description": "Predicted time to the temperature limit [s] (null: not rising)",
        },
        "trend": {"type": "boolean", "description": "Raised by the trend, not the level"},
        "cause": {"type": "array", "items": {"type": "string"}, "description": "Error bits"},
    },
}


class Alarm(_Wire):
    """A latched alarm (:func:`server.alarms.alarm_to_dict`)."""

    id: int = Field(description="Unique, increasing in order of creation")
    kind: AlarmKind = Field(description="What it is about")
    severity: Severity = Field(description="How urgent (never lowered while latched)")
    source: str = Field(description="What raised it: ``J2 master``, ``bus``, ``loop``, …")
    message: str = Field(description="What happened and what to do")
    raised_at_s: float | None = Field(description="When it was created [s, loop clock]")
    active: bool = Field(description="Its condition is still present")
    acknowledged: bool = Field(description="An operator acknowledged it")
    acked_at_s: float | None = Field(description="When it was first acknowledged [s]")
    cleared_at_s: float | None = Field(description="When its condition last went away [s]")
    recoverable: bool = Field(description="The operator may recover now (a servo shutdown)")
    details: dict[str, Any] = Field(
        description="Extra facts (numbers, bit names); open",
        json_schema_extra=_ALARM_DETAILS_SCHEMA,
    )
    count: int = Field(description="Occurrences while latched")
    updated_at_s: float | None = Field(description="When it last changed [s]")


class Collision(_Wire):
    """A contact the simulator reports now (none on a real arm)."""

    link: str = Field(description="Arm link")
    obstacle: str = Field(description="What it touches")
    depth_m: float = Field(description="Penetration depth [m]")


class Servo(_Wire):
    """One servo's health, bus order (J1, J2 master, J2 slave, J3 .. J6)."""

    name: str = Field(description="Servo label")
    temperature_c: float = Field(description="Present temperature [°C]")
    load: float = Field(description="Present load, fraction of the maximum torque (−1..1)")
    voltage_v: float = Field(description="Present input voltage [V]")
    torque_limit: float = Field(description="Torque Limit, fraction (0: shut down)")
    errors: list[ServoErrorName] = Field(description="Error bits set")


class Torques(_Wire):
    """``torques_nm``: the controller's torque by term, per joint J1..J6 [N·m]."""

    spring: JointVector = Field(description="Jᵀ W of the spatial spring [N·m]")
    damping: JointVector = Field(description="Joint damping −G_d q̇ [N·m]")
    gravity: JointVector = Field(description="Gravity compensation G(q) [N·m]")
    integral: JointVector = Field(description="Integral torque (stage 2) [N·m]")
    integral_position: JointVector = Field(description="Integral, from the position error")
    integral_orientation: JointVector = Field(description="Integral, orientation error")
    constant: JointVector = Field(description="Frozen integral + fading handover [N·m]")
    avoidance: JointVector = Field(description="Obstacle repulsion [N·m]")
    redundancy: JointVector = Field(description="Null-space torque [N·m]")
    load_share: JointVector = Field(description="Gravity load given to the wall [N·m]")
    path: JointVector = Field(
        description="Following a planned path: the damping's feed-forward of the reference "
        "speed and the null-space posture pull [N·m] (zero without a plan)"
    )
    total: JointVector = Field(description="Sum, after saturation [N·m]")


class Avoidance(_Wire):
    """``avoidance``: obstacle avoidance now."""

    enabled: bool = Field(description="Acting (enabled in the gains and an obstacle model)")
    requested: bool = Field(description="Enabled in the gains")
    min_distance_m: float | None = Field(description="Smallest link–obstacle distance [m]")
    pair: str | None = Field(description="First active pair (``link4/shell``)")
    pairs: list[str] = Field(description="Pairs inside the critical distance")
    waypoint: int = Field(description="Waypoint headed for (``waypoints`` = the target)")
    waypoints: int = Field(description="Intermediate setpoints of this approach")
    p_goal_world_m: Vec3 | None = Field(description="Where the virtual setpoint heads [m]")


class Redundancy(_Wire):
    """``redundancy``: null-space tasks now."""

    enabled: bool = Field(description="Null-space tasks on")
    load_sharing: bool = Field(description="Joint-2 load sharing with the wall on")
    joint2_gravity_nm: float = Field(description="Nominal gravity load of joint 2 [N·m]")
    load_share_force_n: Vec3 = Field(description="Force the wall is asked to carry [N]")


class PlanSummary(_Wire):
    """The figures of a global plan (:meth:`controller.path.Plan.summary`)."""

    planned: bool = Field(description="Always true for a plan")
    planner: str = Field(description="``direct`` (a straight joint move) or ``ompl:...``")
    branch: str = Field(description="The IK branch of the goal configuration")
    goal_q_rad: JointVector = Field(description="Goal configuration, tool at the setpoint")
    pre_q_rad: JointVector = Field(description="Pre-pose: tool out along the wall normal")
    pre_distance_m: float = Field(description="Length of the straight last leg [m]")
    min_clearance_m: float = Field(description="Smallest clearance along the path [m]")
    plan_time_s: float = Field(description="Planning time [s, wall clock]")
    estimated_time_s: float = Field(description="Transit plus the last leg [s]")
    transit_duration_s: float = Field(description="Time-parametrised transit [s]")
    path_length_rad: float = Field(description="Joint-space length of the transit [rad]")
    park_path: bool = Field(description="A collision-free park path from the pre-pose exists")
    alternatives: list[str] = Field(description="Other collision-free goal branches")


class Planning(_Wire):
    """``planning``: a planning request the loop waits for."""

    setpoint_id: str = Field(description="The setpoint planned for")
    purpose: Literal["setpoint", "replan"] = Field(description="New setpoint, or a replan")
    wall: str = Field(description="Its wall")
    u_m: float = Field(description="Its u [m]")
    v_m: float = Field(description="Its v [m]")
    since_s: float = Field(description="When it was asked [s, loop clock]")


class Carriage(_Wire):
    """``carriage``: the carriage on the rail and whether it may move."""

    position_m: float = Field(description="Where it is along the rail now, also moving [m]")
    target_m: float = Field(description="Where it was sent [m] (its position at rest)")
    moving: bool = Field(description="A move is under way (the arm stays parked)")
    awaiting: str = Field(description='What a manual drive asks the operator ("" if nothing)')
    parked: bool = Field(
        description="The arm is at the rest pose with the magnet off: a move may start"
    )
    drive: Literal["sim", "manual"] = Field(description="The simulator's drive, or by hand")


class Joint2(_Wire):
    """``joint2``: joint 2's servo pair in its degraded mode (:mod:`server.degraded`)."""

    mode: Literal["relief", "fold", "latched", "limp"] = Field(
        description="``relief``: a J2 servo warns of heat, the arm moves to a pose one servo "
        "holds; ``fold``: one is lost, the arm free, J3 and J5 fold; ``latched``: one is "
        "lost, the magnet holds the tool; ``limp``: both are lost"
    )
    lost_servo: str | None = Field(description="The lost servo (``J2 master``), or null")
    live_servo: str | None = Field(description="The servo carrying joint 2 alone, or null")
    cause: str | None = Field(description="Why the servo was lost (``overheat``, ...)")
    since_s: float = Field(description="When this mode began [s, loop clock]")
    load_nm: float = Field(
        description="Joint 2's gravity load now: the model's plus a payload margin [N·m]"
    )
    hold_nm: float = Field(description="What one MX-106 holds for good [N·m]")
    peak_nm: float = Field(description="What one MX-106 gives for a few seconds [N·m]")
    held: str = Field(description="What holds the arm now, and by what")
    not_held: str = Field(description="What does not hold (or not for good)")
    action: str = Field(description="What the operator should do")
    message: str = Field(description="The ``joint2`` alarm's text")


class PlanProgress(PlanSummary):
    """``plan``: the plan of the setpoint pursued, and how far along it the arm is."""

    in_transit: bool = Field(description="The virtual setpoint follows the planned path")
    progress: float | None = Field(
        description="Fraction of the transit done (its own clock), 0..1; null before the "
        "first tick on it"
    )
    tool_path_world_m: list[Vec3] = Field(
        description="The tool point along the transit and the last leg, tank frame [m] "
        "(at most 64 points)"
    )


class StateFrame(_Wire):
    """One state frame: everything a client may know after one tick.

    The controller's fields (``p_ee_world_m`` .. ``redundancy``) are null, and
    ``within_margin`` false, while the controller does not run (the e-stop park, a
    fault, a failed read); the reading's (``q_rad``, ``dq_rad_s``, ``servos``) are null
    when the tick's bus read failed.
    """

    type: Literal["state"] = Field(description="Message type")
    seq: int = Field(description="Tick number")
    t_s: float = Field(description="Loop clock time [s], rounded to 0.1 ms")
    wall_time: float = Field(description="Unix time of the tick [s]")
    backend: str = Field(description="``sim`` or ``dynamixel``")
    loop: LoopTiming
    stage: Stage = Field(description="Controller stage (``stalled``: holding after a verdict)")
    stage_reason: str = Field(description='Reason of the last transition ("" if none)')
    transitions: list[TransitionModel] = Field(description="The last stage changes, newest last")
    setpoint: Setpoint | None = Field(description="The setpoint pursued, or null")
    magnet_on: bool = Field(description="Magnet commanded on")
    torque_on: bool = Field(description="The servos have torque (false after a finished park)")
    resume_blockers: list[ResumeBlocker] = Field(description="Empty when every servo is fit")
    park: Park | None = Field(description="During ``estop_parking`` only, else null")
    stalled: StalledVerdict | None = Field(description="While ``stage`` is ``stalled``")
    planning: Planning | None = Field(
        description="While the planner works for the loop (the arm holds), else null"
    )
    plan: PlanProgress | None = Field(
        description="The global plan of the setpoint pursued, or null (no planner, none)"
    )
    carriage_m: float | None = Field(
        description="Where the arm is mounted [m along the rail]: the stop the model, "
        "obstacles and planner are built for (null: no tank given to the loop)",
    )
    carriage: Carriage | None = Field(
        description="The carriage drive's state (null: no carriage drive)"
    )
    joint2: Joint2 | None = Field(
        description="Joint 2's servo pair in its degraded mode (null: both servos normal)"
    )
    alarms: list[Alarm] = Field(description="Latched alarms")
    collisions: list[Collision] = Field(description="Simulator contacts now")
    q_rad: JointVector | None = Field(description="Measured joint angles J1..J6 [rad]")
    dq_rad_s: JointVector | None = Field(description="Measured joint speeds [rad/s]")
    servos: list[Servo] | None = Field(description="Servo health, bus order")
    p_ee_world_m: Vec3 | None = Field(description="Tool point, tank frame [m]")
    y_ee_world: Vec3 | None = Field(description="Tool axis (y of the tool frame), tank frame")
    position_error_m: float | None = Field(description="‖p_d − p_e‖ to the target [m]")
    orientation_error_rad: float | None = Field(description="Tool-axis error acos(y_e·y_d)")
    e_p_world_m: Vec3 | None = Field(description="p_d − p_e, tank frame [m]")
    within_margin: bool = Field(description="Inside 2 cm and 10° of the target")
    saturated: list[bool] | None = Field(description="Per joint: torque clipped")
    torques_nm: Torques | None
    avoidance: Avoidance | None
    redundancy: Redundancy | None


def _round(a: npt.ArrayLike, digits: int = 5) -> list[float]:
    return [round(float(x), digits) for x in np.asarray(a).ravel()]


_ERROR_BITS: tuple[tuple[int, str], ...] = tuple(
    (int(e), str(e.name)) for e in ServoError if e and e.name
)


def state_frame(snapshot: Snapshot) -> StateFrame:
    """The wire frame of ``snapshot`` (call it off the loop thread)."""
    s = snapshot
    r, d, tgt = s.reading, s.diagnostics, s.target
    timing = s.timing
    servos: list[Servo] | None = None
    if r is not None:
        servos = [
            Servo(
                name=spec.name,
                temperature_c=float(r.temperature_c[i]),
                load=float(r.load[i]),
                voltage_v=float(r.voltage_v[i]),
                torque_limit=float(r.torque_limit[i]),
                errors=[name for bit, name in _ERROR_BITS if bit & int(r.errors[i])],  # type: ignore[misc]
            )
            for i, spec in enumerate(SERVOS)
        ]
    controller: dict[str, Any] = {}
    if d is not None:
        controller = {
            "p_ee_world_m": _round(d.p_ee_world_m),
            "y_ee_world": _round(d.R_world_ee[:, 1]),
            "position_error_m": round(d.position_error_m, 5),
            "orientation_error_rad": round(d.orientation_error_rad, 5),
            "e_p_world_m": _round(d.e_p_world_m),
            "within_margin": d.within_margin,
            "saturated": [bool(x) for x in d.saturated],
            "torques_nm": Torques(
                spring=_round(d.tau_spring_nm),
                damping=_round(d.tau_damping_nm),
                gravity=_round(d.tau_gravity_nm),
                integral=_round(d.tau_integral_nm),
                integral_position=_round(d.tau_integral_position_nm),
                integral_orientation=_round(d.tau_integral_orientation_nm),
                constant=_round(d.tau_constant_nm),
                avoidance=_round(d.tau_avoidance_nm),
                redundancy=_round(d.tau_redundancy_nm),
                load_share=_round(d.tau_load_share_nm),
                path=_round(d.tau_path_nm),
                total=_round(d.tau_total_nm),
            ),
            "avoidance": Avoidance(
                enabled=s.options.get("avoidance", False),
                requested=s.options.get("avoidance_requested", False),
                min_distance_m=None if d.min_clearance_m is None else round(d.min_clearance_m, 4),
                pair=d.active_pairs[0] if d.active_pairs else None,
                pairs=list(d.active_pairs),
                waypoint=d.waypoint_index,
                waypoints=d.waypoint_count,
                p_goal_world_m=None if d.p_goal_world_m is None else _round(d.p_goal_world_m),
            ),
            "redundancy": Redundancy(
                enabled=s.options.get("redundancy", False),
                load_sharing=s.options.get("load_sharing", False),
                joint2_gravity_nm=round(d.joint2_gravity_nm, 4),
                load_share_force_n=_round(d.load_share_force_n),
            ),
        }
    else:
        controller = {
            "p_ee_world_m": None,
            "y_ee_world": None,
            "position_error_m": None,
            "orientation_error_rad": None,
            "e_p_world_m": None,
            "within_margin": False,
            "saturated": None,
            "torques_nm": None,
            "avoidance": None,
            "redundancy": None,
        }
    return StateFrame(
        type="state",
        seq=s.seq,
        t_s=round(s.t_s, 4),
        wall_time=s.wall_time,
        backend=s.backend,
        loop=LoopTiming(
            state=s.state,
            reason=s.reason,
            period_s=timing.period_s,
            last_period_s=timing.last_period_s,
            last_work_s=timing.last_work_s,
            cycles=timing.cycles,
            overruns=timing.overruns,
            comm_failures=timing.comm_failures,
            period_p50_s=timing.period_p50_s,
            period_p99_s=timing.period_p99_s,
            period_max_s=timing.period_max_s,
            sim_lag_s=round(timing.sim_lag_s, 3),
        ),
        stage=s.stage,
        stage_reason=s.transitions[-1].reason if s.transitions else "",
        transitions=[
            TransitionModel(stage=t.stage, t_s=round(t.t_s, 3), reason=t.reason)
            for t in s.transitions
        ],
        setpoint=None
        if tgt is None
        else Setpoint(
            id=s.setpoint_id,
            wall=tgt.wall,
            u_m=tgt.u_m,
            v_m=tgt.v_m,
            p_world_m=_round(tgt.p_wall_world_m),
            normal_world=_round(tgt.normal_world),
            p_desired_world_m=_round(tgt.p_desired_world_m),
        ),
        magnet_on=s.magnet_on,
        torque_on=s.torque_on,
        resume_blockers=[ResumeBlocker(**b.to_dict()) for b in s.resume_blockers],  # type: ignore[arg-type]
        park=None if s.park is None else Park(**s.park),
        stalled=None if s.stalled is None else StalledVerdict(**s.stalled),
        planning=None if s.planning is None else Planning(**s.planning),
        plan=None if tgt is None or tgt.plan is None else _plan_progress(tgt.plan, d),
        carriage_m=None if s.carriage_m is None else round(s.carriage_m, 4),
        carriage=None if s.carriage is None else Carriage(**s.carriage),
        joint2=None if s.joint2 is None else Joint2(**s.joint2),
        alarms=[Alarm(**a) for a in s.alarms],
        collisions=[Collision(**c) for c in s.collisions],
        q_rad=None if r is None else _round(r.q_rad),
        dq_rad_s=None if r is None else _round(r.dq_rad_s),
        servos=servos,
        **controller,
    )


def _plan_progress(plan: Plan, d: Diagnostics | None) -> PlanProgress:
    path = plan.tool_path_world_m
    step = max(1, -(-len(path) // 64))
    points = [_round(p, 4) for p in path[::step]]
    if len(path) and (len(path) - 1) % step:
        points.append(_round(path[-1], 4))
    in_transit = bool(d is not None and d.transit)
    progress = None if d is None else d.path_progress
    return PlanProgress(
        **plan.summary(),  # type: ignore[arg-type]
        in_transit=in_transit,
        progress=None if progress is None else round(float(progress), 4),
        tool_path_world_m=points,
    )


def frame_dict(snapshot: Snapshot) -> dict[str, Any]:
    """The JSON-able dict of the frame (the recorder, ``/api/state``)."""
    return state_frame(snapshot).model_dump(mode="json")


def frame_json(snapshot: Snapshot) -> str:
    """The frame's JSON text (the WebSocket; serialised once per tick for all clients)."""
    return state_frame(snapshot).model_dump_json()


# --- the loop's events ---------------------------------------------------------------------------


class _EventBase(_Wire):
    t_s: float = Field(description="When [s, loop clock]")


class StageEvent(_EventBase):
    """A stage change (the same as the frame's newest ``transitions`` entry)."""

    type: Literal["stage"]
    stage: Stage = Field(description="The stage entered")
    reason: str = Field(description="Why")


class AlarmEvent(Alarm):
    """An alarm raised, repeated, cleared or acknowledged: its state after the change."""

    type: Literal["alarm"]
    t_s: float = Field(description="When the event was emitted [s, loop clock]")


class LoopEvent(_EventBase):
    """The loop changed state (resumed, parked, park blocked)."""

    type: Literal["loop"]
    state: LoopState = Field(description="The loop state now")
    reason: str = Field(description="Why")


class RejectedEvent(_EventBase):
    """A command the loop refused, with the reason."""

    type: Literal["rejected"]
    command: str = Field(
        description="``setpoint``, ``resume``, ``recover``, ``inject``, ``ack``, ``park``, "
        "``carriage``; or the "
        "command's class name (``Resume``, ``RecoverServo``) when the bus did not answer"
    )
    reason: str = Field(description="Why, for an operator")
    setpoint_id: str | None = Field(
        default=None, description="The refused setpoint (``command`` ``setpoint`` only)"
    )
    kind: Literal["no_plan"] | None = Field(
        default=None,
        description="``no_plan``: the planner found no collision-free path (the setpoint "
        "itself was valid; a mission goes on to its next point)",
    )


class PlanEvent(_EventBase):
    """Global planning for a setpoint: asked, planned, failed, or dropped."""

    type: Literal["plan"]
    outcome: Literal["planning", "planned", "failed", "dropped"] = Field(
        description="``planning`` (the arm holds), ``planned`` (it moves along the plan), "
        "``failed`` (no path: the setpoint is refused, or after a stall the verdict "
        "follows), ``dropped`` (a newer command or a stop came first)"
    )
    purpose: Literal["setpoint", "replan"] = Field(
        description="A new setpoint, or the one replan after a stall verdict"
    )
    setpoint_id: str = Field(description="The setpoint planned for")
    wall: str = Field(description="Its wall")
    u_m: float = Field(description="Its u [m]")
    v_m: float = Field(description="Its v [m]")
    reason: str = Field(description="What happened, for an operator")
    plan: PlanSummary | None = Field(default=None, description="With ``planned``")


class RecoverEvent(_EventBase):
    """The outcome of a servo recover."""

    type: Literal["recover"]
    servo: str = Field(description="The servo, or the J2 pair (``J2 master and J2 slave``)")
    outcome: Literal["refused", "done"] = Field(description="Refused, or Torque Limit back")
    reason: str = Field(description="Why refused; or what still blocks resume when done")


class VerdictEvent(StalledVerdict):
    """The loop gave up on a setpoint (the frame's ``stalled`` from then on)."""

    type: Literal["verdict"]
    outcome: Literal["stalled"] = Field(description="The verdict")


Event = Annotated[
    StageEvent | AlarmEvent | LoopEvent | RejectedEvent | RecoverEvent | VerdictEvent | PlanEvent,
    Field(discriminator="type"),
]
#: Every ``type`` an :data:`Event` may have.
EVENT_TYPES: tuple[str, ...] = (
    "stage",
    "alarm",
    "loop",
    "rejected",
    "recover",
    "verdict",
    "plan",
)

_EVENT_ADAPTER: TypeAdapter[Event] = TypeAdapter(Event)


def validate_event(record: dict[str, Any]) -> Event:
    """The typed event of a loop event dict; raises :class:`pydantic.ValidationError`
    for an unknown ``type``, a missing field or an unknown one."""
    return _EVENT_ADAPTER.validate_python(record)


# --- JSON Schemas --------------------------------------------------------------------------------


@functools.cache
def _state_schema_text() -> str:
    schema = StateFrame.model_json_schema(mode="serialization")
    schema = {"$schema": JSON_SCHEMA_DIALECT, **schema, "title": "roboship.StateFrame"}
    return json.dumps(schema)


@functools.cache
def _event_schema_text() -> str:
    schema = _EVENT_ADAPTER.json_schema(mode="serialization")
    schema = {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": "roboship.Event",
        "description": "One of the loop's events, discriminated on ``type``.",
        **schema,
    }
    return json.dumps(schema)


def state_schema() -> dict[str, Any]:
    """JSON Schema (2020-12) of :class:`StateFrame` (a fresh copy)."""
    schema: dict[str, Any] = json.loads(_state_schema_text())
    return schema


def event_schema() -> dict[str, Any]:
    """JSON Schema (2020-12) of :data:`Event` (a fresh copy)."""
    schema: dict[str, Any] = json.loads(_event_schema_text())
    return schema
