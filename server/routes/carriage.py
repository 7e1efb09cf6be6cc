"""The carriage: move it along the rail (token and lease; only with the arm parked and
the magnet off), confirm where a manual carriage stands, park the arm for a move, and
where to stand for a wall point."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status

from controller.errors import InvalidTargetError
from hardware.carriage import SIM_CARRIAGE_SPEED_M_S
from server.console import Console, ConsoleDep, Controlling
from server.errors import ApiProblem
from server.loop import ConfirmCarriage, LoopState, MoveCarriage, Park
from server.routes._common import LEASE, OPEN
from server.schemas import Accepted, CarriageAccepted, CarriageRequest, StandAnswer

router = APIRouter(tags=["carriage"])


def _carriage(console: Console) -> dict[str, object]:
    snap = console.loop.latest()
    if snap is None or snap.carriage is None:
        raise ApiProblem(
            status.HTTP_409_CONFLICT, "this console has no carriage drive", kind="carriage"
        )
    return snap.carriage


@router.post(
    "/carriage",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=CarriageAccepted,
    responses=LEASE,
)
def move_carriage(body: CarriageRequest, console: Controlling) -> CarriageAccepted:
    """Move the carriage to ``position_m`` along the rail. 409 unless the arm is parked
    (``POST /api/park``, or after an e-stop's park) with the magnet off and the carriage
    stands; 422 off the travel. The loop checks again when the command arrives (a
    ``rejected`` event then). Once it stands, the model, the obstacles, the planner and
    the 3D view are re-mounted there (``carriage_m`` in the state)."""
    info = _carriage(console)
    try:
        console.tank.T_world_base(body.position_m)
    except InvalidTargetError as exc:
        raise ApiProblem(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            str(exc),
            kind="invalid-request",
            field="position_m",
        ) from None
    if info["moving"]:
        raise ApiProblem(
            status.HTTP_409_CONFLICT, "the carriage is already moving", kind="carriage"
        )
    if not info["parked"]:
        raise ApiProblem(
            status.HTTP_409_CONFLICT,
            "the carriage moves only with the arm parked and the magnet off: release the "
            "latch and park the arm first (POST /api/park)",
            kind="carriage",
        )
    here = float(info["position_m"])  # type: ignore[arg-type]
    console.loop.submit(MoveCarriage(position_m=body.position_m))
    estimated = (
        abs(body.position_m - here) / SIM_CARRIAGE_SPEED_M_S if info["drive"] == "sim" else None
    )
    return CarriageAccepted(
        command="carriage",
        from_m=here,
        position_m=body.position_m,
        estimated_s=None if estimated is None else round(estimated, 2),
    )


@router.post(
    "/carriage/confirm",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=Accepted,
    responses=LEASE,
)
def confirm_carriage(body: CarriageRequest, console: Controlling) -> Accepted:
    """A manual carriage stands at ``position_m``: the operator confirms it (409 when no
    move waits for a confirmation)."""
    info = _carriage(console)
    if not info["awaiting"]:
        raise ApiProblem(status.HTTP_409_CONFLICT, "no carriage move to confirm", kind="carriage")
    console.loop.submit(ConfirmCarriage(position_m=body.position_m))
    return Accepted(command="carriage confirm")


@router.post(
    "/park", status_code=status.HTTP_202_ACCEPTED, response_model=Accepted, responses=LEASE
)
def park(console: Controlling) -> Accepted:
    """Drop the setpoint and walk the arm to its rest pose (along the last plan's checked
    path), then hold it there: what a carriage move needs. 409 while latched (release
    first) or stopped (resume first)."""
    snap = console.loop.latest()
    if snap is not None and snap.state is not LoopState.RUNNING:
        raise ApiProblem(
            status.HTTP_409_CONFLICT,
            f"the loop is {snap.state.value} ({snap.reason}); resume first",
            kind="loop-not-running",
        )
    if snap is not None and snap.magnet_on:
        raise ApiProblem(
            status.HTTP_409_CONFLICT, "latched on the wall: release the latch first", kind="refused"
        )
    console.loop.submit(Park())
    return Accepted(command="park")


@router.get("/carriage/stand", response_model=StandAnswer, responses=OPEN)
def where_to_stand(
    console: ConsoleDep,
    wall: Annotated[str, Query(min_length=1, max_length=64)],
    u_m: Annotated[float, Query(allow_inf_nan=False)],
    v_m: Annotated[float, Query(allow_inf_nan=False)],
) -> StandAnswer:
    """Where the carriage must stand to reach (wall, u, v) with a collision-free plan from
    the rest pose: the stop nearest the current one (nothing moves)."""
    here = console.mount().carriage_m
    stand = console.where_to_stand(wall, u_m, v_m)
    return StandAnswer(
        wall=wall,
        u_m=u_m,
        v_m=v_m,
        carriage_m=stand.carriage_m,
        here_m=here,
        tried_m=list(stand.tried_m),
        reason=stand.reason,
    )
