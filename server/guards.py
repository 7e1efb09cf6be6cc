"""What must hold before the console lets the arm move: the servo checks of resume,
setpoints and recovery.

A brakeless arm with one servo shut down cannot hold itself: resuming the controller
then lets the joint sag and the others chase it (a J2 servo out dropped the tool
17 cm in 3 s). So every command that can start motion is refused while any servo

* reads Torque Limit 0 (shut down, Protocol 1.0 semantics: until it is rewritten),
* reports a health error bit (overheating, input voltage, overload),
* is at or above its temperature limit less the recovery margin,
* reads a non-finite value, or
* does not answer (the bus read failed).

Recovering servo N is refused only while N's own cause is present. The two MX-106
of joint 2 share one joint: they are recovered together, so that neither carries the
joint alone for a tick (alone, the one recovered first overloads again).

Pure functions of a :class:`~hardware.backend.JointReading`; the API answers from the
latest snapshot's blockers and the loop checks again when the command arrives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hardware.backend import JointReading
from hardware.servos import RECOVER_MARGIN_C, SERVOS, ServoError

#: Error bits that mean the servo's health is at fault (not a rejected packet).
HEALTH_BITS = ServoError.OVERHEATING | ServoError.INPUT_VOLTAGE | ServoError.OVERLOAD
#: Bits whose cause must be gone before a recovery (an overload clears by recovering).
CAUSE_BITS = ServoError.OVERHEATING | ServoError.INPUT_VOLTAGE
#: Bus indices of the joint-2 pair (master, slave).
J2_PAIR: tuple[int, int] = (1, 2)


@dataclass(frozen=True, kw_only=True)
class ServoBlocker:
    """One reason a servo keeps the arm from moving.

    Attributes:
        servo: Servo label (``"J2 slave"``), or ``"bus"`` when nothing answers.
        index: Bus index (0..6), or -1 for the bus.
        cause: ``shutdown``, ``hot``, ``overheating``, ``voltage``, ``overload``,
            ``non_finite`` or ``no_reply``.
        reason: What is wrong, for an operator.
        action: What to do about it.
    """

    servo: str
    index: int
    cause: str
    reason: str
    action: str

    def to_dict(self) -> dict[str, object]:
        """JSON form (the snapshot's ``resume_blockers``)."""
        return {
            "servo": self.servo,
            "index": self.index,
            "cause": self.cause,
            "reason": self.reason,
            "action": self.action,
        }

    @property
    def sentence(self) -> str:
        """``"J2 slave: shut down (Torque Limit 0); recover the J2 pair"``."""
        return f"{self.servo}: {self.reason}; {self.action}"


def recover_group(servo: int) -> tuple[int, ...]:
    """The servos recovered together with ``servo`` (the J2 pair, or itself)."""
    return J2_PAIR if servo in J2_PAIR else (servo,)


def cause_present(reading: JointReading, servo: int) -> str | None:
    """Why ``servo`` may not be recovered now (its own cause), or ``None``."""
    spec = SERVOS[servo].spec
    temp = float(reading.temperature_c[servo])
    volts = float(reading.voltage_v[servo])
    errors = ServoError(int(reading.errors[servo]))
    name = SERVOS[servo].name
    if not (math.isfinite(temp) and math.isfinite(volts)):
        return f"{name} reads non-finite values ({temp} °C, {volts} V): check its cable and power"
    ceiling = spec.temperature_limit_c - RECOVER_MARGIN_C
    if errors & ServoError.OVERHEATING or temp > ceiling:
        return (
            f"{name} is at {temp:.0f} °C: let it cool to {ceiling:.0f} °C or below "
            f"(limit {spec.temperature_limit_c:.0f} °C), then recover"
        )
    if errors & ServoError.INPUT_VOLTAGE:
        return f"{name} reports its input voltage out of range ({volts:.1f} V): fix the supply"
    return None


def servo_blockers(
    reading: JointReading | None, *, bus_error: str = ""
) -> tuple[ServoBlocker, ...]:
    """Every servo condition that forbids resume and new setpoints (empty: all clear)."""
    if reading is None:
        detail = f" ({bus_error})" if bus_error else ""
        return (
            ServoBlocker(
                servo="bus",
                index=-1,
                cause="no_reply",
                reason=f"the servos do not answer{detail}",
                action="check the bus cable, the servos' power and that every ID is present; "
                "resume once the bus reads again",
            ),
        )
    if _all_clear(reading):
        return ()
    return _each_servo_blockers(reading)


#: Each servo's temperature limit [°C], in bus order.
_TEMPERATURE_LIMITS_C = np.array([slot.spec.temperature_limit_c for slot in SERVOS])


def _all_clear(reading: JointReading) -> bool:
    """No servo has a blocker: the common case, told by five array checks (every tick
    asks; the servo-by-servo reasons cost ten times more)."""
    values = (reading.temperature_c, reading.voltage_v, reading.load, reading.torque_limit)
    return bool(
        np.isfinite(np.concatenate(values)).all()
        and (reading.torque_limit > 0.0).all()
        and not (reading.errors & int(HEALTH_BITS)).any()
        and (reading.temperature_c < _TEMPERATURE_LIMITS_C).all()
    )


def _each_servo_blockers(reading: JointReading) -> tuple[ServoBlocker, ...]:
    out: list[ServoBlocker] = []
    for i, slot in enumerate(SERVOS):
        name = slot.name
        recover = "recover the J2 pair" if i in J2_PAIR else f"recover {name}"
        values = (
            float(reading.temperature_c[i]),
            float(reading.voltage_v[i]),
            float(reading.load[i]),
            float(reading.torque_limit[i]),
        )
        if not all(math.isfinite(v) for v in values):
            out.append(
                ServoBlocker(
                    servo=name,
                    index=i,
                    cause="non_finite",
                    reason="reads non-finite values",
                    action="check its cable and power; it clears once it reads real numbers",
                )
            )
            continue
        errors = ServoError(int(reading.errors[i]))
        if reading.torque_limit[i] <= 0.0:
            cause = cause_present(reading, i)
            out.append(
                ServoBlocker(
                    servo=name,
                    index=i,
                    cause="shutdown",
                    reason="shut down (Torque Limit 0): its joint cannot hold",
                    action=f"wait: {cause}" if cause else recover,
                )
            )
        elif errors & ServoError.INPUT_VOLTAGE:
            out.append(
                ServoBlocker(
                    servo=name,
                    index=i,
                    cause="voltage",
                    reason=f"input voltage out of range ({values[1]:.1f} V)",
                    action="fix the supply; it clears once the voltage is back in range",
                )
            )
        elif errors & ServoError.OVERHEATING or values[0] >= slot.spec.temperature_limit_c:
            out.append(
                ServoBlocker(
                    servo=name,
                    index=i,
                    cause="hot",
                    reason=f"at {values[0]:.0f} °C, its limit is "
                    f"{slot.spec.temperature_limit_c:.0f} °C",
                    action="park and let it cool",
                )
            )
        elif errors & ServoError.OVERLOAD:
            out.append(
                ServoBlocker(
                    servo=name,
                    index=i,
                    cause="overload",
                    reason="reports an overload",
                    action="reduce its load (move to a less loaded pose); "
                    f"{recover} if it shuts down",
                )
            )
    return tuple(out)
