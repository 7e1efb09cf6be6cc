"""Where to stand: the carriage stops along the rail from which a wall point is reachable.

The arm reaches under a metre of a three-metre compartment from one carriage position;
this module searches the carriage travel for the stops a point can be planned from. It
is cheap where it can be: the stops of a grid over the travel are tried nearest the
preferred one first, and only those whose base is within the arm's reach of the point
(a distance, no IK); at each, first the IK reachability of the point
(:func:`controller.target.wall_target`) and its collision-free goal branches
(:func:`controller.goals.goal_configurations`), a few hundred milliseconds at most;
only where both pass, a full plan (:func:`controller.planner.plan_to_target`), until
one succeeds.

Pure: no threads; every stop's model, collision model and datas are built once, on
first use, and kept (:class:`StandFinder` is not thread-safe: one per thread).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.collision import CollisionData, CollisionModel
from controller.errors import InvalidTargetError, UnreachableTargetError
from controller.goals import goal_configurations
from controller.model import ArmModel
from controller.park import PARK_Q_RAD
from controller.planner import PlannerLimits, plan_to_target
from controller.tank import Tank
from controller.target import Target, wall_target

FloatArray = npt.NDArray[np.float64]

#: Spacing of the carriage stops searched along the travel [m].
STAND_STEP_M = 0.05
#: Margin on the sampled reach of the arm before a stop is skipped unseen [m].
REACH_MARGIN_M = 0.05


def reach_radius_m(arm: ArmModel, samples: int = 3000, seed: int = 0) -> float:
    """How far the tool frame gets from the arm's base over the joint ranges [m]
    (sampled; a point farther than this plus a margin is out of reach unseen)."""
    rng = np.random.default_rng(seed)
    data = arm.create_data()
    lo = np.maximum(arm.q_min_rad, -math.pi)
    hi = np.minimum(arm.q_max_rad, math.pi)
    base = np.asarray(arm.T_world_base.translation)
    best = 0.0
    for _ in range(samples):
        q = lo + (hi - lo) * rng.random(lo.shape[0])
        p = np.asarray(arm.forward(data, q).translation)
        best = max(best, float(np.linalg.norm(p - base)))
    return best


@dataclass(frozen=True)
class _Stop:
    carriage_m: float
    arm: ArmModel
    data: pin.Data
    collision: CollisionModel
    collision_data: CollisionData


@dataclass(frozen=True, kw_only=True)
class Stand:
    """The answer for one wall point.

    Attributes:
        wall: Wall name.
        u_m: First wall coordinate [m].
        v_m: Second wall coordinate [m].
        tried_m: The stops tried, in order [m] (within reach of the point).
        carriage_m: The stop nearest the preferred one from which the planner found a
            collision-free plan [m]; ``None`` if none did.
        target: The point's setpoint at that stop, with its plan from ``q_start_rad``.
        reason: Why there is none (the refusal at the preferred stop), else ``""``.
    """

    wall: str
    u_m: float
    v_m: float
    tried_m: tuple[float, ...]
    carriage_m: float | None
    target: Target | None
    reason: str = ""

    @property
    def reachable(self) -> bool:
        """Some stop has a plan."""
        return self.carriage_m is not None


def travel_stops(tank: Tank, step_m: float = STAND_STEP_M) -> tuple[float, ...]:
    """A grid of carriage stops over the travel [m], both ends included."""
    if not (math.isfinite(step_m) and step_m > 0.0):
        raise ValueError(f"step_m must be positive, got {step_m}")
    lo, hi = tank.carriage.travel_min_m, tank.carriage.travel_max_m
    n = max(math.floor((hi - lo) / step_m + 1e-9), 0)
    stops = [lo + k * step_m for k in range(n + 1)]
    if hi - stops[-1] > 1e-9:
        stops.append(hi)
    return tuple(round(s, 6) for s in stops)


class StandFinder:
    """Finds where to stand for wall points in one tank, with one arm.

    Args:
        arm: The arm (any mounting; it is re-mounted at each stop).
        tank: The compartment.
        step_m: Spacing of the stops searched [m].
        extra_stops_m: Stops searched besides the grid (the current one, say) [m].
        time_budget_s: Planning budget per stop tried [s].
        seed: Planner seed.
        limits: Planner limits.
    """

    def __init__(
        self,
        arm: ArmModel,
        tank: Tank,
        *,
        step_m: float = STAND_STEP_M,
        extra_stops_m: Sequence[float] = (),
        time_budget_s: float = 1.0,
        seed: int = 0,
        limits: PlannerLimits | None = None,
    ) -> None:
        self.arm = arm
        self.tank = tank
        self.time_budget_s = time_budget_s
        self.seed = seed
        self.limits = limits
        stops = set(travel_stops(tank, step_m))
        for s in extra_stops_m:
            tank.T_world_base(s)  # validates: finite, on the travel
            stops.add(round(float(s), 6))
        self.stops_m: tuple[float, ...] = tuple(sorted(stops))
        self._stops: dict[float, _Stop] = {}
        self.reach_m = reach_radius_m(arm) + REACH_MARGIN_M

    def stop(self, carriage_m: float) -> _Stop:
        """The model, collision model and datas at ``carriage_m`` (built once)."""
        key = round(float(carriage_m), 6)
        stop = self._stops.get(key)
        if stop is None:
            arm = self.arm.with_base(self.tank.T_world_base(key))
            collision = CollisionModel.build(arm, self.tank, key)
            stop = _Stop(key, arm, arm.create_data(), collision, collision.create_data())
            self._stops[key] = stop
        return stop

    def goal_ok(self, carriage_m: float, wall: str, u_m: float, v_m: float) -> Target | None:
        """The point's setpoint at ``carriage_m`` if its IK and goal check pass, else None.

        Raises:
            InvalidTargetError: The point is not on the wall (at every stop alike).
        """
        stop = self.stop(carriage_m)
        try:
            target = wall_target(self.tank, stop.arm, stop.data, wall, u_m, v_m)
            goal_configurations(
                stop.arm,
                stop.collision,
                target,
                PARK_Q_RAD,
                data=stop.data,
                collision_data=stop.collision_data,
            )
        except UnreachableTargetError:
            return None
        return target

    def plan_at(
        self, carriage_m: float, target: Target, q_start_rad: npt.ArrayLike = PARK_Q_RAD
    ) -> Target:
        """``target`` planned at ``carriage_m`` from ``q_start_rad``.

        Raises:
            UnreachableTargetError: No collision-free plan.
        """
        stop = self.stop(carriage_m)
        plan = plan_to_target(
            stop.arm,
            stop.collision,
            target,
            np.asarray(q_start_rad, dtype=np.float64),
            data=stop.data,
            collision_data=stop.collision_data,
            time_budget_s=self.time_budget_s,
            seed=self.seed,
            limits=self.limits,
        )
        return replace(target, plan=plan)

    def within_reach(self, wall: str, u_m: float, v_m: float) -> tuple[float, ...]:
        """The searched stops whose arm base is within reach of the point [m], ascending.

        Raises:
            InvalidTargetError: The point is not on the wall.
        """
        p, _ = self.tank.point_on_wall(wall, u_m, v_m)
        out = []
        for s in self.stops_m:
            base = np.asarray(self.tank.T_world_base(s).translation)
            if float(np.linalg.norm(np.asarray(p) - base)) <= self.reach_m:
                out.append(s)
        return tuple(out)

    def goal_stops(self, wall: str, u_m: float, v_m: float) -> tuple[float, ...]:
        """Every searched stop whose goal check passes for the point [m], ascending (the
        whole travel: seconds; :meth:`find` stops at the first that plans).

        Raises:
            InvalidTargetError: The point is not on the wall.
        """
        return tuple(
            s
            for s in self.within_reach(wall, u_m, v_m)
            if self.goal_ok(s, wall, u_m, v_m) is not None
        )

    def find(
        self,
        wall: str,
        u_m: float,
        v_m: float,
        *,
        prefer_m: float | None = None,
        q_start_rad: npt.ArrayLike = PARK_Q_RAD,
        max_plans: int = 4,
        exclude_m: Sequence[float] = (),
    ) -> Stand:
        """Where to stand for (wall, u, v): the stops within reach, nearest ``prefer_m``
        first (``None``: the stop under the point along the rail); at each the goal
        check, and where it passes a plan from ``q_start_rad``; the first that plans (at
        most ``max_plans`` plans tried). ``exclude_m``: stops not to try (already
        refused, say).

        Raises:
            InvalidTargetError: The point is not on the wall (NaN, off it, in an opening).
        """
        if prefer_m is None:
            prefer_m = self._under(wall, u_m, v_m)
        prefer = float(prefer_m)
        skip = {round(float(x), 6) for x in exclude_m}
        stops = [s for s in self.within_reach(wall, u_m, v_m) if s not in skip]
        reason = "no carriage stop along the travel reaches it with a collision-free pose"
        tried: list[float] = []
        plans = 0
        for s in sorted(stops, key=lambda c: (abs(c - prefer), c)):
            if plans >= max_plans:
                break
            tried.append(s)
            target = self.goal_ok(s, wall, u_m, v_m)
            if target is None:
                continue
            plans += 1
            try:
                planned = self.plan_at(s, target, q_start_rad)
            except UnreachableTargetError as exc:
                reason = str(exc)
                continue
            return Stand(
                wall=wall, u_m=u_m, v_m=v_m, tried_m=tuple(tried), carriage_m=s, target=planned
            )
        return Stand(
            wall=wall,
            u_m=u_m,
            v_m=v_m,
            tried_m=tuple(tried),
            carriage_m=None,
            target=None,
            reason=reason,
        )

    def _under(self, wall: str, u_m: float, v_m: float) -> float:
        """The stop whose arm base is nearest the point along the rail [m]."""
        p, _ = self.tank.point_on_wall(wall, u_m, v_m)
        base0 = np.asarray(self.tank.T_world_base(self.stops_m[0]).translation)
        offset = float(p[0] - base0[0])
        lo, hi = self.stops_m[0], self.stops_m[-1]
        return min(max(lo + offset, lo), hi)


def refusal_with_stand(message: str, stand: Stand, here_m: float) -> str:
    """A refusal at ``here_m`` that names where the point can be reached from."""
    if stand.carriage_m is None:
        return f"{message}; no carriage stop along the rail reaches it either"
    if abs(stand.carriage_m - here_m) < 1e-6:
        return message
    return f"{message}; reachable from carriage {stand.carriage_m:.2f} m"


__all__ = [
    "STAND_STEP_M",
    "InvalidTargetError",
    "Stand",
    "StandFinder",
    "refusal_with_stand",
    "travel_stops",
]
