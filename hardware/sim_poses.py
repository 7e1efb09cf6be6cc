"""Poses the simulator's tests and benchmarks start from (``tests/hardware``, ``bench``).

One search, so that a benchmark measures the scene a test checks.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from controller.avoidance import Obstacles, clearances
from controller.ik import solve_tool_pose
from controller.model import ArmModel
from controller.tank import Tank

FloatArray = npt.NDArray[np.float64]


def pose_facing_wall(
    tank: Tank,
    arm: ArmModel,
    wall: str,
    u_m: float,
    v_m: float,
    gap_m: float,
    *,
    clearance_m: float = 0.005,
    tries: int = 40,
    seed: int = 1,
) -> tuple[FloatArray, FloatArray]:
    """Joint angles [rad] with the tool ``gap_m`` off ``wall`` at ``(u_m, v_m)`` on its
    face, facing it, and every link more than ``clearance_m`` clear of the rail, the
    carriage and the walls (the simulator's links push off obstacles they touch); and
    the wall's inward normal there. IK from ``tries`` seeded random starts, the first
    that fits.

    Raises:
        ValueError: No start gave such a pose (the point is out of reach, or every
            pose reaching it touches something): move the point or widen ``tries``.
    """
    data = arm.create_data()
    obstacles = Obstacles.from_tank(tank)
    p, n = tank.point_on_wall(wall, u_m, v_m)
    rng = np.random.default_rng(seed)
    for _ in range(tries):
        q_init = rng.uniform(arm.q_min_rad, arm.q_max_rad)
        ik = solve_tool_pose(arm, data, p + gap_m * n, -n, q_init_rad=q_init)
        if not ik.converged:
            continue
        cl = clearances(arm, data, ik.q_rad, obstacles, target_wall=wall, target_point=p)
        if min(c.distance_m for c in cl) > clearance_m:
            return ik.q_rad, n
    raise ValueError(
        f"no pose with the tool {gap_m} m off {wall} at (u, v) = ({u_m}, {v_m}) m and every "
        f"link {clearance_m} m clear in {tries} IK starts: move the point or try more starts"
    )
