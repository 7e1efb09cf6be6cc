"""Joint 2's load against the simulator (lock-step missions through the console's loop).

Joint 2 carries the whole arm; holding the stretched arm on a far wall point heats its
two MX-106 until they shut down (the report's overheat). The arm's kinematic
redundancy (a 1-D null space, mostly the wrist roll) sheds little of that load; once
latched, the closed chain's actuation redundancy does: the wall carries part of the
weight (controller.impedance.LoadSharing).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from controller.impedance import gains_for
from controller.model import ArmModel
from controller.tank import Tank, load_tank
from controller.target import Target, wall_target
from hardware.sim import SimConfig
from server.simulate import run_mission

#: Far points in front of the carriage, on both side walls: the arm stretched out.
FAR_POINTS = (
    ("inner_hull", 1.39, 0.63),
    ("shell", 1.61, 0.63),
    ("inner_hull", 1.39, 1.06),
    ("shell", 1.61, 1.06),
)


@pytest.fixture(scope="module")
def world() -> tuple[Tank, ArmModel, list[Target]]:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    data = arm.create_data()
    targets = [wall_target(tank, arm, data, *p) for p in FAR_POINTS]
    for t in targets:  # stretched: joint 2 holds most of the arm's weight
        assert abs(arm.gravity(data, t.q_ik_rad)[1]) > 8.0
    return tank, arm, targets


def _mission(
    world: tuple[Tank, ArmModel, list[Target]], *, dwell_s: float, sim: SimConfig, **flags: Any
) -> dict[str, Any]:
    tank, arm, targets = world
    return run_mission(
        targets,
        gains=gains_for("improved", **flags),
        tank=tank,
        arm=arm,
        dwell_s=dwell_s,
        seed=3,
        sim=sim,
    )


def test_joint2_mean_torque_is_lower_with_the_wall_sharing_the_load(
    world: tuple[Tank, ArmModel, list[Target]],
) -> None:
    plain = _mission(world, dwell_s=4.0, sim=SimConfig(), avoidance=False, load_sharing=False)
    shared = _mission(world, dwell_s=4.0, sim=SimConfig(), avoidance=False, load_sharing=True)
    for a, b in zip(plain["points"], shared["points"], strict=True):
        assert a["latched"] and b["latched"]
        # Joint 2 carries well under half of what it carries alone, on every point.
        assert b["j2_mean_abs_torque_latched_nm"] < 0.5 * a["j2_mean_abs_torque_latched_nm"]
    assert shared["j2_mean_abs_torque_nm"] < plain["j2_mean_abs_torque_nm"]
    assert shared["faults"] == [] and shared["runs_with_collision"] == 0


def test_the_null_space_alone_does_not_disturb_the_task(
    world: tuple[Tank, ArmModel, list[Target]],
) -> None:
    """Null-space torque on: every point still latched within the small stroke, no
    fault; its effect on joint 2 is small either way (documented, not asserted)."""
    ns = _mission(
        world, dwell_s=1.0, sim=SimConfig(), avoidance=False, redundancy=True, load_sharing=False
    )
    assert ns["latched_fraction"] == 1.0 and ns["faults"] == []
    assert ns["redundancy"] and not ns["load_sharing"]


@pytest.mark.slow
def test_mission_overheats_joint2_with_the_plain_controller_and_not_with_ours(
    world: tuple[Tank, ArmModel, list[Target]],
) -> None:
    """Four far points, 30 s latched on each, in a hot tank (40 °C air) with servos at
    75 °C from earlier work — the thermal model is first order, so this is the tail of a
    long mission, shortened. Holding the stretched arm, joint 2 of the plain controller
    reaches its 80 °C limit, and the console refuses to send it to the next point (a
    servo at its limit cannot be trusted to hold the arm); with the default improved
    controller the wall carries the load and joint 2 cools."""
    sim = SimConfig(ambient_c=40.0, initial_temperature_c=75.0)
    plain = _mission(world, dwell_s=30.0, sim=sim, avoidance=False, load_sharing=False)
    ours = _mission(world, dwell_s=30.0, sim=sim)
    assert plain["j2_max_temperature_c"] >= 80.0
    assert plain["stopped"] is not None and "J2" in plain["stopped"]
    assert not ours["j2_overheat"] and ours["faults"] == [] and ours["stopped"] is None
    assert ours["points_visited"] == len(FAR_POINTS) and ours["latched_fraction"] == 1.0
    assert ours["load_sharing"]  # an improved default
    assert ours["j2_max_temperature_c"] <= 75.0  # never warmer than it started
    assert ours["runs_with_collision"] == 0
    # What made the difference: joint 2's torque while latched.
    # (the plain run's last point is refused: joint 2 is at its 80 °C limit by then)
    assert plain["points"][-1]["refused"] is not None and "J2" in plain["points"][-1]["refused"]
    j2_plain = np.mean(
        [p["j2_mean_abs_torque_latched_nm"] for p in plain["points"] if p["latched"]]
    )
    j2_ours = np.mean([p["j2_mean_abs_torque_latched_nm"] for p in ours["points"]])
    assert j2_ours < 0.5 * j2_plain
