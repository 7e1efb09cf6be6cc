"""The 3D view: its geometry, click-to-propose with the verdict off the control thread,
and a real viser server drawn from real snapshots."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from controller.avoidance import ARM_CAPSULES, Obstacles
from controller.errors import UnreachableTargetError
from controller.impedance import Stage, gains_for
from controller.model import ArmModel
from controller.path import GoalConfiguration, JointPath, Plan
from controller.tank import Tank, load_tank
from controller.target import MARGIN_ORIENTATION_RAD, Target, wall_target
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.loop import ClearTarget, ControlLoop, SetTarget, Snapshot
from server.scene import (
    LABEL_REASON_CHARS,
    Proposal,
    ProposalDesk,
    SceneView,
    _capsule_name,
    _proposal_verdict,
    circle_segments,
    cone_mesh,
    plan_figures,
    polyline_segments,
    split_at_nearest,
    wall_mesh,
    wall_pieces,
)
from tests.net import free_port


@pytest.fixture(scope="module")
def tank() -> Tank:
    return load_tank()


@pytest.fixture(scope="module")
def arm(tank: Tank) -> ArmModel:
    return ArmModel.load(T_world_base=tank.T_world_base())


def _verdict_in(desk: ProposalDesk) -> bool:
    latest = desk.latest()
    return latest is not None and latest.reachable is not None


def _wait(predicate: object, timeout_s: float = 10.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.02)
    raise AssertionError("condition not met in time")


# ------------------------------------------------------------------ geometry


def test_wall_meshes_face_into_the_tank_and_leave_the_manholes_open(tank: Tank) -> None:
    for wall in tank.walls:
        verts, faces = wall_mesh(wall)
        area = 0.0
        for a, b, c in verts[faces]:
            cross = np.cross(b - a, c - a)
            area += 0.5 * float(np.linalg.norm(cross))
            # Each triangle's front face looks along the inward normal.
            assert np.allclose(cross / np.linalg.norm(cross), wall.normal, atol=1e-12)
        holes = sum((o.u_max_m - o.u_min_m) * (o.v_max_m - o.v_min_m) for o in wall.openings)
        assert area == pytest.approx(wall.size_u_m * wall.size_v_m - holes, rel=1e-12)
        # No piece covers an opening, and every vertex lies on the wall plane.
        for u0, u1, v0, v1 in wall_pieces(wall):
            assert wall.opening_at(0.5 * (u0 + u1), 0.5 * (v0 + v1)) is None
        heights = [wall.to_uv(p)[2] for p in verts]
        assert np.allclose(heights, 0.0, atol=1e-12)
    assert any(w.openings for w in tank.walls)  # the manholes are really exercised


def test_the_cone_opens_at_the_orientation_margin_and_the_circle_has_its_radius() -> None:
    apex = np.array([0.3, 1.2, 0.7])
    axis = np.array([0.0, -1.0, 0.0])
    verts, faces = cone_mesh(apex, axis, MARGIN_ORIENTATION_RAD, 0.12)
    assert faces.max() == len(verts) - 1
    for p in verts[1:]:
        d = p - apex
        angle = math.acos(float(np.dot(d, axis)) / float(np.linalg.norm(d)))
        assert angle == pytest.approx(MARGIN_ORIENTATION_RAD, abs=1e-12)
    segments = circle_segments(apex, axis, 0.10)
    radii = np.linalg.norm(segments.reshape(-1, 3) - apex, axis=1)
    assert np.allclose(radii, 0.10)
    assert np.allclose((segments.reshape(-1, 3) - apex) @ axis, 0.0)  # in the wall plane


def test_link_names_match_the_collision_capsules(arm: ArmModel) -> None:
    names = {_capsule_name(arm.model.names[j]) for j in range(2, arm.model.njoints)}
    assert {c.name for c in ARM_CAPSULES} <= names


# ------------------------------------------------------------------ proposals


def test_a_click_on_a_wall_becomes_a_proposal_with_a_verdict(tank: Tank, arm: ArmModel) -> None:
    desk = ProposalDesk(tank, arm)
    try:
        wall = tank.wall("inner_hull")
        p = wall.point(0.9, 0.75)
        origin = p + 1.0 * wall.normal + np.array([0.0, 0.0, 0.2])
        proposal = desk.propose_ray(origin, p - origin)
        assert proposal is not None
        assert proposal.wall == "inner_hull"
        assert (proposal.u_m, proposal.v_m) == pytest.approx((0.9, 0.75), abs=1e-9)
        assert np.allclose(proposal.normal_world, wall.normal)
        _wait(lambda: _verdict_in(desk))
        verdict = desk.latest()
        assert verdict is not None and verdict.id == proposal.id
        # The same verdict as the API's own check.
        wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)
        assert verdict.reachable is True
    finally:
        desk.close()


def test_an_unreachable_click_says_why_and_a_miss_keeps_the_last_proposal(
    tank: Tank, arm: ArmModel
) -> None:
    desk = ProposalDesk(tank, arm)
    try:
        far = tank.wall("fore_bulkhead")  # 2 m from the base: out of reach
        p = far.point(0.1, 1.3)
        proposal = desk.propose_ray(p + 0.5 * far.normal, -far.normal)
        assert proposal is not None and proposal.wall == "fore_bulkhead"
        _wait(lambda: _verdict_in(desk))
        verdict = desk.latest()
        assert verdict is not None and verdict.reachable is False
        assert verdict.detail and verdict.detail != "reachable"
        # A ray through the manhole from inside leaves the tank: no new proposal.
        aft = tank.wall("aft_bulkhead")
        hole = aft.openings[0]
        centre = aft.point(0.5 * (hole.u_min_m + hole.u_max_m), 0.5 * (hole.v_min_m + hole.v_max_m))
        assert desk.propose_ray(centre + 0.5 * aft.normal, -aft.normal) is None
        assert desk.latest() == verdict
    finally:
        desk.close()


def test_a_newer_click_supersedes_a_pending_verdict(tank: Tank, arm: ArmModel) -> None:
    desk = ProposalDesk(tank, arm)
    gate = threading.Event()
    try:
        desk._executor.submit(gate.wait)  # hold the worker: both checks queue behind it
        first = desk.propose("inner_hull", 0.9, 0.75)
        second = desk.propose("inner_hull", 1.0, 0.7)
        gate.set()
        _wait(lambda: _verdict_in(desk))
        latest = desk.latest()
        assert latest is not None and latest.id == second.id != first.id
    finally:
        gate.set()
        desk.close()


# ------------------------------------------------------------------ the real view


@pytest.fixture
def lockstep(tank: Tank, arm: ArmModel) -> Iterator[ControlLoop]:
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    loop = ControlLoop(sim, arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False)
    loop.open_lockstep()
    try:
        yield loop
    finally:
        loop.close_lockstep()


def test_the_view_draws_the_arm_where_the_snapshot_says(
    tank: Tank, arm: ArmModel, lockstep: ControlLoop
) -> None:
    latest: list[Snapshot | None] = [lockstep.tick_once()]
    view = SceneView(arm, tank, lambda: latest[0], port=free_port(), rate_hz=50.0)
    view.start()
    try:
        assert view.url.startswith("http://127.0.0.1:")
        target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)
        lockstep.submit(SetTarget(target=target, setpoint_id="sp-test"))
        snap = lockstep.run_lockstep(
            20.0, on_tick=lambda s: s.stage is Stage.COMPLIANT and s.magnet_on
        )
        assert snap is not None and snap.magnet_on
        before = view.redraws
        latest[0] = snap
        _wait(lambda: view.redraws > before)
        time.sleep(0.1)  # the redraw that saw this snapshot has finished
        # Every link node sits at pinocchio's placement of its URDF visual.
        assert snap.reading is not None
        data = arm.create_data()
        gm, gd = view._geom_model, pin.GeometryData(view._geom_model)
        pin.forwardKinematics(arm.model, data, snap.reading.q_rad)
        pin.updateGeometryPlacements(arm.model, data, gm, gd)
        assert len(view._links) == len(gm.geometryObjects)
        for i, handle, _ in view._links:
            assert np.allclose(handle.position, gd.oMg[i].translation, atol=1e-6)
        h = view._handles
        assert h["sp_frame"].visible and h["sp_sphere"].visible
        assert np.allclose(h["sp_sphere"].position, target.p_desired_world_m)
        assert "compliant" in h["ee_label"].text and "magnet ON" in h["ee_label"].text
        assert h["reach"] is not None and h["cone"] is not None  # latched: 10 cm circle shown
        # A click through the view becomes a proposal, drawn on the next redraw.
        wall = tank.wall("inner_hull")
        p = wall.point(1.1, 0.6)
        view._on_click(_Click(tuple(p + wall.normal), tuple(-wall.normal)))
        _wait(lambda: h["proposal"] is not None)
    finally:
        view.stop()


class _Click:
    """The two fields of viser's ``SceneClickEvent`` that the view reads."""

    def __init__(self, origin: tuple[float, ...], direction: tuple[float, ...]) -> None:
        self.ray_origin = origin
        self.ray_direction = direction


def test_a_click_reachable_only_through_a_collision_is_not_reachable(
    tank: Tank, arm: ArmModel
) -> None:
    """The view checks clicks against the console's obstacle model, as the API does: a
    floor point the arm only reaches with the upper arm in the carriage is refused."""
    desk = ProposalDesk(tank, arm, Obstacles.from_tank(tank))
    plain = ProposalDesk(tank, arm)
    try:
        for d in (desk, plain):
            d.propose("floor", 1.13, 0.38)
            _wait(lambda d=d: _verdict_in(d))  # type: ignore[misc]
        with_obstacles, without = desk.latest(), plain.latest()
        assert with_obstacles is not None and without is not None
        assert without.reachable is True  # the joints can get there...
        assert with_obstacles.reachable is False  # ...but only through a collision
        assert "collision" in with_obstacles.detail
    finally:
        desk.close()
        plain.close()


# ------------------------------------------------------------------ the plan's preview


class _StubPlanner:
    """Stands in for :class:`server.planning.Planner` (its ``plan_waiting``): a straight
    joint move from the start to the target's IK configuration, or a refusal for points
    whose u is in ``refuse_u``. Records the starts it was asked to plan from."""

    def __init__(self, arm: ArmModel, refuse_u: tuple[float, ...] = ()) -> None:
        self.arm = arm
        self.refuse_u = refuse_u
        self.starts: list[np.ndarray] = []
        self.threads: list[str] = []

    def plan_waiting(self, target: Target, q_start_rad: object) -> Target:
        q0 = np.array(q_start_rad, dtype=np.float64)
        self.starts.append(q0)
        self.threads.append(threading.current_thread().name)
        if any(abs(target.u_m - u) < 1e-9 for u in self.refuse_u):
            raise UnreachableTargetError(
                "no collision-free path from the measured pose (stub)",
                residual_m=0.0,
                residual_rad=0.0,
            )
        q1 = np.asarray(target.q_ik_rad, dtype=np.float64)
        s = np.linspace(0.0, 1.0, 21)
        q = q0 + s[:, None] * (q1 - q0)
        data = self.arm.create_data()
        tool = []
        for qi in q:
            pin.framesForwardKinematics(self.arm.model, data, qi)
            tool.append(np.array(data.oMf[self.arm.ee_frame_id].translation))
        goal = GoalConfiguration(
            q_rad=q1,
            branch="J1+ elbow-up",
            cost=0.0,
            clearance_m=0.043,
            limit_margin_rad=0.3,
            j2_gravity_nm=4.0,
            travel_rad=float(np.max(np.abs(q1 - q0))),
        )
        plan = Plan(
            goal=goal,
            q_pre_rad=q[-3],
            pre_distance_m=0.05,
            transit=JointPath(t_s=4.0 * s, q_rad=q, dq_rad_s=np.zeros_like(q)),
            park=None,
            min_clearance_m=0.031,
            plan_time_s=0.01,
            estimated_time_s=5.25,
            tool_path_world_m=np.array(tool),
            planner="stub",
        )
        return replace(target, plan=plan)


def _q_rest(arm: ArmModel) -> np.ndarray:
    return np.clip(
        np.zeros(arm.model.nq), arm.model.lowerPositionLimit, arm.model.upperPositionLimit
    )


def test_with_a_planner_a_proposal_is_planned_from_the_measured_pose(
    tank: Tank, arm: ArmModel
) -> None:
    planner = _StubPlanner(arm, refuse_u=(1.1,))
    q_now = _q_rest(arm) + 0.01
    desk = ProposalDesk(tank, arm, planner=planner, q_measured=lambda: q_now)  # type: ignore[arg-type]
    try:
        pending = desk.propose("inner_hull", 0.9, 0.75)
        assert pending.reachable is None and "planning" in pending.detail
        _wait(lambda: _verdict_in(desk))
        verdict = desk.latest()
        assert verdict is not None and verdict.reachable is True and verdict.plan is not None
        # The figures an operator confirms by: branch, clearance, time, planner.
        assert verdict.detail == plan_figures(verdict.plan)
        assert "J1+ elbow-up" in verdict.detail and "3.1 cm" in verdict.detail
        assert "5.2 s" in verdict.detail or "5.3 s" in verdict.detail
        # Planned from the measured pose, on the desk's worker (never a caller's thread).
        assert np.allclose(planner.starts[-1], q_now)
        assert planner.threads[-1].startswith("scene-verdict")
        # The planner's refusal is the verdict, with its reason.
        desk.propose("inner_hull", 1.1, 0.6)
        _wait(lambda: _verdict_in(desk))
        refused = desk.latest()
        assert refused is not None and refused.reachable is False and refused.plan is None
        assert "no collision-free path" in refused.detail
    finally:
        desk.close()


def test_without_a_joint_reading_nothing_is_planned(tank: Tank, arm: ArmModel) -> None:
    planner = _StubPlanner(arm)
    desk = ProposalDesk(tank, arm, planner=planner, q_measured=lambda: None)  # type: ignore[arg-type]
    try:
        desk.propose("inner_hull", 0.9, 0.75)
        _wait(lambda: _verdict_in(desk))
        verdict = desk.latest()
        assert verdict is not None and verdict.reachable is False
        assert "joint reading" in verdict.detail and not planner.starts
    finally:
        desk.close()


def test_polylines_are_resampled_and_split_at_the_tool() -> None:
    pts = np.column_stack([np.linspace(0.0, 1.0, 500), np.zeros(500), np.zeros(500)])
    seg = polyline_segments(pts, max_points=50)
    assert seg.shape == (49, 2, 3)
    assert np.allclose(seg[0, 0], pts[0]) and np.allclose(seg[-1, 1], pts[-1])
    assert np.allclose(seg[1:, 0], seg[:-1, 1])  # one connected line
    assert polyline_segments(pts[:1]).shape == (0, 2, 3)
    assert split_at_nearest(pts, [0.5, 0.1, 0.0]) in (249, 250)


def _ghost_visible(view: SceneView, key: str) -> bool:
    nodes = view._ghosts[key]
    return bool(nodes) and all(handle.visible for _, handle in nodes)


def _ghost_at(view: SceneView, key: str, arm: ArmModel, q: np.ndarray) -> bool:
    data = arm.create_data()
    gd = pin.GeometryData(view._geom_model)
    pin.forwardKinematics(arm.model, data, q)
    pin.updateGeometryPlacements(arm.model, data, view._geom_model, gd)
    return all(
        np.allclose(handle.position, gd.oMg[i].translation, atol=1e-6)
        for i, handle in view._ghosts[key]
    )


def test_the_view_previews_a_proposals_plan_and_draws_the_plan_followed(
    tank: Tank, arm: ArmModel, lockstep: ControlLoop
) -> None:
    """Headless: the scene nodes of the preview (path, ghost arm at the goal, pre-pose)
    appear with a planned proposal and go for a refused one; the plan the arm follows is
    drawn (path to go, goal ghost) and cleared once the setpoint is reached."""
    latest: list[Snapshot | None] = [lockstep.tick_once()]
    planner = _StubPlanner(arm, refuse_u=(1.2,))
    view = SceneView(
        arm,
        tank,
        lambda: latest[0],
        port=free_port(),
        rate_hz=50.0,
        planner=planner,  # type: ignore[arg-type]
    )
    view.start()
    try:
        h = view._handles
        assert view._ghosts["preview"] and view._ghosts["plan"]
        assert len(view._ghosts["preview"]) == len(view._links)
        assert not _ghost_visible(view, "preview") and not _ghost_visible(view, "plan")
        # A planned proposal: its path, the goal's ghost and the pre-pose appear.
        wall = tank.wall("inner_hull")
        p = wall.point(0.9, 0.75)
        view._on_click(_Click(tuple(p + wall.normal), tuple(-wall.normal)))
        _wait(lambda: h["preview_path"] is not None and _ghost_visible(view, "preview"))
        proposal = view.proposals.latest()
        assert proposal is not None and proposal.plan is not None
        assert _ghost_at(view, "preview", arm, proposal.plan.goal.q_rad)
        _wait(lambda: h["preview_pre"] is not None and h["proposal"] is not None)
        # A refused one: the preview goes, the proposal (red) stays.
        time.sleep(0.25)  # past the per-browser click interval
        p2 = wall.point(1.2, 0.6)
        view._on_click(_Click(tuple(p2 + wall.normal), tuple(-wall.normal)))
        _wait(lambda: _verdict_in(view.proposals) and view.proposals.latest().id != proposal.id)  # type: ignore[union-attr]
        _wait(lambda: h["preview_path"] is None and not _ghost_visible(view, "preview"))
        _wait(lambda: h["proposal"] is not None)  # redrawn red
        assert h["preview_pre"] is None
        # The first point confirmed: the loop follows its plan; drawn with the goal ghost.
        snap0 = latest[0]
        assert snap0 is not None and snap0.reading is not None
        target = planner.plan_waiting(
            wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75),
            snap0.reading.q_rad,
        )
        assert target.plan is not None
        lockstep.submit(SetTarget(target=target, setpoint_id="sp-plan"))
        snap = lockstep.run_lockstep(2.0, on_tick=lambda s: s.target is not None)
        latest[0] = snap
        _wait(lambda: h["plan_todo"] is not None and _ghost_visible(view, "plan"))
        assert _ghost_at(view, "plan", arm, target.plan.goal.q_rad)
        # Dropped (the operator clears it): cleared; sent again: drawn again.
        lockstep.submit(ClearTarget())
        latest[0] = lockstep.run_lockstep(0.5, on_tick=lambda s: s.target is None)
        _wait(lambda: h["plan_todo"] is None and not _ghost_visible(view, "plan"))
        lockstep.submit(SetTarget(target=target, setpoint_id="sp-plan-2"))
        latest[0] = lockstep.run_lockstep(2.0, on_tick=lambda s: s.target is not None)
        _wait(lambda: h["plan_todo"] is not None and _ghost_visible(view, "plan"))
        # Reached (or, the stub's plan being a crude one, given up): path and ghost cleared.
        done = (Stage.COMPLIANT, Stage.STALLED)
        snap = lockstep.run_lockstep(30.0, on_tick=lambda s: s.stage in done)
        assert snap is not None and snap.stage in done
        latest[0] = snap
        _wait(lambda: h["plan_todo"] is None and not _ghost_visible(view, "plan"))
        assert h["plan_done"] is None
    finally:
        view.stop()


def test_without_a_planner_the_view_has_no_ghosts(
    tank: Tank, arm: ArmModel, lockstep: ControlLoop
) -> None:
    latest: list[Snapshot | None] = [lockstep.tick_once()]
    view = SceneView(arm, tank, lambda: latest[0], port=free_port(), rate_hz=50.0)
    view.start()
    try:
        assert view.planner is None
        assert not view._ghosts["preview"] and not view._ghosts["plan"]
        view.proposals.propose("inner_hull", 0.9, 0.75)
        _wait(lambda: view._handles["proposal"] is not None and _verdict_in(view.proposals))
        assert view._handles["preview_path"] is None
    finally:
        view.stop()


def test_the_proposal_label_says_the_plan_or_the_refusal_briefly() -> None:
    base = Proposal(
        id=3,
        wall="floor",
        u_m=1.13,
        v_m=0.38,
        p_world_m=(1.13, 0.38, 0.0),
        normal_world=(0.0, 0.0, 1.0),
        reachable=None,
        detail="planning a path from the measured pose",
    )
    assert _proposal_verdict(base, planning=True) == "planning…"
    assert _proposal_verdict(base, planning=False) == "checking…"
    reason = (
        "floor at u=1.130 m, v=0.380 m: every branch collides (8 IK solutions): nearest pair "
        "link2/robot_body is 9.1 cm inside in the best of them; move the carriage"
    )
    refused = replace(base, reachable=False, detail=reason)
    text = _proposal_verdict(refused, planning=True)
    # The point is in the label already: the reason starts at what is wrong, cut short.
    assert text.startswith("NOT reachable: every branch collides (8 IK solutions)")
    assert text.endswith("…") and len(text) <= len("NOT reachable: ") + LABEL_REASON_CHARS
    assert _proposal_verdict(refused, planning=False) == "NOT reachable"


def test_with_the_real_planner_a_click_is_planned_or_refused_with_its_reason(
    tank: Tank, arm: ArmModel
) -> None:
    """The console's planner (OMPL, coal on the URDF's shapes) behind the desk: a point in
    front of the arm gets a plan whose goal puts the tool on the point; a floor point
    beside the robot body, which inverse kinematics reaches only through the carriage, is
    refused with the planner's reason."""
    from server.planning import Planner

    planner = Planner(arm, tank)
    q_park = np.array([0.0, 1.35, -2.45, 0.0, 1.0, 0.0])
    desk = ProposalDesk(tank, arm, planner=planner, q_measured=lambda: q_park)
    try:
        desk.propose("inner_hull", 0.9, 0.75)
        _wait(lambda: _verdict_in(desk), 30.0)
        ok = desk.latest()
        assert ok is not None and ok.reachable is True and ok.plan is not None, ok
        assert ok.detail == plan_figures(ok.plan)
        data = arm.create_data()
        pin.framesForwardKinematics(arm.model, data, ok.plan.goal.q_rad)
        tool = np.array(data.oMf[arm.ee_frame_id].translation)
        target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)
        assert np.linalg.norm(tool - target.p_desired_world_m) < 0.005
        assert np.allclose(ok.plan.transit.q_start_rad, q_park, atol=1e-6)
        desk.propose("floor", 1.13, 0.38)
        _wait(lambda: _verdict_in(desk), 30.0)
        refused = desk.latest()
        assert refused is not None and refused.reachable is False and refused.plan is None
        assert "collides" in refused.detail or "collision" in refused.detail, refused.detail
    finally:
        desk.close()
        planner.close()
