"""Tests for controller.avoidance (spec appendix C): distances against brute force, the
repulsive field, its Jacobian mapping, the setpoint-wall release and the C.4 waypoints."""

from __future__ import annotations

import itertools
import statistics
import subprocess
import sys
import time

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller import avoidance as av
from controller.errors import InvalidTargetError
from controller.geometry import Rectangle, point_rectangle_closest
from controller.ik import solve_tool_pose
from controller.model import ArmModel
from controller.tank import Box, Capsule, Opening, Tank, Wall, load_tank

PARKED = np.array([0.0, 1.35, -2.45, 0.0, 1.0, 0.0])
#: Configurations found by a seeded random search, each with exactly one active pair.
ONE_ACTIVE = {
    "ee/rail": [0.37, 0.11, -1.35, 0.91, -0.58, -0.98],
    "ee/ceiling": [1.96, 0.42, 1.46, -0.84, 0.16, -1.43],
    "link2/robot_body": [2.48, -0.31, -0.96, 1.85, -1.36, 1.1],
    "ee/longitudinal_pipe": [1.55, 1.34, -1.6, 2.06, -1.18, 0.43],
    "ee/link1": [1.42, 0.38, 2.33, -2.12, -1.54, -1.46],
}
#: Forearm bent down towards the rail in front of the body: link5/rail and ee/rail are
#: inside the critical distance.
NEAR_RAIL = np.array([0.0, 0.0, -0.6, 0.0, 0.0, 0.0])

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def obstacles(tank: Tank) -> av.Obstacles:
    return av.Obstacles.from_tank(tank)


@pytest.fixture(scope="module")
def params() -> av.AvoidanceParams:
    return av.AvoidanceParams()


@pytest.fixture()
def data(arm: ArmModel) -> pin.Data:
    return arm.create_data()


# --------------------------------------------------------------------------- brute force


def brute_segments(
    p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray, n: int = 201
) -> float:
    s = np.linspace(0.0, 1.0, n)[:, None]
    P = p0 + s * (p1 - p0)
    Q = q0 + s * (q1 - q0)
    return float(np.linalg.norm(P[:, None, :] - Q[None, :, :], axis=-1).min())


def brute_segment_box(
    p0: np.ndarray, p1: np.ndarray, c: np.ndarray, h: np.ndarray, n: int = 4001
) -> float:
    """Exact point-box signed distance over dense samples of the segment."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    g = np.abs(p0 + s * (p1 - p0) - c) - h
    sdf = np.linalg.norm(np.maximum(g, 0.0), axis=1) + np.minimum(g.max(axis=1), 0.0)
    return float(sdf.min())


def brute_wall(p: np.ndarray, wall: Wall, n: int = 301) -> float:
    """Distance from p to the solid part of a wall, over an n x n grid of wall points."""
    u = np.linspace(0.0, wall.size_u_m, n)
    v = np.linspace(0.0, wall.size_v_m, n)
    U, V = (x.ravel() for x in np.meshgrid(u, v))
    solid = np.ones(U.shape, dtype=bool)
    for o in wall.openings:
        solid &= ~((o.u_min_m < U) & (o.u_max_m > U) & (o.v_min_m < V) & (o.v_max_m > V))
    r = wall.rect
    pts = r.origin_m + U[solid, None] * r.u_axis + V[solid, None] * r.v_axis
    return float(np.linalg.norm(pts - p, axis=1).min())


def clearance_map(
    arm: ArmModel,
    data: pin.Data,
    q: np.ndarray,
    obstacles: av.Obstacles,
    target_wall: str | None = None,
    target_point: np.ndarray | None = None,
) -> dict[str, av.Clearance]:
    cl = av.clearances(arm, data, q, obstacles, target_wall=target_wall, target_point=target_point)
    return {c.name: c for c in cl}


# --------------------------------------------------------------------------- strategies

coord = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(coord, coord, coord).map(np.array)


@st.composite
def segment_pairs(draw: st.DrawFn) -> tuple[np.ndarray, ...]:
    kind = draw(st.sampled_from(["general", "parallel", "crossing", "q_point"]))
    p0, p1, q0, q1 = draw(vec3), draw(vec3), draw(vec3), draw(vec3)
    if kind == "parallel":
        q1 = q0 + draw(st.floats(-1.5, 1.5)) * (p1 - p0)
    elif kind == "crossing":
        c = p0 + draw(st.floats(0.0, 1.0)) * (p1 - p0)
        q1 = c + (c - q0) * draw(st.floats(0.1, 2.0))
    elif kind == "q_point":
        q1 = q0.copy()
    return p0, p1, q0, q1


def joint_configs(arm_model: ArmModel) -> st.SearchStrategy[np.ndarray]:
    lo, hi = arm_model.q_min_rad, arm_model.q_max_rad
    return st.tuples(
        *(st.floats(float(a), float(b), allow_nan=False) for a, b in zip(lo, hi, strict=True))
    ).map(np.array)


_ARM = ArmModel.load(T_world_base=load_tank().T_world_base())


# --------------------------------------------------------------------------- the table


def test_capsules_follow_table_c1() -> None:
    names = [lk.name for lk in av.ARM_CAPSULES]
    assert names == ["link2", "link3", "link4", "link5", "ee"]
    assert [lk.radius_m for lk in av.ARM_CAPSULES] == [0.035, 0.035, 0.030, 0.030, 0.040]
    assert av.ARM_CAPSULES[0].can_hit == {av.RAIL, av.ROBOT}
    for lk in av.ARM_CAPSULES[1:]:
        assert lk.can_hit == {av.RAIL, av.ROBOT, av.WALL, av.PIPING}
    assert av.TURRET_CAPSULE.hit_by == {"link5", "ee"}
    assert av.ARM_CAPSULES[-1].end_trim_m == pytest.approx(0.06)


def test_pairs_are_those_of_table_c1(
    arm: ArmModel, data: pin.Data, obstacles: av.Obstacles
) -> None:
    pairs = {c.name for c in av.clearances(arm, data, PARKED, obstacles)}
    rails = {"rail", "rail_post_aft", "rail_post_fore"}
    pipes = {"longitudinal_pipe", "vertical_pipe"}
    walls = set(obstacles.wall_names)
    expected = {f"link2/{o}" for o in rails | {"robot_body"}}
    for link in ("link3", "link4", "link5", "ee"):
        expected |= {f"{link}/{o}" for o in rails | pipes | walls | {"robot_body"}}
    expected |= {"link5/link1", "ee/link1"}
    assert pairs == expected


def test_link_segments_join_the_joints_and_trim_the_tool(arm: ArmModel, data: pin.Data) -> None:
    q = np.array([0.3, 0.4, -0.9, 0.5, 0.7, -0.2])
    starts, ends, radii = av.link_segments(arm, data, q)
    joints = np.array([data.oMi[j].translation for j in range(2, 7)])
    np.testing.assert_allclose(starts, joints)
    np.testing.assert_allclose(ends[:4], joints[1:])
    tool = data.oMf[arm.ee_frame_id].translation
    assert np.linalg.norm(tool - ends[4]) == pytest.approx(0.06)
    axis = (tool - joints[4]) / np.linalg.norm(tool - joints[4])
    np.testing.assert_allclose((ends[4] - joints[4]) / np.linalg.norm(ends[4] - joints[4]), axis)
    np.testing.assert_allclose(radii, [lk.radius_m for lk in av.ARM_CAPSULES])


# --------------------------------------------------------------------------- primitives


@SETTINGS
@given(segment_pairs())
def test_segment_distance_matches_brute_force(pair: tuple[np.ndarray, ...]) -> None:
    p0, p1, q0, q1 = pair
    d, s, t = av.segments_grid_distance(p0[None], p1[None], q0[None], q1[None])
    brute = brute_segments(p0, p1, q0, q1)
    slack = (np.linalg.norm(p1 - p0) + np.linalg.norm(q1 - q0)) / 200.0 + 1e-9
    assert d[0, 0] <= brute + 1e-9
    assert brute - d[0, 0] <= slack
    # the parameters reproduce the distance
    cp = p0 + s[0, 0] * (p1 - p0)
    cq = q0 + t[0, 0] * (q1 - q0)
    assert np.linalg.norm(cp - cq) == pytest.approx(d[0, 0], abs=1e-9)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.tuples(coord, coord, coord),
    st.floats(0.3, 1.5),
    st.floats(0.3, 1.5),
    st.tuples(st.floats(0.1, 0.4), st.floats(0.5, 0.9), st.floats(0.1, 0.4), st.floats(0.5, 0.9)),
    st.floats(-np.pi, np.pi),
    st.floats(-np.pi, np.pi),
    st.tuples(st.floats(-0.5, 2.0), st.floats(-0.5, 2.0), st.floats(0.0, 0.6)),
)
def test_point_wall_distance_with_opening_matches_brute_force(
    origin: tuple[float, float, float],
    size_u: float,
    size_v: float,
    hole: tuple[float, float, float, float],
    yaw: float,
    pitch: float,
    uvw: tuple[float, float, float],
) -> None:
    R = pin.rpy.rpyToMatrix(0.3, pitch, yaw)
    u_axis, v_axis = R[:, 0], R[:, 1]
    rect = Rectangle(
        origin_m=np.array(origin), u_axis=u_axis, v_axis=v_axis, size_u_m=size_u, size_v_m=size_v
    )
    opening = Opening(
        name="hole",
        u_min_m=hole[0] * size_u,
        u_max_m=hole[1] * size_u,
        v_min_m=hole[2] * size_v,
        v_max_m=hole[3] * size_v,
    )
    wall = Wall(name="w", rect=rect, openings=(opening,))
    obstacles = av.Obstacles.from_parts(
        rail=Capsule(
            name="rail", start_m=np.array([9, 9, 9.0]), end_m=np.array([9, 9, 9.1]), radius_m=0.01
        ),
        body=Box(name="b", center_m=np.array([9, 9, 8.0]), half_extents_m=np.full(3, 0.1)),
        walls=(wall,),
    )
    p = rect.point(uvw[0] * size_u, uvw[1] * size_v) + uvw[2] * rect.normal
    d, c = av.points_walls_distance(p[None], obstacles)
    cell = np.hypot(size_u, size_v) / 200.0
    assert d[0, 0] == pytest.approx(brute_wall(p, wall, n=201), abs=cell)
    assert np.linalg.norm(p - c[0, 0]) == pytest.approx(d[0, 0], abs=1e-9)
    u, v, _ = rect.to_uv(c[0, 0])
    assert wall.in_extent(u, v)  # the closest point is on solid wall (the rim counts)
    inside_hole = min(
        u - opening.u_min_m, opening.u_max_m - u, v - opening.v_min_m, opening.v_max_m - v
    )
    assert inside_hole <= 1e-9


def test_point_rectangle_regions_agree_with_geometry(tank: Tank, obstacles: av.Obstacles) -> None:
    """The nine regions of figure C.1, on a wall without openings."""
    wall = next(w for w in tank.walls if not w.openings)
    w = obstacles.wall_names.index(wall.name)
    U, V = wall.size_u_m, wall.size_v_m
    pts = [
        wall.point(u, v) + h * wall.normal
        for u in (-0.2, 0.5 * U, U + 0.3)
        for v in (-0.1, 0.5 * V, V + 0.25)
        for h in (0.0, 0.15)
    ]
    d, c = av.points_walls_distance(np.array(pts), obstacles)
    for k, p in enumerate(pts):
        ref = point_rectangle_closest(p, wall.rect)
        assert d[k, w] == pytest.approx(ref.distance_m, abs=1e-12)
        np.testing.assert_allclose(c[k, w], ref.closest_m, atol=1e-12)


def test_point_over_an_opening_is_not_near_that_wall(tank: Tank, obstacles: av.Obstacles) -> None:
    wall = next(w for w in tank.walls if w.openings)
    o = wall.openings[0]
    centre = wall.point(0.5 * (o.u_min_m + o.u_max_m), 0.5 * (o.v_min_m + o.v_max_m))
    w = obstacles.wall_names.index(wall.name)
    for h in (0.0, 0.02, -0.05):  # in the plane, just inside, through the hole
        d, _ = av.points_walls_distance((centre + h * wall.normal)[None], obstacles)
        half = 0.5 * min(o.u_max_m - o.u_min_m, o.v_max_m - o.v_min_m)
        assert d[0, w] == pytest.approx(np.hypot(half, h))


def test_point_behind_a_wall_has_negative_distance(tank: Tank, obstacles: av.Obstacles) -> None:
    wall = tank.walls[0]
    p = wall.point(0.4, 0.3) - 0.02 * wall.normal
    d, c = av.points_walls_distance(p[None], obstacles)
    assert d[0, 0] == pytest.approx(-0.02)
    np.testing.assert_allclose(c[0, 0], wall.point(0.4, 0.3), atol=1e-12)


@SETTINGS
@given(
    vec3,
    vec3,
    st.tuples(coord, coord, coord).map(lambda x: 0.3 * np.array(x)),
    st.tuples(st.floats(0.02, 0.4), st.floats(0.02, 0.4), st.floats(0.02, 0.4)).map(np.array),
)
def test_segment_box_distance_matches_brute_force(
    p0: np.ndarray, p1: np.ndarray, c: np.ndarray, h: np.ndarray
) -> None:
    d, p, q, n = av.segments_box_distance(p0[None], p1[None], c, h)
    brute = brute_segment_box(p0, p1, c, h)
    if brute <= 0.0:
        assert d[0] <= 0.0
    else:
        assert d[0] <= brute + 1e-9
        assert brute - d[0] <= np.linalg.norm(p1 - p0) / 4000.0 + 1e-9
        # |d|: a penetration of a few nm is below the brute force's sampling, so the exact
        # distance may be (just) negative where the sampled one is positive.
        assert np.linalg.norm(p[0] - q[0]) == pytest.approx(abs(d[0]), abs=1e-9)
        # q on the box surface, p on the segment, n from q to p
        g = np.abs(q[0] - c) - h
        assert g.max() == pytest.approx(0.0, abs=1e-9)
        if d[0] > 1e-9:
            np.testing.assert_allclose(n[0], (p[0] - q[0]) / d[0], atol=1e-9)
    assert np.linalg.norm(n[0]) == pytest.approx(1.0)


# --------------------------------------------------------------------------- pipeline


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(joint_configs(_ARM))
def test_clearances_match_brute_force(q: np.ndarray) -> None:
    tank = load_tank()
    obstacles = av.Obstacles.from_tank(tank)
    data = _ARM.create_data()
    cl = av.clearances(_ARM, data, q, obstacles)
    starts, ends, radii = av.link_segments(_ARM, data, q)
    caps = {c.name: c for c in tank.obstacle_capsules()}
    turret = (data.oMi[1].translation.copy(), data.oMi[2].translation.copy())
    body = tank.robot_body()
    walls = {w.name: w for w in tank.walls}
    for c in cl:
        i = c.link_index
        a, b, r = starts[i], ends[i], radii[i]
        if c.obstacle in caps or c.obstacle == "link1":
            if c.obstacle == "link1":
                q0, q1, rq = *turret, av.TURRET_CAPSULE.radius_m
            else:
                q0, q1, rq = (
                    caps[c.obstacle].start_m,
                    caps[c.obstacle].end_m,
                    caps[c.obstacle].radius_m,
                )
            ref = brute_segments(a, b, q0, q1) - r - rq
            slack = (np.linalg.norm(b - a) + np.linalg.norm(q1 - q0)) / 400.0
            assert ref - slack - 1e-9 <= c.distance_m <= ref + 1e-9
        elif c.obstacle == av.ROBOT_BODY:
            ref = brute_segment_box(a, b, body.center_m, body.half_extents_m)
            if ref > 0.0:
                assert c.distance_m == pytest.approx(ref - r, abs=1e-3)
            else:
                assert c.distance_m <= -r + 1e-12
        else:  # walls: the link's endpoints and midpoint (C.3)
            pts = np.array([a, 0.5 * (a + b), b])
            d, _ = av.points_walls_distance(pts, obstacles)
            w = obstacles.wall_names.index(c.obstacle)
            assert c.distance_m == pytest.approx(d[:, w].min() - r, abs=1e-12)
            if d[:, w].min() > 0.0:
                ref = min(brute_wall(p, walls[c.obstacle], n=101) for p in pts) - r
                assert c.distance_m == pytest.approx(ref, abs=0.03)
        # the record is self-consistent
        assert np.linalg.norm(c.normal) == pytest.approx(1.0)
        if c.distance_m > -r + 1e-6:
            gap = float(np.linalg.norm(c.point_link_m - c.point_obstacle_m))
            assert gap > 0.0


def test_hand_built_rail_collision_has_nonpositive_clearance(
    arm: ArmModel, data: pin.Data, tank: Tank, obstacles: av.Obstacles
) -> None:
    """Arm stretched along the rail, forearm bent down through the rail in front of the
    carriage."""
    q = np.array([0.0, 0.0, -1.1, 0.0, 0.0, 0.0])
    starts, ends, radii = av.link_segments(arm, data, q)
    cl = clearance_map(arm, data, q, obstacles)
    rail = tank.rail
    hits = 0
    for i, link in enumerate(av.ARM_CAPSULES):
        axis_gap = brute_segments(starts[i], ends[i], rail.start_m, rail.end_m)
        if axis_gap < radii[i] + rail.radius_m:  # the capsules really overlap
            hits += 1
            assert cl[f"{link.name}/rail"].distance_m <= 0.0
    assert hits >= 2
    assert cl["ee/rail"].distance_m == pytest.approx(-0.08, abs=1e-3)  # axes cross


def test_parked_pose_is_clear(
    arm: ArmModel, data: pin.Data, obstacles: av.Obstacles, params: av.AvoidanceParams
) -> None:
    cl = av.clearances(arm, data, PARKED, obstacles)
    assert min(c.distance_m for c in cl) > 0.05
    rep = av.repulsion_torque(arm, data, PARKED, obstacles, params)
    assert rep.min_clearance_m == pytest.approx(min(c.distance_m for c in cl))
    assert rep.active == ()
    assert np.all(rep.tau_nm == 0.0)


def test_link_piercing_the_body_is_pushed_out(
    arm: ArmModel, data: pin.Data, obstacles: av.Obstacles, params: av.AvoidanceParams
) -> None:
    """Upper arm pointing down through the carriage: the link axis is inside the box."""
    q = np.array([0.0, -1.2, 0.0, 0.0, 0.0, 0.0])
    c = clearance_map(arm, data, q, obstacles)["link2/robot_body"]
    assert c.distance_m < -av.ARM_CAPSULES[0].radius_m
    rep = av.repulsion_torque(arm, data, q, obstacles, params)
    body = [a for a in rep.active if a.clearance.name == "link2/robot_body"]
    assert len(body) == 1
    assert np.linalg.norm(body[0].force_n) > params.gain_n  # deeper than contact
    np.testing.assert_allclose(rep.tau_nm, _expected_torque(arm, data, q, rep), atol=1e-12)
    assert rep.tau_nm[1] > 0.0  # J2 lifts the arm out


def test_clearances_move_with_the_carriage(arm: ArmModel, tank: Tank) -> None:
    """Arm and body travel together: their mutual clearances do not change."""
    q = np.array([0.4, 0.2, -1.9, 0.3, -0.8, 0.0])
    base = clearance_map(arm, arm.create_data(), q, av.Obstacles.from_tank(tank))
    moved_arm = arm.with_base(tank.T_world_base(2.0))
    moved = clearance_map(moved_arm, moved_arm.create_data(), q, av.Obstacles.from_tank(tank, 2.0))
    for name in ("link2/robot_body", "link3/robot_body", "ee/link1", "link5/link1"):
        assert moved[name].distance_m == pytest.approx(base[name].distance_m, abs=1e-12)
    assert moved["ee/rail"].distance_m == pytest.approx(base["ee/rail"].distance_m, abs=1e-9)


def _offset_turret_arm(arm: ArmModel) -> ArmModel:
    """The arm with J2 4 cm off the J1 axis, so that the turret moves with J1."""
    model = pin.Model(arm.model)
    model.jointPlacements[2] = pin.SE3(np.eye(3), np.array([0.04, 0.0, 0.1]))
    return ArmModel(
        model=model,
        urdf_path=arm.urdf_path,
        T_world_base=arm.T_world_base,
        ee_frame_id=arm.ee_frame_id,
        q_min_rad=arm.q_min_rad,
        q_max_rad=arm.q_max_rad,
        v_max_rad_s=arm.v_max_rad_s,
        effort_max_nm=arm.effort_max_nm,
    )


def test_moving_turret_is_tracked(
    arm: ArmModel, obstacles: av.Obstacles, params: av.AvoidanceParams
) -> None:
    arm2 = _offset_turret_arm(arm)
    data = arm2.create_data()
    rng = np.random.default_rng(3)
    for q in [np.array(ONE_ACTIVE["ee/link1"]), *rng.uniform(-2.0, 2.0, size=(5, 6))]:
        cl = clearance_map(arm2, data, q, obstacles)
        starts, ends, radii = av.link_segments(arm2, data, q)
        t0, t1 = data.oMi[1].translation.copy(), data.oMi[2].translation.copy()
        for i, name in ((3, "link5/link1"), (4, "ee/link1")):
            ref = brute_segments(starts[i], ends[i], t0, t1) - radii[i] - 0.05
            assert cl[name].distance_m == pytest.approx(ref, abs=2e-3)
    q = np.array(ONE_ACTIVE["ee/link1"])
    rep = av.repulsion_torque(arm2, data, q, obstacles, params)
    assert "ee/link1" in [a.clearance.name for a in rep.active]
    np.testing.assert_allclose(rep.tau_nm, _expected_torque(arm2, data, q, rep), atol=1e-12)


# --------------------------------------------------------------------------- the field


def test_repulsion_magnitude_is_c1_at_the_critical_distance(params: av.AvoidanceParams) -> None:
    dc, gain = params.critical_distance_m, params.gain_n
    f = lambda d: av.repulsion_magnitude(d, params)  # noqa: E731
    assert f(dc) == 0.0
    for d in (dc + 1e-12, dc + 1e-3, 1.0, np.inf):
        assert f(d) == 0.0
    assert f(0.0) == pytest.approx(gain)
    assert f(-dc) == pytest.approx(4.0 * gain)
    for eps in (1e-3, 1e-5, 1e-7):
        below, above = f(dc - eps), f(dc + eps)
        assert above == 0.0
        assert below == pytest.approx(gain * (eps / dc) ** 2)
        # one-sided slopes both tend to 0: no step in the force's derivative either
        assert (below - f(dc)) / eps == pytest.approx(0.0, abs=2 * gain * eps / dc**2 + 1e-12)
    ds = np.linspace(-0.05, dc, 200)
    assert np.all(np.diff([f(d) for d in ds]) < 0.0)


def test_torque_is_zero_above_and_continuous_at_the_threshold(
    arm: ArmModel, data: pin.Data, obstacles: av.Obstacles, params: av.AvoidanceParams
) -> None:
    """Along q3, the ee/rail pair crosses the critical distance: zero torque above it,
    a vanishing torque just below it."""

    def eff(q3: float) -> float:
        q = np.array([0.0, 0.0, q3, 0.0, 0.0, 0.0])
        c = clearance_map(arm, data, q, obstacles)["ee/rail"]
        return c.distance_m - params.obstacle_margin_m - params.critical_distance_m

    lo, hi = -0.6, -0.2  # eff(lo) < 0 < eff(hi)
    assert eff(lo) < 0.0 < eff(hi)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if eff(mid) < 0.0 else (lo, mid)
    above = av.repulsion_torque(arm, data, np.array([0, 0, hi, 0, 0, 0.0]), obstacles, params)
    assert "ee/rail" not in [a.clearance.name for a in above.active]
    for dq in (1e-3, 1e-4):
        q = np.array([0.0, 0.0, lo - dq, 0.0, 0.0, 0.0])
        below = av.repulsion_torque(arm, data, q, obstacles, params)
        ee = [a for a in below.active if a.clearance.name == "ee/rail"]
        assert len(ee) == 1
        # the ee/rail contribution is O(dq^2): no step at the threshold
        assert np.linalg.norm(ee[0].force_n) < 1e4 * dq**2 * params.gain_n
    q_far = np.array([0.0, 0.0, -0.2, 0.0, 0.0, 0.0])
    far = av.repulsion_torque(arm, data, q_far, obstacles, params)
    assert far.active == () and np.all(far.tau_nm == 0.0)


def _point_jacobian(arm: ArmModel, data: pin.Data, joint: int, p: np.ndarray) -> np.ndarray:
    J = pin.getJointJacobian(arm.model, data, joint, pin.LOCAL_WORLD_ALIGNED)
    r = p - data.oMi[joint].translation
    return J[:3] - pin.skew(r) @ J[3:]


def _expected_torque(arm: ArmModel, data: pin.Data, q: np.ndarray, rep: av.Repulsion) -> np.ndarray:
    pin.computeJointJacobians(arm.model, data, q)
    tau = np.zeros(6)
    for a in rep.active:
        c = a.clearance
        joint = av.ARM_CAPSULES[c.link_index].start_joint
        tau += _point_jacobian(arm, data, joint, c.point_link_m).T @ a.force_n
        if c.obstacle_class == av.SELF:
            tau -= _point_jacobian(arm, data, 1, c.point_obstacle_m).T @ a.force_n
    return tau


@pytest.mark.parametrize("q", [NEAR_RAIL, *map(np.array, ONE_ACTIVE.values())])
def test_torque_is_jacobian_transpose_times_force(
    arm: ArmModel,
    data: pin.Data,
    obstacles: av.Obstacles,
    params: av.AvoidanceParams,
    q: np.ndarray,
) -> None:
    rep = av.repulsion_torque(arm, data, q, obstacles, params)
    assert rep.active
    for a in rep.active:
        c = a.clearance
        d = c.distance_m - params.margin_for(c.obstacle_class)
        assert np.linalg.norm(a.force_n) == pytest.approx(av.repulsion_magnitude(d, params))
        np.testing.assert_allclose(a.force_n / np.linalg.norm(a.force_n), c.normal)
    np.testing.assert_allclose(rep.tau_nm, _expected_torque(arm, data, q, rep), atol=1e-12)


@pytest.mark.parametrize("q", [NEAR_RAIL, *map(np.array, ONE_ACTIVE.values())])
def test_virtual_work_matches_finite_differences(
    arm: ArmModel,
    data: pin.Data,
    obstacles: av.Obstacles,
    params: av.AvoidanceParams,
    q: np.ndarray,
) -> None:
    """tau . dq = sum F . dp for a small joint motion, p the contact point fixed in its
    link (and the reaction on the turret)."""
    rep = av.repulsion_torque(arm, data, q, obstacles, params)
    pin.forwardKinematics(arm.model, data, q)
    attached = []
    for a in rep.active:
        c = a.clearance
        joint = av.ARM_CAPSULES[c.link_index].start_joint
        attached.append((joint, data.oMi[joint].actInv(c.point_link_m), a.force_n))
        if c.obstacle_class == av.SELF:
            attached.append((1, data.oMi[1].actInv(c.point_obstacle_m), -a.force_n))
    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(5):
        dq = h * rng.normal(size=6)
        work = 0.0
        for sign in (1.0, -1.0):  # central difference
            pin.forwardKinematics(arm.model, data, q + sign * dq)
            for joint, p_local, F in attached:
                work += sign * 0.5 * float(F @ data.oMi[joint].act(p_local))
        assert work == pytest.approx(float(rep.tau_nm @ dq), rel=1e-6, abs=1e-12)


@pytest.mark.parametrize("name", list(ONE_ACTIVE))
def test_torque_pushes_the_link_away(
    arm: ArmModel, data: pin.Data, obstacles: av.Obstacles, params: av.AvoidanceParams, name: str
) -> None:
    q = np.array(ONE_ACTIVE[name])
    rep = av.repulsion_torque(arm, data, q, obstacles, params)
    assert [a.clearance.name for a in rep.active] == [name]
    before = rep.active[0].clearance.distance_m
    step = 1e-3 / float(np.linalg.norm(rep.tau_nm))  # explicit Euler, |dq| = 1e-3 rad
    after = clearance_map(arm, data, q + step * rep.tau_nm, obstacles)[name].distance_m
    assert after > before


def test_active_pairs_are_exactly_those_below_the_critical_distance(
    arm: ArmModel, data: pin.Data, obstacles: av.Obstacles, params: av.AvoidanceParams
) -> None:
    """Only the pairs below the critical distance appear, each once."""
    rep = av.repulsion_torque(arm, data, NEAR_RAIL, obstacles, params)
    names = [a.clearance.name for a in rep.active]
    assert len(names) == len(set(names))
    cl = clearance_map(arm, data, NEAR_RAIL, obstacles)
    expected = {
        n
        for n, c in cl.items()
        if c.distance_m - params.margin_for(c.obstacle_class) < params.critical_distance_m
    }
    assert set(names) == expected
    assert {"ee/rail", "link5/rail"} <= expected
    assert rep.min_clearance_m == pytest.approx(min(c.distance_m for c in cl.values()))


# --------------------------------------------------------------------------- setpoint wall


@pytest.fixture(scope="module")
def q_on_shell(arm: ArmModel) -> np.ndarray:
    ik = solve_tool_pose(
        arm,
        arm.create_data(),
        [1.2, 0.0, 0.75],
        [0.0, -1.0, 0.0],
        q_init_rad=[-1.57, 0.3, -0.6, 0.0, -1.2, 0.0],
        restarts=0,
    )
    assert ik.converged
    return ik.q_rad


def test_setpoint_wall_is_released_near_the_setpoint(
    arm: ArmModel,
    data: pin.Data,
    obstacles: av.Obstacles,
    params: av.AvoidanceParams,
    q_on_shell: np.ndarray,
) -> None:
    setpoint = np.array([1.2, 0.0, 0.75])
    plain = av.repulsion_torque(arm, data, q_on_shell, obstacles, params)
    assert "ee/shell" in [a.clearance.name for a in plain.active]  # without the release
    rep = av.repulsion_torque(
        arm, data, q_on_shell, obstacles, params, target_wall="shell", target_point=setpoint
    )
    assert rep.active == ()
    assert np.all(rep.tau_nm == 0.0)
    cl = clearance_map(arm, data, q_on_shell, obstacles, target_wall="shell", target_point=setpoint)
    r = params.wall_release_radius_m
    assert cl["ee/shell"].distance_m > r - 0.1
    assert cl["link5/shell"].distance_m > params.critical_distance_m
    # other links still see the shell, and the tool still sees the other walls
    plain_cl = clearance_map(arm, data, q_on_shell, obstacles)
    assert cl["link4/shell"].distance_m == plain_cl["link4/shell"].distance_m
    assert cl["ee/floor"].distance_m == plain_cl["ee/floor"].distance_m


def test_release_is_continuous_across_its_rim(obstacles: av.Obstacles, tank: Tank) -> None:
    """A point sliding over the setpoint wall sees the hole's rim, never a jump."""
    wall = next(w for w in tank.walls if w.name == "shell")
    setpoint = wall.point(1.5, 0.7)
    r = 0.25
    offsets = np.linspace(0.0, 0.5, 501)
    pts = np.array([wall.point(1.5 + o, 0.7) + 0.03 * wall.normal for o in offsets])
    d, _ = av.points_walls_distance(
        pts, obstacles, target_wall="shell", target_point=setpoint, release_radius_m=r
    )
    w = obstacles.wall_names.index("shell")
    assert np.max(np.abs(np.diff(d[:, w]))) < 2e-3
    assert d[0, w] == pytest.approx(np.hypot(r, 0.03))
    assert d[-1, w] == pytest.approx(0.03)


def test_release_arguments_are_checked(
    arm: ArmModel, data: pin.Data, obstacles: av.Obstacles, params: av.AvoidanceParams
) -> None:
    with pytest.raises(InvalidTargetError) as e:
        av.repulsion_torque(
            arm, data, PARKED, obstacles, params, target_wall="roof", target_point=[0, 0, 0]
        )
    assert e.value.field == "target_wall"
    with pytest.raises(InvalidTargetError):
        av.repulsion_torque(arm, data, PARKED, obstacles, params, target_wall="shell")
    with pytest.raises(InvalidTargetError) as e:
        av.clearances(
            arm, data, PARKED, obstacles, target_wall="shell", target_point=[np.nan, 0, 0]
        )
    assert e.value.field == "target_point"


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("critical_distance_m", 0.0),
        ("critical_distance_m", float("nan")),
        ("gain_n", -1.0),
        ("wall_release_radius_m", float("inf")),
        ("obstacle_margin_m", -0.01),
        ("wall_margin_m", float("nan")),
        ("self_margin_m", -1.0),
    ],
)
def test_params_are_validated(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        av.AvoidanceParams(**{field: value})


def test_margins_shift_the_threshold(
    arm: ArmModel, data: pin.Data, obstacles: av.Obstacles
) -> None:
    q = np.array(ONE_ACTIVE["ee/rail"])
    d = clearance_map(arm, data, q, obstacles)["ee/rail"].distance_m
    tight = av.AvoidanceParams(critical_distance_m=d - 0.001, obstacle_margin_m=0.0)
    loose = av.AvoidanceParams(critical_distance_m=d - 0.001, obstacle_margin_m=0.002)
    assert "ee/rail" not in [
        a.clearance.name for a in av.repulsion_torque(arm, data, q, obstacles, tight).active
    ]
    assert "ee/rail" in [
        a.clearance.name for a in av.repulsion_torque(arm, data, q, obstacles, loose).active
    ]


# --------------------------------------------------------------------------- waypoints (C.4)


def _inflated_clear(p: np.ndarray, q: np.ndarray, tank: Tank, clear: float) -> float:
    """Smallest clearance of segment [p, q] to the rail, its posts and the body, minus
    ``clear``."""
    gaps = [
        brute_segments(p, q, c.start_m, c.end_m, n=401) - c.radius_m
        for c in tank.obstacle_capsules()
        if c.name.startswith("rail")
    ]
    body = tank.robot_body()
    gaps.append(brute_segment_box(p, q, body.center_m, body.half_extents_m))
    return min(gaps) - clear


def test_plan_waypoints_clear_path_is_empty(
    arm: ArmModel, data: pin.Data, obstacles: av.Obstacles, params: av.AvoidanceParams
) -> None:
    tool = arm.forward(data, PARKED).translation
    assert av.plan_waypoints(arm, data, PARKED, tool, [1.3, 0.6, 1.4], obstacles, params) == []
    assert av.plan_waypoints(arm, data, PARKED, tool, [1.6, 0.0, 0.8], obstacles, params) == []


def test_plan_waypoints_clear_path_below_the_rail_is_empty(
    arm: ArmModel, data: pin.Data, obstacles: av.Obstacles, params: av.AvoidanceParams
) -> None:
    """A target below the rail whose straight path misses the rail needs no detour."""
    tool = arm.forward(data, PARKED).translation
    assert av.plan_waypoints(arm, data, PARKED, tool, [1.4, 0.0, 0.2], obstacles, params) == []


@pytest.mark.parametrize(
    ("tool_m", "target_m"),
    [
        (None, [1.4, 0.6, 0.0]),  # floor straight under the rail
        (None, [0.95, 0.45, 0.0]),  # floor under the carriage
        (None, [1.55, 0.7, 0.0]),
        ([1.3, 0.75, 0.55], [1.3, 0.0, 0.3]),  # low over the rail, across to the shell
    ],
)
def test_plan_waypoints_go_around_the_rail(
    arm: ArmModel,
    data: pin.Data,
    tank: Tank,
    obstacles: av.Obstacles,
    params: av.AvoidanceParams,
    tool_m: list[float] | None,
    target_m: list[float],
) -> None:
    tool = arm.forward(data, PARKED).translation if tool_m is None else np.array(tool_m)
    target = np.array(target_m)
    assert target[2] < tank.rail.start_m[2] < tool[2]  # the C.4 situation
    clear = params.critical_distance_m + max(lk.radius_m for lk in av.ARM_CAPSULES)
    assert _inflated_clear(tool, target, tank, clear) < 0.0  # the straight path is blocked
    wps = av.plan_waypoints(arm, data, PARKED, tool, target, obstacles, params)
    assert len(wps) >= 1
    route = [tool, *wps, target]
    for w in wps:
        assert _inflated_clear(w, w, tank, clear) > 0.0  # each waypoint outside
        assert tank.contains(w)
    for a, b in itertools.pairwise(route):  # and so is every leg
        assert _inflated_clear(a, b, tank, clear) > 0.0
    assert any(abs(w[2] - tank.rail.start_m[2]) < 1e-9 for w in wps)  # level with the rail
    again = av.plan_waypoints(arm, data, PARKED, tool, target, obstacles, params)
    assert all(np.array_equal(a, b) for a, b in zip(wps, again, strict=True))


# --------------------------------------------------------------------------- budget


def test_timing(
    arm: ArmModel,
    data: pin.Data,
    obstacles: av.Obstacles,
    params: av.AvoidanceParams,
    q_on_shell: np.ndarray,
) -> None:
    """Loose bound only (CI machines vary). Measured on the development machine
    (2 cores, numpy 2, pinocchio 4.1): median 34 us in the parked pose (no pair
    active), 43 us on the shell setpoint with the wall release, 65 us near the rail
    (two active pairs)."""
    setpoint = np.array([1.2, 0.0, 0.75])
    cases: list[tuple[str, np.ndarray, str | None, np.ndarray | None]] = [
        ("parked", PARKED, None, None),
        ("on setpoint", q_on_shell, "shell", setpoint),
        ("near rail", NEAR_RAIL, None, None),
    ]
    for label, q, wall, point in cases:
        av.repulsion_torque(arm, data, q, obstacles, params, target_wall=wall, target_point=point)
        samples = []
        for _ in range(7):
            t0 = time.perf_counter()
            for _ in range(200):
                av.repulsion_torque(
                    arm, data, q, obstacles, params, target_wall=wall, target_point=point
                )
            samples.append((time.perf_counter() - t0) / 200)
        median = statistics.median(samples)
        print(f"repulsion_torque {label}: median {median * 1e6:.1f} us")
        assert median < 2e-3


def test_controller_import_pulls_no_numba_nor_hardware() -> None:
    code = (
        "import sys, controller.avoidance; "
        "bad = [m for m in ('numba', 'hardware', 'server') if m in sys.modules]; "
        "sys.exit(1 if bad else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_cache_is_per_data(
    arm: ArmModel, obstacles: av.Obstacles, params: av.AvoidanceParams
) -> None:
    """Two Data objects give the same result and do not disturb each other."""
    d1, d2 = arm.create_data(), arm.create_data()
    q = np.array(ONE_ACTIVE["ee/rail"])
    r1 = av.repulsion_torque(arm, d1, q, obstacles, params)
    r2 = av.repulsion_torque(arm, d2, PARKED, obstacles, params)
    r1b = av.repulsion_torque(arm, d1, q, obstacles, params)
    np.testing.assert_array_equal(r1.tau_nm, r1b.tau_nm)
    assert r2.active == ()
