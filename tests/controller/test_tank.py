"""Tests for controller.tank: the default compartment, queries and model-file errors."""

from __future__ import annotations

import copy
import json
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.errors import InvalidTargetError, ModelFileError
from controller.tank import DEFAULT_TANK_PATH, Tank, load_tank
from controller.target import MAGNET_FACE_RADIUS_M, solid_wall_point

CENTRE = np.array([1.5, 0.6, 0.7])
WALL_NAMES = ["floor", "ceiling", "shell", "inner_hull", "aft_bulkhead", "fore_bulkhead"]


@pytest.fixture(scope="module")
def tank() -> Tank:
    return load_tank()


# --------------------------------------------------------------------------- default file


def test_default_file_loads(tank: Tank) -> None:
    assert load_tank(DEFAULT_TANK_PATH).walls[0].name == "floor"
    assert [w.name for w in tank.walls] == WALL_NAMES
    for name in ("aft_bulkhead", "fore_bulkhead"):
        (manhole,) = tank.wall(name).openings
        assert manhole.u_max_m - manhole.u_min_m == pytest.approx(0.6)
        assert manhole.v_max_m - manhole.v_min_m == pytest.approx(0.4)
        assert manhole.v_min_m == pytest.approx(0.3)
    assert tank.obstacle_capsules()[0].name == "rail"
    assert len(tank.obstacle_capsules()) == 5


@pytest.mark.parametrize(
    ("name", "normal"),
    [
        ("floor", [0, 0, 1]),
        ("ceiling", [0, 0, -1]),
        ("shell", [0, 1, 0]),
        ("inner_hull", [0, -1, 0]),
        ("aft_bulkhead", [1, 0, 0]),
        ("fore_bulkhead", [-1, 0, 0]),
    ],
)
def test_wall_normals_point_inward(tank: Tank, name: str, normal: list[float]) -> None:
    wall = tank.wall(name)
    np.testing.assert_allclose(wall.normal, normal, atol=1e-12)
    assert wall.to_uv(CENTRE)[2] > 0.5  # the centre is on the inner side
    # Stepping from the wall centre along the normal goes into the tank.
    p = wall.point(wall.size_u_m / 2, wall.size_v_m / 2) + 0.01 * wall.normal
    assert tank.contains(p)
    assert not tank.contains(p - 0.02 * wall.normal)


def test_unknown_wall_lists_valid_names(tank: Tank) -> None:
    with pytest.raises(InvalidTargetError) as exc:
        tank.wall("roof")
    for name in WALL_NAMES:
        assert name in exc.value.reason


# --------------------------------------------------------------------------- wall points


@pytest.mark.parametrize("name", WALL_NAMES)
@pytest.mark.parametrize("fu_fv", [(0.1, 0.1), (0.5, 0.9), (0.95, 0.05), (0.0, 0.0), (1.0, 1.0)])
def test_point_on_wall_locate_round_trip(tank: Tank, name: str, fu_fv: tuple[float, float]) -> None:
    wall = tank.wall(name)
    u, v = fu_fv[0] * wall.size_u_m, fu_fv[1] * wall.size_v_m
    p, n = tank.point_on_wall(name, u, v)
    np.testing.assert_allclose(n, wall.normal)
    found, fu, fv = tank.locate(p)
    if fu_fv in ((0.0, 0.0), (1.0, 1.0)):
        # On an edge several walls share the point; the same point must come back.
        np.testing.assert_allclose(found.point(fu, fv), p, atol=1e-12)
    else:
        assert found.name == name
        assert (fu, fv) == pytest.approx((u, v), abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(WALL_NAMES),
    st.floats(0.01, 0.99),
    st.floats(0.01, 0.99),
    st.floats(-0.004, 0.004),
)
def test_round_trip_property(name: str, fu: float, fv: float, lift: float) -> None:
    tank = load_tank()
    wall = tank.wall(name)
    u, v = fu * wall.size_u_m, fv * wall.size_v_m
    if wall.opening_at(u, v) is not None:
        with pytest.raises(InvalidTargetError):
            tank.point_on_wall(name, u, v)
        return
    p, n = tank.point_on_wall(name, u, v)
    found, fu_m, fv_m = tank.locate(p + lift * n)  # within the 5 mm tolerance
    assert found.name == name
    assert (fu_m, fv_m) == pytest.approx((u, v), abs=1e-9)


def test_point_in_manhole_rejected(tank: Tank) -> None:
    with pytest.raises(InvalidTargetError) as exc:
        tank.point_on_wall("aft_bulkhead", 0.6, 0.5)
    assert "manhole" in exc.value.reason and "aft_bulkhead" in exc.value.reason
    # The rim belongs to the wall.
    tank.point_on_wall("aft_bulkhead", 0.3, 0.5)
    with pytest.raises(InvalidTargetError, match="manhole"):
        tank.locate([3.0, 0.6, 0.5])


@given(u=st.floats(0.0, 1.2), v=st.floats(0.0, 1.4))
@settings(max_examples=200, deadline=None)
def test_the_distance_to_an_openings_rim_matches_brute_force(u: float, v: float) -> None:
    wall = load_tank().wall("aft_bulkhead")
    opening, rim_m = wall.nearest_opening(u, v)
    assert opening is not None and opening.name == "manhole"
    # Brute force: the nearest of a dense set of points on the opening's closed rectangle.
    uu, vv = np.meshgrid(
        np.linspace(opening.u_min_m, opening.u_max_m, 601),
        np.linspace(opening.v_min_m, opening.v_max_m, 401),
    )
    brute = float(np.min(np.hypot(uu - u, vv - v)))
    assert rim_m == pytest.approx(brute, abs=1.5e-3)
    if opening.contains(u, v):
        assert rim_m == 0.0


def test_a_setpoint_keeps_the_magnets_face_off_an_openings_rim(tank: Tank) -> None:
    """On solid wall but 0.4 cm from the manhole's rim: refused for a setpoint (the
    magnet's face would overhang the hole), with the distance and how far to keep; the
    point is still on the wall for everything else (picking, the 3D view)."""
    tank.point_on_wall("fore_bulkhead", 0.904, 0.473)
    with pytest.raises(InvalidTargetError) as exc:
        solid_wall_point(tank, "fore_bulkhead", 0.904, 0.473)
    assert exc.value.field == "u_m,v_m"
    assert "0.4 cm from the rim of opening 'manhole'" in exc.value.reason
    assert "at least 4.5 cm" in exc.value.reason
    p, n = solid_wall_point(tank, "fore_bulkhead", 0.9 + MAGNET_FACE_RADIUS_M + 1e-3, 0.473)
    assert n.tolist() == [-1.0, 0.0, 0.0] and p[0] == 3.0
    solid_wall_point(tank, "floor", 1.0, 0.5)  # no openings: only the wall check


@pytest.mark.parametrize(("u", "v", "field"), [(math.nan, 0.5, "u_m"), (0.5, math.inf, "v_m")])
def test_non_finite_rejected(tank: Tank, u: float, v: float, field: str) -> None:
    with pytest.raises(InvalidTargetError) as exc:
        tank.point_on_wall("floor", u, v)
    assert exc.value.field == field
    with pytest.raises(InvalidTargetError):
        tank.locate([math.nan, 0.5, 0.0])
    with pytest.raises(InvalidTargetError):
        tank.raycast(CENTRE, [math.nan, 0, 1])


def test_out_of_range_gives_valid_range(tank: Tank) -> None:
    with pytest.raises(InvalidTargetError) as exc:
        tank.point_on_wall("floor", 3.2, 0.5)
    assert exc.value.field == "u_m"
    assert "[0, 3]" in exc.value.reason and "0.2" in exc.value.reason
    with pytest.raises(InvalidTargetError) as exc:
        tank.point_on_wall("shell", 1.0, -0.1)
    assert exc.value.field == "v_m" and "[0, 1.4]" in exc.value.reason


@pytest.mark.parametrize(
    ("p", "words"),
    [
        ([-0.5, 0.6, 0.7], "outside"),
        ([1.5, 0.6, 1.5], "outside"),
        (CENTRE.tolist(), "inside the tank"),
        ([0.0, 0.6, 0.5], "manhole"),
    ],
)
def test_locate_rejects(tank: Tank, p: list[float], words: str) -> None:
    with pytest.raises(InvalidTargetError, match=words):
        tank.locate(p)


def test_contains(tank: Tank) -> None:
    assert tank.contains(CENTRE)
    assert tank.contains([0.0, 0.0, 0.0])
    assert not tank.contains([1.5, 0.6, -0.01])
    assert not tank.contains([3.01, 0.6, 0.7])


# --------------------------------------------------------------------------- raycast


@pytest.mark.parametrize(
    ("direction", "wall", "distance"),
    [
        ([1, 0, 0], "fore_bulkhead", 1.5),
        ([-1, 0, 0], "aft_bulkhead", 1.5),
        ([0, 1, 0], "inner_hull", 0.6),
        ([0, -1, 0], "shell", 0.6),
        ([0, 0, 1], "ceiling", 0.7),
        ([0, 0, -3], "floor", 0.7),  # direction need not be unit
    ],
)
def test_raycast_from_centre(
    tank: Tank, direction: list[float], wall: str, distance: float
) -> None:
    # Note: the ±x hits land on the upper rim of the manholes (v = 0.7), which is wall.
    hit = tank.raycast(CENTRE, direction)
    assert hit is not None
    assert hit.wall == wall
    assert hit.distance_m == pytest.approx(distance)
    np.testing.assert_allclose(
        hit.p_world_m,
        CENTRE + distance * np.array(direction) / np.linalg.norm(direction),
        atol=1e-12,
    )
    np.testing.assert_allclose(tank.wall(wall).point(hit.u_m, hit.v_m), hit.p_world_m, atol=1e-12)
    np.testing.assert_allclose(hit.normal, tank.wall(wall).normal)


def test_raycast_through_manhole_hits_nothing(tank: Tank) -> None:
    for target in ([0.0, 0.6, 0.5], [3.0, 0.6, 0.5]):
        assert tank.raycast(CENTRE, np.array(target) - CENTRE) is None


def test_raycast_from_outside_sees_inner_face_of_far_wall(tank: Tank) -> None:
    hit = tank.raycast([-1.0, 0.6, 1.0], [1, 0, 0])
    assert hit is not None and hit.wall == "fore_bulkhead"
    assert hit.distance_m == pytest.approx(4.0)
    assert (hit.u_m, hit.v_m) == pytest.approx((0.6, 1.0))


@pytest.mark.parametrize("direction", [[0, 0, 0], [math.nan, 0, 0], [math.inf, 0, 0]])
def test_raycast_bad_direction(tank: Tank, direction: list[float]) -> None:
    with pytest.raises(InvalidTargetError) as exc:
        tank.raycast(CENTRE, direction)
    assert exc.value.field == "direction"


# --------------------------------------------------------------------------- carriage


def test_T_world_base_default(tank: Tank) -> None:
    T = tank.T_world_base()
    rail = tank.rail
    assert T.translation[2] == pytest.approx(0.65)
    assert T.translation[2] - rail.start_m[2] == pytest.approx(0.04 + 0.16)  # above the rail
    np.testing.assert_allclose(T.translation, [0.05 + 0.9, 0.6, 0.65])
    np.testing.assert_allclose(T.rotation, np.eye(3))
    T2 = tank.T_world_base(2.0)
    np.testing.assert_allclose(T2.translation, [2.05, 0.6, 0.65])


def test_robot_body_sits_on_rail(tank: Tank) -> None:
    body = tank.robot_body(1.5)
    np.testing.assert_allclose(body.min_m, [1.55 - 0.15, 0.6 - 0.11, 0.49])
    np.testing.assert_allclose(body.max_m, [1.55 + 0.15, 0.6 + 0.11, 0.65])


@pytest.mark.parametrize("position", [0.3, 2.6, -1.0, math.nan])
def test_out_of_travel_rejected(tank: Tank, position: float) -> None:
    with pytest.raises(InvalidTargetError) as exc:
        tank.T_world_base(position)
    assert exc.value.field == "carriage_position_m"
    with pytest.raises(InvalidTargetError):
        tank.robot_body(position)


# --------------------------------------------------------------------------- bad files


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(v)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def dump_toml(doc: dict[str, Any], prefix: str = "") -> str:
    """Minimal TOML writer (enough for tank files)."""
    lines = [
        f"{k} = {_toml_value(v)}"
        for k, v in doc.items()
        if not isinstance(v, dict) and not _is_table_array(v)
    ]
    for k, v in doc.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            lines += [f"[{name}]", dump_toml(v, name)]
        elif _is_table_array(v):
            for item in v:
                lines += [f"[[{name}]]", dump_toml(item, name)]
    return "\n".join(lines) + "\n"


def _default_doc() -> dict[str, Any]:
    return tomllib.loads(DEFAULT_TANK_PATH.read_text())


def test_dump_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "tank.toml"
    path.write_text(dump_toml(_default_doc()))
    assert [w.name for w in load_tank(path).walls] == WALL_NAMES


def _set(*keys: Any, value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(doc: dict[str, Any]) -> None:
        node = doc
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value

    return edit


def _delete(*keys: Any) -> Callable[[dict[str, Any]], None]:
    def edit(doc: dict[str, Any]) -> None:
        node = doc
        for k in keys[:-1]:
            node = node[k]
        del node[keys[-1]]

    return edit


def _flip_floor(doc: dict[str, Any]) -> None:
    floor = doc["walls"][0]
    floor["u_axis"], floor["v_axis"] = floor["v_axis"], floor["u_axis"]
    floor["size_m"] = floor["size_m"][::-1]


BAD_EDITS = {
    "size_m negative": (_set("walls", 2, "size_m", value=[3.0, -1.4]), "walls[2].size_m"),
    "size_m one number": (_set("walls", 2, "size_m", value=[3.0]), "walls[2].size_m"),
    "size_m bool": (_set("walls", 2, "size_m", value=[True, 1.4]), "walls[2].size_m"),
    "u_axis non-unit": (_set("walls", 0, "u_axis", value=[2.0, 0.0, 0.0]), "walls[0].u_axis"),
    "u_axis not orthogonal": (
        _set("walls", 0, "v_axis", value=[0.6, 0.8, 0.0]),
        "walls[0].u_axis",
    ),
    "outward normal": (_flip_floor, "walls[0]"),
    "duplicate name": (_set("walls", 1, "name", value="floor"), "walls[1].name"),
    "negative radius": (_set("rail", "radius_m", value=-0.04), "rail.radius_m"),
    "zero pipe radius": (_set("pipes", 0, "radius_m", value=0.0), "pipes[0].radius_m"),
    "unknown top-level key": (_set("colour", value="red"), "colour"),
    "unknown wall key": (_set("walls", 3, "colour", value="red"), "walls[3].colour"),
    "position outside travel": (_set("carriage", "position_m", value=3.0), "carriage.position_m"),
    "travel beyond rail": (_set("carriage", "travel_m", value=[0.0, 3.5]), "carriage.travel_m"),
    "pipe end two numbers": (_set("pipes", 1, "end_m", value=[1.0, 2.0]), "pipes[1].end_m"),
    "non-finite origin": (
        _set("walls", 0, "origin_m", value=[math.nan, 0.0, 0.0]),
        "walls[0].origin_m",
    ),
    "infinite radius": (_set("rail", "radius_m", value=math.inf), "rail.radius_m"),
    "missing key": (_delete("carriage", "travel_m"), "carriage.travel_m"),
    "missing rail": (_delete("rail"), "rail"),
    "rail not along x": (_set("rail", "end_m", value=[2.95, 0.9, 0.45]), "rail.end_m"),
    "rail outside tank": (_set("rail", "start_m", value=[-0.5, 0.6, 0.45]), "rail.start_m"),
    "opening off the wall": (
        _set("walls", 4, "openings", 0, "u_m", value=[0.9, 1.5]),
        "walls[4].openings[0].u_m",
    ),
    "walls not a list": (_set("walls", value=3), "walls"),
    "wall name empty": (_set("walls", 5, "name", value=""), "walls[5].name"),
}


@pytest.mark.parametrize("case", list(BAD_EDITS))
def test_bad_file_names_field(tmp_path: Path, case: str) -> None:
    edit, field = BAD_EDITS[case]
    doc = copy.deepcopy(_default_doc())
    edit(doc)
    path = tmp_path / "bad.toml"
    path.write_text(dump_toml(doc))
    with pytest.raises(ModelFileError) as exc:
        load_tank(path)
    assert exc.value.field == field, exc.value
    assert exc.value.path == path
    assert exc.value.reason


def test_misplaced_wall_rejected(tmp_path: Path) -> None:
    doc = _default_doc()
    doc["walls"][2]["origin_m"] = [3.0, 0.1, 0.0]  # shell moved 0.1 m inward
    path = tmp_path / "bad.toml"
    path.write_text(dump_toml(doc))
    with pytest.raises(ModelFileError) as exc:
        load_tank(path)
    assert exc.value.field.startswith("walls[")
    assert "shell" in exc.value.reason


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError) as exc:
        load_tank(tmp_path / "nope.toml")
    assert exc.value.field == ""
    assert "not found" in exc.value.reason


def test_syntax_error_reports_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\n[rail\nstart_m = [0, 0, 0]\n')
    with pytest.raises(ModelFileError) as exc:
        load_tank(path)
    assert exc.value.field == ""
    assert "line 2" in exc.value.reason
