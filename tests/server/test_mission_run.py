"""The one mission runner, driven in lock-step: the order of what it reports, and what
it does with a point it cannot resolve, a refused point, a point with no path and a
cancel."""

from __future__ import annotations

from controller.impedance import gains_for
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.loop import ControlLoop, InjectFault
from server.mission_run import MissionRun, PlannedPoint, PointStarted
from server.simulate import Scenario, build
from server.verdicts import Outcome, PointOutcome


def _loop() -> tuple[ControlLoop, PlannedPoint]:
    tank, arm, target = build(Scenario(wall="inner_hull", u_m=0.9, v_m=0.75))
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    loop = ControlLoop(sim, arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False)
    loop.open_lockstep()
    good = PlannedPoint(wall="inner_hull", u_m=0.9, v_m=0.75, dwell_s=0.2, target=target)
    return loop, good


def _drive(loop: ControlLoop, run: MissionRun, seconds: float) -> list[object]:
    log: list[object] = []
    mark = loop.events_since(0)[0]
    for _ in range(int(seconds / 0.01)):
        t = loop.clock.now()
        snap = loop.tick_once()
        mark, events = loop.events_since(mark)
        for command in run.step(snap, events):
            loop.submit(command)
        log.extend(run.take_progress())
        if run.done:
            break
        loop.clock.sleep_until(t + 0.01)
    return log


def test_starts_come_before_their_verdicts_and_an_unresolved_point_fails_in_place() -> None:
    loop, good = _loop()
    bad = PlannedPoint(wall="ceiling", u_m=9.0, v_m=9.0, dwell_s=0.0, target=None, error="off")
    run = MissionRun([bad, good])
    log = _drive(loop, run, 20.0)
    kinds = [(type(p).__name__, p.index) for p in log]  # type: ignore[attr-defined]
    assert kinds == [
        ("PointStarted", 0),
        ("PointOutcome", 0),
        ("PointStarted", 1),
        ("PointOutcome", 1),
    ]
    first, second = (p for p in log if isinstance(p, PointOutcome))
    assert first.outcome is Outcome.FAILED and first.detail == "off"
    assert second.outcome is Outcome.REACHED and second.residual_m is not None
    assert second.residual_m <= 0.02  # the error when it latched, inside the margin
    assert run.done and run.final == "done"
    assert loop.tick_once().setpoint_id is None  # it holds with no setpoint at the end
    loop.close_lockstep()


def test_a_refused_point_ends_the_mission_and_a_cancel_stops_it() -> None:
    loop, good = _loop()
    loop.submit(InjectFault(kind="overheat", servo=4, value=85.0))  # J4 shuts down
    loop.run_lockstep(0.5)
    run = MissionRun([good, good])
    log = _drive(loop, run, 2.0)
    outcomes = [p for p in log if isinstance(p, PointOutcome)]
    assert run.done and run.final == "failed" and len(outcomes) == 1
    assert outcomes[0].outcome is Outcome.FAILED
    assert outcomes[0].detail.startswith("refused: loop is protective_stop")
    assert run.stopped is not None
    loop.close_lockstep()

    loop, good = _loop()
    run = MissionRun([good, good])
    _drive(loop, run, 0.3)
    run.cancel()
    log = _drive(loop, run, 0.1)
    assert run.done and run.final == "cancelled"
    assert not [p for p in log if isinstance(p, PointStarted)]
    loop.close_lockstep()


def test_a_point_the_planner_finds_no_path_to_fails_alone_and_the_mission_goes_on() -> None:
    """With the planner the loop plans each point when its turn comes; a point it finds no
    collision-free way to is refused (``kind: no_plan``) and fails, the arm holds where it
    was, and the next point is planned and reached."""
    from controller.target import wall_target
    from server.planning import Planner

    tank, arm, target = build(Scenario(wall="inner_hull", u_m=0.9, v_m=0.75))
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    planner = Planner(arm, tank)
    loop = ControlLoop(
        sim, arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False, planner=planner
    )
    loop.open_lockstep()
    # Reachable by IK, every goal branch inside the longitudinal pipe's margin.
    pinned = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.85, 1.15)
    points = [
        PlannedPoint(wall="inner_hull", u_m=0.85, v_m=1.15, dwell_s=0.0, target=pinned),
        PlannedPoint(wall="inner_hull", u_m=0.9, v_m=0.75, dwell_s=0.2, target=target),
    ]
    run = MissionRun(points)
    try:
        log = _drive(loop, run, 40.0)
    finally:
        loop.close_lockstep()
        planner.close()
    first, second = (p for p in log if isinstance(p, PointOutcome))
    assert first.outcome is Outcome.FAILED and "no collision-free path" in first.detail
    assert first.t_end_s - first.t_start_s < 0.5  # refused at once, not timed out
    assert second.outcome is Outcome.REACHED
    assert run.done and run.final == "done"
    refusals = [e for e in loop.events_since(0)[1] if e["type"] == "rejected"]
    assert [e["kind"] for e in refusals] == ["no_plan"]
