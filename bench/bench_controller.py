"""Benchmark: one controller step (FK, Jacobian, gravity, wrench, stage logic). Prints JSON.

Runs the controller on recorded states of a real approach in the simulator, so
every stage's code path is timed, and reports median and p99 per mode.
"""

from __future__ import annotations

import json
import platform
import time

import numpy as np

from controller.impedance import ArmState, gains_for, initial_memory, step
from controller.model import ArmModel
from controller.tank import load_tank
from controller.target import wall_target
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.loop import ControlLoop, SetTarget, Snapshot


def _record_states(mode: str, arm: ArmModel, duration_s: float = 8.0) -> list[ArmState]:
    tank = load_tank()
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=1))
    sim.open()
    loop = ControlLoop(sim, arm, gains_for(mode), clock, 0.01, park_on_shutdown=False)
    loop.open_lockstep()
    target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)
    loop.submit(SetTarget(target=target, setpoint_id="bench"))
    states: list[ArmState] = []

    def record(snapshot: Snapshot) -> None:
        r = snapshot.reading
        if r is not None:
            states.append(ArmState(t_s=r.t_s, q_rad=r.q_rad, dq_rad_s=r.dq_rad_s))

    loop.run_lockstep(duration_s, on_tick=record)
    loop.close_lockstep()
    return states


def main() -> None:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    results = {}
    for mode in ("seed", "improved"):
        states = _record_states(mode, arm)
        data = arm.create_data()
        gains = gains_for(mode)
        target = wall_target(tank, arm, data, "inner_hull", 0.9, 0.75)
        samples = []
        for _ in range(3):
            memory = initial_memory(arm, data, states[0])
            for state in states:
                t0 = time.perf_counter()
                _, memory, _ = step(arm, data, state, target, gains, memory)
                samples.append(time.perf_counter() - t0)
        us = np.array(samples) * 1e6
        results[mode] = {
            "steps": len(samples),
            "median_us": round(float(np.median(us)), 1),
            "p99_us": round(float(np.percentile(us, 99)), 1),
        }
    print(
        json.dumps(
            {
                "benchmark": "controller_step",
                "machine": f"{platform.machine()} python {platform.python_version()}",
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
