"""Collision and clearance of the arm in one compartment, on pinocchio's geometry model (coal).

The planner's collision model (:mod:`controller.planner`, :mod:`controller.goals`). The
shapes are the ones the repulsive field of :mod:`controller.avoidance` uses, built from
the same sources, and the pairs are the same list (:data:`controller.avoidance.TABLE_C1`):

* the arm: the URDF's ``<collision>`` cylinders (``pin.buildGeomFromUrdf``), each turned
  into the coal capsule of the same radius and axis (urdfdom in pinocchio 4.1 rejects
  ``<capsule>``): link2 … link5, ``ee`` (URDF link6, trimmed short of the magnet face)
  and the turret ``link1``, an obstacle for link5 and the tool;
* the compartment, attached to the universe (it does not move with the arm): the rail,
  rail posts and pipes as capsules, the robot body as a box, and each wall as thin boxes
  behind its plane, split around its openings exactly as
  :class:`controller.avoidance.Obstacles` splits it (a link over a manhole is only as
  near as the rim).

Margins are built into the obstacle shapes: every obstacle is inflated by its class's
safety margin of :class:`~controller.avoidance.AvoidanceParams` (coal's swept-sphere
radius: the Minkowski sum with a ball, so a box gets rounded edges, not sharp ones; a
capsule simply a larger radius). The coal distance of a pair is then directly its
*clearance*: surface distance minus the pair's margin, ``<= 0`` inside the margin. One
``pin.computeDistances`` (a C++ loop over the pairs) returns the nearest pair, so a query
reads one result.

The setpoint wall (C.2): for link5 and the tool, the wall carrying the setpoint has a
round hole of ``radius_m`` around the setpoint. Those pairs are switched off in coal and
computed here instead, the same way :func:`controller.avoidance.points_walls_distance`
does (:data:`RELEASE_SAMPLES` points along each released link against the wall's solid
pieces, the closest point pushed out of the hole onto its rim).

Motion checks (:meth:`CollisionModel.segment_clear`) are certified, not merely sampled:
no point of any link moves farther than ``Σ_j ρ_j |Δq_j|`` for a joint step ``Δq``
(``ρ_j`` the length of the chain from joint j's origin to the tool), and every clearance
is 1-Lipschitz in the link positions, so a sample's clearance ``c`` proves the stretch of
``(c − margin) / Σ_j ρ_j |Δq_j|`` after it (conservative advancement).

Thread-safety: the :class:`CollisionModel` is never modified after :meth:`~CollisionModel.build`;
every thread makes its own :class:`CollisionData` with :meth:`~CollisionModel.create_data`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import coal
import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.avoidance import (
    PIPING,
    RAIL,
    RELEASED_LINKS,
    ROBOT,
    ROBOT_BODY,
    SELF,
    TABLE_C1,
    URDF_CAPSULE_LINKS,
    WALL,
    AvoidanceParams,
    Obstacles,
)
from controller.errors import InvalidTargetError, ModelFileError
from controller.model import ArmModel
from controller.tank import Tank

FloatArray = npt.NDArray[np.float64]

#: Thickness of the boxes standing for the walls, behind the wall plane [m]: more than
#: the arm's reach (0.94 m from J1, which is inside the tank), so no link can get behind
#: a wall box and be measured from its back.
WALL_THICKNESS_M = 1.0
#: Points along link5 and the tool checked against a released setpoint wall (ends and
#: middle included, as :mod:`controller.avoidance` samples them).
RELEASE_SAMPLES = 5
#: Tolerance on the arm's mounting matching the carriage position [m].
_MOUNT_TOL_M = 1e-9
#: A capsule shorter than this is a sphere [m].
_DEGENERATE_M = 1e-12


class Release(NamedTuple):
    """The setpoint wall's hole for link5 and the tool (C.2).

    Attributes:
        wall: Name of the wall carrying the setpoint.
        point_world_m: The setpoint on that wall, tank frame [m], shape (3,).
        radius_m: Radius of the hole [m], >= 0.
    """

    wall: str
    point_world_m: npt.ArrayLike
    radius_m: float


@dataclass(frozen=True, slots=True)
class PairClearance:
    """The distance of one pair of table C.1.

    Attributes:
        name: ``"<link>/<obstacle>"``, e.g. ``"link3/rail"``, ``"ee/shell"``, ``"ee/link1"``
            (as :class:`controller.avoidance.Clearance` names them).
        link: The moving link (``"link2"`` … ``"ee"``).
        obstacle: A capsule name, ``"robot_body"``, a wall name or ``"link1"``.
        obstacle_class: ``"rail"``, ``"piping"``, ``"robot"``, ``"wall"`` or ``"self"``.
        distance_m: Surface distance [m] (radii subtracted; <= 0 touching or overlapping).
        clearance_m: ``distance_m`` minus the pair's safety margin [m].
    """

    name: str
    link: str
    obstacle: str
    obstacle_class: str
    distance_m: float
    clearance_m: float


class CollisionData:
    """A thread's scratch for one :class:`CollisionModel`: its ``pin.Data``, its
    ``pin.GeometryData`` and which wall is released in it.

    Attributes:
        data: Pinocchio data of the arm model.
        geom_data: Pinocchio geometry data (coal requests and results).
        evaluations: Clearance queries made with it (for benchmarks).
    """

    def __init__(self, model: CollisionModel) -> None:
        self.data: pin.Data = model.arm.create_data()
        self.geom_data: pin.GeometryData = pin.GeometryData(model.geom_model)
        self.evaluations = 0
        self._released_wall: int | None = None


@dataclass(frozen=True, slots=True)
class _ReleaseGeometry:
    wall: int
    hole_uv_m: FloatArray
    radius_m: float


def _placement_along(start: FloatArray, end: FloatArray) -> pin.SE3:
    """The placement whose z-axis runs from ``start`` to ``end``, at their midpoint."""
    axis = end - start
    length = float(np.linalg.norm(axis))
    z = axis / length if length > _DEGENERATE_M else np.array([0.0, 0.0, 1.0])
    helper = np.eye(3)[int(np.argmin(np.abs(z)))]
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    R = np.column_stack((x, np.cross(z, x), z))
    return pin.SE3(R, 0.5 * (start + end))


@dataclass(frozen=True, kw_only=True, eq=False)
class CollisionModel:
    """The arm and one compartment as a pinocchio geometry model with table C.1's pairs.

    Build it with :meth:`build`. Attributes are read-only by convention (never modified
    after the build).

    Attributes:
        arm: The arm, mounted at the carriage position.
        carriage_m: Carriage position along the rail [m].
        params: The margins (and the default release radius).
        obstacles: The compartment as :class:`~controller.avoidance.Obstacles`.
        geom_model: Arm capsules (true radii) and obstacles (inflated by their margins).
        pair_names: Name of each collision pair, ``"<link>/<obstacle>"``.
        pair_links: Moving link of each pair.
        pair_obstacles: Obstacle of each pair (a wall for each of its pieces).
        pair_classes: Obstacle class of each pair.
        pair_margin_m: Safety margin built into each pair [m].
        reach_m: Chain length from each joint's origin to the tool [m], shape (6,).
    """

    arm: ArmModel
    carriage_m: float
    params: AvoidanceParams
    obstacles: Obstacles
    geom_model: pin.GeometryModel
    pair_names: tuple[str, ...]
    pair_links: tuple[str, ...]
    pair_obstacles: tuple[str, ...]
    pair_classes: tuple[str, ...]
    pair_margin_m: FloatArray
    reach_m: FloatArray
    _released_pairs: tuple[tuple[int, ...], ...]
    _released_geoms: tuple[tuple[int, float], ...]

    @classmethod
    def build(
        cls,
        arm: ArmModel,
        tank: Tank,
        carriage_m: float | None = None,
        params: AvoidanceParams | None = None,
    ) -> CollisionModel:
        """The collision model of ``arm`` in ``tank`` with the carriage at ``carriage_m``.

        Args:
            arm: The arm, mounted at ``tank.T_world_base(carriage_m)``.
            tank: The compartment.
            carriage_m: Carriage position along the rail [m]; None for the default.
            params: The margins; the defaults of :class:`AvoidanceParams` if None.

        Raises:
            InvalidTargetError: The carriage position is not finite or off the travel.
            ValueError: The arm is not mounted at that carriage position.
            ModelFileError: The arm's URDF lacks a collision capsule.
        """
        params = AvoidanceParams() if params is None else params
        mount = tank.T_world_base(carriage_m)
        if not mount.isApprox(arm.T_world_base, _MOUNT_TOL_M):
            raise ValueError(
                "the arm is not mounted at this carriage position: load it with "
                "T_world_base=tank.T_world_base(carriage_m)"
            )
        position = tank.carriage.position_m if carriage_m is None else float(carriage_m)
        obstacles = Obstacles.from_tank(tank, carriage_m)
        gm = pin.buildGeomFromUrdf(arm.model, str(arm.urdf_path), pin.GeometryType.COLLISION)
        by_link = {arm.model.frames[o.parentFrame].name: o for o in gm.geometryObjects}
        geom_id: dict[str, int] = {}
        for urdf_link, name in URDF_CAPSULE_LINKS:
            obj = by_link.get(urdf_link)
            if obj is None or not isinstance(obj.geometry, coal.Cylinder):
                raise ModelFileError(
                    arm.urdf_path, f"link[{urdf_link}]/collision", "needs one <cylinder>"
                )
            radius, length = float(obj.geometry.radius), 2.0 * float(obj.geometry.halfLength)
            if name == "link1":  # the turret is only ever an obstacle: it carries the margin
                radius += params.self_margin_m
            obj.geometry = coal.Capsule(radius, length)
            obj.name = name
            geom_id[name] = gm.getGeometryId(obj.name)

        def universe(name: str, shape: coal.CollisionGeometry, placement: pin.SE3) -> int:
            return int(gm.addGeometryObject(pin.GeometryObject(name, 0, 0, placement, shape)))

        targets: dict[str, list[tuple[int, str]]] = {c: [] for c in (RAIL, PIPING, ROBOT, WALL)}
        for name, cls_, a, b, r in zip(
            obstacles.capsule_names,
            obstacles.capsule_classes,
            obstacles.capsule_start_m,
            obstacles.capsule_end_m,
            obstacles.capsule_radius_m,
            strict=True,
        ):
            length = float(np.linalg.norm(b - a))
            radius = float(r) + params.margin_for(cls_)
            shape = coal.Sphere(radius) if length < _DEGENERATE_M else coal.Capsule(radius, length)
            targets[cls_].append((universe(name, shape, _placement_along(a, b)), name))
        body = coal.Box(*(2.0 * obstacles.body_half_extents_m))
        body.setSweptSphereRadius(params.margin_for(ROBOT))
        placement = pin.SE3(np.eye(3), np.array(obstacles.body_center_m))
        targets[ROBOT].append((universe(ROBOT_BODY, body, placement), ROBOT_BODY))
        wall_of_geom: dict[int, int] = {}
        for k, (w, (u0, u1, v0, v1)) in enumerate(
            zip(obstacles.piece_wall, obstacles.piece_bounds_m, strict=True)
        ):
            u, v, n = (obstacles.wall_u_axis[w], obstacles.wall_v_axis[w], obstacles.wall_normal[w])
            centre = (
                obstacles.wall_origin_m[w]
                + 0.5 * (u0 + u1) * u
                + 0.5 * (v0 + v1) * v
                - 0.5 * WALL_THICKNESS_M * n
            )
            box = coal.Box(float(u1 - u0), float(v1 - v0), WALL_THICKNESS_M)
            box.setSweptSphereRadius(params.margin_for(WALL))
            wall = obstacles.wall_names[w]
            gid = universe(f"{wall}#{k}", box, pin.SE3(np.column_stack((u, v, n)), centre))
            targets[WALL].append((gid, wall))
            wall_of_geom[gid] = int(w)

        names: list[str] = []
        links: list[str] = []
        obstacle_names: list[str] = []
        classes: list[str] = []
        margins: list[float] = []
        released: list[list[int]] = [[] for _ in obstacles.wall_names]
        for link, what in TABLE_C1:
            if what in targets:
                hits = targets[what]
                cls_of = what
            else:  # another link of the arm: self-collision
                hits = [(geom_id[what], what)]
                cls_of = SELF
            for gid, obstacle in hits:
                pair_class = cls_of
                gm.addCollisionPair(pin.CollisionPair(geom_id[link], gid))
                if pair_class == WALL and link in RELEASED_LINKS:
                    released[wall_of_geom[gid]].append(len(names))
                names.append(f"{link}/{obstacle}")
                links.append(link)
                obstacle_names.append(obstacle)
                classes.append(pair_class)
                margins.append(params.margin_for(pair_class))
        released_geoms = tuple(
            (geom_id[name], float(gm.geometryObjects[geom_id[name]].geometry.radius))
            for _, name in URDF_CAPSULE_LINKS
            if name in RELEASED_LINKS
        )
        return cls(
            arm=arm,
            carriage_m=position,
            params=params,
            obstacles=obstacles,
            geom_model=gm,
            pair_names=tuple(names),
            pair_links=tuple(links),
            pair_obstacles=tuple(obstacle_names),
            pair_classes=tuple(classes),
            pair_margin_m=_readonly(margins),
            reach_m=_readonly(_chain_reach(arm)),
            _released_pairs=tuple(tuple(r) for r in released),
            _released_geoms=released_geoms,
        )

    # ------------------------------------------------------------------ queries

    def create_data(self) -> CollisionData:
        """Fresh scratch for queries; each thread must own its own."""
        return CollisionData(self)

    def release_for(self, wall: str, point_world_m: npt.ArrayLike) -> Release:
        """The setpoint hole at ``point_world_m`` on ``wall`` with the default radius
        (``params.wall_release_radius_m``)."""
        return Release(wall, point_world_m, self.params.wall_release_radius_m)

    def clearance(
        self, data: CollisionData, q_rad: npt.ArrayLike, *, release: Release | None = None
    ) -> float:
        """The smallest clearance over table C.1's pairs at ``q_rad`` [m]: surface
        distance minus the pair's margin, ``<= 0`` inside a margin.

        Args:
            data: The caller's :class:`CollisionData` (its kinematics are recomputed).
            q_rad: Joint angles J1..J6 [rad], shape (6,).
            release: The setpoint hole for link5 and the tool, or None.

        Raises:
            InvalidTargetError: The release names an unknown wall or a non-finite point.
            ValueError: ``q_rad`` has the wrong shape or is not finite.
        """
        q = _q(q_rad)
        rel = self._apply_release(data, release)
        k = pin.computeDistances(self.arm.model, data.data, self.geom_model, data.geom_data, q)
        data.evaluations += 1
        c = float(data.geom_data.distanceResults[k].min_distance)
        if rel is not None:
            c = min(c, self._released_clearance(data, rel))
        return c

    def pair_clearances(
        self, data: CollisionData, q_rad: npt.ArrayLike, *, release: Release | None = None
    ) -> list[PairClearance]:
        """Every pair of table C.1 at ``q_rad`` (a wall's pieces merged into one pair),
        in the order of :data:`~controller.avoidance.TABLE_C1`. Slower than
        :meth:`clearance` (reads every result)."""
        q = _q(q_rad)
        rel = self._apply_release(data, release)
        pin.computeDistances(self.arm.model, data.data, self.geom_model, data.geom_data, q)
        data.evaluations += 1
        results = data.geom_data.distanceResults
        active = data.geom_data.activeCollisionPairs
        best: dict[str, int] = {}
        clear: dict[str, float] = {}
        for k, name in enumerate(self.pair_names):
            if not active[k]:
                continue
            c = float(results[k].min_distance)
            if name not in clear or c < clear[name]:
                clear[name], best[name] = c, k
        if rel is not None:
            for link, c in self._released_by_link(data, rel).items():
                name = f"{link}/{self.obstacles.wall_names[rel.wall]}"
                clear[name] = c
                best[name] = self._released_pairs[rel.wall][0]
        out: list[PairClearance] = []
        seen: set[str] = set()
        for k, name in enumerate(self.pair_names):
            if name in seen or name not in clear:
                continue
            seen.add(name)
            m = float(self.pair_margin_m[k])
            out.append(
                PairClearance(
                    name=name,
                    link=self.pair_links[k],
                    obstacle=self.pair_obstacles[k],
                    obstacle_class=self.pair_classes[k],
                    distance_m=clear[name] + m,
                    clearance_m=clear[name],
                )
            )
        return out

    def nearest(
        self, data: CollisionData, q_rad: npt.ArrayLike, *, release: Release | None = None
    ) -> PairClearance:
        """The pair with the smallest clearance at ``q_rad`` (see :meth:`pair_clearances`)."""
        return min(self.pair_clearances(data, q_rad, release=release), key=lambda p: p.clearance_m)

    def motion_bound_m(self, dq_rad: npt.ArrayLike) -> float:
        """Upper bound [m] on how far any point of any link capsule moves for a joint
        step ``dq_rad`` (along any path within it): ``Σ_j ρ_j |Δq_j|``."""
        return float(self.reach_m @ np.abs(np.asarray(dq_rad, dtype=np.float64)))

    def resolution_slack_m(self, resolution_rad: float) -> float:
        """The clearance a motion check at ``resolution_rad`` keeps above its margin at
        the sampled states, so that the states between them stay above the margin:
        half the farthest a link point moves in one step, ``½ Σ_j ρ_j · resolution``."""
        return 0.5 * float(np.sum(self.reach_m)) * float(resolution_rad)

    def segment_clear(
        self,
        data: CollisionData,
        q_a_rad: npt.ArrayLike,
        q_b_rad: npt.ArrayLike,
        margin_m: float,
        resolution_rad: float,
        *,
        release: Release | None = None,
    ) -> bool:
        """Whether every configuration on the straight joint-space segment from
        ``q_a_rad`` to ``q_b_rad`` has clearance ``>= margin_m``.

        Conservative advancement from both ends toward the middle: a sample with
        clearance ``c`` proves the next ``(c − margin_m) / Σ_j ρ_j |Δq_j|`` of the
        segment; the step is never smaller than ``resolution_rad`` (max-norm), and for
        such minimal steps the samples must clear ``margin_m`` by
        :meth:`resolution_slack_m`, which again proves the stretch between them. So the
        check is exact up to that slack (it may refuse a segment whose clearance stays
        within ``½ Σ ρ · resolution`` of the margin; it never accepts one that dips
        below it).

        Args:
            data: The caller's :class:`CollisionData`.
            q_a_rad: Start [rad], shape (6,).
            q_b_rad: End [rad], shape (6,).
            margin_m: The clearance to keep [m].
            resolution_rad: The finest step [rad], > 0.
            release: The setpoint hole, or None.
        """
        if not resolution_rad > 0.0:
            raise ValueError(f"resolution_rad must be > 0, got {resolution_rad}")
        qa, qb = _q(q_a_rad), _q(q_b_rad)
        dq = qb - qa
        span = float(np.max(np.abs(dq)))
        bound = self.motion_bound_m(dq)  # [m] per unit of the segment parameter
        if span == 0.0 or bound == 0.0:
            return self.clearance(data, qa, release=release) >= margin_m
        min_dt = min(1.0, resolution_rad / span)
        slack = 0.5 * bound * min_dt
        lo, hi = 0.0, 1.0
        c_lo = self.clearance(data, qa, release=release)
        c_hi = self.clearance(data, qb, release=release)
        while True:
            if c_lo < margin_m + slack or c_hi < margin_m + slack:
                return False
            step_lo = max((c_lo - margin_m) / bound, min_dt)
            step_hi = max((c_hi - margin_m) / bound, min_dt)
            if lo + step_lo >= hi - step_hi or hi - lo <= min_dt:
                return True
            if step_lo <= step_hi:  # advance the end that is nearer an obstacle
                lo += step_lo
                c_lo = self.clearance(data, qa + lo * dq, release=release)
            else:
                hi -= step_hi
                c_hi = self.clearance(data, qa + hi * dq, release=release)

    # ------------------------------------------------------------------ release

    def _apply_release(
        self, data: CollisionData, release: Release | None
    ) -> _ReleaseGeometry | None:
        """Switch the released pairs off in ``data`` (on again without a release)."""
        rel = None if release is None else self._release_geometry(release)
        wall = None if rel is None else rel.wall
        if wall != data._released_wall:
            gd = data.geom_data
            if data._released_wall is not None:
                for k in self._released_pairs[data._released_wall]:
                    gd.activateCollisionPair(k)
            if wall is not None:
                for k in self._released_pairs[wall]:
                    gd.deactivateCollisionPair(k)
            data._released_wall = wall
        return rel

    def _release_geometry(self, release: Release) -> _ReleaseGeometry:
        wall, point, radius = release
        w = self.obstacles.wall_index(wall)
        p = np.asarray(point, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InvalidTargetError("must be 3 finite numbers [m]", field="target_point")
        r = float(radius)
        if not (math.isfinite(r) and r >= 0.0):
            raise InvalidTargetError(f"must be finite and >= 0, got {radius}", field="radius_m")
        rel = p - self.obstacles.wall_origin_m[w]
        # 1 nm off centre along u, as avoidance does: a point at the centre still has a
        # direction to the rim.
        uv = np.array(
            [rel @ self.obstacles.wall_u_axis[w] - 1e-9, rel @ self.obstacles.wall_v_axis[w]]
        )
        return _ReleaseGeometry(wall=w, hole_uv_m=uv, radius_m=r)

    def _released_by_link(self, data: CollisionData, rel: _ReleaseGeometry) -> dict[str, float]:
        """Clearance of link5 and the tool to the released wall (geometry placements of
        the last ``computeDistances``)."""
        ob = self.obstacles
        w = rel.wall
        bounds = ob.piece_bounds_m[ob.piece_wall == w]  # (P, 4): u0, u1, v0, v1
        s = np.linspace(-1.0, 1.0, RELEASE_SAMPLES)
        pts = []
        radii = []
        for gid, radius in self._released_geoms:
            oMg = data.geom_data.oMg[gid]
            half = float(self.geom_model.geometryObjects[gid].geometry.halfLength)
            axis = np.asarray(oMg.rotation)[:, 2]
            pts.append(np.asarray(oMg.translation) + np.outer(half * s, axis))
            radii.append(radius)
        axes = np.stack((ob.wall_u_axis[w], ob.wall_v_axis[w], ob.wall_normal[w]), axis=1)
        uvh = (np.concatenate(pts) - ob.wall_origin_m[w]) @ axes  # (N, 3)
        u, v, h = uvh[:, :1], uvh[:, 1:2], uvh[:, 2:]
        uc = np.minimum(np.maximum(u, bounds[:, 0]), bounds[:, 1])  # (N, P)
        vc = np.minimum(np.maximum(v, bounds[:, 2]), bounds[:, 3])
        du, dv = uc - rel.hole_uv_m[0], vc - rel.hole_uv_m[1]
        rho2 = du * du + dv * dv
        inside = rho2 < rel.radius_m * rel.radius_m
        if inside.any():
            fac = rel.radius_m / np.sqrt(np.maximum(rho2[inside], 1e-300))
            uc[inside] = rel.hole_uv_m[0] + du[inside] * fac
            vc[inside] = rel.hole_uv_m[1] + dv[inside] * fac
        d = np.sqrt((u - uc) ** 2 + (v - vc) ** 2 + h * h)
        behind = (h < 0.0) & (uc == u) & (vc == v)
        d = np.where(behind, h, d).min(axis=1).reshape(len(radii), RELEASE_SAMPLES).min(axis=1)
        margin = self.params.margin_for(WALL)
        return {
            self.geom_model.geometryObjects[gid].name: float(dk) - r - margin
            for (gid, r), dk in zip(self._released_geoms, d, strict=True)
        }

    def _released_clearance(self, data: CollisionData, rel: _ReleaseGeometry) -> float:
        return min(self._released_by_link(data, rel).values())


def _readonly(a: npt.ArrayLike) -> FloatArray:
    out = np.array(a, dtype=np.float64)
    out.flags.writeable = False
    return out


def _q(q_rad: npt.ArrayLike) -> FloatArray:
    q = np.asarray(q_rad, dtype=np.float64)
    if q.shape != (6,):
        raise ValueError(f"q_rad must have shape (6,), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"q_rad must be finite, got {q.tolist()}")
    return q


def _chain_reach(arm: ArmModel) -> FloatArray:
    """Length of the chain from each joint's origin to the tool frame [m] (constant:
    the links are rigid). No point of a link capsule is farther from a joint's axis."""
    data = arm.create_data()
    oMee = arm.forward(data, arm.neutral())
    pts = [np.array(data.oMi[j].translation) for j in range(1, arm.model.njoints)]
    pts.append(np.array(oMee.translation))
    seg = np.linalg.norm(np.diff(np.array(pts), axis=0), axis=1)
    return np.array([seg[j:].sum() for j in range(arm.model.nv)])
