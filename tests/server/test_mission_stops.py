"""Missions by carriage stop: the points grouped (fewest moves, then shortest travel) and
a mission across three stops run to the end in lock-step, parked between stops."""

from __future__ import annotations

import pytest

from controller.impedance import gains_for
from controller.model import ArmModel
from controller.stand import StandFinder, plan_stops
from controller.tank import load_tank
from controller.target import wall_target
from server.mission_stops import plan_info
from server.planning import Planner
from server.simulate import run_mission

TANK = load_tank()
START_M = TANK.carriage.position_m
#: Three points along the inner hull a metre apart: no stop reaches two of them.
THREE = [("inner_hull", 0.6, 0.75), ("inner_hull", 2.4, 0.75), ("inner_hull", 1.5, 0.75)]


@pytest.fixture(scope="module")
def finder() -> StandFinder:
    return StandFinder(ArmModel.load(T_world_base=TANK.T_world_base()), TANK)


def test_points_a_metre_apart_take_three_stops_visited_in_one_sweep(finder: StandFinder) -> None:
    plan = plan_stops(finder, THREE, START_M)
    assert len(plan.stops_m) == 3 and all(s is not None for s in plan.stop_of)
    # One sweep from the end nearer the start: ascending here, so the mission's order
    # (0.6, 2.4, 1.5) is visited as 0.6, 1.5, 2.4.
    assert list(plan.stops_m) == sorted(plan.stops_m)
    assert plan.order == (0, 2, 1)
    assert plan.moves == 3
    expected = abs(plan.stops_m[0] - START_M) + (plan.stops_m[-1] - plan.stops_m[0])
    assert plan.travel_m == pytest.approx(expected)
    # Each point is reached from its stop: the goal check passes there.
    for i, (w, u, v) in enumerate(THREE):
        stop = plan.stop_of[i]
        assert stop is not None and finder.goal_ok(stop, w, u, v) is not None
    info = plan_info(plan, [1.0, 1.0, 1.0])
    assert [s["points"] for s in info["stops"]] == [[0], [2], [1]]
    assert info["estimated_s"] > sum(s["estimated_s"] for s in info["stops"])  # + the moves


def test_points_near_each_other_share_one_stop(finder: StandFinder) -> None:
    near = [("inner_hull", 1.0, 0.75), ("inner_hull", 1.2, 0.6), ("inner_hull", 1.1, 0.9)]
    plan = plan_stops(finder, near, START_M)
    assert len(plan.stops_m) == 1
    assert plan.order == (0, 1, 2)


def test_a_point_no_stop_reaches_is_refused_with_the_reason_and_the_others_planned(
    finder: StandFinder,
) -> None:
    points = [("inner_hull", 1.0, 0.75), ("floor", 1.5, 0.02)]
    plan = plan_stops(finder, points, START_M)
    assert plan.stop_of[0] is not None and plan.stop_of[1] is None
    assert plan.reasons[1] and 1 not in plan.order


def test_a_mission_across_three_stops_completes_parked_between_stops(
    finder: StandFinder,
) -> None:
    arm = ArmModel.load(T_world_base=TANK.T_world_base())
    plan = plan_stops(finder, THREE, START_M)
    targets = []
    for i, (w, u, v) in enumerate(THREE):
        stop = plan.stop_of[i]
        assert stop is not None
        mounted = finder.stop(stop)
        targets.append(wall_target(TANK, mounted.arm, mounted.data, w, u, v))
    planner = Planner(arm, TANK, seed=0)
    try:
        result = run_mission(
            targets,
            gains=gains_for("improved"),
            tank=TANK,
            arm=arm,
            dwell_s=1.0,
            point_timeout_s=40.0,
            planner=planner,
            by_stop=plan,
        )
    finally:
        planner.close()
    assert result["stopped"] is None, result["stopped"]
    assert result["points_visited"] == 3 and result["latched_fraction"] == 1.0
    assert result["carriage_moves"] == 3
    assert result["carriage_travel_m"] == pytest.approx(plan.travel_m)
    assert result["runs_with_collision"] == 0 and result["runs_with_overload"] == 0
    # Visited stop by stop, each point from its own stop.
    visited = [(p["target"]["u_m"], p["carriage_m"]) for p in result["points"]]
    assert sorted(visited) == sorted((u, plan.stop_of[i]) for i, (_, u, _) in enumerate(THREE))
