"""Folding the arm for one joint-2 servo (issue 18): the load bound, the fold search and
the planned move to a pose, on the packaged arm and compartment."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from controller.collision import CollisionModel
from controller.fold import (
    FoldParams,
    FoldSearch,
    FoldStage,
    fold_accel_rad_s2,
    fold_goal,
    fold_path,
    joint2_load_nm,
    lowest_rise_m,
)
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
        # Along the way too, the tool stays within the drop (not only at the end).
        for qs in path.q_rad:
            assert arm.forward(data, qs).translation[2] >= z0 - params.max_tool_drop_m - 1e-6
        # These joints are all short (load above the peak): the fold's start takes from
        # joint 2's load, never adds to it.
        assert fold_accel_rad_s2(arm, data, q0, goal.q_rad, 9.0, 5.0, params) is not None
    # Fewer than all: a fold whose start would add to a short joint 2's load is refused.
    assert found >= 1, "some of the recorded approach poses fold"
    # Already under the bound: its own goal, no motion.
    q_rest = np.array(APPROACH_Q_RAD[0])
    same = fold_goal(arm, data, cm, cdata, q_rest, 50.0, params)
    assert same is not None and same.motion_rad == 0.0


@pytest.mark.parametrize("q", APPROACH_Q_RAD)
def test_a_folds_acceleration_keeps_joint_2s_demand_under_the_peak(
    arm: ArmModel, q: tuple[float, ...]
) -> None:
    data = arm.create_data()
    q0 = np.array(q)
    params = FoldParams(joint2_peak_nm=7.0, accel_rad_s2=10.0)
    g2 = float(arm.gravity(data, q0)[1])
    for d3 in (-0.5, 0.5):
        q1 = q0.copy()
        q1[2] += d3
        d = (q1 - q0) / 0.5

        # What joint 2 needs, held still, with J3 accelerating at a along d (rnea).
        def need(a: float, d: np.ndarray = d) -> float:
            return float(pin.rnea(arm.model, data, q0, np.zeros(6), a * d)[1])

        adds = np.sign(g2) * (need(1.0) - need(0.0)) > 0.0
        # Joint 2 short already (a load of 7.5 against a 7 N·m peak): an adding start may
        # add at most short_reaction_nm (none at all with 0), a relieving one keeps the
        # full acceleration (the stop may limit it).
        accel = fold_accel_rad_s2(arm, data, q0, q1, 7.5, 3.0, params)
        strict = fold_accel_rad_s2(
            arm, data, q0, q1, 7.5, 3.0, replace(params, short_reaction_nm=0)
        )
        if adds:
            assert strict is None
            assert accel is None or abs(need(accel) - need(0.0)) <= params.short_reaction_nm + 1e-6
        else:
            assert accel is not None and accel >= params.min_accel_rad_s2
            assert strict == accel
        # With room (a load of 5): the start's extra demand fits into the 2 N·m left.
        accel = fold_accel_rad_s2(arm, data, q0, q1, 5.0, 3.0, params)
        if accel is not None and adds:
            assert abs(need(accel) - need(0.0)) <= 2.0 + 1e-6


def test_the_lowest_tool_point_is_found_along_the_segment(arm: ArmModel) -> None:
    data = arm.create_data()
    q0 = np.array(APPROACH_Q_RAD[0])
    q1 = q0.copy()
    q1[2] -= 1.2
    z0 = float(arm.forward(data, q0).translation[2])
    fine = min(
        float(arm.forward(data, q0 + s * (q1 - q0)).translation[2]) - z0
        for s in np.linspace(0.005, 1, 200)
    )
    coarse = lowest_rise_m(arm, data, q0, q1, z0)
    assert coarse <= float(arm.forward(data, q1).translation[2]) - z0
    assert fine <= coarse <= fine + 0.01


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


def test_a_search_in_slices_finds_what_one_call_finds(arm: ArmModel, cm: CollisionModel) -> None:
    data, cdata = arm.create_data(), cm.create_data()
    stages = (
        FoldStage(bound_nm=4.1, max_tool_drop_m=0.02),
        FoldStage(bound_nm=6.0, max_tool_drop_m=0.04),
    )
    for q in APPROACH_Q_RAD[:3]:
        whole = FoldSearch(arm, data, cm, cdata, q, stages)
        assert whole.run()
        sliced = FoldSearch(arm, data, cm, cdata, q, stages)
        calls = 0
        while not sliced.run(8):
            calls += 1
        assert calls > 3  # it did take several slices
        if whole.best is None:
            assert sliced.best is None
        else:
            assert sliced.best is not None and sliced.best_stage == whole.best_stage
            assert np.array_equal(sliced.best.q_rad, whole.best.q_rad)
