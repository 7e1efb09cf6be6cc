"""The issue-16 scenarios run end to end on the simulator, as ``roboship simulate`` runs
them: planned from the park pose, followed by the law, latched. The simulator's link
contact is the judge of collisions; its servo model of overloads.

The same points without the planner (``--no-planner``) are the report's direct approach:
the ceiling above the rail stays 17.6 cm off (``tests/server/test_stall_verdicts.py``).
"""

from __future__ import annotations

import pytest

from controller.errors import UnreachableTargetError
from controller.model import ArmModel
from controller.stand import StandFinder
from controller.tank import load_tank
from server.simulate import Scenario, run_scenario

POINTS = [
    ("ceiling", 0.6, 0.9),  # the ceiling above the rail: the law's local minimum
    ("ceiling", 0.15, 0.9),  # the ceiling near the shell (stalled 2.08 cm short)
    ("shell", 2.05, 0.3),  # below the rail, the report's C.4 example
    ("inner_hull", 0.95, 0.3),  # below the rail on the other side
]


@pytest.mark.parametrize(("wall", "u", "v"), POINTS, ids=[f"{w}-{u}-{v}" for w, u, v in POINTS])
def test_a_planned_point_is_reached_and_latched_without_a_collision(
    wall: str, u: float, v: float
) -> None:
    summary = run_scenario(Scenario(wall=wall, u_m=u, v_m=v, duration_s=40.0, settle_s=1.0))
    assert summary["planned"] and summary["plan"]["park_path"]  # an e-stop there parks
    assert summary["stalled"] is None, summary["stalled"]
    assert summary["reached"] and summary["latched"], summary["stages"]
    assert summary["latch_within_small_stroke"]
    assert summary["collisions"] == []
    assert not any("OVERLOAD" in f["errors"] for f in summary["faults"]), summary["faults"]
    # The arm stayed at least as far from every obstacle as the avoidance's margins.
    assert summary["min_clearance_m"] is not None and summary["min_clearance_m"] > 0.0
    # It followed the plan it was given: one transit, no replan.
    assert summary["replans"] == []
    assert "following the planned path" in summary["stages"][0]["reason"]


def test_the_floor_beside_the_robot_body_is_refused_before_anything_moves() -> None:
    # Every IK branch of this floor point puts link2 through the carriage: no plan, no run.
    with pytest.raises(UnreachableTargetError, match=r"every branch collides.*robot_body"):
        run_scenario(Scenario(wall="floor", u_m=0.95, v_m=0.35, duration_s=5.0))


def test_a_point_below_the_rail_the_seeds_graze_is_reached_from_its_stop() -> None:
    """Issue 17: shell (2.0, 0.28), 17 cm below the rail's axis and 1 cm above the
    lowest a pose clear of the carriage body gets there. Every IK solution the goal
    seeds land on put the upper arm inside the body's margin, so no stop reached it;
    moved along its task's null space (``controller.goals.clearer_goal``) one keeps the
    margins, and with ``--carriage auto`` the simulator reaches and latches it, the
    simulator's link contact reporting no collision."""
    tank = load_tank()
    stand = StandFinder(ArmModel.load(), tank).find("shell", 2.0, 0.28)
    assert stand.carriage_m is not None, stand.reason
    summary = run_scenario(
        Scenario(
            wall="shell",
            u_m=2.0,
            v_m=0.28,
            duration_s=40.0,
            settle_s=1.0,
            carriage_m=stand.carriage_m,
        )
    )
    assert summary["planned"] and summary["stalled"] is None, summary["stalled"]
    assert summary["reached"] and summary["latched"], summary["stages"]
    assert summary["latch_within_small_stroke"]
    assert summary["collisions"] == []
    assert not any("OVERLOAD" in f["errors"] for f in summary["faults"]), summary["faults"]
    assert summary["min_clearance_m"] is not None and summary["min_clearance_m"] > 0.0
