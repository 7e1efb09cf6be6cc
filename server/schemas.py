"""Wire messages of the REST API and the WebSocket, as pydantic models."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictInt,
    ValidationInfo,
    field_validator,
    model_validator,
)

from hardware.servos import N_SERVOS
from hardware.sim import FAULT_TEMPERATURE_RANGE_C, FAULT_VOLTAGE_RANGE_V
from server.wire import PlanSummary

Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SetpointRequest(_Strict):
    """``POST /api/setpoint``: either ``wall`` + ``u_m``/``v_m`` or ``p_world_m`` (+ ``normal``)."""

    wall: Annotated[str, Field(min_length=1, max_length=64)] | None = None
    u_m: Finite | None = None
    v_m: Finite | None = None
    p_world_m: Vec3 | None = None
    normal: Vec3 | None = None
    standoff_m: Annotated[float, Field(ge=0.0, le=0.05, allow_inf_nan=False)] = 0.01
    proposal_id: Annotated[int, Field(ge=1)] | None = Field(
        default=None,
        description="Confirming a 3D-view proposal: refused (409) unless it is still the "
        "latest one and this setpoint is its point",
    )

    @model_validator(mode="after")
    def _one_form(self) -> SetpointRequest:
        by_wall = self.wall is not None
        by_point = self.p_world_m is not None
        if by_wall == by_point:
            raise ValueError("give either wall with u_m and v_m, or p_world_m (and normal)")
        if by_wall and (self.u_m is None or self.v_m is None):
            raise ValueError("a wall setpoint needs u_m and v_m")
        if by_point and (self.u_m is not None or self.v_m is not None):
            raise ValueError("u_m and v_m belong to a wall setpoint, not to p_world_m")
        return self


class SetpointAccepted(BaseModel):
    """``202``: the setpoint is valid and reachable and goes to the loop."""

    id: str
    wall: str
    u_m: float
    v_m: float
    p_world_m: list[float]
    normal_world: list[float]
    plan: PlanSummary | None = Field(
        default=None, description="The global plan it will follow (null: planner off)"
    )


class PlanAnswer(BaseModel):
    """``GET /api/plan``: how the arm would reach a wall point from where it is now."""

    wall: str
    u_m: float
    v_m: float
    p_world_m: list[float] = Field(description="The wall point, tank frame [m]")
    normal_world: list[float] = Field(description="Inward wall normal, tank frame")
    q_start_rad: list[float] = Field(description="The measured pose planned from [rad]")
    plan: PlanSummary
    tool_path_world_m: list[list[float]] = Field(
        description="The tool point along the transit and the last leg, tank frame [m]"
    )


class ValidationProblem(BaseModel):
    """One problem of a request that failed validation (FastAPI's record, made safe)."""

    type: str = Field(description="e.g. ``json_invalid``, ``finite_number``, ``missing``")
    loc: list[str | int] = Field(description='where: ``["body", "u_m"]``, ``["path", "servo"]``')
    msg: str
    input: Any = Field(default=None, description="the value, only when it is finite JSON")
    ctx: dict[str, Any] | None = None


class Problem(BaseModel):
    """An error (RFC 9457 problem details, ``application/problem+json``): what is wrong
    and how to fix it. Extension members: ``field``, ``extra``, ``errors``."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(
        default="about:blank",
        description="a URI naming the kind of problem (``tag:roboship.console,2025:…``)",
    )
    title: str = Field(description="the kind of problem in words")
    status: int = Field(description="the HTTP status")
    detail: str = Field(description="what is wrong here and what to do, in one sentence")
    instance: str | None = Field(default=None, description="the path that answered")
    field: str = Field(default="", description="the request field at fault, if one")
    extra: dict[str, Any] = Field(default_factory=dict, description="further facts")
    errors: list[ValidationProblem] | None = Field(
        default=None, description="422 of validation only: each problem with its location"
    )


class StopRequest(_Strict):
    """``POST /api/stop`` and ``/api/estop``."""

    reason: Annotated[str, Field(max_length=200)] = "operator"


class Accepted(BaseModel):
    """``202`` for commands that the loop takes at its next tick."""

    accepted: bool = True
    command: str


class StageGainsModel(_Strict):
    """One stage's gains (isotropic springs)."""

    k_t_n_m: Annotated[float, Field(ge=0.0, le=5000.0, allow_inf_nan=False)]
    k_o_nm_rad: Annotated[float, Field(ge=0.0, le=100.0, allow_inf_nan=False)]
    damping_nm_s_rad: Annotated[list[Finite], Field(min_length=6, max_length=6)]
    integral: Annotated[list[Finite], Field(min_length=6, max_length=6)]

    @field_validator("damping_nm_s_rad", "integral")
    @classmethod
    def _non_negative(cls, values: list[float]) -> list[float]:
        if any(v < 0 or v > 1000 or not math.isfinite(v) for v in values):
            raise ValueError("gains must be finite, between 0 and 1000")
        return values


class GainsModel(_Strict):
    """``GET``/``PUT /api/gains``."""

    mode: Literal["seed", "improved"]
    free: StageGainsModel
    compliant: StageGainsModel
    integral_enabled: bool = True
    gravity_compensation: bool = True
    torque_limit_nm: Annotated[list[Finite], Field(min_length=6, max_length=6)]

    @field_validator("torque_limit_nm")
    @classmethod
    def _limits(cls, values: list[float]) -> list[float]:
        caps = [7.45, 14.9, 7.45, 7.45, 7.45, 2.5]
        for v, cap in zip(values, caps, strict=True):
            if not 0 < v <= cap:
                raise ValueError(f"torque limits must be in (0, servo capacity {caps}] N·m")
        return values


class MissionPointModel(_Strict):
    """One inspection point of a mission."""

    wall: Annotated[str, Field(min_length=1, max_length=64)]
    u_m: Finite
    v_m: Finite
    dwell_s: Annotated[float, Field(ge=0.0, le=600.0, allow_inf_nan=False)] = 5.0


class MissionRequest(_Strict):
    """``POST /api/missions``: visited in order: reach, latch, dwell, release, next."""

    name: Annotated[str, Field(min_length=1, max_length=200)] = "inspection"
    points: Annotated[list[MissionPointModel], Field(min_length=1, max_length=200)]


#: ``POST /api/sim/fault`` ``overheat`` with ``value`` 0 (or left out) heats to this [°C].
DEFAULT_OVERHEAT_C = 85.0


class FaultRequest(_Strict):
    """``POST /api/sim/fault`` (simulator only).

    ``servo`` is a bus index (0 = J1, 1 = J2 master, 2 = J2 slave, … 6 = J6), a JSON
    integer: ``1.0``, ``-0.0`` or ``true`` are refused rather than taken for an index.
    ``value`` is bounded to what the hardware can physically see (the ranges of
    :mod:`hardware.sim`): ``overheat`` a temperature in [−20, 120] °C (0 or left out:
    85 °C), ``voltage`` a supply voltage in [0, 25.5] V; ``overload`` takes none.
    """

    kind: Literal["overload", "overheat", "voltage"]
    servo: Annotated[StrictInt, Field(ge=0, le=N_SERVOS - 1)] = 0
    value: Finite = 0.0

    @field_validator("value")
    @classmethod
    def _physical(cls, value: float, info: ValidationInfo) -> float:
        kind = info.data.get("kind")  # validated first (field order); absent if it failed
        if kind == "overload" and value != 0.0:
            raise ValueError("not used for an overload: leave it out")
        if kind == "overheat" and value != 0.0:
            lo, hi = FAULT_TEMPERATURE_RANGE_C
            if not lo <= value <= hi:
                raise ValueError(
                    f"an overheat temperature must be in [{lo:g}, {hi:g}] °C "
                    f"(0 or left out: {DEFAULT_OVERHEAT_C:g} °C), got {value:g}"
                )
        if kind == "voltage":
            lo, hi = FAULT_VOLTAGE_RANGE_V
            if not lo <= value <= hi:
                raise ValueError(
                    f"a supply voltage must be in [{lo:g}, {hi:g}] V "
                    f"(a 12 V MX-106 supply), got {value:g}"
                )
        return value


class LeaseInfo(BaseModel):
    """The control lease."""

    lease_id: str | None
    holder: str | None
    expires_in_s: float | None
    fresh: bool


class LeaseRequest(_Strict):
    """``POST /api/lease``: who asks (shown to the others)."""

    holder: Annotated[str, Field(min_length=1, max_length=80)] = "operator"


class ProposalModel(BaseModel):
    """A wall point picked in the 3D view, waiting for the operator's confirmation."""

    id: int
    wall: str
    u_m: float
    v_m: float
    p_world_m: list[float]
    normal_world: list[float]
    reachable: bool | None = Field(description="null while the check runs")
    detail: str


class HealthRecorder(BaseModel):
    """The recorder in ``GET /api/health`` (``state`` ``off`` when recording is off)."""

    state: str = Field(description="recording, failed, stopped, not started or off")
    file: str | None = None
    error: str | None = None
    failed_for_s: float | None = None
    restarts: int = 0
    written: int = 0
    dropped: int = 0


class RecordingInfoModel(BaseModel):
    """One recording in ``GET /api/recordings``."""

    name: str = Field(description="File name (run-<UTC>.mcap or alarm-<id>-<UTC>.mcap)")
    kind: Literal["run", "alarm"] = Field(description="A run file or an alarm dump")
    size_bytes: int = Field(description="File size [bytes]")
    start_unix_s: float | None = Field(description="First message (UNIX time) [s]")
    duration_s: float | None = Field(description="Span of its messages [s]")
    messages: int | None = Field(description="Messages (null: the live file, not counted)")
    complete: bool = Field(description="Closed cleanly (false: crashed, or being written)")
    live: bool = Field(description="Being written now")
    alarm_id: str | None = Field(default=None, description="The alarm of a dump")
    alarm_message: str | None = Field(default=None, description="What the alarm said")


class RecordingReport(BaseModel):
    """``POST /api/recordings/{name}/report``: the report's figures of a recording."""

    name: str
    figures: list[str] = Field(description="URLs of the PNG figures, in figure order")
    notes: list[str] = Field(description="Why figures were skipped or drawn incomplete")
    snapshots: int = Field(description="/state snapshots read")
    complete: bool = Field(description="The recording was closed cleanly")


class Health(BaseModel):
    """``GET /api/health``."""

    status: Literal["ok", "degraded"]
    loop_state: str
    recorder: HealthRecorder
    backend: str
    cycles: int
    loop_realtime: str = Field(description="what the OS granted the loop thread")
    uptime_s: float


class WallOpening(BaseModel):
    """An opening (manhole, lightening hole) in a wall, in the wall's (u, v) [m]."""

    name: str
    u_m: list[float]
    v_m: list[float]


class WallInfo(BaseModel):
    """A wall with its (u, v) frame in the tank frame and its extent [m]."""

    name: str
    origin_m: list[float]
    u_axis: list[float]
    v_axis: list[float]
    normal: list[float]
    size_m: list[float]
    openings: list[WallOpening]


class RailInfo(BaseModel):
    """The rail the carriage runs on [m]."""

    start_m: list[float]
    end_m: list[float]
    radius_m: float


class PipeInfo(BaseModel):
    """A pipe run through the compartment [m]."""

    name: str
    start_m: list[float]
    end_m: list[float]
    radius_m: float


class BodyInfo(BaseModel):
    """The robot body on the carriage, as a box [m]."""

    center_m: list[float]
    half_extents_m: list[float]


class ArmBaseInfo(BaseModel):
    """The arm base's placement in the tank frame."""

    position_m: list[float]
    rotation: list[list[float]]


class TankInfo(BaseModel):
    """``GET /api/tank``: what a planner needs to address wall points."""

    name: str
    frame: str
    walls: list[WallInfo]
    rail: RailInfo
    pipes: list[PipeInfo]
    robot_body: BodyInfo
    arm_base: ArmBaseInfo
    carriage_m: float | None = Field(
        description="the carriage on the rail [m]; null: the tank file's"
    )


class JointInfo(BaseModel):
    """A joint of the arm: its range and the controller's torque limit."""

    name: str = Field(description="Joint label (``J1`` .. ``J6``)")
    q_min_rad: float = Field(description="Lower joint limit [rad]")
    q_max_rad: float = Field(description="Upper joint limit [rad]")
    torque_limit_nm: float = Field(
        description="Largest torque the controller commands on this joint now (gains) [N·m]"
    )
    servos: list[str] = Field(description="The servos that drive it, bus order")


class ServoInfo(BaseModel):
    """A servo on the bus: which joint it drives and what it can give."""

    name: str = Field(description="Servo label (``J2 master``)")
    joint: str = Field(description="The joint it drives")
    model: str = Field(description="Servo model (``MX-106``)")
    stall_torque_nm: float = Field(
        description="Stall torque at the nominal voltage [N·m]: the scale of the frame's "
        "``servos[].load`` and ``servos[].torque_limit`` fractions"
    )


class ArmInfo(BaseModel):
    """``GET /api/arm``: the joints' ranges and the servos, for the page's joint panel."""

    joints: list[JointInfo]
    servos: list[ServoInfo]
    limit_zone_rad: float = Field(
        description="Width of the band inside each joint limit the page marks [rad]: "
        "the goal selection's joint-limit zone (a goal there pays, the planner avoids it)"
    )
    at_limit_rad: float = Field(
        description="A joint this close to a limit is at it (the stall verdict's tolerance) [rad]"
    )


class AlarmRecord(BaseModel):
    """An alarm (latched) or an alarm event (history: ``type`` ``alarm`` and its time)."""

    model_config = ConfigDict(extra="allow")

    id: int
    kind: str
    severity: str
    source: str
    message: str
    active: bool
    acknowledged: bool


class AlarmsInfo(BaseModel):
    """``GET /api/alarms``: latched alarms and the recent history, newest first."""

    latched: list[AlarmRecord]
    history: list[AlarmRecord]


class MissionPointInfo(BaseModel):
    """One point of a stored mission."""

    wall: str
    u_m: float
    v_m: float
    dwell_s: float


class PointResultInfo(BaseModel):
    """What happened at one point (times ISO 8601, UTC)."""

    state: str
    reached: bool
    time_to_margin_s: float | None
    residual_m: float | None
    orientation_error_deg: float | None
    latch_offset_m: float | None
    within_small_stroke: bool | None
    alarms: list[Any]
    started_at: str | None
    finished_at: str | None
    detail: str


class MissionInfo(BaseModel):
    """A mission as stored, with one result per point."""

    id: str
    name: str
    state: str
    created_at: str
    updated_at: str
    current_index: int
    points: list[MissionPointInfo]
    results: list[PointResultInfo]


class SceneInfo(BaseModel):
    """``GET /api/scene``: where the 3D view is, and its latest proposal."""

    viser_url: str | None
    proposal: ProposalModel | None


class InspectionRecordInfo(BaseModel):
    """``GET /api/missions/{id}/inspections``: one point's inspection record
    (:class:`server.inspection.InspectionRecord`; tank frame, SI units, radians)."""

    version: int
    index: int
    wall: str
    u_m: float
    v_m: float
    p_world_m: list[float] | None = Field(description="the wall point, tank frame [m]")
    normal_world: list[float] | None = Field(description="the wall's inward normal there")
    carriage_m: float | None = Field(description="carriage position along the rail [m]")
    result: Literal["latched", "refused", "stalled", "faulted"]
    verdict: str = Field(description="the mission runner's verdict: reached, stalled, failed")
    detail: str
    q_rad: list[float] | None = Field(description="joint angles J1..J6 at q_at [rad]")
    q_at: Literal["latch", "verdict"]
    p_tool_world_m: list[float] | None = Field(description="the tool point at q_at [m]")
    residual_m: float | None = Field(description="position error when the magnet latched [m]")
    orientation_error_deg: float | None
    final_error_m: float | None = Field(description="position error at the verdict [m]")
    latch_offset_m: float | None
    within_small_stroke: bool | None
    time_to_margin_s: float | None
    time_to_latch_s: float | None
    duration_s: float
    stage_s: dict[str, float] = Field(
        description="time per stage bucket [s]: planning, transit, approach, integrate, "
        "compliant, dwell, hold"
    )
    alarms: list[str]
    t_start_s: float
    t_end_s: float
    started_at: str | None
    finished_at: str | None


class CarriageRequest(_Strict):
    """``POST /api/carriage`` (move it) and ``POST /api/carriage/confirm`` (a manual
    carriage stands here): a position along the rail."""

    position_m: Finite = Field(description="carriage position along the rail from its start [m]")


class CarriageAccepted(BaseModel):
    """``202``: the loop moves the carriage (once it stands, the arm is re-mounted there)."""

    accepted: bool = True
    command: str
    from_m: float = Field(description="where the carriage stands now [m]")
    position_m: float = Field(description="where it goes [m]")
    estimated_s: float | None = Field(
        description="the move's estimated duration [s] (null: a manual carriage)"
    )


class StandAnswer(BaseModel):
    """``GET /api/carriage/stand``: where the carriage must stand to reach a wall point."""

    wall: str
    u_m: float
    v_m: float
    carriage_m: float | None = Field(
        description="the stop nearest the current one with a collision-free plan [m] "
        "(null: none along the travel)"
    )
    here_m: float = Field(description="where the carriage stands now [m]")
    tried_m: list[float] = Field(description="the stops tried, in order [m]")
    reason: str = Field(description="why no stop reaches it (empty when one does)")


class StopInfo(BaseModel):
    """One carriage stop of a mission's plan."""

    carriage_m: float = Field(description="where the carriage stands [m along the rail]")
    points: list[int] = Field(description="the points visited there, in order (indices)")
    estimated_s: float = Field(description="the points' estimated time there [s]")


class RefusedPointInfo(BaseModel):
    """A point no carriage stop reaches."""

    index: int
    reason: str


class MissionPlanInfo(BaseModel):
    """A mission's points by carriage stop (fewest moves, then shortest travel), shown
    before it starts; with ``progress`` while it runs."""

    start_m: float = Field(description="where the carriage stood when it was planned [m]")
    stops: list[StopInfo] = Field(description="the stops in visiting order")
    moves: int = Field(description="carriage moves")
    travel_m: float = Field(description="carriage travel [m]")
    estimated_s: float = Field(
        description="estimated mission time [s]: each point's planned transit and approach "
        "from the rest pose, its latch, dwell and release, and each move (park, travel at "
        "the simulated carriage's speed, unpark)"
    )
    refused: list[RefusedPointInfo] = Field(description="points no stop reaches (not visited)")
    progress: dict[str, Any] | None = Field(
        default=None,
        description="while it runs: ``phase`` (``park``/``move`` between stops, else the "
        "point's), ``point`` (index), ``carriage_target_m``, ``moves``, ``travel_m``",
    )
