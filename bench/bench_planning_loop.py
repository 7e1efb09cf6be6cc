"""Benchmark: what planning costs the real-time control loop. Prints JSON.

The console's loop runs in real time (100 Hz) on the simulator in its thread, as in
``roboship serve``; beside it the planner plans the ceiling point (0.6, 0.9) from the
measured pose back to back, first in a thread of the same process, then in a process of
its own (``Planner(process=True)``, what the console uses), with a window without
planning before each. Reported per window: the tick period's p50/p99/max and the
overruns (ticks whose work took longer than the period). One run, one machine: compare
the windows with each other, not with another run.

Usage: ``.venv/bin/python bench/bench_planning_loop.py [--seconds 8]``
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from typing import Any

import numpy as np

from controller.avoidance import Obstacles
from controller.impedance import gains_for
from controller.model import ArmModel
from controller.tank import load_tank
from controller.target import wall_target
from hardware.clock import RealTimeClock
from hardware.sim import SimConfig, SimulatedArm
from server.loop import ControlLoop
from server.planning import Planner


def _window(loop: ControlLoop, planner: Planner | None, seconds: float) -> dict[str, Any]:
    tank, arm = planner.tank if planner else None, loop.arm
    target = (
        wall_target(tank, arm, arm.create_data(), "ceiling", 0.6, 0.9) if tank is not None else None
    )
    periods: list[float] = []
    seq = -1
    plans = 0
    future = None
    start = loop.latest()
    assert start is not None
    overruns0 = start.timing.overruns
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        snap = loop.latest()
        assert snap is not None and snap.reading is not None
        if planner is not None and target is not None and (future is None or future.done()):
            if future is not None:
                future.result()
                plans += 1
            future = planner.submit(target, snap.reading.q_rad)
        if snap.seq != seq:
            periods.append(snap.timing.last_period_s)
            seq = snap.seq
        time.sleep(0.002)
    if future is not None:
        future.result()
    end = loop.latest()
    assert end is not None
    p = np.array(periods[2:]) * 1e3
    return {
        "plans": plans,
        "period_p50_ms": round(float(np.median(p)), 2),
        "period_p99_ms": round(float(np.percentile(p, 99)), 2),
        "period_max_ms": round(float(p.max()), 2),
        "overruns": end.timing.overruns - overruns0,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="length of each window [s]")
    args = parser.parse_args()
    sys.setswitchinterval(0.0005)  # as roboship serve sets it
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    clock = RealTimeClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    loop = ControlLoop(
        sim,
        arm,
        gains_for("improved"),
        clock,
        0.01,
        park_on_shutdown=False,
        obstacles=Obstacles.from_tank(tank),
    )
    threaded = Planner(arm, tank)
    separate = Planner(arm, tank, process=True)
    separate.wait_ready()
    loop.start()
    try:
        time.sleep(1.0)
        out = {
            "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            "python": platform.python_version(),
            "window_s": args.seconds,
            "idle_1": _window(loop, None, args.seconds),
            "planner_thread": _window(loop, threaded, args.seconds),
            "idle_2": _window(loop, None, args.seconds),
            "planner_process": _window(loop, separate, args.seconds),
        }
    finally:
        loop.stop()
        threaded.close()
        separate.close()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
