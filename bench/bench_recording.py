"""Benchmark: what the Foxglove extras of a recording cost, and where. Prints JSON.

Real state frames (the simulator under the improved controller approaching a wall,
through the console's own loop in lock-step, turned into wire frames as the recorder
feed does) are submitted to two recorders, one plain (``/state`` only) and one with the
console's extras (``/tf``, ``/joint_states``, ``/scene``, attachments, metadata). Reported
per snapshot: the caller's cost of ``submit`` (what the control loop's feed pays), the
writer thread's CPU time (``pthread_getcpuclockid``), and the file's bytes; and the
writer's CPU share at the console's 100 Hz.
"""

from __future__ import annotations

import json
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

from controller.avoidance import Obstacles
from controller.impedance import gains_for
from controller.model import ArmModel
from controller.tank import load_tank
from controller.target import wall_target
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.app import recording_extras
from server.loop import ControlLoop, SetTarget
from server.recorder import Recorder
from server.settings import Settings
from server.wire import frame_dict

N_FRAMES = 3000  # 30 s at 100 Hz


def frames() -> list[dict[str, Any]]:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base(None))
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=1))
    loop = ControlLoop(
        sim,
        arm,
        gains_for("improved"),
        clock,
        0.01,
        park_on_shutdown=False,
        obstacles=Obstacles.from_tank(tank, None),
        tank=tank,
    )
    loop.open_lockstep()
    target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)
    loop.submit(SetTarget(target=target, setpoint_id="bench"))
    out: list[dict[str, Any]] = []
    loop.run_lockstep(N_FRAMES * 0.01, on_tick=lambda s: out.append(frame_dict(s)) and None)
    loop.close_lockstep()
    return out


def run(recorded: list[dict[str, Any]], directory: Path, extras: bool) -> dict[str, float]:
    settings = Settings(data_dir=directory)
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base(None))
    ex = recording_extras(settings, tank, arm, settings.controller_gains()) if extras else None
    rec = Recorder(directory / ("extras" if extras else "plain"), extras=ex, queue_size=10**6)
    rec.start()
    assert rec._thread is not None and rec._thread.ident is not None
    clock_id = time.pthread_getcpuclockid(rec._thread.ident)
    cpu0 = time.clock_gettime(clock_id)
    t0 = time.perf_counter()
    for frame in recorded:
        rec.submit(frame)
    submit_s = time.perf_counter() - t0
    # Done when nothing more is written for a second (extras add messages of their own).
    last, still = -1, time.monotonic()
    while time.monotonic() - still < 1.0:
        time.sleep(0.05)
        if rec.written != last:
            last, still = rec.written, time.monotonic()
    cpu_s = time.clock_gettime(clock_id) - cpu0
    rec.stop()
    assert rec.path is not None
    n = len(recorded)
    return {
        "submit_us_per_snapshot": round(1e6 * submit_s / n, 2),
        "writer_cpu_us_per_snapshot": round(1e6 * cpu_s / n, 1),
        "writer_core_fraction_at_100hz": round(100 * cpu_s / n, 4),
        "file_bytes_per_s_at_100hz": round(rec.path.stat().st_size / (n / 100.0)),
        "written": rec.written,
        "errors": rec.errors,
    }


def main() -> None:
    recorded = frames()
    with tempfile.TemporaryDirectory() as tmp:
        plain = run(recorded, Path(tmp), extras=False)
        extras = run(recorded, Path(tmp), extras=True)
    print(
        json.dumps(
            {
                "bench": "recording",
                "frames": len(recorded),
                "machine": platform.processor() or platform.machine(),
                "plain": plain,
                "with_foxglove_extras": extras,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
