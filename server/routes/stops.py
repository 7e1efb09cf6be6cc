"""Stops and leaving them: protective stop and software e-stop (token only: anyone
trusted may stop), resume and latch release (token and lease)."""

from __future__ import annotations

import json

from fastapi import APIRouter, Request, status

from server.console import Authorized, Controlling
from server.loop import EmergencyStop, ProtectiveStop, ReleaseLatch, Resume
from server.routes._common import LEASE, problems, refuse_if_blocked
from server.schemas import Accepted, StopRequest

router = APIRouter(tags=["stops"])

#: The optional body of a stop, documented; never validated into a refusal.
_STOP_BODY = {
    "requestBody": {
        "required": False,
        "content": {"application/json": {"schema": StopRequest.model_json_schema()}},
    }
}
#: A stop is refused for the token only, never for its body (``server.errors.STOP_PATHS``).
_STOP_ERRORS = problems(401)


async def _stop_reason(request: Request) -> str:
    """The stop's reason if the body gives a readable one, else ``operator``: a stop is
    never refused for its body (a malformed one, NaN, a wrong type)."""
    try:
        raw = await request.body()
        data = json.loads(raw) if raw else {}
        reason = data.get("reason") if isinstance(data, dict) else None
        if isinstance(reason, str) and reason.isprintable():
            reason.encode("utf-8")  # a lone surrogate raises: the default reason then
            return StopRequest(reason=reason).reason
    except Exception:  # whatever the body, the stop goes through
        pass
    return StopRequest().reason


@router.post(
    "/stop",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=Accepted,
    responses=_STOP_ERRORS,
    openapi_extra=_STOP_BODY,
)
async def stop(console: Authorized, request: Request) -> Accepted:
    """Protective stop: hold (latched). Needs the token, not the lease: anyone may stop.
    The body (``{"reason": ...}``) is optional and never makes the stop fail."""
    console.loop.submit(ProtectiveStop(reason=f"stop: {await _stop_reason(request)}"))
    return Accepted(command="stop")


@router.post(
    "/estop",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=Accepted,
    responses=_STOP_ERRORS,
    openapi_extra=_STOP_BODY,
)
async def estop(console: Authorized, request: Request) -> Accepted:
    """Software emergency stop: hold now, park slowly, torque off (latched). It supplements
    the hardwired emergency stop; it is not one. Needs the token, not the lease; the body
    is optional and never makes the stop fail."""
    console.loop.submit(EmergencyStop(reason=f"e-stop: {await _stop_reason(request)}"))
    return Accepted(command="estop")


@router.post(
    "/resume", status_code=status.HTTP_202_ACCEPTED, response_model=Accepted, responses=LEASE
)
def resume(console: Controlling) -> Accepted:
    """Leave a stop. Refused (409) while a servo is shut down, too hot, out of voltage or
    silent (``resume_blockers`` in the state). Latched on the wall by the stop, it stays
    latched; otherwise it holds the measured pose and nothing moves until a new setpoint."""
    refuse_if_blocked(console, "not resumed")
    console.loop.submit(Resume())
    return Accepted(command="resume")


@router.post(
    "/release", status_code=status.HTTP_202_ACCEPTED, response_model=Accepted, responses=LEASE
)
def release_latch(console: Controlling) -> Accepted:
    """Release the magnet latch (no re-latch until a new setpoint)."""
    console.loop.submit(ReleaseLatch())
    return Accepted(command="release")
