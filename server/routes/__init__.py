"""The console's HTTP and WebSocket routes, one router per concern, aggregated once.

=============  ==========================================================
``state``      ``/api/health``, ``/api/state``, ``/api/tank``, ``/api/scene``
``setpoint``   ``/api/setpoint`` (POST, DELETE)
``plan``       ``/api/plan`` (GET: preview a global plan; nothing moves)
``stops``      ``/api/stop``, ``/api/estop``, ``/api/resume``, ``/api/release``
``carriage``   ``/api/carriage``, ``/api/carriage/confirm``, ``/api/park``, ``/api/carriage/stand``
``alarms``     ``/api/alarms``, ``/api/alarms/ack``, ``/api/alarms/{id}/ack``
``servos``     ``/api/servos/{servo}/recover``
``gains``      ``/api/gains`` (GET, PUT)
``lease``      ``/api/lease`` (GET, POST, DELETE), ``/take``, ``/heartbeat``
``missions``   ``/api/missions``, ``/api/missions/{id}``, ``/{id}/cancel``
``report``     ``/api/missions/{id}/inspections``, ``/{id}/report`` (HTML), ``/{id}/report.csv``
``sim``        ``/api/sim/fault``
``schema``     ``/api/schema/state``, ``/api/schema/events`` (the wire's JSON Schemas)
``ws``         ``/ws/state`` (``?events=true``)
=============  ==========================================================

Nothing here touches the backend: commands go to the loop's queue, state comes from
its latest snapshot. Blocking work (IK for a setpoint, SQLite) runs in plain ``def``
routes, on FastAPI's thread pool. ``create_app`` includes :data:`router`.
"""

from __future__ import annotations

from fastapi import APIRouter

from server.routes import (
    alarms,
    carriage,
    gains,
    lease,
    missions,
    plan,
    report,
    schema,
    servos,
    setpoint,
    sim,
    state,
    stops,
    ws,
)

api = APIRouter(prefix="/api")
for _module in (
    state,
    setpoint,
    plan,
    stops,
    carriage,
    alarms,
    servos,
    gains,
    sim,
    lease,
    missions,
    report,
):
    api.include_router(_module.router)

#: Everything the app serves besides the page: the REST API under ``/api`` and the
#: state WebSocket.
router = APIRouter()
router.include_router(api)
router.include_router(schema.router)  # its own /api prefix
router.include_router(ws.router)

__all__ = ["router"]
