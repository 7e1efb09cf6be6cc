"""The operator page in a real Chromium against a real ``roboship serve`` on the simulator.

The tests share one console (module scope) and run in file order: the ones that only
watch come first, then the ones that move the arm; each leaves the arm running and
unlatched for the next (see :func:`ensure_idle`). The simulator runs in real time, so
reaching the wall takes tens of seconds.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from typing import Any
from urllib.parse import urlsplit

import pytest
from playwright.sync_api import Page, expect

from tests.browser.conftest import ARTIFACTS, Console, shot

#: A wall point the arm reaches from the default carriage (the e2e tests use it too).
REACHABLE = {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}
#: A second one, for the mission.
REACHABLE_2 = {"wall": "inner_hull", "u_m": 1.05, "v_m": 0.6}
STAGES = {"hold", "approach", "integrate", "compliant"}
#: Buttons that command the arm (all disabled for an observer).
COMMAND_BUTTONS = (
    "#estop",
    "#stop",
    "#resume",
    "#release",
    "#sp-send",
    "#sp-clear",
    "#proposal-confirm",
    "#gains-apply",
    "#mission-send",
)
#: Of those, the ones that need the lease as well as the token.
MOTION_BUTTONS = ("#resume", "#release", "#sp-send", "#sp-clear", "#gains-apply", "#mission-send")


#: Counts the WebAudio oscillators the page starts (its alarm tones).
COUNT_TONES = """
window.__tones = 0;
const createOscillator = BaseAudioContext.prototype.createOscillator;
BaseAudioContext.prototype.createOscillator = function () {
  window.__tones += 1;
  return createOscillator.call(this);
};
"""


# --- helpers ---------------------------------------------------------------------------------


def errors_of(page: Page) -> list[str]:
    """Console errors and page errors the fixture collected."""
    errors: list[str] = page.console_errors  # type: ignore[attr-defined]
    return errors


def script_errors(page: Page) -> list[str]:
    """Errors other than the network log line Chromium prints for every 4xx response
    (the page shows those to the operator; they are expected where a test provokes one)."""
    return [e for e in errors_of(page) if "Failed to load resource" not in e]


def wait_for(condition: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """Poll ``condition`` until it returns something truthy."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        value = condition()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def ensure_running(console: Console) -> bool:
    """Leave any stop (and give shut-down servos their torque back) so the loop runs.

    On this small VM a burst of load (software WebGL, other tests) can overrun the
    real-time loop, whose watchdog then stops the arm; the tests of the page start
    from a running loop whatever happened before. True if it had to act (the test
    client then holds the lease).
    """
    state = console.state()
    if state["loop"]["state"] == "running":
        return False
    for i, servo in enumerate(state["servos"] or []):
        if servo["torque_limit"] <= 0:
            console.api("POST", f"/api/servos/{i}/recover", lease=True)
    console.api("POST", "/api/resume", lease=True).raise_for_status()
    wait_for(lambda: console.state()["loop"]["state"] == "running", 20, "the loop to resume")
    return True


def ensure_idle(console: Console) -> None:
    """Leave the arm running, unlatched and without a setpoint, whatever the last test did."""
    ensure_running(console)
    if console.state()["stage"] == "compliant":
        console.api("POST", "/api/release", lease=True).raise_for_status()
    console.api("DELETE", "/api/setpoint", lease=True).raise_for_status()
    wait_for(lambda: console.state()["setpoint"] is None, 10, "the setpoint to clear")
    # Nobody holds the lease: the page takes it without a take-over.
    console.api("DELETE", "/api/lease", lease=True)


def open_console(page: Page, console: Console, *, token: bool = True, view3d: bool = False) -> None:
    """Open the page as `roboship serve` prints it (``#token=...``), or as an observer.

    Without ``view3d`` the page's "hide 3D view" setting is on: the viser iframe renders
    WebGL in software here, which would compete with the real-time simulator for the CPU.
    """
    if not view3d:
        page.add_init_script("localStorage.setItem('roboship.viser', 'off')")
    page.goto(f"{console.url}/" + (f"#token={console.token}" if token else ""))
    expect(page.locator("#conn")).to_have_attribute("data-state", "connected", timeout=20_000)
    expect(page.locator("#sp-wall option")).not_to_have_count(0, timeout=10_000)


def take_control(page: Page) -> None:
    """Take the lease from the page, taking it over if someone else holds it."""
    page.click("#take-control")
    page.wait_for_function(
        "() => document.querySelector('#lease').dataset.mine === 'true'"
        " || !document.querySelector('#take-over').hidden",
        timeout=10_000,
    )
    if page.locator("#take-over").is_visible():
        page.click("#take-over")
    expect(page.locator("#lease")).to_have_attribute("data-mine", "true")
    expect(page.locator("#sp-send")).to_be_enabled()


def messages_text(page: Page) -> str:
    return page.locator("#messages").inner_text()


def lit_pixels(page: Page, selector: str) -> int:
    """Pixels of a canvas that are not transparent (something was drawn)."""
    count: int = page.evaluate(
        """(sel) => {
            const e = document.querySelector(sel);
            const c = e.tagName === 'CANVAS' ? e : e.querySelector('canvas');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++;
            return n;
        }""",
        selector,
    )
    return count


# --- watching ------------------------------------------------------------------------------


def test_page_loads_offline_without_console_errors(page: Page, console: Console) -> None:
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    open_console(page, console, view3d=True)
    expect(page.locator("#viser")).to_be_visible(timeout=10_000)
    expect(page.locator("#gains input[data-path]").first).to_be_attached(timeout=10_000)
    expect(page.locator("#servos tbody tr")).to_have_count(7)
    page.wait_for_timeout(2000)  # a few seconds of frames, plots and polls

    assert "token" not in page.url, "the token must be stripped from the address bar"
    assert page.evaluate("sessionStorage.getItem('roboship.token')") == console.token
    # Everything comes from this console or its 3D view: no CDN, no external font.
    allowed = {urlsplit(console.url).netloc, urlsplit(console.viser_url).netloc}
    allowed |= {f"localhost:{urlsplit(console.viser_url).port}"}
    foreign = [
        u
        for u in requests
        if urlsplit(u).scheme in ("http", "https", "ws", "wss")
        and urlsplit(u).netloc not in allowed
    ]
    assert foreign == [], foreign
    assert any(u.endswith("/static/js/main.js") for u in requests)
    assert errors_of(page) == []
    shot(page, "page-loaded")


def test_websocket_frames_update_the_header_and_plots(page: Page, console: Console) -> None:
    open_console(page, console)
    conn = page.locator("#conn")
    seq0 = int(conn.get_attribute("data-seq") or 0)
    page.wait_for_timeout(1000)
    seq1 = int(conn.get_attribute("data-seq") or 0)
    assert seq1 > seq0 + 10, "frames arrive at the WebSocket rate (30 Hz)"

    state = console.state()
    assert page.locator("#stage").inner_text() in STAGES
    expect(page.locator("#stage")).to_have_text(state["stage"])
    expect(page.locator("#loop-state")).to_have_attribute("data-state", state["loop"]["state"])
    expect(page.locator("#backend")).to_have_text("sim")
    expect(page.locator("#magnet")).to_have_attribute(
        "data-on", "true" if state["magnet_on"] else "false"
    )
    names = page.locator("#servos tbody tr td:first-child").all_inner_texts()
    assert names == [s["name"] for s in state["servos"]]
    for plot in (
        "#plot-position",
        "#plot-xyz",
        "#plot-orientation",
        "#plot-torques",
        "#plot-temps",
    ):
        assert lit_pixels(page, plot) > 1000, f"{plot} is blank"
    legend = page.locator('.legend[data-for="plot-temps"]').inner_text()
    assert "J2 master" in legend and "80 °C shutdown" in legend
    assert "2 cm margin" in page.locator('.legend[data-for="plot-position"]').inner_text()
    assert "10° margin" in page.locator('.legend[data-for="plot-orientation"]').inner_text()

    # A dropped connection shows and comes back by itself.
    page.evaluate("window.roboship.socket.ws.close()")
    expect(conn).to_have_attribute("data-state", "disconnected", timeout=2000)
    expect(conn).to_have_attribute("data-state", "connected", timeout=10_000)
    seq2 = int(conn.get_attribute("data-seq") or 0)
    page.wait_for_timeout(500)
    assert int(conn.get_attribute("data-seq") or 0) > seq2
    assert errors_of(page) == []


def test_observer_sees_everything_and_can_command_nothing(page: Page, console: Console) -> None:
    open_console(page, console, token=False)
    expect(page.locator("#observer-banner")).to_be_visible()
    expect(page.locator("#token-input")).to_be_visible()
    expect(page.locator("#take-control")).to_be_disabled()
    for sel in COMMAND_BUTTONS:
        button = page.locator(sel)
        expect(button).to_be_disabled()
        assert "log in" in (button.get_attribute("title") or "").lower(), sel
    # ...but watches: stage, servos, plots, the tank.
    assert page.locator("#stage").inner_text() in STAGES
    expect(page.locator("#servos tbody tr")).to_have_count(7)
    assert lit_pixels(page, "#plot-position") > 1000
    assert errors_of(page) == []


def test_token_without_lease_allows_stops_only(page: Page, console: Console) -> None:
    page.add_init_script("localStorage.setItem('roboship.viser', 'off')")
    page.goto(f"{console.url}/")
    page.fill("#token-input", console.token)
    page.click("#login")
    expect(page.locator("#auth-box")).to_be_visible()
    expect(page.locator("#observer-banner")).to_be_hidden()
    for sel in ("#estop", "#stop"):
        expect(page.locator(sel)).to_be_enabled()
    for sel in MOTION_BUTTONS:
        expect(page.locator(sel)).to_be_disabled()
        assert "take control" in (page.locator(sel).get_attribute("title") or "").lower(), sel
    # The token survives a reload of the tab.
    page.reload()
    expect(page.locator("#auth-box")).to_be_visible()
    expect(page.locator("#estop")).to_be_enabled()
    assert errors_of(page) == []


def test_a_wrong_token_is_refused_with_the_reason(page: Page, console: Console) -> None:
    page.add_init_script("localStorage.setItem('roboship.viser', 'off')")
    page.goto(f"{console.url}/")
    page.fill("#token-input", "not-the-token-0123456789")
    page.click("#login")
    page.click("#take-control")
    expect(page.locator("#messages")).to_contain_text("wrong token")
    expect(page.locator("#observer-banner")).to_be_visible()
    expect(page.locator("#estop")).to_be_disabled()
    assert script_errors(page) == []


# --- commanding ----------------------------------------------------------------------------


def test_bad_setpoints_show_the_server_reason_and_change_nothing(
    page: Page, console: Console
) -> None:
    ensure_idle(console)
    off_wall = {"wall": "inner_hull", "u_m": 9.0, "v_m": 0.5}
    out_of_reach = {"wall": "ceiling", "u_m": 0.1, "v_m": 2.9}
    reasons = []
    for body in (off_wall, out_of_reach):
        r = console.api("POST", "/api/setpoint", body, lease=True)
        assert r.status_code == 422, r.text
        reasons.append(r.json()["detail"])
    console.api("DELETE", "/api/lease", lease=True)

    open_console(page, console)
    take_control(page)
    before = console.state()["setpoint"]
    current = page.locator("#current-setpoint").inner_text()
    for body, reason in zip((off_wall, out_of_reach), reasons, strict=True):
        page.select_option("#sp-wall", str(body["wall"]))
        page.fill("#sp-u", str(body["u_m"]))
        page.fill("#sp-v", str(body["v_m"]))
        page.click("#sp-send")
        # The server's reason, with its field names in words ("u", not "u_m").
        words = re.sub(r"\bv_m\b", "v", re.sub(r"\bu_m\b", "u", reason))
        msg = page.locator("#messages .msg[data-kind='error']").filter(has_text=words)
        expect(msg).to_be_visible()
        assert "422" not in msg.inner_text()  # words, not status codes
        assert "u_m" not in msg.inner_text()
    page.wait_for_timeout(500)
    assert console.state()["setpoint"] == before
    expect(page.locator("#current-setpoint")).to_have_text(current)
    shot(page, "setpoint-refused")
    assert script_errors(page) == []


def test_gains_validation_errors_are_shown(page: Page, console: Console) -> None:
    before = console.api("GET", "/api/gains").json()
    open_console(page, console)
    take_control(page)
    page.click("#gains-box summary")
    page.fill('#gains input[data-path="torque_limit_nm.0"]', "99")
    page.click("#gains-apply")
    expect(page.locator("#gains-error")).to_be_visible()
    expect(page.locator("#gains-error")).to_contain_text("torque limits must be in")
    expect(page.locator("#messages")).to_contain_text("torque limit")
    assert "torque_limit_nm" not in page.locator("#messages").inner_text()
    assert console.api("GET", "/api/gains").json() == before
    assert script_errors(page) == []


def test_setpoint_from_the_page_reaches_compliant(page: Page, console: Console) -> None:
    ensure_idle(console)
    open_console(page, console)
    take_control(page)
    page.select_option("#sp-wall", str(REACHABLE["wall"]))
    expect(page.locator("#sp-extent")).to_contain_text("u 0 – 3.00 m")
    page.fill("#sp-u", str(REACHABLE["u_m"]))
    page.fill("#sp-v", str(REACHABLE["v_m"]))
    page.click("#sp-send")
    expect(page.locator("#messages")).to_contain_text("accepted")
    expect(page.locator("#current-setpoint")).to_contain_text("inner_hull (0.90, 0.75)")
    expect(page.locator("#timeline li[data-stage='approach']").first).to_be_visible(timeout=10_000)
    try:
        expect(page.locator("#stage")).to_have_text("compliant", timeout=60_000)
    except AssertionError:
        # Twice in clean-clone runs (never in place) the approach ended in "hold" beside
        # Chromium's software WebGL on the 2-core VM; the state at that moment is printed
        # for the next person, and the page must then still get the arm there.
        print("approach ended short of compliant:", console.state()["loop"])
        ensure_idle(console)
        page.wait_for_timeout(1500)  # the page sees its lease taken over
        if page.locator("#lease").get_attribute("data-mine") != "true":
            take_control(page)
        page.click("#sp-send")
        expect(page.locator("#stage")).to_have_text("compliant", timeout=60_000)
    expect(page.locator("#magnet")).to_have_attribute("data-on", "true", timeout=5000)
    state = console.state()
    assert state["stage"] == "compliant" and state["magnet_on"]
    assert state["setpoint"]["wall"] == "inner_hull"
    # The timeline gives each change with its reason, newest first.
    first = page.locator("#timeline li.transition").first
    expect(first).to_have_attribute("data-stage", "compliant")
    assert first.locator(".why").inner_text().strip()
    expect(page.locator("#stage-reason")).not_to_have_text(re.compile(r"no change yet"))
    shot(page, "compliant")

    # Release the latch from the page: the arm leaves the wall's compliant stage.
    page.click("#release")
    expect(page.locator("#stage")).not_to_have_text("compliant", timeout=5000)
    expect(page.locator("#timeline li.transition").first).to_contain_text("released")
    assert script_errors(page) == []


def test_injected_alarm_appears_and_is_acknowledged_from_the_page(
    page: Page, console: Console
) -> None:
    ensure_idle(console)
    page.add_init_script(COUNT_TONES)
    open_console(page, console)  # the token is enough to acknowledge
    page.click("#loop-stats")  # a user gesture: browsers allow audio only after one
    # J4 (bus index 4) hot but under the 80 °C shutdown: an early-warning alarm.
    r = console.inject_fault("overheat", servo=4, value=75.0)
    assert r.status_code == 202, r.text
    row = page.locator("#alarms .alarm[data-kind='overheat_warning']").first
    expect(row).to_be_visible(timeout=10_000)
    expect(row).to_have_attribute("data-severity", "warning")
    expect(row).to_have_attribute("data-acked", "false")
    expect(row).to_contain_text("J4")
    alarm_id = int(row.get_attribute("data-alarm-id") or 0)
    page.wait_for_function("() => window.__tones > 0", timeout=2000)  # it sounded
    expect(page.locator("#servos tr[data-servo='J4'] td.temp")).to_have_class(
        re.compile(r"cell-warn")
    )
    expect(page.locator("#temp-warning")).to_be_visible()
    expect(page.locator("#alarm-count")).to_have_attribute(
        "data-level", re.compile("warning|critical")
    )
    shot(page, "alarm-raised")

    row.locator(".ack").click()
    acked = page.locator(f"#alarms .alarm[data-alarm-id='{alarm_id}'][data-acked='true']")
    gone = page.locator(f"#alarms .alarm[data-alarm-id='{alarm_id}']")
    page.wait_for_function(
        "(id) => { const r = document.querySelector(`#alarms .alarm[data-alarm-id='${id}']`);"
        " return !r || r.dataset.acked === 'true'; }",
        arg=alarm_id,
        timeout=5000,
    )
    assert acked.count() == 1 or gone.count() == 0
    latched = {a["id"]: a for a in console.state()["alarms"]}
    assert alarm_id not in latched or latched[alarm_id]["acknowledged"]
    # The history lists it.
    page.click("#alarm-history-box summary")
    expect(page.locator(f"#alarm-history tr[data-alarm-id='{alarm_id}']").first).to_be_visible(
        timeout=15_000
    )
    assert script_errors(page) == []


def _finished_mission(console: Console, mission_id: str) -> dict[str, Any] | None:
    mission: dict[str, Any] = console.api("GET", f"/api/missions/{mission_id}").json()
    return mission if mission["state"] in ("done", "failed", "cancelled", "interrupted") else None


def test_mission_from_the_page_reports_per_point_results(page: Page, console: Console) -> None:
    ensure_idle(console)
    open_console(page, console)
    take_control(page)
    # A mission with a bad point is refused as a whole, naming the point.
    page.fill("#sp-u", "7.5")
    page.click("#mission-add")
    page.click("#mission-send")
    expect(page.locator("#messages .msg[data-kind='error']").first).to_contain_text("point 1")
    page.locator("#mission-points tbody tr").nth(1).locator(".mp-remove").click()

    row = page.locator("#mission-points tbody tr").first
    row.locator(".mp-wall").select_option(str(REACHABLE_2["wall"]))
    row.locator(".mp-u").fill(str(REACHABLE_2["u_m"]))
    row.locator(".mp-v").fill(str(REACHABLE_2["v_m"]))
    row.locator(".mp-dwell").fill("1")
    page.fill("#mission-name", "browser mission")
    page.click("#mission-send")
    # Created once every point is planned by carriage stop: seconds on the planner's worker.
    expect(page.locator("#messages")).to_contain_text("queued", timeout=60_000)
    listed = page.locator("#mission-list tr", has_text="browser mission").first
    expect(listed).to_be_visible(timeout=5000)
    point = page.locator("#mission-results tr[data-point='0']")
    # Its first point starts once the runner has it planned from where the arm is (parked
    # and planned again if there is no path from there): seconds, more on a loaded machine.
    expect(point).to_have_attribute("data-state", re.compile("running|reached"), timeout=60_000)
    mission_id = listed.get_attribute("data-mission-id")
    final = wait_for(lambda: _finished_mission(console, str(mission_id)), 120, "the mission")
    # The page shows the server's per-point result, whatever the sim made of it.
    result = final["results"][0]
    expect(point).to_have_attribute("data-state", result["state"], timeout=5000)
    expect(listed.locator(".mission-state")).to_have_text(final["state"], timeout=5000)
    if result["state"] == "reached":
        expect(point).to_contain_text(f"{result['residual_m'] * 1000:.1f} mm")
        expect(page.locator("#mission-results tr[data-point-detail='0']")).to_contain_text(
            "latch offset"
        )
    else:
        expect(page.locator("#mission-results tr[data-point-detail='0']")).to_contain_text(
            result["detail"]
        )
    shot(page, "mission-done")
    assert script_errors(page) == []


def test_estop_button_stops_the_arm(page: Page, console: Console) -> None:
    ensure_idle(console)
    open_console(page, console)  # token only: no lease needed to stop
    expect(page.locator("#lease")).to_have_attribute("data-mine", "false")
    page.click("#estop")
    expect(page.locator("#loop-state")).to_have_attribute(
        "data-state", re.compile(r"^estop_parking|estopped$"), timeout=2000
    )
    assert console.state()["loop"]["state"] in ("estop_parking", "estopped")
    expect(page.locator("#topbar")).to_have_attribute("data-alert", "estop")
    expect(page.locator("#alarms .alarm[data-kind='estop']").first).to_be_visible()
    shot(page, "estop")
    # Parked and torque off, then back: Resume needs the lease.
    expect(page.locator("#loop-state")).to_have_attribute("data-state", "estopped", timeout=60_000)
    take_control(page)
    page.click("#resume")
    expect(page.locator("#loop-state")).to_have_attribute("data-state", "running", timeout=10_000)
    assert script_errors(page) == []


def _scene_proposal(console: Console, after_id: int) -> dict[str, Any] | None:
    """The 3D view's proposal once it is newer than ``after_id`` and has its verdict."""
    proposal: dict[str, Any] | None = console.api("GET", "/api/scene").json()["proposal"]
    if proposal is None or proposal["id"] <= after_id or proposal["reachable"] is None:
        return None
    return proposal


def test_a_proposal_from_the_3d_view_is_confirmed_on_the_page(page: Page, console: Console) -> None:
    ensure_idle(console)
    previous = console.api("GET", "/api/scene").json()["proposal"]
    open_console(page, console)
    take_control(page)
    # Click the wall in the 3D view (its own tab, small: WebGL is rendered in software).
    viewer = page.context.new_page()
    viewer.set_viewport_size({"width": 900, "height": 600})
    viewer.goto(console.api("GET", "/api/scene").json()["viser_url"])
    canvas = viewer.locator("canvas").first
    canvas.wait_for(state="visible", timeout=30_000)
    viewer.wait_for_timeout(4000)
    box = canvas.bounding_box()
    assert box is not None
    # The initial camera looks at the inner hull over the arm (see test_scene_view.py).
    viewer.mouse.click(box["x"] + 0.5 * box["width"], box["y"] + 0.5 * box["height"])
    after = previous["id"] if previous else 0
    proposal = wait_for(lambda: _scene_proposal(console, after), 30, "a proposal with a verdict")
    viewer.close()
    if ensure_running(console):  # software WebGL may have starved the real-time loop
        expect(page.locator("#lease")).to_have_attribute("data-mine", "false")
        take_control(page)

    expect(page.locator("#proposal-wall")).to_contain_text(f"#{proposal['id']}")
    expect(page.locator("#proposal-uv")).to_contain_text(f"{proposal['u_m']:.2f}")
    assert console.state()["setpoint"] is None, "a click in the 3D view moves nothing"
    verdict = page.locator("#proposal-verdict")
    confirm = page.locator("#proposal-confirm")
    shot(page, "proposal")
    # The initial camera looks at the inner hull in front of the arm: a reachable point.
    assert proposal["reachable"] is True, proposal
    expect(verdict).to_have_attribute("data-verdict", "reachable")
    expect(confirm).to_be_enabled(timeout=5_000)  # after the 1.5 s a new proposal settles
    confirm.click()
    expect(page.locator("#messages")).to_contain_text("accepted")
    try:
        setpoint = wait_for(lambda: console.state()["setpoint"], 5, "the confirmed setpoint")
    except AssertionError:
        # Only a watchdog stop (software WebGL starving the real-time loop on this VM)
        # may have dropped it: leave the stop and confirm the same proposal again, through
        # the API (the page keeps its button disabled once a proposal was sent).
        loop = console.state()["loop"]
        assert loop["state"] == "protective_stop" and "watchdog" in loop["reason"], loop
        ensure_running(console)
        body = {k: proposal[k] for k in ("wall", "u_m", "v_m")} | {"proposal_id": proposal["id"]}
        r = console.api("POST", "/api/setpoint", json=body, lease=True)
        assert r.status_code == 202, r.text  # still the latest proposal: accepted again
        setpoint = wait_for(lambda: console.state()["setpoint"], 5, "the confirmed setpoint")
    assert setpoint["wall"] == proposal["wall"]
    assert setpoint["u_m"] == pytest.approx(proposal["u_m"], abs=1e-6)
    assert setpoint["v_m"] == pytest.approx(proposal["v_m"], abs=1e-6)
    expect(page.locator("#current-setpoint")).to_contain_text(proposal["wall"])
    assert script_errors(page) == []


@pytest.mark.parametrize(("width", "height"), [(1920, 1080), (1366, 768), (1024, 768)])
def test_layout_keeps_the_estop_in_view(
    page: Page, console: Console, width: int, height: int
) -> None:
    page.set_viewport_size({"width": width, "height": height})
    open_console(page, console, view3d=True)
    page.wait_for_timeout(1000)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    # The 3D view renders in software WebGL: on a loaded machine the page answers slowly.
    page.screenshot(path=str(ARTIFACTS / f"layout-{width}x{height}.png"), timeout=60_000)
    page.evaluate("window.scrollTo(0, document.documentElement.scrollHeight)")
    page.wait_for_timeout(300)
    for sel in ("#estop", "#stop", "#conn", "#stage"):
        box = page.locator(sel).bounding_box(timeout=60_000)
        assert box is not None, sel
        assert box["y"] >= 0 and box["y"] + box["height"] <= height, (sel, box)
        assert box["x"] >= 0 and box["x"] + box["width"] <= width, (sel, box)
    # Nothing sticks out sideways.
    assert page.evaluate("document.documentElement.scrollWidth") <= width
    assert errors_of(page) == []
