"""A simulated RoboShip arm with real dynamics, behind the :class:`ArmBackend` contract.

What it models (the controller's model is wrong the way a real one is, rule 4):

* **Rigid-body dynamics** of a *true* arm built from the URDF and then
  perturbed from a seed: extra payload, link masses and centres of mass, reflected
  rotor inertia (armature), per-joint friction and encoder offsets. Pinocchio's
  ABA (or CRBA + RNEA when joints stick), semi-implicit Euler at ``physics_dt_s``
  (1 kHz by default); commands are held between control ticks.
* **Friction**: Coulomb + viscous + Stribeck per joint, with true stiction: a
  joint below ``stick_speed_rad_s`` is held at rest while the torque needed to
  hold it (solved from the coupled dynamics) stays under its static friction.
* **Servos**: MX-106 torque mode (current loop limited by the supply voltage and
  back-EMF, Goal Torque quantised to 4.5 mA units and capped by Torque Limit);
  joint 2 as two MX-106 sharing the joint torque (hardware master/slave: the slave
  follows the master's output); J6 an MX-28 position servo with its own P loop on
  PWM. Encoder (4096/rev) and speed (0.114 rpm) quantisation in readings.
* **Faults as the Protocol 1.0 firmware has them**: overload (command at the
  servo's limit for ``overload_dwell_s``) and overheat (Present Temperature
  ≥ 80 °C, from a thermal model driven by I²R) set the error bit and drop Torque
  Limit to 0, so the joint goes limp until :meth:`restore_torque_limit` is called
  with the cause gone; input voltage out of range sets its bit.
* **Contact**: the tool point against the walls (stiff unilateral spring-damper
  with a stick-slip tangential spring and Coulomb limit); the electromagnet's
  pull on the nearest wall, decaying with the gap; hard joint stops; the links
  push off the rail, pipes, robot body, walls and turret (a unilateral
  spring-damper per contact, linearised each servo period), and every collision
  is reported (:attr:`SimulatedArm.collisions`).

Time comes from an injected :class:`~hardware.clock.Clock`: each ``read`` and
``write`` first integrates the physics up to ``clock.now()``.
"""

from __future__ import annotations

import itertools
import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.avoidance import ARM_CAPSULES, TURRET_CAPSULE
from controller.model import NQ, ArmModel
from controller.park import PARK_Q_RAD
from controller.tank import WALL_EXTENT_TOL_M
from hardware import _sim_kernels as kernels
from hardware.backend import N_TORQUE_JOINTS, JointCommand, JointReading
from hardware.clock import Clock
from hardware.errors import BackendStateError
from hardware.servos import (
    DEFAULT_SHUTDOWN_MASK,
    DESIGN_AMBIENT_C,
    MAGNITUDE_MAX,
    MX_28,
    MX_106,
    N_SERVOS,
    RAD_PER_COUNT,
    RAD_S_PER_SPEED_UNIT,
    SERVO_JOINT,
    SERVOS,
    ServoError,
)

if TYPE_CHECKING:
    from controller.tank import Tank

FloatArray = npt.NDArray[np.float64]


_SJ = np.array(SERVO_JOINT)
_MX106 = np.array([s.spec.torque_mode for s in SERVOS])
_J2_MASTER, _J2_SLAVE, _J6 = 1, 2, 6

#: Temperatures fault injection accepts [°C]: colder than a ballast tank in service gets
#: (the MX-106 is rated from −5 °C) up to well past the 80 °C Temperature Limit (the
#: register's own maximum is 100 °C), so any overheat can be injected; hotter than 120 °C a
#: servo is destroyed, not shut down.
FAULT_TEMPERATURE_RANGE_C: tuple[float, float] = (-20.0, 120.0)
#: Supply voltages fault injection accepts [V]: from a lost supply (0 V) to 25.5 V, the
#: largest Present Voltage (one byte of 0.1 V) and a 24 V supply wired by mistake; the
#: Min/Max Voltage Limits of a 12 V MX-106 (6–16 V) lie inside, so both alarms can be hit.
FAULT_VOLTAGE_RANGE_V: tuple[float, float] = (0.0, 25.5)
# Servo → joint summation matrix (6 × 7): joint torque = S @ servo torque.
_S = np.zeros((NQ, N_SERVOS))
_S[_SJ, np.arange(N_SERVOS)] = 1.0


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Everything that makes the simulated arm what it is. All fields have defaults.

    Attributes:
        seed: Seed of the true arm's deviations from the nominal model.
        physics_dt_s: Integration step [s].
        servo_period_s: Period of the servos' housekeeping (thermal, faults, voltage) [s].
        collision_period_s: Period of link-collision detection [s].
        model_error: Whether the true arm differs from the URDF (payload, masses, CoMs).
        payload_extra_kg: Mass at the tool beyond the URDF's; ``None`` draws 0.05–0.20 kg.
        mass_error_frac: Relative spread of link masses (uniform ±).
        com_error_m: Spread of link centres of mass (uniform ± per axis) [m].
        friction: Whether joints have friction.
        coulomb_nm: Nominal Coulomb friction per joint [N·m] (joint 2: both servos).
        static_over_coulomb: Static (breakaway) friction as a multiple of Coulomb.
        viscous_nm_s_rad: Viscous friction per joint [N·m·s/rad].
        stribeck_rad_s: Stribeck speed [rad/s].
        friction_spread: Relative spread of each joint's friction (uniform ±).
        stick_speed_rad_s: Below this speed a joint may stick [rad/s].
        armature_kg_m2: Reflected rotor inertia per joint [kg·m²] (gear ratio² × rotor).
        encoder_offset_max_counts: Largest encoder offset error drawn per joint [counts].
        torque_quantization: Whether Goal Torque is rounded to whole 4.5 mA units.
        gravity: Whether gravity acts.
        supply_voltage_v: Supply voltage at no load [V].
        supply_resistance_ohm: Source plus harness resistance [Ω].
        min_voltage_v: Min Voltage Limit (address 12) [V].
        max_voltage_v: Max Voltage Limit (address 13) [V].
        ambient_c: Air temperature in the tank [°C].
        heat_capacity_j_k: Heat capacity of an (MX-106, MX-28) servo [J/K].
        thermal_resistance_k_w: Servo-to-air thermal resistance (MX-106, MX-28) [K/W].
        overload_dwell_s: Time at the torque limit before an overload shutdown [s].
        overheat_hysteresis_c: The overheat bit clears this far below the limit [°C].
        shutdown_mask: Errors that drop Torque Limit to 0 (address 18).
        joint2_hardware_pair: Whether the J2 slave follows the master's output (dual mode).
        joint_stop_stiffness_nm_rad: Hard joint stops' stiffness [N·m/rad].
        joint_stop_damping_nm_s_rad: Hard joint stops' damping [N·m·s/rad].
        wall_stiffness_n_m: Tool-wall normal stiffness [N/m].
        wall_damping_n_s_m: Tool-wall normal damping [N·s/m].
        wall_friction: Tool-wall Coulomb coefficient.
        wall_tangential_stiffness_n_m: Stiffness of the stick spring along the wall [N/m].
        link_contact: Links push off the rail, pipes, robot body, walls and turret (a
            unilateral spring-damper); ``False``: collisions are only reported.
        link_stiffness_n_m: Link-obstacle contact stiffness [N/m].
        link_damping_n_s_m: Link-obstacle contact damping [N·s/m].
        magnet_force_n: Electromagnet pull at zero gap [N].
        magnet_decay_m: Gap over which the pull falls by e [m].
        magnet_range_m: Beyond this gap the pull is zero [m].
        mx28_full_pwm_error_rad: J6 position error that saturates the MX-28's P loop [rad].
        initial_q_rad: Joint angles at start [rad].
        initial_temperature_c: Servo temperatures at start; ``None`` = ambient [°C].
    """

    seed: int = 0
    physics_dt_s: float = 0.001
    servo_period_s: float = 0.01
    collision_period_s: float = 0.02
    model_error: bool = True
    payload_extra_kg: float | None = None
    mass_error_frac: float = 0.05
    com_error_m: float = 0.005
    friction: bool = True
    coulomb_nm: tuple[float, ...] = (0.20, 0.40, 0.20, 0.15, 0.15, 0.06)
    static_over_coulomb: float = 1.5
    viscous_nm_s_rad: tuple[float, ...] = (0.10, 0.20, 0.10, 0.08, 0.08, 0.03)
    stribeck_rad_s: float = 0.05
    friction_spread: float = 0.3
    stick_speed_rad_s: float = 2e-3
    armature_kg_m2: tuple[float, ...] = (0.012, 0.024, 0.012, 0.012, 0.012, 0.004)
    encoder_offset_max_counts: int = 2
    torque_quantization: bool = True
    gravity: bool = True
    supply_voltage_v: float = 12.0
    supply_resistance_ohm: float = 0.05
    min_voltage_v: float = 6.0
    max_voltage_v: float = 16.0
    ambient_c: float = DESIGN_AMBIENT_C
    heat_capacity_j_k: tuple[float, float] = (MX_106.heat_capacity_j_k, MX_28.heat_capacity_j_k)
    thermal_resistance_k_w: tuple[float, float] = (
        MX_106.thermal_resistance_k_w,
        MX_28.thermal_resistance_k_w,
    )
    overload_dwell_s: float = 1.0
    overheat_hysteresis_c: float = 2.0
    shutdown_mask: int = int(DEFAULT_SHUTDOWN_MASK)
    joint2_hardware_pair: bool = False
    joint_stop_stiffness_nm_rad: float = 400.0
    joint_stop_damping_nm_s_rad: float = 2.0
    wall_stiffness_n_m: float = 8.0e4
    wall_damping_n_s_m: float = 250.0
    wall_friction: float = 0.5
    wall_tangential_stiffness_n_m: float = 2.0e4
    link_contact: bool = True
    link_stiffness_n_m: float = 5.0e4
    link_damping_n_s_m: float = 200.0
    magnet_force_n: float = 80.0
    magnet_decay_m: float = 0.008
    magnet_range_m: float = 0.05
    mx28_full_pwm_error_rad: float = 64 * RAD_PER_COUNT
    initial_q_rad: tuple[float, ...] = PARK_Q_RAD
    initial_temperature_c: float | None = None

    def __post_init__(self) -> None:
        for name in ("coulomb_nm", "viscous_nm_s_rad", "armature_kg_m2", "initial_q_rad"):
            values = getattr(self, name)
            if len(values) != NQ or not all(math.isfinite(x) for x in values):
                raise ValueError(f"SimConfig.{name} needs {NQ} finite values, got {values!r}")
        positive = (
            "physics_dt_s",
            "servo_period_s",
            "collision_period_s",
            "overload_dwell_s",
            "link_stiffness_n_m",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"SimConfig.{name} must be positive")
        if self.servo_period_s < self.physics_dt_s:
            raise ValueError("SimConfig.servo_period_s must be at least physics_dt_s")

    def without_model_error(self) -> SimConfig:
        """The same simulator with the true arm equal to the URDF (no offsets, no payload)."""
        return replace(self, model_error=False, payload_extra_kg=0.0, encoder_offset_max_counts=0)


@dataclass(frozen=True, kw_only=True)
class TrueArm:
    """What the seed drew: how the simulated arm differs from the nominal URDF.

    Attributes:
        payload_extra_kg: Mass at the tool beyond the URDF's [kg].
        coulomb_nm: Coulomb friction per joint [N·m].
        static_nm: Static friction per joint [N·m].
        viscous_nm_s_rad: Viscous friction per joint [N·m·s/rad].
        encoder_offset_counts: Encoder reading minus truth, per joint [counts].
    """

    payload_extra_kg: float
    coulomb_nm: FloatArray
    static_nm: FloatArray
    viscous_nm_s_rad: FloatArray
    encoder_offset_counts: npt.NDArray[np.int64]


@dataclass(frozen=True, kw_only=True)
class CollisionEvent:
    """A link touching an obstacle.

    Attributes:
        t_s: Time the contact began [s].
        link: Link name (``link2`` … ``link5``, ``ee``).
        obstacle: Obstacle name (``rail``, a pipe's or wall's name, ``robot_body``, ``link1``).
        depth_m: Penetration of the link's capsule into the obstacle [m].
    """

    t_s: float
    link: str
    obstacle: str
    depth_m: float


@dataclass(frozen=True, kw_only=True)
class SimTruth:
    """The simulator's ground truth, for tests and benchmarks (a real arm has none).

    Attributes:
        t_s: Simulated time [s].
        q_rad: True joint angles [rad].
        dq_rad_s: True joint speeds [rad/s].
        p_tool_world_m: True tool point (magnet face) in the tank frame [m].
        R_world_tool: True tool orientation.
        servo_torque_nm: Torque each servo delivers [N·m].
        contact_wall: Wall the tool touches, or ``None``.
        contact_force_n: Normal force of the wall on the tool [N].
        magnet_force_n: Magnet pull toward the wall [N].
        collisions: Link collisions now.
    """

    t_s: float
    q_rad: FloatArray
    dq_rad_s: FloatArray
    p_tool_world_m: FloatArray
    R_world_tool: FloatArray
    servo_torque_nm: FloatArray
    contact_wall: str | None
    contact_force_n: float
    magnet_force_n: float
    collisions: tuple[CollisionEvent, ...] = field(default=())

    @property
    def latched(self) -> bool:
        """The magnet is pulling and the tool is on a wall."""
        return self.contact_wall is not None and self.magnet_force_n > 0.0


def _draw_true_arm(config: SimConfig) -> TrueArm:
    rng = np.random.default_rng(config.seed)
    spread = config.friction_spread if config.model_error else 0.0
    scale = rng.uniform(1.0 - spread, 1.0 + spread, NQ)
    on = 1.0 if config.friction else 0.0
    coulomb = on * np.asarray(config.coulomb_nm) * scale
    n = config.encoder_offset_max_counts if config.model_error else 0
    offsets = rng.integers(-n, n + 1, NQ)
    payload = (
        config.payload_extra_kg
        if config.payload_extra_kg is not None
        else float(rng.uniform(0.05, 0.20))
    )
    return TrueArm(
        payload_extra_kg=payload,
        coulomb_nm=coulomb,
        static_nm=coulomb * config.static_over_coulomb,
        viscous_nm_s_rad=on * np.asarray(config.viscous_nm_s_rad) * scale,
        encoder_offset_counts=offsets.astype(np.int64),
    )


def _build_true_model(nominal: ArmModel, config: SimConfig, truth: TrueArm) -> pin.Model:
    model = nominal.model.copy()
    rng = np.random.default_rng(config.seed + 7919)
    if config.model_error:
        for j in range(1, model.njoints):
            inertia = model.inertias[j]
            mass = inertia.mass * (
                1.0 + rng.uniform(-config.mass_error_frac, config.mass_error_frac)
            )
            lever = inertia.lever + rng.uniform(-config.com_error_m, config.com_error_m, 3)
            model.inertias[j] = pin.Inertia(mass, lever, inertia.inertia * mass / inertia.mass)
    if truth.payload_extra_kg > 0.0:
        # Extra payload lumped at the tool body's centre of mass, as a 3 cm sphere.
        last = model.njoints - 1
        lever = model.inertias[last].lever.copy()
        extra = pin.Inertia.FromSphere(truth.payload_extra_kg, 0.03)
        model.inertias[last] = model.inertias[last] + pin.SE3(np.eye(3), lever).act(extra)
    model.armature = np.asarray(config.armature_kg_m2, dtype=np.float64)
    if not config.gravity:
        model.gravity = pin.Motion.Zero()
    return model


_UNIT_AXES = {
    "JointModelRX": (1.0, 0.0, 0.0),
    "JointModelRY": (0.0, 1.0, 0.0),
    "JointModelRZ": (0.0, 0.0, 1.0),
}


def _pack_chain(model: pin.Model) -> FloatArray:
    """The model's serial chain packed for the compiled dynamics
    (:func:`hardware._sim_kernels.forward_dynamics`): per joint its placement in the
    parent, rotation axis, body inertia and armature, each field for all joints in one
    block (:data:`hardware._sim_kernels.CHAIN_R0` …), then gravity.

    Raises:
        ValueError: The model is not a chain of revolute joints, each on the previous.
    """
    n = model.nv
    stride = kernels.CHAIN_STRIDE
    rows = np.zeros((n, stride))  # one joint a row; the chain holds them field by field
    for i in range(1, model.njoints):
        joint = model.joints[i]
        kind = joint.shortname()
        if kind == "JointModelRevoluteUnaligned":
            axis = np.asarray(joint.extract().axis, dtype=np.float64)
        elif kind in _UNIT_AXES:
            axis = np.array(_UNIT_AXES[kind])
        else:
            raise ValueError(f"joint {i} is a {kind}; the compiled dynamics takes revolute joints")
        if model.parents[i] != i - 1 or joint.idx_v != i - 1:
            raise ValueError("the compiled dynamics takes a serial chain in joint order")
        placement = model.jointPlacements[i]
        inertia = model.inertias[i]
        I_c = inertia.inertia
        row = rows[i - 1]
        row[0:9] = placement.rotation.reshape(-1)
        row[9:12] = placement.translation
        row[12:15] = axis / np.linalg.norm(axis)
        row[15] = inertia.mass
        row[16:19] = inertia.lever
        row[19:25] = (I_c[0, 0], I_c[0, 1], I_c[1, 1], I_c[0, 2], I_c[1, 2], I_c[2, 2])
        row[25] = model.armature[i - 1]
    chain = np.zeros(n * stride + 3)
    starts = (
        kernels.CHAIN_R0,
        kernels.CHAIN_T0,
        kernels.CHAIN_AXIS,
        kernels.CHAIN_INERTIA,
        kernels.CHAIN_ARMATURE,
        stride,
    )
    for a, b in itertools.pairwise(starts):
        chain[a * n : b * n] = rows[:, a:b].reshape(-1)
    chain[n * stride :] = model.gravity.linear
    return chain


# Link capsules for collision checks (J2→J3, …, J6→tool), the same ones the avoidance
# layer of the controller uses: (name, radius [m]).
_LINKS: tuple[tuple[str, float], ...] = tuple((c.name, c.radius_m) for c in ARM_CAPSULES)
#: The tool capsule stops this short of the magnet face [m].
_EE_TRIM_M = ARM_CAPSULES[-1].end_trim_m
#: The turret's capsule radius (J1→J2), an obstacle for link5 and the tool [m]; like the
#: links', from the URDF's collision cylinders.
_TURRET_RADIUS_M = TURRET_CAPSULE.radius_m


_N_SAMPLES = 4
_SAMPLES = np.linspace(0.0, 1.0, _N_SAMPLES)[None, :, None]
_SAMPLES_FLAT = _SAMPLES.reshape(-1)
_SAMPLES_1 = 1.0 - _SAMPLES
_SAMPLE_LINK = np.repeat(np.arange(len(_LINKS)), _N_SAMPLES)
#: The joint each link capsule rides on (link2 = J2→J3 moves with J2; ee with J6).
_LINK_JOINT = tuple(c.start_joint for c in ARM_CAPSULES)
_LINK_JOINT_ARRAY = np.array(_LINK_JOINT, dtype=np.int64)
_EE_LINK = len(ARM_CAPSULES) - 1
_NOT_EE_SAMPLE = _SAMPLE_LINK != _EE_LINK
#: Contacts are linearised only while the last collision check (every
#: ``collision_period_s``) saw a link this close to something [m]: a link moving slower
#: than 1.5 m/s cannot close the rest before the next check.
_LINK_CONTACT_GATE_M = 0.045
#: Link contacts linearised per servo tick at most.
_MAX_LINK_CONTACTS = kernels.DYN_MAX_LINK_CONTACTS
#: A link pair this close (surface to surface) is linearised for contact [m]: more
#: than a link moves in one servo period.
_LINK_CONTACT_MARGIN_M = 0.015


class SimulatedArm:
    """The simulated arm. Implements :class:`hardware.backend.ArmBackend`.

    Args:
        clock: Time source; ``read``/``write`` integrate up to ``clock.now()``.
        tank: The compartment (walls, rail, pipes, robot body); ``None`` for free space.
        nominal: The nominal arm, mounted where it is in the tank; the true arm is
            derived from it. ``None`` loads the packaged URDF at the tank's default
            carriage position (or at the origin without a tank).
        config: Simulator parameters.
        carriage_m: Where the carriage stands on the rail [m] (the robot body's box;
            ``nominal`` must be mounted there); ``None``: the tank's default position.
    """

    def __init__(
        self,
        clock: Clock,
        *,
        tank: Tank | None = None,
        nominal: ArmModel | None = None,
        config: SimConfig | None = None,
        carriage_m: float | None = None,
    ) -> None:
        self.config = config or SimConfig()
        if nominal is None:
            base = tank.T_world_base(carriage_m) if tank is not None else pin.SE3.Identity()
            nominal = ArmModel.load(T_world_base=base)
        self.nominal = nominal
        self.tank = tank
        self.carriage_m = (
            None
            if tank is None
            else (tank.carriage.position_m if carriage_m is None else float(carriage_m))
        )
        self.true_arm = _draw_true_arm(self.config)
        self._offset6 = float(self.true_arm.encoder_offset_counts[5])
        self.model = _build_true_model(nominal, self.config, self.true_arm)
        self._data = self.model.createData()
        self._chain = _pack_chain(self.model)
        #: The simulator as it was before the compiled path: one Python call per
        #: physics step with pinocchio's ABA, the link broad phase in numpy. Kept for
        #: the test that both paths agree (tests/hardware/test_sim_dynamics.py).
        self._reference_path = False
        self._clock = clock
        self._dt = self.config.physics_dt_s
        self._steps_per_servo_tick = max(1, round(self.config.servo_period_s / self._dt))
        self._steps_per_collision = max(1, round(self.config.collision_period_s / self._dt))
        self._ee = nominal.ee_frame_id
        ee_frame = self.model.frames[self._ee]
        if ee_frame.parentJoint != self.model.njoints - 1:
            raise ValueError("the tool frame must ride on the last joint")
        #: The tool point in the last joint's frame [m].
        self._ee_t = np.array(ee_frame.placement.translation, dtype=np.float64)
        self._ee_R = np.array(ee_frame.placement.rotation, dtype=np.float64)
        self._lo = np.asarray(self.model.lowerPositionLimit, dtype=np.float64).copy()
        self._hi = np.asarray(self.model.upperPositionLimit, dtype=np.float64).copy()
        self._lo6, self._hi6 = float(self._lo[5]), float(self._hi[5])
        specs = [s.spec for s in SERVOS]
        self._stall12 = np.array([s.stall_torque_nm for s in specs])
        self._wnl12 = np.array([s.no_load_speed_rad_s for s in specs])
        self._vnom = np.array([s.nominal_voltage_v for s in specs])
        self._kt = np.array([s.torque_constant_nm_per_a for s in specs])
        self._r_wind = np.array([s.winding_resistance_ohm for s in specs])
        self._i_standby = np.array([s.standby_current_a for s in specs])
        self._goal_max = np.array([s.goal_torque_max_nm for s in specs])
        self._unit_nm = np.array([s.nm_per_torque_unit for s in specs])
        self._t_limit = np.array([s.temperature_limit_c for s in specs])
        heat_c, heat_r = self.config.heat_capacity_j_k, self.config.thermal_resistance_k_w
        self._heat_c = np.where(_MX106, heat_c[0], heat_c[1])
        self._heat_r = np.where(_MX106, heat_r[0], heat_r[1])
        truth = self.true_arm
        # What the physics steps read and write, in one packed array (see
        # hardware._sim_kernels.D_*); the attributes below are views of it.
        self._dyn = np.zeros(kernels.D_SIZE)
        dyn = self._dyn_view
        self._q, self._v = dyn(kernels.D_Q, NQ), dyn(kernels.D_V, NQ)
        self._tau_ext, self._tau_links = dyn(kernels.D_TAU_EXT, NQ), dyn(kernels.D_TAU_LINKS, NQ)
        self._tau_servo = dyn(kernels.D_TAU_SERVO, N_SERVOS)  # delivered per servo [N·m]
        self._anchor, self._contact_state = dyn(kernels.D_ANCHOR, 3), dyn(kernels.D_CONTACT, 3)
        self._contact_params = dyn(kernels.D_CONTACT_PARAMS, 8)
        # The tool kinematics linearised at the wall (set by the broad phase near one).
        self._lin_q0, self._lin_p0 = dyn(kernels.D_LIN_Q0, NQ), dyn(kernels.D_LIN_P0, 3)
        self._lin_y, self._lin_n = dyn(kernels.D_LIN_Y, 3), dyn(kernels.D_LIN_N, 3)
        self._lin_J = dyn(kernels.D_LIN_J, 3, NQ)
        self._lc_q0 = dyn(kernels.D_LC_Q0, NQ)
        self._lc_gap0 = dyn(kernels.D_LC_GAP0, _MAX_LINK_CONTACTS)
        self._lc_jn = dyn(kernels.D_LC_JN, _MAX_LINK_CONTACTS, NQ)
        self._link_contact_params = dyn(kernels.D_LINK_PARAMS, 2)
        self._scalars = dyn(kernels.D_SCALARS, kernels.N_SCALARS)
        self._servo_params = dyn(kernels.D_SERVO, kernels.N_SERVO_ROWS, N_SERVOS)
        self._joint_params = dyn(kernels.D_JOINT, kernels.N_JOINT_ROWS, NQ)
        self._static = dyn(kernels.D_STATIC, NQ)
        self._static[:] = truth.static_nm
        # A step that repeats a fixed point is not computed again (exact: see
        # kernels.run_steps); False computes every step (for the test and the benchmark).
        self._dyn[kernels.D_SKIP_REPEATS] = 1.0
        self._coulomb = truth.coulomb_nm
        self._viscous = truth.viscous_nm_s_rad
        self._stribeck_extra = truth.static_nm - truth.coulomb_nm
        self._inv_stribeck = 1.0 / self.config.stribeck_rad_s
        self._stick_speed = self.config.stick_speed_rad_s
        has_friction = bool(truth.static_nm.any() or truth.viscous_nm_s_rad.any())
        cfg = self.config
        self._servo_params[7] = _SJ
        J = self._joint_params
        J[0], J[1], J[2], J[3], J[4], J[5] = (
            self._lo,
            self._hi,
            self._coulomb,
            self._static,
            self._viscous,
            self._stribeck_extra,
        )
        self._scalars[2:] = (
            cfg.mx28_full_pwm_error_rad,
            self._inv_stribeck,
            self._stick_speed,
            cfg.joint_stop_stiffness_nm_rad,
            cfg.joint_stop_damping_nm_s_rad,
            1.0 if has_friction else 0.0,
        )
        self._tau = np.zeros(NQ)
        self._stuck = np.zeros(NQ, dtype=np.bool_)
        self._no_minv = np.zeros((NQ, NQ))
        C = np.zeros((kernels.N_CONST_ROWS, N_SERVOS))
        C[kernels.C_KT], C[kernels.C_I_STANDBY], C[kernels.C_R_WIND] = (
            self._kt,
            self._i_standby,
            self._r_wind,
        )
        C[kernels.C_HEAT_C], C[kernels.C_HEAT_R] = self._heat_c, self._heat_r
        C[kernels.C_STALL12], C[kernels.C_WNL12], C[kernels.C_VNOM] = (
            self._stall12,
            self._wnl12,
            self._vnom,
        )
        C[kernels.C_GOAL_MAX], C[kernels.C_T_LIMIT] = self._goal_max, self._t_limit
        C[kernels.C_MX106] = _MX106
        self._servo_const = C
        self._hk = np.zeros(kernels.N_H)
        self._hk[kernels.H_PERIOD] = self._steps_per_servo_tick * self._dt
        self._hk[kernels.H_R_SUPPLY] = cfg.supply_resistance_ohm
        self._hk[kernels.H_AMBIENT] = cfg.ambient_c
        self._hk[kernels.H_MIN_V], self._hk[kernels.H_MAX_V] = cfg.min_voltage_v, cfg.max_voltage_v
        self._hk[kernels.H_HYSTERESIS] = cfg.overheat_hysteresis_c
        self._hk[kernels.H_DWELL] = cfg.overload_dwell_s
        self._hk[kernels.H_MASK] = cfg.shutdown_mask
        self._hk[kernels.H_PAIR] = 1.0 if cfg.joint2_hardware_pair else 0.0
        self._hk[kernels.H_FULL_PWM] = cfg.mx28_full_pwm_error_rad
        self._wall_geometry()
        self._collision_pairs()
        self._link_contact_params[:] = (cfg.link_stiffness_n_m, cfg.link_damping_n_s_m)
        self._lc_n = 0
        self._lin_offset = 0.0
        self._tau_sum = np.zeros(NQ)
        self._contact_params[:] = np.array(
            [
                cfg.wall_stiffness_n_m,
                cfg.wall_damping_n_s_m,
                cfg.wall_friction,
                cfg.wall_tangential_stiffness_n_m,
                cfg.magnet_force_n,
                cfg.magnet_decay_m,
                cfg.magnet_range_m,
                0.0,
            ]
        )
        self._opened = False
        self._ever_opened = False
        self.reset()

    # --- lifecycle -------------------------------------------------------------------------

    def reset(self, q_rad: npt.ArrayLike | None = None) -> None:
        """Put the arm at rest at ``q_rad`` (default ``config.initial_q_rad``), servos cold."""
        cfg = self.config
        q = np.array(cfg.initial_q_rad if q_rad is None else q_rad, dtype=np.float64)
        if q.shape != (NQ,) or not np.all(np.isfinite(q)):
            raise ValueError(f"reset needs {NQ} finite joint angles")
        self._q[:] = q
        self._v[:] = 0.0
        self._t = self._clock.now()
        self._step_count = 0
        self._torque_enabled = False
        self._magnet_on = False
        self._goal_servo = np.zeros(N_SERVOS)  # requested output torque per servo [N·m]
        self._q6_goal = float(q[5])  # J6 goal, true-angle frame [rad]
        self._tau_servo[:] = 0.0
        self._tau_ext[:] = 0.0
        t0 = cfg.ambient_c if cfg.initial_temperature_c is None else cfg.initial_temperature_c
        self._temp_c = np.full(N_SERVOS, t0)
        self._limit = np.ones(N_SERVOS)  # Torque Limit as a fraction of Max Torque
        self._errors = np.zeros(N_SERVOS, dtype=np.int64)
        self._sat_time_s = np.zeros(N_SERVOS)
        self._voltage_v = cfg.supply_voltage_v
        self._read_volts = math.nan
        self._read_voltage = _frozen_copy(np.full(N_SERVOS, math.nan))
        self._supply_v = cfg.supply_voltage_v
        self._near_wall = False
        self._candidate_wall = -1
        self._anchor[:] = 0.0
        self._contact_state[:] = 0.0  # anchor valid, normal force [N], magnet pull [N]
        self._collisions: dict[tuple[str, str], CollisionEvent] = {}
        self.collision_log: list[CollisionEvent] = []
        self._lc_n = 0
        self._tau_links[:] = 0.0
        self._nearest_m = 0.0  # unknown until the first check: linearise
        self._refresh_servos()
        self._housekeeping()
        self._check_collisions()

    def open(self) -> None:
        """Power the simulated bus: the first open starts the physics clock (the arm was
        resting at its initial pose until then, as a parked arm rests on its support)."""
        if not self._ever_opened:
            self._t = self._clock.now()
            self._ever_opened = True
        self._opened = True
        self.advance_to(self._clock.now())

    def close(self) -> None:
        if self._opened:
            self.disable_torque()
        self._opened = False

    def __enter__(self) -> SimulatedArm:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _require_open(self) -> None:
        if not self._opened:
            raise BackendStateError("the simulated arm is not open; call open() first")

    def enable_torque(self) -> None:
        self._require_open()
        self.advance_to(self._clock.now())
        self._goal_servo[:] = 0.0
        self._q6_goal = float(self._q[5])  # the MX-28 holds where it is
        self._torque_enabled = True
        self._refresh_servos()

    def disable_torque(self) -> None:
        self._require_open()
        self.advance_to(self._clock.now())
        self._goal_servo[:] = 0.0
        self._torque_enabled = False
        self._refresh_servos()

    # --- the backend contract --------------------------------------------------------------

    def read(self) -> JointReading:
        self._require_open()
        self.advance_to(self._clock.now())
        out = np.empty(kernels.READ_SIZE)  # fresh each read: the reading's arrays view it
        kernels.quantised_reading(
            self._q,
            self._v,
            self.true_arm.encoder_offset_counts,
            self._tau_servo,
            self._goal_max,
            self._temp_c,
            self._limit,
            RAD_PER_COUNT,
            RAD_S_PER_SPEED_UNIT,
            float(MAGNITUDE_MAX),
            out,
        )
        out.flags.writeable = False  # and so are its views
        volts = round(self._voltage_v, 1)
        if volts != self._read_volts:  # a frozen array is shared until the voltage moves
            self._read_volts = volts
            self._read_voltage = _frozen_copy(np.full(N_SERVOS, volts))
        return _fresh_reading(
            t_s=self._t,
            q_rad=out[kernels.READ_Q : kernels.READ_DQ],
            dq_rad_s=out[kernels.READ_DQ : kernels.READ_LOAD],
            load=out[kernels.READ_LOAD : kernels.READ_TEMP],
            temperature_c=out[kernels.READ_TEMP : kernels.READ_LIMIT],
            voltage_v=self._read_voltage,
            errors=_frozen_copy(self._errors.copy()),
            torque_limit=out[kernels.READ_LIMIT : kernels.READ_SIZE],
            torque_enabled=self._torque_enabled,
            magnet_on=self._magnet_on,
        )

    def write(self, command: JointCommand) -> JointCommand:
        self._require_open()
        if not self._torque_enabled:
            raise BackendStateError("torque is disabled; call enable_torque() before write()")
        self.advance_to(self._clock.now())
        kernels.servo_goals(
            command.torque_nm,
            command.joint2_master_share,
            self._unit_nm,
            self.config.torque_quantization,
            float(MAGNITUDE_MAX),
            _SJ,
            self._goal_servo,
        )
        # The servo drives its encoder reading to the goal; the truth is offset from it.
        goal_counts = round(min(max(command.q6_goal_rad, self._lo6), self._hi6) / RAD_PER_COUNT)
        self._q6_goal = (goal_counts - self._offset6) * RAD_PER_COUNT
        self._refresh_servos()
        sent = _S[:N_TORQUE_JOINTS] @ self._goal_servo
        sent.flags.writeable = False
        # What was sent, from a command already checked: valid by construction (the
        # checked constructor's copies cost as much as the rest of write()).
        reply = object.__new__(JointCommand)
        reply.__dict__.update(
            torque_nm=sent,
            q6_goal_rad=goal_counts * RAD_PER_COUNT,
            joint2_master_share=command.joint2_master_share,
        )
        return reply

    def set_magnet(self, on: bool) -> None:
        self._require_open()
        self.advance_to(self._clock.now())
        self._magnet_on = bool(on)
        self._contact_params[7] = 1.0 if self._magnet_on else 0.0

    def restore_torque_limit(self, servo: int | None = None) -> None:
        """Rewrite Torque Limit (one servo by bus index 0–6, or all).

        As on the real servo: an overload is cleared by the rewrite; an overheat that
        is still present shuts the servo down again at once.
        """
        self._require_open()
        self.advance_to(self._clock.now())
        servos = range(N_SERVOS) if servo is None else [servo]
        for i in servos:
            if not 0 <= i < N_SERVOS:
                raise ValueError(f"servo index {i} outside 0..{N_SERVOS - 1}")
            self._errors[i] &= ~int(ServoError.OVERLOAD)
            self._sat_time_s[i] = 0.0
            self._limit[i] = 1.0
        self._faults()

    # --- fault injection and ground truth (simulator only) --------------------------------

    def set_supply_voltage(self, voltage_v: float) -> None:
        """Change the supply voltage at no load [V] (fault injection).

        Raises:
            ValueError: ``voltage_v`` is not a finite number in
                :data:`FAULT_VOLTAGE_RANGE_V`.
        """
        volts = _fault_value("voltage_v", voltage_v, FAULT_VOLTAGE_RANGE_V, "V")
        self.advance_to(self._clock.now())
        self._supply_v = volts

    def set_temperature(self, servo: int, temperature_c: float) -> None:
        """Force one servo's temperature [°C] (fault injection: a hot servo).

        Raises:
            ValueError: ``servo`` is not a bus index 0–6, or ``temperature_c`` is not a
                finite number in :data:`FAULT_TEMPERATURE_RANGE_C`.
        """
        i = _servo_index(servo)
        celsius = _fault_value("temperature_c", temperature_c, FAULT_TEMPERATURE_RANGE_C, "°C")
        self.advance_to(self._clock.now())
        self._temp_c[i] = celsius
        self._faults()

    def force_overload(self, servo: int) -> None:
        """Trip an overload shutdown on one servo now (fault injection).

        Raises:
            ValueError: ``servo`` is not a bus index 0–6.
        """
        i = _servo_index(servo)
        self.advance_to(self._clock.now())
        self._sat_time_s[i] = self.config.overload_dwell_s
        self._errors[i] |= int(ServoError.OVERLOAD)
        if self.config.shutdown_mask & ServoError.OVERLOAD:
            self._limit[i] = 0.0
        self._refresh_servos()

    @property
    def collisions(self) -> tuple[CollisionEvent, ...]:
        """Link collisions at the last check (every ``collision_period_s``)."""
        return tuple(self._collisions.values())

    def truth(self) -> SimTruth:
        """Ground truth now (after integrating up to the clock)."""
        self.advance_to(self._clock.now())
        oM = self._tool_placement()
        return SimTruth(
            t_s=self._t,
            q_rad=self._q.copy(),
            dq_rad_s=self._v.copy(),
            p_tool_world_m=oM.translation.copy(),
            R_world_tool=oM.rotation.copy(),
            servo_torque_nm=self._tau_servo.copy(),
            contact_wall=None
            if self._contact_wall is None
            else self._wall_names[self._contact_wall],
            contact_force_n=float(self._contact_state[1]),
            magnet_force_n=float(self._contact_state[2]),
            collisions=self.collisions,
        )

    def energy_j(self) -> tuple[float, float]:
        """(kinetic, potential) energy of the true arm now [J], armature included."""
        self.advance_to(self._clock.now())
        M = pin.crba(self.model, self._data, self._q)
        M = np.triu(M) + np.triu(M, 1).T
        kinetic = 0.5 * float(self._v @ M @ self._v)
        potential = float(pin.computePotentialEnergy(self.model, self._data, self._q))
        return kinetic, potential

    def gravity_torque(self, q_rad: npt.ArrayLike | None = None) -> FloatArray:
        """The true arm's gravity torque at ``q_rad`` (default: now) [N·m]."""
        q = self._q if q_rad is None else np.asarray(q_rad, dtype=np.float64)
        return np.asarray(pin.computeGeneralizedGravity(self.model, self._data, q)).copy()

    # --- integration -----------------------------------------------------------------------

    def advance_to(self, t_s: float) -> None:
        """Integrate the physics in whole steps up to ``t_s`` (never backwards)."""
        n = int((t_s - self._t) / self._dt + 1e-9)
        if self._reference_path:
            for _ in range(n):
                self._physics_step()
                if self._lc_n:  # in contact: linearised again after every step
                    self._link_broad_phase()
                self._t += self._dt
                self._step_count += 1
                if self._step_count % self._steps_per_servo_tick == 0:
                    self._housekeeping()
                if self._step_count % self._steps_per_collision == 0:
                    self._check_collisions()
            return
        per_tick, per_check = self._steps_per_servo_tick, self._steps_per_collision
        while n > 0:
            # All steps up to the next servo tick (or collision check) in one compiled
            # call: nothing outside the kernel changes in between.
            count = self._step_count
            k = min(n, per_tick - count % per_tick, per_check - count % per_check)
            self._run_steps(k)
            for _ in range(k):
                self._t += self._dt  # one addition per step, as the step-wise path
            self._step_count = count + k
            n -= k
            if self._step_count % per_tick == 0:
                self._housekeeping()
            if self._step_count % per_check == 0:
                self._check_collisions()

    def _dyn_view(self, start: int, *shape: int) -> FloatArray:
        """A view of the packed state ``self._dyn`` from ``start``, of ``shape``."""
        return self._dyn[start : start + math.prod(shape)].reshape(shape)

    def _refresh_servos(self) -> None:
        """Recompute what stays constant between physics steps (voltage-dependent stall
        torque and back-EMF, register caps, the goal) into the kernels' packed arrays."""
        kernels.pack_servo(
            self._servo_params,
            self._servo_const,
            self._goal_servo,
            self._limit,
            self._voltage_v,
            self._torque_enabled,
            self.config.joint2_hardware_pair,
        )
        self._scalars[0] = 1.0 if self._torque_enabled else 0.0
        self._scalars[1] = self._q6_goal

    def _run_steps(self, n_steps: int) -> None:
        """``n_steps`` physics steps in one compiled call (:func:`kernels.run_steps`)."""
        self._lc_n = kernels.run_steps(
            n_steps,
            self._dt,
            self._near_wall,
            self._lin_offset,
            self._lc_n,
            self._dyn,
            self._chain,
            self._broad_args,
        )

    def _physics_step(self) -> None:
        q, v = self._q, self._v
        if self._near_wall:
            kernels.wall_contact(
                q,
                v,
                self._lin_q0,
                self._lin_p0,
                self._lin_J,
                self._lin_y,
                self._lin_n,
                self._lin_offset,
                self._anchor,
                self._contact_state,
                self._contact_params,
                self._tau_ext,
            )
        tau_ext = self._tau_ext
        if self._lc_n:
            kernels.link_contacts(
                q,
                v,
                self._lc_q0,
                self._lc_jn,
                self._lc_gap0,
                self._lc_n,
                self._link_contact_params,
                self._tau_links,
            )
            np.add(self._tau_ext, self._tau_links, out=self._tau_sum)
            tau_ext = self._tau_sum
        n_stuck = kernels.prepare_step(
            q,
            v,
            tau_ext,
            self._servo_params,
            self._joint_params,
            self._scalars,
            self._tau_servo,
            self._tau,
            self._stuck,
        )
        a = pin.aba(self.model, self._data, q, v, self._tau)
        Minv = pin.computeMinverse(self.model, self._data, q) if n_stuck else self._no_minv
        kernels.finish_step(q, v, a, Minv, self._stuck, self._static, n_stuck, self._dt)

    # --- servos: thermal, faults, supply ------------------------------------------------------

    def _housekeeping(self) -> None:
        h = self._hk
        h[kernels.H_SUPPLY_V] = self._supply_v
        h[kernels.H_ENABLED] = 1.0 if self._torque_enabled else 0.0
        h[kernels.H_Q6_GOAL] = self._q6_goal
        self._voltage_v = kernels.servo_tick(
            self._servo_params,
            self._servo_const,
            self._temp_c,
            self._limit,
            self._sat_time_s,
            self._errors,
            self._tau_servo,
            self._goal_servo,
            self._q,
            self._v,
            _SJ,
            h,
        )
        self._broad_phase()
        if self.config.link_contact and self._nearest_m < _LINK_CONTACT_GATE_M:
            self._link_broad_phase()
        else:
            self._lc_n = 0

    def _faults(self) -> None:
        """Re-evaluate error bits and shutdowns now, without letting time pass."""
        period = self._hk[kernels.H_PERIOD]
        self._hk[kernels.H_PERIOD] = 0.0
        try:
            self._housekeeping()
        finally:
            self._hk[kernels.H_PERIOD] = period

    # --- walls, contact, magnet ---------------------------------------------------------------

    def _wall_geometry(self) -> None:
        walls = self.tank.walls if self.tank is not None else ()
        self._wall_names = [w.name for w in walls]
        self._w_origin = np.array([w.rect.origin_m for w in walls]).reshape(-1, 3)
        self._w_u = np.array([w.rect.u_axis for w in walls]).reshape(-1, 3)
        self._w_v = np.array([w.rect.v_axis for w in walls]).reshape(-1, 3)
        self._w_n = np.array([w.rect.normal for w in walls]).reshape(-1, 3)
        self._w_size = np.array([[w.rect.size_u_m, w.rect.size_v_m] for w in walls]).reshape(-1, 2)
        self._walls = walls
        self._w_offset = np.einsum("ij,ij->i", self._w_origin, self._w_n)
        # Rows (n, u, v) per wall: frames @ p − b = (inward distance, u, v).
        self._w_frames = np.stack([self._w_n, self._w_u, self._w_v], axis=1)
        self._w_b = np.einsum("wij,wj->wi", self._w_frames, self._w_origin)
        # Openings for the compiled broad phase: wall index, (u_min, u_max, v_min, v_max).
        holes = [(i, o) for i, w in enumerate(walls) for o in w.openings]
        self._op_wall = np.array([i for i, _ in holes], dtype=np.int64)
        self._op_box = np.array(
            [(o.u_min_m, o.u_max_m, o.v_min_m, o.v_max_m) for _, o in holes]
        ).reshape(-1, 4)

    def _tool_placement(self) -> pin.SE3:
        pin.forwardKinematics(self.model, self._data, self._q)
        return pin.updateFramePlacement(self.model, self._data, self._ee)

    def _wall_under(self, p: FloatArray) -> tuple[int, float] | None:
        """The wall whose face ``p`` is over (inside its rectangle, not in an opening) and its
        signed distance along the inward normal; the nearest such wall."""
        if not self._walls:
            return None
        d, u, v = (self._w_frames @ p - self._w_b).T
        over = (u >= 0.0) & (v >= 0.0) & (u <= self._w_size[:, 0]) & (v <= self._w_size[:, 1])
        if not over.any():
            return None
        nearest = int(np.argmin(np.where(over, d, np.inf)))
        if self._walls[nearest].contains(float(u[nearest]), float(v[nearest])):
            return nearest, float(d[nearest])
        for i in np.flatnonzero(over)[np.argsort(d[over])]:
            if self._walls[i].contains(float(u[i]), float(v[i])):  # openings
                return int(i), float(d[i])
        return None

    def _broad_phase(self) -> None:
        """Once per servo period: which wall the tool is over, if it is near one, and the
        tool kinematics linearised there for the physics steps.

        The tool cannot cross 3 cm or pass from one wall's face to another's in one
        servo period, so the physics steps only look at that wall.
        """
        if self._reference_path:
            self._broad_phase_reference()
            return
        i = kernels.tool_broad_phase(
            self._q,
            self._chain,
            self._ee_R,
            self._ee_t,
            self._w_frames,
            self._w_b,
            self._w_size,
            self._op_wall,
            self._op_box,
            WALL_EXTENT_TOL_M,
            self.config.magnet_range_m + 0.03,
            self._lin_p0,
            self._lin_J,
            self._lin_y,
        )
        if i >= 0:
            if i != self._candidate_wall:
                self._contact_state[0] = 0.0  # a new wall: a new stick point
            self._candidate_wall = i
            self._lin_q0[:] = self._q
            self._lin_n[:] = self._w_n[i]
            self._lin_offset = float(self._w_offset[i])
            self._contact_params[7] = 1.0 if self._magnet_on else 0.0
        else:
            self._candidate_wall = -1
            self._contact_state[:] = 0.0
        self._tau_ext[:] = 0.0
        self._near_wall = i >= 0

    def _broad_phase_reference(self) -> None:
        """:meth:`_broad_phase` in numpy and pinocchio (the reference path)."""
        pin.forwardKinematics(self.model, self._data, self._q)
        oM = pin.updateFramePlacement(self.model, self._data, self._ee)
        hit = self._wall_under(oM.translation) if self._walls else None
        near = hit is not None and hit[1] < self.config.magnet_range_m + 0.03
        if near and hit is not None:
            i = hit[0]
            pin.computeJointJacobians(self.model, self._data, self._q)
            if i != self._candidate_wall:
                self._contact_state[0] = 0.0  # a new wall: a new stick point
            self._candidate_wall = i
            self._lin_q0[:] = self._q
            self._lin_p0[:] = oM.translation
            self._lin_J[:] = pin.getFrameJacobian(
                self.model, self._data, self._ee, pin.LOCAL_WORLD_ALIGNED
            )[:3]
            self._lin_y[:] = oM.rotation[:, 1]
            self._lin_n[:] = self._w_n[i]
            self._lin_offset = float(self._w_offset[i])
            self._contact_params[7] = 1.0 if self._magnet_on else 0.0
            self._tau_ext[:] = 0.0
        else:
            self._candidate_wall = -1
            self._contact_state[:] = 0.0
            self._tau_ext[:] = 0.0
        self._near_wall = near

    @property
    def _contact_wall(self) -> int | None:
        in_contact = self._near_wall and self._contact_state[1] > 0.0
        return self._candidate_wall if in_contact else None

    # --- link collisions ------------------------------------------------------------------------

    def _link_segments(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        pin.forwardKinematics(self.model, self._data, self._q)
        oMee = pin.updateFramePlacement(self.model, self._data, self._ee)
        oMi = self._data.oMi
        joints = np.array([oMi[j].translation for j in range(2, 7)])  # J2..J6 origins
        a = joints.copy()
        b = np.empty_like(a)
        b[:4] = joints[1:]
        # The tool body ends short of the magnet face, which touches walls by design.
        axis = oMee.translation - joints[4]
        length = math.sqrt(float(axis @ axis))
        b[4] = joints[4] + axis * max(length - _EE_TRIM_M, 0.0) / max(length, 1e-9)
        return a, b, self._link_radius

    def _collision_pairs(self) -> None:
        """Precompute the capsule pairs of table C.1 (rail, pipes; the turret vs link5/ee)."""
        names = [link[0] for link in _LINKS]
        caps = self.tank.obstacle_capsules() if self.tank is not None else ()
        link_idx, q0, q1, radii, labels, turret = [], [], [], [], [], []
        for k, name in enumerate(names):
            for cap in caps:
                link_idx.append(k)
                q0.append(cap.start_m)
                q1.append(cap.end_m)
                radii.append(_LINKS[k][1] + cap.radius_m)
                labels.append((name, cap.name))
                turret.append(False)
            if name in TURRET_CAPSULE.hit_by:
                link_idx.append(k)
                q0.append(np.zeros(3))
                q1.append(np.zeros(3))
                radii.append(_LINKS[k][1] + _TURRET_RADIUS_M)
                labels.append((name, "link1"))
                turret.append(True)
        self._pair_link = np.array(link_idx, dtype=np.intp)
        self._pair_q0 = np.array(q0).reshape(-1, 3)
        self._pair_q1 = np.array(q1).reshape(-1, 3)
        self._pair_radius = np.array(radii)
        self._pair_labels = labels
        self._pair_dist = np.zeros(len(labels))
        self._pair_s = np.zeros(len(labels))
        self._pair_t = np.zeros(len(labels))
        self._pair_turret = np.flatnonzero(turret)
        self._pair_is_turret = np.array(turret, dtype=np.bool_)
        self._pair_depth = np.zeros(len(labels))
        self._wall_depth = np.zeros((len(names), len(self._wall_names)))
        self._body_depth = np.zeros(len(names))
        # The compiled check's hits by flat index: pairs, links × walls, links (the body).
        self._hit_labels = (
            list(labels)
            + [(name, wall) for name in names for wall in self._wall_names]
            + [(name, "robot_body") for name in names]
        )
        self._hit_index = np.zeros(len(self._hit_labels), dtype=np.int64)
        self._hit_depth = np.zeros(len(self._hit_labels))
        self._pair_turret_set = frozenset(int(i) for i in self._pair_turret)
        self._link_names = names
        self._link_radius = np.array([link[1] for link in _LINKS])
        if self.tank is not None:
            body = self.tank.robot_body(self.carriage_m)
            self._body_center, self._body_half = body.center_m, body.half_extents_m
        else:  # no obstacle, no link contact: placeholders of the kernels' types
            self._body_center, self._body_half = np.zeros(3), np.zeros(3)
        self._broad_args = self._pack_broad_args()

    def mount_at(self, carriage_m: float) -> None:
        """Move the arm's base (and the robot body) to ``carriage_m`` [m] along the rail,
        the joints as they are: what the simulated carriage does once it stands. The
        carriage drive calls it (:class:`hardware.carriage.SimCarriageDrive`).

        Raises:
            InvalidTargetError: The position is not finite or off the travel.
            ValueError: The simulator has no tank.
        """
        if self.tank is None:
            raise ValueError("a simulator without a tank has no carriage")
        T_new = self.tank.T_world_base(carriage_m)
        delta = T_new * self.nominal.T_world_base.inverse()
        self.nominal = self.nominal.with_base(T_new)
        self.model.jointPlacements[1] = delta * self.model.jointPlacements[1]
        for frame in self.model.frames:
            if frame.parentJoint == 0 and frame.name != "universe":
                frame.placement = delta * frame.placement
        self._data = self.model.createData()
        self._chain = _pack_chain(self.model)
        self.carriage_m = float(carriage_m)
        self._collision_pairs()
        self._lc_n = 0
        self._nearest_m = 0.0  # re-check the links against the moved obstacles
        self._check_collisions()

    def _link_broad_phase(self) -> None:
        """Once per servo period: the link-obstacle pairs closer than a margin, each
        linearised for the physics steps as a clearance ``gap0`` along its normal and
        the normal row ``nᵀ J_p`` of the contact point's Jacobian (relative to the
        turret for the turret pairs). The link capsules and pairs are table C.1's, the
        same as the collision report. Compiled: :func:`kernels.link_broad_phase`."""
        if self._reference_path:
            self._link_broad_phase_reference()
            return
        self._lc_n = 0
        if self.tank is None:
            return
        self._lc_n = kernels.relinearise_links(
            self._q, self._chain, self._broad_args, self._lc_q0, self._lc_jn, self._lc_gap0
        )

    def _pack_broad_args(self) -> tuple[Any, ...]:
        """The link broad phase's inputs besides the joint angles and the chain, as
        :func:`kernels.link_broad_phase` takes them: packed once by
        :meth:`_collision_pairs` (its obstacles follow the carriage), not per call."""
        return (
            self._ee_t,
            _EE_TRIM_M,
            self._link_radius,
            _LINK_JOINT_ARRAY,
            self._pair_link,
            self._pair_q0,
            self._pair_q1,
            self._pair_radius,
            self._pair_is_turret,
            self._w_n,
            self._w_offset,
            self._w_frames,
            self._w_b,
            self._w_size,
            self._op_wall,
            self._op_box,
            self._body_center,
            self._body_half,
            _SAMPLES_FLAT,
            _LINK_CONTACT_MARGIN_M,
            WALL_EXTENT_TOL_M,
        )

    def _link_broad_phase_reference(self) -> None:
        """:meth:`_link_broad_phase` in numpy and pinocchio (the reference path)."""
        self._lc_n = 0
        if self.tank is None:
            return
        a, b, r = self._link_segments()  # also runs the forward kinematics at q
        contacts: list[tuple[int, FloatArray, FloatArray, float, int]] = []
        # Capsule obstacles (rail, posts, pipes) and the turret: exact closest points.
        q0, q1 = self._pair_q0.copy(), self._pair_q1.copy()
        q0[self._pair_turret] = self._data.oMi[1].translation
        q1[self._pair_turret] = self._data.oMi[2].translation
        dist = self._pair_dist
        sp, tq = self._pair_s, self._pair_t
        kernels.segment_closest(a[self._pair_link], b[self._pair_link], q0, q1, dist, sp, tq)
        for pair in np.flatnonzero(dist < self._pair_radius + _LINK_CONTACT_MARGIN_M):
            k = int(self._pair_link[pair])
            c_link = a[k] + sp[pair] * (b[k] - a[k])
            normal = c_link - (q0[pair] + tq[pair] * (q1[pair] - q0[pair]))
            length = math.sqrt(float(normal @ normal))
            if length < 1e-9:
                continue  # axes cross: no defined direction this tick
            other = 1 if pair in self._pair_turret_set else -1
            gap = float(dist[pair] - self._pair_radius[pair])
            contacts.append((k, c_link, normal / length, gap, other))
        # Walls (solid parts only) and the robot body: sample points along each link.
        pts = (a[:, None, :] * _SAMPLES_1 + b[:, None, :] * _SAMPLES).reshape(-1, 3)
        r_pts = r[_SAMPLE_LINK]
        if self._walls:
            dw = np.einsum("ij,kj->ik", pts, self._w_n) - self._w_offset
            close = np.nonzero(dw < r_pts[:, None] + _LINK_CONTACT_MARGIN_M)
            for idx, w in zip(*close, strict=True):
                if _SAMPLE_LINK[idx] == _EE_LINK:
                    continue  # the tool on a wall is the tool-wall contact's (friction, magnet)
                uvw = self._w_frames[w] @ pts[idx] - self._w_b[w]
                if self._walls[w].contains(float(uvw[1]), float(uvw[2])):
                    gap = float(dw[idx, w] - r_pts[idx])
                    contacts.append((int(_SAMPLE_LINK[idx]), pts[idx], self._w_n[w], gap, -1))
        rel = pts - self._body_center
        gap_box = np.abs(rel) - self._body_half
        outside = np.linalg.norm(np.maximum(gap_box, 0.0), axis=1) + np.minimum(
            gap_box.max(axis=1), 0.0
        )
        for idx in np.flatnonzero(outside < r_pts + _LINK_CONTACT_MARGIN_M):
            if _SAMPLE_LINK[idx] == 0 and idx % _N_SAMPLES == 0:
                continue  # the shoulder sits on the body by design
            if outside[idx] > 0.0:
                closest = self._body_center + np.clip(rel[idx], -self._body_half, self._body_half)
                normal = (pts[idx] - closest) / max(float(outside[idx]), 1e-12)
            else:  # inside: out through the nearest face
                axis = int(np.argmax(gap_box[idx]))
                normal = np.zeros(3)
                normal[axis] = 1.0 if rel[idx, axis] >= 0.0 else -1.0
            contacts.append(
                (int(_SAMPLE_LINK[idx]), pts[idx], normal, float(outside[idx] - r_pts[idx]), -1)
            )
        if not contacts:
            return
        contacts.sort(key=lambda c: c[3])
        contacts = contacts[:_MAX_LINK_CONTACTS]
        pin.computeJointJacobians(self.model, self._data, self._q)
        jacobians: dict[int, FloatArray] = {}
        for i, (link, point, normal, gap, other) in enumerate(contacts):
            row = self._normal_row(_LINK_JOINT[link], point, normal, jacobians)
            if other > 0:  # the turret moves too: the relative velocity counts
                row = row - self._normal_row(other, point, normal, jacobians)
            self._lc_jn[i] = row
            self._lc_gap0[i] = gap
        self._lc_q0[:] = self._q
        self._lc_n = len(contacts)

    def _normal_row(
        self, joint: int, point: FloatArray, normal: FloatArray, cache: dict[int, FloatArray]
    ) -> FloatArray:
        """``nᵀ J_p``: the normal velocity of a point rigidly moving with ``joint`` per
        joint rate (``computeJointJacobians`` already done at the current q).

        With the joint's world-aligned Jacobian ``[v; ω]``, the point moves at
        ``v + ω × r`` (``r`` from the joint origin), so ``nᵀ J_p = nᵀ J_v + (r × n)ᵀ J_ω``.
        """
        J = cache.get(joint)
        if J is None:
            J = np.asarray(
                pin.getJointJacobian(self.model, self._data, joint, pin.LOCAL_WORLD_ALIGNED)
            )
            cache[joint] = J
        r = point - self._data.oMi[joint].translation
        r_x_n = np.array(
            [
                r[1] * normal[2] - r[2] * normal[1],
                r[2] * normal[0] - r[0] * normal[2],
                r[0] * normal[1] - r[1] * normal[0],
            ]
        )  # np.cross costs 40 µs here
        return np.asarray(normal @ J[:3] + r_x_n @ J[3:])

    def _check_collisions(self) -> None:
        if self._reference_path:
            self._check_collisions_reference()
            return
        if self.tank is None:
            return
        nearest, hits = kernels.collision_depths(
            self._q,
            self._chain,
            self._ee_t,
            _EE_TRIM_M,
            self._link_radius,
            self._pair_link,
            self._pair_q0,
            self._pair_q1,
            self._pair_radius,
            self._pair_is_turret,
            self._w_n,
            self._w_offset,
            self._w_origin,
            self._w_u,
            self._w_v,
            self._w_size,
            self._body_center,
            self._body_half,
            _SAMPLES.reshape(-1),
            self._pair_depth,
            self._wall_depth,
            self._body_depth,
            self._hit_index,
            self._hit_depth,
        )
        # Clearance of the nearest pair, for gating the contact linearisation.
        self._nearest_m = nearest
        if not hits and not self._collisions:
            return
        labels = self._hit_labels
        found = {
            labels[k]: depth
            for k, depth in zip(
                self._hit_index[:hits].tolist(), self._hit_depth[:hits].tolist(), strict=True
            )
        }
        self._record_collisions(found)

    def _check_collisions_reference(self) -> None:
        """:meth:`_check_collisions` in numpy (the reference path)."""
        if self.tank is None:
            return
        a, b, r = self._link_segments()
        found: dict[tuple[str, str], float] = {}
        q0, q1 = self._pair_q0.copy(), self._pair_q1.copy()
        q0[self._pair_turret] = self._data.oMi[1].translation
        q1[self._pair_turret] = self._data.oMi[2].translation
        dist = self._pair_dist
        kernels.segment_distances(a[self._pair_link], b[self._pair_link], q0, q1, dist)
        nearest = float((dist - self._pair_radius).min()) if dist.size else math.inf
        for k in np.flatnonzero(dist < self._pair_radius):
            found[self._pair_labels[k]] = float(self._pair_radius[k] - dist[k])
        # Walls and the robot body: points along each link against planes and a box.
        pts = (a[:, None, :] * _SAMPLES_1 + b[:, None, :] * _SAMPLES).reshape(-1, 3)
        link_of = _SAMPLE_LINK
        r_pts = r[link_of]
        if self._walls:
            # Inward distance to each wall plane; only points over the wall count.
            d = np.einsum("ij,kj->ik", pts, self._w_n) - self._w_offset
            # (The tool's own wall contact is not a link contact: its samples don't gate.)
            nearest = min(nearest, float((d - r_pts[:, None])[_NOT_EE_SAMPLE].min()))
            for idx, w in zip(*np.nonzero(d < r_pts[:, None]), strict=True):
                rel = pts[idx] - self._w_origin[w]
                if self._walls[w].rect.size_u_m >= float(rel @ self._w_u[w]) >= 0.0 and (
                    self._walls[w].rect.size_v_m >= float(rel @ self._w_v[w]) >= 0.0
                ):
                    label = (self._link_names[link_of[idx]], self._wall_names[w])
                    found[label] = max(found.get(label, 0.0), float(r_pts[idx] - d[idx, w]))
        gap = np.abs(pts - self._body_center) - self._body_half
        outside = np.linalg.norm(np.maximum(gap, 0.0), axis=1) + np.minimum(gap.max(axis=1), 0.0)
        nearest = min(nearest, float((outside - r_pts)[1:].min()))  # [0]: the shoulder
        # Clearance of the nearest pair, for gating the contact linearisation (walls are
        # taken as whole planes here: it only has to be a lower bound).
        self._nearest_m = nearest
        for idx in np.flatnonzero(outside < r_pts):
            if link_of[idx] == 0 and idx % _N_SAMPLES == 0:
                continue  # the shoulder sits on the body by design
            label = (self._link_names[link_of[idx]], "robot_body")
            found[label] = max(found.get(label, 0.0), float(r_pts[idx] - outside[idx]))
        self._record_collisions(found)

    def _record_collisions(self, found: dict[tuple[str, str], float]) -> None:
        """The collisions now (label → depth [m]) into the current set and the log."""
        if not found and not self._collisions:
            return
        current: dict[tuple[str, str], CollisionEvent] = {}
        for (link, obstacle), depth in found.items():
            event = self._collisions.get((link, obstacle))
            if event is None:
                event = CollisionEvent(t_s=self._t, link=link, obstacle=obstacle, depth_m=depth)
                self.collision_log.append(event)
            elif event.depth_m != depth:  # the same contact, its depth now (not
                # dataclasses.replace: 4× slower); at rest the depth stays and so does the event
                event = CollisionEvent(t_s=event.t_s, link=link, obstacle=obstacle, depth_m=depth)
            current[(link, obstacle)] = event
        self._collisions = current


def default_sim(
    clock: Clock, *, tank_path: str | Path | None = None, config: SimConfig | None = None
) -> SimulatedArm:
    """The simulator in the packaged (or given) tank at its default carriage position."""
    from controller.tank import load_tank

    return SimulatedArm(clock, tank=load_tank(tank_path), config=config)


def warm_up(tank_path: str | Path | None = None, config: SimConfig | None = None) -> None:
    """Run a throwaway simulator through falling, driven swings, wall contact and the
    magnet in lock-step (≈0.3 s of CPU once cached), so that every compiled kernel is
    compiled and cached (``__pycache__``; ≈30 s the first time on a 2-core VM) and
    loaded: no first call stalls a serving process. ``python -m hardware.warm``."""
    from hardware.clock import LockstepClock

    clock = LockstepClock()
    sim = default_sim(clock, tank_path=tank_path, config=config)
    sim.open()

    def run(duration_s: float, torque_nm: Sequence[float] | None = None) -> None:
        end = clock.now() + duration_s
        while clock.now() < end:
            clock.sleep_until(clock.now() + 0.01)
            if torque_nm is None:
                sim.read()
            else:
                sim.write(JointCommand(torque_nm=np.array(torque_nm), q6_goal_rad=0.3))

    run(0.5)
    sim.enable_torque()
    run(1.0, [3.0, 0.0, 0.0, 0.0, 0.0])
    run(1.0, [-3.0, 2.0, 3.0, 1.0, 1.0])
    sim.set_magnet(True)
    run(1.0, [0.0, -4.0, -2.0, -1.0, -1.0])
    sim.restore_torque_limit()
    sim.close()


def _servo_index(servo: object) -> int:
    """A fault's servo as a bus index 0–6; a float (``1.0``, ``-0.0``) or a bool is refused
    rather than taken for an index."""
    if isinstance(servo, bool | float) or not hasattr(servo, "__index__"):
        raise ValueError(f"servo must be an integer bus index 0..{N_SERVOS - 1} (got {servo!r})")
    i = operator.index(servo)
    if not 0 <= i < N_SERVOS:
        raise ValueError(f"servo must be an integer bus index 0..{N_SERVOS - 1} (got {i})")
    return i


def _fault_value(name: str, value: object, bounds: tuple[float, float], unit: str) -> float:
    """A fault-injection value checked against its physical range (finite, in ``bounds``)."""
    lo, hi = bounds
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number in [{lo:g}, {hi:g}] {unit} (got {value!r})")
    try:
        v = float(value)
    except OverflowError:  # an int beyond any float
        v = math.inf if value > 0 else -math.inf
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{name} must be finite, in [{lo:g}, {hi:g}] {unit} (got {v!r})")
    return v


def _frozen_copy(a: npt.NDArray[np.generic]) -> npt.NDArray[np.generic]:
    """``a`` (an array nobody else holds) made read-only, as :class:`JointReading` keeps it."""
    a.flags.writeable = False
    return a


def _fresh_reading(**fields: object) -> JointReading:
    """A :class:`JointReading` from arrays :meth:`SimulatedArm.read` has just made, of the
    right shapes and dtypes and read-only: what ``JointReading.__post_init__`` checks and
    copies is true by construction here, and its seven copies and checks were a fifth of a
    simulated servo period (tests/hardware/test_sim.py checks the two agree)."""
    reading = object.__new__(JointReading)
    reading.__dict__.update(fields)
    return reading
