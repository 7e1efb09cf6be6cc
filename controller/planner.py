"""The global planner: a collision-free, time-parametrised joint path to a wall setpoint.

Above the impedance law (the report, appendix C.4: a local approach stops in local
minima; "a path planner could be considered as an appropriate solution"):

1. **Goals** (:mod:`controller.goals`): the IK branches of the setpoint, clear of every
   obstacle with the setpoint wall released, each with its pre-pose
   ``pre_distance_m`` out along the wall normal and a clear straight last leg, ranked.
2. **Transit**, for the goals in rank order: first the straight joint-space segment from
   the start to the pre-pose (planner ``"direct"``); else OMPL's RRTConnect in the 6-D
   joint space (``"ompl:RRTConnect"``). J6 is planned too: it swings the tool body,
   the largest capsule, about an axis across it, and the MX-28 follows a position goal
   anyway. States are valid with clearance ``>= clearance_margin_m`` beyond the class
   margins (nothing released: the transit ends at the pre-pose, where the setpoint wall is
   still an obstacle); motions are checked by :meth:`CollisionModel.segment_clear`
   (conservative advancement, certified down to ``resolution_rad``).
3. **Shortcut** (deterministic, each shortcut re-checked): greedy (from each vertex to
   the farthest one it sees), then seeded random shortcuts between points on the path.
4. **Time parametrisation** with ruckig: each straight segment is a rest-to-rest,
   jerk-limited motion of the path parameter, so the timed path lies exactly on the
   checked segments (a spline through the vertices would cut corners that were never
   checked), under per-joint speed, acceleration and jerk limits
   (:class:`PlannerLimits`), sampled every ``sample_period_s``.
5. **Park** path from the pre-pose to :data:`controller.park.PARK_Q_RAD` the same way (a
   smaller budget), or ``None``.

A start inside the margin (the arm measured at a wall it just latched on, say) may
leave: within ``escape_radius_rad`` (max-norm) of the start the states only need the
start's own clearance (so a path never goes deeper into the margin than it began).
The goal end is symmetric: a pre-pose inside the transit margin (near a wall with a
pipe, where the arm must come close to things to reach the wall at all; the goals
accept one down to the goal margin, :class:`~controller.goals.GoalParams`) is arrived
at with the states within ``escape_radius_rad`` of it needing only
``min(margin, its clearance)``, never less than ``goal_margin_m`` (what the goal and
the last leg keep). Where both balls cover a state, the lower threshold applies;
outside both, the full margin. The park path leaves that pre-pose the same way.

Deterministic for a (seed, start, point): OMPL's random numbers are reseeded (under a
module lock) before each search, the searches end on their first solution or on a cap
of state checks, and the shortcuts draw from a numpy generator seeded by ``seed``. The
time budget only decides *whether* a search that hits it fails.

Refusals (:class:`~controller.errors.UnreachableTargetError`) say which: "no IK branch
within the joint limits", "every branch collides: nearest pair …", "no straight
approach", or "no collision-free path found in X s from the present pose".
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou
from ruckig import InputParameter, Result, Ruckig, Trajectory

from controller.collision import CollisionData, CollisionModel, Release
from controller.errors import InvalidTargetError, UnreachableTargetError
from controller.goals import GoalCandidate, GoalParams, find_goals
from controller.j2guard import GuardParams, LossGuard, PathVerdict, sample_path
from controller.model import NQ, ArmModel
from controller.park import PARK_Q_RAD
from controller.path import JointPath, Plan
from controller.target import Target

FloatArray = npt.NDArray[np.float64]

#: OMPL's seed generator is global: reseeding and searching happen under this lock.
_OMPL_LOCK = threading.Lock()
ou.setLogLevel(ou.LogLevel.LOG_WARN)  # no "Info:" lines on stdout (the CLI prints JSON)


@dataclass(frozen=True, kw_only=True)
class PlannerLimits:
    """Limits and tuning of the planner. Validated at construction (ValueError naming the
    field).

    Attributes:
        velocity_rad_s: Joint speed limit of the timed path [rad/s], > 0. 1.5 rad/s, a
            third of the MX-106's 4.7 rad/s no-load speed: the law tracks it within
            0.8 cm (measured up to 2 rad/s with its path clock never slowing,
            docs/controller.md), and it meets the issue's median time to the margin
            (≤ 1.5 × the direct approach's 3 s): ``campaign --n 20 --seed 1`` gave a
            median of 7.7 s at 0.5 rad/s, 5.1 s at 1.0 and 4.5 s at 1.5, every accepted
            point reached, no collision, no overload. The path keeps 3 cm from every
            surface, and the transit stops at each corner of it.
        acceleration_rad_s2: Joint acceleration limit [rad/s²], > 0. 3 rad/s²: the top
            speed in 0.5 s; the arm's inertia at J2 (≈ 0.5 kg·m² stretched out) then
            asks ≈ 1.5 N·m beyond gravity, a tenth of the pair's torque.
        jerk_rad_s3: Joint jerk limit [rad/s³], > 0 (5: the acceleration in 0.2 s, no
            torque steps for the law to chase).
        clearance_margin_m: Clearance kept along the transit beyond the class margins of
            :class:`~controller.avoidance.AvoidanceParams` (1 cm each), so ≥ 3 cm from
            every surface [m], >= 0: the law tracks the path with a leash of a few
            centimetres, and it is the repulsion, not a collision, that meets a lag.
        goal_margin_m: Clearance at the goal and along the last leg beyond the class
            margins, setpoint wall released [m], >= 0 (smaller: a setpoint may lie
            near a pipe or the rail).
        resolution_rad: Finest step of the motion checks (max-norm) [rad], > 0. With
            ``Σ ρ_j`` = 2.99 m/rad for this arm, a step moves no link point more than
            6 mm; the checks keep half of that (3 mm) as slack at the sampled states,
            so the path between them is certified (see
            :meth:`~controller.collision.CollisionModel.segment_clear`).
        sample_period_s: Sampling of the timed path [s], > 0.
        approach_speed_m_s: Speed of the law's straight last leg, for the estimate [m/s].
        escape_radius_rad: Around a start inside the margin, the states only need the
            start's clearance within this distance (max-norm) [rad], >= 0; around a
            pre-pose inside it, that pre-pose's (never less than ``goal_margin_m``).
        park_budget_s: Search budget of the park path [s], > 0.
        shortcut_attempts: Random shortcuts tried after the greedy pass, >= 0.
        max_state_checks: State checks per OMPL search at most (the deterministic end of
            a search that does not connect), >= 1.
        limit_margin_rad: Distance of the search bounds from the joint limits [rad].
        j2_guard: The joint-2 guard (issue 18, :mod:`controller.j2guard`), or ``None``
            (off, the default: it refuses most wall points of this arm, see
            ``docs/server.md``). On, every sample of the transit (but near the start,
            where the arm already is) and of the last leg must be a pose one J2 servo
            holds, directly or by the degraded mode's fold; a transit that is not is
            planned again within the guard's direct bound, and a goal branch whose last
            leg is not is skipped; with no such path, the point is refused ("no path
            that one J2 servo could hold all the way").
    """

    velocity_rad_s: float = 1.5
    acceleration_rad_s2: float = 3.0
    jerk_rad_s3: float = 5.0
    clearance_margin_m: float = 0.02
    goal_margin_m: float = 0.005
    resolution_rad: float = 0.002
    sample_period_s: float = 0.01
    approach_speed_m_s: float = 0.25
    escape_radius_rad: float = 0.3
    park_budget_s: float = 0.25
    shortcut_attempts: int = 40
    max_state_checks: int = 20_000
    limit_margin_rad: float = 0.05
    j2_guard: GuardParams | None = None

    def __post_init__(self) -> None:
        for name in (
            "velocity_rad_s",
            "acceleration_rad_s2",
            "jerk_rad_s3",
            "resolution_rad",
            "sample_period_s",
            "approach_speed_m_s",
            "park_budget_s",
        ):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        for name in (
            "clearance_margin_m",
            "goal_margin_m",
            "escape_radius_rad",
            "limit_margin_rad",
        ):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if self.shortcut_attempts < 0 or self.max_state_checks < 1:
            raise ValueError("shortcut_attempts must be >= 0 and max_state_checks >= 1")


# --------------------------------------------------------------------------- validity


@dataclass(frozen=True)
class _Ball:
    """Within ``radius`` (max-norm) of ``center`` the states need only ``relaxed``."""

    center: FloatArray
    radius: float
    relaxed: float

    def contains(self, q: FloatArray) -> bool:
        return float(np.max(np.abs(q - self.center))) <= self.radius

    def interval(self, qa: FloatArray, d: FloatArray) -> tuple[float, float]:
        """The part ``[t0, t1]`` of ``qa + t d``, t in [0, 1], inside the ball (per
        joint, ``|qa + t d − center| <= R`` is an interval; so is their intersection);
        empty if ``t0 >= t1``."""
        t0, t1 = 0.0, 1.0
        for j in range(NQ):
            lo = self.center[j] - self.radius - qa[j]
            hi = self.center[j] + self.radius - qa[j]
            if abs(d[j]) < 1e-15:
                if lo > 0.0 or hi < 0.0:
                    return 1.0, 0.0
                continue
            a, b = sorted((lo / d[j], hi / d[j]))
            t0, t1 = max(t0, a), min(t1, b)
        return t0, t1


class _Validity:
    """State and motion validity for one search: clearance ``>= margin`` (plus the
    resolution slack at sampled states), relaxed within the escape radius of a start
    that is inside the margin (to the start's own clearance, or ``start_floor_m`` if
    that is higher) and of an end (the pre-pose) inside it (to the end's clearance, never
    below ``end_floor_m``). Where both balls apply, the lower threshold."""

    def __init__(
        self,
        collision: CollisionModel,
        data: CollisionData,
        q_start: FloatArray,
        limits: PlannerLimits,
        margin_m: float,
        release: Release | None = None,
        *,
        start_floor_m: float = -math.inf,
        q_end: FloatArray | None = None,
        end_floor_m: float = 0.0,
    ) -> None:
        self.collision = collision
        self.data = data
        self.q_start = q_start
        self.resolution = limits.resolution_rad
        self.slack = collision.resolution_slack_m(limits.resolution_rad)
        self.margin = margin_m
        self.release = release
        needed = margin_m + self.slack
        radius = limits.escape_radius_rad
        self.balls: list[_Ball] = []
        c0 = collision.clearance(data, q_start, release=release)
        self.start_clearance = c0
        self.escape = radius if c0 < needed else 0.0
        # Inside the ball: no deeper than the start (2 slacks: the start itself passes).
        self.relaxed = min(margin_m, max(start_floor_m, c0 - 2.0 * self.slack))
        if self.escape > 0.0:
            self.balls.append(_Ball(q_start, radius, self.relaxed))
        self.end_clearance = math.inf
        self.end_relaxed = margin_m
        if q_end is not None:
            ce = collision.clearance(data, q_end, release=release)
            self.end_clearance = ce
            if ce < needed and radius > 0.0:
                self.end_relaxed = min(margin_m, max(end_floor_m, ce - 2.0 * self.slack))
                self.balls.append(
                    _Ball(np.array(q_end, dtype=np.float64), radius, self.end_relaxed)
                )
        self.checks = 0

    def threshold(self, q: FloatArray) -> float:
        out = self.margin
        for ball in self.balls:
            if ball.contains(q):
                out = min(out, ball.relaxed)
        return out

    def state(self, q: FloatArray) -> bool:
        self.checks += 1
        return (
            self.collision.clearance(self.data, q, release=self.release)
            >= self.threshold(q) + self.slack
        )

    def motion(self, qa: FloatArray, qb: FloatArray) -> bool:
        self.checks += 1
        if not self.balls:
            return self._clear(qa, qb, self.margin)
        # Split the segment where it enters or leaves a ball; each piece between two
        # cuts lies inside the same balls throughout (each ball's part is an interval),
        # so its threshold is the one at its middle.
        d = qb - qa
        cuts = {0.0, 1.0}
        for ball in self.balls:
            t0, t1 = ball.interval(qa, d)
            if t0 < t1:
                cuts.update((t0, t1))
        ts = sorted(cuts)
        for s, e in itertools.pairwise(ts):
            if e - s <= 1e-12:
                continue
            inside = [b.relaxed for b in self.balls if _in_interval(b.interval(qa, d), s, e)]
            m = min([self.margin, *inside])
            if not self._clear(qa + s * d, qa + e * d, m):
                return False
        return True

    def _clear(self, qa: FloatArray, qb: FloatArray, margin: float) -> bool:
        return self.collision.segment_clear(
            self.data, qa, qb, margin, self.resolution, release=self.release
        )

    def path(self, qs: Sequence[FloatArray]) -> bool:
        return all(self.motion(a, b) for a, b in itertools.pairwise(qs))


def _in_interval(interval: tuple[float, float], s: float, e: float) -> bool:
    """Whether the piece ``[s, e]`` (between two cuts) lies in ``interval``."""
    t0, t1 = interval
    return t0 < t1 and t0 <= 0.5 * (s + e) <= t1


class _HoldValidity(_Validity):
    """:class:`_Validity` with the joint-2 guard's direct bound on every state (and on the
    motions, sampled at the guard's ``sample_rad``), but within ``free_radius_rad`` of the
    start and ``goal_radius_rad`` of the end: a replan that keeps the transit where one
    J2 servo holds the arm without a fold (:meth:`LossGuard.holds_directly`, one RNEA:
    checked before the clearance)."""

    def __init__(
        self,
        guard: LossGuard,
        collision: CollisionModel,
        data: CollisionData,
        q_start: FloatArray,
        limits: PlannerLimits,
        margin_m: float,
        *,
        q_end: FloatArray,
        end_floor_m: float,
    ) -> None:
        super().__init__(
            collision, data, q_start, limits, margin_m, q_end=q_end, end_floor_m=end_floor_m
        )
        self.guard = guard
        gp = guard.params
        self.free = ((q_start, gp.free_radius_rad), (np.array(q_end), gp.goal_radius_rad))

    def holds(self, q: FloatArray) -> bool:
        if any(float(np.max(np.abs(q - c))) <= r for c, r in self.free):
            return True
        return self.guard.holds_directly(q)

    def state(self, q: FloatArray) -> bool:
        if not self.holds(q):
            self.checks += 1
            return False
        return super().state(q)

    def motion(self, qa: FloatArray, qb: FloatArray) -> bool:
        if not all(self.holds(q) for q in sample_path((qa, qb), self.guard.params.sample_rad)):
            self.checks += 1
            return False
        return super().motion(qa, qb)


# --------------------------------------------------------------------------- search


def _state_q(state: ob.State) -> FloatArray:
    return np.array([state[i] for i in range(NQ)], dtype=np.float64)


class _MotionValidator(ob.MotionValidator):
    def __init__(self, si: ob.SpaceInformation, validity: _Validity) -> None:
        super().__init__(si)
        self._validity = validity

    def checkMotion(self, s1: ob.State, s2: ob.State, *rest: object) -> bool:
        return self._validity.motion(_state_q(s1), _state_q(s2))


def _rrt_connect(
    arm: ArmModel,
    validity: _Validity,
    q_start: FloatArray,
    q_goal: FloatArray,
    limits: PlannerLimits,
    budget_s: float,
    seed: int,
    clock: Callable[[], float] = time.thread_time,
) -> list[FloatArray] | None:
    """RRTConnect from ``q_start`` to ``q_goal`` in the joint box, within ``budget_s`` of
    ``clock``; the vertices, or None."""
    if budget_s <= 0.0:
        return None
    with _OMPL_LOCK:
        level = ou.getLogLevel()
        ou.setLogLevel(ou.LogLevel.LOG_NONE)  # "changing seed now": we mean to
        ou.RNG.setSeed(max(1, seed))
        ou.setLogLevel(level)
        space = ob.RealVectorStateSpace(NQ)
        bounds = ob.RealVectorBounds(NQ)
        lo = np.minimum(arm.q_min_rad + limits.limit_margin_rad, np.minimum(q_start, q_goal))
        hi = np.maximum(arm.q_max_rad - limits.limit_margin_rad, np.maximum(q_start, q_goal))
        for j in range(NQ):
            bounds.setLow(j, float(lo[j]))
            bounds.setHigh(j, float(hi[j]))
        space.setBounds(bounds)
        si = ob.SpaceInformation(space)
        si.setStateValidityChecker(lambda s: validity.state(_state_q(s)))
        motion = _MotionValidator(si, validity)
        si.setMotionValidator(motion)
        si.setup()
        pdef = ob.ProblemDefinition(si)
        start, goal = si.allocState(), si.allocState()
        for j in range(NQ):
            start[j] = float(q_start[j])
            goal[j] = float(q_goal[j])
        pdef.setStartAndGoalStates(start, goal)
        planner = og.RRTConnect(si)
        planner.setProblemDefinition(pdef)
        planner.setup()
        deadline = clock() + budget_s
        cap = validity.checks + limits.max_state_checks
        ptc = ob.PlannerTerminationCondition(lambda: validity.checks > cap or clock() > deadline)
        status = planner.solve(ptc)
        solved = str(status) == "Exact solution"
        path = pdef.getSolutionPath() if solved else None
        out = (
            None
            if path is None
            else [_state_q(path.getState(k)) for k in range(path.getStateCount())]
        )
        # Break the reference cycles through the C++ objects now, not at exit.
        si.setStateValidityChecker(lambda s: False)
        planner.clear()
        pdef.clearSolutionPaths()
        del motion
    if out is None:
        return None
    out[0], out[-1] = q_start.copy(), q_goal.copy()
    return out


def _segment_time_s(d: FloatArray, limits: PlannerLimits) -> float:
    """Rest-to-rest time of a straight segment ``d`` under the speed and acceleration
    limits (trapezoid or triangle of the slowest joint; jerk ignored: for ranking)."""
    span = float(np.max(np.abs(d)))
    v, a = limits.velocity_rad_s, limits.acceleration_rad_s2
    if span <= v * v / a:
        return 2.0 * math.sqrt(span / a)
    return span / v + v / a


def _path_time_s(qs: Sequence[FloatArray], limits: PlannerLimits) -> float:
    return sum(_segment_time_s(b - a, limits) for a, b in itertools.pairwise(qs))


def _shortcut(
    qs: list[FloatArray],
    validity: _Validity,
    limits: PlannerLimits,
    rng: np.random.Generator,
) -> list[FloatArray]:
    """Greedy then random shortcuts, each one re-checked with ``validity``; a random
    shortcut is kept only if it saves time (the timed path stops at every vertex, so
    trading one corner for two can cost more than it saves)."""
    path = [qs[0]]
    i = 0
    while i < len(qs) - 1:
        j = len(qs) - 1
        while j > i + 1 and not validity.motion(qs[i], qs[j]):
            j -= 1
        path.append(qs[j])
        i = j
    duration = _path_time_s(path, limits)
    for _ in range(limits.shortcut_attempts):
        if len(path) < 3:
            break
        lengths = np.array([np.linalg.norm(b - a) for a, b in itertools.pairwise(path)])
        cum = np.concatenate([[0.0], np.cumsum(lengths)])
        s0, s1 = np.sort(rng.uniform(0.0, cum[-1], 2))
        k0 = min(int(np.searchsorted(cum, s0, side="right")) - 1, len(path) - 2)
        k1 = min(int(np.searchsorted(cum, s1, side="right")) - 1, len(path) - 2)
        if k1 <= k0:
            continue  # both on one segment: nothing to cut
        a = path[k0] + (s0 - cum[k0]) / max(lengths[k0], 1e-12) * (path[k0 + 1] - path[k0])
        b = path[k1] + (s1 - cum[k1]) / max(lengths[k1], 1e-12) * (path[k1 + 1] - path[k1])
        # Snap a cut point onto a vertex it nearly touches (no 1 mm segments to stop on).
        if float(np.max(np.abs(a - path[k0]))) < 0.05:
            a = path[k0]
        if float(np.max(np.abs(b - path[k1 + 1]))) < 0.05:
            b = path[k1 + 1]
        new = _drop_duplicates([*path[: k0 + 1], a, b, *path[k1 + 1 :]])
        new_duration = _path_time_s(new, limits)
        if new_duration < duration - 0.05 and validity.motion(a, b):
            path, duration = new, new_duration
    return path


def _drop_duplicates(qs: list[FloatArray]) -> list[FloatArray]:
    out = [qs[0]]
    for q in qs[1:]:
        if float(np.max(np.abs(q - out[-1]))) > 1e-9:
            out.append(q)
    if len(out) == 1:
        out.append(qs[-1])
    return out


# --------------------------------------------------------------------------- timing


def time_parametrise(
    vertices: Sequence[npt.ArrayLike], limits: PlannerLimits, *, arm: ArmModel | None = None
) -> JointPath:
    """A timed path through ``vertices`` along the straight segments between them,
    stopping at each vertex: each segment is a rest-to-rest, jerk-limited ruckig profile
    of its path parameter with the joints' limits scaled onto it (the joint that needs
    longest sets the pace), sampled every ``limits.sample_period_s`` plus each vertex.

    ``arm`` (optional) caps the limits at the URDF's joint speed limits.
    """
    qs = [np.asarray(v, dtype=np.float64).reshape(NQ) for v in vertices]
    if not qs:
        raise ValueError("a path needs at least one vertex")
    v_max = np.full(NQ, limits.velocity_rad_s)
    if arm is not None:
        v_max = np.minimum(v_max, arm.v_max_rad_s)
    a_max = np.full(NQ, limits.acceleration_rad_s2)
    j_max = np.full(NQ, limits.jerk_rad_s3)
    t_all: list[float] = [0.0]
    q_all: list[FloatArray] = [qs[0]]
    dq_all: list[FloatArray] = [np.zeros(NQ)]
    otg = Ruckig(1)
    for qa, qb in itertools.pairwise(qs):
        d = qb - qa
        span = np.abs(d)
        if float(span.max()) < 1e-12:
            continue
        moving = span > 1e-12
        inp = InputParameter(1)
        inp.current_position = [0.0]
        inp.target_position = [1.0]
        inp.max_velocity = [float(np.min(v_max[moving] / span[moving]))]
        inp.max_acceleration = [float(np.min(a_max[moving] / span[moving]))]
        inp.max_jerk = [float(np.min(j_max[moving] / span[moving]))]
        traj = Trajectory(1)
        result = otg.calculate(inp, traj)
        if result not in (Result.Working, Result.Finished):
            raise RuntimeError(f"ruckig could not time a segment: {result}")
        duration = float(traj.duration)
        n = max(1, math.ceil(duration / limits.sample_period_s - 1e-9))
        t0 = t_all[-1]
        for k in range(1, n + 1):
            t = duration * k / n
            s, ds, _ = traj.at_time(t)
            s_k = 1.0 if k == n else float(s[0])
            t_all.append(t0 + t)
            q_all.append(qa + s_k * d)
            dq_all.append((0.0 if k == n else float(ds[0])) * d)
    return JointPath(t_s=np.array(t_all), q_rad=np.array(q_all), dq_rad_s=np.array(dq_all))


# --------------------------------------------------------------------------- plan


def _transit(
    arm: ArmModel,
    validity: _Validity,
    q_start: FloatArray,
    q_goal: FloatArray,
    limits: PlannerLimits,
    budget_s: float,
    seed: int,
    clock: Callable[[], float] = time.thread_time,
) -> tuple[list[FloatArray], str] | None:
    """The shortened vertex list from ``q_start`` to ``q_goal`` and its planner's name."""
    if validity.motion(q_start, q_goal):
        return [q_start, q_goal], "direct"
    if not validity.state(q_goal):
        return None
    found = _rrt_connect(arm, validity, q_start, q_goal, limits, budget_s, seed, clock)
    if found is None:
        return None
    rng = np.random.default_rng(seed)
    return _shortcut(found, validity, limits, rng), "ompl:RRTConnect"


def plan_to_target(
    arm: ArmModel,
    collision: CollisionModel,
    target: Target,
    q_start_rad: npt.ArrayLike,
    *,
    time_budget_s: float = 1.0,
    seed: int = 0,
    limits: PlannerLimits | None = None,
    data: pin.Data | None = None,
    collision_data: CollisionData | None = None,
    exclude_branches: Sequence[str] = (),
    goal_params: GoalParams | None = None,
    clock: Callable[[], float] = time.thread_time,
) -> Plan:
    """A collision-free, timed path from ``q_start_rad`` to ``target``'s pre-pose, with
    the goal, the last leg and the park path (see the module docstring).

    Args:
        arm: The arm, mounted where ``collision`` expects it.
        collision: The compartment's collision model.
        target: A validated wall setpoint (:func:`controller.target.wall_target`).
        q_start_rad: The measured pose [rad], shape (6,).
        time_budget_s: Planning time budget [s] (goals, searches and park together).
        seed: Seed of the searches and shortcuts.
        limits: Limits and tuning.
        data: The caller's ``pin.Data`` (a fresh one if None).
        collision_data: The caller's collision data (a fresh one if None).
        exclude_branches: Goal branches not to use (a replan after a stall in one).
        goal_params: Goal search and ranking; by default with the margins of ``limits``.
        clock: The budget's clock: by default the CPU time of the planning thread, so a
            busy machine makes a plan slower, never worse (a wall-clock budget failed
            plans on a loaded CI machine that a quiet one found). ``plan_time_s`` is
            wall time.

    Raises:
        InvalidTargetError: ``q_start_rad`` is not six finite numbers, or the target's
            point is not finite.
        UnreachableTargetError: No goal branch (the reason says why), every branch
            excluded, or no collision-free path within the budget.
    """
    t_begin, t_begin_wall = clock(), time.perf_counter()
    lim = PlannerLimits() if limits is None else limits
    q_start = np.asarray(q_start_rad, dtype=np.float64)
    if q_start.shape != (NQ,) or not np.all(np.isfinite(q_start)):
        raise InvalidTargetError(
            f"must be {NQ} finite joint angles [rad], got {np.asarray(q_start_rad).tolist()}",
            field="q_start_rad",
        )
    for name in ("p_desired_world_m", "y_desired_world", "p_wall_world_m", "normal_world"):
        value = np.asarray(getattr(target, name), dtype=np.float64)
        if value.shape != (3,) or not np.all(np.isfinite(value)):
            raise InvalidTargetError("must be three finite numbers", field=name)
    if not (math.isfinite(time_budget_s) and time_budget_s > 0.0):
        raise ValueError(f"time_budget_s must be finite and > 0, got {time_budget_s}")
    data = arm.create_data() if data is None else data
    cdata = collision.create_data() if collision_data is None else collision_data
    gp = goal_params or GoalParams(
        goal_margin_m=lim.goal_margin_m,
        pre_margin_m=lim.clearance_margin_m,
        limit_margin_rad=lim.limit_margin_rad,
        resolution_rad=lim.resolution_rad,
    )
    search = find_goals(arm, collision, target, q_start, data=data, collision_data=cdata, params=gp)
    if not search.candidates:
        raise search.refusal(target)
    excluded = set(exclude_branches)
    candidates = [c for c in search.candidates if c.goal.branch not in excluded]
    where = f"{target.wall} at u={target.u_m:.3f} m, v={target.v_m:.3f} m"
    if not candidates:
        raise UnreachableTargetError(
            f"{where}: no goal branch left: {', '.join(sorted(excluded))} excluded after a "
            "stall and there is no other; move the carriage or pick another point",
            residual_m=0.0,
            residual_rad=0.0,
        )
    validity = _Validity(collision, cdata, q_start, lim, lim.clearance_margin_m)
    chosen: tuple[GoalCandidate, list[FloatArray], str] | None = None
    # Never below what the goal and the last leg keep (nor the planner's own goal margin).
    floor = max(gp.goal_margin_m, lim.goal_margin_m)
    guard = (
        None
        if lim.j2_guard is None
        else LossGuard(arm, collision, lim.j2_guard, data=data, collision_data=cdata)
    )
    #: Collision-free paths the joint-2 guard refused (one per goal branch).
    held_back: list[tuple[str, PathVerdict]] = []
    guard_note = ""
    for rank, cand in enumerate(candidates):
        if guard is not None:
            # The last leg first (a few samples): the transit must arrive at a pose that
            # holds, and the law flies the leg free until the magnet latches.
            leg = guard.check_path(cand.leg_q_rad, tolerate_start=False)
            if not leg.ok:
                held_back.append(("on the last leg to the wall", leg))
                continue
        validity = _Validity(
            collision,
            cdata,
            q_start,
            lim,
            lim.clearance_margin_m,
            q_end=cand.q_pre_rad,
            end_floor_m=floor,
        )
        last = rank == len(candidates) - 1
        remaining = time_budget_s - (clock() - t_begin) - lim.park_budget_s
        share = remaining if last else max(0.6 * remaining, 0.1)
        found = _transit(
            arm, validity, q_start, cand.q_pre_rad, lim, share, seed + 7919 * rank, clock
        )
        if found is not None and guard is not None:
            verdict = guard.check_path(found[0])
            guard_note = "held"
            if not verdict.ok:
                # Plan again with every state (outside the start's and the pre-pose's
                # balls) one J2 servo holds without a fold; the result is judged again.
                held = _HoldValidity(
                    guard,
                    collision,
                    cdata,
                    q_start,
                    lim,
                    lim.clearance_margin_m,
                    q_end=cand.q_pre_rad,
                    end_floor_m=floor,
                )
                remaining = time_budget_s - (clock() - t_begin) - lim.park_budget_s
                share = remaining if last else 0.6 * remaining
                again = _transit(
                    arm, held, q_start, cand.q_pre_rad, lim, share, seed + 7919 * rank + 1, clock
                )
                second = None if again is None else guard.check_path(again[0])
                if again is not None and second is not None and second.ok:
                    found, guard_note = again, "replanned"
                else:
                    held_back.append(("in the transit", verdict if second is None else second))
                    found = None
        if found is not None:
            chosen = (cand, found[0], found[1])
            break
        if clock() - t_begin > time_budget_s - lim.park_budget_s:
            break
    if chosen is None and held_back:
        assert lim.j2_guard is not None
        part, first = held_back[0]
        peak, direct = lim.j2_guard.peak_nm, lim.j2_guard.direct_bound_nm
        raise UnreachableTargetError(
            f"{where}: no path that one J2 servo could hold all the way: for "
            f"{len(held_back)} of {len(candidates)} goal branch(es) the way passes a pose where "
            "a lost J2 servo would drop the arm (no collision-free path around it found); on "
            f"the best branch, {part}, {first.describe(peak, direct)}; move the carriage along "
            "the rail or pick another point",
            residual_m=0.0,
            residual_rad=0.0,
        )
    if chosen is None:
        elapsed = clock() - t_begin
        start_note = (
            f" (the start is inside the margin: clearance {validity.start_clearance * 100:.1f} cm)"
            if validity.escape > 0.0
            else ""
        )
        raise UnreachableTargetError(
            f"{where}: no collision-free path found in {elapsed:.2f} s of planning from the "
            "present pose"
            f"{start_note} to any of {len(candidates)} goal branch(es); move the arm clear "
            "or the carriage along the rail, or pick another point",
            residual_m=0.0,
            residual_rad=0.0,
        )
    cand, vertices, planner_name = chosen
    transit = time_parametrise(vertices, lim, arm=arm)
    # The park path from the pre-pose, clear by the same margin; None if not found.
    park_validity = _Validity(
        collision, cdata, cand.q_pre_rad, lim, lim.clearance_margin_m, start_floor_m=floor
    )
    q_park = np.array(PARK_Q_RAD, dtype=np.float64)
    park_budget = max(min(lim.park_budget_s, time_budget_s - (clock() - t_begin)), 0.05)
    park_found = _transit(
        arm, park_validity, cand.q_pre_rad, q_park, lim, park_budget, seed + 1, clock
    )
    park = None if park_found is None else time_parametrise(park_found[0], lim, arm=arm)
    # Figures: clearance over the timed transit (every sample; the segments between are
    # certified) and the last leg (wall released); the tool path for the preview.
    transit_clear = min(collision.clearance(cdata, q) for q in transit.q_rad)
    min_clearance = min(transit_clear, cand.leg_clearance_m)
    tool = [arm.forward(data, q).translation.copy() for q in transit.q_rad]
    tool += [arm.forward(data, q).translation.copy() for q in cand.leg_q_rad[1:]]
    alternatives = tuple(c.goal for c in candidates if c is not cand)
    return Plan(
        goal=cand.goal,
        q_pre_rad=cand.q_pre_rad,
        pre_distance_m=cand.pre_distance_m,
        transit=transit,
        park=park,
        min_clearance_m=float(min_clearance),
        plan_time_s=float(time.perf_counter() - t_begin_wall),
        estimated_time_s=float(transit.duration_s + cand.pre_distance_m / lim.approach_speed_m_s),
        tool_path_world_m=np.array(tool),
        alternatives=alternatives,
        planner=planner_name,
        j2_guard=guard_note,
    )


def plan_joint_move(
    arm: ArmModel,
    collision: CollisionModel,
    q_start_rad: npt.ArrayLike,
    q_goal_rad: npt.ArrayLike,
    *,
    time_budget_s: float = 1.0,
    seed: int = 0,
    limits: PlannerLimits | None = None,
    collision_data: CollisionData | None = None,
    clock: Callable[[], float] = time.thread_time,
) -> JointPath | None:
    """A collision-free, timed joint-space path from ``q_start_rad`` to the configuration
    ``q_goal_rad`` (a direct move if it is clear, else RRTConnect and shortcuts, as a
    transit), or ``None`` if none is found within the budget (or the goal is not clear).

    For moves to a pose rather than a wall point (issue 18: to a pose one joint-2 servo
    can hold). The clearances are the transit's (``limits.clearance_margin_m``, relaxed
    near a start inside it, never below ``limits.goal_margin_m`` near the goal).
    """
    lim = PlannerLimits() if limits is None else limits
    q_start = np.asarray(q_start_rad, dtype=np.float64).reshape(NQ)
    q_goal = np.asarray(q_goal_rad, dtype=np.float64).reshape(NQ)
    cdata = collision.create_data() if collision_data is None else collision_data
    validity = _Validity(
        collision,
        cdata,
        q_start,
        lim,
        lim.clearance_margin_m,
        q_end=q_goal,
        end_floor_m=lim.goal_margin_m,
    )
    found = _transit(arm, validity, q_start, q_goal, lim, time_budget_s, seed, clock)
    return None if found is None else time_parametrise(found[0], lim, arm=arm)
