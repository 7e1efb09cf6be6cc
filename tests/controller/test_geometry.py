"""Tests for controller.geometry: checked against brute-force sampling."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from controller.geometry import (
    Rectangle,
    point_rectangle_closest,
    point_segment_distance,
    points_rectangles_distance_batch,
    segment_segment_closest,
    segments_distance_batch,
)

GRID = 201  # samples per parameter in the brute-force searches
TINY = 1e-9

coord = st.floats(min_value=-2.0, max_value=2.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(coord, coord, coord).map(np.array)


@st.composite
def segment_pairs(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """General, parallel, collinear, crossing and degenerate segment pairs."""
    kind = draw(
        st.sampled_from(
            ["general", "parallel", "collinear", "crossing", "p_point", "q_point", "both_points"]
        )
    )
    p0, p1, q0, q1 = draw(vec3), draw(vec3), draw(vec3), draw(vec3)
    k = draw(st.floats(min_value=-2.0, max_value=2.0))
    if kind == "parallel":
        q1 = q0 + k * (p1 - p0)
    elif kind == "collinear":
        q0 = p0 + draw(st.floats(-2.0, 2.0)) * (p1 - p0)
        q1 = q0 + k * (p1 - p0)
    elif kind == "crossing":
        c = p0 + draw(st.floats(0.0, 1.0)) * (p1 - p0)  # a point on P
        q1 = c + (c - q0) * draw(st.floats(0.1, 2.0))  # Q passes through it
    elif kind == "p_point":
        p1 = p0.copy()
    elif kind == "q_point":
        q1 = q0.copy()
    elif kind == "both_points":
        p1, q1 = p0.copy(), q0.copy()
    return p0, p1, q0, q1


def brute_segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    s = np.linspace(0.0, 1.0, GRID)
    P = p0 + s[:, None] * (p1 - p0)  # (G, 3)
    Q = q0 + s[:, None] * (q1 - q0)
    d = np.linalg.norm(P[:, None, :] - Q[None, :, :], axis=-1)
    return float(d.min())


def grid_error_bound(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """The optimum is within h/2 of a grid node in s and in t: |dP| h/2 + |dQ| h/2."""
    h = 1.0 / (GRID - 1)
    return float((np.linalg.norm(p1 - p0) + np.linalg.norm(q1 - q0)) * h / 2)


# --------------------------------------------------------------------------- segments


@settings(max_examples=300, deadline=None)
@given(segment_pairs())
def test_segment_distance_matches_brute_force(pair: tuple[np.ndarray, ...]) -> None:
    p0, p1, q0, q1 = pair
    res = segment_segment_closest(p0, p1, q0, q1)
    sampled = brute_segment_distance(p0, p1, q0, q1)
    # No sampled pair is closer than the exact minimum ...
    assert res.distance_m <= sampled + TINY
    # ... and the exact minimum is not much below the best sample.
    assert res.distance_m >= sampled - grid_error_bound(p0, p1, q0, q1) - TINY


@settings(max_examples=200, deadline=None)
@given(segment_pairs())
def test_segment_closest_points_lie_on_segments(pair: tuple[np.ndarray, ...]) -> None:
    p0, p1, q0, q1 = pair
    res = segment_segment_closest(p0, p1, q0, q1)
    assert 0.0 <= res.s <= 1.0 and 0.0 <= res.t <= 1.0
    np.testing.assert_allclose(res.c_p, (1 - res.s) * p0 + res.s * p1, atol=1e-12)
    np.testing.assert_allclose(res.c_q, (1 - res.t) * q0 + res.t * q1, atol=1e-12)
    assert np.linalg.norm(res.c_p - res.c_q) == pytest.approx(res.distance_m, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.lists(segment_pairs(), min_size=1, max_size=20))
def test_batch_equals_scalar(pairs: list[tuple[np.ndarray, ...]]) -> None:
    P0, P1, Q0, Q1 = (np.array([p[i] for p in pairs]) for i in range(4))
    dist, c_p, c_q = segments_distance_batch(P0, P1, Q0, Q1)
    assert dist.shape == (len(pairs),) and c_p.shape == c_q.shape == (len(pairs), 3)
    for i, (p0, p1, q0, q1) in enumerate(pairs):
        res = segment_segment_closest(p0, p1, q0, q1)
        assert dist[i] == pytest.approx(res.distance_m, abs=1e-12)
        np.testing.assert_allclose(c_p[i], res.c_p, atol=1e-12)
        np.testing.assert_allclose(c_q[i], res.c_q, atol=1e-12)


def test_segment_known_cases() -> None:
    # Parallel, overlapping, offset by 1 in z: distance 1 anywhere in the overlap.
    r = segment_segment_closest([0, 0, 0], [2, 0, 0], [1, 0, 1], [3, 0, 1])
    assert r.distance_m == pytest.approx(1.0)
    assert 1.0 - 1e-12 <= r.c_p[0] <= 2.0 + 1e-12
    # Anti-parallel, collinear, disjoint: gap between the nearest ends.
    r = segment_segment_closest([0, 0, 0], [1, 0, 0], [3, 0, 0], [2, 0, 0])
    assert r.distance_m == pytest.approx(1.0)
    np.testing.assert_allclose(r.c_p, [1, 0, 0])
    np.testing.assert_allclose(r.c_q, [2, 0, 0])
    # Skew lines crossing at right angles, 0.5 apart.
    r = segment_segment_closest([-1, 0, 0], [1, 0, 0], [0, -1, 0.5], [0, 1, 0.5])
    assert r.distance_m == pytest.approx(0.5)
    assert (r.s, r.t) == pytest.approx((0.5, 0.5))
    # Both points.
    r = segment_segment_closest([0, 0, 0], [0, 0, 0], [3, 4, 0], [3, 4, 0])
    assert r.distance_m == pytest.approx(5.0)
    # Point vs segment, beyond its end.
    r = segment_segment_closest([0, 0, 0], [1, 0, 0], [2, 1, 0], [2, 1, 0])
    assert r.distance_m == pytest.approx(np.sqrt(2.0))


def test_segment_rejects_non_finite() -> None:
    with pytest.raises(ValueError, match="p0"):
        segment_segment_closest([np.nan, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0])


def test_batch_empty_and_shape_mismatch() -> None:
    d, cp, cq = segments_distance_batch(*(np.empty((0, 3)) for _ in range(4)))
    assert d.shape == (0,) and cp.shape == (0, 3) and cq.shape == (0, 3)
    with pytest.raises(ValueError):
        segments_distance_batch(
            np.zeros((2, 3)), np.zeros((3, 3)), np.zeros((2, 3)), np.zeros((2, 3))
        )


@settings(max_examples=100, deadline=None)
@given(vec3, vec3, vec3)
def test_point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:
    t = np.linspace(0.0, 1.0, 2001)
    sampled = float(np.linalg.norm(a + t[:, None] * (b - a) - p, axis=1).min())
    d = point_segment_distance(p, a, b)
    assert sampled - np.linalg.norm(b - a) / 4000 - TINY <= d <= sampled + TINY


# --------------------------------------------------------------------------- rectangles


@st.composite
def rectangles(draw: st.DrawFn) -> Rectangle:
    a, b = draw(vec3), draw(vec3)
    assume(np.linalg.norm(a) > 0.1)
    u = a / np.linalg.norm(a)
    b = b - np.dot(b, u) * u
    assume(np.linalg.norm(b) > 0.1)
    v = b / np.linalg.norm(b)
    return Rectangle(
        origin_m=draw(vec3),
        u_axis=u,
        v_axis=v,
        size_u_m=draw(st.floats(0.05, 3.0)),
        size_v_m=draw(st.floats(0.05, 3.0)),
    )


@settings(max_examples=200, deadline=None)
@given(rectangles(), vec3)
def test_point_rectangle_matches_brute_force(rect: Rectangle, p: np.ndarray) -> None:
    res = point_rectangle_closest(p, rect)
    u = np.linspace(0.0, rect.size_u_m, GRID)
    v = np.linspace(0.0, rect.size_v_m, GRID)
    pts = rect.origin_m + u[:, None, None] * rect.u_axis + v[None, :, None] * rect.v_axis
    sampled = float(np.linalg.norm(pts - p, axis=-1).min())
    h = 1.0 / (GRID - 1)
    bound = float(np.hypot(rect.size_u_m, rect.size_v_m) * h / 2)
    assert sampled - bound - TINY <= res.distance_m <= sampled + TINY
    # The closest point is on the rectangle and realises the distance.
    cu, cv, cw = rect.to_uv(res.closest_m)
    assert -TINY <= cu <= rect.size_u_m + TINY and -TINY <= cv <= rect.size_v_m + TINY
    assert abs(cw) < TINY
    assert np.linalg.norm(p - res.closest_m) == pytest.approx(res.distance_m, abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(rectangles(), vec3)
def test_point_rectangle_region_semantics(rect: Rectangle, p: np.ndarray) -> None:
    """0: plane distance; 2, 4, 6, 8: distance to an edge; 1, 3, 5, 7: to a corner."""
    res = point_rectangle_closest(p, rect)
    U, V = rect.size_u_m, rect.size_v_m
    c = {1: (0, 0), 3: (U, 0), 5: (U, V), 7: (0, V)}
    edges = {2: ((0, 0), (U, 0)), 4: ((U, 0), (U, V)), 6: ((0, V), (U, V)), 8: ((0, 0), (0, V))}
    if res.region == 0:
        expected = abs(rect.to_uv(p)[2])
    elif res.region in c:
        expected = float(np.linalg.norm(p - rect.point(*c[res.region])))
    else:
        a, b = edges[res.region]
        expected = point_segment_distance(p, rect.point(*a), rect.point(*b))
    assert res.distance_m == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize(
    ("uv", "region", "distance"),
    [
        ((1.0, 0.5), 0, 0.3),
        ((-1.0, -1.0), 1, np.sqrt(2 + 0.09)),
        ((1.0, -1.0), 2, np.sqrt(1 + 0.09)),
        ((3.0, -1.0), 3, np.sqrt(2 + 0.09)),
        ((3.0, 0.5), 4, np.sqrt(1 + 0.09)),
        ((3.0, 2.0), 5, np.sqrt(2 + 0.09)),
        ((1.0, 2.0), 6, np.sqrt(1 + 0.09)),
        ((-1.0, 2.0), 7, np.sqrt(2 + 0.09)),
        ((-1.0, 0.5), 8, np.sqrt(1 + 0.09)),
    ],
)
def test_region_numbering(uv: tuple[float, float], region: int, distance: float) -> None:
    rect = Rectangle(
        origin_m=np.array([1.0, 2.0, 3.0]),
        u_axis=np.array([0.0, 1.0, 0.0]),
        v_axis=np.array([0.0, 0.0, 1.0]),
        size_u_m=2.0,
        size_v_m=1.0,
    )
    p = rect.point(*uv) + 0.3 * rect.normal
    res = point_rectangle_closest(p, rect)
    assert res.region == region
    assert res.distance_m == pytest.approx(distance)


@settings(max_examples=50, deadline=None)
@given(st.lists(rectangles(), min_size=1, max_size=6), st.lists(vec3, min_size=1, max_size=10))
def test_points_rectangles_batch_equals_scalar(
    rects: list[Rectangle], pts: list[np.ndarray]
) -> None:
    dist, offset = points_rectangles_distance_batch(
        np.array(pts),
        np.array([r.origin_m for r in rects]),
        np.array([r.u_axis for r in rects]),
        np.array([r.v_axis for r in rects]),
        np.array([[r.size_u_m, r.size_v_m] for r in rects]),
    )
    assert dist.shape == offset.shape == (len(pts), len(rects))
    for i, p in enumerate(pts):
        for j, r in enumerate(rects):
            assert dist[i, j] == pytest.approx(point_rectangle_closest(p, r).distance_m, abs=1e-9)
            assert offset[i, j] == pytest.approx(r.to_uv(p)[2], abs=1e-9)


def _rect(u_axis: list[float], v_axis: list[float], size_v_m: float = 2.0) -> Rectangle:
    return Rectangle(
        origin_m=np.zeros(3),
        u_axis=np.array(u_axis),
        v_axis=np.array(v_axis),
        size_u_m=1.0,
        size_v_m=size_v_m,
    )


def test_rectangle_validation_and_frames() -> None:
    with pytest.raises(ValueError, match="u_axis"):
        _rect([2, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="v_axis"):
        _rect([1, 0, 0], [0, 0.9, 0])
    with pytest.raises(ValueError, match="orthogonal"):
        _rect([1, 0, 0], [0.6, 0.8, 0])
    with pytest.raises(ValueError, match="size_v_m"):
        _rect([1, 0, 0], [0, 1, 0], size_v_m=0.0)
    r = _rect([0, 1, 0], [1, 0, 0])
    np.testing.assert_allclose(r.normal, [0, 0, -1])  # u x v
    assert not r.origin_m.flags.writeable and r.origin_m.dtype == np.float64
    u, v, w = r.to_uv(r.point(0.25, 1.5) + 0.7 * r.normal)
    assert (u, v, w) == pytest.approx((0.25, 1.5, 0.7))
