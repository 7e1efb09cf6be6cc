"""One shut-down joint-2 servo must not drop the arm (issue 18): the real loop in
lock-step on the simulator, with the planner's collision model; the simulator's link
contact and tool truth are the judges."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from controller.avoidance import Obstacles
from controller.fold import FoldSearch, joint2_load_nm
from controller.impedance import Stage, gains_for
from controller.model import ArmModel
from controller.tank import Tank, load_tank
from controller.target import Target, wall_target
from hardware.backend import JointCommand
from hardware.clock import LockstepClock
from hardware.servos import (
    DESIGN_AMBIENT_C,
    MX106_HOLD_NM,
    MX106_PEAK_NM,
    MX_106,
    continuous_torque_nm,
    steady_temperature_c,
    time_to_temperature_s,
)
from hardware.sim import SimConfig, SimulatedArm
from server.alarms import Alarm, AlarmKind
from server.degraded import FOLD_SEARCH_WORK, STANDBY_WORK, J2Mode, J2Pair
from server.loop import (
    ClearTarget,
    ControlLoop,
    InjectFault,
    LoopState,
    RecoverServo,
    Resume,
    SetTarget,
    Snapshot,
)
from server.planning import Planner
from server.wire import frame_json, state_frame

MASTER, SLAVE = 1, 2


# --- what one servo holds ---------------------------------------------------------------------


def test_the_holding_torque_settles_at_the_warning_level_and_the_peak_does_not_trip() -> None:
    assert steady_temperature_c(MX_106, MX106_HOLD_NM, DESIGN_AMBIENT_C) == pytest.approx(70.0)
    assert MX106_HOLD_NM < continuous_torque_nm(MX_106, ambient_c=25.0, ceiling_c=80.0) < 5.0
    # Below the overload timer's 99.5 % of Goal Torque 1023, with room for the supply's sag.
    assert 0.97 * MX_106.goal_torque_max_nm > MX106_PEAK_NM
    # The closed form against the thermal ODE the simulator integrates (10 ms steps).
    c, r = MX_106.heat_capacity_j_k, MX_106.thermal_resistance_k_w
    i_a = MX106_PEAK_NM / MX_106.torque_constant_nm_per_a + MX_106.standby_current_a
    temp, t = 70.0, 0.0
    while temp < 80.0:
        temp += 0.01 * (i_a**2 * MX_106.winding_resistance_ohm - (temp - 25.0) / r) / c
        t += 0.01
    expected = time_to_temperature_s(MX_106, MX106_PEAK_NM, from_c=70.0, to_c=80.0, ambient_c=25.0)
    assert t == pytest.approx(expected, rel=0.01) and t > 30.0
    # Holding torque from 79 °C never reaches 80 °C.
    assert time_to_temperature_s(MX_106, MX106_HOLD_NM, from_c=60, to_c=80, ambient_c=25) == (
        float("inf")
    )
    assert SimConfig().heat_capacity_j_k[0] == c and SimConfig().thermal_resistance_k_w[0] == r


def test_the_command_map_puts_joint_2_on_the_live_servo() -> None:
    with pytest.raises(ValueError, match="joint2_master_share"):
        JointCommand(torque_nm=np.zeros(5), q6_goal_rad=0.0, joint2_master_share=1.5)
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    with sim:
        sim.enable_torque()
        tau = np.array([0.0, 5.0, 0.0, 0.0, 0.0])
        sent = sim.write(JointCommand(torque_nm=tau, q6_goal_rad=0.0, joint2_master_share=0.0))
        assert sent.torque_nm[1] == pytest.approx(5.0, abs=0.01)
        clock.sleep_until(0.005)
        servo = sim.truth().servo_torque_nm
        assert servo[MASTER] == 0.0 and servo[SLAVE] == pytest.approx(5.0, abs=0.01)


# --- the loop ---------------------------------------------------------------------------------


@dataclass
class Rig:
    tank: Tank
    arm: ArmModel
    sim: SimulatedArm
    loop: ControlLoop

    def target(self) -> Target:
        return wall_target(self.tank, self.arm, self.arm.create_data(), "inner_hull", 0.9, 0.75)

    def joint2_alarm(self) -> Alarm:
        (alarm,) = [a for a in self.loop.alarms.latched() if a.kind == AlarmKind.JOINT2]
        return alarm


@pytest.fixture(scope="module")
def planner() -> Iterator[Planner]:
    tank = load_tank()
    p = Planner(ArmModel.load(T_world_base=tank.T_world_base()), tank)
    yield p
    p.close()


@pytest.fixture
def rig(planner: Planner) -> Iterator[Rig]:
    tank, arm = planner.tank, planner.arm
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=2))
    loop = ControlLoop(
        sim,
        arm,
        gains_for("improved"),
        clock,
        0.01,
        park_on_shutdown=False,
        obstacles=Obstacles.from_tank(tank),
        planner=planner,
    )
    loop.open_lockstep()
    try:
        yield Rig(tank=tank, arm=arm, sim=sim, loop=loop)
    finally:
        loop.close_lockstep()


def latched(s: Snapshot) -> bool:
    return s.stage is Stage.COMPLIANT and s.magnet_on


def lose_master(rig: Rig, watch_s: float) -> tuple[float, float, set[str], float]:
    """Shut the J2 master down (overheat, as ``POST /api/sim/fault``) and watch: (worst
    tool fall [m], largest tool displacement [m], links that touched, live servo's
    hottest [°C])."""
    p0 = rig.sim.truth().p_tool_world_m.copy()
    n_log = len(rig.sim.collision_log)
    worst = [0.0, 0.0, 0.0]

    def watch(_: Snapshot) -> None:
        truth = rig.sim.truth()
        worst[0] = max(worst[0], float(p0[2] - truth.p_tool_world_m[2]))
        worst[1] = max(worst[1], float(np.linalg.norm(truth.p_tool_world_m - p0)))
        worst[2] = max(worst[2], float(rig.sim.read().temperature_c[SLAVE]))

    rig.loop.submit(InjectFault(kind="overheat", servo=MASTER, value=85.0))
    rig.loop.run_lockstep(watch_s, on_tick=watch)
    hits = {f"{c.link}/{c.obstacle}" for c in rig.sim.collision_log[n_log:]}
    return worst[0], worst[1], hits, worst[2]


def test_a_j2_servo_lost_during_the_approach_folds_the_arm_and_holds_it(rig: Rig) -> None:
    rig.loop.submit(SetTarget(target=rig.target(), setpoint_id="wall"))
    rig.loop.run_lockstep(2.0, on_tick=latched)
    snap = rig.loop.tick_once()
    assert snap.stage is Stage.APPROACH and not snap.magnet_on
    q_loss = rig.sim.truth().q_rad
    fall, _, hits, hottest = lose_master(rig, 6.0)
    assert fall <= 0.05, f"the tool fell {fall * 100:.1f} cm"
    assert hits == set()
    reading = rig.sim.read()
    assert reading.torque_limit[MASTER] == 0.0 and reading.torque_limit[SLAVE] == 1.0
    assert not reading.errors[SLAVE] and hottest < 70.0
    snap = rig.loop.tick_once()
    assert snap.state is LoopState.PROTECTIVE_STOP and snap.target is None
    assert rig.loop.joint2.mode is J2Mode.FOLD and rig.loop.joint2.master_share == 0.0
    q = rig.sim.truth().q_rad
    # Only J3 and J5 folded; J1, J4 held and J2 (on one servo) within its sag.
    assert np.abs(q[[0, 3]] - q_loss[[0, 3]]).max() < 0.05
    load = joint2_load_nm(rig.arm, rig.arm.create_data(), q, 0.2)
    assert load <= MX106_PEAK_NM
    assert abs(rig.sim.gravity_torque(q)[1]) <= MX106_PEAK_NM
    text = rig.joint2_alarm().message
    assert "J2 master lost" in text and "J2 slave" in text and "recover the j2 pair" in text.lower()
    assert "Folded" in text
    # Honest about the heat: within the holding torque it says so, else when it gives out.
    if load > MX106_HOLD_NM:
        assert "reaches 80 °C in about" in text
    else:
        assert "holds for good" in text
    # Resume only through the guards: refused while the master is down.
    mark = rig.loop.events_since(0)[0]
    rig.loop.submit(Resume())
    snap = rig.loop.tick_once()
    assert snap.state is LoopState.PROTECTIVE_STOP
    assert any(e["type"] == "rejected" for e in rig.loop.events_since(mark)[1])
    # Cooled: the pair recovers together, the degraded mode ends, resume holds still.
    rig.sim.set_temperature(MASTER, 40.0)
    rig.loop.run_lockstep(1.0)
    rig.loop.submit(RecoverServo(servo=MASTER))
    rig.loop.run_lockstep(0.5)
    assert rig.loop.joint2.mode is J2Mode.NORMAL and rig.loop.joint2.master_share == 0.5
    rig.loop.submit(Resume())
    snap = rig.loop.tick_once()
    assert snap.state is LoopState.RUNNING
    q_before = rig.sim.truth().q_rad
    rig.loop.run_lockstep(1.0)
    assert np.abs(rig.sim.truth().q_rad - q_before).max() < 0.05
    assert not rig.joint2_alarm().active


def test_a_j2_servo_lost_while_latched_stays_latched(rig: Rig) -> None:
    rig.loop.submit(SetTarget(target=rig.target(), setpoint_id="wall"))
    last = rig.loop.run_lockstep(20.0, on_tick=latched)
    assert last is not None and latched(last)
    rig.loop.run_lockstep(1.0)
    _, moved, hits, _ = lose_master(rig, 4.0)
    assert moved <= 0.01, f"the tool moved {moved * 100:.1f} cm"
    assert hits == set() and rig.sim.truth().latched
    reading = rig.sim.read()
    assert reading.torque_limit[SLAVE] == 1.0 and not reading.errors[SLAVE]
    assert rig.loop.joint2.mode is J2Mode.LATCHED
    assert "stays latched" in rig.joint2_alarm().message


def test_a_j2_servo_lost_at_the_rest_pose_holds_the_arm(rig: Rig) -> None:
    rig.loop.run_lockstep(1.0)
    fall, _, hits, _ = lose_master(rig, 4.0)
    assert fall <= 0.01 and hits == set()
    assert rig.sim.read().torque_limit[SLAVE] == 1.0


def test_an_early_warning_stops_the_approach_and_moves_to_a_pose_one_servo_holds(
    rig: Rig,
) -> None:
    rig.loop.submit(SetTarget(target=rig.target(), setpoint_id="wall"))
    rig.loop.run_lockstep(2.5, on_tick=latched)
    q_warn = rig.sim.truth().q_rad
    load_before = joint2_load_nm(rig.arm, rig.arm.create_data(), q_warn, 0.2)
    n_log = len(rig.sim.collision_log)
    rig.loop.submit(InjectFault(kind="overheat", servo=SLAVE, value=72.0))  # warm, not shut
    rig.loop.run_lockstep(0.2)
    snap = rig.loop.tick_once()
    warning = rig.joint2_alarm()
    assert "approach is stopped" in warning.message, warning.message
    assert snap.target is None and snap.state is LoopState.RUNNING
    rig.loop.run_lockstep(6.0)
    q = rig.sim.truth().q_rad
    assert rig.loop.joint2.mode is J2Mode.NORMAL  # arrived; the law holds there
    # The true arm's joint-2 gravity torque there is one servo's to hold for good.
    assert abs(rig.sim.gravity_torque(q)[1]) <= MX106_HOLD_NM
    assert load_before > MX106_HOLD_NM
    assert rig.sim.collision_log[n_log:] == []
    q_end = rig.sim.truth().q_rad
    rig.loop.run_lockstep(1.0)
    assert np.abs(rig.sim.truth().q_rad - q_end).max() < 0.05  # held, no drift


# --- the frame, and no tick waiting on a search ------------------------------------------


def test_the_frame_says_what_is_held_what_is_not_and_what_to_do(rig: Rig) -> None:
    rig.loop.run_lockstep(1.0)
    assert state_frame(rig.loop.tick_once()).joint2 is None
    lose_master(rig, 2.0)
    frame = state_frame(rig.loop.tick_once())
    j2 = frame.joint2
    assert j2 is not None and j2.mode == "fold"
    assert j2.lost_servo == "J2 master" and j2.live_servo == "J2 slave" and j2.cause == "overheat"
    assert j2.hold_nm == pytest.approx(MX106_HOLD_NM, abs=0.01)
    assert j2.peak_nm == pytest.approx(MX106_PEAK_NM, abs=0.01)
    q = rig.sim.truth().q_rad
    assert j2.load_nm == pytest.approx(joint2_load_nm(rig.arm, rig.arm.create_data(), q, 0.2), 0.05)
    assert "J2 slave alone" in j2.held
    assert j2.not_held and "recover the J2 pair" in j2.action
    assert j2.message == rig.joint2_alarm().message
    # Round trip through the wire's JSON.
    assert json.loads(frame_json(rig.loop.tick_once()))["joint2"]["mode"] == "fold"


def test_no_tick_waits_on_a_fold_search(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    works: list[int] = []
    run = FoldSearch.run

    def counted(self: FoldSearch, work: int = 10**9) -> bool:
        works.append(work)
        return run(self, work)

    monkeypatch.setattr(FoldSearch, "run", counted)
    # An early warning's fold, then a loss in the approach: every search in slices.
    rig.loop.submit(SetTarget(target=rig.target(), setpoint_id="wall"))
    rig.loop.run_lockstep(2.5, on_tick=latched)
    rig.loop.submit(InjectFault(kind="overheat", servo=SLAVE, value=72.0))
    rig.loop.run_lockstep(3.0)
    rig.loop.submit(SetTarget(target=rig.target(), setpoint_id="wall2"))
    rig.loop.run_lockstep(1.5, on_tick=latched)
    lose_master(rig, 3.0)
    assert works, "the loop searched no fold"
    assert max(works) <= FOLD_SEARCH_WORK
    assert STANDBY_WORK in works  # the standby fold, kept while normal


def test_a_short_joint_2_folds_in_the_tick_of_the_loss_from_the_standby(rig: Rig) -> None:
    # Stopped on the way to the wall (the law holds there), with a live servo that gives
    # less than joint 2 needs (its peak at 90 % of the load): joint 2 is short from the
    # first tick of the loss, so the fold must not wait on a search.
    rig.loop.submit(SetTarget(target=rig.target(), setpoint_id="wall"))
    rig.loop.run_lockstep(2.0, on_tick=latched)
    rig.loop.submit(ClearTarget())
    rig.loop.run_lockstep(0.5)
    q = rig.sim.truth().q_rad
    load = joint2_load_nm(rig.arm, rig.arm.create_data(), q, 0.2)
    rig.loop.joint2 = J2Pair(rig.arm, rig.loop.planner, peak_nm=0.9 * load, hold_nm=0.7 * load)
    rig.loop.run_lockstep(1.5)  # normal: the standby fold is searched meanwhile
    fall, _, hits, _ = lose_master(rig, 3.0)
    assert rig.loop.joint2.fold_source == "standby"
    assert fall <= 0.05 and hits == set()
