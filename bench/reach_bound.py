"""What no planner can reach from this mount: necessary conditions on a wall point. Prints JSON.

Issue 17 asks that ``--carriage auto`` accept at least 60 % of the points drawn uniformly
over the walls, and reach the floor below the rail. This computes, from the geometry
alone (``tank.toml``, ``roboship.urdf``), which points *no* pose of the arm can reach,
whatever the planner, the IK or the margins (all at zero here, the bodies just
touching):

* **the lowest the magnet gets.** The shoulder (J2) is 0.14 m above the carriage body's
  top (0.65 m above the floor), on the turret axis, so an upper arm (link2, the URDF's
  3.5 cm capsule) that does not touch the body or the rail leaves the elbow (J3) high.
  Over a grid of J1 x J2 (J3..J6 do not move link2) with link2 not touching, the elbow
  positions are collected; J6 is at most J3 to J6 (0.37 m, the chain stretched) from
  the elbow, and the magnet's face 0.13 m beyond J6 along the wall normal (plus the
  1 cm standoff). That gives the lowest face height on each vertical wall, and the
  lowest J6 against the 0.14 m the floor needs;
* **within the chain.** J6 must be within the stretched chain J2 to J6 (0.71 m) of the
  shoulder at some stop along the travel;
* **the magnet's face on solid wall, clear of the next wall and of the pipes.** The tool
  is a cylinder of the face's radius (4.5 cm) from J6 to the face: a point nearer than
  that to an adjacent wall or to an opening's rim, or whose tool cylinder would pass
  through a pipe, is out.

A point failing any of these is out of reach; the rest are an upper bound on what a
planner can accept (they still need a collision-free arm behind the tool, the margins,
a path). Counted over ``campaign``'s uniform draw (``--n``, ``--seed``) and over
``--sample`` points (the area fraction).

    .venv/bin/python bench/reach_bound.py [--n 100 --seed 1 --sample 20000]
"""

from __future__ import annotations

import argparse
import collections
import json
import math

import numpy as np
import numpy.typing as npt

from controller.collision import CollisionModel
from controller.model import ArmModel
from controller.tank import Tank, load_tank
from controller.target import DEFAULT_STANDOFF_M, MAGNET_FACE_RADIUS_M
from server.simulate import draw_uniform_points

FloatArray = npt.NDArray[np.float64]
#: Grid of the J1 x J2 sweep.
J1_STEPS, J2_STEPS = 145, 281


def elbows_clear_of_the_carriage(tank: Tank, carriage_m: float) -> tuple[FloatArray, float, float]:
    """The elbow (J3) positions [m] over a J1 x J2 grid with link2 not touching the
    carriage body or the rail (margins taken off), and the chain J3 to J6 and J6 to the
    face [m] (the arm stretched)."""
    arm = ArmModel.load(T_world_base=tank.T_world_base(carriage_m))
    cm = CollisionModel.build(arm, tank, carriage_m)
    data = cm.create_data()
    link2 = [k for k, name in enumerate(cm.pair_names) if name.startswith("link2/")]
    margins = cm.pair_margin_m[link2]
    out = []
    for q1 in np.linspace(-math.pi, math.pi, J1_STEPS):
        for q2 in np.linspace(arm.q_min_rad[1], arm.q_max_rad[1], J2_STEPS):
            q = np.array([q1, q2, 0.0, 0.0, 0.0, 0.0])
            cm.clearance(data, q)
            d = np.array([data.geom_data.distanceResults[k].min_distance for k in link2])
            if np.all(d + margins >= 0.0):
                out.append(np.array(data.data.oMi[3].translation))
    stretched = arm.create_data()
    oMee = arm.forward(stretched, arm.neutral())
    j3, j6 = (np.array(stretched.oMi[j].translation) for j in (3, 6))
    forearm_m = float(np.linalg.norm(j6 - j3))
    return np.array(out), forearm_m, float(np.linalg.norm(oMee.translation - j6))


def lowest_face_m(elbows: FloatArray, forearm_m: float, axis: int, plane_m: float) -> float:
    """The lowest J6 height [m] with J6 on the plane ``x[axis] = plane_m`` (where the
    tool stands normal to a vertical wall), from any of ``elbows``."""
    gap = np.abs(elbows[:, axis] - plane_m)
    ok = gap <= forearm_m
    return float(np.min(elbows[ok, 2] - np.sqrt(forearm_m**2 - gap[ok] ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sample", type=int, default=20000)
    args = ap.parse_args()
    tank = load_tank()
    lo, hi = tank.carriage.travel_min_m, tank.carriage.travel_max_m
    mid, forearm, to_face = elbows_clear_of_the_carriage(tank, 0.5 * (lo + hi))
    aft, _, _ = elbows_clear_of_the_carriage(tank, lo)
    fore, _, _ = elbows_clear_of_the_carriage(tank, hi)
    tool = to_face + DEFAULT_STANDOFF_M  # J6 to the wall along its normal
    lowest = {
        "shell": lowest_face_m(mid, forearm, 1, tool),
        "inner_hull": lowest_face_m(mid, forearm, 1, 1.2 - tool),
        "aft_bulkhead": lowest_face_m(aft, forearm, 0, tool),
        "fore_bulkhead": lowest_face_m(fore, forearm, 0, 3.0 - tool),
    }
    floor_j6 = float(min(e[:, 2].min() for e in (mid, aft, fore))) - forearm
    # J2 (on the turret axis) over the travel, and the chain J2 to J6 stretched.
    arm0 = ArmModel.load(T_world_base=tank.T_world_base(lo))
    at_lo = arm0.create_data()
    arm0.forward(at_lo, arm0.neutral())
    j2_lo = np.array(at_lo.oMi[2].translation)
    j2_x = (float(j2_lo[0]), float(j2_lo[0]) + (hi - lo))
    j2_yz = (float(j2_lo[1]), float(j2_lo[2]))
    chain = float(np.linalg.norm(np.array(at_lo.oMi[6].translation) - j2_lo))

    def why_not(wall_name: str, u: float, v: float) -> str:
        wall = tank.wall(wall_name)
        if wall_name == "floor":
            return "floor"
        if wall.opening_at(u, v) is not None:
            return "opening"
        opening, rim = wall.nearest_opening(u, v)
        if opening is not None and rim < MAGNET_FACE_RADIUS_M:
            return "rim"
        if min(u, wall.size_u_m - u, v, wall.size_v_m - v) < MAGNET_FACE_RADIUS_M:
            return "next_wall"
        if wall_name in lowest and v < lowest[wall_name]:
            return "below_the_lowest"
        p, n = wall.point(u, v), wall.normal
        j6 = p + tool * n  # where J6 must be (the tool along the normal)
        x = min(max(float(j6[0]), j2_x[0]), j2_x[1])  # the stop nearest it along the rail
        if float(np.linalg.norm(j6 - np.array([x, *j2_yz]))) > chain:
            return "beyond_the_chain"
        s = np.linspace(DEFAULT_STANDOFF_M, tool, 15)[:, None]  # the face back to J6
        tool_axis = p + s * n
        for pipe in tank.pipes:
            ab = pipe.end_m - pipe.start_m
            t = np.clip(((tool_axis - pipe.start_m) @ ab) / (ab @ ab), 0.0, 1.0)[:, None]
            d = float(np.linalg.norm(tool_axis - (pipe.start_m + t * ab), axis=1).min())
            if d < MAGNET_FACE_RADIUS_M + pipe.radius_m:
                return "pipe"
        return "possible"

    def tally(points: list[tuple[str, float, float]]) -> dict[str, int]:
        return dict(sorted(collections.Counter(why_not(*p) for p in points).items()))

    drawn = draw_uniform_points(args.n, args.seed, tank=tank)
    sample = draw_uniform_points(args.sample, 12345, tank=tank)
    sampled = tally(sample)
    print(
        json.dumps(
            {
                "lowest_face_height_m": {k: round(v, 3) for k, v in lowest.items()},
                "floor_lowest_j6_m": round(floor_j6, 3),
                "floor_needs_j6_m": round(tool, 3),
                "draw": {"n": args.n, "seed": args.seed, "by_reason": tally(drawn)},
                "area_percent": {k: round(100 * v / args.sample, 1) for k, v in sampled.items()},
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
