"""The coal collision model: the same shapes and pairs as the analytic avoidance model
and the simulator's contact detection, margins built in, the setpoint wall released,
certified motion checks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from controller import avoidance as av
from controller.collision import CollisionModel, Release
from controller.errors import InvalidTargetError, ModelFileError
from controller.model import DEFAULT_URDF_PATH, ArmModel
from controller.tank import Tank
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm


def _configs(arm: ArmModel, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(arm.q_min_rad, arm.q_max_rad, size=(n, 6))


def test_capsules_come_from_the_urdf(cm: CollisionModel) -> None:
    """The one description: the geometry model's capsules are the analytic model's."""
    geoms = {o.name: o.geometry for o in cm.geom_model.geometryObjects}
    for link in av.ARM_CAPSULES:
        assert type(geoms[link.name]).__name__ == "Capsule"
        assert geoms[link.name].radius == pytest.approx(link.radius_m)
    turret = geoms["link1"]
    assert turret.radius == pytest.approx(av.TURRET_CAPSULE.radius_m + cm.params.self_margin_m)
    # The ee capsule is 6 cm short of the 0.13 m to the magnet face.
    assert 2.0 * geoms["ee"].halfLength == pytest.approx(0.13 - 0.06)


def test_pairs_are_table_c1(cm: CollisionModel, arm: ArmModel, tank: Tank) -> None:
    data = arm.create_data()
    analytic = {c.name for c in av.clearances(arm, data, np.zeros(6), av.Obstacles.from_tank(tank))}
    assert set(cm.pair_names) == analytic
    assert {n for n in cm.pair_names if n.startswith("link2/")} == {
        "link2/rail",
        "link2/rail_post_aft",
        "link2/rail_post_fore",
        "link2/robot_body",
    }
    assert {n for n in cm.pair_names if n.endswith("/link1")} == {"link5/link1", "ee/link1"}


def test_coal_agrees_with_the_analytic_model(cm: CollisionModel, arm: ArmModel, tank: Tank) -> None:
    """Same shapes: on random configurations every pair's clearance agrees within 1 mm
    (the analytic wall distance samples three points per link, so coal, exact, can only
    be nearer: at a manhole rim)."""
    obstacles = av.Obstacles.from_tank(tank)
    pdata = arm.create_data()
    data = cm.create_data()
    compared = 0
    for q in _configs(arm, 400, seed=1):
        analytic = {
            c.name: c.distance_m - cm.params.margin_for(c.obstacle_class)
            for c in av.clearances(arm, pdata, q, obstacles)
        }
        pairs = cm.pair_clearances(data, q)
        for p in pairs:
            a = analytic[p.name]
            if a <= 0.0 or p.clearance_m <= 0.0:
                continue  # penetration depths are computed differently (EPA vs chord)
            assert p.clearance_m <= a + 1e-6, p.name
            assert p.clearance_m == pytest.approx(a, abs=1e-3), p.name
            compared += 1
        assert cm.clearance(data, q) == pytest.approx(min(p.clearance_m for p in pairs))
    assert compared > 20_000


def test_release_agrees_with_the_analytic_model(
    cm: CollisionModel, arm: ArmModel, tank: Tank
) -> None:
    obstacles = av.Obstacles.from_tank(tank)
    pdata = arm.create_data()
    data = cm.create_data()
    rng = np.random.default_rng(5)
    r = cm.params.wall_release_radius_m
    for q in _configs(arm, 200, seed=2):
        wall = tank.walls[int(rng.integers(len(tank.walls)))]
        point = wall.point(rng.uniform(0, wall.size_u_m), rng.uniform(0, wall.size_v_m))
        analytic = {
            c.name: c.distance_m - cm.params.margin_for(c.obstacle_class)
            for c in av.clearances(
                arm, pdata, q, obstacles, target_wall=wall.name, target_point=point
            )
        }
        for p in cm.pair_clearances(data, q, release=Release(wall.name, point, r)):
            a = analytic[p.name]
            if p.name in (f"link5/{wall.name}", f"ee/{wall.name}"):
                # Five samples per link instead of three: never farther.
                assert p.clearance_m <= a + 1e-9
                if a > 0.0:
                    assert p.clearance_m == pytest.approx(a, abs=5e-3)
    # Released pairs come back when the release is gone.
    q = np.array([0.0, 1.35, -2.45, 0.0, 1.0, 0.0])
    with_release = cm.clearance(data, q, release=Release("floor", [0.9, 0.3, 0.0], r))
    without = cm.clearance(data, q)
    assert without == pytest.approx(cm.clearance(cm.create_data(), q))
    assert math.isfinite(with_release)


def test_release_removes_the_setpoint_wall_near_the_setpoint(
    cm: CollisionModel, arm: ArmModel, tank: Tank
) -> None:
    """A tool pushed 3 cm through the shell at the setpoint collides with the shell,
    and is clear of it with the shell released around the setpoint."""
    from controller.ik import solve_tool_pose

    pdata = arm.create_data()
    p, n = tank.point_on_wall("shell", 2.05, 0.7)
    ik = solve_tool_pose(arm, pdata, p - 0.03 * n, -n, seed=3)
    assert ik.converged
    data = cm.create_data()
    shell = [pair for pair in cm.pair_clearances(data, ik.q_rad) if pair.obstacle == "shell"]
    assert min(pair.clearance_m for pair in shell) < 0.0
    pairs = cm.pair_clearances(data, ik.q_rad, release=cm.release_for("shell", p))
    for pair in pairs:
        if pair.obstacle == "shell":
            assert pair.clearance_m > 0.0, pair
    assert cm.clearance(data, ik.q_rad, release=cm.release_for("shell", p)) == pytest.approx(
        min(pair.clearance_m for pair in pairs)
    )
    unreleased = cm.clearance(data, ik.q_rad)  # the shell is back
    assert unreleased == pytest.approx(cm.nearest(data, ik.q_rad).clearance_m)
    assert unreleased <= min(pair.clearance_m for pair in shell)
    with pytest.raises(InvalidTargetError):
        cm.clearance(data, ik.q_rad, release=Release("nowhere", p, 0.25))
    with pytest.raises(InvalidTargetError):
        cm.clearance(data, ik.q_rad, release=Release("shell", [math.nan, 0, 0], 0.25))


def test_sign_agrees_with_the_simulators_contact(
    cm: CollisionModel, arm: ArmModel, tank: Tank
) -> None:
    """Where coal (no margins) says a pair overlaps by more than the simulator's sampling
    can miss, the simulator reports that contact; where coal says it is clear by more
    than that, the simulator does not."""
    bare = CollisionModel.build(
        arm,
        tank,
        params=av.AvoidanceParams(obstacle_margin_m=0.0, wall_margin_m=0.0, self_margin_m=0.0),
    )
    data = bare.create_data()
    sim = SimulatedArm(
        LockstepClock(), tank=tank, nominal=arm, config=SimConfig().without_model_error()
    )
    # The simulator's capsule pairs are exact; it samples walls and the body at four
    # points per link (so it may miss a body overlap up to a link radius deep), and it
    # takes walls without their openings.
    tol_m = 1e-3
    checked = 0
    for q in _configs(arm, 400, seed=3):
        sim.reset(q)
        contacts = {f"{c.link}/{c.obstacle}" for c in sim.collisions}
        for p in bare.pair_clearances(data, q):
            if p.obstacle_class == av.WALL and p.link == "ee":
                continue  # the tool on a wall is the simulator's tool contact, not a link's
            deep = tol_m + (0.04 if p.obstacle_class == av.ROBOT else 0.0)
            if p.distance_m < -deep:
                assert p.name in contacts, (p, q)
                checked += 1
            elif p.distance_m > tol_m and not (
                p.obstacle_class == av.WALL and tank.wall(p.obstacle).openings
            ):
                assert p.name not in contacts, (p, q)
                checked += 1
    assert checked > 10_000


def test_segment_clear_is_certified(cm: CollisionModel, arm: ArmModel) -> None:
    """A segment judged clear has clearance >= the margin at every one of many states
    along it, finer than the resolution; a judged-blocked segment contains a state
    within the slack of the margin."""
    data = cm.create_data()
    rng = np.random.default_rng(11)
    margin, resolution = 0.02, 0.002
    slack = cm.resolution_slack_m(resolution)
    clear = blocked = 0
    q_park = np.array([0.0, 1.35, -2.45, 0.0, 1.0, 0.0])
    for _ in range(60):
        qa = q_park + rng.uniform(-0.3, 0.3, 6)
        qb = np.clip(qa + rng.uniform(-1.0, 1.0, 6), arm.q_min_rad, arm.q_max_rad)
        ok = cm.segment_clear(data, qa, qb, margin, resolution)
        n = int(np.max(np.abs(qb - qa)) / (0.25 * resolution)) + 2
        cs = np.array([cm.clearance(data, qa + t * (qb - qa)) for t in np.linspace(0, 1, n)])
        if ok:
            assert cs.min() >= margin
            clear += 1
        else:
            assert cs.min() < margin + 2.0 * slack
            blocked += 1
    assert clear > 5 and blocked > 5


def test_bad_inputs(cm: CollisionModel, arm: ArmModel, tank: Tank) -> None:
    data = cm.create_data()
    with pytest.raises(ValueError, match="finite"):
        cm.clearance(data, [math.nan, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="shape"):
        cm.clearance(data, [0, 0, 0])
    with pytest.raises(ValueError, match="mounted"):
        CollisionModel.build(arm, tank, 2.0)


def test_a_urdf_without_collision_capsules_is_refused(tmp_path: Path) -> None:
    text = DEFAULT_URDF_PATH.read_text()
    start = text.index("<collision>", text.index('<link name="link4">'))
    end = text.index("</collision>", start) + len("</collision>")
    bad = tmp_path / "arm.urdf"
    bad.write_text(text[:start] + text[end:])
    with pytest.raises(ModelFileError, match=r"link\[link4\]/collision"):
        av.link_capsules_from_urdf(bad)
    shifted = tmp_path / "shifted.urdf"
    link4 = text.index('<link name="link4">')
    origin = '<origin xyz="0.09 0 0" rpy="0 1.5707963267948966 0"/>'
    at = text.index(origin, text.index("<collision>", link4))
    moved = '<origin xyz="0.09 0.01 0" rpy="0 1.5707963267948966 0"/>'
    shifted.write_text(text[:at] + moved + text[at + len(origin) :])
    with pytest.raises(ModelFileError, match="joint origin"):
        av.link_capsules_from_urdf(shifted)
