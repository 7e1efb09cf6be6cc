"""The 3D view (viser): the arm, the tank, the setpoint with its error margin, and
click-to-propose.

Threads: viser runs its own server thread; :class:`SceneView` redraws from the control
loop's latest snapshot on a thread of its own at a bounded rate (``rate_hz``), never
from the control thread; a click's reachability verdict is computed on a one-worker
executor (:class:`ProposalDesk`), also off the control thread. A click never commands
the arm: it becomes a *proposal* that the operator confirms on the page, which sends it
through the authenticated API like any other setpoint.

What is drawn (all in the tank frame, z up, metres):

* the compartment: each wall as a one-sided mesh whose front face looks into the tank
  (so, as in :meth:`controller.tank.Tank.raycast`, the near walls vanish when the camera
  is outside), manholes left open; the rail and piping as cylinders; the robot body;
* the arm from the same URDF the controller uses (its visual geometry, placed by
  pinocchio's forward kinematics of the measured joints); a link in collision is red,
  a link inside avoidance's critical distance of an obstacle orange;
* the setpoint frame, a 2 cm sphere and a 10° cone about the wall normal (the margin of
  stage 3), the live error vector from the tool to the desired point;
* the end-effector as a sphere coloured by stage with a label (stage, error, magnet);
* after latching, the small stroke's 10 cm reach circle on the wall;
* the latest proposal: green reachable, red not, grey still being checked;
* the inspection records of the latest mission (issue 17): one marker per point on its
  wall, coloured by result (:data:`server.inspection.FINDING_COLOURS`: green latched,
  grey refused, amber stalled, red faulted); a click on a marker shows its record (a
  label at the marker and the record in viser's panel);
* with the global planner (issue 16): the proposal's plan, computed on the verdict
  worker from the measured pose, as a preview — the planned tool path (cyan) and the
  goal configuration as a ghost arm (a semi-transparent copy of the link meshes placed
  by forward kinematics of ``plan.goal.q_rad``), the pre-pose's tool point as a small
  sphere; the label gives the branch, the smallest clearance and the estimated time, or
  the refusal. While the arm follows a plan (``snapshot.target.plan``), the path drawn
  done (grey) and to go (violet) with the goal's ghost, until the setpoint is reached
  (compliant), given up (stalled) or dropped.

Readability (issue 14): each wall's name sits on that wall outside the arm's working
sphere and off its image in the initial view (:func:`wall_label_points`), small, clear
of the other names, and hidden while the tool or its label is near it; the tool's label
stands above the tool, the proposal's below its point (beside or above it when the
tool's label is there: :func:`proposal_label_placement`). viser's own panel is
docked to the right edge and collapsed to a thin rail beside the canvas (the legend is
on the console page), and viser's "software WebGL" notice, which covered the top left
of the scene on a console PC without a GPU, is dismissed for every client.
"""

from __future__ import annotations

import itertools
import logging
import math
import re
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.avoidance import Obstacles
from controller.errors import InvalidTargetError, UnreachableTargetError
from controller.impedance import Stage
from controller.model import ArmModel
from controller.tank import Tank, Wall
from controller.target import (
    MARGIN_ORIENTATION_RAD,
    MARGIN_POSITION_M,
    SMALL_STROKE_REACH_M,
    Target,
    wall_target,
)
from server.inspection import FINDING_COLOURS, InspectionRecord, record_lines
from server.loop import LoopState, Snapshot
from server.mounting import mount_at

if TYPE_CHECKING:
    from controller.path import Plan
    from server.planning import Planner

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: Redraws per second at most.
SCENE_RATE_HZ = 20.0
#: Clicks closer together than this from one browser are ignored [s].
MIN_CLICK_INTERVAL_S = 0.2
#: Length of the drawn orientation cone [m].
CONE_LENGTH_M = 0.12
#: Vertical field of view of the initial camera [deg] (viser's default, made explicit:
#: the label placement and its tests project through it).
VIEW_FOV_DEG = 75.0
#: Wall names: screen scale, and the distance to the tool under which one is hidden [m].
WALL_LABEL_SCALE = 0.55
WALL_LABEL_CLEARANCE_M = 0.3
#: The tool's label stands this far above the tool, the proposal's this far below its
#: point [m] (bottom- and top-anchored: they never overlap, even on the same spot).
TOOL_LABEL_RISE_M = 0.05
PROPOSAL_LABEL_DROP_M = 0.04
#: Label sizes (screen scale) and viser's glyph size at scale 1, for the overlap checks;
#: the smallest canvas the console shows (1400×900: the 3D view is about 865×280 px).
TOOL_LABEL_SCALE = 0.8
PROPOSAL_LABEL_SCALE = 0.8
LABEL_CHAR_PX = 5.6
LABEL_LINE_PX = 15.0
VIEW_SIZE_PX = (860.0, 280.0)
#: The id of viser's "software WebGL rendering detected" notification (BrowserWarning.tsx).
VISER_SOFTWARE_GL_NOTICE = "webgl-software-rendering"

STAGE_COLOURS: dict[Stage, tuple[int, int, int]] = {
    Stage.HOLD: (150, 150, 160),
    Stage.APPROACH: (70, 140, 255),
    Stage.INTEGRATE: (255, 170, 40),
    Stage.COMPLIANT: (40, 200, 110),
    Stage.STALLED: (200, 60, 200),
}
LINK_COLOUR = (205, 210, 215)
NEAR_COLOUR = (255, 150, 30)
HIT_COLOUR = (230, 40, 40)
WALL_COLOUR = (120, 135, 150)
PIPE_COLOUR = (170, 120, 70)
RAIL_COLOUR = (90, 90, 100)
BODY_COLOUR = (60, 80, 110)
#: The proposal's plan (preview): path, ghost arm and pre-pose.
PREVIEW_COLOUR = (90, 200, 255)
PREVIEW_GHOST_OPACITY = 0.4
#: The plan the arm follows: the path to go, the path done, the goal's ghost.
PLAN_COLOUR = (170, 130, 255)
PLAN_DONE_COLOUR = (110, 110, 125)
PLAN_GHOST_OPACITY = 0.22
#: Points of a drawn path at most (the plan's tool path is resampled to this).
PATH_DRAW_POINTS = 128
#: Radius of an inspection marker [m], and how far it stands off its wall [m].
INSPECTION_MARKER_RADIUS_M = 0.018
INSPECTION_MARKER_LIFT_M = 0.006
#: A refusal's reason in the 3D label is cut at this many characters (the page has it all).
LABEL_REASON_CHARS = 60


def _wxyz(R: FloatArray) -> tuple[float, float, float, float]:
    """Rotation matrix → viser's (w, x, y, z) quaternion."""
    x, y, z, w = pin.Quaternion(np.asarray(R, dtype=np.float64)).coeffs()
    return (float(w), float(x), float(y), float(z))


def _frame_z_along(axis: FloatArray) -> FloatArray:
    """A rotation whose z-axis is ``axis`` (unit)."""
    z = np.asarray(axis, dtype=np.float64) / float(np.linalg.norm(axis))
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _frame_y_along(axis: FloatArray) -> FloatArray:
    """A rotation whose y-axis is ``axis`` (the tool axis of a desired tool frame)."""
    x0, y0, z = _frame_z_along(axis).T
    return np.column_stack([y0, z, x0])


# ------------------------------------------------------------------ geometry (pure)


def wall_pieces(wall: Wall) -> list[tuple[float, float, float, float]]:
    """The solid rectangles of a wall in its (u, v) coordinates: the wall cut along
    its openings' edges, the cells inside an opening left out."""
    us = sorted({0.0, wall.size_u_m, *(b for o in wall.openings for b in (o.u_min_m, o.u_max_m))})
    vs = sorted({0.0, wall.size_v_m, *(b for o in wall.openings for b in (o.v_min_m, o.v_max_m))})
    pieces = []
    for u0, u1 in itertools.pairwise(us):
        for v0, v1 in itertools.pairwise(vs):
            if wall.opening_at(0.5 * (u0 + u1), 0.5 * (v0 + v1)) is None:
                pieces.append((u0, u1, v0, v1))
    return pieces


def wall_mesh(wall: Wall) -> tuple[FloatArray, npt.NDArray[np.uint32]]:
    """Vertices (tank frame) and triangles of a wall; each triangle's right-hand
    normal is the wall's inward normal (the face a camera inside the tank sees)."""
    verts: list[FloatArray] = []
    faces: list[tuple[int, int, int]] = []
    for u0, u1, v0, v1 in wall_pieces(wall):
        k = len(verts)
        verts += [wall.point(u0, v0), wall.point(u1, v0), wall.point(u1, v1), wall.point(u0, v1)]
        a, b, c = verts[k], verts[k + 1], verts[k + 2]
        if float(np.dot(np.cross(b - a, c - a), wall.normal)) > 0.0:
            faces += [(k, k + 1, k + 2), (k, k + 2, k + 3)]
        else:
            faces += [(k, k + 2, k + 1), (k, k + 3, k + 2)]
    return np.array(verts, dtype=np.float64), np.array(faces, dtype=np.uint32)


def cone_mesh(
    apex_m: FloatArray, axis: FloatArray, half_angle_rad: float, length_m: float, n: int = 32
) -> tuple[FloatArray, npt.NDArray[np.uint32]]:
    """An open cone (double-sided use) from ``apex_m`` along ``axis``."""
    R = _frame_z_along(axis)
    radius = length_m * math.tan(half_angle_rad)
    ring = [
        apex_m + R @ np.array([radius * math.cos(a), radius * math.sin(a), length_m])
        for a in np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    ]
    verts = np.array([apex_m, *ring], dtype=np.float64)
    faces = np.array([(0, 1 + i, 1 + (i + 1) % n) for i in range(n)], dtype=np.uint32)
    return verts, faces


def circle_segments(
    center_m: FloatArray, normal: FloatArray, radius_m: float, n: int = 48
) -> FloatArray:
    """Line segments (n, 2, 3) of a circle about ``normal``."""
    R = _frame_z_along(normal)
    pts = [
        center_m + R @ np.array([radius_m * math.cos(a), radius_m * math.sin(a), 0.0])
        for a in np.linspace(0.0, 2.0 * math.pi, n + 1)
    ]
    return np.array([[pts[i], pts[i + 1]] for i in range(n)], dtype=np.float64)


def initial_camera(tank: Tank, arm: ArmModel) -> tuple[FloatArray, FloatArray]:
    """The initial camera's position and look-at point: outside the shell, looking at
    the inner hull over the arm (the near walls are culled; a click at the centre of
    the view lands on the inner hull)."""
    size = np.max([w.corners_m().max(axis=0) for w in tank.walls], axis=0)
    base = np.asarray(arm.T_world_base.translation, dtype=np.float64)
    position = np.array([base[0], -0.6 * size[1], 1.1 * size[2]], dtype=np.float64)
    look_at = np.array([base[0], size[1], base[2]], dtype=np.float64)
    return position, look_at


def project(
    points_m: npt.ArrayLike,
    camera_m: FloatArray,
    look_at_m: FloatArray,
    fov_deg: float = VIEW_FOV_DEG,
) -> FloatArray:
    """Points (n, 3) through a z-up pinhole camera: (n, 3) of (x, y) in units of the
    half image height (y up; the image spans |y| <= 1 and |x| <= aspect) and the depth
    (negative behind the camera)."""
    pts = np.atleast_2d(np.asarray(points_m, dtype=np.float64))
    forward = look_at_m - camera_m
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = pts - camera_m
    depth = rel @ forward
    f = 1.0 / math.tan(0.5 * math.radians(fov_deg))
    with np.errstate(divide="ignore", invalid="ignore"):
        x = f * (rel @ right) / depth
        y = f * (rel @ up) / depth
    return np.column_stack([x, y, depth])


def working_radius_m(arm: ArmModel, samples: int = 400, seed: int = 0) -> float:
    """How far the tool gets from the arm's base over the joint ranges [m] (sampled):
    the sphere where setpoints, the tool and proposals are drawn."""
    rng = np.random.default_rng(seed)
    model = arm.model
    data = arm.create_data()
    lo = np.maximum(model.lowerPositionLimit, -math.pi)
    hi = np.minimum(model.upperPositionLimit, math.pi)
    base = np.asarray(arm.T_world_base.translation)
    best = 0.0
    for _ in range(samples):
        q = lo + (hi - lo) * rng.random(model.nq)
        pin.framesForwardKinematics(model, data, q)
        M = data.oMf[arm.ee_frame_id]
        best = max(best, float(np.linalg.norm(np.asarray(M.translation) - base)))
    return best


Box = tuple[float, float, float, float]


def label_box(at_px: npt.ArrayLike, text: str, scale: float, anchor: str) -> Box:
    """The screen box (x0, y0, x1, y1; pixels, y down) a viser label of ``text`` at
    ``scale`` covers when its ``anchor`` is at ``at_px`` (a one-line estimate from
    viser's glyph size, a little generous)."""
    w = LABEL_CHAR_PX * scale * max(1, len(text)) + 6.0
    h = LABEL_LINE_PX * scale + 4.0
    x, y = (float(c) for c in np.asarray(at_px, dtype=np.float64)[:2])
    vertical, horizontal = anchor.split("-")
    x0 = {"left": x, "center": x - 0.5 * w, "right": x - w}[horizontal]
    y0 = {"top": y, "center": y - 0.5 * h, "bottom": y - h}[vertical]
    return (x0, y0, x0 + w, y0 + h)


def boxes_overlap(a: Box, b: Box, gap_px: float = 2.0) -> bool:
    return not (
        a[2] + gap_px <= b[0]
        or b[2] + gap_px <= a[0]
        or a[3] + gap_px <= b[1]
        or b[3] + gap_px <= a[1]
    )


def to_px(
    points_m: npt.ArrayLike,
    camera_m: FloatArray,
    look_at_m: FloatArray,
    size_px: tuple[float, float] = VIEW_SIZE_PX,
) -> FloatArray:
    """Points through the initial camera onto a canvas of ``size_px`` (width, height):
    (n, 3) of pixel x, pixel y (down) and depth."""
    w, h = size_px
    proj = project(points_m, camera_m, look_at_m)
    return np.column_stack(
        [0.5 * w + 0.5 * h * proj[:, 0], 0.5 * h - 0.5 * h * proj[:, 1], proj[:, 2]]
    )


def wall_label_points(
    tank: Tank,
    base_m: FloatArray,
    keep_out_m: float,
    camera_m: FloatArray,
    look_at_m: FloatArray,
    *,
    size_px: tuple[float, float] = VIEW_SIZE_PX,
) -> dict[str, FloatArray]:
    """Where each wall's name goes: a solid point of that wall outside the arm's
    working sphere (``keep_out_m`` about ``base_m``) and, in the initial view on a
    canvas of ``size_px``, with its box inside the view, off the sphere's image (the
    disc where the tool, its label, setpoints and proposals are drawn) and clear of
    the names already placed, as near the wall's centre as that allows. Falls back, in
    that order, to dropping the clearance, the disc, the view and the sphere."""
    grid = np.linspace(0.06, 0.94, 23)
    placed: dict[str, FloatArray] = {}
    boxes: list[Box] = []
    w_px, h_px = size_px
    base_px = to_px(base_m, camera_m, look_at_m, size_px)[0]
    f = 1.0 / math.tan(0.5 * math.radians(VIEW_FOV_DEG))
    disc_px = 0.5 * h_px * f * keep_out_m / max(float(base_px[2]), 1e-6)

    def off_disc(b: Box) -> bool:
        nx = min(max(float(base_px[0]), b[0]), b[2])
        ny = min(max(float(base_px[1]), b[1]), b[3])
        return math.hypot(nx - base_px[0], ny - base_px[1]) > disc_px

    for wall in tank.walls:
        text = wall.name.replace("_", " ")
        pts_l: list[FloatArray] = []
        centre_l: list[float] = []
        for fu in grid:
            for fv in grid:
                u, v = fu * wall.size_u_m, fv * wall.size_v_m
                if wall.opening_at(u, v) is None:
                    pts_l.append(wall.point(u, v))
                    centre_l.append(math.hypot(fu - 0.5, fv - 0.5))
        pts, centre_d = np.array(pts_l), np.array(centre_l)
        px = to_px(pts, camera_m, look_at_m, size_px)
        cand_boxes = [label_box(q, text, WALL_LABEL_SCALE, "center-center") for q in px]
        outside = np.linalg.norm(pts - base_m, axis=1) > keep_out_m
        in_view = np.array(
            [
                q[2] > 0.05 and b[0] > 4 and b[1] > 4 and b[2] < w_px - 4 and b[3] < h_px - 4
                for q, b in zip(px, cand_boxes, strict=True)
            ]
        )
        clear = np.array([not any(boxes_overlap(b, o) for o in boxes) for b in cand_boxes])
        away = np.array([off_disc(b) for b in cand_boxes])
        i = 0
        masks = (
            outside & in_view & away & clear,
            outside & in_view & clear,
            outside & in_view,
            outside,
            np.ones_like(outside),
        )
        for mask in masks:
            if mask.any():
                i = int(np.argmin(np.where(mask, centre_d, np.inf)))
                break
        placed[wall.name] = pts[i]
        if px[i, 2] > 0:
            boxes.append(cand_boxes[i])
    return placed


def wall_label_layout(tank: Tank, arm: ArmModel) -> dict[str, FloatArray]:
    """The view's wall names: :func:`wall_label_points` for the initial camera, kept
    out of the arm's working sphere with a 15 % margin."""
    camera, look_at = initial_camera(tank, arm)
    base = np.asarray(arm.T_world_base.translation, dtype=np.float64)
    return wall_label_points(tank, base, 1.15 * working_radius_m(arm), camera, look_at)


def _camera_axes(camera_m: FloatArray, look_at_m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The world directions of the screen's right and up for a z-up camera."""
    forward = look_at_m - camera_m
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    return right, np.cross(right, forward)


def tool_label_box(
    p_ee_m: FloatArray,
    text: str,
    camera_m: FloatArray,
    look_at_m: FloatArray,
    size_px: tuple[float, float] = VIEW_SIZE_PX,
) -> Box:
    """The tool label's box in the initial view (above the tool, bottom-anchored)."""
    rise = np.array([0.0, 0.0, TOOL_LABEL_RISE_M])
    at = to_px(p_ee_m + rise, camera_m, look_at_m, size_px)[0]
    return label_box(at, text, TOOL_LABEL_SCALE, "bottom-center")


def proposal_label_placement(
    p_m: FloatArray,
    text: str,
    avoid: list[Box],
    camera_m: FloatArray,
    look_at_m: FloatArray,
    offset_m: float = PROPOSAL_LABEL_DROP_M,
    size_px: tuple[float, float] = VIEW_SIZE_PX,
) -> tuple[FloatArray, str]:
    """Where the proposal's label goes relative to its point (a world offset) and its
    anchor: below the point, else right of it, left of it, above it, whichever first
    keeps its box, in the initial view, off the boxes in ``avoid`` (the tool's label);
    else below, twice as far."""
    right, up = _camera_axes(camera_m, look_at_m)
    options = [
        (-up, "top-center"),
        (right, "center-left"),
        (-right, "center-right"),
        (up, "bottom-center"),
    ]
    for direction, anchor in options:
        at = to_px(p_m + offset_m * direction, camera_m, look_at_m, size_px)[0]
        box = label_box(at, text, PROPOSAL_LABEL_SCALE, anchor)
        if not any(boxes_overlap(box, b) for b in avoid):
            return offset_m * direction, anchor
    return -2.0 * offset_m * up, "top-center"


# ------------------------------------------------------------------ proposals


@dataclass(frozen=True)
class Proposal:
    """A wall point picked in the 3D view, waiting for the operator's confirmation.

    ``reachable`` is ``None`` while the check runs, then the verdict; ``detail`` says
    why not (or, with the planner, the plan's figures: :func:`plan_figures`). ``plan`` is
    the global plan from the measured pose at the time of the click (with the planner
    only; the confirmed setpoint is planned again from where the arm is then).
    """

    id: int
    wall: str
    u_m: float
    v_m: float
    p_world_m: tuple[float, float, float]
    normal_world: tuple[float, float, float]
    reachable: bool | None
    detail: str
    plan: Plan | None = field(default=None, compare=False, repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "wall": self.wall,
            "u_m": round(self.u_m, 4),
            "v_m": round(self.v_m, 4),
            "p_world_m": [round(x, 4) for x in self.p_world_m],
            "normal_world": [round(x, 4) for x in self.normal_world],
            "reachable": self.reachable,
            "detail": self.detail,
        }


def plan_figures(plan: Plan) -> str:
    """A plan's figures for an operator, in one line: branch, smallest clearance, the
    estimated time and what planned it."""
    return (
        f"planned: branch {plan.goal.branch}, clearance {100.0 * plan.min_clearance_m:.1f} cm, "
        f"about {plan.estimated_time_s:.1f} s ({plan.planner})"
    )


def polyline_segments(points_m: npt.ArrayLike, max_points: int = PATH_DRAW_POINTS) -> FloatArray:
    """A polyline (n, 3) as viser line segments (k, 2, 3), resampled to at most
    ``max_points`` points (the first and the last kept); (0, 2, 3) for fewer than 2."""
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(pts) > max_points:
        idx = np.unique(np.linspace(0, len(pts) - 1, max_points).round().astype(int))
        pts = pts[idx]
    if len(pts) < 2:
        return np.zeros((0, 2, 3))
    return np.stack([pts[:-1], pts[1:]], axis=1)


def split_at_nearest(points_m: npt.ArrayLike, p_m: npt.ArrayLike) -> int:
    """The index of the point of a polyline nearest ``p_m`` (how far along it the tool
    is): the path before it is done, the rest to go."""
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if not len(pts):
        return 0
    return int(np.argmin(np.linalg.norm(pts - np.asarray(p_m, dtype=np.float64), axis=1)))


class ProposalDesk:
    """Turns a click ray into a proposal and checks it on its own worker thread.

    Args:
        tank: The compartment.
        arm: The arm model.
        obstacles: The obstacle model the reachability check uses without a planner.
        planner: The console's global planner: each proposal is planned from the
            measured pose (``q_measured``) on this desk's worker, which waits for the
            planner's thread; its verdict is the plan's (a goal branch and a
            collision-free path), as ``POST /api/setpoint`` decides.
        q_measured: The measured joint angles [rad], or ``None`` before the first read.
    """

    def __init__(
        self,
        tank: Tank,
        arm: ArmModel,
        obstacles: Obstacles | None = None,
        *,
        planner: Planner | None = None,
        q_measured: Callable[[], npt.ArrayLike | None] | None = None,
    ) -> None:
        self._tank = tank
        self._arm = arm
        self._obstacles = obstacles
        self._mounted = (arm, obstacles)
        self._planner = planner
        self._q_measured = q_measured
        self._lock = threading.Lock()
        self._latest: Proposal | None = None
        self._count = 0
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="scene-verdict")
        self._listeners: list[Callable[[Proposal], None]] = []

    def on_change(self, listener: Callable[[Proposal], None]) -> None:
        self._listeners.append(listener)

    def remount(self, arm: ArmModel, obstacles: Obstacles | None) -> None:
        """Check proposals with the arm mounted at a new carriage stop (one assignment:
        the verdict worker reads the pair whole)."""
        self._mounted = (arm, obstacles if self._obstacles is not None else None)

    def latest(self) -> Proposal | None:
        with self._lock:
            return self._latest

    def propose_ray(self, origin_m: npt.ArrayLike, direction: npt.ArrayLike) -> Proposal | None:
        """The wall point under a click ray as a new proposal (verdict pending), or
        ``None`` when the ray hits no solid wall (the previous proposal stays)."""
        hit = self._tank.raycast(origin_m, direction)
        if hit is None:
            return None
        return self.propose(hit.wall, hit.u_m, hit.v_m)

    def propose(self, wall: str, u_m: float, v_m: float) -> Proposal:
        """A proposal at a wall point; the verdict follows on the worker thread."""
        p, normal = self._tank.point_on_wall(wall, u_m, v_m)
        with self._lock:
            self._count += 1
            proposal = Proposal(
                id=self._count,
                wall=wall,
                u_m=float(u_m),
                v_m=float(v_m),
                p_world_m=(float(p[0]), float(p[1]), float(p[2])),
                normal_world=(float(normal[0]), float(normal[1]), float(normal[2])),
                reachable=None,
                detail="checking reachability"
                if self._planner is None
                else "planning a path from the measured pose",
            )
            self._latest = proposal
        self._notify(proposal)
        self._executor.submit(self._check, proposal)
        return proposal

    def _superseded(self, proposal: Proposal) -> bool:
        with self._lock:
            return self._latest is None or self._latest.id != proposal.id

    def _check(self, proposal: Proposal) -> None:
        if self._superseded(proposal):
            return  # superseded before its turn: a click flood costs one check
        arm, obstacles = self._mounted
        data = arm.create_data()
        planner = self._planner
        try:
            # With the planner the goal branches and the path decide what is
            # collision-free (as POST /api/setpoint does); without it, the target check.
            target = wall_target(
                self._tank,
                arm,
                data,
                proposal.wall,
                proposal.u_m,
                proposal.v_m,
                obstacles=obstacles if planner is None else None,
            )
            if planner is not None:
                if self._superseded(proposal):
                    return  # a newer click came during the check: plan that one instead
                q = None if self._q_measured is None else self._q_measured()
                if q is None:
                    verdict = replace(
                        proposal,
                        reachable=False,
                        detail="no joint reading yet to plan from; click the wall again",
                    )
                else:
                    plan = planner.plan_waiting(target, q).plan
                    assert plan is not None
                    verdict = replace(
                        proposal, reachable=True, detail=plan_figures(plan), plan=plan
                    )
        except UnreachableTargetError as exc:
            verdict = replace(proposal, reachable=False, detail=exc.reason)
        except InvalidTargetError as exc:
            verdict = replace(proposal, reachable=False, detail=exc.reason)
        except Exception as exc:  # a verdict must come back whatever happens
            log.exception("reachability check failed")
            verdict = replace(proposal, reachable=False, detail=f"check failed: {exc}")
        else:
            if planner is None:
                verdict = replace(proposal, reachable=True, detail="reachable")
        with self._lock:
            if self._latest is None or self._latest.id != proposal.id:
                return  # a newer click superseded it
            self._latest = verdict
        self._notify(verdict)

    def _notify(self, proposal: Proposal) -> None:
        for listener in self._listeners:
            try:
                listener(proposal)
            except Exception:
                log.exception("proposal listener failed")

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)


# ------------------------------------------------------------------ the view


class SceneView:
    """The viser server and the thread that redraws it from the latest snapshot.

    Args:
        arm: The arm model (its URDF's visual geometry is drawn).
        tank: The compartment.
        latest: Returns the control loop's latest snapshot (thread-safe, cheap).
        host: Interface viser binds (the console's, 127.0.0.1 by default).
        port: Requested port; viser takes the next free one if it is busy.
        rate_hz: Redraws per second at most.
        carriage_m: Carriage position along the rail, for the robot body.
        obstacles: The obstacle model the click verdicts check poses against (a point
            reachable only through a collision is not reachable).
        planner: The console's global planner (``None``: planning off). With it a
            proposal is planned from the measured pose on the verdict worker and its
            plan previewed (path, ghost arm); the plan the arm follows is drawn too.
    """

    def __init__(
        self,
        arm: ArmModel,
        tank: Tank,
        latest: Callable[[], Snapshot | None],
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate_hz: float = SCENE_RATE_HZ,
        carriage_m: float | None = None,
        obstacles: Obstacles | None = None,
        planner: Planner | None = None,
    ) -> None:
        if not rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.arm = arm
        self.tank = tank
        self.planner = planner
        self.proposals = ProposalDesk(
            tank, arm, obstacles, planner=planner, q_measured=self._measured_q
        )
        self._latest = latest
        self._host = host
        self._port = port
        self._period_s = 1.0 / rate_hz
        self._carriage_m = tank.carriage.position_m if carriage_m is None else float(carriage_m)
        self._mounted_m: float | None = self._carriage_m
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._handles: dict[str, Any] = {}
        self._links: list[tuple[int, Any, str]] = []
        self._data = arm.create_data()
        self._geom_model, self._geom_data = self._visual_geometry()
        self._last_seq = -1
        self._latch_point: FloatArray | None = None
        self._cone_for: str | None = None  # the setpoint the margin cone was drawn for
        self._proposal_dirty = threading.Event()
        self._last_click_s: dict[int, float] = {}  # per browser (viser client id)
        self._wall_labels: list[tuple[Any, FloatArray, Box]] = []  # handle, where, box
        self._camera = initial_camera(tank, arm)
        self._tool_box: Box | None = None  # the tool label's box in the initial view
        # Ghost arms (scene thread only): their own pin.Data and geometry placements.
        self._ghost_data = arm.create_data()
        self._ghost_geom_data = pin.GeometryData(self._geom_model)
        self._ghosts: dict[str, list[tuple[int, Any]]] = {"preview": [], "plan": []}
        self._preview_for: int | None = None  # the proposal whose plan is drawn
        self._preview_consumed: int | None = None  # a proposal now pursued as the setpoint
        self._plan_drawn: Plan | None = None  # the plan the arm follows, as drawn
        self._plan_done = False  # that plan's setpoint reached or given up: cleared
        self._plan_points: FloatArray = np.zeros((0, 3))
        self._plan_split = -1
        self.redraws = 0
        # Inspection records: set from the mission runner (the event loop), drawn here.
        self._inspection_lock = threading.Lock()
        self._inspections: tuple[str | None, dict[int, InspectionRecord]] = (None, {})
        self._inspections_dirty = threading.Event()
        #: The markers drawn: point index → (record, viser handle).
        self.inspection_markers: dict[int, tuple[InspectionRecord, Any]] = {}
        #: The record last shown by a click on its marker.
        self.shown_inspection: InspectionRecord | None = None

    def _measured_q(self) -> FloatArray | None:
        """The latest snapshot's measured joints [rad] (the verdict worker plans from it)."""
        snap = self._latest()
        if snap is None or snap.reading is None:
            return None
        return np.array(snap.reading.q_rad, dtype=np.float64)

    # -------------------------------------------------------------- lifecycle

    @property
    def port(self) -> int:
        return int(self._server.get_port()) if self._server is not None else self._port

    @property
    def url(self) -> str:
        return f"http://{self._host}:{self.port}"

    def start(self) -> None:
        import viser  # imported here: importing the server package opens nothing

        self._server = viser.ViserServer(
            host=self._host, port=self._port, label="RoboShip", verbose=False
        )
        try:
            self._build()
        except BaseException:
            self._server.stop()  # a view that failed to build does not keep its port
            self._server = None
            raise
        self._thread = threading.Thread(target=self._run, name="scene", daemon=True)
        self._thread.start()
        log.info("3D view on %s", self.url)

    def _build(self) -> None:
        server = self._server
        # Clicks first: viser streams each message to the browsers already connected (a
        # page left open across a restart reconnects at once), so a wall drawn before
        # this registration would be a wall whose click the browser drops (viser's
        # client engages a scene click only once ScenePointerEnableMessage is in).
        server.scene.on_click()(self._on_click)
        server.scene.set_up_direction("+z")
        # No share button: it would open a tunnel to the internet.
        server.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False)
        # The panel docked to the right edge and collapsed: a thin rail beside the
        # canvas instead of a box over the scene's top right (the legend is on the page).
        server.gui.main_panel.dock_right()
        server.gui.main_panel.minimize()
        server.gui.add_markdown(
            "**Click a wall** to propose a setpoint; confirm it on the console page. "
            "Tool colour: grey hold, blue approach, orange integrate, green compliant."
        )
        server.on_client_connect(self._on_connect)
        self._build_static()
        self.proposals.on_change(lambda _: self._proposal_dirty.set())

    @staticmethod
    def _on_connect(client: Any) -> None:
        """Dismiss viser's "software WebGL rendering detected" notice in this browser: it
        never closes by itself and covers the scene's top left (where a first click on
        the aft bulkhead or the ceiling then lands on the notice, not on the wall). A
        console PC without a GPU renders in software by design."""
        from viser import _messages  # the message viser's own NotificationHandle.remove sends

        client._websock_connection.queue_message(
            _messages.RemoveNotificationMessage(VISER_SOFTWARE_GL_NOTICE)
        )

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self._server is not None:
            self._server.stop()  # first: no click may reach a closed verdict worker
        self.proposals.close()

    # -------------------------------------------------------------- building

    def _visual_geometry(self) -> tuple[pin.GeometryModel, pin.GeometryData]:
        gm = pin.buildGeomFromUrdf(self.arm.model, str(self.arm.urdf_path), pin.GeometryType.VISUAL)
        for g in gm.geometryObjects:
            if g.parentJoint == 0:  # the base: mounted where the model's base is
                g.placement = self.arm.T_world_base * g.placement
        return gm, pin.GeometryData(gm)

    def _build_static(self) -> None:
        scene = self._server.scene
        tank = self.tank
        # The camera outside the shell, looking at the inner hull over the arm: the near
        # walls are culled, a click at the centre lands on the inner hull.
        position, look_at = self._camera
        cam = self._server.initial_camera
        cam.fov = math.radians(VIEW_FOV_DEG)
        cam.position = tuple(float(x) for x in position)
        cam.look_at = tuple(float(x) for x in look_at)
        label_at = wall_label_layout(tank, self.arm)
        scene.add_light_ambient("/light/ambient", intensity=0.6)
        scene.add_light_directional(
            "/light/sun", intensity=1.2, wxyz=_wxyz(_frame_z_along(np.array([0.3, -0.4, 1.0])))
        )
        for wall in tank.walls:
            verts, faces = wall_mesh(wall)
            scene.add_mesh_simple(
                f"/tank/walls/{wall.name}",
                verts,
                faces,
                color=WALL_COLOUR,
                side="front",
                flat_shading=True,
                receive_shadow=0.3,
            )
            at = label_at[wall.name]
            handle = scene.add_label(
                f"/tank/labels/{wall.name}",
                wall.name.replace("_", " "),
                position=tuple(float(x) for x in at),
                font_screen_scale=WALL_LABEL_SCALE,
                anchor="center-center",
            )
            box = label_box(
                to_px(at, *self._camera)[0],
                wall.name.replace("_", " "),
                WALL_LABEL_SCALE,
                "center-center",
            )
            self._wall_labels.append((handle, np.asarray(at, dtype=np.float64), box))
        for capsule in (tank.rail, *tank.pipes):
            axis = capsule.end_m - capsule.start_m
            colour = RAIL_COLOUR if capsule.name.startswith("rail") else PIPE_COLOUR
            scene.add_cylinder(
                f"/tank/{capsule.name}",
                radius=capsule.radius_m,
                height=float(np.linalg.norm(axis)),
                color=colour,
                wxyz=_wxyz(_frame_z_along(axis)),
                position=tuple(0.5 * (capsule.start_m + capsule.end_m)),
            )
        body = tank.robot_body(self._carriage_m)
        self._handles["robot_body"] = scene.add_box(
            "/tank/robot_body",
            color=BODY_COLOUR,
            dimensions=tuple(2.0 * body.half_extents_m),
            position=tuple(body.center_m),
        )
        # The arm: one node per visual geometry of the URDF.
        for i, handle in self._add_arm_nodes("/arm", LINK_COLOUR):
            g = self._geom_model.geometryObjects[i]
            link = self.arm.model.names[g.parentJoint] if g.parentJoint > 0 else "base"
            self._links.append((i, handle, link))
        # The ghosts: the proposal's goal configuration, and the goal of the plan the arm
        # follows. Hidden until there is one (created once: a redraw only moves them).
        if self.planner is not None:
            self._ghosts["preview"] = self._add_arm_nodes(
                "/preview/ghost", PREVIEW_COLOUR, opacity=PREVIEW_GHOST_OPACITY, visible=False
            )
            self._ghosts["plan"] = self._add_arm_nodes(
                "/plan/ghost", PLAN_COLOUR, opacity=PLAN_GHOST_OPACITY, visible=False
            )
        h = self._handles
        h["ee"] = scene.add_icosphere("/ee/marker", radius=0.025, color=STAGE_COLOURS[Stage.HOLD])
        # Above the tool: anchored at its bottom centre, a little over the marker.
        h["ee_label"] = scene.add_label(
            "/ee/label", "hold", font_screen_scale=TOOL_LABEL_SCALE, anchor="bottom-center"
        )
        h["sp_frame"] = scene.add_frame(
            "/setpoint/frame", axes_length=0.08, axes_radius=0.004, visible=False
        )
        h["sp_sphere"] = scene.add_icosphere(
            "/setpoint/margin_sphere",
            radius=MARGIN_POSITION_M,
            color=(40, 200, 110),
            opacity=0.35,
            visible=False,
        )
        h["sp_wall"] = scene.add_icosphere(
            "/setpoint/wall_point", radius=0.008, color=(255, 255, 255), visible=False
        )
        h["error"] = None
        h["cone"] = None
        h["reach"] = None
        h["proposal"] = None
        h["preview_path"] = None
        h["preview_pre"] = None
        h["plan_todo"] = None
        h["plan_done"] = None

    def _add_arm_nodes(
        self,
        prefix: str,
        colour: tuple[int, int, int],
        *,
        opacity: float | None = None,
        visible: bool = True,
    ) -> list[tuple[int, Any]]:
        """One node per visual geometry of the URDF under ``prefix``: (index, handle)."""
        scene = self._server.scene
        ghost = opacity is not None
        style: dict[str, Any] = {"color": colour, "opacity": opacity, "visible": visible}
        if ghost:  # a ghost neither casts nor takes shadows: it is not there
            style |= {"cast_shadow": False, "receive_shadow": False}
        out: list[tuple[int, Any]] = []
        for i, g in enumerate(self._geom_model.geometryObjects):
            shape = g.geometry
            name = f"{prefix}/{g.name}"
            kind = type(shape).__name__
            if kind == "Box":
                handle = scene.add_box(
                    name, dimensions=tuple(2.0 * np.asarray(shape.halfSide)), **style
                )
            elif kind == "Cylinder":
                handle = scene.add_cylinder(
                    name, radius=float(shape.radius), height=2.0 * float(shape.halfLength), **style
                )
            elif kind == "Sphere":
                handle = scene.add_icosphere(name, radius=float(shape.radius), **style)
            else:
                if not ghost:
                    log.warning("3D view: %s has a %s visual, not drawn", g.name, kind)
                continue
            out.append((i, handle))
        return out

    def _place_ghost(self, key: str, q_rad: npt.ArrayLike | None) -> None:
        """Put ghost ``key`` at the configuration ``q_rad`` (forward kinematics of the
        URDF's visuals), or hide it (``None``)."""
        nodes = self._ghosts[key]
        if q_rad is None:
            for _, handle in nodes:
                if handle.visible:
                    handle.visible = False
            return
        q = np.asarray(q_rad, dtype=np.float64)
        model, data, gd = self.arm.model, self._ghost_data, self._ghost_geom_data
        pin.forwardKinematics(model, data, q)
        pin.updateGeometryPlacements(model, data, self._geom_model, gd)
        for i, handle in nodes:
            M = gd.oMg[i]
            handle.position = tuple(M.translation)
            handle.wxyz = _wxyz(M.rotation)
            if not handle.visible:
                handle.visible = True

    def _tool_point(self, q_rad: npt.ArrayLike) -> FloatArray:
        """The tool point at ``q_rad``, tank frame [m] (the ghosts' pin.Data)."""
        q = np.asarray(q_rad, dtype=np.float64)
        pin.framesForwardKinematics(self.arm.model, self._ghost_data, q)
        return np.array(self._ghost_data.oMf[self.arm.ee_frame_id].translation)

    def _set_path(
        self, key: str, points_m: npt.ArrayLike | None, colour: tuple[int, int, int]
    ) -> None:
        """(Re)draw the polyline ``key`` through ``points_m``, or remove it (``None``)."""
        h = self._handles
        if h[key] is not None:
            h[key].remove()
            h[key] = None
        if points_m is None:
            return
        segments = polyline_segments(points_m)
        if not len(segments):
            return
        h[key] = self._server.scene.add_line_segments(
            f"/{key.replace('_', '/', 1)}",
            points=segments,
            colors=colour,
            thickness=3.0,
            thickness_units="screen",
        )

    # -------------------------------------------------------------- updating

    def _on_click(self, event: Any) -> None:
        # Per browser: a flood from the (unauthenticated) view port costs nothing, and
        # one browser's click never swallows another's.
        now = time.monotonic()
        client = int(getattr(event, "client_id", 0) or 0)
        if now - self._last_click_s.get(client, -math.inf) < MIN_CLICK_INTERVAL_S:
            log.debug("3D view click within %.1f s of the last one ignored", MIN_CLICK_INTERVAL_S)
            return
        if len(self._last_click_s) > 64:
            self._last_click_s.clear()
        self._last_click_s[client] = now
        if self.marker_on_ray(event.ray_origin, event.ray_direction) is not None:
            return  # a click on an inspection marker shows its record (its own callback)
        try:
            self.proposals.propose_ray(event.ray_origin, event.ray_direction)
        except InvalidTargetError as exc:
            log.info("3D view click ignored: %s", exc)

    # -------------------------------------------------------------- inspections

    def show_inspections(self, mission_id: str | None, records: list[InspectionRecord]) -> None:
        """Show these records (one mission's) as markers, replacing those shown; any
        thread."""
        with self._inspection_lock:
            self._inspections = (mission_id, {r.index: r for r in records})
        self._inspections_dirty.set()

    def add_inspection(self, mission_id: str, record: InspectionRecord) -> None:
        """Add (or replace) one point's record; a record of another mission than the one
        shown starts that mission's set. Any thread."""
        with self._inspection_lock:
            shown, records = self._inspections
            records = dict(records) if shown == mission_id else {}
            records[record.index] = record
            self._inspections = (mission_id, records)
        self._inspections_dirty.set()

    def marker_on_ray(self, origin: npt.ArrayLike, direction: npt.ArrayLike) -> int | None:
        """The index of the inspection marker a click ray passes through (the nearest
        along the ray), or ``None``."""
        o = np.asarray(origin, dtype=np.float64)
        d = np.asarray(direction, dtype=np.float64)
        norm = float(np.linalg.norm(d))
        if not norm > 0.0 or not np.all(np.isfinite(o)) or not np.all(np.isfinite(d)):
            return None
        d = d / norm
        best: tuple[float, int] | None = None
        for index, (_, handle) in list(self.inspection_markers.items()):
            c = np.asarray(handle.position, dtype=np.float64) - o
            along = float(c @ d)
            off_ray_m = float(np.linalg.norm(c - along * d))
            hit = along > 0.0 and off_ray_m <= INSPECTION_MARKER_RADIUS_M
            if hit and (best is None or along < best[0]):
                best = (along, index)
        return None if best is None else best[1]

    def _draw_inspections(self) -> None:
        with self._inspection_lock:
            _, records = self._inspections
        scene = self._server.scene
        # Built aside and swapped in whole: a reader on another thread (a click's ray
        # test) never sees a marker half replaced.
        markers = dict(self.inspection_markers)
        for index in list(markers):
            old, handle = markers[index]
            if records.get(index) is not old:
                handle.remove()
                del markers[index]
        for index, record in sorted(records.items()):
            if index in markers or record.p_world_m is None:
                continue
            p = np.asarray(record.p_world_m, dtype=np.float64)
            n = np.asarray(record.normal_world or (0.0, 0.0, 0.0), dtype=np.float64)
            handle = scene.add_icosphere(
                f"/inspections/point_{index}",
                radius=INSPECTION_MARKER_RADIUS_M,
                color=FINDING_COLOURS[record.result],
                position=tuple(float(x) for x in p + INSPECTION_MARKER_LIFT_M * n),
                cast_shadow=False,
            )
            handle.on_click(lambda _event, r=record: self.show_record(r))
            markers[index] = (record, handle)
        self.inspection_markers = markers

    def show_record(self, record: InspectionRecord) -> None:
        """What a click on a marker does: the record's summary as a label at the marker,
        the whole record in viser's panel."""
        self.shown_inspection = record
        h = self._handles
        at = np.asarray(record.p_world_m or (0.0, 0.0, 0.0), dtype=np.float64)
        n = np.asarray(record.normal_world or (0.0, 0.0, 0.0), dtype=np.float64)
        text = record.summary()
        if h.get("inspection_label") is None:
            h["inspection_label"] = self._server.scene.add_label(
                "/inspections/label", text, font_screen_scale=TOOL_LABEL_SCALE, anchor="top-center"
            )
        label = h["inspection_label"]
        label.text = text
        label.position = tuple(float(x) for x in at + 0.03 * n)
        label.visible = True
        markdown = "\n".join(f"- {line}" for line in record_lines(record))
        if h.get("inspection_md") is None:
            h["inspection_md"] = self._server.gui.add_markdown(markdown)
        else:
            h["inspection_md"].content = markdown

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                snap = self._latest()
                if snap is not None and snap.seq != self._last_seq:
                    self._last_seq = snap.seq
                    self.draw(snap)
                if self._proposal_dirty.is_set():
                    self._proposal_dirty.clear()
                    self._draw_proposal(self.proposals.latest())
                if self._inspections_dirty.is_set():
                    self._inspections_dirty.clear()
                    self._draw_inspections()
            except Exception:  # the view must never die or take the console down
                log.exception("3D view update failed")
            self._stop.wait(max(0.0, self._period_s - (time.monotonic() - t0)))

    def _follow_carriage(self, snap: Snapshot) -> None:
        """The carriage where the snapshot says: the robot body and the arm's base drawn
        at its position (also while it moves), the proposals checked with the arm as it is
        mounted (``carriage_m``, once it stands)."""
        if snap.carriage_m is not None and snap.carriage_m != self._mounted_m:
            mount = mount_at(self.tank, self.arm, snap.carriage_m)
            self.proposals.remount(mount.arm, mount.obstacles)
            self._mounted_m = snap.carriage_m
        if snap.carriage is None:
            return
        position = float(snap.carriage["position_m"])
        if self._carriage_m is not None and abs(position - self._carriage_m) < 1e-6:
            return
        T_new = self.tank.T_world_base(position)
        delta = T_new * self.arm.T_world_base.inverse()
        self.arm = self.arm.with_base(T_new)
        for g in self._geom_model.geometryObjects:
            if g.parentJoint == 0:
                g.placement = delta * g.placement
        self._data = self.arm.create_data()
        self._ghost_data = self.arm.create_data()
        self._carriage_m = position
        body = self.tank.robot_body(position)
        handle = self._handles.get("robot_body")
        if handle is not None:
            handle.position = tuple(float(x) for x in body.center_m)

    def draw(self, snap: Snapshot) -> None:
        """Redraw the arm, the setpoint and the stage from one snapshot."""
        if snap.reading is None:
            return
        self._follow_carriage(snap)
        q = np.asarray(snap.reading.q_rad, dtype=np.float64)
        pin.forwardKinematics(self.arm.model, self._data, q)
        pin.updateGeometryPlacements(self.arm.model, self._data, self._geom_model, self._geom_data)
        hit = {c["link"] for c in snap.collisions}
        near = _near_links(snap)
        oMee = pin.updateFramePlacement(self.arm.model, self._data, self.arm.ee_frame_id)
        p_ee = np.array(oMee.translation)
        with self._server.atomic():
            for i, handle, link in self._links:
                M = self._geom_data.oMg[i]
                handle.position = tuple(M.translation)
                handle.wxyz = _wxyz(M.rotation)
                name = _capsule_name(link)
                handle.color = (
                    HIT_COLOUR if name in hit else NEAR_COLOUR if name in near else LINK_COLOUR
                )
            h = self._handles
            colour = STAGE_COLOURS.get(snap.stage, LINK_COLOUR)
            h["ee"].position = tuple(p_ee)
            h["ee"].color = colour
            text = snap.stage.value
            if snap.state is not LoopState.RUNNING:
                text = f"{snap.state.value}: {snap.stage.value}"
            d = snap.diagnostics
            if d is not None and snap.target is not None:
                text += f"  {100.0 * d.position_error_m:.1f} cm"
                text += f"  {math.degrees(d.orientation_error_rad):.1f}°"
            if snap.stalled is not None:
                cause = str(snap.stalled["cause"]).replace("_", " ")
                where = snap.stalled.get("joint") or snap.stalled.get("pair")
                text += f" ({cause}{', ' + str(where) if where else ''})"
                text += f"  {100.0 * float(snap.stalled['position_error_m']):.1f} cm short"
            if snap.magnet_on:
                text += "  magnet ON"
            text += _plan_note(snap)
            h["ee_label"].text = text
            h["ee_label"].position = tuple(p_ee + np.array([0.0, 0.0, TOOL_LABEL_RISE_M]))
            # A wall's name near the tool, or under the tool's label in the initial view,
            # would sit on the tool's label: hide it there.
            tool_box = tool_label_box(p_ee, text, *self._camera)
            self._tool_box = tool_box
            for handle, at, box in self._wall_labels:
                visible = bool(
                    np.linalg.norm(at - p_ee) > WALL_LABEL_CLEARANCE_M
                    and not boxes_overlap(box, tool_box)
                )
                if handle.visible != visible:
                    handle.visible = visible
            self._draw_setpoint(snap, p_ee)
            if self.planner is not None:
                self._draw_plan(snap, p_ee)
        self.redraws += 1

    def _draw_plan(self, snap: Snapshot, p_ee: FloatArray) -> None:
        """The plan the arm follows: the tool path split at the tool (done / to go) and
        the goal's ghost; cleared when the setpoint is reached (compliant), given up
        (stalled) or dropped (no target, or another plan)."""
        target = snap.target
        plan = None if target is None else target.plan
        if plan is not self._plan_drawn:
            self._plan_drawn = plan
            self._plan_done = False
            self._plan_split = -1
            if plan is None:
                self._clear_plan()
                return
            self._plan_points = np.asarray(plan.tool_path_world_m, dtype=np.float64).reshape(-1, 3)
            self._place_ghost("plan", plan.goal.q_rad)
            # The proposal confirmed as this setpoint: its preview gives way to the plan.
            latest = self.proposals.latest()
            if latest is not None and target is not None and _same_point(latest, target):
                self._preview_consumed = latest.id
                self._draw_preview(None)
        if plan is None or self._plan_done:
            return
        if snap.stage in (Stage.COMPLIANT, Stage.STALLED):
            self._plan_done = True
            self._clear_plan()
            return
        k = split_at_nearest(self._plan_points, p_ee)
        if k != self._plan_split:
            self._plan_split = k
            pts = self._plan_points
            self._set_path("plan_done", pts[: k + 1] if k > 0 else None, PLAN_DONE_COLOUR)
            self._set_path("plan_todo", pts[k:], PLAN_COLOUR)

    def _clear_plan(self) -> None:
        self._set_path("plan_done", None, PLAN_DONE_COLOUR)
        self._set_path("plan_todo", None, PLAN_COLOUR)
        self._place_ghost("plan", None)

    def _draw_preview(self, proposal: Proposal | None) -> None:
        """The proposal's plan: its tool path, the goal's ghost and the pre-pose's tool
        point; removed for ``None`` (no plan, or the proposal is now the setpoint)."""
        plan = None if proposal is None else proposal.plan
        if plan is None or (proposal is not None and proposal.id == self._preview_consumed):
            self._preview_for = None
            self._set_path("preview_path", None, PREVIEW_COLOUR)
            self._place_ghost("preview", None)
            if self._handles["preview_pre"] is not None:
                self._handles["preview_pre"].remove()
                self._handles["preview_pre"] = None
            return
        assert proposal is not None
        if self._preview_for == proposal.id:
            return
        self._preview_for = proposal.id
        self._set_path("preview_path", plan.tool_path_world_m, PREVIEW_COLOUR)
        self._place_ghost("preview", plan.goal.q_rad)
        h = self._handles
        if h["preview_pre"] is not None:
            h["preview_pre"].remove()
        h["preview_pre"] = self._server.scene.add_icosphere(
            "/preview/pre_pose",
            radius=0.012,
            color=PREVIEW_COLOUR,
            position=tuple(self._tool_point(plan.q_pre_rad)),
            cast_shadow=False,
            receive_shadow=False,
        )

    def _draw_setpoint(self, snap: Snapshot, p_ee: FloatArray) -> None:
        scene = self._server.scene
        h = self._handles
        target = snap.target
        visible = target is not None
        for key in ("sp_frame", "sp_sphere", "sp_wall"):
            h[key].visible = visible
        if target is None:
            for key in ("error", "cone", "reach"):
                if h[key] is not None:
                    h[key].remove()
                    h[key] = None
            self._latch_point = None
            return
        p_des = np.asarray(target.p_desired_world_m)
        n = np.asarray(target.normal_world)
        R = _frame_y_along(np.asarray(target.y_desired_world))
        h["sp_frame"].position = tuple(p_des)
        h["sp_frame"].wxyz = _wxyz(R)
        h["sp_sphere"].position = tuple(p_des)
        h["sp_wall"].position = tuple(target.p_wall_world_m)
        segment = np.array([[p_ee, p_des]], dtype=np.float64)
        if h["error"] is None:
            h["error"] = scene.add_line_segments(
                "/setpoint/error",
                points=segment,
                colors=(255, 80, 80),
                thickness=3.0,
                thickness_units="screen",
            )
        else:
            h["error"].points = segment
        if h["cone"] is None or self._cone_for != snap.setpoint_id:
            if h["cone"] is not None:
                h["cone"].remove()
            verts, faces = cone_mesh(
                np.asarray(target.p_wall_world_m), n, MARGIN_ORIENTATION_RAD, CONE_LENGTH_M
            )
            h["cone"] = scene.add_mesh_simple(
                "/setpoint/margin_cone",
                verts,
                faces,
                color=(40, 200, 110),
                opacity=0.25,
                side="double",
                cast_shadow=False,
                receive_shadow=False,
            )
            self._cone_for = snap.setpoint_id
        if snap.magnet_on and self._latch_point is None:
            self._latch_point = np.array(p_ee)
            on_wall = (
                self._latch_point - float(np.dot(self._latch_point - target.p_wall_world_m, n)) * n
            )
            h["reach"] = scene.add_line_segments(
                "/setpoint/small_stroke_reach",
                points=circle_segments(on_wall + 0.002 * n, n, SMALL_STROKE_REACH_M),
                colors=(255, 220, 60),
                thickness=2.5,
                thickness_units="screen",
            )
        elif not snap.magnet_on and self._latch_point is not None:
            self._latch_point = None
            if h["reach"] is not None:
                h["reach"].remove()
                h["reach"] = None

    def _draw_proposal(self, proposal: Proposal | None) -> None:
        scene = self._server.scene
        h = self._handles
        if self.planner is not None:
            self._draw_preview(proposal)
        if h["proposal"] is not None:
            h["proposal"].remove()
            h["proposal"] = None
        if proposal is None:
            return
        colour = (
            (150, 150, 150)
            if proposal.reachable is None
            else (40, 200, 110)
            if proposal.reachable
            else (230, 40, 40)
        )
        p = np.asarray(proposal.p_world_m)
        n = np.asarray(proposal.normal_world)
        node = scene.add_frame(
            "/proposal", show_axes=False, position=tuple(p), wxyz=_wxyz(_frame_z_along(n))
        )
        scene.add_icosphere("/proposal/point", radius=0.025, color=colour)
        scene.add_arrows(
            "/proposal/normal",
            points=np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.1]]]),
            colors=colour,
            shaft_radius=0.004,
            head_radius=0.012,
            head_length=0.025,
        )
        verdict = _proposal_verdict(proposal, planning=self.planner is not None)
        # Below the point, top-anchored (the tool's label stands above the tool, so the
        # two stay apart once the tool is there), unless the tool's label is just below:
        # then beside or above it. The offset is in the node's frame.
        text = (
            f"proposal {proposal.id}: {proposal.wall} ({proposal.u_m:.2f}, {proposal.v_m:.2f}) "
            f"{verdict}"
        )
        avoid = [box for handle, _, box in self._wall_labels if handle.visible]
        if self._tool_box is not None:
            avoid.append(self._tool_box)
        offset, anchor = proposal_label_placement(p, text, avoid, *self._camera)
        R = _frame_z_along(n)
        scene.add_label(
            "/proposal/label",
            text,
            position=tuple(float(x) for x in R.T @ offset),
            font_screen_scale=PROPOSAL_LABEL_SCALE,
            anchor=anchor,
        )
        h["proposal"] = node


def _proposal_verdict(proposal: Proposal, *, planning: bool) -> str:
    """The proposal label's verdict: checking, reachable (with the plan's branch,
    clearance and time), or not and why (cut short: the page has the whole reason)."""
    if proposal.reachable is None:
        return "planning…" if planning else "checking…"
    if proposal.reachable:
        plan = proposal.plan
        if plan is None:
            return "reachable"
        return (
            f"reachable: {plan.goal.branch}, {100.0 * plan.min_clearance_m:.1f} cm clear, "
            f"~{plan.estimated_time_s:.1f} s"
        )
    if not planning:
        return "NOT reachable"
    # The label already names the point: the reason without its "<wall> at u=.., v=..".
    reason = re.sub(r"^\S+ at u=[-\d.]+ m, v=[-\d.]+ m(?:: | is )", "", proposal.detail)
    if len(reason) > LABEL_REASON_CHARS:
        reason = reason[: LABEL_REASON_CHARS - 1].rstrip() + "…"
    return f"NOT reachable: {reason}"


def _plan_note(snap: Snapshot) -> str:
    """The tool label's planning part: the planner at work (the arm holds), or how far
    along its plan's transit the arm is."""
    if snap.planning is not None:
        purpose = " (replan)" if snap.planning.get("purpose") == "replan" else ""
        return f"  planning{purpose}…"
    d = snap.diagnostics
    if snap.target is None or snap.target.plan is None or d is None:
        return ""
    if d.transit and d.path_progress is not None:
        return f"  path {100.0 * d.path_progress:.0f} %"
    return ""


def _same_point(proposal: Proposal, target: Target) -> bool:
    """The target is at the proposal's wall point (``GET /api/scene`` gives 0.1 mm)."""
    return bool(
        target.wall == proposal.wall
        and abs(float(target.u_m) - proposal.u_m) < 1e-3
        and abs(float(target.v_m) - proposal.v_m) < 1e-3
    )


def _capsule_name(urdf_joint: str) -> str:
    """The avoidance capsule (and simulator collision) name of the link a joint moves."""
    # Joint jN moves URDF link N; the capsules are link2..link5 and "ee" (link 6).
    digits = "".join(ch for ch in urdf_joint if ch.isdigit())
    if not digits:
        return urdf_joint
    k = int(digits)
    return "ee" if k >= 6 else f"link{k}"


def _near_links(snap: Snapshot) -> set[str]:
    """Links inside avoidance's critical distance of an obstacle (the pairs the
    repulsion acts on, named ``link/obstacle``), when the controller reports them."""
    d = snap.diagnostics
    if d is None or not d.active_pairs:
        return set()
    return {pair.split("/", 1)[0] for pair in d.active_pairs}
