"""The ``ArmBackend`` contract: what the control loop needs from an arm, sim or real.

Units are SI inside (rad, rad/s, N·m, °C, V); raw register values never leave
``hardware/``. Joint arrays have 6 entries (J1..J6); servo arrays have 7, in
bus order (see :data:`hardware.servos.SERVOS`: joint 2 has a master and a slave).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from hardware.servos import N_SERVOS, SERVOS, ServoError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Joints driven in torque mode (J1..J5); J6 takes a goal position.
N_TORQUE_JOINTS = 5


def _frozen(
    a: npt.ArrayLike, shape: tuple[int, ...], name: str, dtype: type = np.float64
) -> npt.NDArray[np.generic]:
    out: npt.NDArray[np.generic] = np.array(a, dtype=dtype)
    if out.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {out.shape}")
    out.flags.writeable = False
    return out


@dataclass(frozen=True, kw_only=True)
class JointReading:
    """One read of the whole arm.

    Attributes:
        t_s: Time of the read on the backend's clock [s].
        q_rad: Joint angles J1..J6 as the encoders report them [rad].
        dq_rad_s: Joint speeds [rad/s].
        load: Per servo, Present Load as a signed fraction of the maximum torque.
        temperature_c: Per servo, Present Temperature [°C].
        voltage_v: Per servo, Present Voltage [V].
        errors: Per servo, the status error byte (:class:`ServoError` bits).
        torque_limit: Per servo, Torque Limit as a fraction of maximum; 0 after a
            shutdown (Protocol 1.0 semantics), until it is rewritten.
        torque_enabled: Whether torque is enabled on the arm.
        magnet_on: Whether the electromagnet is energised.
    """

    t_s: float
    q_rad: FloatArray
    dq_rad_s: FloatArray
    load: FloatArray
    temperature_c: FloatArray
    voltage_v: FloatArray
    errors: IntArray
    torque_limit: FloatArray
    torque_enabled: bool
    magnet_on: bool

    def __post_init__(self) -> None:
        for name, shape, dtype in (
            ("q_rad", (6,), np.float64),
            ("dq_rad_s", (6,), np.float64),
            ("load", (N_SERVOS,), np.float64),
            ("temperature_c", (N_SERVOS,), np.float64),
            ("voltage_v", (N_SERVOS,), np.float64),
            ("errors", (N_SERVOS,), np.int64),
            ("torque_limit", (N_SERVOS,), np.float64),
        ):
            object.__setattr__(self, name, _frozen(getattr(self, name), shape, name, dtype))

    def servo_errors(self) -> dict[str, ServoError]:
        """Servos with a non-zero error byte, by label."""
        return {s.name: ServoError(int(e)) for s, e in zip(SERVOS, self.errors, strict=True) if e}

    def shut_down(self) -> tuple[str, ...]:
        """Labels of the servos whose Torque Limit is 0 (shut down by an alarm)."""
        return tuple(s.name for s, lim in zip(SERVOS, self.torque_limit, strict=True) if lim <= 0)


@dataclass(frozen=True, kw_only=True)
class JointCommand:
    """What the loop sends each tick.

    Attributes:
        torque_nm: Joint torques for J1..J5 [N·m]; joint 2's is the total of its
            two servos, which share it.
        q6_goal_rad: Goal position of the J6 position servo [rad].
        joint2_master_share: The fraction of joint 2's torque the J2 master gives; the
            slave gives the rest. 0.5 (both alike) unless one of the pair is lost: then
            1.0 (the master alone) or 0.0 (the slave alone), so that the live servo is
            commanded the whole joint torque and the lost one nothing (a servo whose
            Torque Limit is 0 commanded a torque counts as an overload).
    """

    torque_nm: FloatArray = field()
    q6_goal_rad: float
    joint2_master_share: float = 0.5

    def __post_init__(self) -> None:
        tau = _frozen(self.torque_nm, (N_TORQUE_JOINTS,), "torque_nm")
        if not np.isfinite(tau).all() or not np.isfinite(self.q6_goal_rad):
            raise ValueError("JointCommand must be finite")
        if not 0.0 <= self.joint2_master_share <= 1.0:
            raise ValueError(
                f"joint2_master_share must be within 0..1, got {self.joint2_master_share!r}"
            )
        object.__setattr__(self, "torque_nm", tau)
        object.__setattr__(self, "q6_goal_rad", float(self.q6_goal_rad))
        object.__setattr__(self, "joint2_master_share", float(self.joint2_master_share))

    def servo_torques_nm(self) -> FloatArray:
        """The output torque each servo is to give, in bus order (7; J6, a position servo,
        0) [N·m]: joint 2's split by :attr:`joint2_master_share`."""
        out = np.zeros(N_SERVOS)
        for s, slot in enumerate(SERVOS[:-1]):
            out[s] = self.torque_nm[slot.joint]
        share = self.joint2_master_share
        out[1] *= share
        out[2] *= 1.0 - share
        return out


class ArmBackend(Protocol):
    """An arm the loop can drive. Only the control-loop thread may call it.

    Preconditions, the same on every backend: nothing works before ``open``;
    ``write`` needs torque enabled; ``close`` removes torque.
    """

    def open(self) -> None:
        """Connect and configure; the arm starts with torque off."""
        ...

    def close(self) -> None:
        """Remove torque and disconnect. Safe to call twice."""
        ...

    def enable_torque(self) -> None:
        """Enable torque on every servo (commands start at zero torque)."""
        ...

    def disable_torque(self) -> None:
        """Disable torque on every servo: a brakeless arm falls."""
        ...

    def read(self) -> JointReading:
        """Read every servo once."""
        ...

    def write(self, command: JointCommand) -> JointCommand:
        """Send one command; returns what was actually applied (clipped, quantised)."""
        ...

    def set_magnet(self, on: bool) -> None:
        """Energise or release the end-effector electromagnet."""
        ...

    def restore_torque_limit(self, servo: int | None = None) -> None:
        """Rewrite Torque Limit after a shutdown (one servo by bus index, or all)."""
        ...


class Contact(Protocol):
    """A link touching an obstacle, as a simulator sees it (a real arm has no sensor)."""

    @property
    def link(self) -> str:
        """Link name (``link2`` … ``link5``, ``ee``)."""
        ...

    @property
    def obstacle(self) -> str:
        """Obstacle name (``rail``, a pipe's or a wall's, ``robot_body``)."""
        ...

    @property
    def depth_m(self) -> float:
        """Penetration depth [m]."""
        ...


@runtime_checkable
class SimControls(Protocol):
    """What only a simulated arm offers beside :class:`ArmBackend`: ground-truth contacts
    and fault injection. The loop asks ``isinstance(backend, SimControls)`` once, instead
    of probing attributes; a real arm is never one."""

    @property
    def collisions(self) -> Sequence[Contact]:
        """Link contacts at the last check."""
        ...

    def force_overload(self, servo: int) -> None:
        """Trip an overload shutdown on one servo (bus index)."""
        ...

    def set_temperature(self, servo: int, temperature_c: float) -> None:
        """Force one servo's temperature [°C]."""
        ...

    def set_supply_voltage(self, voltage_v: float) -> None:
        """Change the supply voltage [V]."""
        ...
