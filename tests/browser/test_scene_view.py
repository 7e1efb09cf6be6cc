"""The viser 3D view in Chromium: it renders the tank and the arm, and a click on a wall
yields a proposal with a verdict, without moving the arm."""

from __future__ import annotations

import io
import time
from typing import Any

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import Frame, Page

from controller.model import ArmModel
from controller.tank import load_tank
from server.scene import (
    PROPOSAL_LABEL_SCALE,
    VIEW_SIZE_PX,
    WALL_LABEL_SCALE,
    Box,
    boxes_overlap,
    initial_camera,
    label_box,
    proposal_label_placement,
    to_px,
    tool_label_box,
    wall_label_layout,
    working_radius_m,
)
from tests.browser.conftest import Console, shot


def _proposal(console: Console) -> dict[str, Any] | None:
    scene = console.api("GET", "/api/scene").json()
    proposal: dict[str, Any] | None = scene["proposal"]
    return proposal


def _open_view(page: Page, console: Console) -> None:
    scene = console.api("GET", "/api/scene").json()
    assert scene["viser_url"] == f"{console.viser_url}/"
    page.set_viewport_size({"width": 900, "height": 600})  # software WebGL: keep it small
    page.set_default_timeout(60_000)
    page.goto(scene["viser_url"])
    page.locator("canvas").first.wait_for(state="visible", timeout=30_000)
    # The scene arrives over viser's WebSocket; software WebGL takes a moment to draw.
    time.sleep(4.0)


def test_the_3d_view_renders_the_tank_and_the_arm(page: Page, console: Console) -> None:
    _open_view(page, console)
    box = page.locator("canvas").first.bounding_box()
    assert box is not None and box["width"] > 100 and box["height"] > 100
    png = page.screenshot(clip=box)  # the canvas animates: an element shot never "settles"
    shot(page, "scene_view")
    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
    # Not blank: a rendered tank has walls, floor, rail and piping in different shades.
    assert pixels.std() > 15.0
    colours = {tuple(c) for c in (pixels[::8, ::8] // 16).reshape(-1, 3).astype(int)}
    assert len(colours) > 20
    assert page.console_errors == []  # type: ignore[attr-defined]


def test_a_click_on_a_wall_yields_a_proposal_and_moves_nothing(
    page: Page, console: Console
) -> None:
    before = _proposal(console)
    q_before = np.array(console.state()["q_rad"])
    _open_view(page, console)
    box = page.locator("canvas").first.bounding_box()
    assert box is not None
    # The initial camera looks at the inner hull over the arm: its centre is a wall point.
    page.mouse.click(box["x"] + 0.5 * box["width"], box["y"] + 0.5 * box["height"])
    t0 = time.monotonic()
    proposal = None
    while time.monotonic() - t0 < 20.0:
        proposal = _proposal(console)
        if proposal is not None and proposal != before and proposal["reachable"] is not None:
            break
        time.sleep(0.2)
    assert proposal is not None and proposal != before, "the click made no proposal"
    assert proposal["wall"] == "inner_hull"
    assert proposal["reachable"] is not None and proposal["detail"]
    state = console.state()
    assert state["setpoint"] is None  # a click never commands the arm
    assert np.abs(np.array(state["q_rad"]) - q_before).max() < 0.01
    time.sleep(0.5)
    shot(page, "scene_view_proposal")


# ------------------------------------------------------------------ issue 14, item 7
# Tried as a new operator would: the console page at 1400×900 and 1920×1080, the view
# inside it, a click as soon as the scene is drawn.

#: True once the largest canvas of the view shows a drawn scene: viser's canvas keeps its
#: drawing buffer, so it can be read back. Not blank (contrast), and dark: before its
#: WebSocket is up viser draws a white canvas with only the axes (the dark theme and the
#: tank arrive with the connection).
_DRAWN = """() => {
  const c = [...document.querySelectorAll('canvas')].sort((a, b) => b.width - a.width)[0];
  if (!c || c.width < 100) return false;
  const p = document.createElement('canvas'); p.width = 48; p.height = 32;
  const g = p.getContext('2d'); g.drawImage(c, 0, 0, 48, 32);
  const d = g.getImageData(0, 0, 48, 32).data; let s = 0, s2 = 0, n = 0;
  for (let i = 0; i < d.length; i += 4) {
    const v = d[i] + d[i + 1] + d[i + 2]; s += v; s2 += v * v; n++;
  }
  const m = s / n; return m < 300 && Math.sqrt(Math.max(0, s2 / n - m * m)) > 20;
}"""


def _console_view(page: Page, console: Console, width: int, height: int) -> tuple[Frame, Box]:
    """The console page at ``width`` × ``height`` with its 3D view drawn: the view's
    frame and its canvas's box on the page (x, y, width, height)."""
    page.set_viewport_size({"width": width, "height": height})
    page.set_default_timeout(90_000)
    page.goto(f"{console.url}/#token={console.token}")
    page.locator("#viser").wait_for(state="visible")
    page.wait_for_function(
        "port => [...document.querySelectorAll('iframe')].some(f => f.src.includes(':' + port))",
        arg=console.viser_port,
    )
    frame = next(f for f in page.frames if f"{console.viser_port}" in f.url)
    frame.wait_for_function(_DRAWN, polling=50, timeout=90_000)
    canvas = _scene_canvas(frame)
    return frame, canvas


def _scene_canvas(frame: Frame) -> Box:
    box = frame.evaluate(
        """() => { const c = [...document.querySelectorAll('canvas')]
                     .sort((a, b) => b.width - a.width)[0];
                   const r = c.getBoundingClientRect();
                   return [r.left, r.top, r.width, r.height]; }"""
    )
    frame_box = frame.frame_element().bounding_box()
    assert frame_box is not None
    return (frame_box["x"] + box[0], frame_box["y"] + box[1], box[2], box[3])


def _pixel_of(point_m: Any, canvas: Box, console_tank: Any, arm: Any) -> tuple[float, float]:
    camera, look_at = initial_camera(console_tank, arm)
    px = to_px(np.asarray(point_m), camera, look_at, (canvas[2], canvas[3]))[0]
    return canvas[0] + float(px[0]), canvas[1] + float(px[1])


def _new_proposal(console: Console, before: dict[str, Any] | None, timeout_s: float = 10.0) -> Any:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        p = _proposal(console)
        if p is not None and p != before:
            return p
        time.sleep(0.1)
    return None


@pytest.fixture(scope="module")
def model() -> tuple[Any, Any]:
    tank = load_tank()
    return tank, ArmModel.load(T_world_base=tank.T_world_base())


def test_a_quick_first_click_on_the_console_page_makes_a_proposal(
    page: Page, console: Console, model: tuple[Any, Any]
) -> None:
    """One click, the moment the scene is drawn, on the aft bulkhead near the view's top
    left: it used to land on viser's 'Software WebGL rendering detected' notice (it
    never closes by itself on a console PC without a GPU) and made no proposal."""
    tank, arm = model
    before = _proposal(console)
    _, canvas = _console_view(page, console, 1400, 900)
    wall = tank.wall("aft_bulkhead")
    x, y = _pixel_of(wall.point(0.25, 1.2), canvas, tank, arm)
    page.mouse.click(x, y)
    proposal = _new_proposal(console, before)
    shot(page, "scene_view_quick_click_1400", full_page=False)
    assert proposal is not None, "the first click made no proposal"
    assert proposal["wall"] == "aft_bulkhead"
    assert abs(proposal["u_m"] - 0.25) < 0.06 and abs(proposal["v_m"] - 1.2) < 0.06


@pytest.mark.parametrize("size", [(1400, 900), (1920, 1080)], ids=["1400", "1920"])
def test_nothing_of_viser_covers_the_scene(
    page: Page, console: Console, size: tuple[int, int]
) -> None:
    """The view's own panel is a rail beside the canvas, not a box over its top right,
    and no notice covers its top left: what is under the pointer anywhere in the
    scene's top band is the canvas. The legend is on the page, under the view."""
    frame, canvas = _console_view(page, console, *size)
    frame_box = frame.frame_element().bounding_box()
    assert frame_box is not None
    fx, fy = frame_box["x"], frame_box["y"]
    x0, y0, w, h = canvas[0] - fx, canvas[1] - fy, canvas[2], canvas[3]
    assert w > 0.85 * frame_box["width"]  # the rail takes a sliver, not the view
    points = [
        (x0 + fx_ * w, y0 + fy_ * h)
        for fx_ in np.linspace(0.03, 0.97, 12)
        for fy_ in (0.05, 0.2, 0.4)
    ]
    under = frame.evaluate(
        "pts => pts.map(([x, y]) => document.elementFromPoint(x, y)?.tagName ?? null)",
        points,
    )
    shot(page, f"scene_view_nothing_covers_{size[0]}", full_page=False)
    covered = [p for p, tag in zip(points, under, strict=True) if tag != "CANVAS"]
    assert covered == [], f"not the canvas under {covered} ({under})"
    assert frame.get_by_text("Software WebGL rendering detected").count() == 0
    legend = page.locator("#viser-legend")
    assert legend.is_visible() and "Click a wall" in legend.inner_text()
    lb = legend.bounding_box()
    assert lb is not None and lb["y"] >= frame_box["y"] + frame_box["height"] - 1  # under the view


@pytest.mark.parametrize("size", [(1400, 900), (1920, 1080)], ids=["1400", "1920"])
def test_the_labels_do_not_overlap(
    page: Page, console: Console, model: tuple[Any, Any], size: tuple[int, int]
) -> None:
    """The wall names, the tool's label and the proposal's label, placed as the view
    places them and projected through the view's camera onto the canvas the browser
    shows, do not overlap; the projection is the browser's own (a click at the pixel of
    a wall point proposes that point)."""
    tank, arm = model
    before = _proposal(console)
    _, canvas = _console_view(page, console, *size)
    camera, look_at = initial_camera(tank, arm)
    size_px = (canvas[2], canvas[3])
    # The projection is the browser's: a click at an inner hull point's pixel proposes it.
    target = tank.wall("inner_hull").point(0.55, 1.0)
    page.mouse.click(*_pixel_of(target, canvas, tank, arm))
    proposal = _new_proposal(console, before)
    assert proposal is not None and proposal["wall"] == "inner_hull"
    assert abs(proposal["u_m"] - 0.55) < 0.05 and abs(proposal["v_m"] - 1.0) < 0.05
    time.sleep(1.5)  # the verdict and the redraw
    shot(page, f"scene_view_labels_{size[0]}", full_page=False)

    walls = wall_label_layout(tank, arm)
    base = np.asarray(arm.T_world_base.translation)
    p_ee = np.asarray(console.state()["p_ee_world_m"])
    p = np.asarray(proposal["p_world_m"])
    text = (
        f"proposal {proposal['id']}: inner_hull "
        f"({proposal['u_m']:.2f}, {proposal['v_m']:.2f}) reachable"
    )

    def layout(size_px: tuple[float, float]) -> tuple[dict[str, Box], Box]:
        names = {
            name: label_box(
                to_px(at, camera, look_at, size_px)[0],
                name.replace("_", " "),
                WALL_LABEL_SCALE,
                "center-center",
            )
            for name, at in walls.items()
        }
        return names, tool_label_box(p_ee, "hold", camera, look_at, size_px)

    # Where the view puts the proposal's label (it lays out on its reference canvas)...
    names_ref, tool_ref = layout(VIEW_SIZE_PX)
    offset, anchor = proposal_label_placement(
        p, text, [*names_ref.values(), tool_ref], camera, look_at
    )
    # ...and what that gives on the canvas this browser shows.
    names, tool = layout(size_px)
    for name, at in walls.items():
        px = to_px(at, camera, look_at, size_px)[0]
        assert px[2] > 0 and 0 < px[0] < size_px[0] and 0 < px[1] < size_px[1], f"{name} off view"
        assert np.linalg.norm(at - base) > working_radius_m(arm), f"{name} in the working area"
        assert not boxes_overlap(names[name], tool), f"{name} over the tool's label"
    keys = list(names)
    for i, a in enumerate(keys):
        for b in keys[i + 1 :]:
            assert not boxes_overlap(names[a], names[b]), f"{a} over {b}"
    label = label_box(
        to_px(p + offset, camera, look_at, size_px)[0], text, PROPOSAL_LABEL_SCALE, anchor
    )
    assert not boxes_overlap(label, tool), "the proposal's label over the tool's"
    assert not any(boxes_overlap(label, b) for b in names.values()), "proposal over a name"
