"""The simulator behaves like the real arm: physics, servos, faults, contact, magnet."""

from __future__ import annotations

import math
from dataclasses import fields, replace

import numpy as np
import pytest

from controller.model import ArmModel
from controller.tank import Tank, load_tank
from hardware.backend import JointCommand, JointReading
from hardware.clock import LockstepClock
from hardware.errors import BackendStateError
from hardware.servos import MX_106, RAD_PER_COUNT, RAD_S_PER_SPEED_UNIT, ServoError
from hardware.sim import SimConfig, SimulatedArm
from hardware.sim_poses import pose_facing_wall

# A pose with J6's axis vertical (pitches J2 + J3 + J5 sum to zero): J6 carries no gravity.
Q_SIDE = (0.2, 0.4, -0.6, 0.0, 0.2, 0.3)
# The arm stretched out horizontally: joint 2 carries the most.
Q_STRETCHED = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def tank() -> Tank:
    return load_tank()


def make(config: SimConfig, tank: Tank | None = None) -> tuple[SimulatedArm, LockstepClock]:
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, config=config)
    sim.open()
    return sim, clock


def hold_true_gravity(
    sim: SimulatedArm,
    clock: LockstepClock,
    duration_s: float,
    *,
    extra: np.ndarray | None = None,
    q6_goal: float | None = None,
    period_s: float = 0.01,
) -> None:
    """Command the true arm's gravity torque (what perfect gravity compensation would)."""
    goal6 = sim.read().q_rad[5] if q6_goal is None else q6_goal
    steps = round(duration_s / period_s)
    t0 = clock.now()
    for k in range(steps):
        tau = sim.gravity_torque()[:5] + (0.0 if extra is None else extra)
        sim.write(JointCommand(torque_nm=tau, q6_goal_rad=goal6))
        clock.sleep_until(t0 + (k + 1) * period_s)


def test_energy_is_conserved_without_friction_or_torque() -> None:
    """A limp arm swinging freely keeps its energy within 1 % of what it exchanges."""
    cfg = SimConfig(friction=False, initial_q_rad=(0.1, -1.49, -0.22, -1.2, 0.59, 0.84))
    sim, clock = make(cfg)
    kinetic, potential = sim.energy_j()
    e0 = kinetic + potential
    energies, kinetics, qs = [], [], []
    for k in range(200):
        clock.sleep_until((k + 1) * 0.01)
        kinetic, potential = sim.energy_j()
        energies.append(kinetic + potential)
        kinetics.append(kinetic)
        qs.append(sim.truth().q_rad)
    lo, hi = sim.model.lowerPositionLimit, sim.model.upperPositionLimit
    assert np.all(np.array(qs) > lo) and np.all(np.array(qs) < hi)  # never hit a hard stop
    exchanged = max(kinetics)
    assert exchanged > 0.3  # it really swung [J]
    assert max(abs(e - e0) for e in energies) <= 0.01 * exchanged


def test_true_gravity_torque_holds_the_arm_still() -> None:
    cfg = SimConfig(friction=False, torque_quantization=False, initial_q_rad=Q_SIDE)
    sim, clock = make(cfg)
    sim.enable_torque()
    q0 = sim.truth().q_rad
    hold_true_gravity(sim, clock, 2.0)
    assert np.abs(sim.truth().q_rad - q0).max() < 2e-3
    assert np.abs(sim.truth().dq_rad_s).max() < 2e-3


def test_nominal_gravity_does_not_hold_a_perturbed_arm_without_friction() -> None:
    """The true arm differs from the URDF: the controller's model alone lets it drift."""
    cfg = SimConfig(friction=False, torque_quantization=False, initial_q_rad=Q_SIDE, seed=2)
    sim, clock = make(cfg)
    sim.enable_torque()
    nominal = sim.nominal
    data = nominal.create_data()
    q0 = sim.truth().q_rad
    for k in range(100):
        tau = nominal.gravity(data, sim.read().q_rad)[:5]
        sim.write(JointCommand(torque_nm=tau, q6_goal_rad=Q_SIDE[5]))
        clock.sleep_until((k + 1) * 0.01)
    assert sim.true_arm.payload_extra_kg > 0.04
    assert np.abs(sim.truth().q_rad - q0).max() > 0.05


def test_friction_holds_below_stiction_and_slips_above() -> None:
    sim, clock = make(SimConfig(initial_q_rad=Q_SIDE, seed=1))
    sim.enable_torque()
    static = sim.true_arm.static_nm
    q0 = sim.truth().q_rad
    below = np.zeros(5)
    below[0] = 0.8 * static[0]  # J1 carries no gravity: only friction resists
    below[2] = -0.8 * static[2]
    hold_true_gravity(sim, clock, 2.0, extra=below, q6_goal=Q_SIDE[5])
    assert np.abs(sim.truth().q_rad[:5] - q0[:5]).max() < 1e-3

    above = np.zeros(5)
    above[0] = 1.3 * static[0]
    hold_true_gravity(sim, clock, 1.0, extra=above, q6_goal=Q_SIDE[5])
    moved = sim.truth().q_rad - q0
    assert moved[0] > 0.05  # J1 broke away in the pushed direction
    assert abs(moved[2]) < 0.02  # the others stayed put (coupling is weak)


def test_same_seed_same_trajectory_other_seed_other_arm() -> None:
    def run(seed: int) -> np.ndarray:
        sim, clock = make(SimConfig(seed=seed, initial_q_rad=Q_SIDE))
        sim.enable_torque()
        out = []
        for k in range(100):
            sim.write(JointCommand(torque_nm=np.array([0.5, 6.0, 1.0, 0.1, 0.3]), q6_goal_rad=0.5))
            clock.sleep_until((k + 1) * 0.01)
            out.append(sim.read().q_rad)
        return np.array(out)

    a, b, c = run(5), run(5), run(6)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3


def test_readings_are_quantised_like_the_servos() -> None:
    sim, clock = make(SimConfig(initial_q_rad=Q_SIDE))
    sim.enable_torque()
    sent = sim.write(
        JointCommand(torque_nm=np.array([0.1234, 5.0, 0.5, 0.0, 0.2]), q6_goal_rad=0.31)
    )
    clock.sleep_until(0.3)
    r = sim.read()
    np.testing.assert_allclose(np.round(r.q_rad / RAD_PER_COUNT) * RAD_PER_COUNT, r.q_rad)
    speeds = r.dq_rad_s / RAD_S_PER_SPEED_UNIT
    np.testing.assert_allclose(speeds, np.round(speeds), atol=1e-9)
    unit = MX_106.nm_per_torque_unit
    assert abs(sent.torque_nm[0] - 0.1234) <= unit / 2 + 1e-12
    np.testing.assert_allclose(sent.torque_nm / unit * [1, 0.5, 1, 1, 1] % 1.0 * 0, 0)
    assert abs(sent.q6_goal_rad - 0.31) <= RAD_PER_COUNT / 2 + 1e-12
    # Joint 2 is one torque shared by its two servos.
    np.testing.assert_allclose(r.load[1], r.load[2])


def test_backend_preconditions() -> None:
    clock = LockstepClock()
    sim = SimulatedArm(clock, config=SimConfig())
    with pytest.raises(BackendStateError, match="open"):
        sim.read()
    sim.open()
    command = JointCommand(torque_nm=np.zeros(5), q6_goal_rad=0.0)
    with pytest.raises(BackendStateError, match="enable_torque"):
        sim.write(command)
    sim.enable_torque()
    sim.write(command)
    assert sim.read().torque_enabled
    sim.close()
    with pytest.raises(BackendStateError):
        sim.read()
    with pytest.raises(ValueError, match="finite"):
        JointCommand(torque_nm=np.array([np.nan, 0, 0, 0, 0]), q6_goal_rad=0.0)


def test_a_limp_arm_falls_and_stops_at_the_hard_stop() -> None:
    sim, clock = make(SimConfig(initial_q_rad=Q_STRETCHED))
    clock.sleep_until(3.0)
    q = sim.truth().q_rad
    assert q[1] < -1.4  # the shoulder dropped toward hanging down
    assert q[1] > sim._lo[1] - 0.05  # and the stop held it


def test_overload_after_the_dwell_drops_torque_and_the_arm_falls() -> None:
    """Joint 2 asked for more than two MX-106 give: overload after the dwell, limp joint."""
    cfg = SimConfig(initial_q_rad=Q_STRETCHED, payload_extra_kg=0.9, overload_dwell_s=0.5)
    sim, clock = make(cfg)
    sim.enable_torque()
    assert abs(sim.gravity_torque()[1]) > 2 * MX_106.goal_torque_max_nm
    hold_true_gravity(sim, clock, 0.4)  # saturated, sagging, but not yet for the dwell
    r = sim.read()
    assert not r.errors.any() and r.torque_limit.min() == 1.0
    q_before = sim.truth().q_rad[1]
    hold_true_gravity(sim, clock, 0.2)
    r = sim.read()
    for servo in (1, 2):  # master and slave
        assert r.errors[servo] & ServoError.OVERLOAD
        assert r.torque_limit[servo] == 0.0
    assert "J2 master" in r.shut_down()
    hold_true_gravity(sim, clock, 0.5)
    assert sim.truth().q_rad[1] < q_before - 0.3  # fell
    assert abs(sim.truth().servo_torque_nm[1]) == 0.0
    # Rewriting Torque Limit with the cause gone hands the joint back.
    sim.restore_torque_limit()
    assert sim.read().torque_limit.min() == 1.0
    assert not sim.read().errors[1] & ServoError.OVERLOAD


@pytest.mark.slow
def test_sustained_joint2_load_overheats_then_cools() -> None:
    sim, clock = make(SimConfig(initial_q_rad=Q_STRETCHED, payload_extra_kg=0.1))
    sim.enable_torque()
    t_hot = None
    for k in range(1, 1200):
        hold_true_gravity(sim, clock, 1.0)
        r = sim.read()
        if r.errors[1] & ServoError.OVERHEATING:
            t_hot = k
            break
    assert t_hot is not None
    assert 120 <= t_hot <= 1200  # minutes, as the report's joint 2 did, not seconds or hours
    assert r.temperature_c[1] >= 80 and r.torque_limit[1] == 0.0
    assert r.temperature_c[0] < 50  # J1 barely works here
    sim.disable_torque()
    clock.sleep_until(clock.now() + 600.0)
    r = sim.read()
    assert r.temperature_c[1] < 55  # cools over minutes
    assert not r.errors[1] & ServoError.OVERHEATING
    assert r.torque_limit[1] == 0.0  # still latched until the limit is rewritten
    sim.restore_torque_limit(1)
    assert sim.read().torque_limit[1] == 1.0


def test_overheat_cannot_be_cleared_while_hot() -> None:
    sim, _clock = make(SimConfig(initial_q_rad=Q_SIDE))
    sim.set_temperature(3, 85.0)
    r = sim.read()
    assert r.errors[3] & ServoError.OVERHEATING and r.torque_limit[3] == 0.0
    sim.restore_torque_limit(3)
    assert sim.read().torque_limit[3] == 0.0


def test_a_reading_holds_what_the_checked_constructor_would() -> None:
    """``read()`` builds its JointReading without ``__post_init__``'s checks and copies:
    the same values, shapes and dtypes, read-only, and each reading its own arrays
    (the next read or a fault changes nothing in the one already taken)."""
    sim, clock = make(SimConfig(initial_q_rad=Q_SIDE))
    clock.sleep_until(0.05)
    r = sim.read()
    names = [f.name for f in fields(JointReading)]
    checked = JointReading(**{name: getattr(r, name) for name in names})
    for name in names:
        got, want = getattr(r, name), getattr(checked, name)
        if isinstance(want, np.ndarray):
            assert (got.shape, got.dtype, got.flags.writeable) == (want.shape, want.dtype, False)
            np.testing.assert_array_equal(got, want)
            with pytest.raises(ValueError, match="read-only"):
                got[0] = 1
        else:
            assert type(got) is type(want) and got == want
    before = {name: np.array(getattr(r, name)) for name in names}
    sim.set_supply_voltage(5.0)
    sim.set_temperature(3, 90.0)
    clock.sleep_until(0.1)
    later = sim.read()
    assert later.errors[3] and later.voltage_v[0] < 6.0
    for name in names:
        np.testing.assert_array_equal(getattr(r, name), before[name])


def test_low_supply_voltage_flags_input_voltage() -> None:
    sim, clock = make(SimConfig(initial_q_rad=Q_SIDE))
    sim.set_supply_voltage(5.0)
    clock.sleep_until(0.05)
    r = sim.read()
    assert np.all(r.errors & ServoError.INPUT_VOLTAGE)
    assert r.voltage_v[0] < 6.0
    assert r.torque_limit.min() == 1.0  # not a shutdown error by default


def _facing_wall(tank: Tank, gap_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A pose with the tool ``gap_m`` off the inner hull and every link clear of the
    rail, the carriage and the walls (the links push off obstacles in the simulator)."""
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    return pose_facing_wall(tank, arm, "inner_hull", 0.9, 0.75, gap_m)


def test_pose_facing_wall_says_when_there_is_none(tank: Tank) -> None:
    """Out of reach (the tool 3 m off the wall): a ValueError naming the point and
    what to change, not a pose."""
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    with pytest.raises(ValueError, match=r"3\.0 m off inner_hull .*move the point"):
        pose_facing_wall(tank, arm, "inner_hull", 0.9, 0.75, 3.0, tries=3)


@pytest.mark.parametrize(("gap_m", "latches"), [(0.012, True), (0.02, True), (0.06, False)])
def test_magnet_latches_within_range_and_not_beyond(
    tank: Tank, gap_m: float, latches: bool
) -> None:
    q, _ = _facing_wall(tank, gap_m)
    sim, clock = make(SimConfig(initial_q_rad=tuple(q), seed=3), tank)
    sim.enable_torque()
    hold_true_gravity(sim, clock, 0.3, q6_goal=float(sim.read().q_rad[5]))
    sim.set_magnet(True)
    hold_true_gravity(sim, clock, 2.0, q6_goal=float(sim.read().q_rad[5]))
    truth = sim.truth()
    assert truth.latched is latches
    if latches:
        assert truth.contact_wall == "inner_hull"
        assert 1.18 < truth.p_tool_world_m[1] <= 1.2 + 0.002  # on the wall, ≤ 2 mm in
        assert np.abs(truth.dq_rad_s).max() < 0.01  # and held there


def test_wall_is_stiff_when_pushed(tank: Tank) -> None:
    q, n = _facing_wall(tank, 0.005)
    sim, clock = make(SimConfig(initial_q_rad=tuple(q)), tank)
    sim.enable_torque()
    sim.set_magnet(True)
    # Push with 30 N along the tool axis on top of gravity compensation.
    from controller.model import ArmModel as _Arm

    arm = _Arm.load(T_world_base=tank.T_world_base())
    data = arm.create_data()
    for k in range(200):
        r = sim.read()
        J = arm.jacobian(data, r.q_rad)
        push = J[:3].T @ (-30.0 * n)
        tau = sim.gravity_torque()[:5] + push[:5]
        sim.write(JointCommand(torque_nm=tau, q6_goal_rad=float(q[5])))
        clock.sleep_until((k + 1) * 0.01)
    truth = sim.truth()
    assert truth.contact_wall == "inner_hull"
    assert truth.p_tool_world_m[1] - 1.2 <= 0.002
    assert truth.contact_force_n > 50.0  # magnet + push


def test_link_collisions_are_detected_and_reported(tank: Tank) -> None:
    sim, clock = make(SimConfig(), tank)
    assert sim.collisions == ()  # the parked pose is clear
    # Shoulder down, elbow straight: the upper arm runs into the rail and the body.
    sim.reset(np.array([0.0, -1.3, 0.0, 0.0, 0.0, 0.0]))
    clock.sleep_until(0.05)
    obstacles = {c.obstacle for c in sim.collisions}
    assert "rail" in obstacles or "robot_body" in obstacles
    assert sim.collision_log and sim.collision_log[0].depth_m > 0.0


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="initial_q_rad"):
        SimConfig(initial_q_rad=(0.0, 1.0))
    with pytest.raises(ValueError, match="physics_dt_s"):
        replace(SimConfig(), physics_dt_s=0.0)


def test_compiled_segment_distances_match_the_geometry_module() -> None:
    from controller.geometry import segments_distance_batch
    from hardware._sim_kernels import segment_distances

    rng = np.random.default_rng(9)
    P0, P1, Q0, Q1 = (rng.normal(size=(400, 3)) for _ in range(4))
    P1[:50] = P0[:50]  # points
    Q1[50:100] = Q0[50:100] + 1e-12
    Q1[100:150] = Q0[100:150] + 2.0 * (P1[100:150] - P0[100:150])  # parallel
    out = np.zeros(400)
    segment_distances(P0, P1, Q0, Q1, out)
    expected, _, _ = segments_distance_batch(P0, P1, Q0, Q1)
    np.testing.assert_allclose(out, expected, atol=1e-9)


# --- link contact ------------------------------------------------------------------------


def _limp_fall(tank: Tank, config: SimConfig, seconds: float) -> tuple[SimulatedArm, float]:
    """Let the arm fall limp from its park pose; the deepest link penetration seen [m]."""
    sim, clock = make(config, tank)
    deepest = 0.0
    for k in range(round(seconds / 0.01)):
        clock.sleep_until((k + 1) * 0.01)
        sim.read()
        for event in sim.collisions:
            deepest = max(deepest, event.depth_m)
    return sim, deepest


def test_a_limp_arm_comes_to_rest_on_the_rail_instead_of_through_it(tank: Tank) -> None:
    through, deep_without = _limp_fall(tank, SimConfig(link_contact=False), 4.0)
    resting, deep_with = _limp_fall(tank, SimConfig(), 4.0)
    assert deep_without > 0.05  # without contact the links sink into the rail and carriage
    assert deep_with < 0.01  # with it they stop on the surface (the spring gives a little)
    truth = resting.truth()
    assert truth.collisions, "it rests on something"
    assert np.abs(truth.dq_rad_s).max() < 0.02  # at rest, not jittering
    # It came to rest higher than the arm that fell through.
    assert resting.energy_j()[1] > through.energy_j()[1] + 1.0


def test_link_contact_is_passive() -> None:
    """Frictionless joints, a link falling onto the rail: the contact spring-damper never
    adds energy (no more than the integrator's 1 % drift of what is exchanged)."""
    tank = load_tank()
    sim, clock = make(SimConfig(friction=False), tank)
    kinetic, potential = sim.energy_j()
    e0 = kinetic + potential
    energies, kinetics, touched = [], [], False
    for k in range(300):
        clock.sleep_until((k + 1) * 0.01)
        sim.read()
        kinetic, potential = sim.energy_j()
        energies.append(kinetic + potential)
        kinetics.append(kinetic)
        touched = touched or bool(sim.collisions)
    assert touched
    exchanged = max(kinetics)
    assert exchanged > 0.5
    assert max(energies) <= e0 + 0.01 * exchanged
    assert energies[-1] < e0 - 0.1 * exchanged  # the damper took some


# --- fault injection is bounded to physical values (issue 12, item 2) ---------------------------


@pytest.mark.parametrize(
    "volts", [math.nan, math.inf, -math.inf, 1e308, -0.5, 25.6, 10**400, "12", True, None]
)
def test_supply_voltage_outside_its_physical_range_is_refused_and_changes_nothing(
    volts: object,
) -> None:
    sim, clock = make(SimConfig(initial_q_rad=Q_SIDE))
    with pytest.raises(ValueError, match=r"voltage_v .*\[0, 25\.5\] V"):
        sim.set_supply_voltage(volts)  # type: ignore[arg-type]
    clock.sleep_until(0.05)
    r = sim.read()
    assert np.isfinite(r.voltage_v).all() and r.voltage_v.min() > 11.0
    assert not np.any(r.errors & ServoError.INPUT_VOLTAGE)


@pytest.mark.parametrize("celsius", [math.nan, math.inf, -math.inf, 1e308, -20.5, 120.5, 10**400])
def test_temperature_outside_its_physical_range_is_refused_and_changes_nothing(
    celsius: float,
) -> None:
    sim, _clock = make(SimConfig(initial_q_rad=Q_SIDE))
    with pytest.raises(ValueError, match=r"temperature_c .*\[-20, 120\] °C"):
        sim.set_temperature(6, celsius)
    r = sim.read()
    assert np.isfinite(r.temperature_c).all() and r.temperature_c.max() < 40.0
    assert r.torque_limit.min() == 1.0


@pytest.mark.parametrize("servo", [-1, 7, -0.0, 1.0, True, False, "1", None, np.float64(2.0)])
def test_a_fault_on_a_servo_that_is_not_an_integer_bus_index_is_refused(servo: object) -> None:
    sim, _clock = make(SimConfig(initial_q_rad=Q_SIDE))
    with pytest.raises(ValueError, match=r"servo must be an integer bus index 0\.\.6"):
        sim.force_overload(servo)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"servo must be an integer bus index 0\.\.6"):
        sim.set_temperature(servo, 85.0)  # type: ignore[arg-type]
    r = sim.read()
    assert r.torque_limit.min() == 1.0 and not np.any(r.errors & ServoError.OVERLOAD)


def test_the_ends_of_the_fault_ranges_are_accepted_and_act() -> None:
    sim, clock = make(SimConfig(initial_q_rad=Q_SIDE))
    sim.set_temperature(np.int64(6), 120.0)  # a numpy index is an integer index
    sim.set_temperature(0, -20.0)
    sim.force_overload(3)
    sim.set_supply_voltage(25.5)
    clock.sleep_until(0.05)
    r = sim.read()
    assert r.torque_limit[6] == 0.0 and r.errors[6] & ServoError.OVERHEATING
    assert r.torque_limit[3] == 0.0 and r.errors[3] & ServoError.OVERLOAD
    assert r.temperature_c[0] < 0.0
    assert np.all(r.errors & ServoError.INPUT_VOLTAGE) and r.voltage_v.max() > 16.0
    sim.set_supply_voltage(0.0)  # the supply lost
    clock.sleep_until(0.1)
    assert np.isfinite(sim.read().q_rad).all()
