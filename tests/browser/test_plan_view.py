"""The global planner on the operator page (issue 16), in a real Chromium against a real
``roboship serve`` on the simulator with the planner on (improved mode's default).

In file order, sharing one console: preview a reachable point (figures, the tool path on
the wall map, nothing moves); send it (the plan it was accepted with, the path's progress,
compliant); a point with no collision-free path and one in a manhole (the reason, nothing
moves); a mission whose second point has no path (the loop's own planning: the header's
"planning", the plan events in the timeline, the "no collision-free path" refusal). No
console errors, no request off the console's hosts.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import pytest
from playwright.sync_api import Page, expect

from tests.browser.conftest import Console, shot
from tests.browser.test_page import (
    REACHABLE,
    ensure_idle,
    ensure_running,
    open_console,
    script_errors,
    take_control,
    wait_for,
)

#: No collision-free path from the default carriage: a floor point beside the robot body,
#: reachable by inverse kinematics only with the arm through the carriage (``roboship plan
#: --wall floor --at 1.13,0.38``: "every branch collides (8 IK solutions): nearest pair
#: link2/robot_body is 9.1 cm inside in the best of them").
NO_PATH = {"wall": "floor", "u_m": 1.13, "v_m": 0.38}
#: Reachable by inverse kinematics, but every goal branch has the tool inside the
#: longitudinal pipe's margin (``roboship plan --wall inner_hull --at 0.85,1.15``), and so
#: from every carriage stop along the rail (``roboship plan --carriage auto``): a mission
#: with it is refused at once, naming the point.
NO_PLAN_IN_MISSION = {"wall": "inner_hull", "u_m": 0.85, "v_m": 1.15}
#: In the aft bulkhead's manhole (u 0.3-0.9, v 0.3-0.7): not a valid point at all (422
#: before any planning).
IN_MANHOLE = {"wall": "aft_bulkhead", "u_m": 0.6, "v_m": 0.5}

#: Records every value the header's path pill took (the loop's planning lasts well under
#: a second: a poll from the test could miss it).
RECORD_PLAN_STATES = """
window.__planStates = [];
document.addEventListener('DOMContentLoaded', () => {
  const node = document.getElementById('planning');
  if (!node) return; // another document (the 3D view's frame)
  const note = () => {
    const s = node.dataset.state;
    if (window.__planStates[window.__planStates.length - 1] !== s) window.__planStates.push(s);
  };
  new MutationObserver(note).observe(node, { attributes: true, attributeFilter: ['data-state'] });
  window.__progress = [];
  const bar = document.getElementById('plan-progress');
  const live = document.getElementById('plan-live');
  setInterval(() => {
    if (!bar.hidden && !live.hidden) window.__progress.push(bar.value);
  }, 100);
});
"""


@pytest.fixture
def watched(page: Page, console: Console) -> Iterator[Page]:
    """The page, recording its requests (all must go to the console's hosts)."""
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    page.add_init_script(RECORD_PLAN_STATES)
    yield page
    allowed = {urlsplit(console.url).netloc, urlsplit(console.viser_url).netloc}
    allowed |= {f"localhost:{urlsplit(console.viser_url).port}"}
    foreign = [
        u
        for u in requests
        if urlsplit(u).scheme in ("http", "https", "ws", "wss")
        and urlsplit(u).netloc not in allowed
    ]
    assert foreign == [], foreign


def fill_point(page: Page, point: dict[str, Any]) -> None:
    page.select_option("#sp-wall", str(point["wall"]))
    page.fill("#sp-u", str(point["u_m"]))
    page.fill("#sp-v", str(point["v_m"]))


def map_pixels(page: Page, rgb: tuple[int, int, int], tol: int = 40) -> int:
    """Pixels of the wall map near colour ``rgb`` (a drawn path)."""
    count: int = page.evaluate(
        """([r, g, b, tol]) => {
            const c = document.querySelector('#sp-map');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            const near = (i) =>
              Math.abs(d[i] - r) < tol && Math.abs(d[i + 1] - g) < tol
              && Math.abs(d[i + 2] - b) < tol;
            for (let i = 0; i < d.length; i += 4) if (near(i)) n++;
            return n;
        }""",
        [*rgb, tol],
    )
    return count


def joints(console: Console) -> np.ndarray:
    return np.array(console.state()["q_rad"], dtype=np.float64)


def still_joints(console: Console, timeout_s: float = 20.0) -> np.ndarray:
    """The joints once the arm is still (under 5 mrad in 0.5 s): after a release or a
    cleared setpoint it settles into its hold first, which is not a refused point moving."""
    box: list[np.ndarray] = [joints(console)]

    def still() -> bool:
        time.sleep(0.3)
        q = joints(console)
        moved = float(np.max(np.abs(q - box[0])))
        box[0] = q
        return moved < 0.005

    wait_for(still, timeout_s, "the arm to be still")
    return box[0]


def test_the_console_under_test_plans(console: Console) -> None:
    """The other tests need the planner on (improved mode's default)."""
    r = console.api("GET", "/api/plan?wall=inner_hull&u_m=0.9&v_m=0.75")
    assert r.status_code == 200, r.text


def test_preview_a_reachable_point_shows_the_plans_figures(watched: Page, console: Console) -> None:
    page = watched
    ensure_idle(console)
    open_console(page, console)  # the token is enough: a preview moves nothing
    q0 = still_joints(console)
    fill_point(page, REACHABLE)
    page.click("#sp-preview")
    box = page.locator("#sp-plan")
    expect(box).to_have_attribute("data-source", "preview", timeout=60_000)
    expect(box).to_be_visible()
    expect(page.locator("#sp-plan-where")).to_contain_text("inner_hull (0.90, 0.75)")
    # The same figures as the API's, in words.
    ref = console.api("GET", "/api/plan?wall=inner_hull&u_m=0.9&v_m=0.75").json()["plan"]
    expect(page.locator("#plan-branch")).to_have_text(ref["branch"])
    expect(page.locator("#plan-clearance")).to_have_text(re.compile(r"^\d+\.\d cm$"))
    expect(page.locator("#plan-time")).to_have_text(re.compile(r"^\d+\.\d s \(transit \d+\.\d s\)"))
    expect(page.locator("#plan-planner")).to_contain_text(ref["planner"])
    expect(page.locator("#sp-result")).to_have_attribute("data-kind", "ok")
    expect(page.locator("#sp-result")).to_contain_text("Nothing was sent")
    # The tool path on the wall map (the preview's cyan, dashed).
    page.wait_for_function(
        "() => document.querySelector('#sp-plan').dataset.source === 'preview'", timeout=1000
    )
    wait_for(lambda: map_pixels(page, (90, 200, 255)) > 20, 3, "the preview path on the map")
    shot(page, "plan-preview")
    # Nothing moved.
    assert console.state()["setpoint"] is None
    assert np.max(np.abs(joints(console) - q0)) < 0.02
    # Another point in the form: the figures are marked as the old point's.
    page.fill("#sp-u", "1.00")
    expect(box).to_have_attribute("data-stale", "true")
    assert script_errors(page) == []


def test_a_sent_point_follows_its_plan_to_compliant(watched: Page, console: Console) -> None:
    page = watched
    ensure_idle(console)
    open_console(page, console)
    take_control(page)
    fill_point(page, REACHABLE)
    page.click("#sp-send")
    expect(page.locator("#sp-result")).to_contain_text("Planned: branch", timeout=60_000)
    box = page.locator("#sp-plan")
    expect(box).to_have_attribute("data-source", "accepted")
    expect(page.locator("#plan-branch")).not_to_be_empty()
    expect(page.locator("#messages")).to_contain_text("accepted")
    # The path's progress: the header's pill and the bar under the setpoint.
    expect(page.locator("#plan-field")).to_be_visible(timeout=10_000)
    expect(page.locator("#plan-live")).to_be_visible()
    expect(page.locator("#planning")).to_have_attribute(
        "data-state", re.compile(r"^(transit|leg|wall)$")
    )
    shot(page, "plan-following")
    try:
        expect(page.locator("#stage")).to_have_text("compliant", timeout=90_000)
    except AssertionError:
        # A watchdog stop (software WebGL starving the real-time loop on the 2-core VM)
        # may drop the setpoint; the state is printed, and the page must get there after.
        print("approach ended short of compliant:", console.state()["loop"])
        if ensure_running(console):
            take_control(page)
        page.click("#sp-send")
        expect(page.locator("#stage")).to_have_text("compliant", timeout=90_000)
    expect(page.locator("#planning")).to_have_attribute("data-state", "wall")
    states = page.evaluate("window.__planStates")
    assert "transit" in states or "leg" in states, states
    progress = page.evaluate("window.__progress")
    assert progress and max(progress) >= 0.99, progress[-20:]
    assert any(0.0 < p < 1.0 for p in progress) or "leg" in states, progress[-20:]
    shot(page, "plan-compliant")
    page.click("#release")
    expect(page.locator("#stage")).not_to_have_text("compliant", timeout=5000)
    assert script_errors(page) == []


def test_a_point_without_a_path_is_refused_with_the_reason(watched: Page, console: Console) -> None:
    page = watched
    ensure_idle(console)
    open_console(page, console)
    take_control(page)
    q0 = still_joints(console)
    ref = console.api("GET", f"/api/plan?wall={NO_PATH['wall']}&u_m=1.13&v_m=0.38")
    assert ref.status_code == 422, ref.text
    reason = ref.json()["detail"]
    # Preview: the reason, no figures.
    fill_point(page, NO_PATH)
    page.click("#sp-preview")
    box = page.locator("#sp-plan")
    # The planner's answer: it spends a CPU budget, so on a loaded machine it comes late (the
    # page waits as long, web/js/api.js PLANNING_TIMEOUT_MS).
    expect(box).to_have_attribute("data-source", "refused", timeout=60_000)
    expect(page.locator("#sp-plan-figures")).to_be_hidden()
    expect(page.locator("#sp-plan-reason")).to_contain_text(reason[:40])
    # Send: refused with the reason, "no collision-free path", and nothing moves.
    page.click("#sp-send")
    result = page.locator("#sp-result")
    expect(result).to_have_attribute("data-refusal", "no_plan", timeout=60_000)
    expect(result).to_contain_text("no collision-free path")
    expect(result).to_contain_text("Nothing moves")
    expect(page.locator("#current-setpoint")).to_contain_text("none")
    shot(page, "plan-refused")
    page.wait_for_timeout(1500)
    assert console.state()["setpoint"] is None
    assert np.max(np.abs(joints(console) - q0)) < 0.02
    # A manhole: not a point at all; said as the server says it, before any planning.
    fill_point(page, IN_MANHOLE)
    page.click("#sp-send")
    expect(result).to_have_attribute("data-kind", "error", timeout=15_000)
    expect(result).to_contain_text(re.compile("manhole|opening", re.I))
    assert result.get_attribute("data-refusal") is None
    assert console.state()["setpoint"] is None
    assert script_errors(page) == []


def test_a_missions_points_are_planned_by_the_loop_and_shown(
    watched: Page, console: Console
) -> None:
    """A mission's points are checked for a goal branch when it is created (a point without
    one refuses the mission, naming it, and nothing moves), and planned by the loop when
    their turn comes: the header says "planning…", the timeline lists the plan events."""
    page = watched
    ensure_idle(console)
    open_console(page, console)
    q0 = still_joints(console)
    # A point with no collision-free goal branch from any carriage stop is refused with the
    # mission, naming it, before anything moves (the path itself is planned when the
    # point's turn comes; a point another stop reaches is planned there).
    points = [{**NO_PLAN_IN_MISSION, "dwell_s": 0.5}, {**REACHABLE, "dwell_s": 0.5}]
    r = console.api("POST", "/api/missions", json={"name": "x", "points": points}, lease=True)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert "point 0" in detail and "no carriage stop along the rail reaches it" in detail
    assert np.max(np.abs(joints(console) - q0)) < 0.02
    body = {"name": "plan view", "points": [{**REACHABLE, "dwell_s": 0.5}]}
    r = console.api("POST", "/api/missions", json=body, lease=True)
    assert r.status_code == 201, r.text
    mission_id = r.json()["id"]
    try:
        # Its point: planned by the loop from where the arm is, then followed.
        planned = page.locator("#timeline li.event[data-type='plan'][data-outcome='planned']")
        expect(planned.first).to_be_visible(timeout=60_000)
        expect(planned.first).to_contain_text("branch")
        asked = page.locator("#timeline li.event[data-type='plan'][data-outcome='planning']")
        expect(asked).to_have_count(1)
        states = page.evaluate("window.__planStates")
        assert "planning" in states, states
        expect(page.locator("#planning")).to_have_attribute(
            "data-state", re.compile(r"^(transit|leg|wall)$"), timeout=10_000
        )
        shot(page, "plan-mission")
        assert script_errors(page) == []
    finally:
        console.api("POST", f"/api/missions/{mission_id}/cancel", lease=True)
