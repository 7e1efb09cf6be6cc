"""Avoidance wired into the control law (controller.impedance.step): the flags, the C.4
intermediate setpoints in the memory, the goal fade, the saturated attraction and the
conditional integration. Pure function tests: no simulator, no thread."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller import avoidance as av
from controller.errors import UnreachableTargetError
from controller.ik import solve_tool_pose
from controller.impedance import (
    ArmState,
    ControlCommand,
    Diagnostics,
    Gains,
    Memory,
    Stage,
    gains_for,
    improved_gains,
    initial_memory,
    seed_gains,
    step,
)
from controller.model import ArmModel
from controller.tank import Tank, load_tank
from controller.target import Target, wall_target

PARKED = np.array([0.0, 1.35, -2.45, 0.0, 1.0, 0.0])
#: Forearm bent down towards the rail in front of the body (link5/rail, ee/rail active).
NEAR_RAIL = np.array([0.0, 0.0, -0.6, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def obstacles(tank: Tank) -> av.Obstacles:
    return av.Obstacles.from_tank(tank)


@pytest.fixture()
def data(arm: ArmModel) -> pin.Data:
    return arm.create_data()


@pytest.fixture(scope="module")
def low_targets(tank: Tank, arm: ArmModel, obstacles: av.Obstacles) -> tuple[Target, Target]:
    """Two setpoints below the rail's height, on either side of it."""
    data = arm.create_data()
    shell = wall_target(tank, arm, data, "shell", 1.8, 0.4, obstacles=obstacles)
    hull = wall_target(tank, arm, data, "inner_hull", 1.2, 0.4, obstacles=obstacles)
    return shell, hull


def _state(q: np.ndarray, t: float = 0.0, dq: np.ndarray | None = None) -> ArmState:
    return ArmState(t_s=t, q_rad=q, dq_rad_s=np.zeros(6) if dq is None else dq)


def _run(
    arm: ArmModel,
    data: pin.Data,
    states: list[ArmState],
    target: Target | None,
    gains: Gains,
    obstacles: av.Obstacles | None,
) -> list[tuple[ControlCommand, Memory, Diagnostics]]:
    memory = initial_memory(arm, data, states[0])
    out = []
    for s in states:
        command, memory, diag = step(arm, data, s, target, gains, memory, obstacles)
        out.append((command, memory, diag))
    return out


# --------------------------------------------------------------------------- flags off


@pytest.mark.parametrize("mode", ["seed", "improved"])
def test_flags_off_the_law_ignores_the_obstacles(
    arm: ArmModel, obstacles: av.Obstacles, low_targets: tuple[Target, Target], mode: str
) -> None:
    """With avoidance, redundancy and load sharing off, passing the obstacles changes
    nothing, bit for bit (the seed mode stays the report's law)."""
    gains = gains_for(mode, avoidance=False, redundancy=False, load_sharing=False)
    rng = np.random.default_rng(3)
    states = [
        _state(NEAR_RAIL + rng.uniform(-0.05, 0.05, 6), 0.01 * k, rng.uniform(-0.1, 0.1, 6))
        for k in range(40)
    ]
    a = _run(arm, arm.create_data(), states, low_targets[1], gains, None)
    b = _run(arm, arm.create_data(), states, low_targets[1], gains, obstacles)
    for (ca, ma, _), (cb, mb, db) in zip(a, b, strict=True):
        np.testing.assert_array_equal(ca.torque_nm, cb.torque_nm)
        assert ma.stage is mb.stage and ma.waypoints == mb.waypoints == ()
        assert db.min_clearance_m is None and db.active_pairs == ()
        np.testing.assert_array_equal(db.tau_avoidance_nm, np.zeros(6))


def test_seed_has_no_options_and_improved_turns_avoidance_and_load_sharing_on() -> None:
    seed = seed_gains()
    assert not (seed.avoidance_enabled or seed.redundancy_enabled or seed.load_sharing_enabled)
    assert not gains_for("seed").avoidance_enabled
    improved = gains_for("improved")
    assert improved.load_sharing_enabled
    assert not improved.redundancy_enabled  # measured: no benefit in the simulator
    assert improved.avoidance_enabled  # the console's default, see docs/controller.md
    assert gains_for("improved", avoidance=False).avoidance_enabled is False
    assert gains_for("seed", avoidance=True).avoidance_enabled is True


def test_avoidance_without_obstacles_is_inert(
    arm: ArmModel, low_targets: tuple[Target, Target]
) -> None:
    """No obstacle model given: the avoidance terms stay zero and say so (None)."""
    gains = gains_for("improved", load_sharing=False)
    _, _, d = _run(arm, arm.create_data(), [_state(NEAR_RAIL)], low_targets[0], gains, None)[0]
    assert d.min_clearance_m is None
    np.testing.assert_array_equal(d.tau_avoidance_nm, np.zeros(6))


def test_terms_add_up_with_the_options_on(
    arm: ArmModel, obstacles: av.Obstacles, low_targets: tuple[Target, Target]
) -> None:
    gains = gains_for("improved", avoidance=True, redundancy=True, load_sharing=True)
    states = [_state(NEAR_RAIL, 0.01 * k, np.full(6, 0.05)) for k in range(5)]
    for _, _, d in _run(arm, arm.create_data(), states, low_targets[1], gains, obstacles):
        parts = (
            d.tau_spring_nm
            + d.tau_damping_nm
            + d.tau_gravity_nm
            + d.tau_integral_nm
            + d.tau_constant_nm
            + d.tau_avoidance_nm
            + d.tau_redundancy_nm
            + d.tau_load_share_nm
        )
        limit = gains.torque_limit_nm
        np.testing.assert_allclose(d.tau_total_nm, np.clip(parts, -limit, limit))
        assert d.active_pairs  # the forearm is near the rail
        assert np.any(d.tau_avoidance_nm != 0.0)
        assert d.min_clearance_m is not None


# --------------------------------------------------------------------------- waypoints


def _latched_on(arm: ArmModel, target: Target) -> ArmState:
    return _state(target.q_ik_rad)


def test_blocked_approach_plans_intermediate_setpoints_kept_in_memory(
    arm: ArmModel, obstacles: av.Obstacles, low_targets: tuple[Target, Target]
) -> None:
    shell, hull = low_targets
    gains = improved_gains(avoidance=True, load_sharing=False)
    data = arm.create_data()
    start = _latched_on(arm, shell)
    memory = initial_memory(arm, data, start)
    _, memory, d = step(arm, data, start, hull, gains, memory, obstacles)
    assert len(memory.waypoints) >= 2 and memory.waypoint_index == 0
    assert d.transition is not None and "intermediate points" in d.transition.reason
    assert d.waypoint_count == len(memory.waypoints) and d.waypoint_index == 0
    assert d.p_goal_world_m is not None
    np.testing.assert_array_equal(d.p_goal_world_m, memory.waypoints[0])
    # Over the rail: some waypoint is above it, every leg clear of it.
    rail_z = obstacles.capsule_start_m[obstacles.rail_index][2]
    assert max(w[2] for w in memory.waypoints) > rail_z
    r_tool = max(lk.radius_m for lk in av.ARM_CAPSULES)
    route = [arm.forward(data, start.q_rad).translation, *memory.waypoints]
    for a, b in itertools.pairwise(route):
        gap, _, _ = av.segments_grid_distance(
            a[None], b[None], obstacles.capsule_start_m[:1], obstacles.capsule_end_m[:1]
        )
        assert gap[0, 0] - obstacles.capsule_radius_m[0] > r_tool
    # The same request without avoidance goes straight.
    plain = improved_gains(avoidance=False, load_sharing=False)
    _, m2, _ = step(arm, data, start, hull, plain, initial_memory(arm, data, start), obstacles)
    assert m2.waypoints == ()


def test_a_waypoint_is_passed_through_not_latched_on(
    arm: ArmModel, obstacles: av.Obstacles, low_targets: tuple[Target, Target]
) -> None:
    """Standing on the final target while a waypoint is still pending: no integral, no
    latch; the stage logic only looks at the final target."""
    _, hull = low_targets
    gains = improved_gains(avoidance=True, load_sharing=False)
    data = arm.create_data()
    at_target = _latched_on(arm, hull)
    memory = initial_memory(arm, data, at_target)
    _, memory, _ = step(arm, data, at_target, hull, gains, memory, obstacles)
    assert memory.waypoints == ()  # already there: nothing to go around
    detour = (hull.p_desired_world_m + np.array([0.0, -0.3, 0.3]),)
    memory = replace(memory, waypoints=detour, waypoint_index=0)
    stages = []
    for k in range(1, 700):
        _, memory, d = step(
            arm, data, _state(at_target.q_rad, 0.01 * k), hull, gains, memory, obstacles
        )
        stages.append(d.stage)
        if memory.waypoint_index:
            break
        assert d.within_margin and not d.ramp_done
    assert set(stages) == {Stage.APPROACH}
    # The tool never got near the waypoint: it was passed on the timeout.
    assert memory.waypoint_index == 1
    t_pass = 0.01 * len(stages)
    assert t_pass >= gains.avoidance.waypoint_timeout_s
    # Heading for the target again, standing on it: the latch follows.
    for k in range(len(stages) + 1, len(stages) + 400):
        _, memory, d = step(
            arm, data, _state(at_target.q_rad, 0.01 * k), hull, gains, memory, obstacles
        )
        if d.stage is Stage.COMPLIANT:
            break
    assert d.stage is Stage.COMPLIANT


def test_waypoint_passed_when_the_tool_gets_there(
    arm: ArmModel, obstacles: av.Obstacles, low_targets: tuple[Target, Target]
) -> None:
    shell, hull = low_targets
    gains = improved_gains(avoidance=True, load_sharing=False)
    data = arm.create_data()
    start = _latched_on(arm, shell)
    memory = initial_memory(arm, data, start)
    _, memory, _ = step(arm, data, start, hull, gains, memory, obstacles)
    first = memory.waypoints[0]
    # Put the virtual setpoint on the first waypoint and the tool within the radius.
    memory = replace(memory, p_virtual_m=first.copy())
    ik = solve_tool_pose(arm, data, first + np.array([0.0, 0.0, 0.02]), -shell.normal_world)
    assert ik.converged
    _, after, d = step(arm, data, _state(ik.q_rad, 0.01), hull, gains, memory, obstacles)
    assert after.waypoint_index == 1 and d.waypoint_index == 1
    assert after.t_leg_s == pytest.approx(0.01)


# --------------------------------------------------------------------------- the field


def test_goal_fade_scales_only_the_tool_links(
    arm: ArmModel, data: pin.Data, obstacles: av.Obstacles
) -> None:
    params = av.AvoidanceParams()
    full = av.repulsion_torque(arm, data, NEAR_RAIL, obstacles, params)
    half = av.repulsion_torque(arm, data, NEAR_RAIL, obstacles, params, released_scale=0.5)
    none = av.repulsion_torque(arm, data, NEAR_RAIL, obstacles, params, released_scale=0.0)
    assert {a.clearance.link for a in full.active} & av.RELEASED_LINKS
    for f, h, z in zip(full.active, half.active, none.active, strict=True):
        k = 0.5 if f.clearance.link in av.RELEASED_LINKS else 1.0
        np.testing.assert_allclose(h.force_n, k * f.force_n)
        k0 = 0.0 if f.clearance.link in av.RELEASED_LINKS else 1.0
        np.testing.assert_allclose(z.force_n, k0 * f.force_n)
    # Linear in the forces, so in the torque.
    np.testing.assert_allclose(half.tau_nm, 0.5 * (full.tau_nm + none.tau_nm), atol=1e-12)


def test_the_attraction_is_on_a_leash(
    arm: ArmModel, obstacles: av.Obstacles, low_targets: tuple[Target, Target]
) -> None:
    """With avoidance, the virtual setpoint never runs more than max_lead ahead of a
    tool that does not follow (held by the field, say); without, it runs away."""
    _, hull = low_targets
    data = arm.create_data()
    stuck = _state(PARKED)
    for avoid, bounded in ((True, True), (False, False)):
        gains = improved_gains(avoidance=avoid, load_sharing=False)
        memory = initial_memory(arm, data, stuck)
        p_tool = arm.forward(data, PARKED).translation
        leads = []
        for k in range(300):
            _, memory, _ = step(arm, data, _state(PARKED, 0.01 * k), hull, gains, memory, obstacles)
            leads.append(float(np.linalg.norm(memory.p_virtual_m - p_tool)))
        if bounded:
            assert max(leads) <= gains.avoidance.max_lead_m + 1e-9
        else:
            assert max(leads) > 5 * gains.avoidance.max_lead_m


@pytest.mark.parametrize("seed", range(6))
def test_the_integral_never_winds_up_against_the_field(
    arm: ArmModel, obstacles: av.Obstacles, low_targets: tuple[Target, Target], seed: int
) -> None:
    """In stage 2 near the rail, each tick's growth of the integral torque never opposes
    the repulsion (conditional integration)."""
    shell, _ = low_targets
    gains = improved_gains(avoidance=True, load_sharing=False)
    data = arm.create_data()
    rng = np.random.default_rng(seed)
    q = NEAR_RAIL + rng.uniform(-0.1, 0.1, 6)
    memory = initial_memory(arm, data, _state(q))
    _, memory, _ = step(arm, data, _state(q), shell, gains, memory, obstacles)
    memory = replace(
        memory,
        stage=Stage.INTEGRATE,
        waypoints=(),
        p_virtual_m=shell.p_desired_world_m.copy(),
        y_virtual=shell.y_desired_world.copy(),
    )
    active = 0
    for k in range(1, 30):
        q_k = q + rng.uniform(-0.01, 0.01, 6)
        before = memory.integral.copy()
        _, memory, d = step(arm, data, _state(q_k, 0.01 * k), shell, gains, memory, obstacles)
        grew = gains.free.integral * (memory.integral - before)
        if np.any(d.tau_avoidance_nm != 0.0):
            active += 1
            assert float(grew @ d.tau_avoidance_nm) >= -1e-12
    assert memory.stage is Stage.INTEGRATE
    assert active > 10  # the field really acted on most ticks: the check was exercised


# --------------------------------------------------------------------------- setpoints


def test_setpoint_reachable_only_through_a_collision_is_refused(
    tank: Tank, arm: ArmModel, obstacles: av.Obstacles
) -> None:
    """A floor point beside the carriage: the pose puts the upper arm into the robot
    body. Accepted without obstacles (as the report would), refused with them."""
    data = arm.create_data()
    target = wall_target(tank, arm, data, "floor", 1.13, 0.38)
    cl = av.clearances(arm, data, target.q_ik_rad, obstacles)
    assert min(c.distance_m for c in cl) < 0.0
    with pytest.raises(UnreachableTargetError, match="only through a collision"):
        wall_target(tank, arm, data, "floor", 1.13, 0.38, obstacles=obstacles)
    clear = wall_target(tank, arm, data, "inner_hull", 1.2, 0.4, obstacles=obstacles)
    cl = av.clearances(
        arm,
        data,
        clear.q_ik_rad,
        obstacles,
        target_wall="inner_hull",
        target_point=clear.p_wall_world_m,
    )
    assert min(c.distance_m for c in cl) > 0.0


def test_plan_waypoints_across_the_rail_below_its_height(
    arm: ArmModel, data: pin.Data, tank: Tank, obstacles: av.Obstacles
) -> None:
    """Tool on one side, setpoint on the other, both below the rail: up, over, down."""
    params = av.AvoidanceParams()
    rail_z = tank.rail.start_m[2]
    for tool, target in (
        (np.array([1.2, 0.01, 0.4]), np.array([1.2, 1.19, 0.4])),
        (np.array([1.5, 1.19, 0.35]), np.array([1.7, 0.01, 0.42])),
    ):
        wps = av.plan_waypoints(arm, data, PARKED, tool, target, obstacles, params)
        assert len(wps) >= 3
        assert max(w[2] for w in wps) > rail_z + tank.rail.radius_m
        clear = params.critical_distance_m + max(lk.radius_m for lk in av.ARM_CAPSULES)
        for a, b in itertools.pairwise([tool, *wps, target]):
            gap, _, _ = av.segments_grid_distance(
                a[None], b[None], tank.rail.start_m[None], tank.rail.end_m[None]
            )
            assert gap[0, 0] - tank.rail.radius_m > clear


# --------------------------------------------------------------------------- broad phase


@settings(max_examples=60, deadline=None)
@given(
    q0=st.tuples(*(st.floats(-2.5, 2.5, allow_nan=False) for _ in range(6))),
    dq=st.tuples(*(st.floats(-0.2, 0.2, allow_nan=False) for _ in range(6))),
)
def test_motion_bound_covers_every_change_of_distance(
    q0: tuple[float, ...], dq: tuple[float, ...]
) -> None:
    arm, obstacles = _ARM, _OBSTACLES
    data = arm.create_data()
    a, b = np.array(q0), np.array(q0) + np.array(dq)
    bound = av.motion_bound_m(arm, data, obstacles, b - a)
    before = {c.name: c.distance_m for c in av.clearances(arm, data, a, obstacles)}
    after = {c.name: c.distance_m for c in av.clearances(arm, data, b, obstacles)}
    for name, d in before.items():
        assert abs(after[name] - d) <= bound + 1e-9, name


_ARM = ArmModel.load(T_world_base=load_tank().T_world_base())
_OBSTACLES = av.Obstacles.from_tank(load_tank())


def test_broad_phase_changes_no_torque(
    arm: ArmModel, obstacles: av.Obstacles, low_targets: tuple[Target, Target]
) -> None:
    """Skipping the evaluation while nothing can have come near gives the same torques
    as evaluating every tick (new parameter objects each tick defeat the skip)."""
    shell, _ = low_targets
    base = improved_gains(avoidance=True, load_sharing=False)
    ticks = 350
    path = [  # held parked, then to the rail, then held there
        _state(PARKED + (NEAR_RAIL - PARKED) * min(max(k - 50, 0) / 250, 1.0), 0.01 * k)
        for k in range(ticks)
    ]
    d1, d2 = arm.create_data(), arm.create_data()
    m1, m2 = initial_memory(arm, d1, path[0]), initial_memory(arm, d2, path[0])
    skipped = 0
    for s in path:
        fresh = replace(base, avoidance=replace(base.avoidance))
        c1, n1, a = step(arm, d1, s, shell, base, m1, obstacles)
        c2, m2, b = step(arm, d2, s, shell, fresh, m2, obstacles)
        np.testing.assert_array_equal(c1.torque_nm, c2.torque_nm)
        assert a.active_pairs == b.active_pairs
        skipped += n1.avoid_q_rad is m1.avoid_q_rad
        m1 = n1
    assert 0 < skipped < ticks  # it did skip, and it did evaluate near the rail
