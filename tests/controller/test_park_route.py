"""The park move along a route (issue 16) and the e-stop's escape route.

Lock-step against the simulator, as in ``test_path_following`` (whose hand-made plan and
runner these tests share), and pure checks of the route helpers.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
import pytest

from controller.impedance import ArmState, ControlCommand, Stage, gains_for, initial_memory
from controller.model import ArmModel
from controller.park import (
    PARK_Q_RAD,
    EscapeRoute,
    ParkGains,
    ParkMemory,
    back_along,
    escape_route,
    park_step,
    route_time_scale,
    start_park,
    start_route,
    timed_path,
)
from controller.path import JointPath
from hardware.backend import JointCommand
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from tests.controller.test_path_following import (
    PERIOD_S,
    World,
    build_world,
    compliant_for,
    run,
    trapezoid,
)

FloatArray = npt.NDArray[np.float64]
PARKED = np.array(PARK_Q_RAD)
TORQUE_LIMIT_NM = gains_for("improved").torque_limit_nm
#: Where a park counts as arrived in these runs: the park's soft joint PD (no integral)
#: leaves J5 of the simulated arm (friction, model error) up to ~0.07 rad short, with the
#: direct walk as with a route (``ParkGains.tolerance_rad`` is 0.1 rad for that reason).
ARRIVED_RAD = 0.1


@pytest.fixture(scope="module")
def world() -> World:
    return build_world(park=True)


@dataclass
class ParkTick:
    t_s: float
    q_rad: FloatArray
    dq_rad_s: FloatArray
    memory: ParkMemory
    parked: bool


@dataclass
class ParkRun:
    ticks: list[ParkTick] = field(default_factory=list)
    sim: SimulatedArm | None = None

    @property
    def parked(self) -> bool:
        return any(k.parked for k in self.ticks)


def drive_park(
    arm: ArmModel,
    sim: SimulatedArm,
    clock: LockstepClock,
    start: Callable[[ArmState], ParkMemory],
    duration_s: float,
    *,
    gains: ParkGains | None = None,
    hand: Callable[[ParkTick, ControlCommand], ControlCommand] | None = None,
    settle_s: float = 1.0,
) -> ParkRun:
    """Step the park against the simulator from where it is (magnet off) until it has
    come to rest with its reference at the goal (parked, or stopped a little short:
    see :data:`ARRIVED_RAD`) for ``settle_s``, or for ``duration_s``."""
    g = gains if gains is not None else ParkGains()
    data = arm.create_data()
    out = ParkRun(sim=sim)
    sim.set_magnet(False)
    memory: ParkMemory | None = None
    t0 = clock.now()
    t_rest: float | None = None
    while clock.now() < t0 + duration_s:
        clock.sleep_until(clock.now() + PERIOD_S)
        r = sim.read()
        state = ArmState(t_s=r.t_s, q_rad=np.asarray(r.q_rad), dq_rad_s=np.asarray(r.dq_rad_s))
        if memory is None:
            memory = start(state)
        command, memory, parked = park_step(arm, data, state, PARKED, g, memory, TORQUE_LIMIT_NM)
        tick = ParkTick(r.t_s, state.q_rad, state.dq_rad_s, memory, parked)
        out.ticks.append(tick)
        sent = hand(tick, command) if hand is not None else command
        sim.write(JointCommand(torque_nm=sent.torque_nm[:5], q6_goal_rad=sent.q6_goal_rad))
        goal = PARKED if memory.route is None else memory.route.q_end_rad
        at_goal = memory.route_progress >= 1.0 and bool(np.array_equal(memory.q_ref_rad, goal))
        resting = at_goal and float(np.abs(state.dq_rad_s).max()) < g.settle_speed_rad_s
        t_rest = (t_rest if t_rest is not None else r.t_s) if resting else None
        if t_rest is not None and r.t_s - t_rest >= settle_s:
            break
    return out


def fresh_sim(world: World, q0: FloatArray) -> tuple[SimulatedArm, LockstepClock]:
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=world.tank, nominal=world.arm, config=SimConfig(seed=0))
    sim.reset(q0)
    sim.open()
    sim.enable_torque()
    return sim, clock


def distance_to_polyline_rad(q: FloatArray, vertices: FloatArray) -> float:
    """Euclidean joint-space distance of ``q`` from a polyline (exact projection) [rad]."""
    a, b = vertices[:-1], vertices[1:]
    ab = b - a
    den = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    w = np.clip(np.einsum("ij,ij->i", q - a, ab) / den, 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + w[:, None] * ab - q, axis=1)))


# --- the route helpers (pure) ------------------------------------------------------------------


def test_timed_path_passes_every_vertex_within_the_speed_from_rest_to_rest() -> None:
    rng = np.random.default_rng(2)
    vertices = np.cumsum(rng.uniform(-0.2, 0.2, (7, 6)), axis=0)
    path = timed_path(vertices, 0.25, 0.5)
    assert np.abs(path.dq_rad_s).max() <= 0.25 + 1e-9
    np.testing.assert_array_equal(path.dq_rad_s[0], np.zeros(6))
    np.testing.assert_array_equal(path.dq_rad_s[-1], np.zeros(6))
    np.testing.assert_array_equal(path.q_start_rad, vertices[0])
    np.testing.assert_array_equal(path.q_end_rad, vertices[-1])
    for v in vertices:
        assert float(np.min(np.max(np.abs(path.q_rad - v), axis=1))) < 1e-9
    # Synchronised: every sample lies on the polyline.
    for q in path.q_rad[::7]:
        assert distance_to_polyline_rad(q, vertices) < 1e-9
    # The sampled speeds are the derivative of the samples (to the sampling error), but
    # across a vertex, where the direction turns.
    mid = 0.5 * (path.dq_rad_s[1:] + path.dq_rad_s[:-1])
    step = np.diff(path.q_rad, axis=0) / np.diff(path.t_s)[:, None]
    vertex = np.array(
        [bool(np.min(np.max(np.abs(vertices - q), axis=1)) < 1e-12) for q in path.q_rad]
    )
    smooth = ~(vertex[1:] | vertex[:-1])
    assert np.abs(mid - step)[smooth].max() < 0.02
    assert timed_path(vertices[:1], 0.25, 0.5).duration_s == 0.0


def test_back_along_is_the_path_reversed_from_a_time() -> None:
    path = trapezoid(np.zeros(6), np.full(6, 0.6))
    t = 0.37 * path.duration_s
    back = back_along(path, t)
    assert back.duration_s == pytest.approx(t)
    for s in np.linspace(0.0, t, 13):
        q_back, dq_back = back.sample(float(s))
        q_fwd, dq_fwd = path.sample(t - float(s))
        np.testing.assert_allclose(q_back, q_fwd, atol=1e-12)
        if 0.0 < s < t:
            np.testing.assert_allclose(dq_back, -dq_fwd, atol=1e-9)
    assert back_along(path, 0.0).duration_s == 0.0


def test_route_time_scale_keeps_the_park_speed_and_acceleration() -> None:
    fast = trapezoid(
        np.zeros(6), np.array([1.0, -0.5, 0.8, 2.0, 0.0, 0.3]), speed_rad_s=1.0, accel_rad_s2=4.0
    )
    s = route_time_scale(fast, 0.25, 0.5)
    assert s == pytest.approx(min(0.25 / 1.0, (0.5 / 4.0) ** 0.5), rel=0.05)
    slow = trapezoid(np.zeros(6), np.full(6, 0.2), speed_rad_s=0.1, accel_rad_s2=0.2)
    assert route_time_scale(slow, 0.25, 0.5) == 1.0


def test_route_start_makes_no_torque_jump() -> None:
    """From rest a little off the route's first sample, the first route command is the
    direct park's first command (both: reference on the arm, gravity only)."""
    arm = ArmModel.load()
    data = arm.create_data()
    q = PARKED + 0.004
    route = trapezoid(PARKED, PARKED + 0.5)
    s0 = ArmState(t_s=0.0, q_rad=q, dq_rad_s=np.zeros(6))
    s1 = ArmState(t_s=0.01, q_rad=q, dq_rad_s=np.zeros(6))
    gains = ParkGains()
    direct, _, _ = park_step(arm, data, s1, PARKED, gains, start_park(s0), TORQUE_LIMIT_NM)
    routed, memory, parked = park_step(
        arm, data, s1, PARKED, gains, start_route(s0, route, gains), TORQUE_LIMIT_NM
    )
    assert not parked and memory.route_t_s > 0.0
    assert np.abs(routed.torque_nm - arm.gravity(data, q)).max() < 0.05
    assert np.abs(routed.torque_nm - direct.torque_nm).max() < 0.05
    assert memory.route_offset_rad is not None
    np.testing.assert_allclose(memory.route_offset_rad, np.full(6, 0.004), atol=1e-12)


def test_park_gains_are_validated() -> None:
    with pytest.raises(ValueError):
        ParkGains(route_slow_lag_rad=0.2, route_max_lag_rad=0.1)
    with pytest.raises(ValueError):
        ParkGains(speed_rad_s=0.0)


# --- park along a route (simulator) ------------------------------------------------------------


def test_park_along_a_route_stays_on_it_where_the_direct_walk_does_not(world: World) -> None:
    """From the pre-pose to the park pose: along the (checked) straight joint line the
    joints move together and the arm stays within 0.1 rad of the line, arriving parked;
    the direct walk's per-joint trapezoids arrive at different times and leave the line
    by far more."""
    arm, route = world.arm, world.plan.park
    assert route is not None
    line = np.vstack([world.q_pre, PARKED])
    sim, clock = fresh_sim(world, world.q_pre)
    gains = ParkGains()
    along = drive_park(arm, sim, clock, lambda s: start_route(s, route, gains), 60.0)
    assert np.abs(along.ticks[-1].q_rad - PARKED).max() < ARRIVED_RAD
    off_route = max(distance_to_polyline_rad(k.q_rad, line) for k in along.ticks)
    lag = max(
        float(np.abs(route.sample(k.memory.route_t_s)[0] - k.q_rad).max()) for k in along.ticks
    )
    assert off_route < 0.1, off_route
    assert lag < gains.route_max_lag_rad + 0.03, lag
    # It took about the scaled route's time (not slowed by waiting for the arm much).
    expected = route.duration_s / route_time_scale(route, gains.speed_rad_s, gains.accel_rad_s2)
    arrival = (
        next(k.t_s for k in along.ticks if k.memory.route_t_s >= k.memory.route_end_s)
        - along.ticks[0].t_s
    )
    assert arrival < 1.3 * expected, (arrival, expected)
    assert sim.collisions == ()

    sim, clock = fresh_sim(world, world.q_pre)
    direct = drive_park(arm, sim, clock, start_park, 60.0)
    assert np.abs(direct.ticks[-1].q_rad - PARKED).max() < ARRIVED_RAD
    off_direct = max(distance_to_polyline_rad(k.q_rad, line) for k in direct.ticks)
    assert off_direct > 3.0 * off_route and off_direct > 0.3, (off_direct, off_route)


def test_the_route_waits_for_a_held_joint(world: World) -> None:
    """J1 held for 3 s (a hand on the arm: its servo holds where it was, below its
    overload): the route's clock stops (the reference waits on the path instead of
    running away), then runs on; the arm still ends at the park pose."""
    arm, route = world.arm, world.plan.park
    assert route is not None
    sim, clock = fresh_sim(world, world.q_pre)
    gains = ParkGains()
    held: list[float] = []

    def hand(k: ParkTick, command: ControlCommand) -> ControlCommand:
        t = k.t_s - 0.01
        if not 2.0 <= t < 5.0:
            return command
        if not held:
            held.append(float(k.q_rad[0]))
        tau = np.array(command.torque_nm)
        tau[0] = float(np.clip(300.0 * (held[0] - k.q_rad[0]) - 20.0 * k.dq_rad_s[0], -3.0, 3.0))
        return ControlCommand(torque_nm=tau, q6_goal_rad=command.q6_goal_rad, magnet_on=False)

    out = drive_park(arm, sim, clock, lambda s: start_route(s, route, gains), 80.0, hand=hand)
    during = [k for k in out.ticks if 3.5 <= k.t_s < 5.0]
    assert max(k.memory.route_rate for k in during) < 0.5
    clock_advance = during[-1].memory.route_t_s - during[0].memory.route_t_s
    assert clock_advance < 0.3 * (during[-1].t_s - during[0].t_s) * during[0].memory.route_scale
    lag = max(float(np.abs(k.memory.q_ref_rad - k.q_rad).max()) for k in out.ticks)
    assert lag < 0.3  # the reference never ran off
    assert np.abs(out.ticks[-1].q_rad - PARKED).max() < ARRIVED_RAD


# --- the escape route --------------------------------------------------------------------------


def test_escape_from_the_latch_retreats_along_the_leg_then_parks(world: World) -> None:
    """Latched on the wall: back along the recorded last leg (away from the wall, close
    to its normal) to the pre-pose, then the plan's park path, to the park pose, without
    a collision."""
    latched = run(world, world.planned, gains_for("improved"), 15.0, until=compliant_for(1.0))
    last = latched.ticks[-1]
    assert last.diagnostics.stage is Stage.COMPLIANT
    assert latched.sim is not None and latched.clock is not None and latched.sim.truth().latched
    route = escape_route(last.q_rad, world.plan, last.memory)
    assert isinstance(route, EscapeRoute)
    assert route.kind == "retreat" and route.parks
    leg = np.array(last.memory.leg_q_rad)
    assert np.abs(route.path.q_start_rad - last.q_rad).max() <= 0.03  # the nearest sample
    np.testing.assert_array_equal(route.path.q_end_rad, PARKED)
    for q in leg:  # it passes back through every recorded configuration
        assert float(np.min(np.max(np.abs(route.path.q_rad - q), axis=1))) < 1e-9

    fk = world.arm.create_data()
    normal = world.target.normal_world
    p0 = world.arm.forward(fk, last.q_rad).translation.copy()
    out = drive_park(
        world.arm,
        latched.sim,
        latched.clock,
        lambda s: start_route(s, route.path, ParkGains()),
        90.0,
    )
    assert np.abs(out.ticks[-1].q_rad - PARKED).max() < ARRIVED_RAD
    assert latched.sim.collisions == ()
    # The retreat (until the pre-pose): away from the wall, near the normal through the
    # latch point. (Off the line: the soft park PD's sag, ~4.5 cm on this arm.)
    retreat_end = next(
        t
        for t, q in zip(route.path.t_s, route.path.q_rad, strict=True)
        if np.array_equal(q, world.q_pre)
    )
    along, off = [], []
    for k in out.ticks:
        if k.memory.route_t_s > retreat_end:
            break
        r = world.arm.forward(fk, k.q_rad).translation - p0
        along.append(float(r @ normal))
        off.append(float(np.linalg.norm(r - (r @ normal) * normal)))
    assert min(along) > -0.005  # never into the wall
    assert along[-1] > 0.8 * world.plan.pre_distance_m
    assert max(off) < 0.06, max(off)


def test_escape_mid_transit_goes_back_along_the_transit(world: World) -> None:
    """Stopped at ~40 % of the transit: the transit backwards from the law's path clock,
    which began parked; followed, it ends at the park pose."""
    gains = gains_for("improved")
    midway = run(
        world,
        world.planned,
        gains,
        10.0,
        until=lambda k: (k.diagnostics.path_progress or 0.0) >= 0.4,
    )
    last = midway.ticks[-1]
    assert last.memory.transit
    route = escape_route(last.q_rad, world.plan, last.memory)
    assert route is not None and route.kind == "transit_back" and route.parks
    assert route.path.duration_s == pytest.approx(last.memory.path_t_s)
    assert midway.sim is not None and midway.clock is not None
    out = drive_park(
        world.arm,
        midway.sim,
        midway.clock,
        lambda s: start_route(s, route.path, ParkGains()),
        60.0,
    )
    assert np.abs(out.ticks[-1].q_rad - PARKED).max() < ARRIVED_RAD
    off = max(
        float(np.abs(route.path.sample(k.memory.route_t_s)[0] - k.q_rad).max()) for k in out.ticks
    )
    assert off < 0.15
    assert midway.sim.collisions == ()


def test_escape_route_cases_without_the_simulator(world: World) -> None:
    plan = world.plan
    assert plan.park is not None
    # At the pre-pose: the plan's park path; without one, nothing (hold).
    at_pre = escape_route(world.q_pre + 0.01, plan)
    assert at_pre is not None and at_pre.kind == "park" and at_pre.path is plan.park
    assert escape_route(world.q_pre, replace(plan, park=None)) is None
    # No memory, on the transit: back from its nearest sample.
    q_mid, _ = plan.transit.sample(0.5 * plan.transit.duration_s)
    back = escape_route(q_mid + 0.02, plan)
    assert back is not None and back.kind == "transit_back" and back.parks
    assert back.path.duration_s == pytest.approx(0.5 * plan.transit.duration_s, abs=0.02)
    # Far from every path of the plan: no route.
    assert escape_route(PARKED + np.array([1.0, -0.5, 0.5, 0.0, 0.0, 0.0]), plan) is None
    # With a recorded leg and no park path: the retreat alone, ending at the pre-pose.
    data = world.arm.create_data()
    leg = tuple(world.q_pre + k * (world.target.q_ik_rad - world.q_pre) / 6 for k in range(7))
    memory = replace(
        initial_memory(world.arm, data, ArmState(t_s=0.0, q_rad=leg[-1], dq_rad_s=np.zeros(6))),
        target=replace(world.target, plan=replace(plan, park=None)),
        leg_q_rad=leg,
    )
    assert memory.target is not None and memory.target.plan is not None
    retreat = escape_route(leg[-1], memory.target.plan, memory)
    assert retreat is not None and retreat.kind == "retreat" and not retreat.parks
    np.testing.assert_allclose(retreat.path.q_end_rad, world.q_pre, atol=1e-12)
    # Another plan's memory is not used for this plan: at the goal, no route.
    assert escape_route(leg[-1], plan, memory) is None


def test_a_route_is_a_joint_path() -> None:
    """(The route API takes the planner's type as it is.)"""
    path = JointPath.hold(PARKED)
    memory = start_route(ArmState(t_s=0.0, q_rad=PARKED, dq_rad_s=np.zeros(6)), path, ParkGains())
    assert memory.route is path and memory.route_progress == 1.0 and memory.route_remaining_s == 0.0
