"""Dynamixel MX-106 / MX-28 facts (Protocol 1.0 firmware) and named unit conversions.

Datasheets: https://emanual.robotis.com/docs/en/dxl/mx/mx-106/ and
https://emanual.robotis.com/docs/en/dxl/mx/mx-28/ (see ``shared/notes/dynamixel.md``).
Raw register units live only in ``hardware/``; everything above is SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntFlag

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Encoder counts per revolution (AS5045, 12 bit), both models.
COUNTS_PER_REV = 4096
#: Radians per encoder count.
RAD_PER_COUNT = 2.0 * math.pi / COUNTS_PER_REV
#: Present Speed / Moving Speed unit: 0.114 rpm.
RAD_S_PER_SPEED_UNIT = 0.114 * 2.0 * math.pi / 60.0
#: Goal Torque (address 71, MX-106 only) unit: 4.5 mA.
AMPS_PER_TORQUE_UNIT = 0.0045
#: Sign-magnitude registers (speed, load, goal torque) keep the direction in bit 10.
DIRECTION_BIT = 0x400
#: Largest magnitude of a sign-magnitude register.
MAGNITUDE_MAX = 0x3FF


class ServoError(IntFlag):
    """The Protocol 1.0 status-packet error byte (also the Shutdown and Alarm LED masks)."""

    NONE = 0
    INPUT_VOLTAGE = 0x01
    ANGLE_LIMIT = 0x02
    OVERHEATING = 0x04
    RANGE = 0x08
    CHECKSUM = 0x10
    OVERLOAD = 0x20
    INSTRUCTION = 0x40


#: A servo shut down by an overheat is given its Torque Limit back only this far below
#: its Temperature Limit [°C]: an MX-106 at its 80 °C limit sheds heat slowly, and one
#: recovered at 79 °C shuts down again at once. The one home of this margin (the alarm
#: book, the resume guards and the driver read it here).
RECOVER_MARGIN_C = 5.0

#: Factory Shutdown mask (address 18): overheat and overload drop Torque Limit to 0.
DEFAULT_SHUTDOWN_MASK = ServoError.OVERHEATING | ServoError.OVERLOAD


@dataclass(frozen=True, kw_only=True)
class ServoSpec:
    """Electrical and mechanical facts of one servo model.

    Attributes:
        name: Model name.
        model_number: Value of the Model Number register (address 0).
        mass_kg: Mass [kg].
        stall_torque_nm: Stall torque at ``nominal_voltage_v`` [N·m].
        stall_current_a: Stall current at ``nominal_voltage_v`` [A].
        no_load_speed_rad_s: No-load speed at ``nominal_voltage_v`` [rad/s].
        nominal_voltage_v: Voltage the stall figures are given at [V].
        gear_ratio: Gearbox reduction.
        standby_current_a: Current drawn with the motor idle [A].
        torque_mode: Whether Goal Torque (address 71) exists (MX-106 only).
        heat_capacity_j_k: Heat capacity of the whole servo, the one node of the thermal
            model ``C dT/dt = I²R − (T − T_amb)/R_th`` [J/K] (an estimate: the datasheet
            gives none; the simulator's value, ``docs/simulator.md``).
        thermal_resistance_k_w: Servo-to-air thermal resistance ``R_th`` [K/W] (an
            estimate, as ``heat_capacity_j_k``).
        temperature_limit_c: Factory Temperature Limit (address 11) [°C].
    """

    name: str
    model_number: int
    mass_kg: float
    stall_torque_nm: float
    stall_current_a: float
    no_load_speed_rad_s: float
    nominal_voltage_v: float
    gear_ratio: float
    standby_current_a: float
    torque_mode: bool
    heat_capacity_j_k: float
    thermal_resistance_k_w: float
    temperature_limit_c: float = 80.0

    @property
    def torque_constant_nm_per_a(self) -> float:
        """Output-shaft torque per ampere [N·m/A], from the stall point (an estimate)."""
        return self.stall_torque_nm / self.stall_current_a

    @property
    def winding_resistance_ohm(self) -> float:
        """Terminal resistance implied by the stall point [Ω]."""
        return self.nominal_voltage_v / self.stall_current_a

    @property
    def nm_per_torque_unit(self) -> float:
        """Torque of one Goal Torque unit (4.5 mA) [N·m] (≈ 7.3 mN·m on an MX-106)."""
        return AMPS_PER_TORQUE_UNIT * self.torque_constant_nm_per_a

    @property
    def goal_torque_max_nm(self) -> float:
        """Torque at Goal Torque = 1023 [N·m] (≈ 7.4 N·m on an MX-106)."""
        return MAGNITUDE_MAX * self.nm_per_torque_unit

    def stall_torque_at(self, voltage_v: float) -> float:
        """Stall torque at a supply voltage [N·m] (linear in voltage, as the datasheet's points)."""
        return self.stall_torque_nm * max(voltage_v, 0.0) / self.nominal_voltage_v

    def no_load_speed_at(self, voltage_v: float) -> float:
        """No-load speed at a supply voltage [rad/s]."""
        return self.no_load_speed_rad_s * max(voltage_v, 0.0) / self.nominal_voltage_v


def _rpm(rpm: float) -> float:
    return rpm * 2.0 * math.pi / 60.0


MX_106 = ServoSpec(
    name="MX-106",
    model_number=320,
    mass_kg=0.165,
    stall_torque_nm=8.4,
    stall_current_a=5.2,
    no_load_speed_rad_s=_rpm(45.0),
    nominal_voltage_v=12.0,
    gear_ratio=225.0,
    standby_current_a=0.1,
    torque_mode=True,
    heat_capacity_j_k=110.0,
    thermal_resistance_k_w=2.4,
)

MX_28 = ServoSpec(
    name="MX-28",
    model_number=29,
    mass_kg=0.077,
    stall_torque_nm=2.5,
    stall_current_a=1.4,
    no_load_speed_rad_s=_rpm(55.0),
    nominal_voltage_v=12.0,
    gear_ratio=193.0,
    standby_current_a=0.1,
    torque_mode=False,
    heat_capacity_j_k=45.0,
    thermal_resistance_k_w=5.0,
)


# --- what one servo can hold: the thermal model's steady state and its overload timer -----------

#: Air temperature in the tank that the holding figures below assume [°C] (the simulator's
#: default ambient). A hotter tank lowers them: see :func:`continuous_torque_nm`.
DESIGN_AMBIENT_C = 25.0
#: The console's early overheat warning level (``server.alarms.AlarmBook``) [°C]: a servo
#: holding a load for good must settle under it, or the load itself raises the warning.
WARNING_TEMPERATURE_C = 70.0
#: What fraction of Goal Torque 1023 a servo may be asked for at most while it must not trip
#: its overload timer: the simulator (as the firmware) counts a command at ≥ 99.5 % of what
#: the servo can deliver, for ``overload_dwell_s`` (1 s), as an overload. 95 % leaves room
#: for the supply's sag under load (0.05 Ω: 12 V → ≈ 11.6 V at 8 A, stall torque −3 %) and
#: for back-EMF at the slow speeds of a fold (−0.9 N·m per 0.5 rad/s against the motion).
PEAK_FRACTION = 0.95


def steady_temperature_c(spec: ServoSpec, torque_nm: float, ambient_c: float) -> float:
    """Where the one-node thermal model settles holding ``torque_nm`` for good [°C].

    ``C dT/dt = I²R − (T − T_amb)/R_th`` with ``I = |τ|/k_t + I_standby`` (the simulator's
    :mod:`hardware._sim_kernels`, ``servo_tick``) settles at ``T_amb + R_th · I²R``.
    """
    current_a = abs(torque_nm) / spec.torque_constant_nm_per_a + spec.standby_current_a
    return ambient_c + spec.thermal_resistance_k_w * current_a**2 * spec.winding_resistance_ohm


def continuous_torque_nm(spec: ServoSpec, *, ambient_c: float, ceiling_c: float) -> float:
    """The largest torque whose steady temperature is ``ceiling_c`` [N·m] (0 if even the
    standby current settles above it): held from any start below ``ceiling_c`` the
    servo never passes it, and from above it cools toward it.

    Inverting :func:`steady_temperature_c`: ``I = √((T_c − T_amb) / (R_th R))``,
    ``τ = k_t (I − I_standby)``. For an MX-106 (k_t = 8.4/5.2 = 1.615 N·m/A,
    R = 12/5.2 = 2.31 Ω, R_th = 2.4 K/W) in 25 °C air: 4.93 N·m settles at 80 °C,
    4.44 N·m at 70 °C.
    """
    headroom_w = (ceiling_c - ambient_c) / spec.thermal_resistance_k_w
    if headroom_w <= 0.0:
        return 0.0
    current_a = math.sqrt(headroom_w / spec.winding_resistance_ohm)
    return max(0.0, (current_a - spec.standby_current_a) * spec.torque_constant_nm_per_a)


def time_to_temperature_s(
    spec: ServoSpec, torque_nm: float, *, from_c: float, to_c: float, ambient_c: float
) -> float:
    """How long holding ``torque_nm`` takes to heat the servo from ``from_c`` to ``to_c``
    [s] (``inf`` if it settles below ``to_c``; 0 if already there).

    The one-node model is a first-order lag of time constant ``τ_th = C R_th`` (264 s on
    an MX-106) toward :func:`steady_temperature_c`: ``t = τ_th ln((T_ss − T₀)/(T_ss − T₁))``.
    """
    if from_c >= to_c:
        return 0.0
    t_ss = steady_temperature_c(spec, torque_nm, ambient_c)
    if t_ss <= to_c:
        return math.inf
    tau_s = spec.heat_capacity_j_k * spec.thermal_resistance_k_w
    return tau_s * math.log((t_ss - from_c) / (t_ss - to_c))


@dataclass(frozen=True, kw_only=True)
class ServoSlot:
    """One servo on the arm.

    Attributes:
        name: Label used in readings and alarms, e.g. ``"J2 master"``.
        joint: Index of the joint it drives (0-based: 0 = J1).
        spec: The servo model.
    """

    name: str
    joint: int
    spec: ServoSpec


#: The seven servos in bus order (IDs 1–7 by default): joint 2 has a master and a slave.
SERVOS: tuple[ServoSlot, ...] = (
    ServoSlot(name="J1", joint=0, spec=MX_106),
    ServoSlot(name="J2 master", joint=1, spec=MX_106),
    ServoSlot(name="J2 slave", joint=1, spec=MX_106),
    ServoSlot(name="J3", joint=2, spec=MX_106),
    ServoSlot(name="J4", joint=3, spec=MX_106),
    ServoSlot(name="J5", joint=4, spec=MX_106),
    ServoSlot(name="J6", joint=5, spec=MX_28),
)
#: Joint index of each servo, in bus order.
SERVO_JOINT: tuple[int, ...] = tuple(s.joint for s in SERVOS)
#: Number of servos.
N_SERVOS = len(SERVOS)
#: Number of servos on each joint (joint 2 has two).
SERVOS_PER_JOINT: tuple[int, ...] = tuple(SERVO_JOINT.count(j) for j in range(6))


#: **What one MX-106 holds indefinitely** [N·m]: the torque the thermal model settles at
#: the 70 °C early-warning level with, in :data:`DESIGN_AMBIENT_C` air (4.44 N·m; at 80 °C
#: it would be 4.93 N·m, with no margin for the 1 °C reading or a warmer tank). Joint 2's
#: gravity torque must come under it for one servo of the pair to carry the joint for good.
MX106_HOLD_NM = continuous_torque_nm(
    MX_106, ambient_c=DESIGN_AMBIENT_C, ceiling_c=WARNING_TEMPERATURE_C
)
#: **What one MX-106 gives for a few seconds** [N·m]: :data:`PEAK_FRACTION` of Goal Torque
#: 1023 (7.03 of 7.44 N·m), below the overload timer's 99.5 % (a command held at the limit
#: for 1 s shuts the servo down: the way a lone J2 servo used to trip). Thermally it is a
#: short load: 45.8 W of I²R settles at 135 °C, so from the 70 °C warning level it reaches
#: 80 °C in :data:`MX106_PEAK_S` (≈ 44 s), ample for a fold that takes 1–2 s.
MX106_PEAK_NM = PEAK_FRACTION * MX_106.goal_torque_max_nm
#: How long one MX-106 gives :data:`MX106_PEAK_NM` from the 70 °C warning level before its
#: 80 °C shutdown [s].
MX106_PEAK_S = time_to_temperature_s(
    MX_106,
    MX106_PEAK_NM,
    from_c=WARNING_TEMPERATURE_C,
    to_c=MX_106.temperature_limit_c,
    ambient_c=DESIGN_AMBIENT_C,
)


# --- conversions ---------------------------------------------------------------------------


def counts_to_rad(counts: float, *, offset_counts: float = 2048.0, direction: int = 1) -> float:
    """Present/Goal Position counts → joint angle [rad] (eq. B.1 of the report).

    ``q = direction · (counts − offset) · 2π / 4096``; ``offset`` is the count read at q = 0.
    """
    return direction * (counts - offset_counts) * RAD_PER_COUNT


def rad_to_counts(q_rad: float, *, offset_counts: float = 2048.0, direction: int = 1) -> int:
    """Joint angle [rad] → the nearest position count (inverse of :func:`counts_to_rad`)."""
    return round(direction * q_rad / RAD_PER_COUNT + offset_counts)


def decode_sign_magnitude(raw: int) -> int:
    """A bit-10 sign-magnitude register (speed, load, goal torque) → signed value.

    Bit 10 set means clockwise, which this project calls negative.
    """
    magnitude = raw & MAGNITUDE_MAX
    return -magnitude if raw & DIRECTION_BIT else magnitude


def encode_sign_magnitude(value: int) -> int:
    """Signed value → bit-10 sign-magnitude register, magnitude clipped to 1023."""
    magnitude = min(abs(int(value)), MAGNITUDE_MAX)
    return magnitude | DIRECTION_BIT if value < 0 else magnitude


def speed_units_to_rad_s(units: int) -> float:
    """Signed Present Speed units → [rad/s] (0.114 rpm per unit)."""
    return units * RAD_S_PER_SPEED_UNIT


def rad_s_to_speed_units(v_rad_s: float) -> int:
    """[rad/s] → signed speed units, rounded and clipped to ±1023."""
    return int(np.clip(round(v_rad_s / RAD_S_PER_SPEED_UNIT), -MAGNITUDE_MAX, MAGNITUDE_MAX))


def nm_to_torque_units(torque_nm: float, spec: ServoSpec = MX_106) -> int:
    """Output torque [N·m] → signed Goal Torque units (4.5 mA), rounded and clipped to ±1023."""
    units = round(torque_nm / spec.nm_per_torque_unit)
    return int(np.clip(units, -MAGNITUDE_MAX, MAGNITUDE_MAX))


def torque_units_to_nm(units: int, spec: ServoSpec = MX_106) -> float:
    """Signed Goal Torque units → output torque [N·m]."""
    return units * spec.nm_per_torque_unit


def load_units_to_fraction(units: int) -> float:
    """Signed Present Load units (0.1 % of maximum torque) → fraction in [−1.023, 1.023]."""
    return units / 1000.0
