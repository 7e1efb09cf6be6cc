"""Alarms: the latched list and history (open), acknowledgements (token)."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.console import Authorized, ConsoleDep
from server.errors import ApiProblem
from server.loop import AckAlarm, AckAllAlarms
from server.routes._common import OPEN, TOKEN, problems
from server.schemas import Accepted, AlarmRecord, AlarmsInfo

router = APIRouter(tags=["alarms"])


@router.get("/alarms", response_model=AlarmsInfo, responses=OPEN)
def alarms(console: ConsoleDep) -> AlarmsInfo:
    """Latched alarms (active or unacknowledged) and the recent history."""
    snap = console.loop.latest()
    events = console.loop.events_since(0)[1]
    history = [e for e in events if e.get("type") == "alarm"][-200:]
    return AlarmsInfo(
        latched=[AlarmRecord(**a) for a in snap.alarms] if snap is not None else [],
        history=[AlarmRecord(**e) for e in history[::-1]],
    )


@router.post(
    "/alarms/{alarm_id}/ack",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=Accepted,
    responses={**TOKEN, **problems(404)},
)
def ack_alarm(alarm_id: int, console: Authorized) -> Accepted:
    """Acknowledge an alarm; it leaves the list once its condition is gone too."""
    snap = console.loop.latest()
    known = {a["id"] for a in snap.alarms} if snap is not None else set()
    if alarm_id not in known:
        raise ApiProblem(status.HTTP_404_NOT_FOUND, f"no latched alarm {alarm_id}")
    console.loop.submit(AckAlarm(alarm_id=alarm_id))
    return Accepted(command="ack")


@router.post(
    "/alarms/ack", status_code=status.HTTP_202_ACCEPTED, response_model=Accepted, responses=TOKEN
)
def ack_all_alarms(console: Authorized) -> Accepted:
    """Acknowledge every latched alarm (each leaves the list once its condition is gone)."""
    console.loop.submit(AckAllAlarms())
    return Accepted(command="ack_all")
