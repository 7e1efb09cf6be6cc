"""Where the arm is mounted: the carriage position and what depends on it.

A :class:`Mount` is immutable; the control loop swaps its reference (one assignment,
atomic for the readers) once the carriage stands at a new stop, and every other thread
(the routes, the 3D view, the mission runner) reads the current one to compute setpoints
with the arm as it is mounted now.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from controller.avoidance import Obstacles
from controller.model import ArmModel
from controller.tank import Tank


@dataclass(frozen=True, kw_only=True)
class Mount:
    """The arm on the carriage at one stop.

    Attributes:
        carriage_m: Carriage position along the rail from its start [m].
        arm: The nominal model with its base at ``tank.T_world_base(carriage_m)``.
        obstacles: The compartment's obstacles with the robot body at that stop.
    """

    carriage_m: float
    arm: ArmModel
    obstacles: Obstacles


def mount_at(tank: Tank, arm: ArmModel, carriage_m: float | None) -> Mount:
    """``arm`` re-mounted at ``carriage_m`` [m] (``None``: the tank's default stop).

    Raises:
        InvalidTargetError: The position is not finite or off the travel.
    """
    position = tank.carriage.position_m if carriage_m is None else float(carriage_m)
    T_world_base = tank.T_world_base(position)
    moved = arm if _same(arm, T_world_base) else arm.with_base(T_world_base)
    return Mount(carriage_m=position, arm=moved, obstacles=Obstacles.from_tank(tank, position))


def _same(arm: ArmModel, T_world_base: pin.SE3) -> bool:
    return bool(np.allclose(arm.T_world_base.homogeneous, T_world_base.homogeneous, atol=1e-12))
