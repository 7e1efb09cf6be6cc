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


@dataclass(frozen=True, kw_only=True)
class ParkGains:
    """Gains of the park move.

    Attributes:
        stiffness_nm_rad: Joint stiffness toward the moving reference [N·m/rad].
        damping_nm_s_rad: Joint damping [N·m·s/rad].
        speed_rad_s: Speed of the reference [rad/s] (slow: the tank is cluttered).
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
    tolerance_rad: float = 0.05
    settle_speed_rad_s: float = 0.05


@dataclass(frozen=True, kw_only=True)
class ParkMemory:
    """The moving reference and when it was last advanced."""

    q_ref_rad: FloatArray
    t_s: float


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
) -> tuple[ControlCommand, ParkMemory, bool]:
    """One tick of the park move: ``τ = K (q_ref − q) − D q̇ + G(q)``.

    Returns ``(command, memory, parked)``.
    """
    dt = max(state.t_s - memory.t_s, 0.0)
    step = np.asarray(q_park_rad) - memory.q_ref_rad
    max_step = gains.speed_rad_s * dt
    q_ref = memory.q_ref_rad + np.clip(step, -max_step, max_step)
    q, dq = state.q_rad, state.dq_rad_s
    tau = gains.stiffness_nm_rad * (q_ref - q) - gains.damping_nm_s_rad * dq + arm.gravity(data, q)
    tau = np.clip(tau, -torque_limit_nm, torque_limit_nm)
    parked = bool(
        np.all(np.abs(q - q_park_rad) < gains.tolerance_rad)
        and np.all(np.abs(dq) < gains.settle_speed_rad_s)
    )
    command = ControlCommand(torque_nm=tau, q6_goal_rad=float(q_ref[NQ - 1]), magnet_on=False)
    return command, ParkMemory(q_ref_rad=q_ref, t_s=state.t_s), parked
