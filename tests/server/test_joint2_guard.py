"""The planner's joint-2 guard in the console (issue 18): its figures are the MX-106's, and
on a guarded plan a J2 servo lost anywhere along the approach does not drop the arm —
the real loop in lock-step on the simulator, whose link contact and tool truth judge."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from controller.avoidance import Obstacles
from controller.errors import UnreachableTargetError
from controller.impedance import Stage, gains_for
from controller.j2guard import HOLD_NM, PEAK_NM, GuardParams
from controller.model import ArmModel
from controller.target import wall_target
from hardware.clock import LockstepClock
from hardware.servos import MX106_HOLD_NM, MX106_PEAK_NM
from hardware.sim import SimConfig, SimulatedArm
from server.loop import ControlLoop, InjectFault, SetTarget, Snapshot
from server.planning import Planner, j2_guard_limits
from server.settings import Settings

MASTER, SLAVE = 1, 2
#: A point the guard accepts (its plan holds on one servo all the way).
POINT = ("inner_hull", 0.9, 0.75)


def test_the_guards_figures_are_one_mx106s() -> None:
    assert pytest.approx(MX106_PEAK_NM, abs=1e-3) == PEAK_NM
    assert pytest.approx(MX106_HOLD_NM, abs=1e-3) == HOLD_NM
    guard = j2_guard_limits().j2_guard
    assert guard == GuardParams(peak_nm=MX106_PEAK_NM, hold_nm=MX106_HOLD_NM)
    assert Settings().planner_j2_guard is False  # off unless asked (it refuses most points)


@pytest.fixture(scope="module")
def planner() -> Iterator[Planner]:
    from controller.tank import load_tank

    tank = load_tank()
    p = Planner(ArmModel.load(T_world_base=tank.T_world_base()), tank, j2_guard=True)
    assert p.limits is not None and p.limits.j2_guard is not None
    yield p
    p.close()


def _loop(planner: Planner) -> tuple[SimulatedArm, ControlLoop]:
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=planner.tank, nominal=planner.arm, config=SimConfig(seed=2))
    loop = ControlLoop(
        sim,
        planner.arm,
        gains_for("improved"),
        clock,
        0.01,
        park_on_shutdown=False,
        obstacles=Obstacles.from_tank(planner.tank),
        planner=planner,
    )
    loop.open_lockstep()
    return sim, loop


def _lose_master(sim: SimulatedArm, loop: ControlLoop, after_s: float) -> tuple[float, set[str]]:
    """Shut the J2 master down (overheat, as ``POST /api/sim/fault``) and watch: the
    tool's worst fall [m] and the links that touched."""
    p0 = sim.truth().p_tool_world_m.copy()
    n_log = len(sim.collision_log)
    worst = [0.0]

    def watch(_: Snapshot) -> None:
        worst[0] = max(worst[0], float(p0[2] - sim.truth().p_tool_world_m[2]))

    loop.submit(InjectFault(kind="overheat", servo=MASTER, value=85.0))
    loop.run_lockstep(after_s, on_tick=watch)
    return worst[0], {f"{c.link}/{c.obstacle}" for c in sim.collision_log[n_log:]}


def _latched(s: Snapshot) -> bool:
    return s.stage is Stage.COMPLIANT and s.magnet_on


def test_a_j2_servo_lost_anywhere_on_a_guarded_approach_does_not_drop_the_arm(
    planner: Planner,
) -> None:
    arm, tank = planner.arm, planner.tank
    target = wall_target(tank, arm, arm.create_data(), *POINT)
    sim, loop = _loop(planner)
    try:
        loop.submit(SetTarget(target=target, setpoint_id="p"))
        last = loop.run_lockstep(20.0, on_tick=_latched)
        assert last is not None and _latched(last)
        t_latch = last.t_s
    finally:
        loop.close_lockstep()
    # From the start of the transit to the last leg, just before the magnet latches.
    for fraction in (0.15, 0.45, 0.75, 0.95):
        sim, loop = _loop(planner)
        try:
            loop.submit(SetTarget(target=target, setpoint_id="p"))
            loop.run_lockstep(fraction * t_latch, on_tick=_latched)
            assert not loop.tick_once().magnet_on
            fall, hits = _lose_master(sim, loop, 5.0)
            reading = sim.read()
            assert fall <= 0.05, f"at {fraction:.0%} the tool fell {fall * 100:.1f} cm"
            assert hits == set(), f"at {fraction:.0%}: {hits}"
            assert reading.torque_limit[SLAVE] == 1.0 and not reading.errors[SLAVE]
        finally:
            loop.close_lockstep()


def test_a_point_the_guard_refuses_is_refused_before_the_arm_moves(planner: Planner) -> None:
    arm, tank = planner.arm, planner.tank
    # A point of the bench's draw whose last leg no servo alone holds: a loss at its
    # pre-pose dropped the arm 36 cm onto the robot body (bench_j2_loss.py --pose).
    target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.536, 0.555)
    with pytest.raises(UnreachableTargetError, match="no path that one J2 servo could hold"):
        planner.plan(target, (0.0, 1.35, -2.45, 0.0, 1.0, 0.0))
    sim, loop = _loop(planner)
    try:
        q0 = sim.truth().q_rad.copy()
        loop.submit(SetTarget(target=target, setpoint_id="p"))
        loop.run_lockstep(2.0)
        events = loop.events_since(0)[1]
        assert any(
            e.get("type") == "rejected" and "one J2 servo" in str(e.get("reason")) for e in events
        )
        assert np.abs(sim.truth().q_rad - q0).max() < 0.05
    finally:
        loop.close_lockstep()


def test_the_benchs_worst_approach_case_falls_under_5_cm_without_the_guard() -> None:
    """``bench_j2_loss.py --n 6 --after 10``'s worst approach case of the session before
    (inner_hull 0.536, 0.555, the simulator's seed 4, the loss at 70 % of the time to
    latch) with the guard off, the default: the bench measured 5.09 cm with the 4 cm fold
    stage and 4.38 cm with 3.5 cm; this run, with a planner of its own, 4.1 cm (its plan
    need not be the bench's: the planner's budget is CPU time)."""
    from controller.tank import load_tank

    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    plain = Planner(arm, tank)
    try:
        target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.536, 0.555)

        def run(until_s: float) -> tuple[SimulatedArm, ControlLoop, Snapshot | None]:
            clock = LockstepClock()
            sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=4))
            loop = ControlLoop(
                sim,
                arm,
                gains_for("improved"),
                clock,
                0.01,
                park_on_shutdown=False,
                obstacles=Obstacles.from_tank(tank),
                planner=plain,
            )
            loop.open_lockstep()
            loop.submit(SetTarget(target=target, setpoint_id="p"))
            return sim, loop, loop.run_lockstep(until_s, on_tick=_latched)

        sim, loop, last = run(25.0)
        loop.close_lockstep()
        assert last is not None and _latched(last)
        sim, loop, _ = run(0.7 * last.t_s)
        try:
            assert not loop.tick_once().magnet_on
            fall, hits = _lose_master(sim, loop, 10.0)
            assert fall <= 0.05, f"the tool fell {fall * 100:.1f} cm"
            assert hits == set()
        finally:
            loop.close_lockstep()
    finally:
        plain.close()
