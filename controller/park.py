"""A slow joint-space move to a rest pose, for stops that end with torque off.

A brakeless arm falls when its torque is removed, so an emergency stop first
holds, then walks the joints to a folded pose at low speed with gravity
compensation, and only then lets the caller remove torque (stop category 1).
Pure function, like the impedance law.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.impedance import ArmState, ControlCommand
from controller.model import NQ, ArmModel

FloatArray = npt.NDArray[np.float64]

#: The rest pose an e-stop parks in: upper arm up, forearm folded down beside it [rad]
#: (also where the simulated arm starts).
PARK_Q_RAD: tuple[float, ...] = (0.0, 1.35, -2.45, 0.0, 1.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class ParkGains:
    """Gains of the park move.

    Attributes:
        stiffness_nm_rad: Joint stiffness toward the moving reference [N·m/rad].
        damping_nm_s_rad: Joint damping [N·m·s/rad].
        speed_rad_s: Top speed of the reference [rad/s] (slow: the tank is cluttered).
        accel_rad_s2: Its acceleration and deceleration [rad/s²]: a trapezoidal profile,
            so the joints do not overshoot the top speed when the walk starts (a step in
            the reference speed made them reach 1.5× it).
        tolerance_rad: Parked when every joint is this close [rad].
        settle_speed_rad_s: ... and slower than this [rad/s].
    """

    stiffness_nm_rad: FloatArray = field(
        default_factory=lambda: np.array([15.0, 30.0, 15.0, 6.0, 6.0, 2.0])
    )
    damping_nm_s_rad: FloatArray = field(
        default_factory=lambda: np.array([2.0, 3.0, 1.5, 0.6, 0.6, 0.2])
    )
    speed_rad_s: float = 0.25
    accel_rad_s2: float = 0.5
    tolerance_rad: float = 0.05
    settle_speed_rad_s: float = 0.05


@dataclass(frozen=True, kw_only=True)
class ParkMemory:
    """The moving reference, its speed, and when it was last advanced."""

    q_ref_rad: FloatArray
    t_s: float
    v_ref_rad_s: FloatArray = field(default_factory=lambda: np.zeros(NQ))


def start_park(state: ArmState) -> ParkMemory:
    """Begin a park move from the measured pose (no torque jump)."""
    return ParkMemory(q_ref_rad=np.array(state.q_rad, dtype=np.float64), t_s=state.t_s)


def park_step(
    arm: ArmModel,
    data: pin.Data,
    state: ArmState,
    q_park_rad: FloatArray,
    gains: ParkGains,
    memory: ParkMemory,
    torque_limit_nm: FloatArray,
    feedforward_nm: FloatArray | None = None,
) -> tuple[ControlCommand, ParkMemory, bool]:
    """One tick of the park move: ``τ = K (q_ref − q) + D (q̇_ref − q̇) + G(q) + τ_ff``.

    Each joint's reference follows a trapezoidal speed profile toward ``q_park_rad``
    (top speed ``speed_rad_s``, acceleration ``accel_rad_s2``), and the damping acts on
    the speed error, so the joint tracks the reference's speed without a lag to make up.

    ``feedforward_nm`` (default none) carries what the controller had learned about the
    real arm — its frozen integral, which balances the payload and friction the nominal
    ``G(q)`` misses — into the first seconds of a park from a latch.

    Returns ``(command, memory, parked)``.
    """
    dt = max(state.t_s - memory.t_s, 0.0)
    q_ref, v_ref = _advance(memory, np.asarray(q_park_rad, dtype=np.float64), gains, dt)
    q, dq = state.q_rad, state.dq_rad_s
    # At least critical damping of each joint's own inertia (the diagonal of M(q), the
    # reflected rotor inertia included): an underdamped joint overshoots the reference
    # speed when the walk starts or when it brakes from a motion.
    inertia = np.diag(arm.mass_matrix(data, q))
    damping = np.maximum(
        gains.damping_nm_s_rad, 2.0 * np.sqrt(gains.stiffness_nm_rad * np.maximum(inertia, 0.0))
    )
    tau = gains.stiffness_nm_rad * (q_ref - q) + damping * (v_ref - dq) + arm.gravity(data, q)
    if feedforward_nm is not None:
        tau = tau + feedforward_nm
    tau = np.clip(tau, -torque_limit_nm, torque_limit_nm)
    parked = bool(
        np.all(np.abs(q - q_park_rad) < gains.tolerance_rad)
        and np.all(np.abs(dq) < gains.settle_speed_rad_s)
    )
    command = ControlCommand(torque_nm=tau, q6_goal_rad=float(q_ref[NQ - 1]), magnet_on=False)
    return command, ParkMemory(q_ref_rad=q_ref, t_s=state.t_s, v_ref_rad_s=v_ref), parked


def _advance(
    memory: ParkMemory, q_goal_rad: FloatArray, gains: ParkGains, dt: float
) -> tuple[FloatArray, FloatArray]:
    """The reference ``dt`` later: per joint, accelerate toward the top speed, and brake
    so as to stop on the goal (``|v| ≤ √(2 a d)``)."""
    remaining = q_goal_rad - memory.q_ref_rad
    direction = np.sign(remaining)
    distance = np.abs(remaining)
    v = memory.v_ref_rad_s * direction  # speed along the way to the goal
    a = gains.accel_rad_s2
    v_cap = np.minimum(gains.speed_rad_s, np.sqrt(2.0 * a * distance))
    v_new = np.clip(np.minimum(v + a * dt, v_cap), 0.0, None)
    step = np.minimum(0.5 * (v + v_new) * dt, distance)
    q_ref = memory.q_ref_rad + direction * step
    arrived = step >= distance
    v_out = np.where(arrived, 0.0, direction * v_new)
    return np.where(arrived, q_goal_rad, q_ref), v_out
