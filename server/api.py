"""REST routes for the operator page and a mission planner, and the state WebSocket.

Blocking work (IK for a setpoint, SQLite) runs in plain ``def`` routes, which
FastAPI runs in its thread pool; nothing here touches the backend: commands go
to the loop's queue, state comes from its latest snapshot.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Header, Request, WebSocket, WebSocketDisconnect, status
from fastapi.exceptions import HTTPException

from controller.impedance import Gains, StageGains, gains_for
from controller.spatial import SpringStiffness
from controller.target import point_target, wall_target
from server.app import Console
from server.loop import (
    AckAlarm,
    AckAllAlarms,
    ClearTarget,
    EmergencyStop,
    InjectFault,
    LoopState,
    ProtectiveStop,
    RecoverServo,
    ReleaseLatch,
    Resume,
    SetGains,
    SetTarget,
)
from server.missions import MissionNotFoundError, MissionPoint
from server.schemas import (
    Accepted,
    FaultRequest,
    GainsModel,
    LeaseInfo,
    LeaseRequest,
    MissionRequest,
    ProposalModel,
    SceneInfo,
    SetpointAccepted,
    SetpointRequest,
    StageGainsModel,
    StopRequest,
)

router = APIRouter(prefix="/api")
ws_router = APIRouter()


def get_console(request: Request) -> Console:
    console: Console = request.app.state.console
    return console


ConsoleDep = Annotated[Console, Depends(get_console)]


def authorized(
    console: ConsoleDep, authorization: Annotated[str | None, Header()] = None
) -> Console:
    """The token is right (any command)."""
    console.gate.check_token(authorization)
    return console


def controlling(
    console: Annotated[Console, Depends(authorized)],
    x_lease: Annotated[str | None, Header()] = None,
) -> Console:
    """The token is right and the caller holds the fresh control lease (motion commands)."""
    console.gate.require(x_lease)
    return console


Authorized = Annotated[Console, Depends(authorized)]
Controlling = Annotated[Console, Depends(controlling)]


def _list(a: Any) -> list[float]:
    return [round(float(x), 6) for x in np.asarray(a).ravel()]


# --- reading -------------------------------------------------------------------------------------


@router.get("/health")
def health(console: ConsoleDep) -> dict[str, Any]:
    """Liveness: is the loop running, and how; is the run being recorded, and where.

    ``status`` is ``degraded`` while the loop is faulted or stopped, or while the
    recorder's run file has failed (it restarts on a new file by itself; ``recorder``
    says which file, the last error, and how often it restarted).
    """
    snap = console.loop.latest()
    state = snap.state.value if snap is not None else "starting"
    recorder = console.recorder.health() if console.recorder is not None else {"state": "off"}
    ok = (
        console.loop.running
        and state not in ("faulted", "stopped")
        and recorder["state"] not in ("failed", "stopped")
    )
    return {
        "status": "ok" if ok else "degraded",
        "loop_state": state,
        "recorder": recorder,
        "backend": console.settings.backend,
        "cycles": snap.timing.cycles if snap is not None else 0,
        "loop_realtime": console.loop.realtime,
        "uptime_s": round(time.monotonic() - console.started_at, 1),
    }


@router.get("/state")
def state(console: ConsoleDep) -> dict[str, Any]:
    """The latest snapshot (the same JSON as ``/ws/state`` frames)."""
    snap = console.loop.latest()
    if snap is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the loop has not ticked yet")
    return snap.to_dict()


@router.get("/tank")
def tank(console: ConsoleDep) -> dict[str, Any]:
    """The compartment: walls with their (u, v) frames and extents, openings, rail,
    piping, robot body and carriage — what a planner needs to address wall points."""
    t = console.tank
    body = t.robot_body(console.settings.carriage_m)
    return {
        "name": t.name,
        "frame": "tank: origin at the aft, shell-side bottom corner, x along the rail, z up",
        "walls": [
            {
                "name": w.name,
                "origin_m": _list(w.rect.origin_m),
                "u_axis": _list(w.rect.u_axis),
                "v_axis": _list(w.rect.v_axis),
                "normal": _list(w.normal),
                "size_m": [w.size_u_m, w.size_v_m],
                "openings": [
                    {"name": o.name, "u_m": [o.u_min_m, o.u_max_m], "v_m": [o.v_min_m, o.v_max_m]}
                    for o in w.openings
                ],
            }
            for w in t.walls
        ],
        "rail": {
            "start_m": _list(t.rail.start_m),
            "end_m": _list(t.rail.end_m),
            "radius_m": t.rail.radius_m,
        },
        "pipes": [
            {
                "name": p.name,
                "start_m": _list(p.start_m),
                "end_m": _list(p.end_m),
                "radius_m": p.radius_m,
            }
            for p in t.pipes
        ],
        "robot_body": {
            "center_m": _list(body.center_m),
            "half_extents_m": _list(body.half_extents_m),
        },
        "arm_base": {
            "position_m": _list(console.arm.T_world_base.translation),
            "rotation": [_list(r) for r in console.arm.T_world_base.rotation],
        },
        "carriage_m": console.settings.carriage_m,
    }


@router.get("/scene", response_model=SceneInfo)
def scene(console: ConsoleDep, request: Request) -> SceneInfo:
    """The 3D view's address (as seen from this request's host) and the latest wall point
    proposed by a click in it, with its reachability verdict (``null`` while checking).
    A proposal never moves the arm: confirm it with ``POST /api/setpoint``."""
    view = console.scene
    if view is None:
        return SceneInfo(viser_url=None, proposal=None)
    host = request.url.hostname or console.settings.host
    if ":" in host:
        host = f"[{host}]"
    proposal = view.proposals.latest()
    return SceneInfo(
        viser_url=f"http://{host}:{view.port}/",
        proposal=None if proposal is None else ProposalModel(**proposal.to_dict()),
    )


# --- setpoints and stops -----------------------------------------------------------------------


@router.post("/setpoint", status_code=status.HTTP_202_ACCEPTED, response_model=SetpointAccepted)
def post_setpoint(body: SetpointRequest, console: Controlling) -> SetpointAccepted:
    """Validate (on a wall, in the tank, reachable) and send a setpoint to the loop."""
    snap = console.loop.latest()
    if snap is not None and snap.state is not LoopState.RUNNING:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"the loop is {snap.state.value} ({snap.reason}); resume first",
        )
    _refuse_if_blocked(console, "no setpoint")
    if body.proposal_id is not None:
        _check_proposal(console, body)
    data = console.arm.create_data()
    if body.wall is not None:
        assert body.u_m is not None and body.v_m is not None
        target = wall_target(
            console.tank,
            console.arm,
            data,
            body.wall,
            body.u_m,
            body.v_m,
            standoff_m=body.standoff_m,
            obstacles=console.obstacles,
        )
    else:
        assert body.p_world_m is not None
        target = point_target(
            console.tank,
            console.arm,
            data,
            body.p_world_m,
            body.normal,
            standoff_m=body.standoff_m,
            obstacles=console.obstacles,
        )
    sp = console.next_setpoint_id()
    console.loop.submit(SetTarget(target=target, setpoint_id=sp))
    return SetpointAccepted(
        id=sp,
        wall=target.wall,
        u_m=target.u_m,
        v_m=target.v_m,
        p_world_m=_list(target.p_wall_world_m),
        normal_world=_list(target.normal_world),
    )


def _check_proposal(console: Console, body: SetpointRequest) -> None:
    """A confirmation is for the proposal the operator saw: still the latest, same point."""
    latest = console.scene.proposals.latest() if console.scene is not None else None
    if latest is None or latest.id != body.proposal_id:
        now = "none" if latest is None else f"#{latest.id}"
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"proposal #{body.proposal_id} is no longer the latest (now {now}); check the "
            "new one and confirm again",
        )
    same = (
        body.wall == latest.wall
        and body.u_m is not None
        and body.v_m is not None
        and abs(body.u_m - latest.u_m) < 1e-3  # GET /api/scene gives them to 0.1 mm
        and abs(body.v_m - latest.v_m) < 1e-3
    )
    if not same:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"this setpoint is not the point of proposal #{latest.id} "
            f"({latest.wall}, {latest.u_m:.3f}, {latest.v_m:.3f})",
        )


@router.delete("/setpoint", status_code=status.HTTP_202_ACCEPTED)
def delete_setpoint(console: Controlling) -> Accepted:
    """Drop the setpoint and hold the pose."""
    console.loop.submit(ClearTarget())
    return Accepted(command="clear setpoint")


#: The optional body of a stop, documented; never validated into a refusal.
_STOP_BODY = {
    "requestBody": {
        "required": False,
        "content": {"application/json": {"schema": StopRequest.model_json_schema()}},
    }
}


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


@router.post("/stop", status_code=status.HTTP_202_ACCEPTED, openapi_extra=_STOP_BODY)
async def stop(console: Authorized, request: Request) -> Accepted:
    """Protective stop: hold (latched). Needs the token, not the lease: anyone may stop.
    The body (``{"reason": ...}``) is optional and never makes the stop fail."""
    console.loop.submit(ProtectiveStop(reason=f"stop: {await _stop_reason(request)}"))
    return Accepted(command="stop")


@router.post("/estop", status_code=status.HTTP_202_ACCEPTED, openapi_extra=_STOP_BODY)
async def estop(console: Authorized, request: Request) -> Accepted:
    """Software emergency stop: hold now, park slowly, torque off (latched). It supplements
    the hardwired emergency stop; it is not one. Needs the token, not the lease; the body
    is optional and never makes the stop fail."""
    console.loop.submit(EmergencyStop(reason=f"e-stop: {await _stop_reason(request)}"))
    return Accepted(command="estop")


def _refuse_if_blocked(console: Console, what: str) -> None:
    """409 while a servo cannot hold the arm (the latest snapshot's ``resume_blockers``);
    the loop checks again when the command arrives."""
    snap = console.loop.latest()
    if snap is None or not snap.resume_blockers:
        return
    names = ", ".join(b.servo for b in snap.resume_blockers)
    raise HTTPException(
        status.HTTP_409_CONFLICT,
        f"{what}: a servo cannot hold the arm ({names}). "
        + "; ".join(b.sentence for b in snap.resume_blockers),
    )


@router.post("/resume", status_code=status.HTTP_202_ACCEPTED)
def resume(console: Controlling) -> Accepted:
    """Leave a stop. Refused (409) while a servo is shut down, too hot, out of voltage or
    silent (``resume_blockers`` in the state). Latched on the wall by the stop, it stays
    latched; otherwise it holds the measured pose and nothing moves until a new setpoint."""
    _refuse_if_blocked(console, "not resumed")
    console.loop.submit(Resume())
    return Accepted(command="resume")


@router.post("/release", status_code=status.HTTP_202_ACCEPTED)
def release_latch(console: Controlling) -> Accepted:
    """Release the magnet latch (no re-latch until a new setpoint)."""
    console.loop.submit(ReleaseLatch())
    return Accepted(command="release")


# --- alarms, servos, gains ---------------------------------------------------------------


@router.get("/alarms")
def alarms(console: ConsoleDep) -> dict[str, Any]:
    """Latched alarms (active or unacknowledged) and the recent history."""
    snap = console.loop.latest()
    events = console.loop.events_since(0)[1]
    history = [e for e in events if e.get("type") == "alarm"][-200:]
    return {"latched": list(snap.alarms) if snap is not None else [], "history": history[::-1]}


@router.post("/alarms/{alarm_id}/ack", status_code=status.HTTP_202_ACCEPTED)
def ack_alarm(alarm_id: int, console: Authorized) -> Accepted:
    """Acknowledge an alarm; it leaves the list once its condition is gone too."""
    snap = console.loop.latest()
    known = {a["id"] for a in snap.alarms} if snap is not None else set()
    if alarm_id not in known:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no latched alarm {alarm_id}")
    console.loop.submit(AckAlarm(alarm_id=alarm_id))
    return Accepted(command="ack")


@router.post("/alarms/ack", status_code=status.HTTP_202_ACCEPTED)
def ack_all_alarms(console: Authorized) -> Accepted:
    """Acknowledge every latched alarm (each leaves the list once its condition is gone)."""
    console.loop.submit(AckAllAlarms())
    return Accepted(command="ack_all")


@router.post("/servos/{servo}/recover", status_code=status.HTTP_202_ACCEPTED)
def recover_servo(servo: int, console: Controlling) -> Accepted:
    """Give a shut-down servo its Torque Limit back once its cause has cleared; servo 1 or
    2 (the J2 master and slave) recovers the pair together. The outcome comes as a
    ``recover`` event (``done`` or ``refused`` with the reason)."""
    if not 0 <= servo <= 6:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "servo index must be 0..6 (bus order)")
    console.loop.submit(RecoverServo(servo=servo))
    return Accepted(command="recover")


def _gains_model(g: Gains) -> GainsModel:
    def stage(s: StageGains) -> StageGainsModel:
        return StageGainsModel(
            k_t_n_m=float(s.spring.K_t[0, 0]),
            k_o_nm_rad=float(s.spring.K_o[0, 0]),
            damping_nm_s_rad=_list(s.damping_nm_s_rad),
            integral=_list(s.integral),
        )

    return GainsModel(
        mode=g.mode,
        free=stage(g.free),
        compliant=stage(g.compliant),
        integral_enabled=g.integral_enabled,
        gravity_compensation=g.gravity_compensation,
        torque_limit_nm=_list(g.torque_limit_nm),
    )


@router.get("/gains")
def get_gains(console: ConsoleDep) -> GainsModel:
    """The gains in use."""
    return _gains_model(console.loop.gains)


@router.put("/gains")
def put_gains(body: GainsModel, console: Controlling) -> GainsModel:
    """New gains (validated), applied between two ticks."""
    from dataclasses import replace

    # The optional terms (avoidance, redundancy, load sharing) are not in this body: they
    # stay as the console runs them (a new mode takes the console's settings for them).
    current = console.loop.gains
    if body.mode == current.mode:
        base = current
    else:
        settings = console.settings
        base = gains_for(
            body.mode,
            avoidance=settings.avoidance,
            redundancy=settings.redundancy,
            load_sharing=settings.load_sharing,
        )

    def stage(m: StageGainsModel) -> StageGains:
        return StageGains(
            spring=SpringStiffness.diagonal(m.k_t_n_m, m.k_o_nm_rad),
            damping_nm_s_rad=np.asarray(m.damping_nm_s_rad),
            integral=np.asarray(m.integral),
        )

    gains = replace(
        base,
        free=stage(body.free),
        compliant=stage(body.compliant),
        integral_enabled=body.integral_enabled,
        gravity_compensation=body.gravity_compensation,
        torque_limit_nm=np.asarray(body.torque_limit_nm),
    )
    console.loop.submit(SetGains(gains=gains))
    return _gains_model(gains)


@router.post("/sim/fault", status_code=status.HTTP_202_ACCEPTED)
def sim_fault(body: FaultRequest, console: Controlling) -> Accepted:
    """Simulator only: inject a servo fault (overload, overheat) or a supply voltage."""
    if console.settings.backend != "sim":
        raise HTTPException(
            status.HTTP_409_CONFLICT, "fault injection exists on the simulator only"
        )
    console.loop.submit(InjectFault(kind=body.kind, servo=body.servo, value=body.value))
    return Accepted(command=f"inject {body.kind}")


# --- lease ---------------------------------------------------------------------------------------


def _lease_info(console: Console) -> LeaseInfo:
    lease = console.gate.current()
    if lease is None:
        return LeaseInfo(lease_id=None, holder=None, expires_in_s=None, fresh=False)
    return LeaseInfo(
        lease_id=None,
        holder=lease.holder,
        expires_in_s=round(lease.expires_at - time.monotonic(), 2),
        fresh=True,
    )


@router.get("/lease")
def get_lease(console: ConsoleDep) -> LeaseInfo:
    """Who controls the arm (the id is only given to the holder)."""
    return _lease_info(console)


@router.post("/lease", status_code=status.HTTP_201_CREATED)
def acquire_lease(console: Authorized, body: LeaseRequest | None = None) -> LeaseInfo:
    """Take control if nobody holds a fresh lease; send heartbeats to keep it."""
    lease = console.gate.acquire((body or LeaseRequest()).holder)
    return LeaseInfo(
        lease_id=lease.lease_id,
        holder=lease.holder,
        expires_in_s=console.settings.lease_ttl_s,
        fresh=True,
    )


@router.post("/lease/take", status_code=status.HTTP_201_CREATED)
def take_lease(console: Authorized, body: LeaseRequest | None = None) -> LeaseInfo:
    """Take control over from the current holder (logged; their commands stop working)."""
    lease = console.gate.take((body or LeaseRequest()).holder)
    return LeaseInfo(
        lease_id=lease.lease_id,
        holder=lease.holder,
        expires_in_s=console.settings.lease_ttl_s,
        fresh=True,
    )


@router.post("/lease/heartbeat")
def heartbeat(console: Authorized, x_lease: Annotated[str | None, Header()] = None) -> LeaseInfo:
    """Keep the lease fresh (send at least every TTL/3)."""
    lease = console.gate.heartbeat(x_lease)
    return LeaseInfo(
        lease_id=lease.lease_id,
        holder=lease.holder,
        expires_in_s=console.settings.lease_ttl_s,
        fresh=True,
    )


@router.delete("/lease")
def release_lease(
    console: Authorized, x_lease: Annotated[str | None, Header()] = None
) -> LeaseInfo:
    """Give control back."""
    console.gate.release(x_lease)
    return _lease_info(console)


# --- missions ------------------------------------------------------------------------------------


@router.post("/missions", status_code=status.HTTP_201_CREATED)
def create_mission(body: MissionRequest, console: Controlling) -> dict[str, Any]:
    """Create a mission and queue it: each point is reached, latched, dwelt on, released.
    Every point is validated first (a bad one rejects the whole mission, naming it)."""
    data = console.arm.create_data()
    for i, p in enumerate(body.points):
        try:
            wall_target(
                console.tank, console.arm, data, p.wall, p.u_m, p.v_m, obstacles=console.obstacles
            )
        except Exception as exc:
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT,
                f"point {i} ({p.wall}, {p.u_m}, {p.v_m}): {exc}",
            ) from None
    mission = console.store.create(
        body.name,
        [MissionPoint(wall=p.wall, u_m=p.u_m, v_m=p.v_m, dwell_s=p.dwell_s) for p in body.points],
    )
    console.mission_queue.put_nowait(mission.id)
    return mission.to_dict()


@router.get("/missions")
def list_missions(console: ConsoleDep) -> list[dict[str, Any]]:
    """Missions, newest first."""
    return [m.to_dict() for m in console.store.list()]


@router.get("/missions/{mission_id}")
def get_mission(mission_id: str, console: ConsoleDep) -> dict[str, Any]:
    """One mission with its per-point results."""
    mission = console.store.get(mission_id)
    if mission is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no mission {mission_id}")
    return mission.to_dict()


@router.post("/missions/{mission_id}/cancel")
def cancel_mission(mission_id: str, console: Controlling) -> dict[str, Any]:
    """Cancel a pending or running mission (the arm holds where it is)."""
    try:
        mission = console.store.cancel(mission_id)
    except MissionNotFoundError:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no mission {mission_id}") from None
    except ValueError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    console.cancelled.add(mission_id)
    console.loop.submit(ClearTarget())
    return mission.to_dict()


# --- the state WebSocket -------------------------------------------------------------------------


@ws_router.websocket("/ws/state")
async def ws_state(websocket: WebSocket, events: bool = False) -> None:
    """JSON snapshots at ``ws_rate_hz``. Each client gets the latest state only: a slow
    client drops frames and never slows the loop or the others.

    With ``?events=true`` the loop's events since the client connected come too, each as
    ``{"type": "event", "event": {...}}`` before the next state frame: recover outcomes,
    refused commands with their reason, stage changes, alarms, stall verdicts (events
    are never dropped for a client that keeps up within the loop's last 1000).
    """
    console: Console = websocket.app.state.console
    origin = websocket.headers.get("origin")
    if origin is not None and not _origin_allowed(origin, websocket, console):
        await websocket.close(code=1008, reason="origin not allowed")
        return
    await websocket.accept()
    period = 1.0 / console.settings.ws_rate_hz
    last_seq = -1
    mark = console.loop.events_since(0)[0]
    try:
        while True:
            if events:
                mark, new = console.loop.events_since(mark)
                for event in new:
                    text = json.dumps({"type": "event", "event": event})
                    await asyncio.wait_for(websocket.send_text(text), timeout=2.0)
            snap = console.loop.latest()
            if snap is not None and snap.seq != last_seq:
                last_seq = snap.seq
                await asyncio.wait_for(websocket.send_text(console.frame(snap)), timeout=2.0)
            await asyncio.sleep(period)
    except (TimeoutError, WebSocketDisconnect, RuntimeError):
        with contextlib.suppress(Exception):
            await websocket.close()


def _origin_allowed(origin: str, websocket: WebSocket, console: Console) -> bool:
    host = websocket.headers.get("host", "")
    allowed = {f"http://{host}", f"https://{host}", *console.settings.allowed_origins}
    return origin in allowed
