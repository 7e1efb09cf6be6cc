"""Benchmark: one controller step (FK, Jacobian, gravity, wrench, stage logic). Prints JSON.

Runs the controller on recorded states of real approaches in the simulator, so every
stage's code path is timed, and reports median and p99 per case, in one run:

* ``seed``, ``improved``: the law without avoidance (``improved`` with load sharing,
  which acts once latched);
* ``improved+avoidance``: the console's default (``improved``: load sharing and
  obstacle avoidance, repulsion and C.4 waypoints against the packaged tank);
* ``improved+avoidance+redundancy``: every optional term on (repulsion and C.4
  waypoints against the packaged tank, null-space task, load sharing), on the same
  approach as the others;
* ``improved+avoidance+redundancy, across the rail``: the same, on a leg that goes over
  the rail (several pairs inside the critical distance, intermediate setpoints).

Goal (issue 7): the step with avoidance on stays <= 100 us median. The approach cases
hold the latch for most of their 8 s, where the avoidance's broad phase skips the
field (nothing can have come near); the across-the-rail case moves near obstacles
for most of it, with up to five pairs active.
"""

from __future__ import annotations

import json
import platform
import time

import numpy as np

from controller.avoidance import Obstacles
from controller.impedance import ArmState, Gains, gains_for, initial_memory, step
from controller.model import ArmModel
from controller.tank import Tank, load_tank
from controller.target import Target, wall_target
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.loop import ControlLoop, ReleaseLatch, SetTarget, Snapshot


def _record_states(
    tank: Tank,
    arm: ArmModel,
    gains: Gains,
    obstacles: Obstacles | None,
    legs: list[Target],
    duration_s: float = 8.0,
) -> list[ArmState]:
    """The measured states of the last leg, after latching on the ones before it."""
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=1))
    loop = ControlLoop(sim, arm, gains, clock, 0.01, park_on_shutdown=False, obstacles=obstacles)
    loop.open_lockstep()
    for k, before in enumerate(legs[:-1]):
        loop.submit(SetTarget(target=before, setpoint_id=f"before-{k}"))
        loop.run_lockstep(10.0, on_tick=lambda s: bool(s.magnet_on and sim.truth().latched))
        loop.submit(ReleaseLatch())
        loop.run_lockstep(0.5)
    loop.submit(SetTarget(target=legs[-1], setpoint_id="bench"))
    states: list[ArmState] = []

    def record(snapshot: Snapshot) -> None:
        r = snapshot.reading
        if r is not None:
            states.append(ArmState(t_s=r.t_s, q_rad=r.q_rad, dq_rad_s=r.dq_rad_s))

    loop.run_lockstep(duration_s, on_tick=record)
    loop.close_lockstep()
    return states


def _time_steps(
    arm: ArmModel,
    gains: Gains,
    obstacles: Obstacles | None,
    states: list[ArmState],
    target: Target,
    repeats: int = 3,
) -> dict[str, float]:
    data = arm.create_data()
    samples = []
    for _ in range(repeats):
        memory = initial_memory(arm, data, states[0])
        for state in states:
            t0 = time.perf_counter()
            _, memory, _ = step(arm, data, state, target, gains, memory, obstacles)
            samples.append(time.perf_counter() - t0)
    us = np.array(samples) * 1e6
    return {
        "steps": len(samples),
        "median_us": round(float(np.median(us)), 1),
        "p99_us": round(float(np.percentile(us, 99)), 1),
    }


def main() -> None:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    obstacles = Obstacles.from_tank(tank)
    data = arm.create_data()
    hull = wall_target(tank, arm, data, "inner_hull", 0.9, 0.75)
    shell_low = wall_target(tank, arm, data, "shell", 1.8, 0.4)
    hull_low = wall_target(tank, arm, data, "inner_hull", 1.2, 0.4)
    everything = gains_for("improved", avoidance=True, redundancy=True, load_sharing=True)
    cases: list[tuple[str, Gains, Obstacles | None, list[Target]]] = [
        ("seed", gains_for("seed"), None, [hull]),
        ("improved", gains_for("improved", avoidance=False), None, [hull]),
        ("improved+avoidance", gains_for("improved", avoidance=True), obstacles, [hull]),
        ("improved+avoidance+redundancy", everything, obstacles, [hull]),
        ("improved+avoidance+redundancy, across the rail", everything, obstacles,
         [shell_low, hull_low]),
    ]  # fmt: skip
    results = {}
    for name, gains, obs, legs in cases:
        states = _record_states(tank, arm, gains, obs, legs)
        results[name] = _time_steps(arm, gains, obs, states, legs[-1])
    print(
        json.dumps(
            {
                "benchmark": "controller_step",
                "machine": f"{platform.machine()} python {platform.python_version()}",
                "goal_median_us_with_avoidance": 100.0,
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
