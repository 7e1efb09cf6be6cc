"""Errors of the hardware layer (communication, servo-reported, misuse of a backend)."""

from __future__ import annotations

from controller.errors import RoboshipError


class BackendError(RoboshipError):
    """Root of the errors an :class:`~hardware.backend.ArmBackend` raises."""


class BackendStateError(BackendError):
    """A call that the backend's state does not allow (not open, torque not enabled, ...)."""


class CommunicationError(BackendError):
    """The bus did not deliver: port missing, timeout, corrupt packet, after the retries.

    Attributes:
        port: The serial device, if any.
        servo_id: The bus ID that did not answer, if one can be named.
        remedy: What the user can do about it.
    """

    def __init__(
        self, message: str, *, port: str = "", servo_id: int | None = None, remedy: str = ""
    ) -> None:
        self.port = port
        self.servo_id = servo_id
        self.remedy = remedy
        text = message if not remedy else f"{message} — {remedy}"
        super().__init__(text)


class ServoFaultError(BackendError):
    """A servo reports an error it does not recover from by itself.

    Attributes:
        servo: Servo label, e.g. ``"J2 master"``.
        errors: The servo's error byte (:class:`hardware.servos.ServoError` bits).
    """

    def __init__(self, message: str, *, servo: str, errors: int) -> None:
        self.servo = servo
        self.errors = errors
        super().__init__(message)
