"""Benchmark: driver + emulated bus cycle rate with wire timing. Prints JSON.

For each baud rate: the driver's cycle (one BULK_READ of 7 servos + the magnet
board, one SYNC_WRITE of Goal Torque) against the emulator in its own process,
as a ratio to the wire limit computed from the bytes; and the report's scheme
(one servo at a time: READ then WRITE with a reply, per servo) on the same bus.
"""

from __future__ import annotations

import json
import platform
import time

import numpy as np

from hardware.backend import JointCommand
from hardware.config import load_hardware_config
from hardware.dynamixel.driver import DynamixelArm, cycle_bytes, wire_limited_rate_hz
from hardware.dynamixel.emulator import EmulatorProcess

CYCLES = 300


def _driver_rate(arm: DynamixelArm) -> float:
    command = JointCommand(torque_nm=np.zeros(5), q6_goal_rad=0.0)
    for _ in range(20):
        arm.read()
        arm.write(command)
    t0 = time.perf_counter()
    for _ in range(CYCLES):
        arm.read()
        arm.write(command)
    return CYCLES / (time.perf_counter() - t0)


def _one_at_a_time_rate(arm: DynamixelArm) -> float:
    """The report's scheme: per servo a READ of position/speed/load, then per MX-106 a
    WRITE of Goal Torque that waits for its status packet."""
    port, ph = arm._port, arm._packet
    ids = [s.bus_id for s in arm.config.servos]
    torque_ids = [s.bus_id for s in arm.config.servos if s.model == "MX-106"]
    n = CYCLES // 3
    t0 = time.perf_counter()
    for _ in range(n):
        for i in ids:
            ph.readTxRx(port, i, 36, 6)
        for i in torque_ids:
            ph.write2ByteTxRx(port, i, 71, 0)
    return n / (time.perf_counter() - t0)


def main() -> None:
    config = load_hardware_config()
    n_bytes = cycle_bytes(7, 6) + (6 + 3) + (6 + 1)  # + the magnet board's read and reply
    results = {}
    for baud in (200_000, 1_000_000):
        with EmulatorProcess(baud=baud, seed=0) as emu:
            arm = DynamixelArm(config, port=emu.port, baud=baud)
            arm.open()
            try:
                arm.enable_torque()
                rate = _driver_rate(arm)
                single = _one_at_a_time_rate(arm)
            finally:
                arm.close()
        limit = wire_limited_rate_hz(baud, n_bytes)
        results[str(baud)] = {
            "cycle_hz": round(rate, 1),
            "wire_limit_hz": round(limit, 1),
            "ratio_to_wire_limit": round(rate / limit, 3),
            "reference_138B_limit_hz": round(wire_limited_rate_hz(baud, 138), 1),
            "one_servo_at_a_time_hz": round(single, 1),
            "speedup_over_one_at_a_time": round(rate / single, 2),
        }
    print(
        json.dumps(
            {
                "benchmark": "dynamixel_bus",
                "bytes_per_cycle": n_bytes,
                "latency_timer_ms": config.bus.latency_timer_ms,
                "machine": f"{platform.machine()} python {platform.python_version()}",
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
