"""Benchmark: simulator real-time factor at 1 kHz physics. Prints JSON.

Three scenarios, each measured in one run so ratios are comparable on a noisy
machine: a limp arm falling (friction, stick-slip), a held arm pressed on the
wall by the magnet (contact every step), and a whole approach under the
improved controller at 100 Hz, where the simulator's share of the time is
reported separately from the controller's.
"""

from __future__ import annotations

import json
import platform
import time

import numpy as np

from controller.impedance import gains_for
from controller.model import ArmModel
from controller.tank import load_tank
from controller.target import wall_target
from hardware.backend import JointCommand
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.loop import ControlLoop, SetTarget

SIM_S = 20.0


def limp_fall() -> float:
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=load_tank(), config=SimConfig(initial_q_rad=(0, 0, 0, 0, 0, 0)))
    sim.open()
    t0 = time.perf_counter()
    for k in range(int(SIM_S * 100)):
        clock.sleep_until((k + 1) * 0.01)
        sim.read()
    return SIM_S / (time.perf_counter() - t0)


def approach() -> dict[str, float]:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=1))
    sim.open()
    loop = ControlLoop(sim, arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False)
    loop.open_lockstep()
    target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)
    loop.submit(SetTarget(target=target, setpoint_id="bench"))
    sim_time = [0.0]
    read, write = sim.read, sim.write

    def timed_read():  # type: ignore[no-untyped-def]
        t = time.perf_counter()
        out = read()
        sim_time[0] += time.perf_counter() - t
        return out

    def timed_write(cmd: JointCommand) -> JointCommand:
        t = time.perf_counter()
        out = write(cmd)
        sim_time[0] += time.perf_counter() - t
        return out

    sim.read, sim.write = timed_read, timed_write  # type: ignore[method-assign]
    t0 = time.perf_counter()
    loop.run_lockstep(SIM_S)
    wall = time.perf_counter() - t0
    return {
        "loop_real_time_factor": round(SIM_S / wall, 1),
        "sim_real_time_factor": round(SIM_S / sim_time[0], 1),
        "latched": bool(sim.truth().latched),
    }


def main() -> None:
    limp_fall()  # compile the kernels outside the timing
    results = {"limp_fall_real_time_factor": round(limp_fall(), 1), **approach()}
    print(
        json.dumps(
            {
                "benchmark": "simulator",
                "physics_hz": 1000,
                "control_hz": 100,
                "simulated_s": SIM_S,
                "machine": f"{platform.machine()} python {platform.python_version()}",
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    np.seterr(all="raise")
    main()
