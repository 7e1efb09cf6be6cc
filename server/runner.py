"""The control loop body: read → step → write, the same code on both clocks.

:class:`Runner` owns the backend and the controller memory. In lock-step
(``simulate``, ``campaign``, tests, benchmarks) it is driven by :meth:`run`;
the server's loop thread calls :meth:`tick` on a real-time clock. Nobody else
may touch the backend.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from controller.impedance import (
    ArmState,
    Diagnostics,
    Gains,
    Memory,
    Transition,
    initial_memory,
    release,
    step,
)
from controller.model import ArmModel
from controller.target import Target
from hardware.backend import ArmBackend, JointCommand, JointReading
from hardware.clock import Clock


@dataclass(frozen=True, kw_only=True)
class TickRecord:
    """One tick: what was read, what the controller said, what was sent.

    Attributes:
        reading: The backend reading this tick used.
        diagnostics: The controller's diagnostics.
        sent: The command the backend applied (clipped, quantised).
        magnet_on: Magnet state after this tick.
    """

    reading: JointReading
    diagnostics: Diagnostics
    sent: JointCommand
    magnet_on: bool


class Runner:
    """Drives one arm with the impedance controller.

    Args:
        backend: The arm (opened by the caller).
        arm: The nominal model, mounted where the arm is.
        gains: Controller gains.
        clock: The clock shared with the backend.
        period_s: Control period [s].
    """

    def __init__(
        self, backend: ArmBackend, arm: ArmModel, gains: Gains, clock: Clock, period_s: float
    ) -> None:
        if not period_s > 0:
            raise ValueError("period_s must be positive")
        self.backend = backend
        self.arm = arm
        self.gains = gains
        self.clock = clock
        self.period_s = period_s
        self._data = arm.create_data()
        self._target: Target | None = None
        self._memory: Memory | None = None
        self._magnet_on = False
        self.transitions: list[Transition] = []

    @property
    def memory(self) -> Memory | None:
        """Controller memory after the last tick."""
        return self._memory

    def set_target(self, target: Target | None) -> None:
        """Pursue ``target`` from the next tick (``None``: hold the pose)."""
        self._target = target

    def release(self) -> None:
        """Operator release of the magnet latch."""
        if self._memory is not None:
            self._memory, transition = release(self._memory, self.clock.now())
            self.transitions.append(transition)

    def start(self) -> JointReading:
        """Enable torque and seed the controller from the measured pose."""
        reading = self.backend.read()
        self._memory = initial_memory(self.arm, self._data, _state(reading))
        self.backend.enable_torque()
        return reading

    def tick(self) -> TickRecord:
        """One read → step → write."""
        reading = self.backend.read()
        state = _state(reading)
        if self._memory is None:
            self._memory = initial_memory(self.arm, self._data, state)
        command, self._memory, diag = step(
            self.arm, self._data, state, self._target, self.gains, self._memory
        )
        if diag.transition is not None:
            self.transitions.append(diag.transition)
        if command.magnet_on != self._magnet_on:
            self.backend.set_magnet(command.magnet_on)
            self._magnet_on = command.magnet_on
        sent = self.backend.write(
            JointCommand(torque_nm=command.torque_nm[:5], q6_goal_rad=command.q6_goal_rad)
        )
        return TickRecord(reading=reading, diagnostics=diag, sent=sent, magnet_on=self._magnet_on)

    def run(
        self, duration_s: float, *, on_tick: Callable[[TickRecord], bool | None] | None = None
    ) -> TickRecord | None:
        """Tick at the fixed period for ``duration_s``; ``on_tick`` returning True stops early."""
        t0 = self.clock.now()
        n = round(duration_s / self.period_s)
        last: TickRecord | None = None
        for k in range(n):
            last = self.tick()
            if on_tick is not None and on_tick(last):
                break
            self.clock.sleep_until(t0 + (k + 1) * self.period_s)
        return last


def _state(reading: JointReading) -> ArmState:
    return ArmState(t_s=reading.t_s, q_rad=np.asarray(reading.q_rad), dq_rad_s=reading.dq_rad_s)
