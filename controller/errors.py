"""The project's exception hierarchy (its root lives in the lowest layer).

Every error carries structured fields so that the server can map it to an
HTTP status and an alarm in one place, and so a user sees what is wrong and
how to fix it.
"""

from __future__ import annotations

from pathlib import Path


class RoboshipError(Exception):
    """Root of every error this project raises on purpose."""


class ModelFileError(RoboshipError):
    """A model file (URDF, tank TOML, settings) is missing or malformed.

    Attributes:
        path: The file that is wrong.
        field: The field within the file, e.g. ``walls[2].size_m`` or
            ``joint[J3]/limit@lower``; empty if the file itself is the problem.
        reason: What is wrong and, where possible, how to fix it.
    """

    def __init__(self, path: str | Path, field: str, reason: str) -> None:
        self.path = Path(path)
        self.field = field
        self.reason = reason
        where = f"{self.path}: {field}" if field else str(self.path)
        super().__init__(f"{where}: {reason}")

    def __reduce__(self) -> tuple[type, tuple[Path, str, str]]:
        # Keyword-built errors cross a process boundary intact (the planner's worker).
        return (type(self), (self.path, self.field, self.reason))


class InvalidTargetError(RoboshipError):
    """A setpoint that is malformed or not on a wall (NaN, off the wall, outside the tank).

    Attributes:
        reason: Human-readable explanation, including how to fix the request.
        field: The offending input field, if one can be named.
    """

    def __init__(self, reason: str, *, field: str = "") -> None:
        self.reason = reason
        self.field = field
        super().__init__(f"{field}: {reason}" if field else reason)

    def __reduce__(self) -> tuple[object, ...]:
        return (_rebuild, (type(self), (self.reason,), {"field": self.field}))


class UnreachableTargetError(RoboshipError):
    """A well-formed wall setpoint that the arm cannot reach within its joint limits.

    Attributes:
        reason: Human-readable explanation.
        residual_m: Position residual of the best inverse-kinematics solution [m].
        residual_rad: Tool-axis misalignment of that solution [rad].
    """

    def __init__(self, reason: str, *, residual_m: float, residual_rad: float) -> None:
        self.reason = reason
        self.residual_m = residual_m
        self.residual_rad = residual_rad
        super().__init__(reason)

    def __reduce__(self) -> tuple[object, ...]:
        kwargs = {"residual_m": self.residual_m, "residual_rad": self.residual_rad}
        return (_rebuild, (type(self), (self.reason,), kwargs))


def _rebuild(
    cls: type[Exception], args: tuple[object, ...], kwargs: dict[str, object]
) -> Exception:
    """Unpickle an error built with keyword arguments (``pickle`` passes only ``args``)."""
    return cls(*args, **kwargs)
