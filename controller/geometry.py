"""Distance primitives for collision checking and wall picking (spec appendix C).

All coordinates are in one common Cartesian frame chosen by the caller (in practice the
tank/world frame), in metres. Segments are parametrised as ``P(s) = P0 + s (P1 - P0)``
with ``s`` in ``[0, 1]``, which is ``(1 - s) P0 + s P1``.

The segment-segment routines use Ericson's clamping scheme (Real-Time Collision
Detection, sec. 5.1.9): the convex quadratic ``R(s, t) = |P(s) - Q(t)|^2`` is minimised
over the unit square by taking the unconstrained line-line minimiser, clamping ``s``,
solving for the optimal ``t`` given ``s``, and, if that ``t`` leaves ``[0, 1]``, clamping
``t`` and re-solving for ``s``. Degenerate segments (points) and parallel segments are
handled explicitly, so no division by a vanishing quantity ever happens. The scalar and
the batch version evaluate the same arithmetic in the same order and therefore agree to
the last bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Squared segment length [m^2] below which a segment is treated as a point (1e-12 m).
DEGENERATE_LENGTH_SQ_M2 = 1e-24
#: Relative threshold on ``a e - b^2`` below which two segments are treated as parallel.
PARALLEL_REL_TOL = 1e-14
#: Tolerance on axis norm and orthogonality for :class:`Rectangle` [-].
AXIS_TOL = 1e-6


def _vec3(value: npt.ArrayLike, name: str) -> FloatArray:
    """Convert to a read-only finite float64 (3,) array or raise ValueError naming ``name``."""
    arr = np.array(value, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name} must be a 3-vector, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    arr.flags.writeable = False
    return arr


def _clamp01(x: float) -> float:
    return 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)


@dataclass(frozen=True, kw_only=True)
class SegmentPair:
    """Closest points between two segments.

    Attributes:
        distance_m: Minimum distance between the segments [m].
        s: Parameter of the closest point on P, in ``[0, 1]``.
        t: Parameter of the closest point on Q, in ``[0, 1]``.
        c_p: Closest point on P, ``P0 + s (P1 - P0)`` [m], shape (3,).
        c_q: Closest point on Q, ``Q0 + t (Q1 - Q0)`` [m], shape (3,).
    """

    distance_m: float
    s: float
    t: float
    c_p: FloatArray
    c_q: FloatArray

    def __post_init__(self) -> None:
        if not (0.0 <= self.s <= 1.0 and 0.0 <= self.t <= 1.0):
            raise ValueError(f"s and t must lie in [0, 1], got s={self.s}, t={self.t}")
        if not (np.isfinite(self.distance_m) and self.distance_m >= 0.0):
            raise ValueError(f"distance_m must be finite and >= 0, got {self.distance_m}")
        object.__setattr__(self, "c_p", _vec3(self.c_p, "c_p"))
        object.__setattr__(self, "c_q", _vec3(self.c_q, "c_q"))


def _dot(x: FloatArray, y: FloatArray) -> float:
    return float(x[0] * y[0] + x[1] * y[1] + x[2] * y[2])


def segment_segment_closest(
    p0: npt.ArrayLike, p1: npt.ArrayLike, q0: npt.ArrayLike, q1: npt.ArrayLike
) -> SegmentPair:
    """Closest points between segment P = [p0, p1] and segment Q = [q0, q1].

    Minimises ``R(s, t) = |P(s) - Q(t)|^2`` over ``(s, t)`` in the unit square. Either
    segment may be degenerate (a point; length below 1e-12 m); for parallel segments,
    whose closest pair is not unique, one valid pair is returned.

    Args:
        p0: Start of P [m], shape (3,), any common frame.
        p1: End of P [m], shape (3,).
        q0: Start of Q [m], shape (3,).
        q1: End of Q [m], shape (3,).

    Returns:
        The distance [m], the parameters ``s``, ``t`` and the closest points.

    Raises:
        ValueError: An input is not a finite 3-vector.
    """
    P0 = _vec3(p0, "p0")
    P1 = _vec3(p1, "p1")
    Q0 = _vec3(q0, "q0")
    Q1 = _vec3(q1, "q1")
    d1 = P1 - P0
    d2 = Q1 - Q0
    r = P0 - Q0
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    b = _dot(d1, d2)
    c = _dot(d1, r)
    f = _dot(d2, r)
    p_point = a <= DEGENERATE_LENGTH_SQ_M2
    q_point = e <= DEGENERATE_LENGTH_SQ_M2
    if p_point and q_point:
        s = t = 0.0
    elif p_point:
        # s = 0; t: projection of P0 onto Q.
        s = 0.0
        t = _clamp01(f / e)
    elif q_point:
        # t = 0; s: projection of Q0 onto P.
        t = 0.0
        s = _clamp01(-c / a)
    else:
        denom = a * e - b * b  # = a e sin^2(angle) >= 0
        # Line-line minimiser for s, clamped; s = 0 for (nearly) parallel segments.
        s = _clamp01((b * f - c * e) / denom) if denom > PARALLEL_REL_TOL * a * e else 0.0
        t = (b * s + f) / e  # best t for this s
        if t < 0.0:
            t = 0.0
            s = _clamp01(-c / a)  # best s for t = 0
        elif t > 1.0:
            t = 1.0
            s = _clamp01((b - c) / a)  # best s for t = 1
    c_p = P0 + s * d1
    c_q = Q0 + t * d2
    diff = c_p - c_q
    return SegmentPair(distance_m=float(np.sqrt(_dot(diff, diff))), s=s, t=t, c_p=c_p, c_q=c_q)


def _as_n3(value: npt.ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    return arr


def segments_distance_batch(
    P0: npt.ArrayLike, P1: npt.ArrayLike, Q0: npt.ArrayLike, Q1: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Vectorised :func:`segment_segment_closest` over N segment pairs.

    Pair ``i`` is P = [P0[i], P1[i]] and Q = [Q0[i], Q1[i]]. Same algorithm and the same
    floating-point operations as the scalar version, branch-free with masks, without a
    Python loop (about 30 us for N = 20). Non-finite inputs propagate as NaN.

    Args:
        P0: Starts of the P segments [m], shape (N, 3).
        P1: Ends of the P segments [m], shape (N, 3).
        Q0: Starts of the Q segments [m], shape (N, 3).
        Q1: Ends of the Q segments [m], shape (N, 3).

    Returns:
        ``(distance_m, c_p, c_q)``: distances [m] shape (N,), closest points on P and on
        Q [m] shape (N, 3).

    Raises:
        ValueError: The inputs do not all have the same shape (N, 3).
    """
    p0 = _as_n3(P0, "P0")
    p1 = _as_n3(P1, "P1")
    q0 = _as_n3(Q0, "Q0")
    q1 = _as_n3(Q1, "Q1")
    if not (p0.shape == p1.shape == q0.shape == q1.shape):
        raise ValueError(
            f"P0, P1, Q0, Q1 must share one shape, got {p0.shape}, {p1.shape}, "
            f"{q0.shape}, {q1.shape}"
        )
    n = p0.shape[0]
    # All five dot products in one multiply and one reduction:
    # (a, e, b, c, f) = (d1.d1, d2.d2, d1.d2, d1.r, d2.r).
    lhs = np.empty((5, n, 3))
    rhs = np.empty((5, n, 3))
    d1 = np.subtract(p1, p0, out=lhs[0])
    d2 = np.subtract(q1, q0, out=lhs[1])
    lhs[2] = d1
    lhs[3] = d1
    lhs[4] = d2
    rhs[0] = d1
    rhs[1] = d2
    rhs[2] = d2
    np.subtract(p0, q0, out=rhs[3])
    rhs[4] = rhs[3]
    a, e, b, c, f = (lhs * rhs).sum(axis=-1)

    p_point = a <= DEGENERATE_LENGTH_SQ_M2
    q_point = e <= DEGENERATE_LENGTH_SQ_M2
    a_safe = np.where(p_point, 1.0, a)
    # 1/inf = 0 gives t = 0 when Q is a point.
    e_safe = np.where(q_point, np.inf, e)
    denom = a * e - b * b
    skew = (denom > PARALLEL_REL_TOL * a * e) & ~p_point & ~q_point
    # Line-line s, clamped; (b f - c e) / inf = 0 for parallel or degenerate pairs.
    s = np.minimum(np.maximum((b * f - c * e) / np.where(skew, denom, np.inf), 0.0), 1.0)
    t = (b * s + f) / e_safe
    t_c = np.minimum(np.maximum(t, 0.0), 1.0)
    # Where t was clamped (or Q is a point, t = 0): best s for that t.
    s_re = np.minimum(np.maximum((b * t_c - c) / a_safe, 0.0), 1.0)
    s = np.where((t_c != t) | q_point, s_re, s)
    s = np.where(p_point, 0.0, s)

    c_p = p0 + s[:, None] * d1
    c_q = q0 + t_c[:, None] * d2
    diff = c_p - c_q
    distance = np.sqrt((diff * diff).sum(axis=-1))
    return distance, c_p, c_q


def point_segment_distance(p: npt.ArrayLike, a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """Distance from point ``p`` to segment [a, b] (which may be degenerate).

    Args:
        p: The point [m], shape (3,).
        a: Segment start [m], shape (3,).
        b: Segment end [m], shape (3,).

    Returns:
        The Euclidean distance [m].
    """
    P = _vec3(p, "p")
    A = _vec3(a, "a")
    B = _vec3(b, "b")
    d = B - A
    dd = _dot(d, d)
    t = 0.0 if dd <= DEGENERATE_LENGTH_SQ_M2 else _clamp01(_dot(P - A, d) / dd)
    diff = P - (A + t * d)
    return float(np.sqrt(_dot(diff, diff)))


@dataclass(frozen=True, kw_only=True)
class Rectangle:
    """A planar rectangle ``{origin + u u_axis + v v_axis : 0 <= u <= U, 0 <= v <= V}``.

    Attributes:
        origin_m: The corner at ``(u, v) = (0, 0)`` [m], shape (3,), in the caller's frame.
        u_axis: Unit direction of increasing ``u`` [-], shape (3,).
        v_axis: Unit direction of increasing ``v``, orthogonal to ``u_axis`` [-], shape (3,).
        size_u_m: Extent ``U`` along ``u_axis`` [m], > 0.
        size_v_m: Extent ``V`` along ``v_axis`` [m], > 0.

    Raises:
        ValueError: On construction, naming the field, if an axis is not unit length or
            the axes are not orthogonal (tolerance 1e-6), or a size is not positive.
    """

    origin_m: FloatArray
    u_axis: FloatArray
    v_axis: FloatArray
    size_u_m: float
    size_v_m: float
    _normal: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin_m", _vec3(self.origin_m, "origin_m"))
        for name in ("u_axis", "v_axis"):
            axis = _vec3(getattr(self, name), name)
            norm = float(np.linalg.norm(axis))
            if abs(norm - 1.0) > AXIS_TOL:
                raise ValueError(f"{name} must be a unit vector, got norm {norm:.9g}")
            object.__setattr__(self, name, axis)
        dot = _dot(self.u_axis, self.v_axis)
        if abs(dot) > AXIS_TOL:
            raise ValueError(f"u_axis and v_axis must be orthogonal, got u_axis . v_axis = {dot}")
        for name in ("size_u_m", "size_v_m"):
            value = float(getattr(self, name))
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
            object.__setattr__(self, name, value)
        n = np.cross(self.u_axis, self.v_axis)
        n = n / np.linalg.norm(n)
        n.flags.writeable = False
        object.__setattr__(self, "_normal", n)

    @property
    def normal(self) -> FloatArray:
        """Unit normal ``u_axis x v_axis`` [-], shape (3,), read-only."""
        return self._normal

    def point(self, u: float, v: float) -> FloatArray:
        """Point at rectangle coordinates ``(u, v)`` [m] (not restricted to the extent).

        Returns:
            ``origin_m + u u_axis + v v_axis`` [m], shape (3,).
        """
        return self.origin_m + u * self.u_axis + v * self.v_axis

    def to_uv(self, p: npt.ArrayLike) -> tuple[float, float, float]:
        """Rectangle coordinates of point ``p`` [m].

        Returns:
            ``(u, v, w)`` [m]: the coordinates of the projection of ``p`` onto the plane
            and the signed distance ``w`` of ``p`` along :attr:`normal`.
        """
        d = np.asarray(p, dtype=np.float64) - self.origin_m
        return _dot(d, self.u_axis), _dot(d, self.v_axis), _dot(d, self.normal)


@dataclass(frozen=True, kw_only=True)
class PointRectangle:
    """Closest point of a rectangle to a query point.

    Attributes:
        distance_m: Distance from the query point to the rectangle [m].
        closest_m: Closest point on the rectangle [m], shape (3,).
        region: Voronoi region of the projection (figure C.1), see
            :func:`point_rectangle_closest`.
    """

    distance_m: float
    closest_m: FloatArray
    region: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "closest_m", _vec3(self.closest_m, "closest_m"))
        if self.region not in range(9):
            raise ValueError(f"region must be in 0..8, got {self.region}")


#: Region number indexed by (u class, v class), class 0: < 0, 1: in range, 2: > extent.
_REGION = ((1, 8, 7), (2, 0, 6), (3, 4, 5))


def point_rectangle_closest(p: npt.ArrayLike, rect: Rectangle) -> PointRectangle:
    """Closest point of ``rect`` to ``p``, with the region of figure C.1.

    With ``(u, v)`` the projection of ``p`` in rectangle coordinates and ``U``, ``V`` the
    sizes, the regions are numbered (boundaries belong to the inner region)::

        7 | 6 | 5        0: 0 <= u <= U, 0 <= v <= V  (distance to the plane)
        --+---+--        2: v < 0,  8: u < 0,  4: u > U,  6: v > V  (beside an edge)
        8 | 0 | 4        1: u < 0, v < 0    3: u > U, v < 0        (beyond a corner)
        --+---+--        5: u > U, v > V    7: u < 0, v > V
        1 | 2 | 3        (u to the right, v up)

    Args:
        p: The query point [m], shape (3,), same frame as ``rect``.
        rect: The rectangle.

    Returns:
        Distance [m], closest point [m] and region number.
    """
    P = _vec3(p, "p")
    u, v, _ = rect.to_uv(P)
    uc = min(max(u, 0.0), rect.size_u_m)
    vc = min(max(v, 0.0), rect.size_v_m)
    iu = 0 if u < 0.0 else (2 if u > rect.size_u_m else 1)
    iv = 0 if v < 0.0 else (2 if v > rect.size_v_m else 1)
    closest = rect.point(uc, vc)
    diff = P - closest
    return PointRectangle(
        distance_m=float(np.sqrt(_dot(diff, diff))), closest_m=closest, region=_REGION[iu][iv]
    )


def points_rectangles_distance_batch(
    points: npt.ArrayLike,
    origins: npt.ArrayLike,
    u_axes: npt.ArrayLike,
    v_axes: npt.ArrayLike,
    sizes: npt.ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """Distances from N points to M rectangles, vectorised.

    Rectangle ``j`` is ``origins[j] + u u_axes[j] + v v_axes[j]`` with ``0 <= u <=
    sizes[j, 0]``, ``0 <= v <= sizes[j, 1]``; axes must be unit and orthogonal (not
    checked here, see :class:`Rectangle`).

    Args:
        points: Query points [m], shape (N, 3).
        origins: Rectangle corners [m], shape (M, 3).
        u_axes: Unit u axes [-], shape (M, 3).
        v_axes: Unit v axes [-], shape (M, 3).
        sizes: ``(size_u, size_v)`` [m], shape (M, 2).

    Returns:
        ``(distance_m, signed_normal_offset_m)``, both shape (N, M) [m]: the Euclidean
        distance to the rectangle, and the signed distance to its plane along
        ``u_axis x v_axis``.
    """
    pts = _as_n3(points, "points")
    org = _as_n3(origins, "origins")
    ua = _as_n3(u_axes, "u_axes")
    va = _as_n3(v_axes, "v_axes")
    sz = np.asarray(sizes, dtype=np.float64)
    m = org.shape[0]
    if ua.shape[0] != m or va.shape[0] != m or sz.shape != (m, 2):
        raise ValueError(
            f"origins, u_axes, v_axes must be (M, 3) and sizes (M, 2), got {org.shape}, "
            f"{ua.shape}, {va.shape}, {sz.shape}"
        )
    normals = np.cross(ua, va)
    d = pts[:, None, :] - org[None, :, :]
    u = np.einsum("nmk,mk->nm", d, ua)
    v = np.einsum("nmk,mk->nm", d, va)
    w = np.einsum("nmk,mk->nm", d, normals)
    du = u - np.clip(u, 0.0, sz[:, 0])
    dv = v - np.clip(v, 0.0, sz[:, 1])
    return np.sqrt(du * du + dv * dv + w * w), w
