"""Numerical inverse kinematics for the 5-DOF wall task, within joint limits.

Used to decide whether a wall setpoint is reachable (never to command the arm:
the controller is an operational-space impedance law, not IK + position control).
The task is the tool point's position and the direction of the tool y-axis;
the rotation about the tool axis is free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.model import NQ, ArmModel

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class IKResult:
    """Outcome of :func:`solve_tool_pose`.

    Attributes:
        q_rad: Best joint angles found (within the limits) [rad].
        position_error_m: Distance from the tool point to the target [m].
        axis_error_rad: Angle between the tool y-axis and the wanted axis [rad].
        converged: Both errors within the tolerances.
    """

    q_rad: FloatArray
    position_error_m: float
    axis_error_rad: float
    converged: bool


def _errors(
    arm: ArmModel, data: pin.Data, q: FloatArray, p_target: FloatArray, y_target: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    oMee = arm.forward(data, q)
    y_ee = oMee.rotation[:, 1]
    e = np.concatenate([p_target - oMee.translation, np.cross(y_ee, y_target)])
    return e, y_ee, oMee.translation


def solve_tool_pose(
    arm: ArmModel,
    data: pin.Data,
    p_target_world_m: npt.ArrayLike,
    y_axis_world: npt.ArrayLike,
    *,
    q_init_rad: npt.ArrayLike | None = None,
    restarts: int = 8,
    iterations: int = 150,
    tolerance_m: float = 1e-4,
    tolerance_rad: float = 1e-3,
    margin_rad: float = 0.02,
    seed: int = 0,
) -> IKResult:
    """Joint angles that put the tool point at a target with the tool y-axis along a direction.

    Damped least squares on ``[e_p; y_ee × y*]`` with the orientation rows projected
    so that rotation about the tool axis costs nothing; joints clamped
    ``margin_rad`` inside their limits; deterministic restarts from ``seed``.

    Args:
        arm: The arm model.
        data: A ``pin.Data`` of that model owned by the caller's thread.
        p_target_world_m: Target of the tool point, tank frame [m].
        y_axis_world: Wanted tool y-axis direction, tank frame (need not be unit).
        q_init_rad: First initial guess; the neutral pose if ``None``.
        restarts: Extra random initial guesses tried if the first does not converge.
        iterations: Iterations per guess.
        tolerance_m: Position tolerance [m].
        tolerance_rad: Axis tolerance [rad].
        margin_rad: Distance kept from the joint limits [rad].
        seed: Seed of the restarts.
    """
    p_target = np.asarray(p_target_world_m, dtype=np.float64)
    y_target = np.asarray(y_axis_world, dtype=np.float64)
    y_target = y_target / np.linalg.norm(y_target)
    lo = arm.q_min_rad + margin_rad
    hi = arm.q_max_rad - margin_rad
    rng = np.random.default_rng(seed)
    guesses = [np.zeros(NQ) if q_init_rad is None else np.asarray(q_init_rad, dtype=np.float64)]
    guesses += [rng.uniform(lo, hi) for _ in range(restarts)]
    best: IKResult | None = None
    for guess in guesses:
        q = np.clip(guess, lo, hi)
        damping = 1e-2
        for _ in range(iterations):
            e, y_ee, _ = _errors(arm, data, q, p_target, y_target)
            if np.linalg.norm(e[:3]) < tolerance_m and np.linalg.norm(e[3:]) < tolerance_rad:
                break
            J = arm.jacobian(data, q).copy()
            # ẏ_ee = ω × y_ee, so d(y_ee × y*)/dt = [y*]ₓ[y_ee]ₓ ω: rotation about the
            # tool axis drops out by itself ([y_ee]ₓ y_ee = 0).
            J[3:] = pin.skew(y_target) @ pin.skew(y_ee) @ J[3:]
            rhs = np.concatenate([e[:3], -e[3:]])
            dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), rhs)
            q = np.clip(q + dq, lo, hi)
        e, y_ee, _ = _errors(arm, data, q, p_target, y_target)
        pos_err = float(np.linalg.norm(e[:3]))
        axis_err = float(np.arccos(np.clip(y_ee @ y_target, -1.0, 1.0)))
        result = IKResult(
            q_rad=q,
            position_error_m=pos_err,
            axis_error_rad=axis_err,
            converged=pos_err < tolerance_m and axis_err < tolerance_rad,
        )
        if best is None or pos_err + 0.1 * axis_err < (
            best.position_error_m + 0.1 * best.axis_error_rad
        ):
            best = result
        if result.converged:
            return result
    assert best is not None
    return best
