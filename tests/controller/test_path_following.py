"""The law follows a planned path (issue 16): a target with a :class:`~controller.path.Plan`.

Lock-step runs of :func:`controller.impedance.step` against the simulator (its true arm
differs from the nominal one, with friction and wall contact; one tick every 10 ms, as
the loop) on a hand-made, collision-free plan: the transit is the joint-space straight
line from the parked pose to the pre-pose (an IK solution 10 cm out along the normal
of a reachable inner-hull point), time-parametrised by the trapezoid below; the goal is
the target's own IK solution on the same branch. And pure ticks for what needs no
dynamics (torque continuity, the C.4 waypoints, the stall detector on a transit).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
import pytest

from controller.avoidance import Obstacles, clearances
from controller.ik import solve_tool_pose
from controller.impedance import (
    ArmState,
    ControlCommand,
    Diagnostics,
    Gains,
    Memory,
    PathParams,
    Stage,
    gains_for,
    initial_memory,
    step,
)
from controller.model import ArmModel
from controller.park import PARK_Q_RAD
from controller.path import GoalConfiguration, JointPath, Plan
from controller.stall import (
    StallCause,
    StallConfig,
    StallMemory,
    StallVerdict,
    integral_clamped,
    stall_step,
)
from controller.tank import Tank, load_tank
from controller.target import Target, wall_target
from hardware.backend import JointCommand
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm

FloatArray = npt.NDArray[np.float64]

PERIOD_S = 0.01
PRE_DISTANCE_M = 0.10
PARKED = np.array(PARK_Q_RAD)


# --- a plan by hand ---------------------------------------------------------------------------


def trapezoid(
    q_from: npt.ArrayLike,
    q_to: npt.ArrayLike,
    *,
    speed_rad_s: float = 0.6,
    accel_rad_s2: float = 1.0,
    dt_s: float = 0.01,
) -> JointPath:
    """The joint-space straight line ``q_from → q_to`` with a trapezoidal speed profile
    of the path parameter (the farthest joint at ``speed_rad_s`` / ``accel_rad_s2``, the
    others in proportion: synchronised), sampled every ``dt_s``."""
    q0 = np.asarray(q_from, dtype=np.float64)
    delta = np.asarray(q_to, dtype=np.float64) - q0
    length = float(np.max(np.abs(delta)))
    if length == 0.0:
        return JointPath.hold(q0)
    t_acc = speed_rad_s / accel_rad_s2
    if accel_rad_s2 * t_acc**2 > length:  # a triangle: never at top speed
        t_acc = math.sqrt(length / accel_rad_s2)
        top = accel_rad_s2 * t_acc
        total = 2.0 * t_acc
    else:
        top = speed_rad_s
        total = 2.0 * t_acc + (length - accel_rad_s2 * t_acc**2) / top
    t = np.linspace(0.0, total, max(math.ceil(total / dt_s), 1) + 1)
    s = np.where(
        t < t_acc,
        0.5 * accel_rad_s2 * t**2,
        np.where(
            t > total - t_acc,
            length - 0.5 * accel_rad_s2 * (total - t) ** 2,
            0.5 * accel_rad_s2 * t_acc**2 + top * (t - t_acc),
        ),
    )
    ds = np.where(
        t < t_acc, accel_rad_s2 * t, np.where(t > total - t_acc, accel_rad_s2 * (total - t), top)
    )
    s[-1], ds[-1] = length, 0.0
    u = delta / length
    q = q0 + np.outer(s, u)
    q[-1] = np.asarray(q_to, dtype=np.float64)  # exactly the end (paths join on it)
    return JointPath(t_s=t, q_rad=q, dq_rad_s=np.outer(ds, u))


def make_plan(
    target: Target, transit: JointPath, q_pre: FloatArray, park: JointPath | None = None
) -> Plan:
    goal = GoalConfiguration(
        q_rad=target.q_ik_rad,
        branch="by hand",
        cost=0.0,
        clearance_m=0.0,
        limit_margin_rad=0.0,
        j2_gravity_nm=0.0,
        travel_rad=0.0,
    )
    return Plan(
        goal=goal,
        q_pre_rad=q_pre,
        pre_distance_m=PRE_DISTANCE_M,
        transit=transit,
        park=park,
        min_clearance_m=0.0,
        plan_time_s=0.0,
        estimated_time_s=transit.duration_s,
        tool_path_world_m=np.zeros((1, 3)),
        planner="test:line",
    )


@dataclass(frozen=True)
class World:
    tank: Tank
    arm: ArmModel
    obstacles: Obstacles
    target: Target
    q_pre: FloatArray
    plan: Plan

    @property
    def planned(self) -> Target:
        return replace(self.target, plan=self.plan)


def pre_pose(arm: ArmModel, target: Target) -> FloatArray:
    """IK of the pre-pose: the tool ``PRE_DISTANCE_M`` out along the normal, same axis,
    from the target's own solution (the same branch)."""
    data = arm.create_data()
    ik = solve_tool_pose(
        arm,
        data,
        target.p_desired_world_m + PRE_DISTANCE_M * target.normal_world,
        target.y_desired_world,
        q_init_rad=target.q_ik_rad,
        tolerance_m=1e-4,
        tolerance_rad=1e-3,
    )
    assert ik.converged
    return ik.q_rad


def path_clearance_m(world_: World, path: JointPath, n: int = 80) -> float:
    data = world_.arm.create_data()
    t = world_.target
    return min(
        min(
            c.distance_m
            for c in clearances(
                world_.arm,
                data,
                path.sample(s)[0],
                world_.obstacles,
                target_wall=t.wall,
                target_point=t.p_wall_world_m,
            )
        )
        for s in np.linspace(0.0, path.duration_s, n)
    )


def build_world(park: bool = False) -> World:
    """The inner-hull point (0.9, 0.75) and its hand-made plan (with ``park``: a park path
    from the pre-pose, the straight joint line to the parked pose)."""
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    obstacles = Obstacles.from_tank(tank)
    target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75, obstacles=obstacles)
    q_pre = pre_pose(arm, target)
    park_path = trapezoid(q_pre, PARKED) if park else None
    plan = make_plan(target, trapezoid(PARKED, q_pre), q_pre, park_path)
    out = World(tank, arm, obstacles, target, q_pre, plan)
    assert path_clearance_m(out, plan.transit) > 0.05  # the hand-made path is clear
    if park_path is not None:
        assert path_clearance_m(out, park_path) > 0.05
    return out


@pytest.fixture(scope="module")
def world() -> World:
    return build_world()


# --- lock-step against the simulator ----------------------------------------------------------


@dataclass
class Tick:
    t_s: float
    q_rad: FloatArray
    dq_rad_s: FloatArray
    command: ControlCommand
    memory: Memory
    diagnostics: Diagnostics


@dataclass
class Run:
    ticks: list[Tick] = field(default_factory=list)
    sim: SimulatedArm | None = None
    clock: LockstepClock | None = None

    def first(self, pred: Callable[[Tick], bool]) -> Tick | None:
        return next((k for k in self.ticks if pred(k)), None)


#: Replaces the law's command to a joint (the test's hand on the arm): (tick, command) →
#: command.
Override = Callable[[Tick], ControlCommand]


def run(
    world_: World,
    target: Target | None,
    gains: Gains,
    duration_s: float,
    *,
    override: Override | None = None,
    until: Callable[[Tick], bool] | None = None,
    q0: FloatArray | None = None,
    seed: int = 0,
    switch_at_s: float = 0.0,
) -> Run:
    """Step the law against the simulator in lock-step (hold the start pose until
    ``switch_at_s``, then pursue ``target``)."""
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=world_.tank, nominal=world_.arm, config=SimConfig(seed=seed))
    if q0 is not None:
        sim.reset(q0)
    sim.open()
    sim.enable_torque()
    data = world_.arm.create_data()
    r = sim.read()
    memory = initial_memory(
        world_.arm, data, ArmState(t_s=r.t_s, q_rad=np.asarray(r.q_rad), dq_rad_s=r.dq_rad_s)
    )
    out = Run(sim=sim, clock=clock)
    magnet = False
    while clock.now() < duration_s:
        r = sim.read()
        state = ArmState(t_s=r.t_s, q_rad=np.asarray(r.q_rad), dq_rad_s=np.asarray(r.dq_rad_s))
        pursued = target if r.t_s >= switch_at_s - 1e-9 else None
        command, memory, diag = step(
            world_.arm, data, state, pursued, gains, memory, world_.obstacles
        )
        tick = Tick(r.t_s, state.q_rad, state.dq_rad_s, command, memory, diag)
        out.ticks.append(tick)
        sent = override(tick) if override is not None else command
        if sent.magnet_on != magnet:
            sim.set_magnet(sent.magnet_on)
            magnet = sent.magnet_on
        sim.write(JointCommand(torque_nm=sent.torque_nm[:5], q6_goal_rad=sent.q6_goal_rad))
        if until is not None and until(tick):
            break
        clock.sleep_until(clock.now() + PERIOD_S)
    return out


def compliant_for(seconds: float) -> Callable[[Tick], bool]:
    since: list[float] = []

    def done(k: Tick) -> bool:
        if k.diagnostics.stage is not Stage.COMPLIANT:
            since.clear()
            return False
        since.append(k.t_s)
        return k.t_s - since[0] >= seconds

    return done


def hold_joint(j: int, start_s: float, end_s: float) -> Override:
    """A hand on joint ``j`` from ``start_s`` to ``end_s``: its servo holds where it was
    (a stiff PD, below the servo's overload), whatever the law asks."""
    held: list[float] = []

    def override(k: Tick) -> ControlCommand:
        if not start_s <= k.t_s < end_s:
            return k.command
        if not held:
            held.append(float(k.q_rad[j]))
        tau = np.array(k.command.torque_nm)
        tau[j] = float(np.clip(300.0 * (held[0] - k.q_rad[j]) - 20.0 * k.dq_rad_s[j], -3.0, 3.0))
        return ControlCommand(torque_nm=tau, q6_goal_rad=k.command.q6_goal_rad, magnet_on=False)

    return override


# --- tracking, posture, the stages -------------------------------------------------------------


@pytest.mark.parametrize(
    ("mode", "tracking_m", "joints_rad", "held_s", "latch_within_s"),
    [("improved", 0.02, 0.15, 0.5, 14.0), ("seed", 0.06, 0.20, 4.0, 40.0)],
)
def test_the_tool_follows_the_plan_then_latches(
    world: World,
    mode: str,
    tracking_m: float,
    joints_rad: float,
    held_s: float,
    latch_within_s: float,
) -> None:
    """In transit the tool stays within a few cm of FK(q_path(τ)) and the joints near
    q_path(τ); the transit ends at the pre-pose; the last leg and the three stages
    follow, to the latch, without a collision. Measured: 0.7 cm (improved), 4.6 cm (seed;
    its softer spring, Tables 1-2 x 10 since issue 21, 2.7 cm at x 20, lags more, and its
    integral creeps to the margin, as without a plan); the joints within 0.18 rad of
    the path in seed mode (0.15 at x 20), whose lag holds the path's clock: its 5.3 s
    transit takes 8.4 s (improved: on time)."""
    arm = world.arm
    fk = arm.create_data()
    out = run(world, world.planned, gains_for(mode), latch_within_s, until=compliant_for(1.0))
    transit = [k for k in out.ticks if k.diagnostics.transit]
    assert transit and transit[0] is out.ticks[0]
    worst_m, worst_rad = 0.0, np.zeros(6)
    last_tau = -1.0
    for k in transit:
        d = k.diagnostics
        assert d.stage is Stage.APPROACH and not d.ramp_done and d.path_time_s is not None
        assert d.path_time_s >= last_tau  # the clock never runs backwards
        last_tau = d.path_time_s
        q_path, _ = world.plan.transit.sample(d.path_time_s)
        worst_m = max(
            worst_m, float(np.linalg.norm(arm.forward(fk, q_path).translation - d.p_ee_world_m))
        )
        worst_rad = np.maximum(worst_rad, np.abs(q_path - k.q_rad))
    assert worst_m < tracking_m
    assert worst_rad.max() < joints_rad  # the posture keeps the planned branch (wrist too)
    end = transit[-1].diagnostics
    assert end.path_progress == 1.0
    after = out.ticks[len(transit)]
    assert not after.diagnostics.transit and after.diagnostics.path_progress == 1.0
    # The transit ends at the pre-pose, in time (improved: the path was not held).
    assert after.t_s < world.plan.transit.duration_s + held_s
    assert np.abs(after.q_rad - world.q_pre).max() < 0.15
    assert out.ticks[-1].diagnostics.stage is Stage.COMPLIANT
    assert out.sim is not None and out.sim.truth().latched
    assert out.sim.collisions == ()
    # The last leg was recorded, from where the transit left the arm to the latch.
    leg = out.ticks[-1].memory.leg_q_rad
    assert len(leg) >= 3
    np.testing.assert_array_equal(leg[0], transit[-1].q_rad)
    assert np.abs(leg[-1] - out.ticks[-1].q_rad).max() < gains_for(mode).path.leg_sample_rad


def test_the_posture_term_keeps_the_arm_on_the_planned_branch(world: World) -> None:
    """Without the null-space posture the tool still follows the path but the arm rolls
    its wrist away from the planned configuration (the 5-DOF task leaves one joint-space
    direction free); with it, every joint stays within 0.15 rad."""
    base = gains_for("improved")
    limp = replace(
        base,
        path=PathParams(posture_stiffness_nm_rad=np.zeros(6), posture_damping_nm_s_rad=np.zeros(6)),
    )

    def worst(gains: Gains) -> float:
        out = run(world, world.planned, gains, world.plan.transit.duration_s)
        return max(
            float(
                np.abs(
                    world.plan.transit.sample(k.diagnostics.path_time_s or 0.0)[0] - k.q_rad
                ).max()
            )
            for k in out.ticks
            if k.diagnostics.transit
        )

    assert worst(limp) > 0.5
    assert worst(base) < 0.15


def test_the_path_clock_waits_while_a_joint_is_held(world: World) -> None:
    """J1 held for 2 s mid-transit: the tool falls behind, the path's clock slows to
    (nearly) a stop instead of running away from it; released, it runs on at full rate
    and the arm latches."""
    out = run(
        world,
        world.planned,
        gains_for("improved"),
        16.0,
        override=hold_joint(0, 1.0, 3.0),
        until=compliant_for(0.5),
    )

    def tau_at(t: float) -> float:
        k = out.first(lambda k: k.t_s >= t - 1e-9)
        assert k is not None and k.diagnostics.path_time_s is not None
        return k.diagnostics.path_time_s

    held = [k.diagnostics.path_rate for k in out.ticks if 2.5 <= k.t_s < 3.0]
    assert max(r or 0.0 for r in held) < 0.3
    assert tau_at(3.0) - tau_at(1.0) < 1.3  # 2 s of time, far less path time
    resumed = [k.diagnostics.path_rate for k in out.ticks if 3.5 <= k.t_s < 4.0]
    assert min(r or 0.0 for r in resumed) == 1.0
    # The lead that stopped it stayed bounded: the leash.
    lag = max(
        float(np.linalg.norm(k.memory.p_virtual_m - k.diagnostics.p_ee_world_m))
        for k in out.ticks
        if k.diagnostics.transit
    )
    assert lag < gains_for("improved").path.max_lead_m + 0.01
    assert out.ticks[-1].diagnostics.stage is Stage.COMPLIANT
    assert out.sim is not None and out.sim.collisions == ()


def test_a_transit_held_by_the_repulsion_is_a_stall_with_its_cause(world: World) -> None:
    """A path that runs the forearm into the rail: the repulsion holds the links back,
    the clock stops, and the stall detector (fed as the loop feeds it) gives a
    ``transit`` verdict naming the pairs, with no collision."""
    into_rail = np.array([0.0, -0.3, -0.9, 0.0, 0.3, 0.0])
    plan = make_plan(world.target, trapezoid(PARKED, into_rail), into_rail)
    gains = gains_for("improved")
    config = StallConfig()
    memory = [StallMemory()]
    verdicts = []

    def judged(k: Tick) -> bool:
        memory[0], v = stall_step(
            config,
            memory[0],
            k.t_s,
            k.diagnostics,
            k.q_rad,
            world.arm.q_min_rad,
            world.arm.q_max_rad,
            gains.torque_limit_nm,
            integral_clamped=integral_clamped(gains, k.memory),
        )
        if v is not None:
            verdicts.append((k, v))
        return v is not None

    out = run(world, replace(world.target, plan=plan), gains, 12.0, until=judged)
    assert verdicts, "no verdict"
    k, v = verdicts[0]
    assert v.phase == "transit" and k.diagnostics.transit
    assert v.cause is StallCause.OBSTACLE_REPULSION and v.pair is not None and "rail" in v.pair
    assert "planned transit is stuck" in v.detail
    assert v.path_progress is not None and 0.0 < v.path_progress < 1.0
    # Within the transit window of the clock's last real progress.
    stopped = out.first(
        lambda k: (
            k.diagnostics.path_time_s is not None
            and k.diagnostics.path_time_s
            >= (verdicts[0][0].diagnostics.path_time_s or 0.0) - config.transit_min_progress_s
        )
    )
    assert stopped is not None and v.t_s - stopped.t_s <= config.transit_window_s + 0.5
    assert out.sim is not None and out.sim.collisions == ()


# --- pure ticks --------------------------------------------------------------------------------


def _state(q: FloatArray, t: float, dq: FloatArray | None = None) -> ArmState:
    return ArmState(t_s=t, q_rad=q, dq_rad_s=np.zeros(6) if dq is None else dq)


@pytest.mark.parametrize("offset_rad", [0.0, 0.004])
def test_no_torque_jump_when_the_plan_starts(world: World, offset_rad: float) -> None:
    """Lock-step: the arm holds the parked pose for 1 s, then gets the planned target
    (whose path starts at the parked pose, or a few mrad away: blended). The command
    changes across that tick by no more than from one hold tick to the next plus a
    small margin, and the spring torque of the first planned tick is ~zero."""
    transit = world.plan.transit
    if offset_rad:
        shifted = transit.q_rad + offset_rad * np.array([1.0, -1.0, 1.0, 1.0, -1.0, 1.0])
        transit = JointPath(t_s=transit.t_s, q_rad=shifted, dq_rad_s=transit.dq_rad_s)
    target = replace(world.target, plan=make_plan(world.target, transit, world.q_pre))
    out = run(world, target, gains_for("improved"), 1.3, switch_at_s=1.0)
    k = next(i for i, tick in enumerate(out.ticks) if tick.diagnostics.transit)
    before, first, second = out.ticks[k - 1], out.ticks[k], out.ticks[k + 1]
    assert first.diagnostics.transition is not None
    assert "planned path" in first.diagnostics.transition.reason
    hold_jitter = max(
        float(np.abs(out.ticks[i].command.torque_nm - out.ticks[i - 1].command.torque_nm).max())
        for i in range(k - 20, k)
    )
    jump = float(np.abs(first.command.torque_nm - before.command.torque_nm).max())
    assert jump < hold_jitter + 0.1, (jump, hold_jitter)
    assert (
        float(np.abs(second.command.torque_nm - first.command.torque_nm).max()) < hold_jitter + 0.1
    )
    assert float(np.abs(first.diagnostics.tau_spring_nm).max()) < 0.1


def test_a_target_without_a_plan_steps_as_before(world: World) -> None:
    """``plan=None`` is today's law: the same torques as the same target before it had a
    plan field (with avoidance, so C.4 waypoints are planned too)."""
    gains = gains_for("improved", redundancy=True)
    arm = world.arm
    rng = np.random.default_rng(5)
    states = [
        _state(PARKED + rng.uniform(-0.02, 0.02, 6), 0.01 * i, rng.uniform(-0.1, 0.1, 6))
        for i in range(30)
    ]
    a_target, b_target = world.target, replace(world.target, plan=None)
    outs = []
    for target in (a_target, b_target):
        data = arm.create_data()
        memory = initial_memory(arm, data, states[0])
        torques = []
        for s in states:
            command, memory, d = step(arm, data, s, target, gains, memory, world.obstacles)
            assert not d.transit and d.path_progress is None and d.path_time_s is None
            torques.append(command.torque_nm)
        outs.append(np.array(torques))
    np.testing.assert_array_equal(outs[0], outs[1])


def test_a_plan_replaces_the_c4_waypoints(world: World) -> None:
    """Across the rail below its height the straight approach gets C.4 waypoints; with a
    plan there are none (the plan goes round), and repulsion stays on."""
    tank, arm, obstacles = world.tank, world.arm, world.obstacles
    data = arm.create_data()
    shell = wall_target(tank, arm, data, "shell", 1.8, 0.4, obstacles=obstacles)
    hull = wall_target(tank, arm, data, "inner_hull", 1.2, 0.4, obstacles=obstacles)
    gains = gains_for("improved")
    q = shell.q_ik_rad
    memory = initial_memory(arm, data, _state(q, 0.0))
    _, _, d_plain = step(arm, data, _state(q, 0.01), hull, gains, memory, obstacles)
    assert d_plain.waypoint_count >= 2
    planned = replace(hull, plan=make_plan(hull, trapezoid(q, q), q))
    _, mem, d = step(arm, data, _state(q, 0.01), planned, gains, memory, obstacles)
    assert d.waypoint_count == 0 and mem.waypoints == () and d.transit
    assert d.min_clearance_m is not None  # the repulsion was evaluated


def test_the_first_tick_of_a_plan_starts_at_the_measured_pose(world: World) -> None:
    """Pure: a plan's first tick puts the virtual setpoint on the tool (no spring), the
    path offset is measured − first sample, and a zero-length path ends the transit at
    once (the ramp takes over from the pre-pose)."""
    arm = world.arm
    data = arm.create_data()
    q = PARKED + 0.003
    memory = initial_memory(arm, data, _state(q, 0.0))
    _, mem, d = step(arm, data, _state(q, 0.0), world.planned, gains_for("improved"), memory)
    assert d.transit and d.path_time_s == 0.0 and d.path_progress == 0.0
    assert mem.path_offset_rad is not None
    np.testing.assert_allclose(mem.path_offset_rad, np.full(6, 0.003), atol=1e-12)
    np.testing.assert_allclose(mem.p_virtual_m, arm.forward(data, q).translation, atol=1e-12)
    assert float(np.abs(d.tau_spring_nm).max()) < 1e-9
    # A plan whose transit is the pose itself: one tick in transit, then the last leg.
    here = replace(world.target, plan=make_plan(world.target, JointPath.hold(q), q))
    m = initial_memory(arm, data, _state(q, 0.0))
    ticks = []
    for i in range(70):
        _, m, d = step(arm, data, _state(q, 0.01 * i), here, gains_for("improved"), m)
        ticks.append((d, m))
    assert not ticks[-1][1].transit and ticks[-1][1].t_transit_end_s is not None
    assert ticks[-1][0].path_progress == 1.0 and ticks[-1][0].path_rate is None


# --- the stall detector on a transit (pure) -----------------------------------------------------


def _diag(t: float, *, transit: bool, path_time_s: float | None, error_m: float) -> Diagnostics:
    z = np.zeros(6)
    return Diagnostics(
        stage=Stage.APPROACH,
        transition=None,
        position_error_m=error_m,
        orientation_error_rad=0.5,
        e_p_world_m=np.array([error_m, 0.0, 0.0]),
        tau_spring_nm=np.array([1.0, 0, 0, 0, 0, 0]),
        tau_damping_nm=z,
        tau_gravity_nm=z,
        tau_integral_nm=z,
        tau_integral_position_nm=z,
        tau_integral_orientation_nm=z,
        tau_constant_nm=z,
        tau_total_nm=z,
        saturated=np.zeros(6, dtype=bool),
        within_margin=False,
        ramp_done=False,
        p_ee_world_m=np.zeros(3),
        R_world_ee=np.eye(3),
        transit=transit,
        path_progress=None if path_time_s is None else path_time_s / 10.0,
        path_time_s=path_time_s,
        path_rate=1.0 if transit else None,
    )


def _judge(diags: list[Diagnostics], config: StallConfig) -> list[tuple[float, StallVerdict]]:
    memory = StallMemory()
    q = np.zeros(6)
    lo, hi = np.full(6, -3.0), np.full(6, 3.0)
    out: list[tuple[float, StallVerdict]] = []
    for i, d in enumerate(diags):
        memory, v = stall_step(config, memory, 0.01 * i, d, q, lo, hi, np.full(6, 5.0))
        if v is not None:
            out.append((0.01 * i, v))
    return out


def test_the_stall_detector_judges_a_transit_by_its_clock() -> None:
    config = StallConfig()
    n = 1200
    # The path advances while the error to the target grows (round an obstacle): no stall,
    # although the error never improves.
    moving = [
        _diag(0.01 * i, transit=True, path_time_s=0.005 * i, error_m=0.5 + 0.001 * i)
        for i in range(n)
    ]
    assert _judge(moving, config) == []
    # The clock stops at 2 s of path (tick 400): a transit stall one window later.
    stuck = [
        _diag(0.01 * i, transit=True, path_time_s=min(0.005 * i, 2.0), error_m=0.5)
        for i in range(n)
    ]
    verdicts = _judge(stuck, config)
    assert len(verdicts) == 1
    t, v = verdicts[0]
    # One window after the clock's last advance by 0.1 s of path (at 1.9 or 2.0 s of path:
    # 3.8 or 4.0 s of time).
    assert 3.8 + config.transit_window_s - 0.02 <= t <= 4.0 + config.transit_window_s + 0.02
    assert v.phase == "transit" and v.path_progress == pytest.approx(0.2)
    # The same errors outside a transit: judged by the error (which stays at 0.5 m): a
    # stall one ordinary window after the start.
    plain = [_diag(0.01 * i, transit=False, path_time_s=None, error_m=0.5) for i in range(n)]
    t_plain, v_plain = _judge(plain, config)[0]
    assert v_plain.phase == "approach"
    assert t_plain == pytest.approx(config.window_s, abs=0.02)
    # A transit that ends starts a fresh period for the last leg.
    ending = moving[:300] + plain[:300]
    assert _judge(ending, config) == []


def test_path_params_are_validated() -> None:
    with pytest.raises(ValueError):
        PathParams(slow_lead_m=0.06, max_lead_m=0.05)
    with pytest.raises(ValueError):
        PathParams(posture_stiffness_nm_rad=np.full(6, -1.0))
    with pytest.raises(ValueError):
        PathParams(blend_s=0.0)
