"""The compiled dynamics of the simulator against pinocchio, and the batched physics
steps against the step-by-step path they replaced."""

from __future__ import annotations

import itertools

import numpy as np
import pinocchio as pin
import pytest

from controller.tank import Tank, load_tank
from hardware import _sim_kernels as kernels
from hardware.backend import JointCommand
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from tests.hardware.test_sim import _facing_wall


@pytest.fixture(scope="module")
def tank() -> Tank:
    return load_tank()


def _random_states(seed: int, n: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [
        (rng.uniform(-np.pi, np.pi, 6), rng.uniform(-4.0, 4.0, 6), rng.uniform(-8.0, 8.0, 6))
        for _ in range(n)
    ]


@pytest.mark.parametrize("seed", [0, 1, 5])
def test_compiled_dynamics_match_pinocchio_on_the_true_arm(tank: Tank, seed: int) -> None:
    """ABA's acceleration, the inverse mass matrix, C v + g and M of the perturbed arm
    (payload, masses, centres of mass, armature), mounted in the tank and moved along
    the rail, to 1e-10 of their size on random states."""
    sim = SimulatedArm(LockstepClock(), tank=tank, config=SimConfig(seed=seed))
    for carriage in (None, tank.carriage.position_m + 0.3):
        if carriage is not None:
            sim.mount_at(carriage)
        model, data = sim.model, sim.model.createData()
        R0, t0, axis, inertia, armature, gravity = kernels.unpack_chain(sim._chain, 6)
        for q, v, tau in _random_states(seed, 100):
            a, Minv = np.empty(6), np.empty((6, 6))
            kernels.forward_dynamics(q, v, tau, sim._chain, a, Minv, True)
            a_ref = pin.aba(model, data, q, v, tau)
            Minv_ref = pin.computeMinverse(model, data, q)
            Minv_ref = np.triu(Minv_ref) + np.triu(Minv_ref, 1).T
            assert np.abs(a - a_ref).max() <= 1e-10 * max(1.0, np.abs(a_ref).max())
            assert np.abs(Minv - Minv_ref).max() <= 1e-10 * np.abs(Minv_ref).max()
            R = np.empty((6, 3, 3))
            kernels.joint_transforms(q, R0, t0, axis, R)
            b, M = np.empty(6), np.empty((6, 6))
            kernels.bias_torque(q, v, R, t0, axis, inertia, gravity, b)
            kernels.mass_matrix(R, t0, axis, inertia, armature, M)
            b_ref = pin.nonLinearEffects(model, data, q, v)
            M_ref = pin.crba(model, data, q)
            M_ref = np.triu(M_ref) + np.triu(M_ref, 1).T
            assert np.abs(b - b_ref).max() <= 1e-10 * max(1.0, np.abs(b_ref).max())
            assert np.abs(M - M_ref).max() <= 1e-10 * np.abs(M_ref).max()


def _pair(tank: Tank, config: SimConfig) -> tuple[SimulatedArm, SimulatedArm, LockstepClock]:
    clock = LockstepClock()
    new = SimulatedArm(clock, tank=tank, config=config)
    old = SimulatedArm(clock, tank=tank, config=config)
    old._reference_path = True
    new.open()
    old.open()
    return new, old, clock


def _assert_same(new: SimulatedArm, old: SimulatedArm, tol_rad: float) -> None:
    a, b = new.truth(), old.truth()
    assert a.t_s == b.t_s
    assert np.abs(a.q_rad - b.q_rad).max() <= tol_rad
    assert np.abs(a.dq_rad_s - b.dq_rad_s).max() <= 1e3 * tol_rad
    assert a.contact_wall == b.contact_wall
    assert {(c.link, c.obstacle) for c in a.collisions} == {
        (c.link, c.obstacle) for c in b.collisions
    }
    np.testing.assert_array_equal(new.read().errors, old.read().errors)


# The two paths differ only in how the dynamics are solved (a Cholesky solve of M
# against pinocchio's ABA: ~1e-14 relative per step), so a stick-slip decision or a
# contact onset could in principle flip between them. On these runs they agree to
# 1e-12 rad (measured); 1e-9 rad leaves room for another BLAS and is still a millionth
# of an encoder count (1.5e-3 rad).
_TOL_RAD = 1e-9


def test_batched_steps_match_the_step_by_step_path_for_a_limp_fall_onto_the_rail(
    tank: Tank,
) -> None:
    new, old, clock = _pair(tank, SimConfig(initial_q_rad=(0.0,) * 6))
    for k in range(300):
        # Reads at 7 ms: the steps between servo ticks are split across calls too.
        clock.sleep_until((k + 1) * 0.007)
        _assert_same(new, old, _TOL_RAD)
    assert new.collisions  # it lies on the rail


def test_a_limp_arm_fallen_onto_the_rail_comes_to_rest(tank: Tank) -> None:
    """The arm lying on the rail and against the robot body stops: friction and contact
    damping take the energy of the fall, and nothing gives it back. With its link
    contacts linearised once a servo period (10 ms) it never did: each renewal of the
    linearisation moved the contact force by a step, and those steps kept J5 swinging
    through ±2 mrad at up to 0.17 rad/s from 4 s to the end (a sampled-data limit
    cycle; linearised every 2 ms, 0.03 rad/s; every step, at rest)."""
    for reference in (False, True):
        clock = LockstepClock()
        sim = SimulatedArm(clock, tank=tank, config=SimConfig(initial_q_rad=(0.0,) * 6))
        sim._reference_path = reference
        sim.open()
        speeds, angles = [], []
        for k in range(1000):
            clock.sleep_until((k + 1) * 0.01)
            reading = sim.read()
            if k >= 600:  # 6 s to 10 s
                speeds.append(np.abs(sim.truth().dq_rad_s).max())
                angles.append(reading.q_rad)
        assert {(c.link, c.obstacle) for c in sim.truth().collisions} >= {("ee", "rail")}
        assert max(speeds) == 0.0, (reference, max(speeds))
        assert np.ptp(np.array(angles), axis=0).max() == 0.0  # not one encoder count


def test_batched_steps_match_the_step_by_step_path_in_a_latched_hold(tank: Tank) -> None:
    """Torque on, the magnet latching from 1.2 cm, the tool held on the wall (contact,
    stick spring, thermal model and servo loop all running)."""
    q, _ = _facing_wall(tank, 0.012)
    new, old, clock = _pair(tank, SimConfig(seed=3, initial_q_rad=tuple(q)))
    for sim in (new, old):
        sim.enable_torque()
        sim.set_magnet(True)
    for k in range(200):
        for sim in (new, old):
            tau = sim.gravity_torque()[:5]
            sim.write(JointCommand(torque_nm=tau, q6_goal_rad=float(q[5])))
        clock.sleep_until((k + 1) * 0.01)
        _assert_same(new, old, _TOL_RAD)
    assert new.truth().latched


@pytest.mark.parametrize("scene", ["latched_hold", "limp_fall"])
def test_steps_repeating_a_fixed_point_are_skipped_to_the_same_bits(tank: Tank, scene: str) -> None:
    """Held on the wall the arm comes to a state that a step leaves unchanged to the bit;
    the rest of that servo period's steps are then not computed (each would be the same
    step again). The run is, bit for bit, the run that computes every step (reads at 7 ms
    split the servo periods): held, where the skipping happens, and lying on the rail,
    where the arm keeps creeping by micro-radians (never to the bit the same)."""
    held = scene == "latched_hold"
    q = _facing_wall(tank, 0.012)[0] if held else np.zeros(6)
    clock = LockstepClock()
    config = SimConfig(seed=3, initial_q_rad=tuple(q))
    skipping = SimulatedArm(clock, tank=tank, config=config)
    every = SimulatedArm(clock, tank=tank, config=config)
    every._dyn[kernels.D_SKIP_REPEATS] = 0.0
    for sim in (skipping, every):
        sim.open()
        if held:
            sim.enable_torque()
            sim.set_magnet(True)
    for k in range(400):
        for sim in (skipping, every):
            if held:
                tau = sim.gravity_torque()[:5]
                sim.write(JointCommand(torque_nm=tau, q6_goal_rad=float(q[5])))
        clock.sleep_until((k + 1) * 0.007)
        a, b = skipping.read(), every.read()
        for x, y in zip(vars(a).values(), vars(b).values(), strict=True):
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
        ta, tb = skipping.truth(), every.truth()
        assert ta.q_rad.tobytes() == tb.q_rad.tobytes()
        assert ta.dq_rad_s.tobytes() == tb.dq_rad_s.tobytes()
        assert (ta.contact_force_n, ta.magnet_force_n) == (tb.contact_force_n, tb.magnet_force_n)
    assert every._dyn[kernels.D_REPEATS_SKIPPED] == 0
    if held:
        assert skipping.truth().latched
        assert skipping._dyn[kernels.D_REPEATS_SKIPPED] > 1000
    else:
        assert skipping.collisions  # on the rail


def test_compiled_reading_quantises_as_numpy() -> None:
    """Round half to even like ``np.round``, clipped speed, on values at and near the
    half-count boundaries."""
    from hardware.servos import MAGNITUDE_MAX, RAD_PER_COUNT, RAD_S_PER_SPEED_UNIT

    rng = np.random.default_rng(4)
    offsets = rng.integers(-2, 3, 6).astype(np.int64)
    goal_max = rng.uniform(5.0, 10.0, 7)
    for _ in range(200):
        half = rng.integers(-3000, 3000, 6) + 0.5
        q = np.where(rng.random(6) < 0.5, half * RAD_PER_COUNT, rng.uniform(-3, 3, 6))
        v = rng.uniform(-150.0, 150.0, 6) * RAD_S_PER_SPEED_UNIT * 10
        tau, temp, limit = rng.uniform(-9, 9, 7), rng.uniform(20, 90, 7), rng.random(7)
        out = np.empty(kernels.READ_SIZE)
        kernels.quantised_reading(
            q,
            v,
            offsets,
            tau,
            goal_max,
            temp,
            limit,
            RAD_PER_COUNT,
            RAD_S_PER_SPEED_UNIT,
            float(MAGNITUDE_MAX),
            out,
        )
        bounds = (kernels.READ_Q, kernels.READ_DQ, kernels.READ_LOAD, kernels.READ_TEMP)
        bounds += (kernels.READ_LIMIT, kernels.READ_SIZE)
        got = [out[a:b] for a, b in itertools.pairwise(bounds)]
        speed = np.clip(np.round(v / RAD_S_PER_SPEED_UNIT), -MAGNITUDE_MAX, MAGNITUDE_MAX)
        want = (
            np.round(q / RAD_PER_COUNT + offsets) * RAD_PER_COUNT,
            speed * RAD_S_PER_SPEED_UNIT,
            np.round(tau / goal_max * 1000.0) / 1000.0,
            np.round(temp),
            np.round(limit * MAGNITUDE_MAX) / MAGNITUDE_MAX,
        )
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)


def test_compiled_servo_goals_split_and_quantise_as_the_command() -> None:
    """What ``write`` asks each servo for: the command's own split of joint 2
    (``servo_torques_nm``), in whole register units (half to even), clipped, J6 none;
    with torques at half units and beyond the register's range."""
    from hardware.servos import MAGNITUDE_MAX, SERVO_JOINT, SERVOS

    unit = np.array([s.spec.nm_per_torque_unit for s in SERVOS])
    servo_joint = np.array(SERVO_JOINT, dtype=np.int64)
    rng = np.random.default_rng(7)
    for _ in range(300):
        share = float(rng.choice([0.0, 0.5, 1.0, rng.random()]))
        halves = (rng.integers(-900, 900, 5) + 0.5) * unit[[0, 1, 3, 4, 5]]
        tau = np.where(rng.random(5) < 0.3, halves, rng.uniform(-1.5, 1.5, 5) * 10.0)
        cmd = JointCommand(torque_nm=tau, q6_goal_rad=0.0, joint2_master_share=share)
        for quantize in (True, False):
            goal = np.empty(7)
            kernels.servo_goals(
                cmd.torque_nm, share, unit, quantize, float(MAGNITUDE_MAX), servo_joint, goal
            )
            units = cmd.servo_torques_nm() / unit
            if quantize:
                units = np.round(units)
            units = np.clip(units, -MAGNITUDE_MAX, MAGNITUDE_MAX)
            units[6] = 0.0
            np.testing.assert_array_equal(goal, units * unit)
