"""Obstacle avoidance against the simulator, in lock-step through the console's loop.

The scenario: latched low on the shell (below the rail's height), the next setpoint is
low on the inner hull, on the other side of the rail. The straight approach runs the
forearm into the rail; the avoiding controller goes over it through intermediate
setpoints (C.4). The simulator reports link collisions (it does not resolve them).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from controller.avoidance import Obstacles
from controller.impedance import Stage, gains_for
from controller.model import ArmModel
from controller.tank import Tank, load_tank
from controller.target import Target, wall_target
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.loop import ControlLoop, LoopState, ReleaseLatch, SetTarget, Snapshot
from server.simulate import run_mission
from server.wire import frame_dict


@pytest.fixture(scope="module")
def world() -> tuple[Tank, ArmModel, Target, Target]:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    data = arm.create_data()
    shell = wall_target(tank, arm, data, "shell", 1.8, 0.4)
    hull = wall_target(tank, arm, data, "inner_hull", 1.2, 0.4)
    rail_z = tank.rail.start_m[2]
    assert shell.p_desired_world_m[2] < rail_z and hull.p_desired_world_m[2] < rail_z
    assert (shell.p_desired_world_m[1] - 0.6) * (hull.p_desired_world_m[1] - 0.6) < 0
    return tank, arm, shell, hull


def _cross_the_rail(
    world: tuple[Tank, ArmModel, Target, Target], *, avoidance: bool
) -> dict[str, Any]:
    """Latch on the shell, release, go to the inner hull; record every snapshot of the
    second leg."""
    tank, arm, shell, hull = world
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=2))
    gains = gains_for("improved", avoidance=avoidance, redundancy=False, load_sharing=False)
    loop = ControlLoop(
        sim, arm, gains, clock, 0.01, park_on_shutdown=False, obstacles=Obstacles.from_tank(tank)
    )
    loop.open_lockstep()
    try:
        loop.submit(SetTarget(target=shell, setpoint_id="shell"))
        loop.run_lockstep(
            15.0, on_tick=lambda s: s.stage is Stage.COMPLIANT and sim.truth().latched
        )
        assert sim.truth().latched, "the first leg must latch"
        loop.run_lockstep(1.0)
        loop.submit(ReleaseLatch())
        loop.run_lockstep(0.5)
        n_before = len(sim.collision_log)
        loop.submit(SetTarget(target=hull, setpoint_id="hull"))
        leg: list[Snapshot] = []

        def record(s: Snapshot) -> bool:
            leg.append(s)
            return s.stage is Stage.COMPLIANT and sim.truth().latched

        loop.run_lockstep(20.0, on_tick=record)
        loop.run_lockstep(0.5, on_tick=lambda s: leg.append(s) and False)
        return {
            "leg": leg,
            "collisions": sim.collision_log[n_before:],
            "latched": sim.truth().latched,
            "latched_on": sim.truth().contact_wall,
        }
    finally:
        loop.close_lockstep()


@pytest.fixture(scope="module")
def plain(world: tuple[Tank, ArmModel, Target, Target]) -> dict[str, Any]:
    return _cross_the_rail(world, avoidance=False)


@pytest.fixture(scope="module")
def avoiding(world: tuple[Tank, ArmModel, Target, Target]) -> dict[str, Any]:
    return _cross_the_rail(world, avoidance=True)


def test_plain_controller_hits_the_rail_and_the_avoiding_one_does_not(
    plain: dict[str, Any], avoiding: dict[str, Any]
) -> None:
    hit = {(c.link, c.obstacle) for c in plain["collisions"]}
    assert any(obstacle == "rail" for _, obstacle in hit), hit
    assert avoiding["collisions"] == []
    assert avoiding["latched"] and avoiding["latched_on"] == "inner_hull"
    # The controller's own clearance figure agrees: it kept off everything.
    clearances = [
        s.diagnostics.min_clearance_m
        for s in avoiding["leg"]
        if s.diagnostics is not None and s.diagnostics.min_clearance_m is not None
    ]
    assert clearances and min(clearances) > 0.0


def test_setpoint_below_the_rail_is_reached_through_intermediate_setpoints(
    avoiding: dict[str, Any], world: tuple[Tank, ArmModel, Target, Target]
) -> None:
    tank, _, _, hull = world
    diags = [s.diagnostics for s in avoiding["leg"] if s.diagnostics is not None]
    count = diags[0].waypoint_count
    assert count >= 2
    # Visited in order, each once, and only the final setpoint gets the stage logic.
    indices = [d.waypoint_index for d in diags]
    assert indices == sorted(indices) and indices[-1] == count
    assert set(range(count + 1)) <= set(indices)
    for d in diags:
        if d.waypoint_index < count:
            assert d.stage is Stage.APPROACH
            assert not d.ramp_done
            assert d.p_goal_world_m is not None
            assert not np.allclose(d.p_goal_world_m, hull.p_desired_world_m)
    # The route went over the rail: the tool rose above it on the way.
    rail_top = tank.rail.start_m[2] + tank.rail.radius_m
    assert max(d.p_ee_world_m[2] for d in diags) > rail_top
    assert diags[-1].stage is Stage.COMPLIANT
    assert diags[-1].position_error_m <= 0.02 + 0.012  # the margin, plus the standoff


def test_snapshots_publish_the_avoidance_figures(avoiding: dict[str, Any]) -> None:
    snap = next(
        s for s in avoiding["leg"] if s.diagnostics is not None and s.diagnostics.active_pairs
    )
    out = frame_dict(snap)
    assert set(out["torques_nm"]) >= {"avoidance", "redundancy", "load_share", "total"}
    assert out["torques_nm"]["avoidance"] != [0.0] * 6
    av = out["avoidance"]
    assert av["enabled"] and av["requested"]
    assert av["pair"] == av["pairs"][0] and "/" in av["pair"]
    assert 0 <= av["waypoint"] <= av["waypoints"]
    assert isinstance(av["min_distance_m"], float)
    assert out["redundancy"]["enabled"] is False and out["redundancy"]["load_sharing"] is False


def test_loop_without_obstacles_says_avoidance_is_not_acting(
    world: tuple[Tank, ArmModel, Target, Target],
) -> None:
    tank, arm, shell, _ = world
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    gains = gains_for("improved", avoidance=True)
    loop = ControlLoop(sim, arm, gains, clock, 0.01, park_on_shutdown=False)
    first = loop.open_lockstep()
    try:
        loop.submit(SetTarget(target=shell, setpoint_id="x"))
        snap = loop.tick_once()
    finally:
        loop.close_lockstep()
    assert first.state is LoopState.RUNNING
    assert snap.options == {
        "avoidance": False,
        "avoidance_requested": True,
        "redundancy": False,
        "load_sharing": True,
    }
    av = frame_dict(snap)["avoidance"]
    assert av["enabled"] is False and av["requested"] is True and av["min_distance_m"] is None


def test_mission_across_the_rail_reports_the_collisions_per_option(
    world: tuple[Tank, ArmModel, Target, Target],
) -> None:
    """The mission runner's summary counts the points with a collision."""
    tank, arm, shell, hull = world
    common: dict[str, Any] = {"tank": tank, "arm": arm, "dwell_s": 0.5, "seed": 2}
    plain = run_mission([shell, hull], gains=gains_for("improved", avoidance=False), **common)
    ours = run_mission([shell, hull], gains=gains_for("improved", avoidance=True), **common)
    assert plain["runs_with_collision"] >= 1 and ours["runs_with_collision"] == 0
    assert ours["latched_fraction"] == 1.0 and ours["avoidance"] and not plain["avoidance"]
    assert "rail" in " ".join(plain["points"][1]["collisions"])
