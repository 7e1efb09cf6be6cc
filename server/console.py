"""What the routes share: the :class:`Console` (one per app, built by the lifespan) and
the typed dependencies that hand it to a route — open (:data:`ConsoleDep`), with the
token (:data:`Authorized`) or with the token and the control lease (:data:`Controlling`).

The routes import this module and :mod:`server.app` imports the routes; nothing here
imports either, so there is no cycle (``tests/server/test_imports.py``).
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Header, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from controller.avoidance import Obstacles
from controller.model import ArmModel
from controller.stand import Stand, StandFinder, StopPlan, plan_stops
from controller.tank import Tank
from server.loop import LoopHandle, Snapshot
from server.missions import MissionStore
from server.mounting import Mount, mount_at
from server.planning import Planner
from server.recorder import Recorder
from server.recordings import RecordingIndex
from server.scene import SceneView
from server.security import Gatekeeper
from server.settings import Settings
from server.wire import frame_json


@dataclass
class Console:
    """What the routes need; built by the lifespan, one per app.

    Routes run on the event loop (``async def``) and on the thread pool (``def``): what
    they change here is either guarded by a lock (:meth:`next_setpoint_id`) or handed to
    the event loop (:meth:`enqueue_mission`).
    """

    settings: Settings
    tank: Tank
    arm: ArmModel
    loop: LoopHandle
    gate: Gatekeeper
    store: MissionStore
    recorder: Recorder | None
    obstacles: Obstacles | None = None
    scene: SceneView | None = None
    #: The global planner (``None``: the console approaches setpoints directly).
    planner: Planner | None = None
    #: The app's event loop (the lifespan's): pool threads hand missions to it.
    aio_loop: asyncio.AbstractEventLoop | None = None
    #: The recordings directory for ``/api/recordings`` (``None``: built on first use).
    recordings: RecordingIndex | None = None
    started_at: float = field(default_factory=time.monotonic)
    #: Mission ids for the runner; put only on the event loop (see :meth:`enqueue_mission`).
    mission_queue: asyncio.Queue[str] = field(default_factory=asyncio.Queue)
    cancelled: set[str] = field(default_factory=set)
    #: Each mission's plan by carriage stop, as made at its creation (by id).
    stop_plans: dict[str, StopPlan] = field(default_factory=dict)
    #: The mission running now and its runner's progress between stops (the runner's).
    mission_progress: dict[str, dict[str, object]] = field(default_factory=dict)
    setpoint_counter: int = 0
    _frame: tuple[int, str] = (-1, "")
    _counter_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _stand_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _stands: StandFinder | None = field(default=None, repr=False)

    def frame(self, snapshot: Snapshot) -> str:
        """The JSON text of a snapshot, serialised once for all WebSocket clients."""
        seq, text = self._frame
        if seq != snapshot.seq:
            text = frame_json(snapshot)
            self._frame = (snapshot.seq, text)
        return text

    def mount(self) -> Mount:
        """Where the arm is mounted now (the loop's, swapped at each carriage stop): the
        arm model and obstacles every setpoint must be checked with."""
        mount = self.loop.mount
        if mount is None:
            mount = mount_at(self.tank, self.arm, self.settings.carriage_m)
        return mount

    def plan_stops(self, points: Sequence[tuple[str, float, float]]) -> StopPlan:
        """``points`` (wall, u, v) grouped by carriage stop from where the carriage stands
        (:func:`controller.stand.plan_stops`; seconds: one caller at a time).

        Raises:
            InvalidTargetError: A point is not on its wall.
        """
        if self.planner is not None:  # seconds of Python: in the planner's process
            return self.planner.plan_stops_waiting(points, self.mount().carriage_m)
        with self._stand_lock:
            if self._stands is None:
                self._stands = StandFinder(self.arm, self.tank, seed=self.settings.seed)
            return plan_stops(self._stands, points, self.mount().carriage_m)

    def where_to_stand(self, wall: str, u_m: float, v_m: float) -> Stand:
        """Where the carriage must stand for (wall, u, v), nearest the stop it is at
        (:class:`controller.stand.StandFinder`): on the planner's worker process when
        there is one (seconds of Python there would hold the GIL from the control loop),
        else here, one caller at a time."""
        here = self.mount().carriage_m
        if self.planner is not None:  # seconds of Python: in the planner's process
            return self.planner.where_to_stand_waiting(wall, u_m, v_m, here)
        with self._stand_lock:
            if self._stands is None:
                self._stands = StandFinder(self.arm, self.tank, seed=self.settings.seed)
            return self._stands.find(wall, u_m, v_m, prefer_m=here)

    def next_setpoint_id(self) -> str:
        """A new setpoint id (``sp-1``, ``sp-2``, …), distinct whatever thread asks."""
        with self._counter_lock:
            self.setpoint_counter += 1
            return f"sp-{self.setpoint_counter}"

    def enqueue_mission(self, mission_id: str) -> None:
        """Queue a mission for the runner, from any thread.

        ``asyncio.Queue`` is not thread-safe: from a pool thread the put goes through the
        event loop (``call_soon_threadsafe``, which also wakes it); on the event loop
        itself it is put at once.
        """
        aio_loop = self.aio_loop
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if aio_loop is None or running is aio_loop:
            self.mission_queue.put_nowait(mission_id)
        else:
            aio_loop.call_soon_threadsafe(self.mission_queue.put_nowait, mission_id)


#: The console token as an HTTP bearer scheme (Swagger's Authorize button sends it).
#: ``auto_error=False``: :class:`~server.security.Gatekeeper` decides and says why.
bearer = HTTPBearer(
    scheme_name="ConsoleToken",
    description="The console token, printed with the URL at start (or ROBOSHIP_TOKEN).",
    auto_error=False,
)


def get_console(request: Request) -> Console:
    """The app's :class:`Console` (set by the lifespan)."""
    console: Console = request.app.state.console
    return console


ConsoleDep = Annotated[Console, Depends(get_console)]


def authorized(
    console: ConsoleDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> Console:
    """The token is right (any command); 401 with ``WWW-Authenticate: Bearer`` if not."""
    console.gate.check_bearer(None if credentials is None else credentials.credentials)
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
