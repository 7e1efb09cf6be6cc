"""Reading: health, the latest state, the tank, the 3D view's address and proposal.

Open to observers (no token).
"""

from __future__ import annotations

import time

from fastapi import APIRouter, Request, status

from controller.goals import GoalParams
from controller.model import JOINT_NAMES
from controller.stall import StallConfig
from hardware.servos import SERVOS
from server.console import ConsoleDep
from server.errors import ApiProblem
from server.routes._common import OPEN, as_list, problems
from server.schemas import (
    ArmBaseInfo,
    ArmInfo,
    BodyInfo,
    Health,
    HealthRecorder,
    JointInfo,
    PipeInfo,
    ProposalModel,
    RailInfo,
    SceneInfo,
    ServoInfo,
    TankInfo,
    WallInfo,
    WallOpening,
)
from server.wire import StateFrame, state_frame

router = APIRouter(tags=["state"])


@router.get("/health", response_model=Health, responses=OPEN)
def health(console: ConsoleDep) -> Health:
    """Liveness: is the loop running, and how; is the run being recorded, and where.

    ``status`` is ``degraded`` while the loop is faulted, stopped or lost, or while the
    recorder's run file has failed (it restarts on a new file by itself; ``recorder``
    says which file, the last error, and how often it restarted).
    """
    snap = console.loop.latest()
    state = snap.state.value if snap is not None else "starting"
    recorder = console.recorder.health() if console.recorder is not None else {"state": "off"}
    ok = (
        console.loop.running
        and state not in ("faulted", "stopped", "lost")
        and recorder["state"] not in ("failed", "stopped")
    )
    return Health(
        status="ok" if ok else "degraded",
        loop_state=state,
        recorder=HealthRecorder(**recorder),
        backend=console.settings.backend,
        cycles=snap.timing.cycles if snap is not None else 0,
        loop_realtime=console.loop.realtime,
        uptime_s=round(time.monotonic() - console.started_at, 1),
    )


@router.get("/state", response_model=StateFrame, responses={**OPEN, **problems(503)})
def state(console: ConsoleDep) -> StateFrame:
    """The latest snapshot (the same frame as ``/ws/state`` sends; its JSON Schema is
    ``GET /api/schema/state``)."""
    snap = console.loop.latest()
    if snap is None:
        raise ApiProblem(
            status.HTTP_503_SERVICE_UNAVAILABLE, "the loop has not ticked yet", kind="not-ready"
        )
    return state_frame(snap)


@router.get("/arm", response_model=ArmInfo, responses=OPEN)
def arm(console: ConsoleDep) -> ArmInfo:
    """The joints' ranges and torque limits and the servos on the bus (static but for
    the torque limits, which follow ``PUT /api/gains``): what the page's joint panel
    draws the frame's ``q_rad``, ``dq_rad_s``, ``torques_nm`` and ``servos`` against."""
    model = console.loop.arm
    limit_nm = console.loop.gains.torque_limit_nm
    return ArmInfo(
        joints=[
            JointInfo(
                name=name,
                q_min_rad=float(model.q_min_rad[j]),
                q_max_rad=float(model.q_max_rad[j]),
                torque_limit_nm=float(limit_nm[j]),
                servos=[s.name for s in SERVOS if s.joint == j],
            )
            for j, name in enumerate(JOINT_NAMES)
        ],
        servos=[
            ServoInfo(
                name=s.name,
                joint=JOINT_NAMES[s.joint],
                model=s.spec.name,
                stall_torque_nm=s.spec.stall_torque_nm,
            )
            for s in SERVOS
        ],
        limit_zone_rad=GoalParams().limit_ref_rad,
        at_limit_rad=StallConfig().limit_tolerance_rad,
    )


@router.get("/tank", response_model=TankInfo, responses=OPEN)
def tank(console: ConsoleDep) -> TankInfo:
    """The compartment: walls with their (u, v) frames and extents, openings, rail,
    piping, robot body and carriage — what a planner needs to address wall points."""
    t = console.tank
    body = t.robot_body(console.settings.carriage_m)
    return TankInfo(
        name=t.name,
        frame="tank: origin at the aft, shell-side bottom corner, x along the rail, z up",
        walls=[
            WallInfo(
                name=w.name,
                origin_m=as_list(w.rect.origin_m),
                u_axis=as_list(w.rect.u_axis),
                v_axis=as_list(w.rect.v_axis),
                normal=as_list(w.normal),
                size_m=[w.size_u_m, w.size_v_m],
                openings=[
                    WallOpening(name=o.name, u_m=[o.u_min_m, o.u_max_m], v_m=[o.v_min_m, o.v_max_m])
                    for o in w.openings
                ],
            )
            for w in t.walls
        ],
        rail=RailInfo(
            start_m=as_list(t.rail.start_m),
            end_m=as_list(t.rail.end_m),
            radius_m=t.rail.radius_m,
        ),
        pipes=[
            PipeInfo(
                name=p.name,
                start_m=as_list(p.start_m),
                end_m=as_list(p.end_m),
                radius_m=p.radius_m,
            )
            for p in t.pipes
        ],
        robot_body=BodyInfo(
            center_m=as_list(body.center_m), half_extents_m=as_list(body.half_extents_m)
        ),
        arm_base=ArmBaseInfo(
            position_m=as_list(console.arm.T_world_base.translation),
            rotation=[as_list(r) for r in console.arm.T_world_base.rotation],
        ),
        carriage_m=console.settings.carriage_m,
    )


@router.get("/scene", response_model=SceneInfo, responses=OPEN)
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
