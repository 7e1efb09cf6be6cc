"""Goal configurations: converged, within the limits, clear, distinct, ranked, with a
clear straight last leg, and the same whatever pose the arm starts from."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from controller.collision import CollisionModel
from controller.errors import UnreachableTargetError
from controller.goals import (
    GoalParams,
    find_goals,
    goal_configurations,
    goal_cost,
    seed_configurations,
)
from controller.model import ArmModel
from controller.park import PARK_Q_RAD
from controller.tank import Tank, load_tank
from controller.target import Target

Q_PARK = np.array(PARK_Q_RAD)


@pytest.fixture(scope="module")
def tank() -> Tank:
    return load_tank()


@pytest.fixture(scope="module")
def arm(tank: Tank) -> ArmModel:
    return ArmModel.load(T_world_base=tank.T_world_base())


@pytest.fixture(scope="module")
def cm(arm: ArmModel, tank: Tank) -> CollisionModel:
    return CollisionModel.build(arm, tank)


def _target(tank: Tank, wall: str, u: float, v: float, standoff: float = 0.01) -> Target:
    """The setpoint without the reachability check of wall_target (that is what is
    under test here)."""
    p, n = tank.point_on_wall(wall, u, v)
    return Target(
        wall=wall,
        u_m=u,
        v_m=v,
        p_wall_world_m=p,
        normal_world=n,
        p_desired_world_m=p + standoff * n,
        y_desired_world=-n,
        standoff_m=standoff,
        q_ik_rad=np.zeros(6),
    )


POINTS = [
    ("ceiling", 0.6, 0.9),  # above the rail, where the law stalls
    ("ceiling", 0.15, 0.9),  # the ceiling near the shell
    ("shell", 2.05, 0.3),  # below the rail
    ("inner_hull", 0.95, 0.9),
]


@pytest.mark.parametrize(("wall", "u", "v"), POINTS)
def test_every_goal_is_a_converged_clear_pose_within_the_limits(
    arm: ArmModel, cm: CollisionModel, tank: Tank, wall: str, u: float, v: float
) -> None:
    target = _target(tank, wall, u, v)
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
        assert cm.clearance(cdata, cand.q_pre_rad) >= params.pre_margin_m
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
    target = _target(tank, "ceiling", 0.6, 0.9)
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
    target = _target(tank, "fore_bulkhead", 0.6, 0.9)
    with pytest.raises(UnreachableTargetError, match="no IK branch within the joint limits"):
        goal_configurations(arm, cm, target, Q_PARK)


def test_the_floor_beside_the_body_collides_in_every_branch(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    """From the carriage, the floor beside the robot body is within the chain's reach
    only with the upper arm through the body: refused, naming the pair."""
    target = _target(tank, "floor", 0.95, 0.35)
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
