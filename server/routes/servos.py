"""Servos: give a shut-down one its torque back (token and lease)."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.console import Controlling
from server.errors import ApiProblem
from server.loop import RecoverServo
from server.routes._common import LEASE, problems
from server.schemas import Accepted

router = APIRouter(tags=["servos"])


@router.post(
    "/servos/{servo}/recover",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=Accepted,
    responses={**LEASE, **problems(404)},
)
def recover_servo(servo: int, console: Controlling) -> Accepted:
    """Give a shut-down servo its Torque Limit back once its cause has cleared; servo 1 or
    2 (the J2 master and slave) recovers the pair together. The outcome comes as a
    ``recover`` event (``done`` or ``refused`` with the reason)."""
    if not 0 <= servo <= 6:
        raise ApiProblem(status.HTTP_404_NOT_FOUND, "servo index must be 0..6 (bus order)")
    console.loop.submit(RecoverServo(servo=servo))
    return Accepted(command="recover")
