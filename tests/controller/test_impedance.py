"""The three-stage law as a pure function: frames, 5-DOF task, eq. 2.1, memory, gains."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller.impedance import (
    ArmState,
    Gains,
    Stage,
    StageGains,
    gains_for,
    improved_gains,
    initial_memory,
    release,
    seed_gains,
    step,
)
from controller.model import ArmModel
from controller.spatial import SpringStiffness
from controller.tank import Tank, load_tank
from controller.target import Target, wall_target


@pytest.fixture(scope="module")
def world() -> tuple[Tank, ArmModel, Target]:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    return tank, arm, wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)


def _state(q: np.ndarray, t: float = 0.0, dq: np.ndarray | None = None) -> ArmState:
    return ArmState(t_s=t, q_rad=q, dq_rad_s=np.zeros(6) if dq is None else dq)


@pytest.mark.parametrize("mode", ["seed", "improved"])
def test_no_torque_about_the_tool_axis(world: tuple[Tank, ArmModel, Target], mode: str) -> None:
    """5-DOF task: the spring's moment has no component about the tool (wall-normal) axis."""
    _, arm, target = world
    data = arm.create_data()
    rng = np.random.default_rng(0)
    gains = gains_for(mode)
    for _ in range(20):
        q = rng.uniform(arm.q_min_rad, arm.q_max_rad) * 0.6
        memory = initial_memory(arm, data, _state(q))
        # Far into the ramp: let the virtual setpoint reach the target.
        memory = replace(
            memory,
            target=target,
            stage=Stage.APPROACH,
            p_virtual_m=target.p_desired_world_m,
            y_virtual=target.y_desired_world,
        )
        _, _, diag = step(arm, data, _state(q, 0.01), target, gains, memory)
        J = arm.jacobian(data, q)
        # Moment = the part of the spring torque that Jᵀ maps from angular rows.
        wrench = np.linalg.lstsq(J.T, diag.tau_spring_nm, rcond=None)[0]
        y = arm.forward(data, q).rotation[:, 1]
        assert abs(wrench[3:] @ y) < 1e-6 * (1.0 + np.linalg.norm(wrench[3:]))


def test_joint6_goal_follows_eq_2_1(world: tuple[Tank, ArmModel, Target]) -> None:
    _, arm, target = world
    data = arm.create_data()
    q = np.array([1.5, -0.5, 1.2, -0.3, 0.8, 0.4])
    gains = seed_gains()
    memory = initial_memory(arm, data, _state(q))
    command, _, diag = step(arm, data, _state(q, 0.5), target, gains, memory)
    assert command.q6_goal_rad == pytest.approx(
        q[5] + gains.alpha_rad_per_nm * diag.tau_total_nm[5]
    )
    np.testing.assert_allclose(command.torque_nm, diag.tau_total_nm)


def test_step_is_pure_and_its_terms_add_up(world: tuple[Tank, ArmModel, Target]) -> None:
    _, arm, target = world
    data = arm.create_data()
    q = np.array([1.5, -0.5, 1.2, -0.3, 0.8, 0.4])
    memory = initial_memory(arm, data, _state(q))
    gains = improved_gains()
    a = step(arm, data, _state(q, 0.2, np.full(6, 0.1)), target, gains, memory)
    b = step(arm, data, _state(q, 0.2, np.full(6, 0.1)), target, gains, memory)
    np.testing.assert_array_equal(a[0].torque_nm, b[0].torque_nm)  # same inputs, same output
    assert memory.stage is Stage.HOLD  # the input memory was not touched
    d = a[2]
    parts = (
        d.tau_spring_nm
        + d.tau_damping_nm
        + d.tau_gravity_nm
        + d.tau_integral_nm
        + d.tau_constant_nm
    )
    limit = gains.torque_limit_nm
    np.testing.assert_allclose(d.tau_total_nm, np.clip(parts, -limit, limit))
    np.testing.assert_array_equal(d.saturated, np.abs(parts) > limit)
    np.testing.assert_allclose(d.tau_damping_nm, -gains.free.damping_nm_s_rad * 0.1)
    np.testing.assert_allclose(d.tau_gravity_nm, arm.gravity(data, q))


def test_new_setpoint_starts_from_the_measured_pose_with_no_spring_torque(
    world: tuple[Tank, ArmModel, Target],
) -> None:
    _, arm, target = world
    data = arm.create_data()
    q = np.array([1.5, -0.5, 1.2, -0.3, 0.8, 0.4])
    memory = initial_memory(arm, data, _state(q))
    _, memory, diag = step(arm, data, _state(q, 0.0), target, seed_gains(), memory)
    assert diag.transition is not None and diag.transition.stage is Stage.APPROACH
    assert "new setpoint" in diag.transition.reason
    np.testing.assert_allclose(diag.tau_spring_nm, 0.0, atol=1e-9)
    assert diag.position_error_m > 0.1  # the error is to the target, not the virtual setpoint


def test_hold_without_a_setpoint_pulls_back_to_the_held_pose(
    world: tuple[Tank, ArmModel, Target],
) -> None:
    _, arm, _ = world
    data = arm.create_data()
    q = np.array([1.5, -0.5, 1.2, -0.3, 0.8, 0.4])
    memory = initial_memory(arm, data, _state(q))
    moved = q + np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.0])
    _, _, diag = step(arm, data, _state(moved, 0.01), None, improved_gains(), memory)
    assert diag.stage is Stage.HOLD
    # The spring does negative work on the displacement: it pulls back.
    assert diag.tau_spring_nm @ np.array([0.0, 0.05, 0, 0, 0, 0]) < 0.0
    assert diag.position_error_m == pytest.approx(
        float(
            np.linalg.norm(arm.forward(data, q).translation - arm.forward(data, moved).translation)
        ),
        rel=1e-9,
    )


def test_release_turns_the_magnet_off_and_forbids_relatching(
    world: tuple[Tank, ArmModel, Target],
) -> None:
    _, arm, target = world
    data = arm.create_data()
    q = target.q_ik_rad
    memory = initial_memory(arm, data, _state(q))
    memory = replace(
        memory,
        target=target,
        stage=Stage.COMPLIANT,
        p_virtual_m=target.p_desired_world_m,
        y_virtual=target.y_desired_world,
    )
    assert memory.magnet_on
    released, transition = release(memory, 1.0)
    assert not released.magnet_on and transition.reason == "operator released the latch"
    command, after, diag = step(arm, data, _state(q, 1.01), target, seed_gains(), released)
    assert diag.within_margin and after.stage is not Stage.COMPLIANT and not command.magnet_on


def test_gains_are_validated() -> None:
    spring = SpringStiffness.diagonal(1.0, 1.0)
    with pytest.raises(ValueError, match="damping"):
        StageGains(spring=spring, damping_nm_s_rad=np.ones(5), integral=np.zeros(6))
    with pytest.raises(ValueError, match="non-negative"):
        StageGains(spring=spring, damping_nm_s_rad=-np.ones(6), integral=np.zeros(6))
    good = StageGains(spring=spring, damping_nm_s_rad=np.ones(6), integral=np.zeros(6))
    with pytest.raises(ValueError, match="ramp_speed_m_s"):
        Gains(mode="seed", free=good, compliant=good, ramp_speed_m_s=math.nan)
    with pytest.raises(ValueError, match="unknown mode"):
        gains_for("fast")
    with pytest.raises(ValueError, match="3×3"):
        SpringStiffness(K_t=np.ones(3), K_o=np.eye(3), K_c=np.eye(3))


def test_seed_gains_are_the_tables_times_the_documented_scale() -> None:
    from controller.impedance import SEED_SCALE, TABLE_1, TABLE_2

    g = seed_gains()
    np.testing.assert_allclose(g.free.spring.K_t, TABLE_1.k_t * SEED_SCALE["spring"] * np.eye(3))
    np.testing.assert_allclose(
        g.compliant.spring.K_o, TABLE_2.k_o * SEED_SCALE["spring"] * np.eye(3)
    )
    # Table 2: the compliant stage is ten times softer, with no damping and no integral.
    np.testing.assert_allclose(g.compliant.spring.K_t * 10, g.free.spring.K_t)
    np.testing.assert_allclose(g.compliant.damping_nm_s_rad, 0.0)
    np.testing.assert_allclose(g.compliant.integral, 0.0)
    assert g.integral_space == "task"
