"""Redundancy wired into the control law: the null-space torque in step, and the load
sharing of the latched (closed) chain: its force within the contact budget, its
optimality, its ramp and its slip check. Pure function tests."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.impedance import (
    ArmState,
    LoadSharing,
    Memory,
    Stage,
    _load_share_force,
    improved_gains,
    initial_memory,
    release,
    step,
)
from controller.model import ArmModel
from controller.redundancy import task_jacobian
from controller.tank import Tank, load_tank
from controller.target import Target, wall_target


@pytest.fixture(scope="module")
def far_target(tank: Tank, arm: ArmModel) -> Target:
    """A far point on the inner hull: the stretched arm, joint 2 heavily loaded."""
    return wall_target(tank, arm, arm.create_data(), "inner_hull", 1.39, 0.63)


def _state(q: np.ndarray, t: float, dq: np.ndarray | None = None) -> ArmState:
    return ArmState(t_s=t, q_rad=q, dq_rad_s=np.zeros(6) if dq is None else dq)


def _copper(params: LoadSharing, tau: np.ndarray) -> float:
    return float(np.sum(tau**2 / np.asarray(params.servos_per_joint)))


def _latched(arm: ArmModel, data: pin.Data, target: Target, gains_t0: float = 0.0) -> Memory:
    """Memory in the compliant stage on ``target``, entered at ``gains_t0``."""
    s = _state(target.q_ik_rad, gains_t0)
    memory = initial_memory(arm, data, s)
    gains = improved_gains(avoidance=False)
    _, memory, _ = step(arm, data, s, target, gains, memory)
    return replace(
        memory,
        stage=Stage.COMPLIANT,
        t_stage_s=gains_t0,
        p_virtual_m=target.p_desired_world_m.copy(),
        y_virtual=target.y_desired_world.copy(),
    )


# --------------------------------------------------------------------------- the force


unit = st.tuples(*(st.floats(-1.0, 1.0, allow_nan=False) for _ in range(3))).filter(
    lambda v: math.sqrt(sum(x * x for x in v)) > 0.1
)


@settings(max_examples=60, deadline=None)
@given(
    q=st.tuples(*(st.floats(-1.5, 1.5, allow_nan=False) for _ in range(6))),
    n=unit,
    holding=st.floats(0.0, 100.0),
    friction=st.floats(0.0, 1.0),
    pull=st.floats(0.0, 0.95),
    push=st.floats(0.0, 30.0),
)
def test_load_share_force_stays_in_the_contact_budget_and_never_adds_heat(
    q: tuple[float, ...],
    n: tuple[float, float, float],
    holding: float,
    friction: float,
    pull: float,
    push: float,
) -> None:
    arm = _ARM
    data = arm.create_data()
    qa = np.array(q)
    J = arm.jacobian(data, qa)
    g = arm.gravity(data, qa)
    nn = np.array(n) / np.linalg.norm(n)
    params = LoadSharing(
        holding_force_n=holding, friction=friction, pull_fraction=pull, push_n=push
    )
    F = _load_share_force(params, J, g, nn)
    f_n = float(F @ nn)
    f_t = F - f_n * nn
    assert -pull * holding - 1e-9 <= f_n <= push + 1e-9
    assert float(np.linalg.norm(f_t)) <= friction * (holding + f_n) + 1e-9
    # Never more copper loss than carrying the whole weight.
    assert _copper(params, g - J[:3].T @ F) <= _copper(params, g) + 1e-9


_ARM = ArmModel.load(T_world_base=load_tank().T_world_base())


def test_unconstrained_load_share_force_is_the_least_squares_optimum(arm: ArmModel) -> None:
    """With a budget too large to bind, the force is the weighted least-squares
    solution: the gradient of the copper loss vanishes."""
    data = arm.create_data()
    q = np.array([0.8, 0.3, -0.9, 0.4, 0.7, -0.2])
    J, g = arm.jacobian(data, q), arm.gravity(data, q)
    n = np.array([0.0, -1.0, 0.0])
    params = LoadSharing(holding_force_n=1e6, friction=1.0, pull_fraction=0.9, push_n=1e6)
    F = _load_share_force(params, J, g, n)
    w = 1.0 / np.asarray(params.servos_per_joint)
    grad = -2.0 * J[:3] @ (w * (g - J[:3].T @ F))
    np.testing.assert_allclose(grad, 0.0, atol=1e-6)
    assert _copper(params, g - J[:3].T @ F) < 0.5 * _copper(params, g)


def test_load_sharing_params_are_validated() -> None:
    for bad in (
        {"holding_force_n": -1.0},
        {"friction": float("nan")},
        {"ramp_s": 0.0},
        {"slip_limit_m": -0.1},
        {"pull_fraction": 1.0},
        {"servos_per_joint": (1, 2, 1)},
    ):
        with pytest.raises(ValueError, match="LoadSharing"):
            LoadSharing(**bad)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- in step


def test_load_sharing_ramps_in_after_the_latch_and_lowers_joint_2(
    arm: ArmModel, far_target: Target
) -> None:
    data = arm.create_data()
    gains = improved_gains(avoidance=False, load_sharing=True)
    ls = gains.load_sharing
    memory = _latched(arm, data, far_target)
    q = far_target.q_ik_rad
    share_j2 = []
    for k in range(1, 300):
        t = 0.01 * k
        _, memory, d = step(arm, data, _state(q, t), far_target, gains, memory)
        assert d.stage is Stage.COMPLIANT
        k_ramp = min(max((t - ls.delay_s) / ls.ramp_s, 0.0), 1.0)
        if k_ramp == 0.0:
            np.testing.assert_array_equal(d.tau_load_share_nm, 0.0)
        # The shared torque is exactly what the wall's force does through the tool.
        J = arm.jacobian(data, q)
        np.testing.assert_allclose(d.tau_load_share_nm, -J[:3].T @ d.load_share_force_n, atol=1e-12)
        share_j2.append(float(d.tau_load_share_nm[1]))
    # Continuous ramp: no step larger than what 10 ms of ramp allows.
    assert max(abs(b - a) for a, b in itertools.pairwise(share_j2)) < 0.2
    g2 = float(arm.gravity(data, q)[1])
    assert abs(g2 + share_j2[-1]) < 0.5 * abs(g2)  # joint 2 carries less than half


def test_load_sharing_stops_when_the_tool_slips(arm: ArmModel, far_target: Target) -> None:
    data = arm.create_data()
    gains = improved_gains(avoidance=False, load_sharing=True)
    memory = _latched(arm, data, far_target)
    q = far_target.q_ik_rad.copy()
    for k in range(1, 200):
        _, memory, d = step(arm, data, _state(q, 0.01 * k), far_target, gains, memory)
    assert np.any(d.tau_load_share_nm != 0.0) and memory.share_anchor_m is not None
    # The wall does not hold: the arm sags 2 cm (J2 moves), sharing drops at once.
    slipped = q.copy()
    slipped[1] -= 0.03
    _, memory, d = step(arm, data, _state(slipped, 2.0), far_target, gains, memory)
    assert memory.share_lost
    np.testing.assert_array_equal(d.tau_load_share_nm, 0.0)
    # ... and stays off, also back in place.
    _, memory, d = step(arm, data, _state(q, 2.01), far_target, gains, memory)
    np.testing.assert_array_equal(d.tau_load_share_nm, 0.0)


def test_no_load_sharing_outside_the_compliant_stage(arm: ArmModel, far_target: Target) -> None:
    data = arm.create_data()
    gains = improved_gains(avoidance=False, load_sharing=True)
    s = _state(far_target.q_ik_rad + 0.2, 0.0)
    memory = initial_memory(arm, data, s)
    for k in range(200):
        _, memory, d = step(arm, data, _state(s.q_rad, 0.01 * k), far_target, gains, memory)
        assert d.stage is not Stage.COMPLIANT
        np.testing.assert_array_equal(d.tau_load_share_nm, 0.0)


def test_the_weight_comes_back_at_once_when_the_magnet_lets_go(
    arm: ArmModel, far_target: Target
) -> None:
    """The magnet lets go at once, so the wall stops carrying the shared load at once:
    the joints take the weight back in the same tick (never a tick with the arm short of
    its gravity compensation and nothing holding it); the rest of the latch's torque
    fades out over the handover as before."""
    data = arm.create_data()
    gains = improved_gains(avoidance=False, load_sharing=True)
    memory = _latched(arm, data, far_target)
    q = far_target.q_ik_rad
    for k in range(1, 250):
        _, memory, d = step(arm, data, _state(q, 0.01 * k), far_target, gains, memory)
    shared = d.tau_load_share_nm.copy()
    assert abs(shared[1]) > 1.0 and not d.saturated.any()
    np.testing.assert_allclose(
        memory.task_torque_nm,
        d.tau_total_nm - d.tau_damping_nm - d.tau_gravity_nm - shared,
        atol=1e-12,
    )
    before = d.tau_total_nm
    memory, _ = release(memory, 2.5)
    totals = []
    for k in range(1, 80):
        _, memory, d = step(arm, data, _state(q, 2.5 + 0.01 * k), far_target, gains, memory)
        assert d.stage is not Stage.COMPLIANT and not memory.magnet_on
        np.testing.assert_array_equal(d.tau_load_share_nm, 0.0)
        totals.append(d.tau_total_nm)
    # The first tick after the release already has the whole weight back: the step is
    # the shared load, and nothing else jumps.
    np.testing.assert_allclose(totals[0] - before, -shared, atol=0.5)
    rest = d.tau_gravity_nm + d.tau_spring_nm + d.tau_integral_nm + d.tau_damping_nm
    np.testing.assert_allclose(totals[-1], rest, atol=1e-9)
    steps = np.abs(np.diff(np.array(totals), axis=0)).max()
    assert steps < 0.5  # [N·m] per tick after that: the latch's torque fades out


def test_no_load_sharing_without_gravity_compensation(arm: ArmModel, far_target: Target) -> None:
    """Without gravity compensation there is no weight to hand to the wall: sharing would
    push the tool along gravity instead."""
    data = arm.create_data()
    gains = replace(improved_gains(avoidance=False, load_sharing=True), gravity_compensation=False)
    memory = _latched(arm, data, far_target)
    q = far_target.q_ik_rad
    for k in range(1, 250):
        _, memory, d = step(arm, data, _state(q, 0.01 * k), far_target, gains, memory)
    assert d.stage is Stage.COMPLIANT
    np.testing.assert_array_equal(d.tau_load_share_nm, 0.0)


def test_null_space_torque_does_not_accelerate_the_task(arm: ArmModel, far_target: Target) -> None:
    """The redundancy torque in step is dynamically consistent: J_task M⁻¹ τ = 0."""
    data = arm.create_data()
    gains = improved_gains(avoidance=False, redundancy=True, load_sharing=False)
    rng = np.random.default_rng(5)
    q = np.array([0.4, 1.5, -0.9, 0.2, 1.8, 0.3])  # J2 and J5 inside their limit bands
    memory = initial_memory(arm, data, _state(q, 0.0))
    _, memory, d = step(arm, data, _state(q, 0.0), far_target, gains, memory)
    for k in range(1, 6):
        qk = q + rng.uniform(-0.05, 0.05, 6)
        dq = rng.uniform(-0.2, 0.2, 6)
        _, memory, d = step(arm, data, _state(qk, 0.01 * k, dq), far_target, gains, memory)
        tau = d.tau_redundancy_nm
        assert np.any(tau != 0.0)
        J = arm.jacobian(data, qk)
        y = arm.forward(data, qk).rotation[:, 1]
        M = arm.mass_matrix(data, qk)
        acc = task_jacobian(J, y) @ np.linalg.solve(M, tau)
        assert float(np.linalg.norm(acc)) < 1e-9 * max(1.0, float(np.linalg.norm(tau)))
    assert d.joint2_gravity_nm == pytest.approx(float(arm.gravity(data, qk)[1]))
    # No setpoint (hold: a 6-DOF task, no null space): no redundancy torque.
    _, memory, d = step(arm, data, _state(q, 1.0), None, gains, memory)
    np.testing.assert_array_equal(d.tau_redundancy_nm, 0.0)
