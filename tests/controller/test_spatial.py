"""The spatial spring (eq. 2.5) and the SE(3) helpers."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.spatial import (
    SpringStiffness,
    orientation_error,
    spring_energy,
    spring_wrench,
    swing_toward,
)

finite = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)


def _spd(seed: int, scale: float) -> np.ndarray:
    A = np.random.default_rng(seed).normal(size=(3, 3))
    return scale * (A @ A.T + 0.1 * np.eye(3))


@settings(max_examples=60, deadline=None)
@given(rot=vec3, trans=vec3, seed=st.integers(0, 10_000))
def test_wrench_is_minus_the_gradient_of_the_spring_energy(
    rot: np.ndarray, trans: np.ndarray, seed: int
) -> None:
    """Along every body twist T of ψ_e: W · T = −dV/dt (finite differences on SE(3))."""
    rng = np.random.default_rng(seed)
    Kc = rng.normal(size=(3, 3))
    K = SpringStiffness(K_t=_spd(seed, 200.0), K_o=_spd(seed + 1, 3.0), K_c=Kc + Kc.T)
    H = pin.SE3(pin.exp3(1.2 * rot), 0.3 * trans)
    m, f = spring_wrench(H, K)
    eps = 1e-6
    for k in range(6):
        twist = np.zeros(6)  # pinocchio's body twist [v; ω]
        twist[k] = eps
        up = spring_energy(H * pin.exp6(pin.Motion(twist)), K)
        down = spring_energy(H * pin.exp6(pin.Motion(-twist)), K)
        dV = (up - down) / (2 * eps)
        work = np.concatenate([f, m])[k]
        assert abs(work + dV) <= 1e-5 * (1.0 + abs(dV))


def test_pure_translation_gives_a_pure_force_toward_the_setpoint() -> None:
    K = SpringStiffness.diagonal(5.0, 0.6)  # Table 1
    p = np.array([0.02, -0.01, 0.03])
    m, f = spring_wrench(pin.SE3(np.eye(3), p), K)
    np.testing.assert_allclose(m, 0.0, atol=1e-15)
    np.testing.assert_allclose(f, -5.0 * p)


def test_pure_rotation_gives_a_pure_moment_about_the_axis() -> None:
    K = SpringStiffness.diagonal(300.0, 4.0)
    axis = np.array([0.0, 0.6, 0.8])
    m, f = spring_wrench(pin.SE3(pin.exp3(0.3 * axis), np.zeros(3)), K)
    np.testing.assert_allclose(f, 0.0, atol=1e-14)
    np.testing.assert_allclose(m / np.linalg.norm(m), -axis, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(m), 4.0 * np.sin(0.3), rtol=1e-12)


@settings(max_examples=40, deadline=None)
@given(rot=vec3, trans=vec3)
def test_isotropic_fast_path_equals_the_general_formula(rot: np.ndarray, trans: np.ndarray) -> None:
    fast = SpringStiffness.diagonal(250.0, 3.0)
    general = SpringStiffness(
        K_t=250.0 * np.eye(3), K_o=3.0 * np.eye(3) + 1e-300, K_c=np.zeros((3, 3))
    )
    assert fast.isotropic is not None and general.isotropic is None
    H = pin.SE3(pin.exp3(2.0 * rot), trans)
    for a, b in zip(spring_wrench(H, fast), spring_wrench(H, general), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(rot=vec3, target=vec3)
def test_swing_toward_aligns_the_tool_axis_without_twisting_about_it(
    rot: np.ndarray, target: np.ndarray
) -> None:
    if np.linalg.norm(target) < 1e-3:
        target = np.array([0.0, 0.0, 1.0])
    R = pin.exp3(3.0 * rot)
    Rd = swing_toward(R, target)
    np.testing.assert_allclose(Rd[:, 1], target / np.linalg.norm(target), atol=1e-9)
    np.testing.assert_allclose(Rd @ Rd.T, np.eye(3), atol=1e-9)
    # The turn from R to Rd is about an axis perpendicular to the tool axis.
    w = pin.log3(Rd @ R.T)
    if np.linalg.norm(w) > 1e-6 and abs(np.linalg.norm(w) - np.pi) > 1e-3:
        assert abs(w @ R[:, 1]) < 1e-7


def _energy_over_the_virtual_joint(
    R: np.ndarray, p: np.ndarray, y_d: np.ndarray, K: SpringStiffness
) -> tuple[float, float]:
    """(φ*, V(φ*) − V(0)): the turn about ``y_d`` of the swing frame that minimises the
    spring energy, by a dense scan refined with golden-section search (no closed form)."""
    Rs = swing_toward(R, y_d)
    y = y_d / np.linalg.norm(y_d)

    def V(phi: float) -> float:
        Rd = pin.exp3(phi * y) @ Rs
        return spring_energy(pin.SE3(Rd, np.zeros(3)).actInv(pin.SE3(R, p)), K)

    grid = np.linspace(-np.pi, np.pi, 721)
    i = int(np.argmin([V(g) for g in grid]))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    g = (np.sqrt(5.0) - 1.0) / 2.0
    for _ in range(80):
        c, d = b - g * (b - a), a + g * (b - a)
        a, b = (a, d) if V(c) < V(d) else (c, b)
    phi = 0.5 * (a + b)
    return float(phi), V(phi) - V(0.0)


@settings(max_examples=25, deadline=None)
@given(rot=vec3, target=vec3, trans=vec3)
def test_the_swing_frame_is_the_virtual_joints_optimum_for_an_isotropic_spring(
    rot: np.ndarray, target: np.ndarray, trans: np.ndarray
) -> None:
    """Minimising the whole spring energy (eq. 2.5's potential) over the virtual joint
    about the wall normal lands on the swing frame when K_t and K_o are isotropic."""
    if np.linalg.norm(target) < 1e-3:
        target = np.array([0.0, 0.0, 1.0])
    R = pin.exp3(2.5 * rot)
    if float(R[:, 1] @ target) / np.linalg.norm(target) < -0.95:
        return  # near antiparallel: the swing's axis is a choice
    K = SpringStiffness.diagonal(250.0, 3.0)
    phi, gain = _energy_over_the_virtual_joint(R, 0.2 * trans, target, K)
    assert abs(phi) < 1e-4 and gain > -1e-9


def test_the_swing_frame_is_not_the_optimum_for_an_anisotropic_rotational_stiffness() -> None:
    """With K_o = diag(1, 3, 9) and the tool axis 51° off the normal, the energy-optimal
    turn about the normal is 19° (found here by minimisation), and turning there stores a
    fifth less energy than the swing frame does."""
    K = SpringStiffness(K_t=250.0 * np.eye(3), K_o=np.diag([1.0, 3.0, 9.0]), K_c=np.zeros((3, 3)))
    R = pin.exp3(np.array([1.0, 0.3, -0.8]))
    y_d = np.array([0.3, 0.9, 0.2])
    phi, gain = _energy_over_the_virtual_joint(R, np.zeros(3), y_d, K)
    H_swing = pin.SE3(swing_toward(R, y_d), np.zeros(3)).actInv(pin.SE3(R, np.zeros(3)))
    at_swing = spring_energy(H_swing, K)
    assert abs(phi) > 0.2  # [rad]
    assert gain < -0.1 * at_swing  # [J]
    # The same spring made isotropic (its mean stiffness) has its optimum back at zero.
    iso = SpringStiffness.diagonal(250.0, float(np.trace(K.K_o)) / 3.0)
    phi_iso, _ = _energy_over_the_virtual_joint(R, np.zeros(3), y_d, iso)
    assert abs(phi_iso) < 1e-4


def test_orientation_error_is_axis_times_sine() -> None:
    u = np.array([1.0, 2.0, 2.0]) / 3.0
    R_ee = pin.exp3(np.array([0.1, -0.4, 0.2]))
    R_d = pin.exp3(0.5 * u) @ R_ee
    np.testing.assert_allclose(orientation_error(R_ee, R_d), u * np.sin(0.5), atol=1e-12)
