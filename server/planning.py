"""The console's one planner: global paths for wall setpoints, off the loop thread.

:class:`Planner` owns one worker — a thread, or in the console a process of its own —
with its own ``pin.Data`` and collision data, and plans with
:func:`controller.planner.plan_to_target` (IK branches, OMPL in joint space, time
parametrisation). Everything that needs a path goes through it, one request at a time,
so two planners never fight for the two cores the console has:

* ``POST /api/setpoint`` and ``GET /api/plan`` wait for the answer on a route thread (a
  refusal is a 422 before anything moves);
* the control loop submits a request (a mission point, a plan whose start the arm has
  left, a replan after a stall) and polls its future once per tick; it never waits for it
  on its own thread (in lock-step it waits between ticks, simulated time stopped);
* ``roboship plan``, ``simulate`` and ``campaign`` call :meth:`Planner.plan` directly.

Why a process in the console (``process=True``): planning is up to a second of Python
(the OMPL validity callbacks, the IK), and a thread of the console's process shares the
GIL with the control loop. Measured on the 2-core VM with the loop in real time (100 Hz)
and a planner thread planning back to back for 8 s: 71 overruns against 3 without
planning, tick period p99 46 ms against 13 ms. In a process the loop does not wait for
the planner's GIL at all (the figures with it are in the README's benchmarks). Plans,
targets and the planner's errors pickle (``controller/errors.py`` rebuilds keyword-built
errors).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import threading
from collections.abc import Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.model import ArmModel
from controller.tank import Tank
from controller.target import Target

if TYPE_CHECKING:
    from controller.collision import CollisionData
    from controller.path import GoalConfiguration, JointPath
    from controller.planner import PlannerLimits
    from controller.stand import Stand, StandFinder, StopPlan

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: Planning time budget of one request [s] (the issue's goal: p95 ≤ 1 s).
PLAN_BUDGET_S = 1.0
#: ``nice`` increment of the planner's process (the loop's process keeps 0). Low enough
#: that the planner is not starved by other busy processes on the console PC (the page's
#: browser, a CI machine's neighbours: at 10 a plan took seconds more on a loaded machine),
#: high enough that the loop's process wins when both want one core. The plan's budget
#: is CPU time (:func:`controller.planner.plan_to_target`): starving delays, never fails.
PLANNER_NICE = 5
#: A plan is used as it is if the arm is this close to its start (max over joints) [rad];
#: farther, the loop plans again from the measured pose.
START_TOLERANCE_RAD = 0.05


def j2_guard_limits(limits: PlannerLimits | None = None) -> PlannerLimits:
    """``limits`` (default: :class:`~controller.planner.PlannerLimits`) with the joint-2
    guard on (:mod:`controller.j2guard`) at one MX-106's peak and holding torques
    (:data:`hardware.servos.MX106_PEAK_NM`, :data:`hardware.servos.MX106_HOLD_NM`)."""
    from controller.j2guard import GuardParams
    from controller.planner import PlannerLimits
    from hardware.servos import MX106_HOLD_NM, MX106_PEAK_NM

    base = PlannerLimits() if limits is None else limits
    guard = GuardParams(peak_nm=MX106_PEAK_NM, hold_nm=MX106_HOLD_NM)
    return replace(base, j2_guard=guard)


def default_enabled(mode: str) -> bool:
    """Planning is on by default in ``improved`` mode, off in ``seed`` mode (the report's
    direct approach)."""
    return mode == "improved"


# --- the worker process's side -------------------------------------------------------------------

_WORKER: Planner | None = None


def _start_worker(
    tank: Tank,
    urdf_path: str,
    T_world_base: FloatArray,
    carriage_m: float | None,
    time_budget_s: float,
    seed: int,
    limits: PlannerLimits | None,
) -> None:
    """The worker process's planner: the same arm, tank and carriage as the console's,
    at a lower CPU priority than the console (on a 2-core PC the control loop comes
    first; a plan may take a little longer). It ignores SIGINT: a Ctrl-C in the terminal
    reaches the whole process group, and the console, which stops the pool as it shuts
    down, is the one to answer it (the worker printed a KeyboardInterrupt traceback)."""
    global _WORKER
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(OSError):
        os.nice(PLANNER_NICE)
    arm = ArmModel.load(urdf_path, T_world_base=pin.SE3(T_world_base))
    _WORKER = Planner(arm, tank, carriage_m, time_budget_s=time_budget_s, seed=seed, limits=limits)


def _remount_in_worker(carriage_m: float) -> float:
    assert _WORKER is not None, "the planner process was not initialised"
    _WORKER._remount(carriage_m)
    return carriage_m


def _stand_in_worker(wall: str, u_m: float, v_m: float, prefer_m: float | None) -> Stand:
    assert _WORKER is not None, "the planner process was not initialised"
    return _WORKER.where_to_stand(wall, u_m, v_m, prefer_m)


def _stops_in_worker(points: tuple[tuple[str, float, float], ...], start_m: float) -> StopPlan:
    assert _WORKER is not None, "the planner process was not initialised"
    return _WORKER.plan_stops(points, start_m)


def _plan_in_worker(
    target: Target, q_start_rad: FloatArray, exclude_branches: tuple[str, ...]
) -> Target:
    assert _WORKER is not None, "the planner process was not initialised"
    return _WORKER.plan(target, q_start_rad, exclude_branches=exclude_branches)


def _move_in_worker(q_start_rad: FloatArray, q_goal_rad: FloatArray) -> JointPath | None:
    assert _WORKER is not None, "the planner process was not initialised"
    return _WORKER.plan_move(q_start_rad, q_goal_rad)


def _goals_in_worker(target: Target) -> tuple[GoalConfiguration, ...]:
    assert _WORKER is not None, "the planner process was not initialised"
    return _WORKER.goals(target)


def _ready() -> bool:
    return _WORKER is not None


class Planner:
    """Plans for one arm in one tank at one carriage position, on its own worker.

    Args:
        arm: The arm model (shared, never modified).
        tank: The compartment.
        carriage_m: Carriage position on the rail [m] (``None``: the tank's default).
        time_budget_s: Planning budget of one request [s].
        seed: Seed of the planner (plans are deterministic for a seed, start and point).
        limits: Planner limits (``None``: :class:`controller.planner.PlannerLimits`).
        process: Plan in a worker process of its own (the console: the loop thread then
            never waits for the planner's GIL) instead of a thread. Its start (imports,
            the collision model) runs in the background from construction on; the first
            request waits for it.
        j2_guard: Plan only paths one J2 servo could hold all the way (issue 18,
            :func:`j2_guard_limits`): ``limits`` with the guard on, at the MX-106's
            peak and holding torques.
    """

    def __init__(
        self,
        arm: ArmModel,
        tank: Tank,
        carriage_m: float | None = None,
        *,
        time_budget_s: float = PLAN_BUDGET_S,
        seed: int = 0,
        limits: PlannerLimits | None = None,
        process: bool = False,
        j2_guard: bool = False,
    ) -> None:
        self.arm = arm
        self.tank = tank
        self.time_budget_s = time_budget_s
        self.seed = seed
        self.limits = j2_guard_limits(limits) if j2_guard else limits
        limits = self.limits
        self.process = process
        # Imported here: OMPL loads only in a console that plans.
        from controller.collision import CollisionModel

        self.collision = CollisionModel.build(arm, tank, carriage_m)
        #: The carriage stop the planner plans for [m] (the latest asked for).
        self.carriage_m = self.collision.carriage_m
        self._executor: Executor
        if process:
            self._executor = ProcessPoolExecutor(
                max_workers=1,
                # spawn: the console's threads (loop, uvicorn) must not be forked.
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_start_worker,
                initargs=(
                    tank,
                    str(arm.urdf_path),
                    np.array(arm.T_world_base.homogeneous),
                    carriage_m,
                    time_budget_s,
                    seed,
                    limits,
                ),
            )
            # Start the process now, not at the first click (see :meth:`wait_ready`).
            self._started: Future[bool] | None = self._executor.submit(_ready)
        else:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
            self._started = None
        self._local = threading.local()
        self._closed = False
        self._stands: StandFinder | None = None

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Wait until the worker process has started (its imports and collision model: a
        few seconds of CPU the console's lifespan spends before the loop runs in real
        time, not beside it). Raises whatever the start raised."""
        if self._started is not None:
            self._started.result(timeout=timeout_s)

    def _datas(self) -> tuple[pin.Data, CollisionData]:
        """This thread's ``pin.Data`` and collision data (each thread owns its own), for
        the current mounting."""
        datas = getattr(self._local, "datas", None)
        if datas is None or datas[0] is not self.collision:
            datas = (self.collision, self.arm.create_data(), self.collision.create_data())
            self._local.datas = datas
        return datas[1], datas[2]

    def _remount(self, carriage_m: float) -> None:
        """Re-build the arm's mounting and the collision model at ``carriage_m`` [m] (on
        the worker: requests queued before it plan at the old stop, after it at the new)."""
        from controller.collision import CollisionModel

        arm = self.arm.with_base(self.tank.T_world_base(carriage_m))
        collision = CollisionModel.build(arm, self.tank, carriage_m)
        self.arm, self.collision = arm, collision

    def set_carriage(self, carriage_m: float) -> Future[float]:
        """Plan for the carriage at ``carriage_m`` [m] from now on: the worker re-mounts
        before the next request (never waited for on the caller's thread)."""
        if self._closed:
            raise RuntimeError("the planner is closed")
        self.carriage_m = float(carriage_m)
        if self.process:
            return self._executor.submit(_remount_in_worker, float(carriage_m))

        def remount() -> float:
            self._remount(float(carriage_m))
            return float(carriage_m)

        return self._executor.submit(remount)

    def plan(
        self,
        target: Target,
        q_start_rad: npt.ArrayLike,
        *,
        exclude_branches: Sequence[str] = (),
    ) -> Target:
        """``target`` with its :class:`~controller.path.Plan` from ``q_start_rad``, planned
        on the calling thread (for the CLI and tests; a console uses :meth:`submit`).

        Raises:
            UnreachableTargetError: No goal branch, or no collision-free path; the message
                says which and what to do.
        """
        from controller.planner import plan_to_target

        data, cdata = self._datas()
        plan = plan_to_target(
            self.arm,
            self.collision,
            target,
            np.asarray(q_start_rad, dtype=np.float64),
            data=data,
            collision_data=cdata,
            time_budget_s=self.time_budget_s,
            seed=self.seed,
            exclude_branches=tuple(exclude_branches),
            limits=self.limits,
        )
        return replace(target, plan=plan)

    def plan_move(self, q_start_rad: npt.ArrayLike, q_goal_rad: npt.ArrayLike) -> JointPath | None:
        """A collision-free timed path between two poses, on the calling thread
        (:func:`controller.planner.plan_joint_move`), or ``None``."""
        from controller.planner import plan_joint_move

        _, cdata = self._datas()
        return plan_joint_move(
            self.arm,
            self.collision,
            q_start_rad,
            q_goal_rad,
            time_budget_s=self.time_budget_s,
            seed=self.seed,
            limits=self.limits,
            collision_data=cdata,
        )

    def submit_move(
        self, q_start_rad: npt.ArrayLike, q_goal_rad: npt.ArrayLike
    ) -> Future[JointPath | None]:
        """:meth:`plan_move` on the planner's worker (the loop polls the future)."""
        if self._closed:
            raise RuntimeError("the planner is closed")
        qa = np.array(q_start_rad, dtype=np.float64)
        qb = np.array(q_goal_rad, dtype=np.float64)
        if self.process:
            return self._executor.submit(_move_in_worker, qa, qb)
        return self._executor.submit(self.plan_move, qa, qb)

    def goals(self, target: Target) -> tuple[GoalConfiguration, ...]:
        """The collision-free goal branches of ``target`` (each with a clear straight last
        leg), best first, on the calling thread: what a point needs whatever the start.

        Raises:
            UnreachableTargetError: None; the message says why.
        """
        from controller.goals import goal_configurations
        from controller.park import PARK_Q_RAD

        data, cdata = self._datas()
        return goal_configurations(
            self.arm, self.collision, target, PARK_Q_RAD, data=data, collision_data=cdata
        )

    def goals_waiting(self, target: Target) -> tuple[GoalConfiguration, ...]:
        """:meth:`goals` on the planner's worker, waited for (a route thread)."""
        if self._closed:
            raise RuntimeError("the planner is closed")
        if self.process:
            return self._executor.submit(_goals_in_worker, target).result()
        return self._executor.submit(self.goals, target).result()

    def submit(
        self,
        target: Target,
        q_start_rad: npt.ArrayLike,
        *,
        exclude_branches: Sequence[str] = (),
    ) -> Future[Target]:
        """Plan on the planner's thread; the future holds the planned target or the
        :class:`~controller.errors.UnreachableTargetError`."""
        if self._closed:
            raise RuntimeError("the planner is closed")
        q = np.array(q_start_rad, dtype=np.float64)
        if self.process:
            return self._executor.submit(_plan_in_worker, target, q, tuple(exclude_branches))
        return self._executor.submit(self.plan, target, q, exclude_branches=exclude_branches)

    def plan_waiting(
        self,
        target: Target,
        q_start_rad: npt.ArrayLike,
        *,
        exclude_branches: Sequence[str] = (),
    ) -> Target:
        """:meth:`submit` and wait (a route thread): one request at a time on the planner
        thread, whoever asks."""
        return self.submit(target, q_start_rad, exclude_branches=exclude_branches).result()

    # --- where to stand (controller/stand.py), on the worker: seconds of Python ----------------

    def _finder(self) -> StandFinder:
        from controller.stand import StandFinder

        if self._stands is None:
            self._stands = StandFinder(
                self.arm, self.tank, time_budget_s=self.time_budget_s, seed=self.seed
            )
        return self._stands

    def where_to_stand(
        self, wall: str, u_m: float, v_m: float, prefer_m: float | None = None
    ) -> Stand:
        """Where the carriage must stand for (wall, u, v), nearest ``prefer_m``
        (:meth:`controller.stand.StandFinder.find`), on the calling thread."""
        return self._finder().find(wall, u_m, v_m, prefer_m=prefer_m)

    def plan_stops(self, points: Sequence[tuple[str, float, float]], start_m: float) -> StopPlan:
        """``points`` grouped by carriage stop (:func:`controller.stand.plan_stops`), on
        the calling thread."""
        from controller.stand import plan_stops

        return plan_stops(self._finder(), points, start_m)

    def where_to_stand_waiting(
        self, wall: str, u_m: float, v_m: float, prefer_m: float | None = None
    ) -> Stand:
        """:meth:`where_to_stand` on the planner's worker, waited for (a route thread):
        in the console's process it would hold the GIL from the control loop for seconds."""
        if self._closed:
            raise RuntimeError("the planner is closed")
        if self.process:
            return self._executor.submit(_stand_in_worker, wall, u_m, v_m, prefer_m).result()
        return self._executor.submit(self.where_to_stand, wall, u_m, v_m, prefer_m).result()

    def plan_stops_waiting(
        self, points: Sequence[tuple[str, float, float]], start_m: float
    ) -> StopPlan:
        """:meth:`plan_stops` on the planner's worker, waited for."""
        if self._closed:
            raise RuntimeError("the planner is closed")
        pts = tuple((str(w), float(u), float(v)) for w, u, v in points)
        if self.process:
            return self._executor.submit(_stops_in_worker, pts, float(start_m)).result()
        return self._executor.submit(self.plan_stops, pts, float(start_m)).result()

    def close(self) -> None:
        """Finish the request under way, drop the queued ones."""
        self._closed = True
        self._executor.shutdown(wait=True, cancel_futures=True)


def plan_starts_near(target: Target, q_rad: npt.ArrayLike) -> bool:
    """The target's plan starts within :data:`START_TOLERANCE_RAD` of ``q_rad``."""
    if target.plan is None:
        return False
    gap = np.max(np.abs(target.plan.transit.q_start_rad - np.asarray(q_rad, dtype=np.float64)))
    return bool(gap <= START_TOLERANCE_RAD)
