"""The global planner: collision-free timed paths (checked densely, finer than the
motion-check resolution), the issue's scenario points, refusals with reasons,
determinism, the escape from a start inside the margin, the arrival at a pre-pose
inside it, and the timing."""

from __future__ import annotations

import itertools
import math
import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from controller.collision import CollisionData, CollisionModel, Release
from controller.errors import InvalidTargetError, UnreachableTargetError
from controller.model import ArmModel
from controller.park import PARK_Q_RAD
from controller.path import JointPath, Plan
from controller.planner import PlannerLimits, plan_to_target, time_parametrise
from controller.tank import Tank
from controller.target import Target, wall_target
from tests.controller.conftest import unchecked_target

Q_PARK = np.array(PARK_Q_RAD)
LIMITS = PlannerLimits()


def _dense(qa: np.ndarray, qb: np.ndarray, step_rad: float) -> np.ndarray:
    n = max(2, math.ceil(float(np.max(np.abs(qb - qa))) / step_rad) + 1)
    return qa + np.linspace(0.0, 1.0, n)[:, None] * (qb - qa)


def _min_clearance_along(
    cm: CollisionModel,
    data: CollisionData,
    qs: np.ndarray,
    step_rad: float,
    release: Release | None = None,
) -> float:
    """Clearance over the polyline through ``qs``, sampled every ``step_rad`` (max-norm)."""
    best = math.inf
    for a, b in itertools.pairwise(qs):
        for q in _dense(a, b, step_rad):
            best = min(best, cm.clearance(data, q, release=release))
    return best


def _required(q: np.ndarray, balls: list[tuple[np.ndarray, float]]) -> float:
    """The clearance a planned state must keep: the full transit margin outside the
    balls, the lowest relaxed threshold of the balls (max-norm radius
    ``escape_radius_rad``) that hold ``q``."""
    out = LIMITS.clearance_margin_m
    for center, relaxed in balls:
        if float(np.max(np.abs(q - center))) <= LIMITS.escape_radius_rad:
            out = min(out, relaxed)
    return out


def _balls(
    cm: CollisionModel,
    data: CollisionData,
    q_start: np.ndarray,
    q_pre: np.ndarray,
    *,
    start_floor_m: float = -math.inf,
) -> list[tuple[np.ndarray, float]]:
    """The relaxed balls of a path from ``q_start`` to ``q_pre``, each (centre, relaxed
    threshold): around a start inside the margin its own clearance less two slacks (or
    ``start_floor_m``); around a pre-pose inside it, the same but never below the goal
    margin. Neither above the full margin."""
    slack = cm.resolution_slack_m(LIMITS.resolution_rad)
    needed = LIMITS.clearance_margin_m + slack
    balls = []
    c0 = cm.clearance(data, q_start)
    if c0 < needed:
        balls.append(
            (q_start, min(LIMITS.clearance_margin_m, max(start_floor_m, c0 - 2.0 * slack)))
        )
    ce = cm.clearance(data, q_pre)
    if ce < needed:
        relaxed = min(LIMITS.clearance_margin_m, max(LIMITS.goal_margin_m, ce - 2.0 * slack))
        assert relaxed >= LIMITS.goal_margin_m  # never below the goal's and the leg's
        balls.append((q_pre, relaxed))
    return balls


def _check_relaxed_rule(
    cm: CollisionModel,
    data: CollisionData,
    qs: np.ndarray,
    balls: list[tuple[np.ndarray, float]],
) -> tuple[int, int]:
    """Every state on the polyline through ``qs`` (sampled finer than the motion
    resolution) keeps the full margin outside the balls and the relaxed threshold
    inside; returns how many samples were outside and inside."""
    outside = inside = 0
    for a, b in itertools.pairwise(qs):
        for q in _dense(a, b, 0.5 * LIMITS.resolution_rad):
            need = _required(q, balls)
            if need < LIMITS.clearance_margin_m:
                inside += 1
            else:
                outside += 1
            assert cm.clearance(data, q) >= need - 1e-9, (q.tolist(), need)
    return outside, inside


def _check_plan(
    plan: Plan, cm: CollisionModel, arm: ArmModel, target: Target, q_start: np.ndarray
) -> None:
    """Every property a plan must have, checked finer than the motion resolution."""
    data = cm.create_data()
    transit = plan.transit
    np.testing.assert_allclose(transit.q_start_rad, q_start, atol=1e-12)
    np.testing.assert_allclose(transit.q_end_rad, plan.q_pre_rad, atol=1e-12)
    _check_relaxed_rule(cm, data, transit.q_rad, _balls(cm, data, q_start, plan.q_pre_rad))
    release = cm.release_for(target.wall, target.p_wall_world_m)
    leg = _min_clearance_along(cm, data, np.array([plan.q_pre_rad, plan.goal.q_rad]), 1.0)
    assert math.isfinite(leg)
    assert cm.clearance(data, plan.goal.q_rad, release=release) >= LIMITS.goal_margin_m
    assert plan.min_clearance_m >= LIMITS.goal_margin_m - 1e-9
    # Joint limits and the timing limits.
    assert np.all(transit.q_rad >= arm.q_min_rad - 1e-9)
    assert np.all(transit.q_rad <= arm.q_max_rad + 1e-9)
    assert np.all(np.abs(transit.dq_rad_s) <= LIMITS.velocity_rad_s + 1e-6)
    assert np.all(np.diff(transit.t_s) <= LIMITS.sample_period_s + 1e-9)
    assert transit.dq_rad_s[0] == pytest.approx(np.zeros(6))
    assert transit.dq_rad_s[-1] == pytest.approx(np.zeros(6))
    # The preview: the tool path ends at the setpoint.
    pd = arm.create_data()
    np.testing.assert_allclose(
        plan.tool_path_world_m[0], arm.forward(pd, q_start).translation, atol=1e-9
    )
    assert np.linalg.norm(plan.tool_path_world_m[-1] - target.p_desired_world_m) < 1e-3
    assert plan.estimated_time_s == pytest.approx(
        transit.duration_s + plan.pre_distance_m / LIMITS.approach_speed_m_s
    )
    assert plan.goal.branch not in [a.branch for a in plan.alternatives]
    if plan.park is not None:
        np.testing.assert_allclose(plan.park.q_start_rad, plan.q_pre_rad, atol=1e-12)
        np.testing.assert_allclose(plan.park.q_end_rad, Q_PARK, atol=1e-12)
        park_balls = _balls(cm, data, plan.q_pre_rad, Q_PARK, start_floor_m=LIMITS.goal_margin_m)
        _check_relaxed_rule(cm, data, plan.park.q_rad, park_balls)


SCENARIOS = [
    ("ceiling", 0.6, 0.9),  # the ceiling above the rail (the law: 17.6 cm / 30.8° off)
    ("ceiling", 0.15, 0.9),  # the ceiling near the shell
    ("shell", 2.05, 0.3),  # below the rail, the report's C.4 example
    ("inner_hull", 0.95, 0.3),  # below the rail on the other side
]


@pytest.mark.parametrize(("wall", "u", "v"), SCENARIOS)
def test_scenario_points_get_a_clear_plan(
    arm: ArmModel, cm: CollisionModel, tank: Tank, wall: str, u: float, v: float
) -> None:
    target = unchecked_target(tank, wall, u, v)
    plan = plan_to_target(arm, cm, target, Q_PARK)
    _check_plan(plan, cm, arm, target, Q_PARK)
    assert plan.planner in ("direct", "ompl:RRTConnect")
    assert plan.park is not None
    summary = plan.summary()
    assert summary["planned"] is True
    assert summary["branch"] == plan.goal.branch


def test_the_ceiling_above_the_rail_needs_the_search(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    """From the park pose the straight joint-space move to (0.6, 0.9) on the ceiling
    collides (the law's local minimum): the plan goes around."""
    plan = plan_to_target(arm, cm, unchecked_target(tank, "ceiling", 0.6, 0.9), Q_PARK)
    assert plan.planner == "ompl:RRTConnect"
    assert len(plan.transit.q_rad) > 2


def test_the_floor_beside_the_body_is_refused_naming_the_pair(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    with pytest.raises(UnreachableTargetError, match=r"every branch collides.*link2/robot_body"):
        plan_to_target(arm, cm, unchecked_target(tank, "floor", 0.95, 0.35), Q_PARK)


def test_plans_are_deterministic_for_a_seed(arm: ArmModel, cm: CollisionModel, tank: Tank) -> None:
    target = unchecked_target(tank, "ceiling", 0.6, 0.9)
    a = plan_to_target(arm, cm, target, Q_PARK, seed=3)
    b = plan_to_target(arm, cm, target, Q_PARK, seed=3)
    np.testing.assert_array_equal(a.transit.q_rad, b.transit.q_rad)
    np.testing.assert_array_equal(a.transit.t_s, b.transit.t_s)
    assert a.goal.branch == b.goal.branch


def test_the_budget_is_spent_on_its_clock(arm: ArmModel, cm: CollisionModel, tank: Tank) -> None:
    """A clock that has run out at once leaves the search nothing: the point that needs
    it is refused, saying so (the budget is measured on the clock given)."""
    ticks = itertools.count()
    with pytest.raises(UnreachableTargetError, match="no collision-free path found"):
        plan_to_target(
            arm, cm, unchecked_target(tank, "ceiling", 0.6, 0.9), Q_PARK,
            clock=lambda: 100.0 * next(ticks),
        )  # fmt: skip


def test_a_busy_machine_makes_a_plan_slower_not_different(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    """Three threads keep the interpreter busy (as a loaded console PC takes the CPU from
    the planner's process): the default budget is the planning thread's CPU time, so the
    plan is the one a quiet machine finds, only later."""
    target = unchecked_target(tank, "ceiling", 0.6, 0.9)
    quiet = plan_to_target(arm, cm, target, Q_PARK, seed=5, time_budget_s=0.5)
    stop = threading.Event()

    def hog() -> None:
        while not stop.is_set():
            sum(range(2000))

    hogs = [threading.Thread(target=hog, daemon=True) for _ in range(3)]
    for h in hogs:
        h.start()
    try:
        busy = plan_to_target(arm, cm, target, Q_PARK, seed=5, time_budget_s=0.5)
    finally:
        stop.set()
        for h in hogs:
            h.join()
    assert busy.goal.branch == quiet.goal.branch
    np.testing.assert_array_equal(busy.transit.q_rad, quiet.transit.q_rad)


def test_bad_input_is_refused(arm: ArmModel, cm: CollisionModel, tank: Tank) -> None:
    target = unchecked_target(tank, "ceiling", 0.6, 0.9)
    with pytest.raises(InvalidTargetError, match="finite"):
        plan_to_target(arm, cm, target, [math.nan, 0, 0, 0, 0, 0])
    with pytest.raises(InvalidTargetError):
        plan_to_target(arm, cm, target, [0, 0, 0])
    data = arm.create_data()
    with pytest.raises(InvalidTargetError):
        wall_target(tank, arm, data, "ceiling", math.nan, 0.9)
    with pytest.raises(InvalidTargetError, match="outside wall"):
        wall_target(tank, arm, data, "ceiling", 0.6, 3.5)
    with pytest.raises(UnreachableTargetError, match="no IK branch within the joint limits"):
        plan_to_target(arm, cm, unchecked_target(tank, "fore_bulkhead", 0.6, 0.9), Q_PARK)


def test_a_stalled_branch_can_be_excluded(arm: ArmModel, cm: CollisionModel, tank: Tank) -> None:
    target = unchecked_target(tank, "ceiling", 0.6, 0.9)
    first = plan_to_target(arm, cm, target, Q_PARK)
    assert first.alternatives
    again = plan_to_target(arm, cm, target, Q_PARK, exclude_branches=(first.goal.branch,))
    assert again.goal.branch != first.goal.branch
    _check_plan(again, cm, arm, target, Q_PARK)
    every = (first.goal.branch, *(a.branch for a in first.alternatives))
    with pytest.raises(UnreachableTargetError, match="no goal branch left"):
        plan_to_target(arm, cm, target, Q_PARK, exclude_branches=every)


def test_a_start_inside_the_margin_escapes(arm: ArmModel, cm: CollisionModel, tank: Tank) -> None:
    """From the pose latched at one wall point (inside the transit margin of that wall),
    the next plan leaves without going deeper, and beyond the escape radius keeps the
    full margin."""
    from controller.ik import solve_tool_pose

    first_target = unchecked_target(tank, "shell", 2.05, 0.7)
    goal = plan_to_target(arm, cm, first_target, Q_PARK).goal.q_rad
    # Latched: the magnet face on the wall (no standoff).
    ik = solve_tool_pose(
        arm,
        arm.create_data(),
        first_target.p_wall_world_m,
        first_target.y_desired_world,
        q_init_rad=goal,
        restarts=0,
    )
    assert ik.converged
    latched = ik.q_rad
    data = cm.create_data()
    c0 = cm.clearance(data, latched)
    assert c0 < LIMITS.clearance_margin_m
    target = unchecked_target(tank, "ceiling", 0.6, 0.9)
    plan = plan_to_target(arm, cm, target, latched)
    balls = _balls(cm, data, latched, plan.q_pre_rad)
    assert balls[0][1] == pytest.approx(c0 - 2.0 * cm.resolution_slack_m(LIMITS.resolution_rad))
    outside, inside = _check_relaxed_rule(cm, data, plan.transit.q_rad, balls)
    assert outside > 0 and inside > 0


@pytest.mark.parametrize(("u", "v"), [(0.939, 0.754)])
def test_a_ceiling_point_beside_the_pipe_arrives_at_a_pre_pose_inside_the_margin(
    arm: ArmModel, cm: CollisionModel, tank: Tank, u: float, v: float
) -> None:
    """A ceiling point of ``campaign --n 20 --seed 1`` that the direct approach reaches,
    once refused for its pre-poses (all inside the transit margin by the longitudinal
    pipe), is planned: the pre-pose keeps at least the goal margin, and along the
    transit every state outside the two balls keeps the full margin, every one inside
    the relaxed threshold (the pre-pose's clearance, never below the goal margin)."""
    target = unchecked_target(tank, "ceiling", u, v)
    plan = plan_to_target(arm, cm, target, Q_PARK)
    _check_plan(plan, cm, arm, target, Q_PARK)
    data = cm.create_data()
    slack = cm.resolution_slack_m(LIMITS.resolution_rad)
    c_pre = cm.clearance(data, plan.q_pre_rad)
    assert LIMITS.goal_margin_m + slack <= c_pre < LIMITS.clearance_margin_m + slack
    assert cm.nearest(data, plan.q_pre_rad).obstacle == "longitudinal_pipe"
    balls = _balls(cm, data, Q_PARK, plan.q_pre_rad)
    assert len(balls) == 1  # the park pose is clear: only the pre-pose's ball
    relaxed = balls[0][1]
    assert LIMITS.goal_margin_m <= relaxed < LIMITS.clearance_margin_m
    outside, inside = _check_relaxed_rule(cm, data, plan.transit.q_rad, balls)
    assert outside > 0 and inside > 0
    # Outside the ball the full margin, and no state of the transit below the relaxed one.
    assert _min_clearance_along(cm, data, plan.transit.q_rad, 0.5 * LIMITS.resolution_rad) >= (
        relaxed - 1e-9
    )


def test_time_parametrisation_follows_the_segments_exactly() -> None:
    vertices = [np.zeros(6), np.array([1.0, -0.5, 0.2, 0, 0, 0.3]), np.array([1.2, 0, 0, 0, 0, 0])]
    path = time_parametrise(vertices, LIMITS)
    assert isinstance(path, JointPath)
    assert path.t_s[0] == 0.0
    np.testing.assert_allclose(path.q_end_rad, vertices[-1])
    # Every sample lies on one of the two segments.
    for q in path.q_rad:
        on = False
        for a, b in itertools.pairwise(vertices):
            d = b - a
            t = float(np.clip((q - a) @ d / (d @ d), 0.0, 1.0))
            on = on or float(np.max(np.abs(a + t * d - q))) < 1e-9
        assert on
    assert np.max(np.abs(path.dq_rad_s)) <= LIMITS.velocity_rad_s + 1e-6
    acc = np.diff(path.dq_rad_s, axis=0) / np.diff(path.t_s)[:, None]
    assert np.max(np.abs(acc)) <= LIMITS.acceleration_rad_s2 * 1.05
    # It stops at the corner (rest to rest per segment).
    corner = int(np.argmin(np.max(np.abs(path.q_rad - vertices[1]), axis=1)))
    assert np.max(np.abs(path.dq_rad_s[corner])) < 1e-9


def test_limits_are_validated() -> None:
    with pytest.raises(ValueError, match="velocity_rad_s"):
        PlannerLimits(velocity_rad_s=0.0)
    with pytest.raises(ValueError, match="clearance_margin_m"):
        PlannerLimits(clearance_margin_m=-0.01)


@settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(
    wall_index=st.integers(0, 5),
    fu=st.floats(0.0, 1.0),
    fv=st.floats(0.0, 1.0),
    near=st.booleans(),
)
def test_no_planned_path_comes_closer_than_the_margin(
    arm: ArmModel,
    cm: CollisionModel,
    tank: Tank,
    wall_index: int,
    fu: float,
    fv: float,
    near: bool,
) -> None:
    """Property: for points drawn on every wall, a plan (where there is one) keeps the
    transit margin at every configuration sampled finer than the motion resolution, and
    the goal margin at the goal, wall released. Points the arm cannot reach are refused
    with a reason (checked here: it says which). Half the draws are uniform over the
    wall, half within 0.8 m (in u and v) of the shoulder's projection on it, where the
    arm reaches."""
    wall = tank.walls[wall_index]
    if near:
        data = arm.create_data()
        arm.forward(data, np.zeros(6))
        u0, v0, _ = wall.to_uv(data.oMi[2].translation)
        u = float(np.clip(u0 + (2.0 * fu - 1.0) * 0.8, 0.0, wall.size_u_m))
        v = float(np.clip(v0 + (2.0 * fv - 1.0) * 0.8, 0.0, wall.size_v_m))
    else:
        u, v = fu * wall.size_u_m, fv * wall.size_v_m
    assume(wall.contains(u, v))
    target = unchecked_target(tank, wall.name, u, v)
    try:
        plan = plan_to_target(arm, cm, target, Q_PARK)
    except UnreachableTargetError as exc:
        assert any(
            reason in exc.reason
            for reason in (
                "no IK branch within the joint limits",
                "every branch collides",
                "no straight approach",
                "no collision-free path found",
            )
        ), exc.reason
        return
    _check_plan(plan, cm, arm, target, Q_PARK)
