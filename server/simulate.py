"""Headless runs on the simulator: one setpoint (``simulate``), many (``campaign``), or
a mission (points visited one after the other with a dwell, :func:`run_mission`).

All run the console's control loop (:class:`server.loop.ControlLoop`) in lock-step
against :class:`hardware.sim.SimulatedArm`, as fast as the CPU allows.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt

from controller.avoidance import Obstacles
from controller.errors import InvalidTargetError, UnreachableTargetError
from controller.impedance import Gains, Stage, Transition, default_rate_hz, gains_for
from controller.model import ArmModel
from controller.stand import StandFinder, StopPlan, plan_stops
from controller.tank import Tank, load_tank
from controller.target import (
    SMALL_STROKE_REACH_M,
    Target,
    point_target,
    solid_wall_point,
    wall_target,
)
from hardware.carriage import SIM_CARRIAGE_SPEED_M_S
from hardware.clock import Clock, LockstepClock, RealTimeClock
from hardware.servos import SERVOS, ServoError
from hardware.sim import SimConfig, SimulatedArm
from server.backends import build_backend, build_carriage_drive
from server.loop import ControlLoop, LoopState, SetTarget, Snapshot
from server.mission_run import MissionRun, PlannedPoint
from server.mission_stops import plan_info
from server.planning import Planner, default_enabled
from server.progress import Progress
from server.verdicts import Outcome, PointOutcome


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
        period_s: Control period [s]; ``None``: the mode's (16 Hz in ``seed``, 100 Hz in
            ``improved``: :func:`controller.impedance.default_rate_hz`).
        seed: Seed of the simulated arm's deviations from the URDF.
        carriage_m: Carriage position along the rail [m]; ``None`` = the tank's default.
        tank_path: Tank file; ``None`` = the packaged compartment.
        sim: Simulator configuration overrides (``seed`` is taken from above).
        backend: ``sim`` (in-process, lock-step) or ``dynamixel`` (the real driver on a
            serial port, e.g. the emulated bus of ``roboship emulate-bus``, real time).
        port: Serial device for ``dynamixel``.
        baud: Baud rate for ``dynamixel`` (``None``: the hardware file's).
        hardware_path: Hardware file for ``dynamixel`` (``None``: the packaged one).
        avoidance: Obstacle avoidance on/off; ``None``: the mode's default.
        redundancy: Null-space task on/off; ``None``: the mode's default.
        load_sharing: Load sharing with the wall once latched; ``None``: the mode's
            default.
        planner: Global planning (:mod:`server.planning`): the setpoint is planned from
            the arm's start pose before the run (a refusal if there is no collision-free
            path) and followed; a stall gets one replan. ``None``: on in ``improved``
            mode, off in ``seed`` mode.
        plan_budget_s: The planner's wall-clock budget [s] (searches, and the park path's
            search a quarter of it); ``None``: the console's. A budget that never binds
            leaves the state-check cap as the only end of a search, so the run does not
            depend on how fast the machine is (``campaign`` runs so).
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
    period_s: float | None = None
    seed: int = 0
    carriage_m: float | None = None
    tank_path: str | None = None
    sim: SimConfig = field(default_factory=SimConfig)
    backend: str = "sim"
    port: str | None = None
    baud: int | None = None
    hardware_path: str | None = None
    avoidance: bool | None = None
    redundancy: bool | None = None
    load_sharing: bool | None = None
    planner: bool | None = None
    plan_budget_s: float | None = None

    def planner_enabled(self) -> bool:
        """Whether this run plans (the option, or the mode's default)."""
        return default_enabled(self.mode) if self.planner is None else self.planner

    def control_period_s(self) -> float:
        """The period the run controls at [s]: ``period_s``, or the mode's."""
        return 1.0 / default_rate_hz(self.mode) if self.period_s is None else self.period_s

    def gains(self) -> Gains:
        """The controller gains this scenario asks for."""
        return gains_for(
            self.mode,
            integral=self.integral,
            gravity=self.gravity,
            avoidance=self.avoidance,
            redundancy=self.redundancy,
            load_sharing=self.load_sharing,
        )


@dataclass
class _Watch:
    t_margin: float | None = None
    t_latched: float | None = None
    max_abs_torque: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(6))
    faults: list[dict[str, Any]] = field(default_factory=list)
    errors_seen: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(7, np.int64))
    last: Snapshot | None = None
    speeds_after_latch: list[float] = field(default_factory=list)
    abs_torque_sum: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(6))
    ticks: int = 0
    min_clearance_m: float | None = None
    waypoints: int = 0
    max_temperature_c: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(7))
    stalled: dict[str, Any] | None = None
    error_at_switch_m: float | None = None
    max_error_after_switch_m: float | None = None
    error_rise_m: float = 0.0
    last_error_m: float | None = None
    initial_error_m: float | None = None
    j2_opposed: list[bool] = field(default_factory=list)
    first_t_s: float | None = None

    def observe(self, rec: Snapshot) -> None:
        """Accumulate the figures every run reports (torques, clearance, temperatures)."""
        d, reading = rec.diagnostics, rec.reading
        if d is None or reading is None:
            return
        self.last = rec
        self.ticks += 1
        if self.first_t_s is None:
            self.first_t_s = reading.t_s
        np.maximum(self.max_abs_torque, np.abs(d.tau_total_nm), out=self.max_abs_torque)
        self.abs_torque_sum += np.abs(d.tau_total_nm)
        np.maximum(self.max_temperature_c, reading.temperature_c, out=self.max_temperature_c)
        if d.min_clearance_m is not None:
            c = d.min_clearance_m
            self.min_clearance_m = (
                c if self.min_clearance_m is None else min(c, self.min_clearance_m)
            )
        self.waypoints = max(self.waypoints, d.waypoint_count)
        if self.initial_error_m is None:
            self.initial_error_m = d.position_error_m
        if d.stage is Stage.INTEGRATE:
            # The report's integral conflict (figures 10-11): on joint 2 the position and
            # orientation parts of the task-space integral push opposite ways.
            self.j2_opposed.append(
                bool(d.tau_integral_position_nm[1] * d.tau_integral_orientation_nm[1] < 0.0)
            )
        if d.stage is Stage.COMPLIANT:
            if self.error_at_switch_m is None:
                self.error_at_switch_m = d.position_error_m
            self.max_error_after_switch_m = max(
                self.max_error_after_switch_m or 0.0, d.position_error_m
            )
        elif self.error_at_switch_m is None:
            # Up to the switch, every rise of the error (a sag, a swing, an overshoot): a
            # smooth approach only closes in, and scores 0.
            if self.last_error_m is not None:
                self.error_rise_m += max(d.position_error_m - self.last_error_m, 0.0)
            self.last_error_m = d.position_error_m
        new_bits = reading.errors & ~self.errors_seen
        for i in np.flatnonzero(new_bits):
            self.faults.append(
                {
                    "t_s": round(reading.t_s, 3),
                    "servo": SERVOS[i].name,
                    "errors": [e.name for e in ServoError if e and e & int(new_bits[i])],
                }
            )
        self.errors_seen |= reading.errors

    def figures(self) -> dict[str, Any]:
        """The accumulated figures, JSON-able."""
        mean = self.abs_torque_sum / max(self.ticks, 1)
        return {
            "max_abs_torque_nm": [round(float(x), 3) for x in self.max_abs_torque],
            "mean_abs_torque_nm": [round(float(x), 3) for x in mean],
            "min_clearance_m": None
            if self.min_clearance_m is None
            else round(self.min_clearance_m, 4),
            "max_temperature_c": [float(x) for x in self.max_temperature_c],
        }


def build(
    scenario: Scenario,
) -> tuple[Tank, ArmModel, Target]:
    """Load the world and validate the setpoint (raises the typed target errors; with
    avoidance on and no planner, a setpoint reachable only through a collision in the poses
    tried is unreachable; with the planner, its goal branches decide, in the run)."""
    tank = load_tank(scenario.tank_path)
    arm = ArmModel.load(T_world_base=tank.T_world_base(scenario.carriage_m))
    data = arm.create_data()
    obstacles = (
        Obstacles.from_tank(tank, scenario.carriage_m)
        if scenario.gains().avoidance_enabled and not scenario.planner_enabled()
        else None
    )
    if scenario.wall is not None:
        target = wall_target(
            tank, arm, data, scenario.wall, scenario.u_m, scenario.v_m, obstacles=obstacles
        )
    elif scenario.point_m is not None:
        target = point_target(
            tank, arm, data, scenario.point_m, scenario.normal, obstacles=obstacles
        )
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
    gains = gains or scenario.gains()
    if scenario.backend not in ("sim", "dynamixel"):
        raise InvalidTargetError("must be 'sim' or 'dynamixel'", field="backend")
    # The simulator runs in lock-step, as fast as the CPU allows; a real bus in real time.
    clock: Clock = LockstepClock() if scenario.backend == "sim" else RealTimeClock()
    backend = build_backend(
        scenario.backend,
        clock=clock,
        tank=tank,
        arm=arm,
        sim=replace(scenario.sim, seed=scenario.seed),
        hardware_file=scenario.hardware_path,
        port=scenario.port,
        baud=scenario.baud,
        carriage_m=scenario.carriage_m,
    )
    sim = backend if isinstance(backend, SimulatedArm) else None
    budget: dict[str, Any] = {}
    if scenario.plan_budget_s is not None:
        from controller.planner import PlannerLimits  # OMPL: loaded only where one plans

        budget = {
            "time_budget_s": scenario.plan_budget_s,
            "limits": PlannerLimits(park_budget_s=scenario.plan_budget_s / 4.0),
        }
    planner = (
        Planner(arm, tank, scenario.carriage_m, seed=scenario.seed, **budget)
        if scenario.planner_enabled()
        else None
    )
    loop = ControlLoop(
        backend,
        arm,
        gains,
        clock,
        scenario.control_period_s(),
        backend_name=scenario.backend,
        park_on_shutdown=False,
        obstacles=Obstacles.from_tank(tank, scenario.carriage_m),
        planner=planner,
    )
    try:
        first = loop.open_lockstep()
        try:
            if planner is not None:
                # Proved feasible before anything moves, from the pose the arm is in.
                assert first.reading is not None
                target = planner.plan(target, first.reading.q_rad)
            return _run(scenario, loop, sim, target, trace)
        finally:
            loop.close_lockstep()
    finally:
        if planner is not None:
            planner.close()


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
        watch.observe(rec)
        if d.transition is not None:
            transitions.append(d.transition)
        if rec.stalled is not None:
            # The loop's verdict: it gave up on the setpoint and holds. The run ends here.
            watch.stalled = rec.stalled
            transitions.append(rec.transitions[-1])
            return True
        if d.within_margin and watch.t_margin is None:
            watch.t_margin = t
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
    plan_events = [e for e in loop.events_since(0)[1] if e.get("type") == "plan"]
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
        **options_of(gains),
        "seed": scenario.seed,
        "rate_hz": round(1.0 / scenario.control_period_s(), 3),
        # Ticks per second of the run's own clock: the rate asked for on the simulator;
        # on a real (or emulated) bus whatever the bus let the loop keep up.
        "achieved_rate_hz": None
        if watch.first_t_s is None or last.reading.t_s <= watch.first_t_s
        else round((watch.ticks - 1) / (last.reading.t_s - watch.first_t_s), 2),
        "reached": watch.t_margin is not None,
        "time_to_margin_s": None if watch.t_margin is None else round(watch.t_margin, 3),
        "stalled": None
        if watch.stalled is None
        else {k: watch.stalled[k] for k in ("t_s", "cause", "detail", "joint", "pair")},
        "final_position_error_m": round(d.position_error_m, 4),
        "final_orientation_error_deg": round(math.degrees(d.orientation_error_rad), 2),
        "latched": latched,
        "time_to_latch_s": None if watch.t_latched is None else round(watch.t_latched, 3),
        "position_error_after_latch_m": round(d.position_error_m, 4) if latched else None,
        "position_error_at_switch_m": None
        if watch.error_at_switch_m is None
        else round(watch.error_at_switch_m, 4),
        "max_position_error_after_switch_m": None
        if watch.max_error_after_switch_m is None
        else round(watch.max_error_after_switch_m, 4),
        "initial_position_error_m": None
        if watch.initial_error_m is None
        else round(watch.initial_error_m, 4),
        "error_rise_to_switch_m": round(watch.error_rise_m, 4),
        "j2_integral_opposed_late": None
        if not watch.j2_opposed
        else round(float(np.mean(watch.j2_opposed[len(watch.j2_opposed) // 2 :])), 3),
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
        **watch.figures(),
        "waypoints": watch.waypoints,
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
        "planned": target.plan is not None,
        "plan": None if target.plan is None else target.plan.summary(),
        "plan_time_s": None if target.plan is None else round(target.plan.plan_time_s, 4),
        "planned_min_clearance_m": None
        if target.plan is None
        else round(target.plan.min_clearance_m, 4),
        "replans": [
            {k: e.get(k) for k in ("t_s", "outcome", "reason")}
            for e in plan_events
            if e.get("purpose") == "replan" and e.get("outcome") != "planning"
        ],
        "backend": scenario.backend,
        "ground_truth": sim is not None,
        "final_temperature_c": [float(x) for x in last.reading.temperature_c],
        "simulated_s": round(last.reading.t_s, 3),
    }


def options_of(gains: Gains) -> dict[str, bool]:
    """The optional controller terms of ``gains``, as summaries name them."""
    return {
        "avoidance": gains.avoidance_enabled,
        "redundancy": gains.redundancy_enabled,
        "load_sharing": gains.load_sharing_enabled,
    }


#: Candidates ``draw_reachable_points`` tries before it gives up.
DRAW_MAX_ATTEMPTS = 2000


def reachable_candidates(
    seed: int, *, tank: Tank, max_attempts: int = DRAW_MAX_ATTEMPTS
) -> list[tuple[str, float, float]]:
    """The ``(wall, u, v)`` candidates :func:`draw_reachable_points` tries, in its order:
    uniform over the walls' areas. Its random draws do not depend on which candidates are
    reachable, so the candidates can be checked in any order, or in parallel
    (``campaign --jobs``), and the first ``n`` reachable ones are the same points."""
    rng = np.random.default_rng(seed)
    areas = np.array([w.size_u_m * w.size_v_m for w in tank.walls])
    out = []
    for _ in range(max_attempts):
        wall = tank.walls[int(rng.choice(len(tank.walls), p=areas / areas.sum()))]
        u, v = float(rng.uniform(0, wall.size_u_m)), float(rng.uniform(0, wall.size_v_m))
        out.append((wall.name, u, v))
    return out


def too_few_reachable(found: int, max_attempts: int = DRAW_MAX_ATTEMPTS) -> UnreachableTargetError:
    """The refusal of a draw that found only ``found`` reachable points."""
    return UnreachableTargetError(
        f"found only {found} reachable wall points in {max_attempts} draws",
        residual_m=math.nan,
        residual_rad=math.nan,
    )


def draw_reachable_points(
    n: int, seed: int, *, tank: Tank, arm: ArmModel, max_attempts: int = DRAW_MAX_ATTEMPTS
) -> list[Target]:
    """``n`` wall setpoints drawn uniformly over the walls' areas and kept if reachable
    (the first ``n`` of :func:`reachable_candidates` that :func:`wall_target` accepts)."""
    data = arm.create_data()
    found: list[Target] = []
    for wall, u, v in reachable_candidates(seed, tank=tank, max_attempts=max_attempts):
        if len(found) == n:
            break
        try:
            found.append(wall_target(tank, arm, data, wall, u, v))
        except (InvalidTargetError, UnreachableTargetError):
            continue
    if len(found) < n:
        raise too_few_reachable(len(found), max_attempts)
    return found


#: The option sets ``campaign --compare`` runs, by name: (avoidance, redundancy, load sharing).
OPTION_SETS: dict[str, tuple[bool, bool, bool]] = {
    "plain": (False, False, False),
    "avoidance": (True, False, False),
    "redundancy": (False, True, False),
    "load_sharing": (False, False, True),
    "all": (True, True, True),
}


def _j2_overheated(faults: list[dict[str, Any]]) -> bool:
    return any(f["servo"].startswith("J2") and "OVERHEATING" in f["errors"] for f in faults)


def draw_uniform_points(n: int, seed: int, *, tank: Tank) -> list[tuple[str, float, float]]:
    """``n`` wall points drawn uniformly over the walls' areas, not filtered at all (some
    are in a manhole, out of reach or reachable only through a collision)."""
    rng = np.random.default_rng(seed)
    areas = np.array([w.size_u_m * w.size_v_m for w in tank.walls])
    out = []
    for _ in range(n):
        wall = tank.walls[int(rng.choice(len(tank.walls), p=areas / areas.sum()))]
        out.append(
            (wall.name, float(rng.uniform(0, wall.size_u_m)), float(rng.uniform(0, wall.size_v_m)))
        )
    return out


#: How ``campaign`` draws its points: ``reachable`` keeps only IK-reachable ones (as it
#: always did), ``uniform`` draws over all walls and lets the console refuse.
DRAWS = ("reachable", "uniform")


def _draw(
    n: int, seed: int, *, draw: str, tank: Tank, arm: ArmModel
) -> list[tuple[str, float, float]]:
    if draw == "uniform":
        return draw_uniform_points(n, seed, tank=tank)
    return [(t.wall, t.u_m, t.v_m) for t in draw_reachable_points(n, seed, tank=tank, arm=arm)]


def draw_campaign_points(
    n: int,
    seed: int,
    *,
    draw: str = "reachable",
    tank_path: str | Path | None = None,
    carriage: float | str | None = None,
) -> list[tuple[str, float, float]]:
    """The ``(wall, u, v)`` points ``campaign`` draws from ``seed`` (``draw``: :data:`DRAWS`;
    ``reachable`` from the carriage's position, the tank's for ``None`` and ``auto``)."""
    if draw not in DRAWS:
        raise InvalidTargetError(f"must be one of {', '.join(DRAWS)}", field="draw")
    tank = load_tank(tank_path)
    fixed_m = None if carriage is None or carriage == "auto" else float(carriage)
    arm = ArmModel.load(T_world_base=tank.T_world_base(fixed_m))
    return _draw(n, seed, draw=draw, tank=tank, arm=arm)


def _refusal_kind(reason: str) -> str:
    """A short key for a refusal's reason (``campaign``'s ``refusals_by_reason``)."""
    text = reason.lower()
    for key, words in (
        ("opening", ("opening", "manhole")),
        ("no_path", ("no collision-free path", "no path")),
        ("collision", ("collision", "collides")),
        ("out_of_reach", ("out of reach", "no ik branch", "within the joint limits")),
    ):
        if any(w in text for w in words):
            return key
    return "other"


@dataclass
class _PointFigures:
    """What ``simulate`` measures per point beside the verdict (ground truth)."""

    collisions: set[tuple[str, str]] = field(default_factory=set)
    dwell_torque: list[float] = field(default_factory=list)
    t_latched_truth: float | None = None


def _campaign_by_stop(
    drawn: list[tuple[str, float, float]],
    finder: StandFinder,
    *,
    n: int,
    seed: int,
    draw: str,
    planning: bool,
    gains: Gains,
    tank: Tank,
    arm: ArmModel,
    dwell_s: float,
    point_timeout_s: float,
    sim: SimConfig,
    progress: bool = False,
) -> dict[str, Any]:
    """``campaign --mission --carriage auto``: the drawn points by carriage stop, then one
    mission over those some stop reaches, stop by stop."""
    rejected: list[dict[str, Any]] = []
    on_walls = []
    for w, u, v in drawn:
        try:
            solid_wall_point(tank, w, u, v)
        except InvalidTargetError as exc:  # in an opening or at its rim, say
            rejected.append({"target": {"wall": w, "u_m": u, "v_m": v}, "reason": str(exc)})
            continue
        on_walls.append((w, u, v))
    drawn = on_walls
    t0 = time.perf_counter()
    plan = plan_stops(finder, drawn, tank.carriage.position_m)
    plan_s = time.perf_counter() - t0
    rejected += [
        {"target": {"wall": w, "u_m": u, "v_m": v}, "reason": plan.reasons[i]}
        for i, (w, u, v) in enumerate(drawn)
        if plan.stop_of[i] is None
    ]
    kept = [i for i in range(len(drawn)) if plan.stop_of[i] is not None]
    targets = []
    for i in kept:
        stop = plan.stop_of[i]
        assert stop is not None
        mounted = finder.stop(stop)
        w, u, v = drawn[i]
        targets.append(wall_target(tank, mounted.arm, mounted.data, w, u, v))
    # The plan over the kept points only (their indices renumbered).
    renumber = {i: k for k, i in enumerate(kept)}
    kept_plan = replace(
        plan,
        stop_of=tuple(plan.stop_of[i] for i in kept),
        order=tuple(renumber[i] for i in plan.order),
        reasons=tuple(plan.reasons[i] for i in kept),
        plan_time_s=tuple(plan.plan_time_s[i] for i in kept),
    )
    mission_planner = Planner(arm, tank, seed=seed) if planning else None
    try:
        result = run_mission(
            targets,
            gains=gains,
            tank=tank,
            arm=arm,
            dwell_s=dwell_s,
            point_timeout_s=point_timeout_s,
            seed=seed,
            sim=sim,
            planner=mission_planner,
            by_stop=kept_plan,
            progress=progress,
        )
    finally:
        if mission_planner is not None:
            mission_planner.close()
    return {
        "n": n,
        "seed": seed,
        "draw": draw,
        "carriage": "auto",
        "planner": planning,
        "rejected": len(rejected),
        "rejected_targets": rejected,
        "stop_plan": plan_info(kept_plan, [dwell_s] * len(targets)),
        "stop_plan_time_s": round(plan_s, 1),
        **result,
    }


def run_mission(
    targets: list[Target],
    *,
    gains: Gains,
    tank: Tank,
    arm: ArmModel,
    dwell_s: float,
    point_timeout_s: float = 30.0,
    period_s: float | None = None,
    seed: int = 0,
    sim: SimConfig | None = None,
    carriage_m: float | None = None,
    planner: Planner | None = None,
    by_stop: StopPlan | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Visit ``targets`` in order in one lock-step run with the console's own mission
    runner (:class:`server.mission_run.MissionRun`): send the setpoint, wait for the latch
    (at most ``point_timeout_s``), stay latched ``dwell_s``, release, next. The servos'
    heat carries over.

    ``by_stop``: the targets' plan by carriage stop (:func:`controller.stand.plan_stops`;
    ``targets`` then resolved each at its stop, ``arm`` mounted at ``by_stop.start_m``):
    visited stop by stop, the arm parked and the simulated carriage moved between stops.

    ``progress``: points done/total and an ETA on stderr (:class:`server.progress.Progress`).
    ``period_s``: the control period [s] (``None``: the mode's rate).

    The mission ends early if the loop refuses a point (a servo at its limit) or stops
    (a servo shut down: an overheat or an overload puts it in a protective stop).

    Returns:
        The summary: per point (reached, latched, stalled, refused, time to latch,
        collisions, joint 2's mean |torque| while latched) and for the mission (faults,
        J2 overheat, peak temperatures, collisions, simulated time).
    """
    if period_s is None:
        period_s = 1.0 / default_rate_hz(gains.mode)
    clock = LockstepClock()
    config = replace(sim or SimConfig(), seed=seed)
    if by_stop is not None:
        carriage_m = by_stop.start_m
    backend = build_backend(
        "sim", clock=clock, tank=tank, arm=arm, sim=config, carriage_m=carriage_m
    )
    assert isinstance(backend, SimulatedArm)
    loop = ControlLoop(
        backend,
        arm,
        gains,
        clock,
        period_s,
        park_on_shutdown=False,
        obstacles=Obstacles.from_tank(tank, carriage_m),
        planner=planner,  # each point planned from where the arm is when its turn comes
        tank=tank if by_stop is not None else None,
        carriage=None if by_stop is None else build_carriage_drive(backend, tank, carriage_m),
        carriage_m=carriage_m,
    )
    stops: list[float | None] = (
        [None] * len(targets)
        if by_stop is None
        else [by_stop.stop_of[i] for i in range(len(targets))]
    )
    planned = [
        PlannedPoint(
            wall=t.wall, u_m=t.u_m, v_m=t.v_m, dwell_s=dwell_s, target=t, carriage_m=stops[i]
        )
        for i, t in enumerate(targets)
    ]
    run = MissionRun(
        planned,
        point_timeout_s=point_timeout_s,
        order=None if by_stop is None else list(by_stop.order),
    )
    watch = _Watch()
    figures = [_PointFigures() for _ in targets]
    outcomes: dict[int, PointOutcome] = {}
    mark = 0
    budget_s = len(targets) * (point_timeout_s + dwell_s + run.settle_s + 1.0)
    if by_stop is not None:  # each move: the park, the travel, the margin
        budget_s += by_stop.travel_m / SIM_CARRIAGE_SPEED_M_S + by_stop.moves * 60.0
    shown = Progress("mission", len(targets), enabled=progress)
    loop.open_lockstep()
    try:
        shown.__enter__()
        t0 = clock.now()
        for k in range(math.ceil(budget_s / period_s)):
            snap = loop.tick_once()
            watch.observe(snap)
            mark, events = loop.events_since(mark)
            index = run.current_index
            if index is not None:
                fig = figures[index]
                fig.collisions |= {(c["link"], c["obstacle"]) for c in snap.collisions}
                if run.latched and snap.diagnostics is not None:
                    fig.dwell_torque.append(abs(float(snap.diagnostics.tau_total_nm[1])))
                    if fig.t_latched_truth is None and backend.truth().latched:
                        fig.t_latched_truth = snap.t_s
            for command in run.step(snap, events):
                loop.submit(command)
            for outcome in run.take_results():
                outcomes[outcome.index] = outcome
                shown.advance(
                    failed=int(outcome.outcome is not Outcome.REACHED),
                    stage=f"point {outcome.index + 1} {outcome.outcome.value}",
                )
            if run.done:
                loop.tick_once()  # the last command (clear the setpoint)
                break
            clock.sleep_until(t0 + (k + 1) * period_s)
    finally:
        shown.__exit__(None, None, None)
        loop.close_lockstep()
    faults = watch.faults
    visited = [outcomes[i] for i in sorted(outcomes)]
    stopped = run.stopped
    if not run.done:
        stopped = f"the mission did not end within {budget_s:.0f} s"
    return {
        "mode": gains.mode,
        **options_of(gains),
        "rate_hz": round(1.0 / period_s, 3),
        "dwell_s": dwell_s,
        "points_total": len(targets),
        "points_visited": len(visited),
        "reached_fraction": round(
            sum(p.time_to_margin_s is not None for p in visited) / len(targets), 3
        ),
        "latched_fraction": round(
            sum(p.time_to_latch_s is not None for p in visited) / len(targets), 3
        ),
        "stalled": sum(p.outcome is Outcome.STALLED for p in visited),
        "stopped": stopped,
        "faults": faults,
        "j2_overheat": _j2_overheated(faults),
        "runs_with_overheat": int(any("OVERHEATING" in f["errors"] for f in faults)),
        "runs_with_overload": int(any("OVERLOAD" in f["errors"] for f in faults)),
        "runs_with_collision": sum(bool(figures[p.index].collisions) for p in visited),
        "j2_mean_abs_torque_nm": round(float(watch.abs_torque_sum[1] / max(watch.ticks, 1)), 3),
        "j2_max_temperature_c": max(watch.max_temperature_c[1:3].tolist()),
        "simulated_s": round(clock.now(), 3),
        "carriage_moves": run.moves,
        "carriage_travel_m": round(run.travel_m, 3),
        **watch.figures(),
        "points": [_point_summary(p, planned[p.index], figures[p.index]) for p in visited],
    }


def _point_summary(p: PointOutcome, point: PlannedPoint, fig: _PointFigures) -> dict[str, Any]:
    refused = p.detail.removeprefix("refused: ") if p.detail.startswith("refused: ") else None
    return {
        "target": {"wall": point.wall, "u_m": point.u_m, "v_m": point.v_m},
        "carriage_m": point.carriage_m,
        "outcome": p.outcome.value,
        "reached": p.time_to_margin_s is not None,
        "latched": p.time_to_latch_s is not None,
        "stalled": None
        if p.stalled is None
        else {k: p.stalled[k] for k in ("t_s", "cause", "detail")},
        "refused": refused,
        "detail": p.detail,
        "time_to_latch_s": None if p.time_to_latch_s is None else round(p.time_to_latch_s, 3),
        "residual_at_latch_m": None if p.residual_m is None else round(p.residual_m, 4),
        "latch_offset_m": None if p.latch_offset_m is None else round(p.latch_offset_m, 4),
        "collisions": sorted(f"{a}/{b}" for a, b in fig.collisions),
        "j2_mean_abs_torque_latched_nm": None
        if not fig.dwell_torque
        else round(float(np.mean(fig.dwell_torque)), 3),
    }
