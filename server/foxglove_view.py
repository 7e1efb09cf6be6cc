"""What Foxglove's 3D panel needs to show the arm moving, built from the state frames.

Recordings (:class:`server.recorder.Recorder`) and the optional live view
(:mod:`server.foxglove_live`) carry, beside ``/state``, these channels (JSON messages,
``jsonschema`` schemas; the schemas of the ``foxglove.*`` ones are Foxglove's own, vendored
unchanged in ``server/foxglove_schemas/``):

==========================  ==========================  ===================================
topic                       schema                      what
==========================  ==========================  ===================================
``/tf``                     ``foxglove.FrameTransforms``  ``world`` (the tank frame) →
                                                        ``base_link``, then one transform
                                                        per URDF joint, parent link → child
                                                        link, from the measured ``q_rad``
``/joint_states``           ``foxglove.JointStates``    J1..J6 by their URDF names:
                                                        position [rad], velocity [rad/s],
                                                        effort (total torque) [N·m]
``/scene``                  ``foxglove.SceneUpdate``    the links' visual shapes (boxes,
                                                        cylinders) frame-locked to their
                                                        link frames; the tank's walls, rail,
                                                        pipes and the carriage body
``/robot_description``      ``std_msgs/String``         the URDF text in ``data``, once per
                                                        file (Foxglove's URDF layer, source
                                                        "Topic")
==========================  ==========================  ===================================

A :class:`FoxgloveView` owns a ``pin.Data``: one thread uses one view (the recorder's
writer thread, the live view's publisher thread), never the control loop.
"""

from __future__ import annotations

import json
import logging
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.errors import InvalidTargetError
from controller.model import DEFAULT_URDF_PATH, JOINT_NAMES
from controller.tank import Tank
from server.scene import wall_pieces

TF_TOPIC = "/tf"
JOINTS_TOPIC = "/joint_states"
SCENE_TOPIC = "/scene"
ROBOT_DESCRIPTION_TOPIC = "/robot_description"
#: Frame id of the tank (world) frame in ``/tf`` and ``/scene``.
WORLD_FRAME = "world"
SCHEMA_DIR = Path(__file__).parent / "foxglove_schemas"
log = logging.getLogger(__name__)

#: ``/robot_description``: a ``std_msgs/String``-shaped message (the URDF in ``data``), as
#: ROS's ``robot_state_publisher`` publishes it on that topic.
ROBOT_DESCRIPTION_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "std_msgs/String",
    "description": "The arm's URDF (XML text) in data",
    "type": "object",
    "properties": {"data": {"type": "string", "description": "URDF XML"}},
    "required": ["data"],
}

_WALL_RGBA = (0.55, 0.6, 0.65, 0.35)
_RAIL_RGBA = (0.45, 0.45, 0.5, 1.0)
_PIPE_RGBA = (0.7, 0.45, 0.25, 1.0)
_BODY_RGBA = (0.3, 0.35, 0.45, 1.0)
#: Thickness drawn for a wall (they are planes in the model) [m].
_WALL_THICKNESS_M = 0.004
_FloatArray = npt.NDArray[np.float64]


@cache
def foxglove_schema(name: str) -> dict[str, Any]:
    """One of the vendored Foxglove JSON schemas (``FrameTransforms``, ``SceneUpdate``,
    ``JointStates``)."""
    data: dict[str, Any] = json.loads((SCHEMA_DIR / f"{name}.json").read_text())
    return data


def channel_schemas() -> tuple[tuple[str, dict[str, Any]], ...]:
    """``(topic, JSON schema)`` of every channel a :class:`FoxgloveView` fills; the schema's
    ``title`` is its MCAP schema name."""
    return (
        (TF_TOPIC, foxglove_schema("FrameTransforms")),
        (JOINTS_TOPIC, foxglove_schema("JointStates")),
        (SCENE_TOPIC, foxglove_schema("SceneUpdate")),
        (ROBOT_DESCRIPTION_TOPIC, ROBOT_DESCRIPTION_SCHEMA),
    )


@dataclass(frozen=True, kw_only=True)
class UrdfJoint:
    """A joint of the URDF: its name and the links it joins."""

    name: str
    parent_link: str
    child_link: str


def urdf_joints(urdf_path: Path) -> tuple[UrdfJoint, ...]:
    """The URDF's joints (fixed ones included), in file order."""
    root = ET.parse(urdf_path).getroot()
    out = []
    for j in root.iter("joint"):
        parent, child = j.find("parent"), j.find("child")
        if parent is None or child is None:
            continue
        out.append(
            UrdfJoint(
                name=j.get("name", ""),
                parent_link=parent.get("link", ""),
                child_link=child.get("link", ""),
            )
        )
    return tuple(out)


def stamp(t_ns: int) -> dict[str, int]:
    """A Foxglove ``time`` ({sec, nsec}) of a UNIX time [ns]."""
    t_ns = max(int(t_ns), 0)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _vec(p: npt.ArrayLike) -> dict[str, float]:
    a = np.asarray(p, dtype=np.float64)
    return {"x": float(a[0]), "y": float(a[1]), "z": float(a[2])}


def _quat(R: npt.ArrayLike) -> dict[str, float]:
    q = pin.Quaternion(np.asarray(R, dtype=np.float64))
    q.normalize()
    return {"x": float(q.x), "y": float(q.y), "z": float(q.z), "w": float(q.w)}


def _pose(T: pin.SE3) -> dict[str, Any]:
    return {"position": _vec(T.translation), "orientation": _quat(T.rotation)}


def _rgba(c: npt.ArrayLike) -> dict[str, float]:
    a = [float(x) for x in np.asarray(c, dtype=np.float64).ravel()]
    return {"r": a[0], "g": a[1], "b": a[2], "a": a[3]}


def _entity(
    t_ns: int, frame_id: str, entity_id: str, *, cubes: list[Any], cylinders: list[Any]
) -> dict[str, Any]:
    return {
        "timestamp": stamp(t_ns),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},  # until replaced
        "frame_locked": True,
        "metadata": [],
        "arrows": [],
        "cubes": cubes,
        "spheres": [],
        "cylinders": cylinders,
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    }


def _cylinder(T: pin.SE3, radius_m: float, length_m: float, rgba: Any) -> dict[str, Any]:
    """A Foxglove cylinder (its axis is the pose's z, as a URDF cylinder's)."""
    return {
        "pose": _pose(T),
        "size": {"x": 2.0 * radius_m, "y": 2.0 * radius_m, "z": length_m},
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": _rgba(rgba),
    }


def _cube(T: pin.SE3, size_m: npt.ArrayLike, rgba: Any) -> dict[str, Any]:
    return {"pose": _pose(T), "size": _vec(size_m), "color": _rgba(rgba)}


def _z_along(axis: _FloatArray) -> _FloatArray:
    """A rotation whose z column is ``axis`` (normalised)."""
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


class FoxgloveView:
    """Turns state frames (the wire's ``/state`` dicts) into Foxglove messages.

    Args:
        tank: The compartment (walls, rail, pipes, carriage: the ``world`` → ``base_link``
            transform follows the frame's ``carriage_m``).
        urdf_path: The arm's URDF (``None``: the packaged nominal arm).
        carriage_m: The mount to use while a frame carries no ``carriage_m`` [m].
    """

    def __init__(
        self, tank: Tank, urdf_path: str | Path | None = None, carriage_m: float | None = None
    ) -> None:
        self.tank = tank
        self.urdf_path = Path(urdf_path) if urdf_path is not None else DEFAULT_URDF_PATH
        self.urdf_text = self.urdf_path.read_text()
        # The URDF as written (base at the origin): the mount is the world → base_link
        # transform, so the links' transforms are the URDF's own.
        self.model = pin.buildModelFromUrdf(str(self.urdf_path))
        self.data = self.model.createData()
        self.joints = urdf_joints(self.urdf_path)
        self.base_link = self.joints[0].parent_link if self.joints else "base_link"
        self._frame_ids = {
            link: self.model.getFrameId(link, pin.BODY)
            for j in self.joints
            for link in (j.parent_link, j.child_link)
        }
        self._q_index = {name: self.model.joints[self.model.getJointId(name)].idx_q
                         for name in JOINT_NAMES}  # fmt: skip
        self._carriage_default = carriage_m
        self._T_world_base = tank.T_world_base(carriage_m)
        self._carriage_used = carriage_m

    # ------------------------------------------------------------------ per frame

    def T_world_base(self, carriage_m: Any) -> pin.SE3:
        """The mount for a frame's ``carriage_m`` (the last valid one if it is missing or
        outside the travel)."""
        if isinstance(carriage_m, int | float) and carriage_m != self._carriage_used:
            try:
                self._T_world_base = self.tank.T_world_base(float(carriage_m))
                self._carriage_used = float(carriage_m)
            except (InvalidTargetError, ValueError):
                pass  # keep the last valid mount
        return self._T_world_base

    def transforms(self, frame: dict[str, Any], t_ns: int) -> dict[str, Any] | None:
        """``foxglove.FrameTransforms`` of a state frame; ``None`` without ``q_rad`` (the
        tick's bus read failed)."""
        q = _joint_vector(frame.get("q_rad"))
        if q is None:
            return None
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        ts = stamp(t_ns)
        T_wb = self.T_world_base(frame.get("carriage_m"))
        out = [_transform(ts, WORLD_FRAME, self.base_link, T_wb)]
        oMf = self.data.oMf
        for j in self.joints:
            T = oMf[self._frame_ids[j.parent_link]].actInv(oMf[self._frame_ids[j.child_link]])
            out.append(_transform(ts, j.parent_link, j.child_link, T))
        return {"transforms": out}

    def joint_states(self, frame: dict[str, Any], t_ns: int) -> dict[str, Any] | None:
        """``foxglove.JointStates`` of a state frame; ``None`` without ``q_rad``."""
        q = _joint_vector(frame.get("q_rad"))
        if q is None:
            return None
        dq = _joint_vector(frame.get("dq_rad_s"))
        torques = frame.get("torques_nm")
        tau = _joint_vector(torques.get("total")) if isinstance(torques, dict) else None
        joints = []
        for i, name in enumerate(JOINT_NAMES):
            j: dict[str, Any] = {"name": name, "position": float(q[i])}
            if dq is not None:
                j["velocity"] = float(dq[i])
            if tau is not None:
                j["effort"] = float(tau[i])
            joints.append(j)
        return {"timestamp": stamp(t_ns), "joints": joints}

    # ------------------------------------------------------------------ once per file

    def robot_description(self) -> dict[str, Any]:
        """The ``/robot_description`` message: the URDF text."""
        return {"data": self.urdf_text}

    def scene(self, t_ns: int) -> dict[str, Any]:
        """``foxglove.SceneUpdate``: the links frame-locked to their link frames (so
        ``/tf`` moves them), the tank in ``world``, the carriage body on ``base_link``."""
        entities = [*self._link_entities(t_ns), *self._tank_entities(t_ns)]
        return {"deletions": [], "entities": entities}

    def _link_entities(self, t_ns: int) -> list[dict[str, Any]]:
        gm = pin.buildGeomFromUrdf(self.model, str(self.urdf_path), pin.GeometryType.VISUAL)
        by_link: dict[str, tuple[list[Any], list[Any]]] = {}
        for g in gm.geometryObjects:
            frame = self.model.frames[g.parentFrame]
            # The geometry's placement is in its joint's frame; the entity is in the link's.
            T_link_geom = frame.placement.actInv(g.placement)
            cubes, cylinders = by_link.setdefault(frame.name, ([], []))
            shape = g.geometry
            rgba = g.meshColor
            if hasattr(shape, "halfSide"):
                cubes.append(_cube(T_link_geom, 2.0 * np.asarray(shape.halfSide), rgba))
            elif hasattr(shape, "halfLength") and hasattr(shape, "radius"):
                cylinders.append(
                    _cylinder(T_link_geom, float(shape.radius), 2.0 * shape.halfLength, rgba)
                )
        return [
            _entity(t_ns, link, f"arm/{link}", cubes=cubes, cylinders=cylinders)
            for link, (cubes, cylinders) in by_link.items()
        ]

    def _tank_entities(self, t_ns: int) -> list[dict[str, Any]]:
        walls = []
        for wall in self.tank.walls:
            o = wall.point(0.0, 0.0)
            u_axis = wall.point(1.0, 0.0) - o
            v_axis = wall.point(0.0, 1.0) - o
            R = np.column_stack([u_axis, v_axis, np.cross(u_axis, v_axis)])
            for u0, u1, v0, v1 in wall_pieces(wall):
                centre = wall.point(0.5 * (u0 + u1), 0.5 * (v0 + v1))
                size = (u1 - u0, v1 - v0, _WALL_THICKNESS_M)
                walls.append(_cube(pin.SE3(R, centre), size, _WALL_RGBA))
        pipes = []
        for capsule in (self.tank.rail, *self.tank.pipes):
            axis = capsule.end_m - capsule.start_m
            if float(np.linalg.norm(axis)) <= 0.0:
                continue
            T = pin.SE3(_z_along(axis), 0.5 * (capsule.start_m + capsule.end_m))
            rgba = _RAIL_RGBA if capsule.name.startswith("rail") else _PIPE_RGBA
            pipes.append(_cylinder(T, capsule.radius_m, capsule.length_m, rgba))
        # The carriage body rides with the base: drawn in base_link (the same offset at
        # every stop), so the mount's transform moves it.
        body = self.tank.robot_body(self._carriage_default)
        T_base_body = self.tank.T_world_base(self._carriage_default).actInv(
            pin.SE3(np.eye(3), body.center_m)
        )
        carriage = _cube(T_base_body, 2.0 * body.half_extents_m, _BODY_RGBA)
        return [
            _entity(t_ns, WORLD_FRAME, "tank/walls", cubes=walls, cylinders=[]),
            _entity(t_ns, WORLD_FRAME, "tank/rail_and_pipes", cubes=[], cylinders=pipes),
            _entity(t_ns, self.base_link, "tank/carriage", cubes=[carriage], cylinders=[]),
        ]


class FoxgloveRecording:
    """The recorder's extras (:class:`server.recorder.RecordingExtras`): the Foxglove
    channels, the URDF, tank and hardware files as attachments, and the metadata.

    Args:
        view: Builds the messages (owned by the recorder's writer thread from now on).
        metadata: Metadata records (``roboship``: version, mode, backend...; ``gains``).
        files: ``(attachment name, media type, path)`` of the files to attach (the URDF
            is always attached); a missing file is left out.
        tf_period_s: Shortest time between two ``/tf`` and ``/joint_states`` messages, by
            the snapshots' ``t_s`` [s] (0: every snapshot).
        scene_period_s: ``/scene`` is written again this often [s of ``t_s``], so a
            player that seeks into the middle of a file finds it soon.
    """

    def __init__(
        self,
        view: FoxgloveView,
        *,
        metadata: dict[str, dict[str, str]] | None = None,
        files: tuple[tuple[str, str, Path], ...] = (),
        tf_period_s: float = 0.02,
        scene_period_s: float = 5.0,
    ) -> None:
        self.view = view
        self._metadata = metadata or {}
        self.files = files
        self.tf_period_s = float(tf_period_s)
        self.scene_period_s = float(scene_period_s)
        self._last_tf_s = -math.inf
        self._last_scene_s = -math.inf
        self._scene: dict[str, Any] | None = None

    def channels(self) -> tuple[tuple[str, dict[str, Any]], ...]:
        return channel_schemas()

    def attachments(self) -> list[tuple[str, str, bytes]]:
        out = [("robot.urdf", "application/xml", self.view.urdf_text.encode())]
        for name, media_type, path in self.files:
            try:
                out.append((name, media_type, Path(path).read_bytes()))
            except OSError as exc:
                log.warning("recording: attachment %s (%s) left out: %s", name, path, exc)
        return out

    def metadata(self) -> dict[str, dict[str, str]]:
        return self._metadata

    def opening(self, t_ns: int) -> list[tuple[str, dict[str, Any]]]:
        return [
            (ROBOT_DESCRIPTION_TOPIC, self.view.robot_description()),
            (SCENE_TOPIC, self._scene_at(t_ns)),
        ]

    def per_snapshot(self, snapshot: dict[str, Any], t_ns: int) -> list[tuple[str, dict[str, Any]]]:
        t_s = float(snapshot.get("t_s", 0.0))
        if t_s < self._last_tf_s:  # the time base restarted
            self._last_tf_s = self._last_scene_s = -math.inf
        out: list[tuple[str, dict[str, Any]]] = []
        if t_s - self._last_tf_s >= self.tf_period_s - 1e-9:
            tf = self.view.transforms(snapshot, t_ns)
            if tf is not None:
                self._last_tf_s = t_s
                out.append((TF_TOPIC, tf))
                joints = self.view.joint_states(snapshot, t_ns)
                if joints is not None:
                    out.append((JOINTS_TOPIC, joints))
        if t_s - self._last_scene_s >= self.scene_period_s:
            self._last_scene_s = t_s
            out.append((SCENE_TOPIC, self._scene_at(t_ns)))
        return out

    def _scene_at(self, t_ns: int) -> dict[str, Any]:
        if self._scene is None:
            self._scene = self.view.scene(t_ns)
        ts = stamp(t_ns)
        return {
            "deletions": [],
            "entities": [{**e, "timestamp": ts} for e in self._scene["entities"]],
        }


def _transform(ts: dict[str, int], parent: str, child: str, T: pin.SE3) -> dict[str, Any]:
    return {
        "timestamp": ts,
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": _vec(T.translation),
        "rotation": _quat(T.rotation),
    }


def _joint_vector(value: Any) -> _FloatArray | None:
    if not isinstance(value, list | tuple) or len(value) != len(JOINT_NAMES):
        return None
    try:
        a = np.array([float(x) for x in value], dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return a if bool(np.all(np.isfinite(a))) else None


def compose(transforms: list[dict[str, Any]], child: str) -> pin.SE3:
    """The placement of ``child`` in the root of a ``FrameTransforms`` list (a tree, as
    Foxglove resolves it): for tests and tools.

    Raises:
        KeyError: ``child`` is not reachable.
    """
    by_child = {t["child_frame_id"]: t for t in transforms}
    T = pin.SE3.Identity()
    seen = set()
    while child in by_child:
        if child in seen:
            raise KeyError(f"cycle at {child!r}")
        seen.add(child)
        t = by_child[child]
        r, p = t["rotation"], t["translation"]
        R = pin.Quaternion(r["w"], r["x"], r["y"], r["z"]).toRotationMatrix()
        T = pin.SE3(R, np.array([p["x"], p["y"], p["z"]])) * T
        child = t["parent_frame_id"]
    if not seen:
        raise KeyError(f"no transform to {child!r}")
    return T


__all__ = [
    "JOINTS_TOPIC",
    "ROBOT_DESCRIPTION_TOPIC",
    "SCENE_TOPIC",
    "TF_TOPIC",
    "WORLD_FRAME",
    "FoxgloveRecording",
    "FoxgloveView",
    "channel_schemas",
    "compose",
    "foxglove_schema",
]
