"""Setpoints: send one (validated, reachable) to the loop, or drop it. Token and lease."""

from __future__ import annotations

from fastapi import APIRouter, status

from controller.errors import UnreachableTargetError
from controller.stand import refusal_with_stand
from controller.target import point_target, wall_target
from server.console import Console, Controlling
from server.errors import ApiProblem
from server.loop import ClearTarget, LoopState, SetTarget
from server.routes._common import LEASE, as_list, measured_q, refuse_if_blocked
from server.schemas import Accepted, SetpointAccepted, SetpointRequest
from server.wire import PlanSummary

router = APIRouter(tags=["setpoint"])


@router.post(
    "/setpoint",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=SetpointAccepted,
    responses=LEASE,
)
def post_setpoint(body: SetpointRequest, console: Controlling) -> SetpointAccepted:
    """Validate (on a wall, in the tank, reachable), plan (with the planner on: a goal
    branch and a collision-free path from the measured pose) and send a setpoint to the
    loop.

    422 with ``field`` naming what is wrong (``u_m``, ``wall``, ``target`` for out of
    reach or no collision-free path, with the residual in ``extra``); 409 while the loop
    is stopped, a servo cannot hold the arm, or a confirmed proposal is no longer the
    latest."""
    snap = console.loop.latest()
    if snap is not None and snap.state is not LoopState.RUNNING:
        raise ApiProblem(
            status.HTTP_409_CONFLICT,
            f"the loop is {snap.state.value} ({snap.reason}); resume first",
            kind="loop-not-running",
        )
    refuse_if_blocked(console, "no setpoint")
    if body.proposal_id is not None:
        _check_proposal(console, body)
    mount = console.mount()  # the arm as it is mounted at this carriage stop
    data = mount.arm.create_data()
    # With the planner, the goal branches and the path decide what is collision-free (every
    # IK branch, not the few poses the target check tries); without it, the target check.
    obstacles = mount.obstacles if console.planner is None else None
    try:
        if body.wall is not None:
            assert body.u_m is not None and body.v_m is not None
            target = wall_target(
                console.tank,
                mount.arm,
                data,
                body.wall,
                body.u_m,
                body.v_m,
                standoff_m=body.standoff_m,
                obstacles=obstacles,
            )
        else:
            assert body.p_world_m is not None
            target = point_target(
                console.tank,
                mount.arm,
                data,
                body.p_world_m,
                body.normal,
                standoff_m=body.standoff_m,
                obstacles=obstacles,
            )
        if console.planner is not None:
            # Proved feasible before anything moves: a goal branch and a collision-free
            # path from the measured pose, or 422 with the reason (on the planner's thread).
            target = console.planner.plan_waiting(target, measured_q(console))
    except UnreachableTargetError as exc:
        raise _with_stand(console, body, exc, mount.carriage_m) from None
    sp = console.next_setpoint_id()
    console.loop.submit(SetTarget(target=target, setpoint_id=sp, carriage_m=mount.carriage_m))
    return SetpointAccepted(
        id=sp,
        wall=target.wall,
        u_m=target.u_m,
        v_m=target.v_m,
        p_world_m=as_list(target.p_wall_world_m),
        normal_world=as_list(target.normal_world),
        plan=None if target.plan is None else PlanSummary(**target.plan.summary()),  # type: ignore[arg-type]
    )


def _with_stand(
    console: Console, body: SetpointRequest, exc: UnreachableTargetError, here_m: float
) -> UnreachableTargetError:
    """The refusal at this stop, naming the nearest carriage stop that reaches the wall
    point ("reachable from carriage 1.65 m"), if the console has a carriage."""
    if body.wall is None or body.u_m is None or body.v_m is None or console.loop.mount is None:
        return exc
    stand = console.where_to_stand(body.wall, body.u_m, body.v_m)
    return UnreachableTargetError(
        refusal_with_stand(exc.reason, stand, here_m),
        residual_m=exc.residual_m,
        residual_rad=exc.residual_rad,
    )


def _check_proposal(console: Console, body: SetpointRequest) -> None:
    """A confirmation is for the proposal the operator saw: still the latest, same point."""
    latest = console.scene.proposals.latest() if console.scene is not None else None
    if latest is None or latest.id != body.proposal_id:
        now = "none" if latest is None else f"#{latest.id}"
        raise ApiProblem(
            status.HTTP_409_CONFLICT,
            f"proposal #{body.proposal_id} is no longer the latest (now {now}); check the "
            "new one and confirm again",
            kind="stale-proposal",
            field="proposal_id",
        )
    same = (
        body.wall == latest.wall
        and body.u_m is not None
        and body.v_m is not None
        and abs(body.u_m - latest.u_m) < 1e-3  # GET /api/scene gives them to 0.1 mm
        and abs(body.v_m - latest.v_m) < 1e-3
    )
    if not same:
        raise ApiProblem(
            status.HTTP_409_CONFLICT,
            f"this setpoint is not the point of proposal #{latest.id} "
            f"({latest.wall}, {latest.u_m:.3f}, {latest.v_m:.3f})",
            kind="stale-proposal",
            field="proposal_id",
        )


@router.delete(
    "/setpoint", status_code=status.HTTP_202_ACCEPTED, response_model=Accepted, responses=LEASE
)
def delete_setpoint(console: Controlling) -> Accepted:
    """Drop the setpoint and hold the pose."""
    console.loop.submit(ClearTarget())
    return Accepted(command="clear setpoint")
