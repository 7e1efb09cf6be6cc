"""Geometry of one ballast-tank compartment: walls, openings, rail, pipes, carriage.

The world frame ("tank frame") has its origin at a bottom corner of the compartment,
x along the rail, z up; all lengths in metres, angles in radians. Each wall is a
:class:`~controller.geometry.Rectangle` whose normal ``u_axis x v_axis`` points INTO the
tank, so that, seen from inside the tank, ``u`` points right and ``v`` points up. Wall
coordinates ``(u_m, v_m)`` are metres from the wall's origin corner along its axes.

The compartment is loaded from a TOML file (default :data:`DEFAULT_TANK_PATH`) with
:func:`load_tank`; every problem in the file raises
:class:`~controller.errors.ModelFileError` naming the offending field. Queries from users
(points on walls, rays, carriage positions) raise
:class:`~controller.errors.InvalidTargetError`.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.errors import InvalidTargetError, ModelFileError
from controller.geometry import Rectangle

FloatArray = npt.NDArray[np.float64]

#: The packaged default compartment.
DEFAULT_TANK_PATH = Path(__file__).parent / "models" / "tank.toml"

#: Tolerance for "on the wall rectangle" in wall coordinates [m].
WALL_EXTENT_TOL_M = 1e-9
#: Tolerance used when checking that walls, rail and carriage are consistent [m].
MODEL_TOL_M = 1e-6
#: Tolerance on axis norm / orthogonality in model files [-] (as in Rectangle).
AXIS_TOL = 1e-6


# --------------------------------------------------------------------------- helpers


def _ro(value: npt.ArrayLike, name: str, shape: tuple[int, ...] = (3,)) -> FloatArray:
    """Read-only finite float64 copy of ``value`` with ``shape``; ValueError naming ``name``."""
    arr = np.array(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    arr.flags.writeable = False
    return arr


def _finite(value: float, name: str) -> float:
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x}")
    return x


def _query_point(value: npt.ArrayLike, field_name: str) -> FloatArray:
    """A user-supplied 3-vector, or InvalidTargetError naming ``field_name``."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidTargetError(f"must be 3 numbers [m]: {exc}", field=field_name) from exc
    if arr.shape != (3,):
        raise InvalidTargetError(
            f"must be 3 numbers (x, y, z), got shape {arr.shape}", field=field_name
        )
    if not np.all(np.isfinite(arr)):
        raise InvalidTargetError(
            f"must be finite, got {arr.tolist()}; send real numbers", field=field_name
        )
    return arr


def _query_scalar(value: float, field_name: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidTargetError(f"must be a number, got {value!r}", field=field_name) from exc
    if not math.isfinite(x):
        raise InvalidTargetError(f"must be finite, got {x}; send a real number", field=field_name)
    return x


def _fmt(v: npt.ArrayLike) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in np.asarray(v, dtype=np.float64)) + "]"


class _ModelProblemError(ValueError):
    """A consistency problem in a tank model, with the model-file field it concerns."""

    def __init__(self, field_name: str, reason: str) -> None:
        self.field = field_name
        self.reason = reason
        super().__init__(f"{field_name}: {reason}")


# --------------------------------------------------------------------------- parts


@dataclass(frozen=True, kw_only=True)
class Opening:
    """A rectangular hole in a wall (e.g. a manhole), in that wall's coordinates.

    The rim belongs to the wall: a point is in the opening only if it lies strictly
    inside ``(u_min_m, u_max_m) x (v_min_m, v_max_m)``.

    Attributes:
        name: Name of the opening, unique within its wall.
        u_min_m: Lower bound along the wall's u axis [m].
        u_max_m: Upper bound along u [m], > ``u_min_m``.
        v_min_m: Lower bound along the wall's v axis [m].
        v_max_m: Upper bound along v [m], > ``v_min_m``.
    """

    name: str
    u_min_m: float
    u_max_m: float
    v_min_m: float
    v_max_m: float

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("name must be a non-empty string")
        for attr in ("u_min_m", "u_max_m", "v_min_m", "v_max_m"):
            object.__setattr__(self, attr, _finite(getattr(self, attr), attr))
        if not self.u_min_m < self.u_max_m:
            raise ValueError(f"u_min_m ({self.u_min_m}) must be < u_max_m ({self.u_max_m})")
        if not self.v_min_m < self.v_max_m:
            raise ValueError(f"v_min_m ({self.v_min_m}) must be < v_max_m ({self.v_max_m})")

    def contains(self, u_m: float, v_m: float) -> bool:
        """Whether wall coordinates ``(u_m, v_m)`` [m] lie strictly inside the opening."""
        return self.u_min_m < u_m < self.u_max_m and self.v_min_m < v_m < self.v_max_m


@dataclass(frozen=True, kw_only=True)
class Wall:
    """One planar wall of the compartment.

    Attributes:
        name: Wall name, unique within the tank (e.g. ``"floor"``).
        rect: The wall rectangle in the tank frame; ``rect.normal`` points into the tank.
        openings: Holes in the wall, each inside the rectangle.
    """

    name: str
    rect: Rectangle
    openings: tuple[Opening, ...] = ()

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("name must be a non-empty string")
        object.__setattr__(self, "openings", tuple(self.openings))
        names = [o.name for o in self.openings]
        if len(set(names)) != len(names):
            raise ValueError(f"opening names must be unique within wall {self.name!r}: {names}")
        tol = WALL_EXTENT_TOL_M
        for o in self.openings:
            if (
                o.u_min_m < -tol
                or o.u_max_m > self.rect.size_u_m + tol
                or o.v_min_m < -tol
                or o.v_max_m > self.rect.size_v_m + tol
            ):
                raise ValueError(
                    f"opening {o.name!r} ({o.u_min_m}..{o.u_max_m} x {o.v_min_m}..{o.v_max_m}) "
                    f"is not inside wall {self.name!r} (0..{self.rect.size_u_m} x "
                    f"0..{self.rect.size_v_m})"
                )

    @property
    def normal(self) -> FloatArray:
        """Inward unit normal in the tank frame [-], shape (3,), read-only."""
        return self.rect.normal

    @property
    def size_u_m(self) -> float:
        """Extent of the wall along u [m]."""
        return self.rect.size_u_m

    @property
    def size_v_m(self) -> float:
        """Extent of the wall along v [m]."""
        return self.rect.size_v_m

    def point(self, u_m: float, v_m: float) -> FloatArray:
        """Tank-frame point [m], shape (3,), at wall coordinates ``(u_m, v_m)`` [m]."""
        return self.rect.point(u_m, v_m)

    def to_uv(self, p_world_m: npt.ArrayLike) -> tuple[float, float, float]:
        """Wall coordinates of a tank-frame point.

        Returns:
            ``(u_m, v_m, w_m)``: coordinates of the projection onto the wall plane [m] and
            the signed distance from the plane along the inward normal [m] (> 0 inside).
        """
        return self.rect.to_uv(p_world_m)

    def opening_at(self, u_m: float, v_m: float) -> Opening | None:
        """The opening that contains ``(u_m, v_m)`` [m], if any."""
        for o in self.openings:
            if o.contains(u_m, v_m):
                return o
        return None

    def nearest_opening(self, u_m: float, v_m: float) -> tuple[Opening | None, float]:
        """The opening nearest ``(u_m, v_m)`` and the distance to its rim [m] (0 inside
        it); ``(None, inf)`` on a wall without openings."""
        best: tuple[Opening | None, float] = (None, math.inf)
        for o in self.openings:
            du = max(o.u_min_m - u_m, 0.0, u_m - o.u_max_m)
            dv = max(o.v_min_m - v_m, 0.0, v_m - o.v_max_m)
            d = math.hypot(du, dv)
            if d < best[1]:
                best = (o, d)
        return best

    def in_extent(self, u_m: float, v_m: float, tol_m: float = WALL_EXTENT_TOL_M) -> bool:
        """Whether ``(u_m, v_m)`` [m] lies on the rectangle (within ``tol_m``), holes ignored."""
        return (
            -tol_m <= u_m <= self.rect.size_u_m + tol_m
            and -tol_m <= v_m <= self.rect.size_v_m + tol_m
        )

    def contains(self, u_m: float, v_m: float) -> bool:
        """Whether ``(u_m, v_m)`` [m] is on solid wall: inside the rectangle (tolerance
        1e-9 m) and not strictly inside any opening. NaN gives False."""
        return self.in_extent(u_m, v_m) and self.opening_at(u_m, v_m) is None

    def corners_m(self) -> FloatArray:
        """The four corners in the tank frame [m], shape (4, 3)."""
        U, V = self.rect.size_u_m, self.rect.size_v_m
        return np.array(
            [self.point(0.0, 0.0), self.point(U, 0.0), self.point(U, V), self.point(0.0, V)]
        )


@dataclass(frozen=True, kw_only=True)
class Capsule:
    """A capsule: all points within ``radius_m`` of the segment [start_m, end_m].

    Attributes:
        name: Name (``"rail"`` for the rail).
        start_m: Segment start in the tank frame [m], shape (3,).
        end_m: Segment end in the tank frame [m], shape (3,) (may equal start: a sphere).
        radius_m: Radius [m], > 0.
    """

    name: str
    start_m: FloatArray
    end_m: FloatArray
    radius_m: float

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("name must be a non-empty string")
        object.__setattr__(self, "start_m", _ro(self.start_m, "start_m"))
        object.__setattr__(self, "end_m", _ro(self.end_m, "end_m"))
        r = _finite(self.radius_m, "radius_m")
        if r <= 0.0:
            raise ValueError(f"radius_m must be > 0, got {r}")
        object.__setattr__(self, "radius_m", r)

    @property
    def length_m(self) -> float:
        """Length of the axis segment [m]."""
        return float(np.linalg.norm(self.end_m - self.start_m))


@dataclass(frozen=True, kw_only=True)
class Box:
    """An axis-aligned box in the tank frame.

    Attributes:
        name: Name of the box.
        center_m: Centre in the tank frame [m], shape (3,).
        half_extents_m: Half sizes along tank x, y, z [m], shape (3,), all > 0.
    """

    name: str
    center_m: FloatArray
    half_extents_m: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_m", _ro(self.center_m, "center_m"))
        h = _ro(self.half_extents_m, "half_extents_m")
        if not np.all(h > 0.0):
            raise ValueError(f"half_extents_m must all be > 0, got {h.tolist()}")
        object.__setattr__(self, "half_extents_m", h)

    @property
    def min_m(self) -> FloatArray:
        """Minimum corner in the tank frame [m], shape (3,)."""
        return self.center_m - self.half_extents_m

    @property
    def max_m(self) -> FloatArray:
        """Maximum corner in the tank frame [m], shape (3,)."""
        return self.center_m + self.half_extents_m


@dataclass(frozen=True, kw_only=True)
class Carriage:
    """The carriage (robot body) riding on top of the rail.

    The carriage reference point is the point on the rail axis at ``position_m`` metres
    from the rail start, raised by the rail radius along tank z (the top of the rail).

    Attributes:
        position_m: Default carriage position along the rail, from the rail start [m].
        travel_min_m: Smallest reachable position along the rail [m].
        travel_max_m: Largest reachable position along the rail [m], >= ``travel_min_m``.
        body_size_m: Body box size along tank x, y, z [m], shape (3,), all > 0; its bottom
            face is centred on the reference point.
        arm_base_offset_m: Arm base origin relative to the reference point, in tank axes
            [m], shape (3,).
        arm_base_yaw_rad: Rotation of the arm base frame about tank z [rad]; 0 means the
            arm base axes are the tank axes.
    """

    position_m: float
    travel_min_m: float
    travel_max_m: float
    body_size_m: FloatArray
    arm_base_offset_m: FloatArray
    arm_base_yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        for attr in ("position_m", "travel_min_m", "travel_max_m", "arm_base_yaw_rad"):
            object.__setattr__(self, attr, _finite(getattr(self, attr), attr))
        if self.travel_min_m > self.travel_max_m:
            raise ValueError(
                f"travel_min_m ({self.travel_min_m}) must be <= travel_max_m ({self.travel_max_m})"
            )
        if not self.travel_min_m <= self.position_m <= self.travel_max_m:
            raise ValueError(
                f"position_m ({self.position_m}) must lie in the travel "
                f"[{self.travel_min_m}, {self.travel_max_m}]"
            )
        size = _ro(self.body_size_m, "body_size_m")
        if not np.all(size > 0.0):
            raise ValueError(f"body_size_m must all be > 0, got {size.tolist()}")
        object.__setattr__(self, "body_size_m", size)
        object.__setattr__(
            self, "arm_base_offset_m", _ro(self.arm_base_offset_m, "arm_base_offset_m")
        )


@dataclass(frozen=True, kw_only=True)
class WallHit:
    """The first wall hit by a ray.

    Attributes:
        wall: Name of the wall hit.
        u_m: Wall u coordinate of the hit [m].
        v_m: Wall v coordinate of the hit [m].
        p_world_m: Hit point in the tank frame [m], shape (3,).
        normal: Inward unit normal of the wall in the tank frame [-], shape (3,).
        distance_m: Euclidean distance from the ray origin to the hit [m], > 0.
    """

    wall: str
    u_m: float
    v_m: float
    p_world_m: FloatArray
    normal: FloatArray
    distance_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "p_world_m", _ro(self.p_world_m, "p_world_m"))
        object.__setattr__(self, "normal", _ro(self.normal, "normal"))
        if not (math.isfinite(self.distance_m) and self.distance_m > 0.0):
            raise ValueError(f"distance_m must be finite and > 0, got {self.distance_m}")


# --------------------------------------------------------------------------- tank


def _validate_tank(
    walls: tuple[Wall, ...], rail: Capsule, pipes: tuple[Capsule, ...], carriage: Carriage
) -> None:
    """Cross-part consistency; raises _ModelProblemError naming the model-file field."""
    if len(walls) < 4:
        raise _ModelProblemError(
            "walls", f"need at least 4 walls to close a volume, got {len(walls)}"
        )
    seen: dict[str, int] = {}
    for i, w in enumerate(walls):
        if w.name in seen:
            raise _ModelProblemError(
                f"walls[{i}].name", f"duplicate wall name {w.name!r} (also walls[{seen[w.name]}])"
            )
        seen[w.name] = i
    corners = np.concatenate([w.corners_m() for w in walls])
    centre = 0.5 * (corners.min(axis=0) + corners.max(axis=0))
    for i, w in enumerate(walls):
        side = w.to_uv(centre)[2]
        if side <= MODEL_TOL_M:
            raise _ModelProblemError(
                f"walls[{i}]",
                f"normal u_axis x v_axis = {_fmt(w.normal)} of wall {w.name!r} does not point "
                f"into the tank (the tank centre {_fmt(centre)} is {side:.6g} m along it); "
                "swap u_axis and v_axis (and move origin_m to the matching corner)",
            )
    for i, w in enumerate(walls):
        for c in w.corners_m():
            for other in walls:
                depth = other.to_uv(c)[2]
                if depth < -MODEL_TOL_M:
                    raise _ModelProblemError(
                        f"walls[{i}]",
                        f"corner {_fmt(c)} of wall {w.name!r} lies {-depth:.6g} m outside "
                        f"wall {other.name!r}; the walls do not form a closed convex box",
                    )
    for key, p in (("rail.start_m", rail.start_m), ("rail.end_m", rail.end_m)):
        for other in walls:
            depth = other.to_uv(p)[2]
            if depth < -MODEL_TOL_M:
                raise _ModelProblemError(
                    key, f"{_fmt(p)} is {-depth:.6g} m outside the tank (beyond {other.name!r})"
                )
    axis = rail.end_m - rail.start_m
    length = float(np.linalg.norm(axis))
    if length <= MODEL_TOL_M or np.linalg.norm(axis / length - (1.0, 0.0, 0.0)) > AXIS_TOL:
        raise _ModelProblemError(
            "rail.end_m",
            f"the rail must run along +x of the tank frame from start_m, got direction "
            f"{_fmt(axis)}",
        )
    if carriage.travel_min_m < -MODEL_TOL_M or carriage.travel_max_m > length + MODEL_TOL_M:
        raise _ModelProblemError(
            "carriage.travel_m",
            f"travel [{carriage.travel_min_m}, {carriage.travel_max_m}] m must lie within the "
            f"rail [0, {length:.6g}] m",
        )
    names = {"rail": "rail"}
    for k, pipe in enumerate(pipes):
        if pipe.name in names:
            raise _ModelProblemError(
                f"pipes[{k}].name",
                f"duplicate obstacle name {pipe.name!r} (also {names[pipe.name]})",
            )
        names[pipe.name] = f"pipes[{k}]"


@dataclass(frozen=True, kw_only=True)
class Tank:
    """One ballast-tank compartment in the tank (world) frame.

    Attributes:
        name: Name of the compartment.
        walls: The walls; normals point inward and together they bound a convex box.
        rail: The rail capsule, running along +x; its name is ``"rail"``.
        pipes: Piping and structure (rail posts) as capsules, names unique.
        carriage: Carriage geometry and travel.

    Raises:
        ValueError: On construction, if the parts are inconsistent (duplicate names,
            outward normal, rail not along +x, travel beyond the rail, ...).
    """

    name: str
    walls: tuple[Wall, ...]
    rail: Capsule
    pipes: tuple[Capsule, ...]
    carriage: Carriage
    _by_name: dict[str, Wall] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "walls", tuple(self.walls))
        object.__setattr__(self, "pipes", tuple(self.pipes))
        _validate_tank(self.walls, self.rail, self.pipes, self.carriage)
        object.__setattr__(self, "_by_name", {w.name: w for w in self.walls})

    # ---------------------------------------------------------------- walls

    def wall(self, name: str) -> Wall:
        """The wall called ``name``.

        Raises:
            InvalidTargetError: No such wall; the reason lists the valid names.
        """
        try:
            return self._by_name[name]
        except (KeyError, TypeError):
            valid = ", ".join(self._by_name)
            raise InvalidTargetError(
                f"unknown wall {name!r}; valid walls: {valid}", field="wall"
            ) from None

    def point_on_wall(self, name: str, u_m: float, v_m: float) -> tuple[FloatArray, FloatArray]:
        """Tank-frame point and inward normal at wall coordinates ``(u_m, v_m)``.

        Args:
            name: Wall name.
            u_m: Coordinate along the wall's u axis [m], in ``[0, size_u]``.
            v_m: Coordinate along the wall's v axis [m], in ``[0, size_v]``.

        Returns:
            ``(p_world_m, normal)``: the point [m], shape (3,), and the inward unit
            normal [-], shape (3,), both in the tank frame.

        Raises:
            InvalidTargetError: Unknown wall, non-finite coordinate, coordinate outside
                the wall (the reason gives the excess and the valid ranges), or a point
                inside an opening (the reason names it).
        """
        wall = self.wall(name)
        u = _query_scalar(u_m, "u_m")
        v = _query_scalar(v_m, "v_m")
        U, V = wall.size_u_m, wall.size_v_m
        tol = WALL_EXTENT_TOL_M
        ranges = f"valid ranges on {wall.name!r}: u_m in [0, {U:g}] m, v_m in [0, {V:g}] m"
        for key, x, top in (("u_m", u, U), ("v_m", v, V)):
            if x < -tol or x > top + tol:
                excess = -x if x < 0.0 else x - top
                raise InvalidTargetError(
                    f"{key} = {x:g} m is {excess:.4g} m outside wall {wall.name!r}; {ranges}",
                    field=key,
                )
        opening = wall.opening_at(u, v)
        if opening is not None:
            raise InvalidTargetError(
                f"(u_m, v_m) = ({u:g}, {v:g}) m lies in opening {opening.name!r} of wall "
                f"{wall.name!r} (u_m in ({opening.u_min_m:g}, {opening.u_max_m:g}), v_m in "
                f"({opening.v_min_m:g}, {opening.v_max_m:g})); pick a point on solid wall",
                field="u_m,v_m",
            )
        return wall.point(u, v), wall.normal

    def locate(
        self, p_world_m: npt.ArrayLike, *, tolerance_m: float = 0.005
    ) -> tuple[Wall, float, float]:
        """Which wall a tank-frame point lies on.

        A point is on a wall if it is within ``tolerance_m`` of the wall plane and its
        projection is within ``tolerance_m`` of the wall rectangle and not in an opening.
        Near an edge or a corner, the wall whose plane is nearest wins.

        Args:
            p_world_m: The point in the tank frame [m], shape (3,).
            tolerance_m: Distance tolerance [m], >= 0.

        Returns:
            ``(wall, u_m, v_m)`` with the wall coordinates [m] clamped to the wall extent.

        Raises:
            InvalidTargetError: Non-finite point, point outside the tank, in the interior
                farther than ``tolerance_m`` from every wall, or in an opening.
        """
        p = _query_point(p_world_m, "p_world_m")
        tol = _query_scalar(tolerance_m, "tolerance_m")
        if tol < 0.0:
            raise InvalidTargetError(f"must be >= 0, got {tol}", field="tolerance_m")
        uvw = [(w, *w.to_uv(p)) for w in self.walls]
        deepest = min(uvw, key=lambda x: x[3])
        if deepest[3] < -tol:
            raise InvalidTargetError(
                f"{_fmt(p)} m is {-deepest[3]:.4g} m outside the tank, beyond wall "
                f"{deepest[0].name!r}",
                field="p_world_m",
            )
        candidates = sorted(
            (x for x in uvw if x[3] <= tol and x[0].in_extent(x[1], x[2], tol)),
            key=lambda x: abs(x[3]),
        )
        for wall, u, v, _ in candidates:
            uc = min(max(u, 0.0), wall.size_u_m)
            vc = min(max(v, 0.0), wall.size_v_m)
            if wall.opening_at(uc, vc) is None:
                return wall, uc, vc
        if candidates:
            wall, u, v, _ = candidates[0]
            opening = wall.opening_at(u, v)
            name = opening.name if opening is not None else "?"
            raise InvalidTargetError(
                f"{_fmt(p)} m lies in opening {name!r} of wall {wall.name!r}, not on the wall",
                field="p_world_m",
            )
        nearest = min(uvw, key=lambda x: x[3])
        raise InvalidTargetError(
            f"{_fmt(p)} m is inside the tank, {nearest[3]:.4g} m from the nearest wall "
            f"{nearest[0].name!r} (tolerance {tol:g} m), not on a wall",
            field="p_world_m",
        )

    def contains(self, p_world_m: npt.ArrayLike) -> bool:
        """Whether a tank-frame point [m] is inside the compartment (walls included,
        1e-9 m tolerance), i.e. on the inner side of every wall plane; openings ignored.

        Raises:
            InvalidTargetError: The point is not a finite 3-vector.
        """
        p = _query_point(p_world_m, "p_world_m")
        return all(w.to_uv(p)[2] >= -WALL_EXTENT_TOL_M for w in self.walls)

    def raycast(self, origin_m: npt.ArrayLike, direction: npt.ArrayLike) -> WallHit | None:
        """The first wall hit by the ray ``origin_m + t direction``, ``t > 0``.

        Only the inner faces of the walls are hit (rays travelling against the inward
        normal); a ray from outside passes through the near walls, as in a 3D view with
        back-face culling. A hit point inside an opening does not count: the ray passes
        through the opening and that wall is skipped. Pipes and the rail are ignored.

        Args:
            origin_m: Ray origin in the tank frame [m], shape (3,).
            direction: Ray direction in the tank frame, shape (3,), any non-zero length.

        Returns:
            The nearest hit, or None if the ray hits no solid wall.

        Raises:
            InvalidTargetError: Non-finite origin, or zero / non-finite direction.
        """
        o = _query_point(origin_m, "origin_m")
        d = _query_point(direction, "direction")
        norm = float(np.linalg.norm(d))
        if norm == 0.0:
            raise InvalidTargetError("must be non-zero", field="direction")
        d = d / norm
        best: WallHit | None = None
        for wall in self.walls:
            cos = float(np.dot(wall.normal, d))
            if cos >= -1e-12:
                continue  # parallel to the wall or hitting its back face
            height = wall.to_uv(o)[2]
            t = height / -cos
            if t <= 0.0 or (best is not None and t >= best.distance_m):
                continue
            p = o + t * d
            u, v, _ = wall.to_uv(p)
            if not wall.contains(u, v):
                continue
            best = WallHit(
                wall=wall.name,
                u_m=min(max(u, 0.0), wall.size_u_m),
                v_m=min(max(v, 0.0), wall.size_v_m),
                p_world_m=p,
                normal=wall.normal,
                distance_m=t,
            )
        return best

    # ---------------------------------------------------------------- carriage

    def _carriage_position(self, carriage_position_m: float | None) -> float:
        c = self.carriage
        if carriage_position_m is None:
            return c.position_m
        s = _query_scalar(carriage_position_m, "carriage_position_m")
        if not c.travel_min_m <= s <= c.travel_max_m:
            raise InvalidTargetError(
                f"{s:g} m is outside the carriage travel [{c.travel_min_m:g}, "
                f"{c.travel_max_m:g}] m along the rail",
                field="carriage_position_m",
            )
        return s

    def carriage_reference_m(self, carriage_position_m: float | None = None) -> FloatArray:
        """Carriage reference point in the tank frame [m], shape (3,): the point on the
        rail axis ``carriage_position_m`` metres from the rail start (None: the default
        position), raised by the rail radius along z.

        Raises:
            InvalidTargetError: Non-finite position or outside the travel range.
        """
        s = self._carriage_position(carriage_position_m)
        rail = self.rail
        axis = (rail.end_m - rail.start_m) / rail.length_m
        return rail.start_m + s * axis + np.array([0.0, 0.0, rail.radius_m])

    def T_world_base(self, carriage_position_m: float | None = None) -> pin.SE3:
        """Placement of the arm base frame in the tank frame.

        Args:
            carriage_position_m: Carriage position along the rail from its start [m];
                None for the default ``carriage.position_m``.

        Returns:
            ``T_world_base``: rotation ``Rz(arm_base_yaw_rad)`` and translation
            ``reference + arm_base_offset_m`` [m] (see :meth:`carriage_reference_m`).

        Raises:
            InvalidTargetError: Non-finite position or outside the travel range.
        """
        p = self.carriage_reference_m(carriage_position_m) + self.carriage.arm_base_offset_m
        yaw = self.carriage.arm_base_yaw_rad
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) + 0.0  # no -0.0
        return pin.SE3(R, p)

    def robot_body(self, carriage_position_m: float | None = None) -> Box:
        """The carriage body box (name ``"carriage"``) in the tank frame, its bottom face
        centred on the carriage reference point.

        Raises:
            InvalidTargetError: Non-finite position or outside the travel range.
        """
        ref = self.carriage_reference_m(carriage_position_m)
        half = 0.5 * self.carriage.body_size_m
        return Box(
            name="carriage", center_m=ref + np.array([0.0, 0.0, half[2]]), half_extents_m=half
        )

    def obstacle_capsules(self) -> tuple[Capsule, ...]:
        """The rail followed by the pipes, as capsules in the tank frame."""
        return (self.rail, *self.pipes)


# --------------------------------------------------------------------------- loading


class _Reader:
    """Typed access to a parsed TOML document; every failure is a ModelFileError."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, field_name: str, reason: str) -> NoReturn:
        raise ModelFileError(self.path, field_name, reason)

    def table(
        self, value: Any, field_name: str, required: tuple[str, ...], optional: tuple[str, ...]
    ) -> dict[str, Any]:
        prefix = f"{field_name}." if field_name else ""
        if not isinstance(value, dict):
            self.fail(field_name, f"must be a table, got {type(value).__name__}")
        allowed = required + optional
        for key in value:
            if key not in allowed:
                self.fail(
                    f"{prefix}{key}", f"unknown key {key!r}; allowed keys: {', '.join(allowed)}"
                )
        for key in required:
            if key not in value:
                self.fail(f"{prefix}{key}", "missing required key")
        return value

    def array_of_tables(self, value: Any, field_name: str) -> list[Any]:
        if not isinstance(value, list):
            self.fail(field_name, f"must be an array of tables, got {type(value).__name__}")
        return value

    def string(self, value: Any, field_name: str) -> str:
        if not isinstance(value, str) or not value:
            self.fail(field_name, f"must be a non-empty string, got {value!r}")
        return value

    def number(self, value: Any, field_name: str, *, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(field_name, f"must be a number, got {value!r}")
        x = float(value)
        if not math.isfinite(x):
            self.fail(field_name, f"must be finite, got {x}")
        if positive and x <= 0.0:
            self.fail(field_name, f"must be > 0, got {x:g}")
        return x

    def numbers(
        self, value: Any, field_name: str, n: int, what: str, *, positive: bool = False
    ) -> FloatArray:
        ok = isinstance(value, list) and len(value) == n
        if ok:
            ok = all(
                not isinstance(x, bool)
                and isinstance(x, int | float)
                and math.isfinite(x)
                and (not positive or x > 0)
                for x in value
            )
        if not ok:
            kind = "positive finite numbers" if positive else "finite numbers"
            self.fail(field_name, f"must be {n} {kind} {what}, got {value!r}")
        return np.array(value, dtype=np.float64)

    def unit_axis(self, value: Any, field_name: str) -> FloatArray:
        axis = self.numbers(value, field_name, 3, "(a unit vector)")
        norm = float(np.linalg.norm(axis))
        if abs(norm - 1.0) > AXIS_TOL:
            self.fail(field_name, f"must be a unit vector, got {_fmt(axis)} with norm {norm:.6g}")
        return axis


def _parse_wall(r: _Reader, value: Any, i: int) -> Wall:
    f = f"walls[{i}]"
    t = r.table(value, f, ("name", "origin_m", "u_axis", "v_axis", "size_m"), ("openings",))
    name = r.string(t["name"], f"{f}.name")
    origin = r.numbers(t["origin_m"], f"{f}.origin_m", 3, "(x, y, z) [m]")
    u_axis = r.unit_axis(t["u_axis"], f"{f}.u_axis")
    v_axis = r.unit_axis(t["v_axis"], f"{f}.v_axis")
    dot = float(np.dot(u_axis, v_axis))
    if abs(dot) > AXIS_TOL:
        r.fail(f"{f}.u_axis", f"must be orthogonal to v_axis, got u_axis . v_axis = {dot:.6g}")
    size = r.numbers(t["size_m"], f"{f}.size_m", 2, "[size_u, size_v] in metres", positive=True)
    rect = Rectangle(
        origin_m=origin, u_axis=u_axis, v_axis=v_axis, size_u_m=size[0], size_v_m=size[1]
    )
    openings: list[Opening] = []
    for k, ov in enumerate(r.array_of_tables(t.get("openings", []), f"{f}.openings")):
        fo = f"{f}.openings[{k}]"
        ot = r.table(ov, fo, ("name", "u_m", "v_m"), ())
        oname = r.string(ot["name"], f"{fo}.name")
        if any(o.name == oname for o in openings):
            r.fail(f"{fo}.name", f"duplicate opening name {oname!r} in wall {name!r}")
        bounds: list[float] = []
        for key, top in (("u_m", size[0]), ("v_m", size[1])):
            lo, hi = r.numbers(ot[key], f"{fo}.{key}", 2, "[min, max] in metres")
            if not lo < hi:
                r.fail(f"{fo}.{key}", f"min must be < max, got [{lo:g}, {hi:g}]")
            if lo < 0.0 or hi > top + WALL_EXTENT_TOL_M:
                r.fail(
                    f"{fo}.{key}",
                    f"[{lo:g}, {hi:g}] must lie within the wall extent [0, {top:g}] m",
                )
            bounds += [lo, hi]
        openings.append(
            Opening(
                name=oname,
                u_min_m=bounds[0],
                u_max_m=bounds[1],
                v_min_m=bounds[2],
                v_max_m=bounds[3],
            )
        )
    return Wall(name=name, rect=rect, openings=tuple(openings))


def _parse_capsule(r: _Reader, value: Any, f: str, name: str | None) -> Capsule:
    keys = ("start_m", "end_m", "radius_m")
    t = r.table(value, f, keys if name is not None else ("name", *keys), ())
    cname = name if name is not None else r.string(t["name"], f"{f}.name")
    return Capsule(
        name=cname,
        start_m=r.numbers(t["start_m"], f"{f}.start_m", 3, "(x, y, z) [m]"),
        end_m=r.numbers(t["end_m"], f"{f}.end_m", 3, "(x, y, z) [m]"),
        radius_m=r.number(t["radius_m"], f"{f}.radius_m", positive=True),
    )


def _parse_carriage(r: _Reader, value: Any) -> Carriage:
    f = "carriage"
    t = r.table(
        value,
        f,
        ("position_m", "travel_m", "body_size_m", "arm_base_offset_m"),
        ("arm_base_yaw_rad",),
    )
    lo, hi = r.numbers(t["travel_m"], f"{f}.travel_m", 2, "[min, max] in metres")
    if lo > hi:
        r.fail(f"{f}.travel_m", f"min must be <= max, got [{lo:g}, {hi:g}]")
    pos = r.number(t["position_m"], f"{f}.position_m")
    if not lo <= pos <= hi:
        r.fail(f"{f}.position_m", f"{pos:g} m must lie within carriage.travel_m [{lo:g}, {hi:g}]")
    return Carriage(
        position_m=pos,
        travel_min_m=lo,
        travel_max_m=hi,
        body_size_m=r.numbers(
            t["body_size_m"], f"{f}.body_size_m", 3, "(x, y, z) [m]", positive=True
        ),
        arm_base_offset_m=r.numbers(t["arm_base_offset_m"], f"{f}.arm_base_offset_m", 3, "[m]"),
        arm_base_yaw_rad=r.number(t.get("arm_base_yaw_rad", 0.0), f"{f}.arm_base_yaw_rad"),
    )


def load_tank(path: str | Path | None = None) -> Tank:
    """Load a compartment from a TOML file.

    Args:
        path: The file; None for the packaged default :data:`DEFAULT_TANK_PATH`.

    Returns:
        The validated tank.

    Raises:
        ModelFileError: The file is missing or unreadable (field ``""``), is not valid
            TOML (field ``""``, with the parser's line and column), or any field is
            missing, unknown, of the wrong type, non-finite or inconsistent (the field is
            named, e.g. ``walls[2].size_m``, ``rail.radius_m``, ``carriage.position_m``).
    """
    p = DEFAULT_TANK_PATH if path is None else Path(path)
    r = _Reader(p)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        r.fail("", "file not found")
    except OSError as exc:
        r.fail("", f"cannot read the file: {exc.strerror or exc}")
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        r.fail("", f"not UTF-8 text: {exc}")
    except tomllib.TOMLDecodeError as exc:
        r.fail("", f"TOML syntax error: {exc}")

    top = r.table(doc, "", ("walls", "rail", "carriage"), ("name", "pipes"))
    name = r.string(top.get("name", p.stem), "name")
    walls = tuple(
        _parse_wall(r, w, i) for i, w in enumerate(r.array_of_tables(top["walls"], "walls"))
    )
    rail = _parse_capsule(r, top["rail"], "rail", "rail")
    pipes = tuple(
        _parse_capsule(r, v, f"pipes[{k}]", None)
        for k, v in enumerate(r.array_of_tables(top.get("pipes", []), "pipes"))
    )
    carriage = _parse_carriage(r, top["carriage"])
    try:
        return Tank(name=name, walls=walls, rail=rail, pipes=pipes, carriage=carriage)
    except _ModelProblemError as exc:
        r.fail(exc.field, exc.reason)
