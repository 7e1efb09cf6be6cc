"""Missions: create and cancel (token and lease), list and read (open)."""

from __future__ import annotations

from fastapi import APIRouter, status

from controller.errors import InvalidTargetError
from controller.stand import StopPlan
from controller.target import wall_target
from server.console import Authorized, Console, ConsoleDep, Controlling
from server.errors import ApiProblem
from server.loop import ClearTarget
from server.mission_stops import plan_info
from server.missions import MissionNotFoundError, MissionPoint
from server.routes._common import LEASE, OPEN, TOKEN, problems
from server.schemas import MissionInfo, MissionPlanInfo, MissionRequest

router = APIRouter(tags=["missions"])


@router.post(
    "/missions", status_code=status.HTTP_201_CREATED, response_model=MissionInfo, responses=LEASE
)
def create_mission(body: MissionRequest, console: Controlling) -> MissionInfo:
    """Create a mission and queue it: each point is reached, latched, dwelt on, released.
    Every point is validated first (a bad one rejects the whole mission, naming it): on a
    wall, reachable, and with the planner a collision-free goal branch with a clear last
    leg (the path to it depends on the point before, so it is planned when its turn
    comes; a point with no path then fails alone and the mission goes on)."""
    if console.loop.mount is not None:
        # With a carriage: the points by stop (a point no stop reaches is refused, naming
        # it), the plan kept for the runner and for GET /api/missions/{id}/plan.
        stop_plan = _stop_plan(console, body)
        bad = [(i, r) for i, r in enumerate(stop_plan.reasons) if stop_plan.stop_of[i] is None]
        if bad:
            i, reason = bad[0]
            p = body.points[i]
            raise ApiProblem(
                status.HTTP_422_UNPROCESSABLE_CONTENT,
                f"point {i} ({p.wall}, {p.u_m}, {p.v_m}): no carriage stop along the rail "
                f"reaches it ({reason})",
                kind="unreachable-target",
                field=f"points.{i}",
            )
        mission = console.store.create(
            body.name,
            [
                MissionPoint(wall=p.wall, u_m=p.u_m, v_m=p.v_m, dwell_s=p.dwell_s)
                for p in body.points
            ],
        )
        console.stop_plans[mission.id] = stop_plan
        console.enqueue_mission(mission.id)
        return MissionInfo.model_validate(mission.to_dict())
    data = console.arm.create_data()
    obstacles = console.obstacles if console.planner is None else None
    for i, p in enumerate(body.points):
        try:
            target = wall_target(
                console.tank, console.arm, data, p.wall, p.u_m, p.v_m, obstacles=obstacles
            )
            if console.planner is not None:
                console.planner.goals_waiting(target)
        except Exception as exc:
            raise ApiProblem(
                status.HTTP_422_UNPROCESSABLE_CONTENT,
                f"point {i} ({p.wall}, {p.u_m}, {p.v_m}): {exc}",
                kind="invalid-target",
                field=f"points.{i}",
            ) from None
    mission = console.store.create(
        body.name,
        [MissionPoint(wall=p.wall, u_m=p.u_m, v_m=p.v_m, dwell_s=p.dwell_s) for p in body.points],
    )
    # This route runs on a pool thread: the queue is the event loop's (thread-safe hand-off).
    console.enqueue_mission(mission.id)
    return MissionInfo.model_validate(mission.to_dict())


def _stop_plan(console: Console, body: MissionRequest) -> StopPlan:
    """The points by carriage stop, after every point is checked on its wall: a point off
    its wall (or in an opening) is refused at once, naming it, not after seconds of
    searching stops for the points before it."""
    for i, p in enumerate(body.points):
        try:
            console.tank.point_on_wall(p.wall, p.u_m, p.v_m)
        except InvalidTargetError as exc:
            raise ApiProblem(
                status.HTTP_422_UNPROCESSABLE_CONTENT,
                f"point {i} ({p.wall}, {p.u_m}, {p.v_m}): {exc}",
                kind="invalid-target",
                field=f"points.{i}",
            ) from None
    return console.plan_stops([(p.wall, p.u_m, p.v_m) for p in body.points])


@router.post("/missions/plan", response_model=MissionPlanInfo, responses={**TOKEN, **problems(409)})
def plan_mission(body: MissionRequest, console: Authorized) -> MissionPlanInfo:
    """The mission's points by carriage stop, from where the carriage stands: the stops in
    visiting order (fewest moves, then shortest travel), the points at each, the moves,
    the travel and the estimated time; nothing is stored and nothing moves (409 without a
    carriage)."""
    if console.loop.mount is None:
        raise ApiProblem(status.HTTP_409_CONFLICT, "this console has no carriage", kind="carriage")
    plan = _stop_plan(console, body)
    return MissionPlanInfo.model_validate(plan_info(plan, [p.dwell_s for p in body.points]))


@router.get(
    "/missions/{mission_id}/plan",
    response_model=MissionPlanInfo,
    responses={**OPEN, **problems(404)},
)
def get_mission_plan(mission_id: str, console: ConsoleDep) -> MissionPlanInfo:
    """A mission's plan by carriage stop as made at its creation, and its progress while it
    runs (the current stop, phase and point; moves and travel so far)."""
    plan = console.stop_plans.get(mission_id)
    mission = console.store.get(mission_id)
    if plan is None or mission is None:
        raise ApiProblem(status.HTTP_404_NOT_FOUND, f"no stop plan for mission {mission_id}")
    progress = console.mission_progress.get(mission_id)
    return MissionPlanInfo.model_validate(
        plan_info(plan, [p.dwell_s for p in mission.points], progress=progress)
    )


@router.get("/missions", response_model=list[MissionInfo], responses=OPEN)
def list_missions(console: ConsoleDep) -> list[MissionInfo]:
    """Missions, newest first."""
    return [MissionInfo.model_validate(m.to_dict()) for m in console.store.list()]


@router.get(
    "/missions/{mission_id}", response_model=MissionInfo, responses={**OPEN, **problems(404)}
)
def get_mission(mission_id: str, console: ConsoleDep) -> MissionInfo:
    """One mission with its per-point results."""
    mission = console.store.get(mission_id)
    if mission is None:
        raise ApiProblem(status.HTTP_404_NOT_FOUND, f"no mission {mission_id}")
    return MissionInfo.model_validate(mission.to_dict())


@router.post(
    "/missions/{mission_id}/cancel",
    response_model=MissionInfo,
    responses={**LEASE, **problems(404)},
)
def cancel_mission(mission_id: str, console: Controlling) -> MissionInfo:
    """Cancel a pending or running mission (the arm holds where it is)."""
    try:
        mission = console.store.cancel(mission_id)
    except MissionNotFoundError:
        raise ApiProblem(status.HTTP_404_NOT_FOUND, f"no mission {mission_id}") from None
    except ValueError as exc:
        raise ApiProblem(status.HTTP_409_CONFLICT, str(exc)) from None
    console.cancelled.add(mission_id)
    console.loop.submit(ClearTarget())
    return MissionInfo.model_validate(mission.to_dict())
