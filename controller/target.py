"""Wall setpoints: a point on a named wall (or a point and normal) → the desired tool frame.

The desired frame puts the tool point at ``standoff_m`` in front of the wall and
the tool y-axis along the wall's inward normal reversed (pointing into the
wall), so the magnet can pull the last bit. Bad requests are rejected with a
reason and change nothing.

With ``obstacles`` (obstacle avoidance on), a setpoint is also rejected when every
pose found for it puts a link inside an obstacle (a floor point right beside the
carriage, say): the avoiding controller would stall in front of it, the plain one
would reach it through a collision.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.avoidance import Obstacles, clearances
from controller.errors import InvalidTargetError, UnreachableTargetError
from controller.ik import IKResult, solve_tool_pose
from controller.model import ArmModel
from controller.path import Plan
from controller.tank import Tank

FloatArray = npt.NDArray[np.float64]

#: Translational margin of error of the report [m].
MARGIN_POSITION_M = 0.02
#: Rotational margin of error of the report [rad].
MARGIN_ORIENTATION_RAD = math.radians(10.0)
#: How far from the tool's latch point the small stroke can measure [m] (report, sec. 1).
SMALL_STROKE_REACH_M = 0.10
#: Default distance of the desired tool point in front of the wall [m].
DEFAULT_STANDOFF_M = 0.01
#: Radius of the electromagnet's face [m] (the tool's cylinder in ``roboship.urdf``,
#: link6): a setpoint is on solid wall only if the whole face is, so it keeps this far
#: from an opening's rim (a face half over a manhole neither holds nor lies flat).
MAGNET_FACE_RADIUS_M = 0.045
#: Poses tried for a collision-free goal before a setpoint is rejected (with obstacles).
COLLISION_FREE_ATTEMPTS = 12


@dataclass(frozen=True, kw_only=True)
class Target:
    """A validated, reachable wall setpoint.

    Attributes:
        wall: Name of the wall.
        u_m: Coordinate along the wall's u-axis [m].
        v_m: Coordinate along the wall's v-axis [m].
        p_wall_world_m: The point on the wall, tank frame [m].
        normal_world: Inward unit normal of the wall, tank frame.
        p_desired_world_m: Desired tool point (standoff in front of the wall) [m].
        y_desired_world: Desired tool y-axis (= −normal: into the wall).
        standoff_m: Distance of the desired tool point from the wall [m].
        q_ik_rad: A joint configuration that reaches it (reachability evidence) [rad].
        plan: The planned way there (:class:`controller.path.Plan`), or ``None``. With a
            plan, :func:`controller.impedance.step` makes the virtual setpoint follow
            ``plan.transit`` to the pre-pose, then the straight last leg along the wall
            normal; without, the law ramps straight to the setpoint (C.4 waypoints with
            avoidance). The server attaches it: ``dataclasses.replace(target, plan=...)``
            (a new object, hence a new setpoint for the law).
    """

    wall: str
    u_m: float
    v_m: float
    p_wall_world_m: FloatArray
    normal_world: FloatArray
    p_desired_world_m: FloatArray
    y_desired_world: FloatArray
    standoff_m: float
    q_ik_rad: FloatArray
    plan: Plan | None = None

    def desired_frame(self, R_world_ee: FloatArray) -> pin.SE3:
        """The desired frame for the 5-DOF task given the present tool orientation
        (rotation about the tool axis left free; see :func:`controller.spatial.swing_toward`)."""
        from controller.spatial import swing_toward

        return pin.SE3(swing_toward(R_world_ee, self.y_desired_world), self.p_desired_world_m)


def _finite(value: float, field: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise InvalidTargetError(f"must be a number, got {value!r}", field=field) from None
    if not math.isfinite(out):
        raise InvalidTargetError(f"must be finite, got {value!r}", field=field)
    return out


def _vector(value: npt.ArrayLike, field: str) -> FloatArray:
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidTargetError("must be three numbers", field=field) from None
    if out.shape != (3,):
        raise InvalidTargetError(f"must be three numbers, got shape {out.shape}", field=field)
    if not np.all(np.isfinite(out)):
        raise InvalidTargetError(f"must be finite, got {out.tolist()}", field=field)
    return out


def _reachable(
    arm: ArmModel,
    data: pin.Data,
    wall: str,
    u: float,
    v: float,
    p: FloatArray,
    n: FloatArray,
    standoff_m: float,
    q_hint: FloatArray | None,
    obstacles: Obstacles | None = None,
) -> Target:
    p_desired = p + standoff_m * n
    ik = solve_tool_pose(
        arm,
        data,
        p_desired,
        -n,
        q_init_rad=q_hint,
        tolerance_m=1e-3,
        tolerance_rad=math.radians(0.5),
    )
    if ik.converged and obstacles is not None:
        ik = _collision_free(arm, data, ik, wall, u, v, p, p_desired, n, obstacles)
    if not ik.converged:
        raise UnreachableTargetError(
            f"{wall} at u={u:.3f} m, v={v:.3f} m is out of reach from this carriage position: "
            f"the best pose within the joint limits misses it by {ik.position_error_m * 100:.1f} "
            f"cm and {math.degrees(ik.axis_error_rad):.1f}°; move the carriage along the rail "
            "or pick a point nearer the arm",
            residual_m=ik.position_error_m,
            residual_rad=ik.axis_error_rad,
        )
    return Target(
        wall=wall,
        u_m=u,
        v_m=v,
        p_wall_world_m=p,
        normal_world=n,
        p_desired_world_m=p_desired,
        y_desired_world=-n,
        standoff_m=standoff_m,
        q_ik_rad=ik.q_rad,
    )


def _collision_free(
    arm: ArmModel,
    data: pin.Data,
    ik: IKResult,
    wall: str,
    u: float,
    v: float,
    p: FloatArray,
    p_desired: FloatArray,
    n: FloatArray,
    obstacles: Obstacles,
) -> IKResult:
    """A converged pose with every link clear of the obstacles (surface distance > 0; the
    setpoint wall released around the setpoint, C.2), trying other initial guesses if
    the first pose collides.

    Raises:
        UnreachableTargetError: Every converged pose puts a link inside an obstacle.
    """
    rng = np.random.default_rng(7)
    worst: tuple[float, str] = (-math.inf, "")
    candidate = ik
    for attempt in range(COLLISION_FREE_ATTEMPTS):
        if attempt:
            candidate = solve_tool_pose(
                arm,
                data,
                p_desired,
                -n,
                q_init_rad=rng.uniform(arm.q_min_rad, arm.q_max_rad),
                restarts=4,
                seed=attempt,
                tolerance_m=1e-3,
                tolerance_rad=math.radians(0.5),
            )
            if not candidate.converged:
                continue
        cl = clearances(arm, data, candidate.q_rad, obstacles, target_wall=wall, target_point=p)
        nearest = min(cl, key=lambda c: c.distance_m)
        if nearest.distance_m > 0.0:
            return candidate
        if nearest.distance_m > worst[0]:
            worst = (nearest.distance_m, nearest.name)
    raise UnreachableTargetError(
        f"{wall} at u={u:.3f} m, v={v:.3f} m is reachable only through a collision: in the "
        f"best pose found {worst[1]} is {-worst[0] * 100:.1f} cm inside; move the carriage "
        "along the rail or pick a point farther from it",
        residual_m=0.0,
        residual_rad=0.0,
    )


def solid_wall_point(
    tank: Tank, wall: str, u_m: float, v_m: float
) -> tuple[FloatArray, FloatArray]:
    """:meth:`controller.tank.Tank.point_on_wall` for a setpoint: the point and inward
    normal, with the magnet's whole face (:data:`MAGNET_FACE_RADIUS_M`) on solid wall.

    Raises:
        InvalidTargetError: As ``point_on_wall``, or the face overhangs an opening.
    """
    p, n = tank.point_on_wall(wall, u_m, v_m)
    opening, rim_m = tank.wall(wall).nearest_opening(u_m, v_m)
    if opening is not None and rim_m < MAGNET_FACE_RADIUS_M:
        r_cm = MAGNET_FACE_RADIUS_M * 100
        raise InvalidTargetError(
            f"(u_m, v_m) = ({u_m:g}, {v_m:g}) m is {rim_m * 100:.1f} cm from the rim of "
            f"opening {opening.name!r} of wall {wall!r}: the magnet's face (radius "
            f"{r_cm:.1f} cm) would overhang it; pick a point at least {r_cm:.1f} cm from the "
            "rim",
            field="u_m,v_m",
        )
    return p, n


def wall_target(
    tank: Tank,
    arm: ArmModel,
    data: pin.Data,
    wall: str,
    u_m: float,
    v_m: float,
    *,
    standoff_m: float = DEFAULT_STANDOFF_M,
    q_hint_rad: FloatArray | None = None,
    obstacles: Obstacles | None = None,
) -> Target:
    """Validate a (wall, u, v) setpoint and check that it is reachable.

    Args:
        obstacles: If given (obstacle avoidance on), the setpoint must also be
            reachable with every link clear of them.

    Raises:
        InvalidTargetError: NaN, unknown wall, off the wall, in an opening.
        UnreachableTargetError: No pose within the joint limits reaches it (with
            ``obstacles``: none without a collision).
    """
    u = _finite(u_m, "u_m")
    v = _finite(v_m, "v_m")
    standoff = _finite(standoff_m, "standoff_m")
    if not 0.0 <= standoff <= 0.05:
        raise InvalidTargetError("must be between 0 and 0.05 m", field="standoff_m")
    p, n = solid_wall_point(tank, wall, u, v)
    return _reachable(arm, data, wall, u, v, p, n, standoff, q_hint_rad, obstacles)


def unverified_wall_target(
    tank: Tank,
    wall: str,
    u_m: float,
    v_m: float,
    *,
    standoff_m: float = DEFAULT_STANDOFF_M,
) -> Target:
    """:func:`wall_target` validated the same way but *not* checked for reach:
    ``q_ik_rad`` is NaN until a caller proves the setpoint reachable by other means and
    puts its evidence there (``dataclasses.replace(target, q_ik_rad=...)``).

    For the goal search (:func:`controller.goals.find_goals`), which solves the same
    task from a fixed set of structured initial guesses: at the edge of the reach
    :func:`wall_target`'s IK (from the neutral pose, then random restarts) is a knife
    edge. The aft bulkhead's (0.0753, 1.1557) from carriage 0.35 m is judged out of
    reach (missed by 1.0 cm and 3.6°) or reachable depending on the last bits of the
    base placement, while the goal search finds three clear branches.

    Raises:
        InvalidTargetError: As :func:`wall_target`.
    """
    u = _finite(u_m, "u_m")
    v = _finite(v_m, "v_m")
    standoff = _finite(standoff_m, "standoff_m")
    if not 0.0 <= standoff <= 0.05:
        raise InvalidTargetError("must be between 0 and 0.05 m", field="standoff_m")
    p, n = solid_wall_point(tank, wall, u, v)
    return Target(
        wall=wall,
        u_m=u,
        v_m=v,
        p_wall_world_m=p,
        normal_world=n,
        p_desired_world_m=p + standoff * n,
        y_desired_world=-n,
        standoff_m=standoff,
        q_ik_rad=np.full(6, np.nan),
    )


def point_target(
    tank: Tank,
    arm: ArmModel,
    data: pin.Data,
    p_world_m: npt.ArrayLike,
    normal_world: npt.ArrayLike | None = None,
    *,
    standoff_m: float = DEFAULT_STANDOFF_M,
    q_hint_rad: FloatArray | None = None,
    tolerance_m: float = 0.005,
    obstacles: Obstacles | None = None,
) -> Target:
    """Validate a setpoint given as a tank-frame point (and optionally the wall normal).

    The point must lie on a wall (within ``tolerance_m``); a given normal must agree
    with that wall's inward normal within 10°. ``obstacles`` as in :func:`wall_target`.
    """
    p = _vector(p_world_m, "p_world_m")
    standoff = _finite(standoff_m, "standoff_m")
    if not 0.0 <= standoff <= 0.05:
        raise InvalidTargetError("must be between 0 and 0.05 m", field="standoff_m")
    wall, u, v = tank.locate(p, tolerance_m=tolerance_m)
    n_wall = wall.normal
    if normal_world is not None:
        n = _vector(normal_world, "normal")
        norm = float(np.linalg.norm(n))
        if norm < 1e-9:
            raise InvalidTargetError("must not be the zero vector", field="normal")
        n = n / norm
        angle = math.degrees(math.acos(float(np.clip(n @ n_wall, -1.0, 1.0))))
        if angle > 10.0:
            raise InvalidTargetError(
                f"is {angle:.0f}° away from the inward normal of {wall.name} "
                f"{np.round(n_wall, 3).tolist()}; give the inward normal (into the tank)",
                field="normal",
            )
    p_on, _ = solid_wall_point(tank, wall.name, u, v)
    return _reachable(arm, data, wall.name, u, v, p_on, n_wall, standoff, q_hint_rad, obstacles)
