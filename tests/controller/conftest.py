"""Fixtures the planning tests share (collision, goals, planner): the packaged compartment,
the arm mounted at the default carriage position, and its coal collision model. A test
module that needs another arm or tank defines its own fixture of the same name."""

from __future__ import annotations

import numpy as np
import pytest

from controller.collision import CollisionModel
from controller.model import ArmModel
from controller.tank import Tank, load_tank
from controller.target import Target


@pytest.fixture(scope="module")
def tank() -> Tank:
    return load_tank()


@pytest.fixture(scope="module")
def arm(tank: Tank) -> ArmModel:
    return ArmModel.load(T_world_base=tank.T_world_base())


@pytest.fixture(scope="module")
def cm(arm: ArmModel, tank: Tank) -> CollisionModel:
    return CollisionModel.build(arm, tank)


def unchecked_target(tank: Tank, wall: str, u: float, v: float, standoff: float = 0.01) -> Target:
    """The setpoint without the reachability check of ``wall_target`` (that is what the
    goal search and the planner decide, under test here)."""
    p, n = tank.point_on_wall(wall, u, v)
    return Target(
        wall=wall,
        u_m=u,
        v_m=v,
        p_wall_world_m=p,
        normal_world=n,
        p_desired_world_m=p + standoff * n,
        y_desired_world=-n,
        standoff_m=standoff,
        q_ik_rad=np.zeros(6),
    )
