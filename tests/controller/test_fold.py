"""Folding the arm for one joint-2 servo (issue 18): the load bound, the fold search and
the planned move to a pose, on the packaged arm and compartment."""

from __future__ import annotations

import numpy as np
import pytest

from controller.collision import CollisionModel
from controller.fold import FoldParams, fold_goal, fold_path, joint2_load_nm
from controller.model import ArmModel
from controller.planner import plan_joint_move

#: Approach poses recorded on the simulator (joint 2 carrying 7.6–10 N·m).
APPROACH_Q_RAD = (
    (2.35, 0.39, -0.94, -0.34, 0.44, 0.18),
    (0.25, 0.84, -0.62, -0.24, 0.53, -0.37),
    (-2.36, 0.69, -0.75, -0.35, 0.37, 0.6),
    (0.5, 0.65, -0.27, 0.32, 0.61, -0.84),
    (1.86, -0.09, -1.229, -0.954, 0.775, 0.822),
)


@pytest.mark.parametrize("q", APPROACH_Q_RAD)
def test_the_payload_term_is_the_tool_weight_moment_about_joint_2(
    arm: ArmModel, q: tuple[float, ...]
) -> None:
    data = arm.create_data()
    qa = np.array(q)
    m = 0.2
    extra = joint2_load_nm(arm, data, qa, m) - joint2_load_nm(arm, data, qa)
    # d(m g z_tool)/dq2 by central differences: the torque joint 2 needs for that mass.
    h = 1e-6
    dq = np.zeros(6)
    dq[1] = h
    z = [arm.forward(data, qa + s * dq).translation[2] for s in (1.0, -1.0)]
    assert extra == pytest.approx(abs(m * 9.81 * (z[0] - z[1]) / (2 * h)), abs=1e-5)


def test_a_fold_moves_j3_and_j5_only_under_the_bound_clear_and_not_down(
    arm: ArmModel, cm: CollisionModel
) -> None:
    data, cdata = arm.create_data(), cm.create_data()
    params = FoldParams()
    found = 0
    for q in APPROACH_Q_RAD:
        q0 = np.array(q)
        load0 = joint2_load_nm(arm, data, q0, params.payload_margin_kg)
        goal = fold_goal(arm, data, cm, cdata, q0, 6.5, params)
        if goal is None:
            continue
        found += 1
        # The bound at the start counts the pose sagged too: never less than the pose's.
        assert goal.load_from_nm >= load0 > 6.5
        assert joint2_load_nm(arm, data, goal.q_rad, params.payload_margin_kg) <= 6.5
        moved = np.flatnonzero(np.abs(goal.q_rad - q0) > 1e-12)
        assert set(moved.tolist()) <= {2, 4}
        assert goal.motion_rad == pytest.approx(float(np.abs(goal.q_rad - q0).max()))
        z0 = arm.forward(data, q0).translation[2]
        assert arm.forward(data, goal.q_rad).translation[2] >= z0 - params.max_tool_drop_m
        path = fold_path(q0, goal, params)
        assert np.allclose(path.q_start_rad, q0) and np.allclose(path.q_end_rad, goal.q_rad)
        assert np.abs(path.dq_rad_s).max() <= params.speed_rad_s + 1e-9
        assert min(cm.clearance(cdata, qs) for qs in path.q_rad) >= params.clearance_m - 1e-3
    assert found >= 2, "some of the recorded approach poses fold"
    # Already under the bound: its own goal, no motion.
    q = np.array(APPROACH_Q_RAD[0])
    same = fold_goal(arm, data, cm, cdata, q, 50.0, params)
    assert same is not None and same.motion_rad == 0.0


def test_a_planned_move_to_a_pose_is_clear_end_to_end(arm: ArmModel, cm: CollisionModel) -> None:
    data, cdata = arm.create_data(), cm.create_data()
    q0 = np.array(APPROACH_Q_RAD[1])
    params = FoldParams(max_tool_drop_m=1.0, clearance_m=0.03)  # the planner's margin
    goal = fold_goal(arm, data, cm, cdata, q0, 4.0, params, straight=False)
    assert goal is not None
    path = plan_joint_move(arm, cm, q0, goal.q_rad, collision_data=cdata)
    assert path is not None
    assert np.allclose(path.q_start_rad, q0) and np.allclose(path.q_end_rad, goal.q_rad)
    assert min(cm.clearance(cdata, q) for q in path.q_rad) > 0.0
