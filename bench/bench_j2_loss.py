"""Benchmark: one joint-2 servo lost, in the simulator (issue 18). Prints JSON.

The console's loop (improved gains, avoidance, the global planner in a thread) drives the
simulated arm in lock-step. The J2 master (bus index 1) is shut down by an overheat
injected at 85 °C — the way ``POST /api/sim/fault`` does it — at a chosen moment:

* **approach**: for each of a fixed set of wall points (``draw_reachable_points(n,
  seed)``, the campaign's draw), a first run measures the time to latch; the loss is then
  injected at fractions of it (before the magnet latches), in fresh runs;
* **latched**: the same points, 1 s after the magnet latched;
* **parked**: at the rest pose the console starts in, holding.

After the loss the loop runs ``--after`` seconds. Reported per case: the tool's worst fall
(how far below its height at the loss it went [m]), its largest displacement [m], whether
any link touched an obstacle after the loss (the simulator's link contact), the live
servo's peak temperature and whether it shut down too, and joint 2's load at the end.

Goals: fall ≤ 5 cm and no collision in the approach; ≤ 1 cm latched.

Usage: ``.venv/bin/python bench/bench_j2_loss.py [--n 6] [--seed 1] [--after 10] [--guard]``;
``--pose q1,...,q6`` runs one case from rest at that pose instead. ``--guard``: the
planner's joint-2 guard on (:mod:`controller.j2guard`, the console's
``planner_j2_guard``): points it refuses are reported as skipped, with its reason.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.avoidance import Obstacles
from controller.fold import joint2_load_nm
from controller.impedance import Stage, gains_for
from controller.model import ArmModel
from controller.tank import Tank, load_tank
from controller.target import Target
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.alarms import AlarmKind
from server.loop import ControlLoop, InjectFault, SetTarget, Snapshot
from server.planning import Planner
from server.simulate import draw_reachable_points

LOST, LIVE = 1, 2


@dataclass
class Rig:
    tank: Tank
    arm: ArmModel
    sim: SimulatedArm
    loop: ControlLoop


def make_rig(
    tank: Tank, arm: ArmModel, planner: Planner, seed: int, q_rad: tuple[float, ...] | None = None
) -> Rig:
    clock = LockstepClock()
    config = SimConfig(seed=seed) if q_rad is None else SimConfig(seed=seed, initial_q_rad=q_rad)
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=config)
    loop = ControlLoop(
        sim,
        arm,
        gains_for("improved"),
        clock,
        0.01,
        park_on_shutdown=False,
        obstacles=Obstacles.from_tank(tank),
        planner=planner,
    )
    loop.open_lockstep()
    return Rig(tank=tank, arm=arm, sim=sim, loop=loop)


def latched(s: Snapshot) -> bool:
    return s.stage is Stage.COMPLIANT and s.magnet_on


def time_to_latch(rig: Rig, target: Target, limit_s: float) -> float | None:
    rig.loop.submit(SetTarget(target=target, setpoint_id="p"))
    last = rig.loop.run_lockstep(limit_s, on_tick=latched)
    return None if last is None or not latched(last) else last.t_s


def refusal(rig: Rig) -> str | None:
    """The reason the loop gave for refusing the setpoint, if it did."""
    reasons = [
        str(e.get("reason"))
        for e in rig.loop.events_since(0)[1]
        if e.get("type") == "rejected" and e.get("command") == "setpoint"
    ]
    return reasons[-1] if reasons else None


def lose_and_watch(rig: Rig, after_s: float) -> dict[str, Any]:
    """Inject the loss now, run ``after_s``, and measure."""
    sim, loop = rig.sim, rig.loop
    truth = sim.truth()
    p0 = truth.p_tool_world_m.copy()
    n_log = len(sim.collision_log)
    t_loss = truth.t_s
    worst = {"fall": 0.0, "move": 0.0, "temp": float(sim.read().temperature_c[LIVE])}

    def watch(_: Snapshot) -> None:
        tr = sim.truth()
        worst["fall"] = max(worst["fall"], float(p0[2] - tr.p_tool_world_m[2]))
        worst["move"] = max(worst["move"], float(np.linalg.norm(tr.p_tool_world_m - p0)))
        worst["temp"] = max(worst["temp"], float(sim.read().temperature_c[LIVE]))

    loop.submit(InjectFault(kind="overheat", servo=LOST, value=85.0))
    loop.run_lockstep(after_s, on_tick=watch)
    reading = sim.read()
    hits = sorted({f"{c.link}/{c.obstacle}" for c in sim.collision_log[n_log:]})
    joint2 = [
        a for a in loop.alarms.latched() if a.kind == AlarmKind.JOINT2 and a.source == "J2 pair"
    ]
    q_end = sim.truth().q_rad
    return {
        "t_loss_s": round(t_loss, 2),
        "fall_m": round(max(worst["fall"], 0.0), 4),
        "moved_m": round(worst["move"], 4),
        "collisions": hits,
        "live_servo_peak_c": worst["temp"],
        "live_servo_down": bool(reading.torque_limit[LIVE] <= 0.0),
        "joint2_load_end_nm": round(float(abs(sim.gravity_torque(q_end)[1])), 2),
        "joint2_bound_end_nm": round(joint2_load_nm(rig.arm, rig.arm.create_data(), q_end), 2),
        "mode": loop.joint2.mode.value,
        "fold_source": loop.joint2.fold_source or None,
        "fold_search": loop.joint2.fold_found if loop.joint2.fold_source == "search" else None,
        "q_loss_rad": [round(float(x), 3) for x in truth.q_rad],
        "alarm": joint2[-1].message if joint2 else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=6, help="wall points")
    ap.add_argument("--seed", type=int, default=1, help="seed of the point draw")
    ap.add_argument("--after", type=float, default=10.0, help="seconds watched after the loss")
    ap.add_argument(
        "--fractions", default="0.35,0.7", help="loss moments, as fractions of the time to latch"
    )
    ap.add_argument("--verbose", action="store_true", help="the alarm texts too")
    ap.add_argument(
        "--guard", action="store_true", help="the planner's joint-2 guard on (planner_j2_guard)"
    )
    ap.add_argument(
        "--pose",
        help="only this case: the arm at rest at these 6 joint angles [rad, comma-separated], "
        "held 0.3 s by the loop, then the loss",
    )
    args = ap.parse_args()
    if args.pose is not None:
        q = tuple(float(x) for x in args.pose.split(","))
        if len(q) != 6:
            ap.error(f"--pose needs 6 joint angles, got {len(q)}: {args.pose!r}")
        tank = load_tank()
        arm = ArmModel.load(T_world_base=tank.T_world_base())
        planner = Planner(arm, tank, j2_guard=args.guard)
        try:
            rig = make_rig(tank, arm, planner, 2, q)
            rig.loop.run_lockstep(0.3)
            case = {"stage": "pose", "q_rad": list(q), **lose_and_watch(rig, args.after)}
            rig.loop.close_lockstep()
        finally:
            planner.close()
        print(json.dumps(case, indent=1))
        return
    fractions = [float(x) for x in args.fractions.split(",")]
    t_begin = time.perf_counter()
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    planner = Planner(arm, tank, j2_guard=args.guard)
    points = draw_reachable_points(args.n, args.seed, tank=tank, arm=arm)
    cases: list[dict[str, Any]] = []
    try:
        rig = make_rig(tank, arm, planner, 0)
        rig.loop.run_lockstep(1.0)
        cases.append({"stage": "parked", **lose_and_watch(rig, args.after)})
        rig.loop.close_lockstep()
        for k, target in enumerate(points):
            where = f"{target.wall} {target.u_m:.2f},{target.v_m:.2f}"
            rig = make_rig(tank, arm, planner, k)
            t_latch = time_to_latch(rig, target, 25.0)
            if t_latch is not None:
                rig.loop.run_lockstep(1.0)
                case = {"stage": "latched", "point": where}
                cases.append({**case, **lose_and_watch(rig, args.after)})
            why = refusal(rig)
            rig.loop.close_lockstep()
            if t_latch is None:
                skipped = {"stage": "approach", "point": where, "skipped": "never latched"}
                cases.append(skipped if why is None else {**skipped, "refused": why})
                continue
            for f in fractions:
                rig = make_rig(tank, arm, planner, k)
                rig.loop.submit(SetTarget(target=target, setpoint_id="p"))
                rig.loop.run_lockstep(f * t_latch, on_tick=latched)
                case = {"stage": "approach", "point": where, "at_fraction": f}
                cases.append({**case, **lose_and_watch(rig, args.after)})
                rig.loop.close_lockstep()
    finally:
        planner.close()
    if not args.verbose:
        for c in cases:
            c.pop("alarm", None)
    summary: dict[str, Any] = {}
    for stage in ("approach", "latched", "parked"):
        done = [c for c in cases if c["stage"] == stage and "fall_m" in c]
        if not done:
            continue
        summary[stage] = {
            "cases": len(done),
            "worst_fall_m": max(c["fall_m"] for c in done),
            "worst_moved_m": max(c["moved_m"] for c in done),
            "with_collision": sum(1 for c in done if c["collisions"]),
            "live_servo_peak_c": max(c["live_servo_peak_c"] for c in done),
            "live_servo_tripped": sum(1 for c in done if c["live_servo_down"]),
        }
    summary["skipped_points"] = sum(1 for c in cases if "skipped" in c)
    summary["refused_by_guard"] = sum(
        1 for c in cases if "one J2 servo could hold" in str(c.get("refused", ""))
    )
    print(
        json.dumps(
            {
                "guard": args.guard,
                "summary": summary,
                "cases": cases,
                "machine": f"{platform.machine()} {platform.python_version()}",
                "wall_time_s": round(time.perf_counter() - t_begin, 1),
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
