"""The planner's joint-2 guard (issue 18): which poses and paths one J2 servo can hold,
and the planner kept to them, on the packaged arm and compartment."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from controller.collision import CollisionModel
from controller.errors import UnreachableTargetError
from controller.fold import FOLD_JOINTS, FoldParams, joint2_load_nm
from controller.j2guard import GuardParams, LossGuard, loss_stages, sample_path
from controller.model import ArmModel
from controller.park import PARK_Q_RAD
from controller.planner import PlannerLimits, plan_to_target
from controller.tank import Tank
from tests.controller.conftest import unchecked_target

#: The stretched approach pose that fell 1.04 m onto the robot body when a J2 servo was
#: lost there (``bench_j2_loss.py --pose ...``): joint 2 needs 8.9 N·m, no fold helps.
DROPS_Q_RAD = (0.402, 0.492, 0.353, -0.34, 0.594, -0.788)
#: The pre-pose of shell (1.99, 0.64), a point of the bench's draw: 7.9 N·m, above the
#: peak, but a fold brings it under (measured on the simulator: a 3.5 cm fall).
FOLDS_Q_RAD = (-1.418, 0.453, -1.996, 0.049, 1.543, -0.103)
GUARDED = PlannerLimits(j2_guard=GuardParams())


@pytest.fixture(scope="module")
def guard(arm: ArmModel, cm: CollisionModel) -> LossGuard:
    return LossGuard(arm, cm)


def test_the_stages_are_the_modes_and_the_grid_lies_on_its_grid() -> None:
    stages = loss_stages(4.4, 7.0)
    assert [(s.bound_nm, s.max_tool_drop_m) for s in stages] == [
        (pytest.approx(4.1), 0.02),
        (pytest.approx(6.0), 0.02),
        (pytest.approx(4.1), 0.035),
        (pytest.approx(6.0), 0.035),
    ]
    assert GuardParams(peak_nm=7.0, hold_nm=4.4).stage.bound_nm == pytest.approx(6.0)
    assert GuardParams().grid_steps == FoldParams().steps
    GuardParams(grid_steps=9)  # every 4th of the mode's 33
    with pytest.raises(ValueError, match="grid_steps"):
        GuardParams(grid_steps=10)
    with pytest.raises(ValueError, match="hold_nm"):
        GuardParams(peak_nm=4.0, hold_nm=5.0)
    with pytest.raises(ValueError, match="sample_rad"):
        GuardParams(sample_rad=0.0)


def test_samples_are_at_most_the_spacing_apart_with_every_vertex() -> None:
    vertices = [np.zeros(6), np.full(6, 0.12), np.array([0.12, 0.12, 0.5, 0.12, 0.12, 0.12])]
    qs = sample_path(vertices, 0.05)
    steps = [float(np.max(np.abs(b - a))) for a, b in itertools.pairwise(qs)]
    assert max(steps) <= 0.05 + 1e-12
    for v in vertices:
        assert any(np.allclose(q, v) for q in qs)
    assert np.allclose(qs[-1], vertices[-1])


def test_the_pose_that_dropped_the_arm_does_not_hold(guard: LossGuard, arm: ArmModel) -> None:
    v = guard.verdict(DROPS_Q_RAD)
    assert v.how == "none" and not v.ok and v.searched
    assert v.load_nm == pytest.approx(8.9, abs=0.1)
    assert v.load_nm > guard.params.peak_nm


def test_the_park_pose_holds_without_a_fold(guard: LossGuard) -> None:
    v = guard.verdict(PARK_Q_RAD)
    assert v.how == "holds" and v.ok and not v.searched
    assert v.load_nm <= guard.params.direct_bound_nm


def test_a_pose_above_the_peak_holds_by_a_fold_of_the_modes_rules(
    guard: LossGuard, arm: ArmModel, cm: CollisionModel
) -> None:
    q = np.array(FOLDS_Q_RAD)
    v = guard.verdict(q)
    assert v.how == "fold" and v.fold is not None
    assert v.load_nm > guard.params.peak_nm
    fold = v.fold
    moved = [j for j in range(6) if abs(fold.q_rad[j] - q[j]) > 1e-12]
    assert set(moved) <= set(FOLD_JOINTS)
    assert fold.load_nm <= guard.params.stage.bound_nm
    assert fold.tool_rise_m >= -guard.params.stage.max_tool_drop_m
    assert cm.segment_clear(cm.create_data(), q, fold.q_rad, 0.005, 0.05)
    # The fold found is reused from a nearby pose: no search.
    near = q.copy()
    near[0] += 0.02
    again = guard.verdict(near, hint=fold)
    assert again.how == "fold" and not again.searched


def test_a_path_into_that_pose_is_refused_and_one_out_of_it_tolerated(
    guard: LossGuard,
) -> None:
    into = guard.check_path([PARK_Q_RAD, DROPS_Q_RAD])
    assert not into.ok and into.bad is not None and into.bad.how == "none"
    assert into.bad.load_nm > guard.params.direct_bound_nm
    assert "joint 2 needs" in into.describe(7.06, 6.06)
    # The arm already there: the way out is tolerated until it holds (if it leaves
    # within the free radius), never as a last leg.
    out_of = guard.check_path([DROPS_Q_RAD, PARK_Q_RAD])
    assert out_of.tolerated > 0
    assert not guard.check_path([DROPS_Q_RAD, PARK_Q_RAD], tolerate_start=False).ok


def test_a_guarded_plan_holds_on_one_servo_everywhere(
    arm: ArmModel, cm: CollisionModel, tank: Tank, guard: LossGuard
) -> None:
    target = unchecked_target(tank, "inner_hull", 0.9, 0.75)
    plan = plan_to_target(arm, cm, target, PARK_Q_RAD, limits=GUARDED)
    assert plan.j2_guard in ("held", "replanned")
    # Every timed sample of the transit, and the pose it ends at, one servo holds.
    assert guard.check_path(plan.transit.q_rad).ok
    assert guard.verdict(plan.q_pre_rad).ok
    # Off (the default), the same point plans as before, unmarked.
    assert plan_to_target(arm, cm, target, PARK_Q_RAD).j2_guard == ""


def test_a_point_whose_every_way_drops_the_arm_is_refused_with_the_pose(
    arm: ArmModel, cm: CollisionModel, tank: Tank
) -> None:
    target = unchecked_target(tank, "inner_hull", 0.536, 0.555)
    with pytest.raises(UnreachableTargetError, match="no path that one J2 servo could hold") as e:
        plan_to_target(arm, cm, target, PARK_Q_RAD, limits=GUARDED)
    assert "joint 2 needs" in e.value.reason and "q = (" in e.value.reason
    # The guard alone refuses it: without it the point is planned.
    plan = plan_to_target(arm, cm, target, PARK_Q_RAD)
    assert joint2_load_nm(arm, arm.create_data(), plan.q_pre_rad, 0.2) > 7.06
