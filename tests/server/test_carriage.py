"""The carriage: the drives, the loop's refusals and its re-mounting, in lock-step; the
property that the carriage never moves with the magnet on or the arm unparked."""

from __future__ import annotations

import contextlib
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.avoidance import Obstacles
from controller.errors import UnreachableTargetError
from controller.impedance import Stage, gains_for
from controller.model import ArmModel
from controller.park import PARK_Q_RAD
from controller.tank import load_tank
from controller.target import wall_target
from hardware.carriage import CarriageError, ManualCarriageDrive, SimCarriageDrive
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.loop import (
    CARRIAGE_PARK_TOLERANCE_RAD,
    ConfirmCarriage,
    ControlLoop,
    EmergencyStop,
    MoveCarriage,
    Park,
    ProtectiveStop,
    ReleaseLatch,
    Resume,
    SetTarget,
    Snapshot,
)
from server.planning import Planner

TANK = load_tank()
TRAVEL = (TANK.carriage.travel_min_m, TANK.carriage.travel_max_m)


def make_loop(
    manual: bool = False, planner: Planner | None = None
) -> tuple[ControlLoop, SimulatedArm]:
    arm = ArmModel.load(T_world_base=TANK.T_world_base())
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=TANK, nominal=arm, config=SimConfig(seed=0))
    start = TANK.carriage.position_m
    drive = (
        ManualCarriageDrive(start, TRAVEL) if manual else SimCarriageDrive(start, TRAVEL, sim=sim)
    )
    loop = ControlLoop(
        sim,
        arm,
        gains_for("improved"),
        clock,
        0.01,
        park_on_shutdown=False,
        obstacles=Obstacles.from_tank(TANK),
        tank=TANK,
        carriage=drive,
        planner=planner,
    )
    loop.open_lockstep()
    return loop, sim


def _rejections(loop: ControlLoop, mark: int, command: str) -> list[dict[str, Any]]:
    return [
        e for e in loop.events_since(mark)[1] if e["type"] == "rejected" and e["command"] == command
    ]


def _target_here(loop: ControlLoop, wall: str, u_m: float, v_m: float) -> SetTarget:
    mount = loop.mount
    assert mount is not None
    target = wall_target(
        TANK, mount.arm, mount.arm.create_data(), wall, u_m, v_m, obstacles=mount.obstacles
    )
    return SetTarget(target=target, setpoint_id=f"sp-{wall}-{u_m}", carriage_m=mount.carriage_m)


# --- the drives ----------------------------------------------------------------------------------


def test_the_simulated_drive_moves_at_its_speed_and_reports_the_position_while_moving() -> None:
    mounted: list[float] = []

    class Sim:
        def mount_at(self, carriage_m: float) -> None:
            mounted.append(carriage_m)

    drive = SimCarriageDrive(1.0, TRAVEL, speed_m_s=0.2, sim=Sim())
    drive.start(2.0, now_s=10.0)
    halfway = drive.poll(12.5)
    assert halfway.moving and math.isclose(halfway.position_m, 1.5)
    assert mounted == []  # the base moves once the carriage stands
    there = drive.poll(15.5)
    assert not there.moving and there.position_m == 2.0 and mounted == [2.0]
    drive.start(1.0, now_s=20.0)
    drive.halt(21.0)  # a stop on the way: it stands where it got
    stopped = drive.poll(30.0)
    assert not stopped.moving and math.isclose(stopped.position_m, 1.8) and mounted[-1] == 1.8


@pytest.mark.parametrize("bad", [math.nan, math.inf, TRAVEL[1] + 0.5, TRAVEL[0] - 0.5])
def test_a_drive_refuses_a_target_off_the_travel_and_changes_nothing(bad: float) -> None:
    for drive in (SimCarriageDrive(1.0, TRAVEL), ManualCarriageDrive(1.0, TRAVEL)):
        with pytest.raises(CarriageError):
            drive.start(bad, now_s=0.0)
        assert drive.poll(5.0).position_m == 1.0 and not drive.poll(5.0).moving


def test_a_manual_drive_asks_the_operator_and_waits_for_the_confirmation() -> None:
    drive = ManualCarriageDrive(1.0, TRAVEL)
    with pytest.raises(CarriageError, match="no carriage move"):
        drive.confirm(1.2)
    drive.start(1.6, now_s=0.0)
    asked = drive.poll(100.0)
    assert asked.moving and "1.60 m" in asked.awaiting and asked.position_m == 1.0
    drive.confirm(1.58)  # where it actually stands
    done = drive.poll(100.0)
    assert not done.moving and done.position_m == 1.58 and done.awaiting == ""


# --- the loop ------------------------------------------------------------------------------------


def test_a_move_is_refused_unparked_or_latched_then_done_parked_and_everything_remounted() -> None:
    loop, sim = make_loop()
    loop.run_lockstep(0.3)
    mark = loop.events_since(0)[0]
    loop.submit(MoveCarriage(position_m=1.5))
    loop.run_lockstep(0.1)
    (refusal,) = _rejections(loop, mark, "carriage")
    assert "not parked" in refusal["reason"]
    # Latched on the wall: refused with the magnet named.
    loop.submit(_target_here(loop, "inner_hull", 0.9, 0.75))
    latched = loop.run_lockstep(40.0, on_tick=lambda s: s.magnet_on and s.stage is Stage.COMPLIANT)
    assert latched is not None and latched.magnet_on
    mark = loop.events_since(0)[0]
    loop.submit(MoveCarriage(position_m=1.5))
    after = loop.run_lockstep(0.5)
    assert after is not None and after.carriage is not None
    (refusal,) = _rejections(loop, mark, "carriage")
    assert "magnet is on" in refusal["reason"] and after.carriage["position_m"] == 0.9
    # Release, park, move: the model, the obstacles and the simulator's base follow.
    loop.submit(ReleaseLatch())
    loop.run_lockstep(1.0)
    loop.submit(Park())
    parked = loop.run_lockstep(30.0, on_tick=lambda s: bool(s.carriage and s.carriage["parked"]))
    assert parked is not None and parked.carriage is not None and parked.carriage["parked"]
    assert parked.reading is not None
    assert np.abs(parked.reading.q_rad - np.array(PARK_Q_RAD)).max() <= CARRIAGE_PARK_TOLERANCE_RAD
    loop.submit(MoveCarriage(position_m=1.5))
    moving = loop.run_lockstep(2.0)
    assert moving is not None and moving.carriage is not None and moving.carriage["moving"]
    assert 0.9 < moving.carriage["position_m"] < 1.5 and moving.carriage_m == 0.9
    mark = loop.events_since(0)[0]
    loop.submit(_target_here(loop, "inner_hull", 0.9, 0.75))  # no setpoint while it moves
    loop.run_lockstep(0.1)
    assert any("moving" in e["reason"] for e in _rejections(loop, mark, "setpoint"))
    there = loop.run_lockstep(20.0, on_tick=lambda s: bool(s.carriage and not s.carriage["moving"]))
    assert there is not None and there.carriage_m == 1.5
    moved_base = np.asarray(TANK.T_world_base(1.5).translation)
    assert loop.mount is not None and np.allclose(
        loop.mount.arm.T_world_base.translation, moved_base
    )
    assert np.allclose(sim.nominal.T_world_base.translation, moved_base) and sim.carriage_m == 1.5
    assert loop.obstacles is not None
    assert np.allclose(loop.obstacles.body_center_m, TANK.robot_body(1.5).center_m)
    # The simulated tool is where the re-mounted model says (the same joints, moved base).
    p_model = loop.mount.arm.forward(loop.mount.arm.create_data(), sim.truth().q_rad).translation
    assert np.linalg.norm(np.asarray(p_model) - sim.truth().p_tool_world_m) < 0.05
    # A setpoint checked at the old stop is refused; one checked here is reached.
    stale = _target_here(loop, "inner_hull", 1.5, 0.75)
    mark = loop.events_since(0)[0]
    loop.submit(SetTarget(target=stale.target, setpoint_id="stale", carriage_m=0.9))
    loop.run_lockstep(0.1)
    assert any(
        "checked at carriage 0.90 m" in e["reason"] for e in _rejections(loop, mark, "setpoint")
    )
    loop.submit(stale)
    done = loop.run_lockstep(40.0, on_tick=lambda s: s.magnet_on and s.stage is Stage.COMPLIANT)
    assert done is not None and done.magnet_on and not done.collisions
    loop.close_lockstep()


def test_a_manual_carriage_keeps_the_arm_parked_until_the_operator_confirms() -> None:
    loop, _ = make_loop(manual=True)
    loop.submit(Park())
    loop.run_lockstep(10.0, on_tick=lambda s: bool(s.carriage and s.carriage["parked"]))
    loop.submit(MoveCarriage(position_m=1.2))
    asked = loop.run_lockstep(30.0)
    assert asked is not None and asked.carriage is not None
    assert asked.carriage["moving"] and "1.20 m" in asked.carriage["awaiting"]
    assert asked.carriage_m == 0.9
    mark = loop.events_since(0)[0]
    loop.submit(ConfirmCarriage(position_m=math.nan))  # bad input changes nothing
    still = loop.run_lockstep(0.1)
    assert _rejections(loop, mark, "carriage") and still is not None and still.carriage_m == 0.9
    loop.submit(ConfirmCarriage(position_m=1.19))
    done = loop.run_lockstep(0.1)
    assert done is not None and done.carriage_m == 1.19 and done.carriage is not None
    assert not done.carriage["moving"]
    loop.close_lockstep()


# --- the property --------------------------------------------------------------------------------

_POSITIONS = st.sampled_from([0.6, 0.9, 1.2, 1.5])
_COMMANDS = st.one_of(
    st.tuples(st.just("park")),
    st.tuples(st.just("move"), _POSITIONS),
    st.tuples(st.just("setpoint"), st.sampled_from([(0.75, 0.75), (1.0, 0.9)])),
    st.tuples(st.just("release")),
    st.tuples(st.just("estop")),
    st.tuples(st.just("stop")),
    st.tuples(st.just("resume")),
    st.tuples(st.just("run"), st.sampled_from([0.2, 1.0, 4.0, 12.0])),
)


def _parked_now(s: Snapshot) -> bool:
    assert s.reading is not None
    off = np.abs(np.asarray(s.reading.q_rad) - np.array(PARK_Q_RAD)).max()
    return (not s.magnet_on) and (not s.reading.magnet_on) and off <= CARRIAGE_PARK_TOLERANCE_RAD


@settings(
    max_examples=12,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(st.lists(_COMMANDS, min_size=3, max_size=9))
def test_the_carriage_never_moves_with_the_magnet_on_or_the_arm_unparked(
    commands: list[tuple[Any, ...]],
) -> None:
    loop, sim = make_loop()
    previous = loop.tick_once()
    violations: list[str] = []

    def watch(s: Snapshot) -> bool:
        nonlocal previous
        assert s.carriage is not None and previous.carriage is not None
        if s.carriage["position_m"] != previous.carriage["position_m"] and not (
            _parked_now(previous) and _parked_now(s)
        ):
            violations.append(f"moved at t={s.t_s:.2f} s with the arm unparked or magnet on")
        if s.carriage_m != previous.carriage_m and sim.carriage_m != s.carriage_m:
            violations.append("the model was re-mounted without the simulator's base")
        previous = s
        return False

    for command in commands:
        verb = command[0]
        if verb == "park":
            loop.submit(Park())
        elif verb == "move":
            loop.submit(MoveCarriage(position_m=command[1]))
        elif verb == "setpoint":
            u, v = command[1]
            assert loop.mount is not None
            # Out of reach from this stop: nothing sent.
            with contextlib.suppress(UnreachableTargetError):
                loop.submit(_target_here(loop, "inner_hull", loop.mount.carriage_m + u - 0.9, v))
        elif verb == "release":
            loop.submit(ReleaseLatch())
        elif verb == "estop":
            loop.submit(EmergencyStop(reason="property"))
        elif verb == "stop":
            loop.submit(ProtectiveStop(reason="property"))
        elif verb == "resume":
            loop.submit(Resume())
        loop.run_lockstep(command[1] if verb == "run" else 0.3, on_tick=watch)
    loop.close_lockstep()
    assert not violations, violations


def test_joint2s_fold_proofs_move_with_the_carriage() -> None:
    """After a move, joint 2's pair proves its folds on the arm and the collision model of
    the new stop, not the planner's model of the stop the console started at."""
    planner = Planner(ArmModel.load(T_world_base=TANK.T_world_base()), TANK)
    loop, _ = make_loop(planner=planner)
    try:
        assert loop.joint2.collision is not None
        assert loop.joint2.collision.carriage_m == TANK.carriage.position_m
        loop.submit(Park())
        loop.run_lockstep(30.0, on_tick=lambda s: bool(s.carriage and s.carriage["parked"]))
        loop.submit(MoveCarriage(position_m=1.5))
        there = loop.run_lockstep(
            20.0,
            on_tick=lambda s: s.carriage_m == 1.5 and not s.carriage["moving"],  # type: ignore[index]
        )
        assert there is not None and there.carriage_m == 1.5
        assert loop.joint2.collision.carriage_m == 1.5
        assert np.allclose(
            loop.joint2.arm.T_world_base.translation, TANK.T_world_base(1.5).translation
        )
    finally:
        loop.close_lockstep()
        planner.close()
