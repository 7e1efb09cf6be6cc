"""The viser 3D view in Chromium: it renders the tank and the arm, and a click on a wall
yields a proposal with a verdict, without moving the arm."""

from __future__ import annotations

import io
import time
from typing import Any

import numpy as np
from PIL import Image
from playwright.sync_api import Page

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
