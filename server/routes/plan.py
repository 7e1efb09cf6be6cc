"""``GET /api/plan``: how the arm would reach a wall point from where it is now, without
moving it (the mission planner's and the 3D view's preview). Token; no lease."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status

from controller.target import wall_target
from server.console import Authorized
from server.errors import ApiProblem
from server.routes._common import TOKEN, as_list, measured_q, problems
from server.schemas import PlanAnswer
from server.wire import PlanSummary

router = APIRouter(tags=["plan"])


@router.get("/plan", response_model=PlanAnswer, responses={**TOKEN, **problems(409, 503)})
def get_plan(
    console: Authorized,
    wall: Annotated[str, Query(min_length=1, max_length=64, description="Wall name")],
    u_m: Annotated[float, Query(allow_inf_nan=False, description="u on the wall [m]")],
    v_m: Annotated[float, Query(allow_inf_nan=False, description="v on the wall [m]")],
    standoff_m: Annotated[
        float, Query(ge=0.0, le=0.05, allow_inf_nan=False, description="Standoff [m]")
    ] = 0.01,
) -> PlanAnswer:
    """Plan from the measured pose to a wall point: the goal configuration (its IK
    branch), the path, the smallest clearance and the estimated time. Nothing moves.

    422 with the reason when the point is not valid (NaN, off the wall, in a manhole) or
    has no collision-free goal branch or path; 409 when the console runs without the
    planner."""
    if console.planner is None:
        raise ApiProblem(
            status.HTTP_409_CONFLICT,
            "this console runs without the global planner (settings: planner = false, or "
            "seed mode); start it with the planner to preview paths",
            kind="refused",
        )
    q = measured_q(console)
    target = wall_target(
        console.tank, console.arm, console.arm.create_data(), wall, u_m, v_m, standoff_m=standoff_m
    )
    planned = console.planner.plan_waiting(target, q)
    plan = planned.plan
    assert plan is not None
    return PlanAnswer(
        wall=planned.wall,
        u_m=planned.u_m,
        v_m=planned.v_m,
        p_world_m=as_list(planned.p_wall_world_m),
        normal_world=as_list(planned.normal_world),
        q_start_rad=as_list(q),
        plan=PlanSummary(**plan.summary()),  # type: ignore[arg-type]
        tool_path_world_m=[as_list(p) for p in plan.tool_path_world_m],
    )
