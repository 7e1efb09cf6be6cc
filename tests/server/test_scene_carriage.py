"""The 3D view follows the carriage: the arm's base and the robot body drawn where the
frame says it is (also while it moves), and clicks checked with the arm mounted there."""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin

from controller.avoidance import Obstacles
from controller.impedance import gains_for
from controller.model import ArmModel
from controller.tank import load_tank
from hardware.carriage import SimCarriageDrive
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.loop import ControlLoop, MoveCarriage, Park
from server.scene import SceneView


def test_the_view_draws_the_arm_where_the_carriage_is_and_checks_clicks_there() -> None:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    loop = ControlLoop(
        sim,
        arm,
        gains_for("improved"),
        clock,
        0.01,
        park_on_shutdown=False,
        obstacles=Obstacles.from_tank(tank),
        tank=tank,
        carriage=SimCarriageDrive(0.9, (0.35, 2.55), sim=sim),
    )
    view = SceneView(arm, tank, loop.latest, obstacles=Obstacles.from_tank(tank))
    try:
        loop.open_lockstep()
        loop.submit(Park())
        loop.run_lockstep(5.0, on_tick=lambda s: bool(s.carriage and s.carriage["parked"]))
        loop.submit(MoveCarriage(position_m=1.6))
        moving = loop.run_lockstep(3.0)
        assert moving is not None and moving.carriage is not None and moving.carriage["moving"]
        view._follow_carriage(moving)  # the redraw's first step
        here = moving.carriage["position_m"]
        assert np.allclose(view.arm.T_world_base.translation, tank.T_world_base(here).translation)
        # Base-mounted visuals moved with it: where they sat relative to the base.
        relative = [
            view.arm.T_world_base.inverse() * g.placement
            for g in view._geom_model.geometryObjects
            if g.parentJoint == 0
        ]
        fresh = [
            arm.T_world_base.inverse() * (arm.T_world_base * g.placement)
            for g in pin.buildGeomFromUrdf(
                arm.model, str(arm.urdf_path), pin.GeometryType.VISUAL
            ).geometryObjects
            if g.parentJoint == 0
        ]
        assert len(relative) == len(fresh)
        for a, b in zip(relative, fresh, strict=True):
            assert np.allclose(a.homogeneous, b.homogeneous, atol=1e-9)
        # Clicks are checked at the stop the arm is mounted at (0.9 m until it stands).
        assert (
            view.proposals._mounted[0].T_world_base.translation[0]
            == arm.T_world_base.translation[0]
        )
        there = loop.run_lockstep(
            20.0, on_tick=lambda s: bool(s.carriage and not s.carriage["moving"])
        )
        assert there is not None and there.carriage_m == 1.6
        view._follow_carriage(there)
        mounted = view.proposals._mounted[0]
        assert np.allclose(mounted.T_world_base.translation, tank.T_world_base(1.6).translation)
        # A click by the fore bulkhead is reachable from 1.6 m: the verdict says so.
        proposal = view.proposals.propose("inner_hull", 1.9, 0.75)
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:  # the verdict comes on the desk's worker
            latest = view.proposals.latest()
            if latest is not None and latest.id == proposal.id and latest.reachable is not None:
                break
            time.sleep(0.05)
        latest = view.proposals.latest()
        assert latest is not None and latest.reachable, latest
    finally:
        loop.close_lockstep()
        view.proposals.close()
