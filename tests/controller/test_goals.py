"""Goal configurations: converged, within the limits, clear, distinct, ranked, with a
clear straight last leg, and the same whatever pose the arm starts from."""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from controller.collision import CollisionModel, PairClearance
from controller.errors import UnreachableTargetError
from controller.goals import (
    IK_TOLERANCE_M,
    IK_TOLERANCE_RAD,
    GoalParams,
    GoalSearch,
    LegFailure,
    clearer_goal,
    find_goals,
    goal_configurations,
    goal_cost,
    seed_configurations,
)
from controller.ik import solve_tool_pose
from controller.model import ArmModel
from controller.park import PARK_Q_RAD
from controller.tank import Tank, load_tank
from controller.target import Target
from tests.controller.conftest import unchecked_target

Q_PARK = np.array(PARK_Q_RAD)


POINTS = [
    ("ceiling", 0.6, 0.9),  # above the rail, where the law stalls
    ("ceiling", 0.15, 0.9),  # the ceiling near the shell
    ("shell", 2.05, 0.3),  # below the rail
    ("inner_hull", 0.95, 0.9),
    # Near the shell's top edge (issue 16's refused point): the wrist is near its
    # singularity there and turns fast along the last leg, on one branch.
    ("shell", 1.9235127718950844, 1.3147498747936122),
]
#: The point of issue 16's false refusal ("ee/ceiling is 4.6 cm from contact, inside its
#: 1 cm margin"), refused then with a fixed 2 cm continuation step.
CORNER = ("shell", 1.9235127718950844, 1.3147498747936122)


@pytest.mark.parametrize(("wall", "u", "v"), POINTS)
def test_every_goal_is_a_converged_clear_pose_within_the_limits(
    arm: ArmModel, cm: CollisionModel, tank: Tank, wall: str, u: float, v: float
) -> None:
    target = unchecked_target(tank, wall, u, v)
    params = GoalParams()
    search = find_goals(arm, cm, target, Q_PARK, params=params)
    assert search.candidates, search
    data = arm.create_data()
    cdata = cm.create_data()
    release = cm.release_for(wall, target.p_wall_world_m)
    costs = []
    for cand in search.candidates:
        g = cand.goal
        oMee = arm.forward(data, g.q_rad)
        assert np.linalg.norm(oMee.translation - target.p_desired_world_m) < 1e-3
        axis = math.acos(float(np.clip(oMee.rotation[:, 1] @ target.y_desired_world, -1, 1)))
        assert axis < math.radians(0.5)
        assert np.all(g.q_rad >= arm.q_min_rad + params.limit_margin_rad - 1e-12)
        assert np.all(g.q_rad <= arm.q_max_rad - params.limit_margin_rad + 1e-12)
        assert cm.clearance(cdata, g.q_rad, release=release) >= params.goal_margin_m
        assert g.clearance_m == pytest.approx(cm.clearance(cdata, g.q_rad, release=release))
        assert g.j2_gravity_nm == pytest.approx(arm.gravity(data, g.q_rad)[1])
        assert g.travel_rad == pytest.approx(float(np.max(np.abs(g.q_rad - Q_PARK))))
        assert g.cost == pytest.approx(
            goal_cost(
                clearance_m=g.clearance_m,
                limit_margin_rad=g.limit_margin_rad,
                j2_gravity_nm=g.j2_gravity_nm,
                travel_rad=g.travel_rad,
            )
        )
        costs.append(g.cost)
        # The pre-pose: the tool pre_distance out along the normal, same orientation.
        oMpre = arm.forward(data, cand.q_pre_rad)
        expected = target.p_desired_world_m + cand.pre_distance_m * target.normal_world
        assert np.linalg.norm(oMpre.translation - expected) < 1e-3
        # Its clearance (nothing released): the transit's margin where a leg length
        # allows, and never below the goal margin (plus the check's slack).
        slack = cm.resolution_slack_m(params.resolution_rad)
        assert cand.pre_clearance_m == pytest.approx(cm.clearance(cdata, cand.q_pre_rad), abs=1e-6)
        assert cand.pre_clearance_m >= params.goal_margin_m + slack
        # The last leg: from the pre-pose to the goal, each step clear, wall released.
        leg = cand.leg_q_rad
        np.testing.assert_array_equal(leg[0], cand.q_pre_rad)
        np.testing.assert_array_equal(leg[-1], g.q_rad)
        for a, b in itertools.pairwise(leg):
            for t in np.linspace(0.0, 1.0, 9):
                q = a + t * (b - a)
                assert cm.clearance(cdata, q, release=release) >= params.goal_margin_m
            assert float(np.max(np.abs(b - a))) <= params.leg_branch_rad
    assert costs == sorted(costs)
    branches = [c.goal.branch for c in search.candidates]
    assert len(set(branches)) == len(branches)
    qs = [c.goal.q_rad for c in search.candidates]
    for i in range(len(qs)):
        for j in range(i + 1, len(qs)):
            assert float(np.max(np.abs(qs[i] - qs[j]))) >= params.duplicate_rad


def test_goals_do_not_depend_on_the_start_pose(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    """The bug of target.py's check (its IK starts from the present pose) is gone: the
    same point gives the same goal set from any start; only the ranking moves."""
    target = unchecked_target(tank, "ceiling", 0.6, 0.9)
    a = find_goals(arm, cm, target, Q_PARK)
    b = find_goals(arm, cm, target, np.zeros(6))
    again = find_goals(arm, cm, target, Q_PARK)
    key = sorted(tuple(np.round(c.goal.q_rad, 9)) for c in a.candidates)
    assert key == sorted(tuple(np.round(c.goal.q_rad, 9)) for c in b.candidates)
    assert [c.goal.branch for c in a.candidates] == [c.goal.branch for c in again.candidates]
    for x, y in zip(a.candidates, again.candidates, strict=True):
        np.testing.assert_array_equal(x.goal.q_rad, y.goal.q_rad)
        np.testing.assert_array_equal(x.leg_q_rad, y.leg_q_rad)


def test_a_point_out_of_reach_is_refused_with_the_reason(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    target = unchecked_target(tank, "fore_bulkhead", 0.6, 0.9)
    with pytest.raises(UnreachableTargetError, match="no IK branch within the joint limits"):
        goal_configurations(arm, cm, target, Q_PARK)


def test_the_floor_beside_the_body_collides_in_every_branch(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    """From the carriage, the floor beside the robot body is within the chain's reach
    only with the upper arm through the body: refused, naming the pair."""
    target = unchecked_target(tank, "floor", 0.95, 0.35)
    with pytest.raises(UnreachableTargetError, match=r"every branch collides.*link2/robot_body"):
        goal_configurations(arm, cm, target, Q_PARK)


def test_seeds_cover_both_turret_headings_and_stay_within_the_limits(
    arm: ArmModel, tank: Tank
) -> None:
    p = tank.wall("shell").point(2.0, 0.7)
    seeds = seed_configurations(arm, p, random_seeds=4, seed=0)
    assert np.all(seeds >= arm.q_min_rad) and np.all(seeds <= arm.q_max_rad)
    j1 = np.unique(np.round(seeds[:-4, 0], 6))
    assert len(j1) == 2
    assert abs(math.remainder(j1[1] - j1[0], 2 * math.pi)) == pytest.approx(math.pi, abs=0.2)
    np.testing.assert_array_equal(seeds, seed_configurations(arm, p, random_seeds=4, seed=0))


def test_goal_cost_terms() -> None:
    base = {"clearance_m": 0.1, "limit_margin_rad": 1.0, "j2_gravity_nm": 0.0, "travel_rad": 0.0}
    assert goal_cost(**base) == 0.0
    assert goal_cost(**{**base, "j2_gravity_nm": -5.0}) == pytest.approx(1.0)
    assert goal_cost(**{**base, "clearance_m": 0.0}) == pytest.approx(1.0)
    assert goal_cost(**{**base, "limit_margin_rad": 0.0}) == pytest.approx(0.5)
    assert goal_cost(**{**base, "travel_rad": math.pi}) == pytest.approx(0.5)


def test_params_are_validated() -> None:
    with pytest.raises(ValueError, match="pre_distance_m"):
        GoalParams(pre_distance_m=0.0)
    with pytest.raises(ValueError, match="goal_margin_m"):
        GoalParams(goal_margin_m=math.nan)
    with pytest.raises(ValueError, match="leg_min_step_m"):
        GoalParams(leg_min_step_m=0.0)
    with pytest.raises(ValueError, match="leg_min_step_m"):
        GoalParams(leg_step_m=0.02, leg_min_step_m=0.03)


# ---------------------------------------------------------------- refusal reasons

_CM = r"(-?\d+\.\d+) cm"


def _claims(reason: str) -> list[tuple[str, str, float, float]]:
    """Every "<pair> is X cm from contact" / "<pair> overlaps by X cm" claim of a reason
    with the "needs Y cm from contact" that follows it: (pair, how, X, Y) [cm]."""
    pattern = rf"(\S+/\S+) (is|overlaps by) {_CM}(?: from contact)?, needs {_CM} from contact"
    return [(m[1], m[2], float(m[3]), float(m[4])) for m in re.finditer(pattern, reason)]


def _assert_pair_claim(reason: str, pair: PairClearance, needed_m: float) -> None:
    """The reason names ``pair`` with its true distance and the distance the check
    needed, and the two are in the order a failed check implies."""
    claims = [c for c in _claims(reason) if c[0] == pair.name]
    assert len(claims) == 1, reason
    _, how, x_cm, y_cm = claims[0]
    margin_m = pair.distance_m - pair.clearance_m
    assert y_cm == pytest.approx((margin_m + needed_m) * 100, abs=0.051)
    if pair.distance_m < 0.0:
        assert how == "overlaps by"
        assert x_cm == pytest.approx(-pair.distance_m * 100, abs=0.051)
    else:
        assert how == "is"
        assert x_cm == pytest.approx(pair.distance_m * 100, abs=0.051)
        assert x_cm < y_cm  # a check that failed: nearer than it needed
    assert "inside its" not in reason  # issue 16's "4.6 cm ..., inside its 1 cm margin"


def _at_out(arm: ArmModel, target: Target, q: np.ndarray, out_m: float) -> None:
    """``q`` puts the tool ``out_m`` out along the wall normal, on the setpoint's axis."""
    oMee = arm.forward(arm.create_data(), q)
    expected = target.p_desired_world_m + out_m * target.normal_world
    assert np.linalg.norm(oMee.translation - expected) < IK_TOLERANCE_M
    assert float(oMee.rotation[:, 1] @ target.y_desired_world) > math.cos(IK_TOLERANCE_RAD)


def _nearest_failure(search: GoalSearch) -> LegFailure:
    assert not search.candidates and search.leg_blocked, search
    return max(search.leg_blocked, key=LegFailure.progress)


def test_the_corner_point_has_a_leg_and_its_old_refusal_was_a_branch_jump(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    """Issue 16: shell (1.924, 1.315) was refused as "nearest pair ee/ceiling is 4.6 cm
    from contact, inside its 1 cm margin". The pair was not the cause: no check of a
    pair failed. With the continuation's fixed 2 cm step (``leg_min_step_m`` = the
    step), the refusal now names what did fail, a joint step larger than
    ``leg_branch_rad``, with the step the IK really takes; with the halving steps of
    today the wrist follows the line on its branch and the point has goals (their legs
    are checked in full in the test above)."""
    target = unchecked_target(tank, *CORNER)
    fixed = GoalParams(leg_min_step_m=GoalParams().leg_step_m)
    search = find_goals(arm, cm, target, Q_PARK, params=fixed)
    best = _nearest_failure(search)
    assert all(f.kind == "branch" for f in search.leg_blocked)
    reason = search.refusal(target).reason
    assert "no straight approach" in reason  # the planner's (and the bench's) category
    assert "from contact" not in reason and "margin" not in reason  # no pair is the cause
    assert f"{len(search.leg_blocked)} IK branch jumps" in reason
    # The numbers are the IK's: from the last good configuration, the failing step.
    _at_out(arm, target, best.q_rad, best.out_m)
    ik = solve_tool_pose(
        arm,
        arm.create_data(),
        target.p_desired_world_m + (best.out_m + best.step_m) * target.normal_world,
        target.y_desired_world,
        q_init_rad=best.q_rad,
        restarts=0,
        iterations=60,
        tolerance_m=IK_TOLERANCE_M,
        tolerance_rad=IK_TOLERANCE_RAD,
        margin_rad=fixed.limit_margin_rad,
    )
    assert ik.converged
    dq = np.abs(ik.q_rad - best.q_rad)
    assert best.joint == int(np.argmax(dq))
    assert best.joint_step_rad == pytest.approx(float(dq[best.joint]))
    assert best.joint_step_rad > fixed.leg_branch_rad
    m = re.search(r"turns J(\d) by (\d+\.\d+) rad \(at most (\d+\.\d+) rad per step\)", reason)
    assert m is not None, reason
    assert int(m[1]) == best.joint + 1
    assert float(m[2]) == pytest.approx(best.joint_step_rad, abs=5e-4)
    assert float(m[2]) > float(m[3])
    assert float(m[3]) == pytest.approx(fixed.leg_branch_rad)
    # Today's search keeps goals there.
    assert find_goals(arm, cm, target, Q_PARK).candidates


def test_a_leg_beyond_the_joint_limits_is_refused_with_the_ik_residual(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    """A leg longer than some goal poses can back out (30 cm from the corner point; two
    branches can, the others stop on a joint limit): refused with those alone, the
    reason says how far out the tool got, where the IK fails, by how much and which
    joint is on its limit, and names no pair."""
    target = unchecked_target(tank, *CORNER)
    params = GoalParams(pre_distance_m=0.3, pre_distances_m=())
    search = replace(find_goals(arm, cm, target, Q_PARK, params=params), candidates=())
    best = _nearest_failure(search)
    assert best.kind == "ik"
    reason = search.refusal(target).reason
    assert "no straight approach" in reason and "from contact" not in reason
    assert 0.0 < best.out_m < params.pre_distance_m
    assert params.leg_min_step_m - 1e-12 <= best.step_m <= params.leg_step_m + 1e-12
    _at_out(arm, target, best.q_rad, best.out_m)
    assert f"beyond {best.out_m * 100:.1f} cm out" in reason
    assert f"at {(best.out_m + best.step_m) * 100:.1f} cm out" in reason
    # Its cause, re-solved: the IK from there does not converge, with the named joints
    # on their limits (within the limit margin) and the residual the reason states.
    ik = solve_tool_pose(
        arm,
        arm.create_data(),
        target.p_desired_world_m + (best.out_m + best.step_m) * target.normal_world,
        target.y_desired_world,
        q_init_rad=best.q_rad,
        restarts=0,
        iterations=60,
        tolerance_m=IK_TOLERANCE_M,
        tolerance_rad=IK_TOLERANCE_RAD,
        margin_rad=params.limit_margin_rad,
    )
    assert not ik.converged
    assert best.residual_m == pytest.approx(ik.position_error_m)
    if best.reach_m > 0.0:
        assert f"{best.reach_m * 100:.1f} cm beyond the arm's reach" in reason
    else:
        assert f"misses it by {best.residual_m * 100:.1f} cm" in reason
        lo = arm.q_min_rad + params.limit_margin_rad
        hi = arm.q_max_rad - params.limit_margin_rad
        on_limit = [j for j in range(6) if min(ik.q_rad[j] - lo[j], hi[j] - ik.q_rad[j]) < 1e-9]
        assert list(best.joints_at_limit) == on_limit
        for j in on_limit:
            assert f"J{j + 1}" in reason


@pytest.mark.parametrize(
    ("point", "params", "kind"),
    [
        # A goal whose pre-poses (every length) come within the goal margin (found on
        # 400 draws near the shoulder, the only one since a pre-pose may keep just the
        # goal margin; the point's other goals have a leg, so this is the sentence a
        # refusal would give had they not).
        (("inner_hull", 0.45448428357381077, 0.7924347202942572), GoalParams(), "pre_pose"),
        # A long leg out of a point below the rail runs into the robot body on the way.
        (("shell", 2.05, 0.3), GoalParams(pre_distance_m=0.5, pre_distances_m=()), "segment"),
    ],
)
def test_a_leg_refused_for_a_pair_names_it_with_its_true_clearance(
    arm: ArmModel,
    cm: CollisionModel,
    tank: Tank,
    point: tuple[str, float, float],
    params: GoalParams,
    kind: str,
) -> None:
    target = unchecked_target(tank, *point)
    search = find_goals(arm, cm, target, Q_PARK, params=params)
    if kind == "pre_pose":
        best = max(search.leg_blocked, key=LegFailure.progress)
    else:
        best = _nearest_failure(search)
    assert best.kind == kind
    assert best.pair is not None
    assert best.pair.clearance_m < best.needed_m  # why the check failed
    reason = search.refusal(target).reason
    assert "no straight approach" in reason
    _assert_pair_claim(reason, best.pair, best.needed_m)
    assert f"farther from the {best.pair.obstacle.replace('_', ' ')}" in reason
    _at_out(arm, target, best.q_rad, best.out_m)
    cdata = cm.create_data()
    slack = cm.resolution_slack_m(params.resolution_rad)
    if kind == "pre_pose":
        assert best.out_m == best.leg_m
        assert best.needed_m == pytest.approx(params.goal_margin_m + slack)
        assert cm.nearest(cdata, best.q_rad) == best.pair  # nothing released there
    else:
        assert params.goal_margin_m < best.needed_m <= params.goal_margin_m + slack + 1e-12


def test_every_branch_colliding_names_the_pair_with_its_true_distance(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    target = unchecked_target(tank, "floor", 0.95, 0.35)
    params = GoalParams()
    search = find_goals(arm, cm, target, Q_PARK, params=params)
    assert search.converged and not search.candidates and not search.leg_blocked
    assert all(p.clearance_m < params.goal_margin_m for p in search.colliding)
    worst = max(search.colliding, key=lambda p: p.clearance_m)
    reason = search.refusal(target).reason
    assert f"every branch collides ({search.converged} IK solutions)" in reason
    _assert_pair_claim(reason, worst, params.goal_margin_m)
    margin = cm.params.margin_for(worst.obstacle_class)
    assert worst.distance_m - worst.clearance_m == pytest.approx(margin)


@settings(deadline=None)  # load_tank() per example: slow on a loaded machine
@given(
    distance_m=st.floats(-0.05, 0.1),
    margin_m=st.sampled_from([0.0, 0.01, 0.02]),
    needed_m=st.floats(0.0, 0.04),
    slack_m=st.floats(0.0, 0.004),
)
def test_a_pair_claim_never_contradicts_itself(
    distance_m: float, margin_m: float, needed_m: float, slack_m: float
) -> None:
    """Property: whatever the numbers, a refusal for a pair states its distance and the
    distance the check needed truthfully (a clearance between the class margin and the
    goal margin is "x cm from contact", not "inside its margin"), and the printed
    numbers keep their order."""
    threshold_m = margin_m + needed_m + slack_m
    assume(abs(distance_m - threshold_m) > 1e-5)
    pair = PairClearance(
        name="ee/ceiling",
        link="ee",
        obstacle="ceiling",
        obstacle_class="wall",
        distance_m=distance_m,
        clearance_m=distance_m - margin_m,
    )
    search = GoalSearch(
        candidates=(),
        converged=1,
        best_miss_m=0.0,
        best_miss_rad=0.0,
        colliding=(),
        goal_margin_m=0.005,
        leg_blocked=(
            LegFailure(
                kind="pre_pose",
                leg_m=0.08,
                out_m=0.08,
                q_rad=np.zeros(6),
                pair=pair,
                needed_m=needed_m + slack_m,
                slack_m=slack_m,
            ),
        ),
        leg_branch_rad=0.25,
    )
    reason = search.refusal(unchecked_target(load_tank(), "shell", 1.9, 1.3)).reason
    (claim,) = _claims(reason)
    _, how, x_cm, y_cm = claim
    assert how == ("overlaps by" if distance_m < 0.0 else "is")
    assert y_cm == pytest.approx(threshold_m * 100, abs=0.051)
    assert x_cm == pytest.approx(abs(distance_m) * 100, abs=0.051)
    if distance_m >= 0.0:
        assert (x_cm < y_cm) == (distance_m < threshold_m)
    assert "inside" not in reason


@pytest.mark.parametrize("point", [("ceiling", 0.939, 0.754), ("ceiling", 0.934, 0.834)])
def test_a_pre_pose_inside_the_transit_margin_is_kept_down_to_the_goal_margin(
    arm: ArmModel, cm: CollisionModel, tank: Tank, point: tuple[str, float, float]
) -> None:
    """Two ceiling points of ``campaign --n 20 --seed 1`` beside the longitudinal pipe,
    once refused ("7 pre-poses too close"): no leg length gives a pre-pose that keeps
    the transit's margin, so the goals keep the pre-pose with the most clearance, at
    least the goal margin (the planner relaxes the transit around it)."""
    params = GoalParams()
    target = unchecked_target(tank, *point)
    search = find_goals(arm, cm, target, Q_PARK, params=params)
    assert search.candidates, search.refusal(target).reason
    cdata = cm.create_data()
    slack = cm.resolution_slack_m(params.resolution_rad)
    relaxed = [c for c in search.candidates if c.pre_clearance_m < params.pre_margin_m + slack]
    assert relaxed
    for cand in relaxed:
        assert cand.pre_clearance_m >= params.goal_margin_m + slack
        assert cand.pre_clearance_m == pytest.approx(cm.clearance(cdata, cand.q_pre_rad), abs=1e-6)
        assert cand.leg_clearance_m >= params.goal_margin_m


def test_a_pre_pose_keeping_the_transit_margin_is_preferred(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    """Where a leg length gives a pre-pose with the transit's full margin, it is the one
    taken (the relaxation only where nothing else reaches the wall)."""
    params = GoalParams()
    search = find_goals(arm, cm, unchecked_target(tank, "ceiling", 0.6, 0.9), Q_PARK, params=params)
    slack = cm.resolution_slack_m(params.resolution_rad)
    assert search.candidates
    assert all(c.pre_clearance_m >= params.pre_margin_m + slack for c in search.candidates)


# ------------------------------------------------ below the rail: the null-space move

#: On the shell 0.28 m above the floor, 17 cm below the rail's axis (0.45 m): from the
#: carriage at 0.95 m every IK solution the seeds land on grazes the carriage body with
#: the upper arm (the best 1.3 cm from contact, 1.5 cm needed), while a pose of the same
#: one-parameter family keeps 2.4 cm.
BELOW_RAIL = ("shell", 2.0, 0.28)
BELOW_RAIL_STOP_M = 0.95


@pytest.fixture(scope="module")
def arm_below(tank: Tank) -> ArmModel:
    return ArmModel.load(T_world_base=tank.T_world_base(BELOW_RAIL_STOP_M))


@pytest.fixture(scope="module")
def cm_below(arm_below: ArmModel, tank: Tank) -> CollisionModel:
    return CollisionModel.build(arm_below, tank, BELOW_RAIL_STOP_M)


def _on_task(arm: ArmModel, target: Target, q: np.ndarray) -> None:
    oMee = arm.forward(arm.create_data(), q)
    assert np.linalg.norm(oMee.translation - target.p_desired_world_m) < IK_TOLERANCE_M
    assert float(oMee.rotation[:, 1] @ target.y_desired_world) > math.cos(IK_TOLERANCE_RAD)


def test_a_point_below_the_rail_the_seeds_graze_has_a_clear_goal_in_the_null_space(
    arm_below: ArmModel, cm_below: CollisionModel, tank: Tank
) -> None:
    """Without the move every branch collides (link2 against the robot body); with it
    the goal search finds a pose of the same task clear by the goal margin, with its
    last leg, and the margins are the model's own (unchanged)."""
    target = unchecked_target(tank, *BELOW_RAIL)
    assert target.p_wall_world_m[2] < tank.rail.start_m[2]  # below the rail
    params = GoalParams()
    unmoved = find_goals(arm_below, cm_below, target, Q_PARK, params=replace(params, clear_goals=0))
    assert not unmoved.candidates
    assert re.search(r"every branch collides.*link2/robot_body", unmoved.refusal(target).reason)
    search = find_goals(arm_below, cm_below, target, Q_PARK, params=params)
    assert search.candidates, search.refusal(target).reason
    cdata = cm_below.create_data()
    release = cm_below.release_for(target.wall, target.p_wall_world_m)
    for cand in search.candidates:
        q = cand.goal.q_rad
        _on_task(arm_below, target, q)
        assert np.all(q >= arm_below.q_min_rad + params.limit_margin_rad - 1e-12)
        assert np.all(q <= arm_below.q_max_rad - params.limit_margin_rad + 1e-12)
        clearance = cm_below.clearance(cdata, q, release=release)
        assert clearance >= params.goal_margin_m
        assert cand.goal.clearance_m == pytest.approx(clearance)
        nearest = cm_below.nearest(cdata, q, release=release)
        assert nearest.distance_m >= cm_below.params.margin_for(nearest.obstacle_class)


def test_the_null_space_move_keeps_the_task_and_never_lowers_the_clearance(
    arm_below: ArmModel, cm_below: CollisionModel, tank: Tank
) -> None:
    target = unchecked_target(tank, *BELOW_RAIL)
    data = arm_below.create_data()
    cdata = cm_below.create_data()
    release = cm_below.release_for(target.wall, target.p_wall_world_m)
    p = tank.point_on_wall(*BELOW_RAIL)[0] + 0.01 * target.normal_world
    moved_clear = 0
    for guess in seed_configurations(arm_below, p, random_seeds=4, seed=0):
        ik = solve_tool_pose(
            arm_below,
            data,
            target.p_desired_world_m,
            target.y_desired_world,
            q_init_rad=guess,
            restarts=0,
            tolerance_m=IK_TOLERANCE_M,
            tolerance_rad=IK_TOLERANCE_RAD,
            margin_rad=0.05,
        )
        if not ik.converged:
            continue
        before = cm_below.clearance(cdata, ik.q_rad, release=release)
        q, after = clearer_goal(
            arm_below, cm_below, target, ik.q_rad, release, data=data, collision_data=cdata
        )
        _on_task(arm_below, target, q)
        assert after >= before
        assert after == pytest.approx(cm_below.clearance(cdata, q, release=release))
        moved_clear += after >= GoalParams().goal_margin_m > before
    assert moved_clear >= 1


def test_the_floor_is_beyond_the_reach_of_an_arm_on_top_of_the_carriage(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    """Why no floor point is reached (issue 17): the shoulder (J2) is 14 cm above the
    carriage body's top, so an upper arm clear of the body and rail, even touching them
    (no margin), leaves the elbow (J3) high; the chain beyond it (J3 to J6, then the
    tool along the floor's normal) is too short to put the magnet on the floor, and
    on the side walls too short below about 0.26 m. Sampled over J1 x J2 (J3..J6 do
    not move link2); the numbers are README's."""
    data = cm.create_data()
    link2 = [k for k, name in enumerate(cm.pair_names) if name.startswith("link2/")]
    margins = cm.pair_margin_m[link2]
    elbows = []
    for q1 in np.linspace(-math.pi, math.pi, 49):
        for q2 in np.linspace(arm.q_min_rad[1], arm.q_max_rad[1], 71):
            q = np.array([q1, q2, 0.0, 0.0, 0.0, 0.0])
            cm.clearance(data, q)
            d = np.array([data.geom_data.distanceResults[k].min_distance for k in link2])
            if np.all(d + margins >= 0.0):  # not touching (the margins taken off)
                elbows.append(np.array(data.data.oMi[3].translation))
    e = np.array(elbows)
    stretched = arm.create_data()
    oMee = arm.forward(stretched, arm.neutral())  # q = 0: the chain straight
    j3, j6 = (np.array(stretched.oMi[j].translation) for j in (3, 6))
    forearm_m = float(np.linalg.norm(j6 - j3))  # J3 to J6 at most (0.37 m)
    tool_m = float(np.linalg.norm(oMee.translation - j6)) + 0.01  # to the face, + standoff
    lowest_j6_m = float(np.min(e[:, 2])) - forearm_m
    assert lowest_j6_m > tool_m + 0.04  # the floor: out of reach by more than 4 cm
    shell_gap = np.abs(e[:, 1] - tool_m)
    ok = shell_gap <= forearm_m
    lowest_on_shell_m = float(np.min(e[ok, 2] - np.sqrt(forearm_m**2 - shell_gap[ok] ** 2)))
    assert 0.24 < lowest_on_shell_m < tank.rail.start_m[2]  # below the rail, not the floor
