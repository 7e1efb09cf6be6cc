"""Benchmark: the global planner on points drawn uniformly over all walls. Prints JSON.

Points are drawn uniformly over the compartment's wall area (a wall with probability
proportional to its area, then uniform on it; points in a manhole drawn again), *not*
filtered by reachability first, and planned from the park pose with
:func:`controller.planner.plan_to_target` at the default carriage position. Reported:

* planning time (median, p95, max) over all points and over the planned ones;
* success rate, the planner used (``direct`` or ``ompl:RRTConnect``), refusals counted
  by reason;
* path length (joint space, rad), transit duration and the smallest clearance of the
  planned paths;
* for comparison, how many of the points today's check accepts
  (:func:`controller.target.wall_target` with obstacles, from the park pose) and how
  those fare with the planner.

Goal (issue 16): p95 planning time <= 1 s.

With ``--guard`` the joint-2 guard is on (issue 18, :mod:`controller.j2guard`): its
refusals count under "no path that one J2 servo could hold", and ``"j2_guard"`` counts
the plans by what it made of them (``held``, ``replanned``).

Usage: ``.venv/bin/python bench/bench_planner.py [--n 200] [--seed 16] [--guard]``
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections import Counter

import numpy as np

from controller.avoidance import Obstacles
from controller.collision import CollisionModel
from controller.errors import InvalidTargetError, UnreachableTargetError
from controller.model import ArmModel
from controller.park import PARK_Q_RAD
from controller.path import path_length_rad
from controller.planner import plan_to_target
from controller.tank import Tank, load_tank
from controller.target import DEFAULT_STANDOFF_M, Target, wall_target
from server.planning import j2_guard_limits

REASONS = (
    "no IK branch within the joint limits",
    "every branch collides",
    "no straight approach",
    "no collision-free path found",
    "no path that one J2 servo could hold",
)


def _draw(tank: Tank, rng: np.random.Generator) -> tuple[str, float, float]:
    areas = np.array([w.size_u_m * w.size_v_m for w in tank.walls])
    while True:
        wall = tank.walls[int(rng.choice(len(tank.walls), p=areas / areas.sum()))]
        u, v = float(rng.uniform(0, wall.size_u_m)), float(rng.uniform(0, wall.size_v_m))
        if wall.contains(u, v):
            return wall.name, u, v


def _target(tank: Tank, wall: str, u: float, v: float) -> Target:
    p, n = tank.point_on_wall(wall, u, v)
    return Target(
        wall=wall,
        u_m=u,
        v_m=v,
        p_wall_world_m=p,
        normal_world=n,
        p_desired_world_m=p + DEFAULT_STANDOFF_M * n,
        y_desired_world=-n,
        standoff_m=DEFAULT_STANDOFF_M,
        q_ik_rad=np.zeros(6),
    )


def _stats(x: list[float]) -> dict[str, float | None]:
    if not x:
        return {"median": None, "p95": None, "max": None}
    a = np.array(x)
    return {
        "median": round(float(np.median(a)), 4),
        "p95": round(float(np.percentile(a, 95)), 4),
        "max": round(float(a.max()), 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200, help="points to draw")
    parser.add_argument("--seed", type=int, default=16, help="seed of the draw")
    parser.add_argument("--budget", type=float, default=1.0, help="planning budget [s]")
    parser.add_argument("--guard", action="store_true", help="the joint-2 guard on")
    args = parser.parse_args()
    limits = j2_guard_limits() if args.guard else None
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    t0 = time.perf_counter()
    collision = CollisionModel.build(arm, tank)
    build_s = time.perf_counter() - t0
    obstacles = Obstacles.from_tank(tank)
    data = arm.create_data()
    cdata = collision.create_data()
    q_start = np.array(PARK_Q_RAD)
    rng = np.random.default_rng(args.seed)
    times_all: list[float] = []
    times_planned: list[float] = []
    lengths: list[float] = []
    durations: list[float] = []
    clearances: list[float] = []
    planners: Counter[str] = Counter()
    refusals: Counter[str] = Counter()
    today = Counter[str]()
    guarded = Counter[str]()
    for _ in range(args.n):
        wall, u, v = _draw(tank, rng)
        try:
            wall_target(tank, arm, data, wall, u, v, q_hint_rad=q_start, obstacles=obstacles)
            accepted_today = True
        except (InvalidTargetError, UnreachableTargetError):
            # InvalidTargetError: the magnet's face would overhang an opening's rim.
            accepted_today = False
        t = time.perf_counter()
        try:
            plan = plan_to_target(
                arm,
                collision,
                _target(tank, wall, u, v),
                q_start,
                data=data,
                collision_data=cdata,
                time_budget_s=args.budget,
                limits=limits,
            )
        except UnreachableTargetError as exc:
            times_all.append(time.perf_counter() - t)
            reason = next((r for r in REASONS if r in exc.reason), "other")
            refusals[reason] += 1
            today[
                "accepted today, refused by the planner" if accepted_today else "both refuse"
            ] += 1
            continue
        dt = time.perf_counter() - t
        times_all.append(dt)
        times_planned.append(dt)
        planners[plan.planner] += 1
        guarded[plan.j2_guard or "off"] += 1
        lengths.append(path_length_rad(plan.transit))
        durations.append(plan.transit.duration_s)
        clearances.append(plan.min_clearance_m)
        today["both accept" if accepted_today else "refused today, planned"] += 1
    planned = len(times_planned)
    print(
        json.dumps(
            {
                "bench": "planner",
                "python": platform.python_version(),
                "machine": platform.machine(),
                "points": args.n,
                "seed": args.seed,
                "budget_s": args.budget,
                "collision_model_build_s": round(build_s, 4),
                "collision_pairs": len(collision.pair_names),
                "planned": planned,
                "success_rate": round(planned / max(args.n, 1), 4),
                "planners": dict(planners),
                "j2_guard": dict(guarded),
                "refusals": dict(refusals),
                "versus_todays_check": dict(today),
                "plan_time_s_all": _stats(times_all),
                "plan_time_s_planned": _stats(times_planned),
                "path_length_rad": _stats(lengths),
                "transit_duration_s": _stats(durations),
                "min_clearance_m_smallest": round(min(clearances), 5) if clearances else None,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
