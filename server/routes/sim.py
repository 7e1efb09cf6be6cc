"""Simulator only: fault injection (token and lease)."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.console import Controlling
from server.errors import ApiProblem
from server.loop import InjectFault
from server.routes._common import LEASE
from server.schemas import Accepted, FaultRequest

router = APIRouter(tags=["sim"])


@router.post(
    "/sim/fault", status_code=status.HTTP_202_ACCEPTED, response_model=Accepted, responses=LEASE
)
def sim_fault(body: FaultRequest, console: Controlling) -> Accepted:
    """Simulator only: inject a servo fault (overload, overheat) or a supply voltage."""
    if console.settings.backend != "sim":
        raise ApiProblem(
            status.HTTP_409_CONFLICT,
            "fault injection exists on the simulator only",
            kind="backend-state",
        )
    console.loop.submit(InjectFault(kind=body.kind, servo=body.servo, value=body.value))
    return Accepted(command=f"inject {body.kind}")
