"""The console's one planner: global paths for wall setpoints, off the loop thread.

:class:`Planner` owns one worker thread, its own ``pin.Data`` and collision data, and
plans with :func:`controller.planner.plan_to_target` (IK branches, OMPL in joint space,
time parametrisation). Everything that needs a path goes through it, one request at a
time, so two planners never fight for the two cores the console has:

* ``POST /api/setpoint`` and ``GET /api/plan`` wait for the answer on a route thread (a
  refusal is a 422 before anything moves);
* the control loop submits a request (a mission point, a plan whose start the arm has
  left, a replan after a stall) and polls its future once per tick; it never waits for it
  on its own thread (in lock-step it waits between ticks, simulated time stopped);
* ``roboship plan``, ``simulate`` and ``campaign`` call :meth:`Planner.plan` directly.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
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
    from controller.planner import PlannerLimits

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: Planning time budget of one request [s] (the issue's goal: p95 ≤ 1 s).
PLAN_BUDGET_S = 1.0
#: A plan is used as it is if the arm is this close to its start (max over joints) [rad];
#: farther, the loop plans again from the measured pose.
START_TOLERANCE_RAD = 0.05


def default_enabled(mode: str) -> bool:
    """Planning is on by default in ``improved`` mode, off in ``seed`` mode (the report's
    direct approach)."""
    return mode == "improved"


class Planner:
    """Plans for one arm in one tank at one carriage position, on its own thread.

    Args:
        arm: The arm model (shared, never modified).
        tank: The compartment.
        carriage_m: Carriage position on the rail [m] (``None``: the tank's default).
        time_budget_s: Planning budget of one request [s].
        seed: Seed of the planner (plans are deterministic for a seed, start and point).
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
    ) -> None:
        self.arm = arm
        self.tank = tank
        self.time_budget_s = time_budget_s
        self.seed = seed
        self.limits = limits
        # Imported here: OMPL loads only in a console that plans.
        from controller.collision import CollisionModel

        self.collision = CollisionModel.build(arm, tank, carriage_m)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
        self._local = threading.local()
        self._closed = False

    def _datas(self) -> tuple[pin.Data, CollisionData]:
        """This thread's ``pin.Data`` and collision data (each thread owns its own)."""
        datas = getattr(self._local, "datas", None)
        if datas is None:
            datas = (self.arm.create_data(), self.collision.create_data())
            self._local.datas = datas
        return datas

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
