"""The ``CarriageDrive`` contract: what moves the arm's base along the rail.

The carriage (the tank geometry's :class:`controller.tank.Carriage`) rides on the rail;
the arm is mounted on it. A drive only moves it; *when* it may move (the arm parked,
the magnet off) is the control loop's decision, which owns both the arm and the drive.
The loop starts a move, polls the drive once per tick on its own clock, and rebuilds
the arm's mounting (model, obstacles, planner, simulator) once the drive reports the
carriage at rest.

Two drives here:

* :class:`SimCarriageDrive` moves the simulator's base at a set speed, on the loop's
  clock (real time in the console, lock-step in tests and ``simulate``), and reports the
  position while moving;
* :class:`ManualCarriageDrive` asks the operator to move the carriage by hand and to
  confirm where it stands (the real platform's drive is not part of this arm).

Positions are metres along the rail from its start, as :meth:`controller.tank.Tank.
T_world_base` takes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

#: Speed of the simulated carriage along the rail [m/s].
SIM_CARRIAGE_SPEED_M_S = 0.1
#: A confirmed or commanded position this close to the current one is no move [m].
CARRIAGE_TOL_M = 1e-3


class CarriageError(ValueError):
    """A carriage command that cannot be carried out (off the travel, not finite, or
    nothing to confirm); the message says why. Changes nothing."""


@dataclass(frozen=True, kw_only=True)
class CarriageStatus:
    """What a drive reports.

    Attributes:
        position_m: Where the carriage is along the rail [m] (while moving: now).
        target_m: Where it was sent [m] (its position when it is not moving).
        moving: A move is under way (the simulated drive driving, or the operator
            asked to move it and not yet confirmed).
        awaiting: For a manual drive, what the operator is asked to do; else ``""``.
    """

    position_m: float
    target_m: float
    moving: bool
    awaiting: str = ""


@runtime_checkable
class CarriageDrive(Protocol):
    """Moves the carriage along the rail. Called by the control-loop thread only."""

    @property
    def kind(self) -> str:
        """``sim`` or ``manual``."""
        ...

    @property
    def travel_m(self) -> tuple[float, float]:
        """The carriage travel along the rail [m]: (smallest, largest)."""
        ...

    def start(self, target_m: float, now_s: float) -> None:
        """Begin a move to ``target_m`` at time ``now_s`` [s] (the loop's clock).

        Raises:
            CarriageError: ``target_m`` is not finite or off the travel.
        """
        ...

    def poll(self, now_s: float) -> CarriageStatus:
        """Where the carriage is at ``now_s`` [s]."""
        ...

    def halt(self, now_s: float) -> None:
        """Stop where it is (a stop while moving); a manual drive keeps asking for the
        operator's confirmation of where it stands."""
        ...

    def confirm(self, position_m: float) -> None:
        """The operator says the carriage stands at ``position_m`` [m] (manual drive).

        Raises:
            CarriageError: Nothing to confirm, or the position is off the travel.
        """
        ...


def _check_position(position_m: float, travel_m: tuple[float, float], what: str) -> float:
    lo, hi = travel_m
    try:
        s = float(position_m)
    except (TypeError, ValueError):
        raise CarriageError(f"{what} {position_m!r} is not a number") from None
    if not math.isfinite(s):
        raise CarriageError(f"{what} {s} m is not finite")
    if s < lo - CARRIAGE_TOL_M or s > hi + CARRIAGE_TOL_M:
        raise CarriageError(f"{what} {s:g} m is outside the carriage travel [{lo:g}, {hi:g}] m")
    return min(max(s, lo), hi)


class Mountable(Protocol):
    """What the simulated drive moves: :meth:`hardware.sim.SimulatedArm.mount_at`."""

    def mount_at(self, carriage_m: float) -> None: ...


class SimCarriageDrive:
    """The simulator's carriage: moves at ``speed_m_s`` from where it is to where it is
    sent, on the loop's clock; once it stands, the simulator's arm base is moved there
    (the arm rides rigidly on the carriage meanwhile: it is parked).

    Args:
        position_m: Where it stands at the start [m].
        travel_m: The travel along the rail [m].
        speed_m_s: Travel speed [m/s], > 0.
        sim: The simulator whose base it carries (``None``: a drive on its own, tests).
    """

    kind = "sim"

    def __init__(
        self,
        position_m: float,
        travel_m: tuple[float, float],
        *,
        speed_m_s: float = SIM_CARRIAGE_SPEED_M_S,
        sim: Mountable | None = None,
    ) -> None:
        if not (math.isfinite(speed_m_s) and speed_m_s > 0.0):
            raise ValueError(f"speed_m_s must be positive, got {speed_m_s}")
        if not travel_m[0] <= travel_m[1]:
            raise ValueError(f"travel_m must be (min, max), got {travel_m}")
        self._travel = (float(travel_m[0]), float(travel_m[1]))
        self.speed_m_s = float(speed_m_s)
        start = _check_position(position_m, self._travel, "carriage position")
        self._from_m = start
        self._to_m = start
        self._t0_s = 0.0
        self._sim = sim
        self._mounted_m = start

    @property
    def travel_m(self) -> tuple[float, float]:
        return self._travel

    def _at(self, now_s: float) -> float:
        span = self._to_m - self._from_m
        done = max(now_s - self._t0_s, 0.0) * self.speed_m_s
        if done >= abs(span):
            return self._to_m
        return self._from_m + math.copysign(done, span)

    def start(self, target_m: float, now_s: float) -> None:
        target = _check_position(target_m, self._travel, "carriage target")
        self._from_m = self._at(now_s)
        self._to_m = target
        self._t0_s = now_s

    def poll(self, now_s: float) -> CarriageStatus:
        p = self._at(now_s)
        moving = p != self._to_m
        if not moving:
            self._mount(p)
        return CarriageStatus(position_m=p, target_m=self._to_m, moving=moving)

    def halt(self, now_s: float) -> None:
        p = self._at(now_s)
        self._from_m = self._to_m = p
        self._t0_s = now_s
        self._mount(p)

    def _mount(self, position_m: float) -> None:
        if self._sim is not None and position_m != self._mounted_m:
            self._sim.mount_at(position_m)
        self._mounted_m = position_m

    def confirm(self, position_m: float) -> None:
        raise CarriageError("the simulated carriage reports its own position: nothing to confirm")

    def move_time_s(self, from_m: float, to_m: float) -> float:
        """How long a move takes [s]."""
        return abs(to_m - from_m) / self.speed_m_s


class ManualCarriageDrive:
    """A carriage moved by hand: a move asks the operator to push it to the target and
    confirm where it stands; until then it is *moving* (the arm stays parked).

    Args:
        position_m: Where it stands at the start [m].
        travel_m: The travel along the rail [m].
    """

    kind = "manual"

    def __init__(self, position_m: float, travel_m: tuple[float, float]) -> None:
        self._travel = (float(travel_m[0]), float(travel_m[1]))
        self._position_m = _check_position(position_m, self._travel, "carriage position")
        self._target_m = self._position_m
        self._awaiting = False

    @property
    def travel_m(self) -> tuple[float, float]:
        return self._travel

    def start(self, target_m: float, now_s: float) -> None:
        self._target_m = _check_position(target_m, self._travel, "carriage target")
        self._awaiting = True

    def poll(self, now_s: float) -> CarriageStatus:
        awaiting = (
            f"move the carriage to {self._target_m:.2f} m along the rail, then confirm "
            "the position it stands at"
            if self._awaiting
            else ""
        )
        return CarriageStatus(
            position_m=self._position_m,
            target_m=self._target_m,
            moving=self._awaiting,
            awaiting=awaiting,
        )

    def halt(self, now_s: float) -> None:
        """A manual carriage stops when the operator does: the confirmation is still
        asked for."""

    def confirm(self, position_m: float) -> None:
        if not self._awaiting:
            raise CarriageError("no carriage move to confirm")
        self._position_m = _check_position(position_m, self._travel, "confirmed position")
        self._target_m = self._position_m
        self._awaiting = False
