"""Where to stand: the carriage stops along the rail from which a wall point is reachable.

The arm reaches under a metre of a three-metre compartment from one carriage position;
this module searches the carriage travel for the stops a point can be planned from. It
is cheap where it can be: the stops of a grid over the travel are tried nearest the
preferred one first, and only those whose base is within the arm's reach of the point
(a distance, no IK); at each, the point's collision-free goal branches
(:func:`controller.goals.goal_configurations`, after the IK check of
:func:`controller.target.wall_target`, which does not veto: its one IK is a knife edge
at the edge of the reach, the goal search's structured guesses decide), a few hundred
milliseconds at most;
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
from controller.errors import UnreachableTargetError
from controller.goals import goal_configurations
from controller.model import ArmModel
from controller.park import PARK_Q_RAD
from controller.planner import PlannerLimits, plan_to_target
from controller.tank import Tank
from controller.target import Target, unverified_wall_target, wall_target

FloatArray = npt.NDArray[np.float64]

#: Spacing of the carriage stops searched along the travel [m].
STAND_STEP_M = 0.1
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
        reason: Why there is none (the last planner refusal, or the stops that had no
            collision-free pose), else ``""``.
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
        # Goal checks done: (stop, wall, u, v) → the setpoint there, or None.
        self._goals: dict[tuple[float, str, float, float], Target | None] = {}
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
        """The point's setpoint at ``carriage_m`` if its goal check passes, else None (its
        ``q_ik_rad`` from :func:`~controller.target.wall_target`, or where that IK misses,
        the best goal's).

        Raises:
            InvalidTargetError: The point is not on the wall (at every stop alike).
        """
        stop = self.stop(carriage_m)
        key = (stop.carriage_m, wall, float(u_m), float(v_m))
        if key in self._goals:
            return self._goals[key]
        try:
            target: Target | None = wall_target(self.tank, stop.arm, stop.data, wall, u_m, v_m)
        except UnreachableTargetError:
            # Its one IK is a knife edge at the edge of the reach; the goal search's
            # structured guesses decide (and their best goal is the evidence).
            target = None
        try:
            goals = goal_configurations(
                stop.arm,
                stop.collision,
                unverified_wall_target(self.tank, wall, u_m, v_m) if target is None else target,
                PARK_Q_RAD,
                data=stop.data,
                collision_data=stop.collision_data,
            )
        except UnreachableTargetError:
            self._goals[key] = None
            return None
        if target is None:
            target = replace(
                unverified_wall_target(self.tank, wall, u_m, v_m), q_ik_rad=goals[0].q_rad.copy()
            )
        self._goals[key] = target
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
        max_checks: int | None = None,
    ) -> Stand:
        """Where to stand for (wall, u, v): the stops within reach, nearest ``prefer_m``
        first (``None``: the stop under the point along the rail); at each the goal
        check, and where it passes a plan from ``q_start_rad``; the first that plans (at
        most ``max_plans`` plans tried). ``exclude_m``: stops not to try (already
        refused, say). ``max_checks``: goal checks at most (``None``: every stop within
        reach).

        Raises:
            InvalidTargetError: The point is not on the wall (NaN, off it, in an opening).
        """
        if prefer_m is None:
            prefer_m = self._under(wall, u_m, v_m)
        prefer = float(prefer_m)
        skip = {round(float(x), 6) for x in exclude_m}
        stops = [s for s in self.within_reach(wall, u_m, v_m) if s not in skip]
        reason: str | None = None  # the last planner refusal, if a plan was tried
        tried: list[float] = []
        plans = 0
        for s in sorted(stops, key=lambda c: (abs(c - prefer), c)):
            if plans >= max_plans or (max_checks is not None and len(tried) >= max_checks):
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
        if reason is None and tried:
            of = f" of the {len(stops)} within the arm's reach" if len(tried) < len(stops) else ""
            reason = (
                f"no pose reaching it clear of the obstacles at the {len(tried)} stops tried{of}, "
                f"{min(tried):.2f}-{max(tried):.2f} m"
            )
        elif reason is None:
            reason = f"farther than the arm's reach ({self.reach_m:.2f} m) from every stop"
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


# --- missions by stop ------------------------------------------------------------------------

#: A point is tried from another point's stop within this distance along the rail [m].
GROUP_WINDOW_M = 0.5
#: Goal checks per point when a mission is grouped by stop: the stops within 0.6 m of
#: the one under the point (a second or two per point; the whole travel takes ten).
PLAN_STOP_CHECKS = 12


@dataclass(frozen=True, kw_only=True)
class StopPlan:
    """A mission's points grouped by carriage stop.

    Attributes:
        stops_m: The stops in visiting order [m].
        stop_of: Per point (mission order): its stop [m], or ``None`` when no stop
            reaches it.
        order: The points' indices in visiting order (stop by stop; within a stop, the
            mission's order); the refused ones are not in it.
        reasons: Per point: why no stop reaches it, else ``""``.
        plan_time_s: Per point: the estimated time of its planned transit and approach
            from the rest pose at its stop [s] (``None`` for a refused point).
        start_m: Where the carriage stood when the plan was made [m].
        moves: Carriage moves (a first stop where it stands is no move).
        travel_m: Carriage travel over the mission [m].
    """

    stops_m: tuple[float, ...]
    stop_of: tuple[float | None, ...]
    order: tuple[int, ...]
    reasons: tuple[str, ...]
    plan_time_s: tuple[float | None, ...]
    start_m: float
    moves: int
    travel_m: float

    def points_at(self, stop_m: float) -> tuple[int, ...]:
        """The points visited at ``stop_m``, in visiting order."""
        return tuple(i for i in self.order if self.stop_of[i] == stop_m)


def plan_stops(
    finder: StandFinder,
    points: Sequence[tuple[str, float, float]],
    start_m: float,
    *,
    window_m: float = GROUP_WINDOW_M,
) -> StopPlan:
    """Group ``points`` (wall, u, v) by carriage stop: fewest moves, then shortest travel.

    Each point's own stop is where :meth:`StandFinder.find` plans it from (nearest the
    point). Those stops are the candidates; a point is also covered by another candidate
    within ``window_m`` whose goal check passes for it (the loop plans it from the
    measured pose when its turn comes). A greedy cover picks the stop that serves the most
    points not yet served (ties: nearest the start), then each point goes to the chosen
    stop that serves it nearest its own; the stops are visited in one sweep along the rail
    from the end nearer ``start_m`` (for stops on a line, the shortest travel that visits
    them all).

    Raises:
        InvalidTargetError: A point is not on its wall.
    """
    stands = [finder.find(w, u, v, max_checks=PLAN_STOP_CHECKS) for w, u, v in points]
    own = [s.carriage_m for s in stands]
    candidates = sorted({c for c in own if c is not None})
    serves: dict[float, set[int]] = {c: set() for c in candidates}
    for i, (w, u, v) in enumerate(points):
        mine = own[i]
        if mine is None:
            continue
        for c in candidates:
            if c == mine or (
                abs(c - mine) <= window_m + 1e-9 and finder.goal_ok(c, w, u, v) is not None
            ):
                serves[c].add(i)
    chosen: list[float] = []
    todo = {i for i, c in enumerate(own) if c is not None}
    while todo:
        best = max(candidates, key=lambda c: (len(serves[c] & todo), -abs(c - start_m)))
        chosen.append(best)
        todo -= serves[best]
    stop_of: list[float | None] = []
    for i, mine in enumerate(own):
        if mine is None:
            stop_of.append(None)
            continue
        stop_of.append(min((c for c in chosen if i in serves[c]), key=lambda c: abs(c - mine)))
    used = sorted({c for c in stop_of if c is not None})
    if used and abs(used[-1] - start_m) < abs(used[0] - start_m):
        used.reverse()
    order = tuple(i for c in used for i in range(len(points)) if stop_of[i] == c)
    travel = 0.0
    here = start_m
    moves = 0
    for c in used:
        if abs(c - here) > 1e-9:
            moves += 1
            travel += abs(c - here)
            here = c
    plan_time = tuple(
        None if s.target is None or s.target.plan is None else s.target.plan.estimated_time_s
        for s in stands
    )
    return StopPlan(
        stops_m=tuple(used),
        stop_of=tuple(stop_of),
        order=order,
        reasons=tuple(s.reason if s.carriage_m is None else "" for s in stands),
        plan_time_s=plan_time,
        start_m=float(start_m),
        moves=moves,
        travel_m=round(travel, 6),
    )
