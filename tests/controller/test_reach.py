"""The default tank is sized so that large parts of at least four walls are in reach."""

from __future__ import annotations

import numpy as np

from controller.errors import UnreachableTargetError
from controller.model import ArmModel
from controller.tank import load_tank
from controller.target import wall_target


def test_large_parts_of_four_walls_are_reachable_from_some_carriage_position() -> None:
    tank = load_tank()
    carriage = tank.carriage
    # Rail coordinate of the arm base: the base x minus the carriage position.
    base_x0 = tank.T_world_base(carriage.position_m).translation[0] - carriage.position_m
    arms: dict[float, ArmModel] = {}
    fractions = {}
    for wall in tank.walls:
        reached = total = 0
        for u in np.linspace(0.1, wall.size_u_m - 0.1, 5):
            for v in np.linspace(0.1, wall.size_v_m - 0.1, 4):
                if not wall.contains(u, v):
                    continue
                total += 1
                x = float(wall.point(u, v)[0])
                position = round(
                    float(np.clip(x - base_x0, carriage.travel_min_m, carriage.travel_max_m)), 2
                )
                arm = arms.setdefault(
                    position, ArmModel.load(T_world_base=tank.T_world_base(position))
                )
                try:
                    wall_target(tank, arm, arm.create_data(), wall.name, u, v)
                    reached += 1
                except UnreachableTargetError:
                    pass
        fractions[wall.name] = reached / total
    large = [name for name, f in fractions.items() if f >= 0.4]
    assert len(large) >= 4, fractions
