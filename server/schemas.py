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


class Problem(BaseModel):
    """An error: what is wrong and how to fix it."""

    detail: str
    field: str = ""
    extra: dict[str, Any] = Field(default_factory=dict)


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


class SceneInfo(BaseModel):
    """``GET /api/scene``: where the 3D view is, and its latest proposal."""

    viser_url: str | None
    proposal: ProposalModel | None
