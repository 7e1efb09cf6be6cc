"""Folding the arm so that one joint-2 servo can carry it (issue 18).

Joint 2 is driven by two servos that share its torque. With one of them lost, the
other must carry the whole gravity torque of joint 2, ``G₂(q)``, which for the
stretched arm is about 11 N·m while one MX-106 gives about 7 N·m for a few seconds and
4.4 N·m for good (``hardware.servos``). ``G₂`` is the weight of everything beyond
joint 2 times its horizontal lever about joint 2's axis: J3 (the elbow) and J5 (the
wrist pitch) shorten that lever by folding the forearm and the tool back toward the
shoulder; J4 is the forearm's roll and does not (it turns the wrist about the
forearm's own axis). So a fold moves J3 and J5 only and leaves J1, J2, J4 and J6 where
they are — joint 2, the weak one, is never asked to move.

:func:`fold_goal` picks the smallest such fold (max-norm joint motion) that brings the
load under a bound, keeps the tool from going down, and whose straight joint-space
segment from the present pose is collision-free with the planner's certified check
(:meth:`controller.collision.CollisionModel.segment_clear`); :func:`fold_path` times it.
Pure functions: no threads, no hardware.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.collision import CollisionData, CollisionModel
from controller.model import NQ, ArmModel
from controller.park import timed_path
from controller.path import JointPath

FloatArray = npt.NDArray[np.float64]

#: The joints a fold moves (0-based: J3 and J5).
FOLD_JOINTS: tuple[int, int] = (2, 4)
#: Standard gravity [m/s²].
_G = 9.81


@dataclass(frozen=True, kw_only=True)
class FoldParams:
    """How a fold is searched for.

    Attributes:
        payload_margin_kg: Mass assumed at the tool beyond the nominal model when judging
            the load [kg]: the real arm carries a payload the URDF does not (the
            simulator draws 0.05–0.20 kg), and the fold's bound must hold for it.
        steps: Grid points per fold joint over its range (J3 and J5).
        max_fold_rad: Largest motion of a fold joint considered [rad].
        clearance_m: Clearance the fold's straight segment keeps from every obstacle [m].
        resolution_rad: The segment check's resolution [rad].
        max_tool_drop_m: The tool may end at most this much lower than it started [m]
            (a fold lifts or keeps the tool; it must not throw it down).
        speed_rad_s: Top joint speed of the timed fold [rad/s].
        accel_rad_s2: Its acceleration [rad/s²].
    """

    payload_margin_kg: float = 0.2
    steps: int = 41
    max_fold_rad: float = 2.5
    clearance_m: float = 0.005
    resolution_rad: float = 0.05
    max_tool_drop_m: float = 0.02
    speed_rad_s: float = 1.5
    accel_rad_s2: float = 6.0

    def __post_init__(self) -> None:
        for name in ("payload_margin_kg", "clearance_m", "max_tool_drop_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"FoldParams.{name} must be finite and >= 0, got {value!r}")
        for name in ("max_fold_rad", "resolution_rad", "speed_rad_s", "accel_rad_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"FoldParams.{name} must be finite and > 0, got {value!r}")
        if self.steps < 3:
            raise ValueError(f"FoldParams.steps must be >= 3, got {self.steps}")


@dataclass(frozen=True, kw_only=True)
class FoldGoal:
    """A fold found by :func:`fold_goal`.

    Attributes:
        q_rad: The folded pose [rad] (J3 and J5 changed only).
        load_nm: Its joint-2 load bound, :func:`joint2_load_nm` [N·m].
        load_from_nm: The same bound at the start pose [N·m].
        motion_rad: Largest joint motion of the fold [rad].
        tool_rise_m: How much higher the tool ends than it started [m] (≥ −max drop).
    """

    q_rad: FloatArray
    load_nm: float
    load_from_nm: float
    motion_rad: float
    tool_rise_m: float


def joint2_load_nm(
    arm: ArmModel, data: pin.Data, q_rad: npt.ArrayLike, payload_kg: float = 0.0
) -> float:
    """A bound on joint 2's gravity torque at ``q_rad`` [N·m]: ``|G₂(q)|`` of the nominal
    model plus ``payload_kg`` at the tool, on the side that adds to it.

    The payload's share is ``m g`` at the tool point through the linear part of the tool
    Jacobian: ``(J_vᵀ [0, 0, m g])₂``.
    """
    q = np.asarray(q_rad, dtype=np.float64)
    g2 = float(arm.gravity(data, q)[1])
    if payload_kg <= 0.0:
        return abs(g2)
    J = arm.jacobian(data, q)
    extra = float(J[:3, 1] @ np.array([0.0, 0.0, payload_kg * _G]))
    return abs(g2) + abs(extra)


def fold_goal(
    arm: ArmModel,
    data: pin.Data,
    collision: CollisionModel,
    collision_data: CollisionData,
    q_rad: npt.ArrayLike,
    bound_nm: float,
    params: FoldParams | None = None,
) -> FoldGoal | None:
    """The smallest fold of J3 and J5 from ``q_rad`` whose joint-2 load bound is at most
    ``bound_nm``, with the tool not lower than ``max_tool_drop_m`` below where it is, and
    a collision-free straight segment to it; ``None`` if the grid has none.

    Candidates are tried smallest motion first (max-norm), so the first clear one is the
    quickest fold; a pose already under the bound is its own goal (no motion).
    """
    p = params or FoldParams()
    q0 = np.asarray(q_rad, dtype=np.float64).reshape(NQ)
    load0 = joint2_load_nm(arm, data, q0, p.payload_margin_kg)
    z0 = float(arm.forward(data, q0).translation[2])
    if load0 <= bound_nm:
        return FoldGoal(
            q_rad=q0, load_nm=load0, load_from_nm=load0, motion_rad=0.0, tool_rise_m=0.0
        )
    j3, j5 = FOLD_JOINTS
    axes = []
    for j in (j3, j5):
        lo = max(arm.q_min_rad[j], q0[j] - p.max_fold_rad)
        hi = min(arm.q_max_rad[j], q0[j] + p.max_fold_rad)
        axes.append(np.linspace(lo, hi, p.steps))
    found: list[tuple[float, float, float, FloatArray]] = []
    for a3 in axes[0]:
        for a5 in axes[1]:
            q = q0.copy()
            q[j3], q[j5] = a3, a5
            motion = float(np.max(np.abs(q - q0)))
            load = joint2_load_nm(arm, data, q, p.payload_margin_kg)
            if load > bound_nm:
                continue
            rise = float(arm.forward(data, q).translation[2]) - z0
            if rise < -p.max_tool_drop_m:
                continue
            found.append((motion, load, rise, q))
    found.sort(key=lambda c: (c[0], c[1]))
    for motion, load, rise, q in found:
        if collision.segment_clear(collision_data, q0, q, p.clearance_m, p.resolution_rad):
            return FoldGoal(
                q_rad=q, load_nm=load, load_from_nm=load0, motion_rad=motion, tool_rise_m=rise
            )
    return None


def fold_path(
    q_from_rad: npt.ArrayLike, goal: FoldGoal, params: FoldParams | None = None
) -> JointPath:
    """The fold as a timed straight joint-space path (trapezoidal, rest to rest)."""
    p = params or FoldParams()
    q0 = np.asarray(q_from_rad, dtype=np.float64).reshape(NQ)
    return timed_path(np.stack([q0, goal.q_rad]), p.speed_rad_s, p.accel_rad_s2)
