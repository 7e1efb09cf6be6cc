"""The loop with the global planner (issue 16), in lock-step on the simulator.

A setpoint without a plan is planned from the measured pose (the arm holds; a ``plan``
event says so) and then followed; a clear while the planner works drops the request; a
point with no path is refused with ``kind: no_plan``; a stall gets one replan, then the
verdict; an e-stop retreats along the plan's checked paths instead of walking straight
into the rail. The simulator's link contact is the judge of collisions.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from controller.avoidance import Obstacles
from controller.impedance import Stage, gains_for
from controller.model import ArmModel
from controller.park import PARK_Q_RAD
from controller.tank import Tank, load_tank
from controller.target import SMALL_STROKE_REACH_M, Target, wall_target
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.loop import ClearTarget, ControlLoop, EmergencyStop, LoopState, SetTarget, Snapshot
from server.planning import Planner
from server.wire import validate_event


@dataclass
class Rig:
    tank: Tank
    arm: ArmModel
    sim: SimulatedArm
    loop: ControlLoop
    planner: Planner

    def target(self, wall: str, u: float, v: float) -> Target:
        return wall_target(self.tank, self.arm, self.arm.create_data(), wall, u, v)

    def run(self, duration_s: float, until: Callable[[Snapshot], bool]) -> Snapshot:
        last = self.loop.run_lockstep(duration_s, on_tick=until)
        assert last is not None
        return last

    def events(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.loop.events_since(0)[1] if e["type"] == kind]


def _rig(config: SimConfig) -> Iterator[Rig]:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=config)
    planner = Planner(arm, tank)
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
        yield Rig(tank=tank, arm=arm, sim=sim, loop=loop, planner=planner)
    finally:
        loop.close_lockstep()
        planner.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    yield from _rig(SimConfig(seed=3))


def _latched(s: Snapshot) -> bool:
    return s.stage is Stage.COMPLIANT and s.magnet_on


def test_a_setpoint_is_planned_from_the_measured_pose_then_followed_to_the_latch(
    rig: Rig,
) -> None:
    # The report's local approach stays 17.6 cm short here (issue 16).
    target = rig.target("ceiling", 0.6, 0.9)
    rig.loop.submit(SetTarget(target=target, setpoint_id="sp"))
    first = rig.loop.tick_once()
    # The arm holds while the planner works, and the frame says for what.
    assert first.planning is not None and first.planning["setpoint_id"] == "sp"
    assert first.target is None and first.stage is Stage.HOLD
    second = rig.loop.tick_once()
    assert second.planning is None
    assert second.target is not None and second.target.plan is not None
    plan = second.target.plan
    assert np.max(np.abs(plan.transit.q_start_rad - first.reading.q_rad)) < 0.05  # type: ignore[union-attr]
    outcomes = [e["outcome"] for e in rig.events("plan")]
    assert outcomes == ["planning", "planned"]
    for event in rig.events("plan"):
        validate_event(event)
    transit_seen = False

    def until(s: Snapshot) -> bool:
        nonlocal transit_seen
        d = s.diagnostics
        transit_seen |= bool(d is not None and d.transit)
        return (_latched(s) and rig.sim.truth().latched) or s.stalled is not None

    end = rig.run(40.0, until)
    assert transit_seen
    assert _latched(end), end.transitions
    truth = rig.sim.truth()
    assert truth.latched
    assert np.linalg.norm(truth.p_tool_world_m - target.p_wall_world_m) <= SMALL_STROKE_REACH_M
    assert not rig.sim.collision_log, rig.sim.collision_log


def test_an_estop_at_the_wall_retreats_along_the_plan_without_a_collision(rig: Rig) -> None:
    target = rig.target("ceiling", 0.6, 0.9)
    rig.loop.submit(SetTarget(target=target, setpoint_id="sp"))
    assert _latched(rig.run(40.0, lambda s: _latched(s) or s.stalled is not None))
    rig.loop.submit(EmergencyStop(reason="operator"))
    end = rig.run(
        90.0, lambda s: s.state in (LoopState.ESTOPPED, LoopState.FAULTED, LoopState.STOPPED)
    )
    assert end.state is LoopState.ESTOPPED, end.reason
    assert not rig.sim.collision_log, rig.sim.collision_log
    reading = end.reading
    assert reading is not None
    if end.torque_on:
        # No park path from the pre-pose: held there, saying so.
        assert "holding here" in end.reason
    else:
        assert np.max(np.abs(reading.q_rad - np.asarray(PARK_Q_RAD))) < 0.1


def test_an_estop_as_the_magnet_starts_pulling_retreats_from_where_the_pull_left_the_arm(
    rig: Rig,
) -> None:
    """An e-stop on the first compliant tick: during the handover the law no longer runs
    but the magnet still pulls the arm along the leg onto the wall. The leg's record (the
    escape route's travelled ground) follows the arm, so the walk starts on it and parks
    with torque off. CI at 48fb243, under load: the pull left the arm 0.109 rad past the
    newest sample, beyond the route's 0.1 rad tolerance, and the e-stop held with torque
    on ("on none of the planned setpoint's checked paths")."""
    rig.loop.submit(SetTarget(target=rig.target("inner_hull", 0.9, 0.75), setpoint_id="sp"))
    started = rig.run(40.0, lambda s: s.stage is Stage.COMPLIANT or s.stalled is not None)
    assert started.stage is Stage.COMPLIANT and started.target is not None
    assert started.target.plan is not None
    q_at_estop = rig.sim.truth().q_rad.copy()
    rig.loop.submit(EmergencyStop(reason="test"))
    off_leg_rad: list[float] = []

    def until(s: Snapshot) -> bool:
        if s.park is not None and s.park["phase"] == "walking" and not off_leg_rad:
            escape = rig.loop._escape  # the route's ground as the walk began
            assert escape is not None
            q = rig.sim.truth().q_rad
            leg = np.array(escape[1].leg_q_rad)
            off_leg_rad.append(float(np.abs(leg - q).max(axis=1).min()))
            assert float(np.abs(q - q_at_estop).max()) > 0.05  # the magnet did pull
        return s.state in (LoopState.ESTOPPED, LoopState.FAULTED, LoopState.STOPPED)

    end = rig.run(90.0, until)
    # Within a sample spacing (0.02 rad) and a tick's motion of the newest sample.
    assert off_leg_rad, f"the walk never began: {end.reason}"
    assert off_leg_rad[0] <= 0.03
    assert end.state is LoopState.ESTOPPED and not end.torque_on, end.reason
    assert not rig.sim.collision_log, rig.sim.collision_log


def test_a_clear_while_the_planner_works_drops_the_request(rig: Rig) -> None:
    rig.loop.submit(SetTarget(target=rig.target("ceiling", 0.6, 0.9), setpoint_id="sp"))
    assert rig.loop.tick_once().planning is not None
    rig.loop.submit(ClearTarget())
    s = rig.loop.tick_once()
    assert s.planning is None and s.target is None and s.setpoint_id is None
    assert [e["outcome"] for e in rig.events("plan")] == ["planning", "dropped"]
    # The planner's answer, when it came, moved nothing.
    q0 = s.reading.q_rad  # type: ignore[union-attr]
    s = rig.run(1.0, lambda s: False)
    assert np.max(np.abs(s.reading.q_rad - q0)) < 0.01  # type: ignore[union-attr]


def test_a_point_without_a_collision_free_path_is_refused_and_nothing_moves(rig: Rig) -> None:
    # Reachable by IK, but every goal branch has the tool inside the longitudinal pipe's
    # margin: the loop's plan fails, the setpoint is refused with the reason, the arm holds.
    q0 = np.array(rig.loop.tick_once().reading.q_rad)  # type: ignore[union-attr]
    rig.loop.submit(SetTarget(target=rig.target("inner_hull", 0.85, 1.15), setpoint_id="sp"))
    end = rig.run(1.0, lambda s: False)
    (refusal,) = rig.events("rejected")
    assert refusal["kind"] == "no_plan" and refusal["setpoint_id"] == "sp"
    assert "every branch collides" in refusal["reason"]
    assert [e["outcome"] for e in rig.events("plan")] == ["planning", "failed"]
    assert end.target is None and end.setpoint_id is None and end.stage is Stage.HOLD
    assert np.max(np.abs(end.reading.q_rad - q0)) < 0.02  # type: ignore[union-attr]


def test_a_stall_is_replanned_once_then_given_up_with_the_reason() -> None:
    # J1 held by friction (6 N·m Coulomb, the law's J1 limit is 6.3 N·m): the transit to
    # the inner hull, which turns J1, stalls; the loop plans once more from where the arm
    # stopped, that transit stalls too, and the verdict comes, once.
    sticky = SimConfig(seed=3, coulomb_nm=(6.0, 0.40, 0.20, 0.15, 0.15, 0.06))
    for rig in _rig(sticky):
        rig.loop.submit(SetTarget(target=rig.target("inner_hull", 0.9, 0.75), setpoint_id="sp"))
        end = rig.run(120.0, lambda s: s.stalled is not None)
        assert end.stalled is not None, end.transitions
        assert end.stage is Stage.STALLED
        plan_events = [(e["purpose"], e["outcome"]) for e in rig.events("plan")]
        assert plan_events == [
            ("setpoint", "planning"),
            ("setpoint", "planned"),
            ("replan", "planning"),
            ("replan", "planned"),
        ], plan_events
        assert len(rig.events("verdict")) == 1
        first_stall = next(t for t in end.transitions if "planning again" in t.reason)
        assert first_stall.stage is Stage.HOLD
        assert end.transitions[-1].t_s > first_stall.t_s
        assert "transit" in end.stalled["detail"]


def test_a_plan_whose_start_the_arm_has_left_is_made_again_then_refused(rig: Rig) -> None:
    # The planner answers with plans from a pose 0.3 rad away (as if the arm had moved while
    # it worked): the loop plans again from the measured pose, at most 3 times, then refuses.
    target = rig.target("inner_hull", 0.9, 0.75)
    q_now = rig.loop.tick_once().reading.q_rad  # type: ignore[union-attr]
    elsewhere = rig.planner.plan(target, np.asarray(q_now) + np.array([0.3, 0, 0, 0, 0, 0]))
    real_submit = rig.planner.submit
    calls: list[np.ndarray] = []

    def stale_submit(t: Target, q: Any, **_: Any) -> Any:
        calls.append(np.asarray(q))
        done: Future[Target] = Future()
        done.set_result(elsewhere)
        return done

    rig.planner.submit = stale_submit  # type: ignore[method-assign]
    try:
        rig.loop.submit(SetTarget(target=target, setpoint_id="sp"))
        s = rig.run(1.0, lambda s: any(e["type"] == "rejected" for e in rig.events("rejected")))
    finally:
        rig.planner.submit = real_submit  # type: ignore[method-assign]
    assert len(calls) == 3
    assert all(np.max(np.abs(q - np.asarray(q_now))) < 0.05 for q in calls)  # from the arm
    (refusal,) = rig.events("rejected")
    assert refusal["kind"] == "no_plan" and "kept moving" in refusal["reason"]
    assert s.target is None and s.setpoint_id is None


def test_the_planner_process_ignores_a_ctrl_c_and_keeps_working() -> None:
    """A Ctrl-C in the terminal reaches the whole process group: the console's planner
    process ignores it (the console stops the pool as it shuts down), so it neither
    prints a KeyboardInterrupt traceback nor dies under a console that goes on."""
    import os
    import signal

    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    planner = Planner(arm, tank, process=True)
    try:
        planner.wait_ready()
        executor = planner._executor
        handler = executor.submit(signal.getsignal, signal.SIGINT).result(timeout=30)
        assert handler == signal.SIG_IGN
        workers = list(getattr(executor, "_processes", None) or ())
        assert workers, "the pool's worker processes were not found"
        for pid in workers:
            os.kill(pid, signal.SIGINT)
        assert executor.submit(os.getpid).result(timeout=30) in workers  # the same one, alive
    finally:
        planner.close()
