"""Redundancy: the secondary task acts in the null space of the 5-DOF task only."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from controller.model import ArmModel
from controller.redundancy import (
    RedundancyParams,
    null_space_projector,
    redundancy_torque,
    secondary_torque,
    task_jacobian,
)

FloatArray = np.ndarray
#: Only the joint-2 load term (no limit potential, no damping, no cap).
LOAD_ONLY = RedundancyParams(
    joint_limit_gain_nm_rad=0.0, damping_nm_s_rad=0.0, max_torque_nm=1e6, joint2_load_gain=0.3
)
#: Only the joint-limit potential.
LIMIT_ONLY = RedundancyParams(joint2_load_gain=0.0, damping_nm_s_rad=0.0, max_torque_nm=1e6)


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.load()


def _poses(arm: ArmModel, n: int, seed: int) -> list[FloatArray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(arm.q_min_rad, arm.q_max_rad) for _ in range(n)]


def _kinematics(arm: ArmModel, data: pin.Data, q: FloatArray) -> tuple[FloatArray, ...]:
    """``(J, y_tool, M, p_tool)`` at ``q``."""
    oMee = arm.forward(data, q)
    J = arm.jacobian(data, q)
    return J, oMee.rotation[:, 1].copy(), arm.mass_matrix(data, q), oMee.translation.copy()


def _g2(arm: ArmModel, data: pin.Data, q: FloatArray) -> float:
    return float(arm.gravity(data, q)[1])


# --- task Jacobian -------------------------------------------------------------------------------


def test_task_jacobian_drops_only_the_rotation_about_the_tool_axis(arm: ArmModel) -> None:
    data = arm.create_data()
    for q in _poses(arm, 20, 1):
        J, y, _, _ = _kinematics(arm, data, q)
        Jt = task_jacobian(J, y)
        assert Jt.shape == (5, 6)
        np.testing.assert_array_equal(Jt[:3], J[:3])
        # Same row space as the impedance law's [J_v; P J_ω], and full rank.
        P = np.eye(3) - np.outer(y, y)
        assert np.linalg.matrix_rank(Jt) == 5
        assert np.linalg.matrix_rank(np.vstack([Jt, J[:3], P @ J[3:]])) == 5
        # A pure spin about the tool axis is invisible to the task rows.
        spin = np.linalg.solve(J, np.concatenate([np.zeros(3), y]))
        assert np.linalg.norm(Jt @ spin) <= 1e-9 * np.linalg.norm(spin)
        # Rows 3–4 are orthonormal combinations of J_ω (scaling y changes nothing).
        np.testing.assert_allclose(task_jacobian(J, 3.0 * y), Jt, atol=1e-14)
        W = Jt[3:] @ np.linalg.pinv(J[3:])
        np.testing.assert_allclose(W @ W.T, np.eye(2), atol=1e-9)
        np.testing.assert_allclose(W @ y, 0.0, atol=1e-9)


@pytest.mark.parametrize("y", [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0, -1, 0), (0.6, 0, -0.8)])
def test_task_jacobian_basis_at_special_axes(arm: ArmModel, y: tuple[float, ...]) -> None:
    J = arm.jacobian(arm.create_data(), _poses(arm, 1, 2)[0])
    Jt = task_jacobian(J, np.array(y, dtype=float))
    W = Jt[3:] @ np.linalg.pinv(J[3:])
    np.testing.assert_allclose(W @ W.T, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(W @ np.array(y, dtype=float), 0.0, atol=1e-12)


def test_task_jacobian_rejects_bad_input(arm: ArmModel) -> None:
    J = np.zeros((6, 6))
    with pytest.raises(ValueError, match="y_tool"):
        task_jacobian(J, np.zeros(3))
    with pytest.raises(ValueError, match="y_tool"):
        task_jacobian(J, np.array([np.nan, 0.0, 1.0]))
    with pytest.raises(ValueError, match="J must be"):
        task_jacobian(np.zeros((5, 6)), np.array([0.0, 1.0, 0.0]))


# --- projectors ----------------------------------------------------------------------------------


def test_dynamically_consistent_projector_does_not_disturb_the_task(arm: ArmModel) -> None:
    data = arm.create_data()
    rng = np.random.default_rng(3)
    for q in _poses(arm, 40, 3):
        J, y, M, _ = _kinematics(arm, data, q)
        Jt = task_jacobian(J, y)
        NT = null_space_projector(Jt, M)
        Minv = np.linalg.inv(M)
        for _ in range(5):
            tau0 = rng.normal(size=6) * rng.uniform(0.01, 10.0)
            tau = NT @ tau0
            # No task acceleration, relative to what τ₀ alone would cause.
            assert np.linalg.norm(Jt @ Minv @ tau) <= 1e-9 * np.linalg.norm(Jt @ Minv @ tau0)
            # No task force: J̄ᵀ Nᵀ τ₀ = 0.
            Lambda = np.linalg.inv(Jt @ Minv @ Jt.T)
            f = Lambda @ Jt @ Minv @ tau
            assert np.linalg.norm(f) <= 1e-8 * np.linalg.norm(Lambda @ Jt @ Minv @ tau0)
        np.testing.assert_allclose(NT @ NT, NT, atol=1e-9 * float(np.linalg.norm(NT)))
        # The textbook formula I − Jᵀ (J M⁻¹ Jᵀ)⁻¹ J M⁻¹.
        textbook = np.eye(6) - Jt.T @ Lambda @ Jt @ Minv
        np.testing.assert_allclose(NT, textbook, atol=1e-8 * float(np.linalg.norm(NT)))
        # One redundant DOF.
        assert np.linalg.matrix_rank(NT, tol=1e-9 * np.linalg.norm(NT)) == 1
        assert math.isclose(float(np.trace(NT)), 1.0, abs_tol=1e-9)


def test_projector_depends_on_the_task_not_on_the_basis(arm: ArmModel) -> None:
    data = arm.create_data()
    for q in _poses(arm, 10, 4):
        J, y, M, _ = _kinematics(arm, data, q)
        a = null_space_projector(task_jacobian(J, y), M)
        b = null_space_projector(task_jacobian(J, -y), M)  # another basis of the same plane
        np.testing.assert_allclose(a, b, atol=1e-9 * float(np.linalg.norm(a)))


def test_pseudo_inverse_projector_what_holds(arm: ArmModel) -> None:
    """Without M: symmetric, keeps ker J, J Nᵀ τ = λ (J Jᵀ + λI)⁻¹ J τ; with λ = 0 the
    orthogonal projector onto ker J — statically neutral but not dynamically."""
    data = arm.create_data()
    rng = np.random.default_rng(5)
    lam = 1e-4
    for q in _poses(arm, 20, 5):
        J, y, M, _ = _kinematics(arm, data, q)
        Jt = task_jacobian(J, y)
        NT = null_space_projector(Jt, damping=lam)
        np.testing.assert_allclose(NT, NT.T, atol=1e-12)
        z = np.linalg.svd(Jt)[2][-1]
        np.testing.assert_allclose(NT @ z, z, atol=1e-12)
        tau0 = rng.normal(size=6)
        expected = lam * np.linalg.solve(Jt @ Jt.T + lam * np.eye(5), Jt @ tau0)
        np.testing.assert_allclose(Jt @ NT @ tau0, expected, atol=1e-12)
        eig = np.linalg.eigvalsh(NT)
        assert eig.min() > 0.0 and eig.max() <= 1.0 + 1e-12
        N0 = null_space_projector(Jt, damping=0.0)
        np.testing.assert_allclose(N0 @ N0, N0, atol=1e-9)
        np.testing.assert_allclose(Jt @ N0 @ tau0, 0.0, atol=1e-9)
        assert np.linalg.matrix_rank(N0, tol=1e-9) == 1
        # ...but it accelerates the task: J M⁻¹ N₀ᵀ τ₀ ≠ 0 in general.
        assert np.linalg.norm(Jt @ np.linalg.solve(M, N0 @ tau0)) > 1e-6


def test_projector_stays_exact_and_bounded_at_a_task_singularity(arm: ArmModel) -> None:
    data = arm.create_data()
    rng = np.random.default_rng(6)
    q = arm.neutral()  # stretched out: a singular configuration
    J, y, M, _ = _kinematics(arm, data, q)
    Jt = task_jacobian(J, y)
    assert np.linalg.matrix_rank(Jt, tol=1e-9) < 5
    for Js in (Jt, np.vstack([Jt[:4], Jt[0]])):  # natural and forced rank loss
        NT = null_space_projector(Js, M)
        assert np.all(np.isfinite(NT))
        assert np.linalg.norm(NT, 2) <= math.sqrt(np.linalg.cond(M)) * (1 + 1e-9)
        tau0 = rng.normal(size=6)
        assert np.linalg.norm(Js @ np.linalg.solve(M, NT @ tau0)) <= 1e-9 * np.linalg.norm(tau0)
        np.testing.assert_allclose(NT @ NT, NT, atol=1e-9 * float(np.linalg.norm(NT)))


def test_redundancy_torque_at_and_near_the_stretched_out_singularity(arm: ArmModel) -> None:
    data = arm.create_data()
    params = RedundancyParams(damping_nm_s_rad=0.0)
    for offset in (0.0, 1e-7, 1e-3):
        q = arm.neutral()
        q[2] = offset
        q[1] = 0.4  # a gravity load on joint 2
        J, y, M, _ = _kinematics(arm, data, q)
        Jt = task_jacobian(J, y)
        r = redundancy_torque(arm, data, q, np.full(6, 0.1), J, y, params, M)
        assert np.all(np.isfinite(r.tau_nm))
        acc = np.linalg.norm(Jt @ np.linalg.solve(M, r.tau_nm))
        assert acc <= 1e-9 * np.linalg.norm(Jt @ np.linalg.solve(M, r.tau_secondary_nm))
        NT = null_space_projector(Jt, M)
        np.testing.assert_allclose(r.tau_nm, r.scale * NT @ r.tau_secondary_nm, atol=1e-12)


def test_projector_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="fewer rows"):
        null_space_projector(np.zeros((6, 6)))
    with pytest.raises(ValueError, match="M must be"):
        null_space_projector(np.ones((5, 6)), np.eye(5))
    with pytest.raises(ValueError, match="damping"):
        null_space_projector(np.ones((5, 6)), damping=-1.0)


# --- the secondary task --------------------------------------------------------------------------


def test_joint2_load_gradient_matches_finite_differences(arm: ArmModel) -> None:
    data = arm.create_data()
    w = LOAD_ONLY.joint2_load_gain
    h = 1e-6
    for q in _poses(arm, 20, 7):
        tau0 = secondary_torque(arm, data, q, np.zeros(6), LOAD_ONLY)
        fd = np.array(
            [
                (
                    0.5 * w * _g2(arm, data, q + h * e) ** 2
                    - 0.5 * w * _g2(arm, data, q - h * e) ** 2
                )
                / (2 * h)
                for e in np.eye(6)
            ]
        )
        np.testing.assert_allclose(-tau0, fd, atol=1e-6)


def test_reports_the_gravity_load_of_joint_2(arm: ArmModel) -> None:
    data = arm.create_data()
    for q in _poses(arm, 10, 8):
        J, y, M, _ = _kinematics(arm, data, q)
        result = redundancy_torque(arm, data, q, np.zeros(6), J, y, RedundancyParams(), M)
        assert result.joint2_load_nm == pytest.approx(_g2(arm, arm.create_data(), q), abs=1e-12)


def test_limit_potential_is_zero_inside_and_pushes_away_near_the_limits(arm: ArmModel) -> None:
    data = arm.create_data()
    p = LIMIT_ONLY
    m = p.joint_limit_margin_rad
    rng = np.random.default_rng(9)
    lo, hi = arm.q_min_rad + m, arm.q_max_rad - m
    J, y, M, _ = _kinematics(arm, data, arm.neutral())
    for _ in range(20):
        q = rng.uniform(lo + 0.01, hi - 0.01)  # well inside the margin band
        assert np.all(secondary_torque(arm, data, q, np.zeros(6), p) == 0.0)
        assert redundancy_torque(arm, data, q, np.zeros(6), J, y, p, M).limit_cost == 0.0
    q0 = 0.5 * (arm.q_min_rad + arm.q_max_rad)
    for i in range(6):
        for depth in (0.05, 0.2, m, m + 0.1):  # into the band, and past the limit
            q = q0.copy()
            q[i] = arm.q_min_rad[i] + m - depth
            tau = secondary_torque(arm, data, q, np.zeros(6), p)
            assert tau[i] == pytest.approx(p.joint_limit_gain_nm_rad * depth)
            assert np.all(np.delete(tau, i) == 0.0)
            q[i] = arm.q_max_rad[i] - m + depth
            tau = secondary_torque(arm, data, q, np.zeros(6), p)
            assert tau[i] == pytest.approx(-p.joint_limit_gain_nm_rad * depth)


def test_limit_potential_is_c1_and_its_gradient_is_the_torque(arm: ArmModel) -> None:
    data = arm.create_data()
    p = LIMIT_ONLY
    J, y, M, _ = _kinematics(arm, data, arm.neutral())

    def cost(q: FloatArray) -> float:
        return redundancy_torque(arm, data, q, np.zeros(6), J, y, p, M).limit_cost

    rng = np.random.default_rng(10)
    h = 1e-6
    for _ in range(20):
        q = rng.uniform(arm.q_min_rad - 0.1, arm.q_max_rad + 0.1)
        tau = secondary_torque(arm, data, q, np.zeros(6), p)
        fd = np.array([(cost(q + h * e) - cost(q - h * e)) / (2 * h) for e in np.eye(6)])
        np.testing.assert_allclose(-tau, fd, atol=1e-6)
    # Continuous torque across the band edge.
    q = 0.5 * (arm.q_min_rad + arm.q_max_rad)
    q[2] = arm.q_max_rad[2] - p.joint_limit_margin_rad
    for eps in (-1e-9, 1e-9):
        assert abs(secondary_torque(arm, data, q + eps * np.eye(6)[2], np.zeros(6), p)[2]) < 1e-8


def test_damping_and_the_cap(arm: ArmModel) -> None:
    data = arm.create_data()
    q = 0.5 * (arm.q_min_rad + arm.q_max_rad)
    dq = np.array([0.1, -0.2, 0.3, 0.0, 0.5, -1.0])
    damp_only = replace(LIMIT_ONLY, joint_limit_gain_nm_rad=0.0, damping_nm_s_rad=0.5)
    np.testing.assert_allclose(secondary_torque(arm, data, q, dq, damp_only), -0.5 * dq)
    # The cap scales the whole vector: the direction survives.
    capped = replace(damp_only, max_torque_nm=0.2)
    tau = secondary_torque(arm, data, q, dq, capped)
    assert np.max(np.abs(tau)) == pytest.approx(0.2)
    np.testing.assert_allclose(tau, -0.5 * dq * (0.2 / 0.5))


def test_capped_projected_torque_stays_in_the_null_space(arm: ArmModel) -> None:
    """The cap on ``Nᵀ τ₀`` scales it, so it still causes no task acceleration. The
    arm's own M keeps ``|Nᵀ τ₀|`` below ``|τ₀|`` at random poses; an SPD M with an
    eigenvector of small inertia close to the self-motion amplifies it (up to
    ``√cond(M) / 2``)."""
    data = arm.create_data()
    params = RedundancyParams(max_torque_nm=0.05)
    rng = np.random.default_rng(11)
    scaled = 0
    for q in _poses(arm, 20, 11):
        J, y, _, _ = _kinematics(arm, data, q)
        z = np.linalg.svd(task_jacobian(J, y))[2][-1]
        u = z + 0.01 * rng.normal(size=6)
        u /= np.linalg.norm(u)
        M = np.eye(6) - (1.0 - 1e-4) * np.outer(u, u)
        r = redundancy_torque(arm, data, q, np.zeros(6), J, y, params, M)
        assert np.max(np.abs(r.tau_nm)) <= params.max_torque_nm * (1 + 1e-12)
        assert np.max(np.abs(r.tau_secondary_nm)) <= params.max_torque_nm * (1 + 1e-12)
        Jt = task_jacobian(J, y)
        NT = null_space_projector(Jt, M)
        np.testing.assert_allclose(r.tau_nm, r.scale * NT @ r.tau_secondary_nm, atol=1e-12)
        acc = np.linalg.norm(Jt @ np.linalg.solve(M, r.tau_nm))
        assert acc <= 1e-9 * np.linalg.norm(Jt @ np.linalg.solve(M, r.tau_secondary_nm))
        scaled += r.scale < 1.0
    assert scaled > 0


def test_without_inertia_uses_the_pseudo_inverse_projector(arm: ArmModel) -> None:
    data = arm.create_data()
    params = RedundancyParams()
    rng = np.random.default_rng(12)
    for q in _poses(arm, 10, 12):
        J, y, _, _ = _kinematics(arm, data, q)
        dq = rng.normal(size=6) * 0.2
        r = redundancy_torque(arm, data, q, dq, J, y, params)
        NT = null_space_projector(task_jacobian(J, y), damping=params.pinv_damping)
        np.testing.assert_allclose(r.tau_nm, r.scale * NT @ r.tau_secondary_nm, atol=1e-12)
        np.testing.assert_allclose(r.tau_secondary_nm, secondary_torque(arm, data, q, dq, params))


@pytest.mark.parametrize(
    "field",
    [
        "joint_limit_margin_rad",
        "joint_limit_gain_nm_rad",
        "joint2_load_gain",
        "damping_nm_s_rad",
        "max_torque_nm",
        "pinv_damping",
    ],
)
def test_params_are_validated(field: str) -> None:
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match=field):
            RedundancyParams(**{field: bad})
    with pytest.raises(ValueError, match="max_torque_nm"):
        RedundancyParams(max_torque_nm=0.0)
    assert isinstance(RedundancyParams(**{field: 1}).__getattribute__(field), float)


# --- following the null-space torque -------------------------------------------------------------


def _drift(
    arm: ArmModel, data: pin.Data, q: FloatArray, params: RedundancyParams, steps: int, h: float
) -> FloatArray:
    """Follow q̇ = M⁻¹ Nᵀ τ₀ (re-projected each step), joint steps of at most ``h`` rad."""
    q = q.copy()
    for _ in range(steps):
        J, y, M, _ = _kinematics(arm, data, q)
        r = redundancy_torque(arm, data, q, np.zeros(6), J, y, params, M)
        v = np.linalg.solve(M, r.tau_nm)
        peak = float(np.max(np.abs(v)))
        if peak == 0.0:
            break
        q = q + v * (h / peak)
    return q


def _tool(arm: ArmModel, data: pin.Data, q: FloatArray) -> tuple[FloatArray, FloatArray]:
    oMee = arm.forward(data, q)
    return oMee.translation.copy(), oMee.rotation[:, 1].copy()


def test_null_space_drift_lowers_the_joint2_load_and_keeps_the_tool(arm: ArmModel) -> None:
    data = arm.create_data()
    for q0 in _poses(arm, 12, 13):
        q1 = _drift(arm, data, q0, LOAD_ONLY, steps=20, h=0.01)
        assert abs(_g2(arm, data, q1)) < abs(_g2(arm, data, q0))
        p0, y0 = _tool(arm, data, q0)
        p1, y1 = _tool(arm, data, q1)
        assert np.linalg.norm(p1 - p0) < 1e-3
        assert math.degrees(math.acos(min(1.0, float(y0 @ y1)))) < 0.5


def test_null_space_drift_lowers_the_whole_cost(arm: ArmModel) -> None:
    """With every term on (limits included, poses drawn up to the limits)."""
    data = arm.create_data()
    params = RedundancyParams()
    J0, y0, M0, _ = _kinematics(arm, data, arm.neutral())

    def cost(q: FloatArray) -> float:
        r = redundancy_torque(arm, data, q, np.zeros(6), J0, y0, params, M0)
        return r.limit_cost + 0.5 * params.joint2_load_gain * r.joint2_load_nm**2

    for q0 in _poses(arm, 12, 14):
        q1 = _drift(arm, data, q0, params, steps=10, h=0.005)
        assert cost(q1) <= cost(q0) + 1e-9


def test_mean_joint2_load_drops_over_random_poses(arm: ArmModel) -> None:
    data = arm.create_data()
    before, after = [], []
    for q0 in _poses(arm, 30, 15):
        q1 = _drift(arm, data, q0, LOAD_ONLY, steps=40, h=0.01)  # up to 0.4 rad of self-motion
        before.append(abs(_g2(arm, data, q0)))
        after.append(abs(_g2(arm, data, q1)))
        assert np.linalg.norm(_tool(arm, data, q1)[0] - _tool(arm, data, q0)[0]) < 1e-3
    assert np.mean(after) < np.mean(before) - 0.02
    assert sum(a <= b for a, b in zip(after, before, strict=True)) >= 28


# --- cost ----------------------------------------------------------------------------------------


def test_redundancy_torque_is_cheap(arm: ArmModel) -> None:
    """Median ≈ 22 µs per call with M (≈ 22 µs without; 30+ µs when the machine is busy); the
    bound is loose so that a loaded CI runner does not fail it."""
    data = arm.create_data()
    q = _poses(arm, 1, 16)[0]
    J, y, M, _ = _kinematics(arm, data, q)
    params = RedundancyParams()
    dq = np.full(6, 0.1)
    times = []
    for _ in range(300):
        t0 = time.perf_counter()
        redundancy_torque(arm, data, q, dq, J, y, params, M)
        times.append(time.perf_counter() - t0)
    assert float(np.median(times)) < 1e-3
