"""The console application: ``create_app(settings, backend=...)``.

The lifespan owns the backend (through the control loop), the loop thread, the
missions database, the recorder, the viser 3D view and the mission runner;
importing this module opens nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import gc
import importlib.metadata
import json
import logging
import queue
import threading
from collections.abc import AsyncIterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from controller.avoidance import Obstacles
from controller.errors import InvalidTargetError, UnreachableTargetError
from controller.impedance import Gains
from controller.model import ArmModel
from controller.tank import DEFAULT_TANK_PATH, Tank, load_tank
from controller.target import wall_target
from hardware.backend import ArmBackend
from hardware.config import DEFAULT_HARDWARE_PATH
from server.console import Console
from server.errors import TrustedHosts
from server.foxglove_view import FoxgloveRecording, FoxgloveView
from server.inspection import (
    InspectionRecord,
    build_record,
    carriage_now_m,
    records_from_dicts,
)
from server.loop import LoopHandle, Snapshot
from server.loop_process import LoopProcess, build_control_loop
from server.mission_run import MissionRun, PlannedPoint, PointStarted
from server.missions import MissionPoint, MissionStore, PointResult, PointState
from server.mounting import mount_at
from server.paths import web_dir
from server.planning import Planner
from server.recorder import Recorder
from server.recordings import RecordingIndex
from server.scene import SceneView
from server.security import Gatekeeper
from server.settings import Settings
from server.verdicts import Outcome, PointOutcome
from server.wire import frame_dict

log = logging.getLogger(__name__)
WEB_DIR = web_dir()  # server/web in a wheel, the top-level web/ in a checkout
#: Longest a mission waits for one point to latch [s].
POINT_TIMEOUT_S = 60.0


class _RecorderFeed:
    """Turns snapshots into JSON-able dicts for the recorder on its own thread, so the
    control loop only pays for a queue put.

    :meth:`report_failure` and :meth:`report_recovered` are the recorder's callbacks
    (its writer thread): a failed run file is an alarm in the loop's book (the loop
    thread owns it, so through its queue), cleared once a new file is being written.
    """

    def __init__(self, recorder: Recorder, loop: LoopHandle) -> None:
        self._recorder = recorder
        self._loop = loop
        self._events = 0
        self._queue: queue.SimpleQueue[Snapshot | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="recorder-feed", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def put(self, snapshot: Snapshot) -> None:
        self._queue.put_nowait(snapshot)

    def stop(self) -> None:
        self._queue.put_nowait(None)
        self._thread.join(10.0)

    @staticmethod
    def report_failure(loop: LoopHandle, error: str) -> None:
        from server.alarms import AlarmKind, Severity
        from server.loop import ExternalAlarm

        loop.submit(
            ExternalAlarm(
                kind=AlarmKind.RECORDER,
                source="recorder",
                message=f"recording failed ({error}); restarting on a new file, "
                "nothing is written until then",
                severity=Severity.WARNING,
            )
        )

    @staticmethod
    def report_recovered(loop: LoopHandle, path: Path) -> None:
        from server.alarms import AlarmKind
        from server.loop import ExternalAlarm

        log.warning("recording again, to %s", path)
        loop.submit(ExternalAlarm(kind=AlarmKind.RECORDER, source="recorder", active=False))

    def _run(self) -> None:
        failures = 0
        while True:
            snapshot = self._queue.get()
            if snapshot is None:
                return
            try:
                self._feed(snapshot)
            except Exception:  # never let the feed die unnoticed: log, count, go on
                failures += 1
                if failures == 1 or failures % 1000 == 0:
                    log.exception("recorder feed failed (%d times)", failures)

    def _feed(self, snapshot: Snapshot) -> None:
        self._recorder.submit(frame_dict(snapshot))
        self._events, events = self._loop.events_since(self._events)
        for event in events:
            self._recorder.event(event)
            if (
                event.get("type") == "alarm"
                and event.get("count") == 1
                and (event.get("severity") == "critical" and not event.get("acknowledged"))
            ):
                # The last seconds before a critical alarm, in a file of their own.
                self._recorder.dump_alarm(event)


def recording_extras(
    settings: Settings, tank: Tank, arm: ArmModel, gains: Gains
) -> FoxgloveRecording:
    """What every recording carries besides the JSON state: Foxglove's channels, the URDF,
    tank and hardware files as attachments, metadata ``roboship`` (version, mode, backend,
    period, mount) and ``gains`` (each field of the gains at the file's start, as JSON)."""
    try:
        version = importlib.metadata.version("roboship")
    except importlib.metadata.PackageNotFoundError:  # run from a checkout, not installed
        version = "unknown"
    tank_file = settings.tank_file or DEFAULT_TANK_PATH
    hardware_file = settings.hardware_file or DEFAULT_HARDWARE_PATH
    about = {
        "version": version,
        "mode": gains.mode,
        "backend": settings.backend,
        "period_s": repr(settings.period_s),
        "carriage_m": "" if settings.carriage_m is None else repr(settings.carriage_m),
        "seed": str(settings.seed),
        "tank": tank.name,
        "tank_file": str(tank_file),
        "hardware_file": str(hardware_file),
        "urdf": str(arm.urdf_path),
    }
    gains_record = {
        name: json.dumps(value, default=_jsonable, sort_keys=True)
        for name, value in dataclasses.asdict(gains).items()
    }
    return FoxgloveRecording(
        FoxgloveView(tank, arm.urdf_path, settings.carriage_m),
        metadata={"roboship": about, "gains": gains_record},
        files=(
            ("tank.toml", "application/toml", Path(tank_file)),
            ("hardware.toml", "application/toml", Path(hardware_file)),
        ),
    )


def _jsonable(value: Any) -> Any:
    tolist = getattr(value, "tolist", None)
    if callable(tolist):
        return tolist()
    return str(value)


def create_app(
    settings: Settings,
    backend: ArmBackend | None = None,
    *,
    freeze_heap: bool = False,
    loop_process: bool | None = None,
) -> FastAPI:
    """The FastAPI app; its lifespan starts the loop on ``backend`` (or the configured one).

    With ``freeze_heap`` (``roboship serve``) the lifespan collects the garbage and
    freezes what is left (:func:`gc.freeze`: the models, the scene, the modules) just
    before the loop starts, and unfreezes it at shutdown. The collector's full passes then
    walk only what was made since: one such pass over the whole heap held the GIL for
    89 ms in a 30 s window of ``bench/bench_server.py``, and the loop waited out all of
    it (its longest period). A test process that builds many apps leaves it off: frozen
    objects are never collected.

    ``loop_process`` (``None``: ``settings.loop_process``) runs the loop in a process of
    its own (:class:`server.loop_process.LoopProcess`; ``serve`` does), unless a
    ``backend`` object is given: that one lives in this process, and so does its loop.
    """

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        tank = load_tank(settings.tank_file)
        arm = ArmModel.load(T_world_base=tank.T_world_base(settings.carriage_m))
        planner = (
            Planner(
                arm,
                tank,
                settings.carriage_m,
                seed=settings.seed,
                process=True,
                j2_guard=settings.planner_j2_guard,
            )
            if settings.planner_enabled()
            else None
        )
        # One obstacle model for the law (avoidance), setpoint checks and the 3D view.
        obstacles = Obstacles.from_tank(tank, settings.carriage_m)
        in_process = loop_process if loop_process is not None else bool(settings.loop_process)
        loop: LoopHandle
        if in_process and backend is None:
            # The loop in a process of its own (server/loop_process.py): its tick waits
            # for no thread of this one.
            loop = LoopProcess(settings, tank, arm, planner=planner, freeze_heap=freeze_heap)
        else:
            loop = build_control_loop(
                settings, tank, arm, backend=backend, planner=planner, obstacles=obstacles
            )
        # Everything opened is closed whatever fails later, newest first: the loop (park,
        # torque off) before the 3D view, the recorder and the database.
        async with contextlib.AsyncExitStack() as stack:
            settings.data_dir.mkdir(parents=True, exist_ok=True)
            store = MissionStore(settings.data_dir / "missions.sqlite")
            stack.callback(store.close)
            if planner is not None:
                stack.push_async_callback(asyncio.to_thread, planner.close)
            interrupted = store.recover_after_restart()
            if interrupted:
                log.warning("missions interrupted by a restart (not resumed): %s", interrupted)
            recorder = (
                Recorder(
                    settings.data_dir / "recordings",
                    on_failure=lambda error: _RecorderFeed.report_failure(loop, error),
                    on_recovered=lambda path: _RecorderFeed.report_recovered(loop, path),
                    extras=recording_extras(settings, tank, arm, loop.gains),
                )
                if settings.record
                else None
            )
            if recorder is not None:
                # Started (its run file created) only once the loop holds the arm, below;
                # stopped after the loop, so the shutdown park is recorded.
                stack.push_async_callback(asyncio.to_thread, recorder.stop)
                feeder = _RecorderFeed(recorder, loop)
                feeder.start()
                stack.push_async_callback(asyncio.to_thread, feeder.stop)
                loop.add_sink(feeder.put)
            scene: SceneView | None = None
            if settings.scene:
                scene = SceneView(
                    arm,
                    tank,
                    loop.latest,
                    host=settings.host,
                    port=settings.viser_port,
                    carriage_m=settings.carriage_m,
                    obstacles=obstacles,
                    planner=planner,
                )
                await asyncio.to_thread(scene.start)
                stack.push_async_callback(asyncio.to_thread, scene.stop)
                # The latest mission's inspection results on the walls, across restarts.
                latest = await asyncio.to_thread(_latest_inspections, store)
                if latest is not None:
                    scene.show_inspections(*latest)
            if settings.foxglove_port is not None:
                from server.foxglove_live import FoxgloveLive

                live = FoxgloveLive(
                    FoxgloveView(tank, arm.urdf_path, settings.carriage_m),
                    host=settings.host,
                    port=settings.foxglove_port,
                )
                await asyncio.to_thread(live.start)
                stack.push_async_callback(asyncio.to_thread, live.stop)
                loop.add_sink(live.put)
                app.state.foxglove = live
            if planner is not None:
                # Its process's start (imports, collision model) before the loop's real time.
                await asyncio.to_thread(planner.wait_ready)
            if freeze_heap:
                gc.collect()
                gc.freeze()
                stack.callback(gc.unfreeze)
                log.info("heap frozen before the loop starts: %d objects", gc.get_freeze_count())
            await asyncio.to_thread(loop.start)
            stack.push_async_callback(asyncio.to_thread, loop.stop)
            if recorder is not None:
                # Snapshots since the loop started are queued; a start that failed before
                # here (serial port, 3D view) leaves no empty recording behind.
                await asyncio.to_thread(recorder.start)
            console = Console(
                settings=settings,
                tank=tank,
                arm=arm,
                loop=loop,
                gate=Gatekeeper(settings.token, settings.lease_ttl_s),
                store=store,
                recorder=recorder,
                obstacles=obstacles,
                scene=scene,
                planner=planner,
                aio_loop=asyncio.get_running_loop(),
                recordings=RecordingIndex(
                    settings.data_dir / "recordings", settings.data_dir / "reports"
                ),
            )
            app.state.console = console
            runner = asyncio.create_task(_mission_runner(console))
            try:
                yield
            finally:
                runner.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await runner

    app = FastAPI(
        title="RoboShip console",
        version="0.1.0",
        description="Steer the RoboShip inspection arm to wall setpoints in a ballast tank. "
        "Watching is open; commands need the console token, motion commands also the lease.",
        lifespan=lifespan,
    )
    _install_errors(app)
    hosts = list(settings.allowed_hosts)
    if (
        settings.host not in ("127.0.0.1", "localhost", "::1", "0.0.0.0")
        and settings.host not in hosts
    ):
        hosts.append(settings.host)
    # Also covers the WebSocket handshake (CORS does not); a rebinding page gets 400.
    app.add_middleware(TrustedHosts, allowed_hosts=hosts)
    from server.routes import router

    app.include_router(router)
    _problem_media_types(app)
    if (WEB_DIR / "index.html").is_file():
        app.mount("/static", StaticFiles(directory=WEB_DIR), name="static")

        @app.get("/", include_in_schema=False)
        def index() -> FileResponse:
            return FileResponse(WEB_DIR / "index.html")

    else:
        # The operator page is not built yet: send the operator to the API docs.
        @app.get("/", include_in_schema=False)
        def index_docs() -> RedirectResponse:
            return RedirectResponse("/docs")

    # FastAPI builds each route's parameter fields lazily, on the first request or OpenAPI
    # call, inside ``warnings.catch_warnings()``, which is process-global and not
    # thread-safe: built on a request thread while the loop, the 3D view or the recorder
    # enter and leave their own, a warning FastAPI meant to silence escapes (seen as a
    # collection error in a clean-clone CI run). Build them here, on the constructing
    # thread, before any of those threads exist; this also proves the document generates.
    app.openapi()
    return app


def _install_errors(app: FastAPI) -> None:
    """Every error as RFC 9457 problem details; the mapping of typed errors to statuses is
    in one place, :func:`server.errors.install_problem_handlers`."""
    from server.errors import install_problem_handlers

    install_problem_handlers(app)


def _problem_media_types(app: FastAPI) -> None:
    """The OpenAPI document says what is sent: error answers (4xx, 5xx) are
    ``application/problem+json`` (FastAPI files a ``responses=`` model under the route's
    JSON media type)."""
    from server.errors import PROBLEM_MEDIA_TYPE

    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = generate()
            for operations in schema.get("paths", {}).values():
                for operation in operations.values():
                    for code, answer in operation.get("responses", {}).items():
                        content = answer.get("content", {})
                        if code[:1] in ("4", "5") and "application/json" in content:
                            content[PROBLEM_MEDIA_TYPE] = content.pop("application/json")
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


async def _mission_runner(console: Console) -> None:
    """Missions, one at a time, each run by :class:`server.mission_run.MissionRun` (the
    same runner ``simulate`` uses), driven here at 20 Hz from the loop's snapshots and
    events; the store records each point's start and verdict as they come."""
    while True:
        mission_id = await console.mission_queue.get()
        mission = await asyncio.to_thread(console.store.get, mission_id)
        if mission is None or mission_id in console.cancelled:
            continue
        await asyncio.to_thread(console.store.start, mission_id)
        # IK and the obstacle check for every point, once, off the event loop; with a
        # carriage, each at its stop, visited stop by stop.
        planned, order = await asyncio.to_thread(_plan_points, console, mission_id, mission.points)
        run = MissionRun(
            planned, setpoint_prefix=f"{mission_id}-{console.next_setpoint_id()}", order=order
        )
        mark = console.loop.events_since(0)[0]
        wall_clock: dict[int, datetime] = {}
        while not run.done:
            if mission_id in console.cancelled:
                run.cancel()
            mark, events = console.loop.events_since(mark)
            for command in run.step(console.loop.latest(), events):
                console.loop.submit(command)
            console.mission_progress[mission_id] = {
                "phase": run.phase,
                "point": run.current_index,
                "carriage_target_m": run.carriage_target_m,
                "moves": run.moves,
                "travel_m": round(run.travel_m, 3),
            }
            for progress in run.take_progress():  # in order: a start before its verdict
                if isinstance(progress, PointStarted):
                    wall_clock[progress.index] = datetime.now(UTC)
                    await asyncio.to_thread(console.store.point_started, mission_id, progress.index)
                else:
                    result = _point_result(progress, wall_clock.get(progress.index))
                    record = _inspection(console, mission.points, progress, result)
                    await asyncio.to_thread(
                        functools.partial(
                            console.store.record_result,
                            mission_id,
                            progress.index,
                            result,
                            inspection=record.to_dict(),
                        )
                    )
                    if console.scene is not None:
                        console.scene.add_inspection(mission_id, record)
            if not run.done:
                await asyncio.sleep(0.05)
        if run.final != "cancelled":  # a cancel is recorded by the route
            await asyncio.to_thread(console.store.finish, mission_id, run.final)


def _inspection(
    console: Console,
    points: Sequence[MissionPoint],
    outcome: PointOutcome,
    result: PointResult,
) -> InspectionRecord:
    """The point's inspection record: where it is, where the carriage stood, the verdict."""
    carriage_m = carriage_now_m(console.loop.latest(), console.settings.carriage_m, console.tank)
    return build_record(
        points[outcome.index],
        outcome,
        tank=console.tank,
        carriage_m=carriage_m,
        started_at=None if result.started_at is None else result.started_at.isoformat(),
        finished_at=None if result.finished_at is None else result.finished_at.isoformat(),
    )


def _latest_inspections(store: MissionStore) -> tuple[str, list[InspectionRecord]] | None:
    """The newest mission with inspection records, and its records."""
    for mission in store.list(limit=20):
        rows = store.inspections(mission.id)
        if rows:
            return mission.id, records_from_dicts(rows)
    return None


def _plan_points(
    console: Console, mission_id: str, points: Sequence[MissionPoint]
) -> tuple[list[PlannedPoint], list[int] | None]:
    """The points resolved (with a carriage: each with the arm mounted at its stop), and
    the visiting order (``None``: the mission's)."""
    if console.loop.mount is not None:
        return _plan_points_by_stop(console, mission_id, points)
    mount = console.mount()
    data = mount.arm.create_data()
    planned = []
    for p in points:
        target, error = None, ""
        try:
            # With the planner the loop plans each point from where the arm is when the
            # point's turn comes (its goal branches decide what is collision-free).
            obstacles = mount.obstacles if console.planner is None else None
            target = wall_target(
                console.tank, mount.arm, data, p.wall, p.u_m, p.v_m, obstacles=obstacles
            )
        except (InvalidTargetError, UnreachableTargetError) as exc:
            error = str(exc)
        planned.append(
            PlannedPoint(
                wall=p.wall, u_m=p.u_m, v_m=p.v_m, dwell_s=p.dwell_s, target=target, error=error
            )
        )
    return planned, None


def _plan_points_by_stop(
    console: Console, mission_id: str, points: Sequence[MissionPoint]
) -> tuple[list[PlannedPoint], list[int]]:
    plan = console.stop_plans.get(mission_id)
    if plan is None or abs(plan.start_m - console.mount().carriage_m) > 1e-6:
        # Made where the carriage no longer stands (or lost with a restart): again.
        plan = console.plan_stops([(p.wall, p.u_m, p.v_m) for p in points])
        console.stop_plans[mission_id] = plan
    planned = []
    for i, p in enumerate(points):
        stop = plan.stop_of[i]
        target, error = None, plan.reasons[i] or "no carriage stop reaches it"
        if stop is not None:
            mount = mount_at(console.tank, console.arm, stop)
            try:
                target = wall_target(
                    console.tank, mount.arm, mount.arm.create_data(), p.wall, p.u_m, p.v_m
                )
                error = ""
            except (InvalidTargetError, UnreachableTargetError) as exc:
                error = str(exc)
        planned.append(
            PlannedPoint(
                wall=p.wall,
                u_m=p.u_m,
                v_m=p.v_m,
                dwell_s=p.dwell_s,
                target=target,
                error=error,
                carriage_m=stop,
            )
        )
    refused = [i for i in range(len(points)) if plan.stop_of[i] is None]
    return planned, [*plan.order, *refused]


_POINT_STATE = {
    Outcome.REACHED: PointState.REACHED,
    Outcome.STALLED: PointState.STALLED,
    Outcome.FAILED: PointState.FAILED,
}


def _point_result(outcome: PointOutcome, started: datetime | None) -> PointResult:
    return PointResult(
        state=_POINT_STATE[outcome.outcome],
        reached=outcome.outcome is Outcome.REACHED,
        time_to_margin_s=outcome.time_to_margin_s,
        # The errors when the magnet latched, inside the margin; after the dwell the
        # magnet has pulled the tool onto the wall (latch_offset_m).
        residual_m=outcome.residual_m,
        orientation_error_deg=outcome.orientation_error_deg,
        latch_offset_m=outcome.latch_offset_m,
        within_small_stroke=outcome.within_small_stroke,
        alarms=outcome.alarms,
        started_at=started,
        finished_at=datetime.now(UTC),
        detail=outcome.detail,
    )
