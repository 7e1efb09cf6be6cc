"""One place that builds an arm backend from a configuration: the simulator or the
Dynamixel bus (never one in place of the other: ARCHITECTURE.md, rule 5)."""

from __future__ import annotations

from pathlib import Path

from controller.model import ArmModel
from controller.tank import Tank
from hardware.backend import ArmBackend
from hardware.carriage import CarriageDrive, ManualCarriageDrive, SimCarriageDrive
from hardware.clock import Clock
from hardware.sim import SimConfig, SimulatedArm


def build_backend(
    kind: str,
    *,
    clock: Clock,
    tank: Tank,
    arm: ArmModel,
    sim: SimConfig | None = None,
    hardware_file: str | Path | None = None,
    port: str | None = None,
    baud: int | None = None,
    carriage_m: float | None = None,
) -> ArmBackend:
    """The backend ``kind`` (``sim`` or ``dynamixel``), not yet opened.

    Args:
        kind: ``sim`` (the simulated arm in ``tank``, on ``clock``) or ``dynamixel``.
        clock: The clock the backend and the loop share.
        tank: The compartment (the simulator's walls and obstacles).
        arm: The nominal model, mounted where the arm is (the simulator's true arm
            differs from it as a real arm does).
        sim: The simulated arm's configuration (seed, friction, temperatures).
        hardware_file: The bus configuration (``hardware/models/arm.toml`` if None).
        port: The serial device of the bus.
        baud: The bus rate (the configuration's if None).
        carriage_m: Where the carriage stands [m] (``arm`` is mounted there); ``None``:
            the tank's default.

    Raises:
        ValueError: ``kind`` is neither.
    """
    if kind == "sim":
        return SimulatedArm(
            clock, tank=tank, nominal=arm, config=sim or SimConfig(), carriage_m=carriage_m
        )
    if kind == "dynamixel":
        from hardware.config import load_hardware_config
        from hardware.dynamixel.driver import DynamixelArm

        return DynamixelArm(load_hardware_config(hardware_file), port=port, baud=baud, clock=clock)
    raise ValueError(f"backend must be 'sim' or 'dynamixel', not {kind!r}")


def build_carriage_drive(
    backend: ArmBackend, tank: Tank, carriage_m: float | None
) -> CarriageDrive:
    """The carriage drive that goes with ``backend``: the simulator's own (it moves the
    simulated base), else a manual one (the operator moves the carriage and confirms;
    the real platform's drive is not part of this arm)."""
    position = tank.carriage.position_m if carriage_m is None else float(carriage_m)
    travel = (tank.carriage.travel_min_m, tank.carriage.travel_max_m)
    if isinstance(backend, SimulatedArm):
        return SimCarriageDrive(position, travel, sim=backend)
    return ManualCarriageDrive(position, travel)
