"""Headless runs on the simulator: one setpoint (``simulate``) or many (``campaign``).

Both run the console's control loop (:class:`server.loop.ControlLoop`) in lock-step
against :class:`hardware.sim.SimulatedArm`, as fast as the CPU allows.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt

from controller.errors import InvalidTargetError, UnreachableTargetError
from controller.impedance import Gains, Stage, Transition, gains_for
from controller.model import ArmModel
from controller.tank import Tank, load_tank
from controller.target import Target, point_target, wall_target
from hardware.backend import ArmBackend
from hardware.clock import Clock, LockstepClock, RealTimeClock
from hardware.servos import SERVOS, ServoError
from hardware.sim import SimConfig, SimulatedArm
from server.loop import ControlLoop, LoopState, SetTarget, Snapshot

#: Reach of the small stroke around the latch point (report, section 1) [m].
SMALL_STROKE_REACH_M = 0.10


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """One headless run.

    Attributes:
        wall: Wall name, with ``u_m``/``v_m``; or ``None`` with ``point_m``.
        u_m: Wall coordinate [m].
        v_m: Wall coordinate [m].
        point_m: Tank-frame point on a wall [m] (instead of wall + u, v).
        normal: Inward normal given with ``point_m`` (optional).
        mode: ``seed`` or ``improved``.
        integral: Integral action on (off = the report's PD).
        gravity: Gravity compensation on.
        duration_s: Longest simulated time [s].
        settle_s: Time to keep running after the magnet latched [s].
        period_s: Control period [s].
        seed: Seed of the simulated arm's deviations from the URDF.
        carriage_m: Carriage position along the rail [m]; ``None`` = the tank's default.
        tank_path: Tank file; ``None`` = the packaged compartment.
        sim: Simulator configuration overrides (``seed`` is taken from above).
        backend: ``sim`` (in-process, lock-step) or ``dynamixel`` (the real driver on a
            serial port, e.g. the emulated bus of ``roboship emulate-bus``, real time).
        port: Serial device for ``dynamixel``.
        baud: Baud rate for ``dynamixel`` (``None``: the hardware file's).
        hardware_path: Hardware file for ``dynamixel`` (``None``: the packaged one).
    """

    wall: str | None = None
    u_m: float = math.nan
    v_m: float = math.nan
    point_m: tuple[float, float, float] | None = None
    normal: tuple[float, float, float] | None = None
    mode: str = "improved"
    integral: bool = True
    gravity: bool = True
    duration_s: float = 30.0
    settle_s: float = 3.0
    period_s: float = 0.01
    seed: int = 0
    carriage_m: float | None = None
    tank_path: str | None = None
    sim: SimConfig = field(default_factory=SimConfig)
    backend: str = "sim"
    port: str | None = None
    baud: int | None = None
    hardware_path: str | None = None


@dataclass
class _Watch:
    t_margin: float | None = None
    t_latched: float | None = None
    max_abs_torque: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(6))
    faults: list[dict[str, Any]] = field(default_factory=list)
    errors_seen: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(7, np.int64))
    last: Snapshot | None = None
    speeds_after_latch: list[float] = field(default_factory=list)


def build(
    scenario: Scenario,
) -> tuple[Tank, ArmModel, Target]:
    """Load the world and validate the setpoint (raises the typed target errors)."""
    tank = load_tank(scenario.tank_path)
    arm = ArmModel.load(T_world_base=tank.T_world_base(scenario.carriage_m))
    data = arm.create_data()
    if scenario.wall is not None:
        target = wall_target(tank, arm, data, scenario.wall, scenario.u_m, scenario.v_m)
    elif scenario.point_m is not None:
        target = point_target(tank, arm, data, scenario.point_m, scenario.normal)
    else:
        raise InvalidTargetError("give a wall with u, v or a point on a wall", field="target")
    return tank, arm, target


def run_scenario(
    scenario: Scenario,
    *,
    gains: Gains | None = None,
    trace: TextIO | None = None,
    prepared: tuple[Tank, ArmModel, Target] | None = None,
) -> dict[str, Any]:
    """Run one setpoint to the end and summarise it (the ``simulate --json`` object)."""
    tank, arm, target = prepared if prepared is not None else build(scenario)
    gains = gains or gains_for(scenario.mode, integral=scenario.integral, gravity=scenario.gravity)
    sim: SimulatedArm | None = None
    backend: ArmBackend
    clock: Clock
    if scenario.backend == "dynamixel":
        from hardware.config import load_hardware_config
        from hardware.dynamixel.driver import DynamixelArm

        clock = RealTimeClock()
        backend = DynamixelArm(
            load_hardware_config(scenario.hardware_path),
            port=scenario.port,
            baud=scenario.baud,
            clock=clock,
        )
    elif scenario.backend == "sim":
        clock = LockstepClock()
        config = SimConfig(**{**scenario.sim.__dict__, "seed": scenario.seed})
        sim = SimulatedArm(clock, tank=tank, nominal=arm, config=config)
        backend = sim
    else:
        raise InvalidTargetError("must be 'sim' or 'dynamixel'", field="backend")
    loop = ControlLoop(
        backend,
        arm,
        gains,
        clock,
        scenario.period_s,
        backend_name=scenario.backend,
        park_on_shutdown=False,
    )
    loop.open_lockstep()
    try:
        return _run(scenario, loop, sim, target, trace)
    finally:
        loop.close_lockstep()


def _run(
    scenario: Scenario,
    loop: ControlLoop,
    sim: SimulatedArm | None,
    target: Target,
    trace: TextIO | None,
) -> dict[str, Any]:
    gains = loop.gains
    loop.submit(SetTarget(target=target, setpoint_id="simulate"))
    watch = _Watch()
    transitions: list[Transition] = []
    writer = csv.writer(trace) if trace is not None else None
    if writer is not None:
        writer.writerow(
            ["t_s", "stage", "position_error_m", "orientation_error_deg"]
            + [f"q{j + 1}_rad" for j in range(6)]
            + [f"tau{j + 1}_nm" for j in range(6)]
            + [f"temp_{s.name.replace(' ', '_')}_c" for s in SERVOS]
        )

    def on_tick(rec: Snapshot) -> bool:
        d, reading = rec.diagnostics, rec.reading
        if d is None or reading is None:
            return rec.state is not LoopState.RUNNING  # stopped, faulted: the run is over
        t = reading.t_s
        watch.last = rec
        if d.transition is not None:
            transitions.append(d.transition)
        if d.within_margin and watch.t_margin is None:
            watch.t_margin = t
        np.maximum(watch.max_abs_torque, np.abs(d.tau_total_nm), out=watch.max_abs_torque)
        new_bits = reading.errors & ~watch.errors_seen
        for i in np.flatnonzero(new_bits):
            watch.faults.append(
                {
                    "t_s": round(t, 3),
                    "servo": SERVOS[i].name,
                    "errors": [e.name for e in ServoError if e and e & int(new_bits[i])],
                }
            )
        watch.errors_seen |= reading.errors
        if writer is not None:
            writer.writerow(
                [
                    f"{t:.3f}",
                    d.stage.value,
                    f"{d.position_error_m:.5f}",
                    f"{math.degrees(d.orientation_error_rad):.3f}",
                ]
                + [f"{x:.5f}" for x in reading.q_rad]
                + [f"{x:.4f}" for x in d.tau_total_nm]
                + [f"{x:.0f}" for x in reading.temperature_c]
            )
        on_wall = sim.truth().latched if sim is not None else reading.magnet_on
        if d.stage is Stage.COMPLIANT and watch.t_latched is None and on_wall:
            watch.t_latched = t
        if watch.t_latched is not None:
            watch.speeds_after_latch.append(float(np.max(np.abs(reading.dq_rad_s))))
            return t - watch.t_latched >= scenario.settle_s
        return False

    loop.run_lockstep(scenario.duration_s, on_tick=on_tick)
    last = watch.last
    assert last is not None and last.diagnostics is not None and last.reading is not None
    d = last.diagnostics
    latch_offset: float | None = None
    collisions: list[Any] = []
    if sim is not None:
        truth = sim.truth()
        latched = truth.latched
        if latched:
            latch_offset = float(np.linalg.norm(truth.p_tool_world_m - target.p_wall_world_m))
        collisions = sim.collision_log
    else:
        # No ground truth on a real bus: latched = the magnet is on in the compliant stage.
        latched = bool(last.magnet_on and d.stage is Stage.COMPLIANT)
    speeds = watch.speeds_after_latch
    return {
        "target": {
            "wall": target.wall,
            "u_m": target.u_m,
            "v_m": target.v_m,
            "p_world_m": [round(float(x), 4) for x in target.p_wall_world_m],
        },
        "mode": gains.mode,
        "integral": gains.integral_enabled,
        "gravity_compensation": gains.gravity_compensation,
        "seed": scenario.seed,
        "reached": watch.t_margin is not None,
        "time_to_margin_s": None if watch.t_margin is None else round(watch.t_margin, 3),
        "final_position_error_m": round(d.position_error_m, 4),
        "final_orientation_error_deg": round(math.degrees(d.orientation_error_rad), 2),
        "latched": latched,
        "time_to_latch_s": None if watch.t_latched is None else round(watch.t_latched, 3),
        "position_error_after_latch_m": round(d.position_error_m, 4) if latched else None,
        "latch_offset_from_setpoint_m": None if latch_offset is None else round(latch_offset, 4),
        "latch_within_small_stroke": None
        if latch_offset is None
        else bool(latch_offset <= SMALL_STROKE_REACH_M),
        "stable_after_latch": None
        if not speeds
        else bool(
            max(speeds[len(speeds) // 2 :]) <= max(max(speeds[: len(speeds) // 2] or [0.0]), 0.05)
        ),
        "stages": [
            {"stage": tr.stage.value, "t_s": round(tr.t_s, 3), "reason": tr.reason}
            for tr in transitions
        ],
        "max_abs_torque_nm": [round(float(x), 3) for x in watch.max_abs_torque],
        "faults": watch.faults,
        "collisions": [
            {
                "t_s": round(c.t_s, 3),
                "link": c.link,
                "obstacle": c.obstacle,
                "depth_m": round(c.depth_m, 4),
            }
            for c in collisions
        ],
        "backend": scenario.backend,
        "ground_truth": sim is not None,
        "max_temperature_c": [float(x) for x in last.reading.temperature_c],
        "simulated_s": round(last.reading.t_s, 3),
    }


def draw_reachable_points(
    n: int, seed: int, *, tank: Tank, arm: ArmModel, max_attempts: int = 2000
) -> list[Target]:
    """``n`` wall setpoints drawn uniformly over the walls' areas and kept if reachable."""
    rng = np.random.default_rng(seed)
    data = arm.create_data()
    areas = np.array([w.size_u_m * w.size_v_m for w in tank.walls])
    found: list[Target] = []
    for _ in range(max_attempts):
        if len(found) == n:
            break
        wall = tank.walls[int(rng.choice(len(tank.walls), p=areas / areas.sum()))]
        u, v = float(rng.uniform(0, wall.size_u_m)), float(rng.uniform(0, wall.size_v_m))
        try:
            found.append(wall_target(tank, arm, data, wall.name, u, v))
        except (InvalidTargetError, UnreachableTargetError):
            continue
    if len(found) < n:
        raise UnreachableTargetError(
            f"found only {len(found)} reachable wall points in {max_attempts} draws",
            residual_m=math.nan,
            residual_rad=math.nan,
        )
    return found


def run_campaign(
    n: int,
    seed: int,
    *,
    mode: str = "improved",
    integral: bool = True,
    gravity: bool = True,
    duration_s: float = 30.0,
    tank_path: str | Path | None = None,
) -> dict[str, Any]:
    """``n`` reachable wall points, each run from the parked pose; aggregate figures."""
    tank = load_tank(tank_path)
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    targets = draw_reachable_points(n, seed, tank=tank, arm=arm)
    gains = gains_for(mode, integral=integral, gravity=gravity)
    runs = []
    for k, target in enumerate(targets):
        scenario = Scenario(
            wall=target.wall,
            u_m=target.u_m,
            v_m=target.v_m,
            mode=mode,
            duration_s=duration_s,
            seed=seed * 1000 + k,
        )
        runs.append(run_scenario(scenario, gains=gains, prepared=(tank, arm, target)))
    times = [r["time_to_margin_s"] for r in runs if r["time_to_margin_s"] is not None]
    overloads = sum(any("OVERLOAD" in f["errors"] for f in r["faults"]) for r in runs)
    overheats = sum(any("OVERHEATING" in f["errors"] for f in r["faults"]) for r in runs)
    return {
        "mode": mode,
        "n": n,
        "seed": seed,
        "integral": integral,
        "gravity_compensation": gravity,
        "reached_fraction": round(sum(r["reached"] for r in runs) / n, 3),
        "latched_fraction": round(sum(r["latched"] for r in runs) / n, 3),
        "median_time_to_margin_s": None if not times else round(float(np.median(times)), 3),
        "worst_time_to_margin_s": None if len(times) < n else round(max(times), 3),
        "runs_with_overload": overloads,
        "runs_with_overheat": overheats,
        "runs_with_collision": sum(bool(r["collisions"]) for r in runs),
        "runs": [
            {
                k: r[k]
                for k in (
                    "target",
                    "reached",
                    "time_to_margin_s",
                    "latched",
                    "final_position_error_m",
                    "faults",
                    "collisions",
                )
            }
            for r in runs
        ],
    }
