"""What operators expect from a console (issue 19), in Chromium against ``roboship serve``:
stop keys that stop the arm, joint bars that match the state, plots to read (hover,
linked cursors, pause, zoom, CSV of the last 60 s), mission progress, the light theme,
and 44 px command buttons at a tablet's 1024 x 768.

The tests share one console (module scope) and leave the arm running for the next.
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Iterator
from itertools import pairwise
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import Browser, Page, expect

from tests.browser.conftest import Console, shot
from tests.browser.test_page import (
    REACHABLE,
    REACHABLE_2,
    ensure_idle,
    open_console,
    script_errors,
    wait_for,
)

#: The buttons that command the arm or the session, measured at 1024 x 768.
TOUCH_BUTTONS = (
    "#estop",
    "#stop",
    "#resume",
    "#release",
    "#take-control",
    "#sp-send",
    "#sp-preview",
    "#sp-clear",
    "#proposal-confirm",
    "#proposal-edit",
    "#mission-add",
    "#mission-plan-stops",
    "#mission-send",
    "#alarm-ack-all",
    "#plots-pause",
    "#plots-csv",
)


def loop_state(console: Console) -> str:
    state: str = console.state()["loop"]["state"]
    return state


def back_to_running(console: Console) -> None:
    """After an e-stop: wait for the park to end, then resume (the test client's lease)."""
    wait_for(lambda: loop_state(console) != "estop_parking", 90, "the e-stop park to end")
    ensure_idle(console)


# --- 1. stop keys --------------------------------------------------------------------------------


def test_stop_buttons_show_and_declare_their_keys(page: Page, console: Console) -> None:
    open_console(page, console)
    estop, stop = page.locator("#estop"), page.locator("#stop")
    expect(estop).to_have_attribute("aria-keyshortcuts", "Escape")
    expect(stop).to_have_attribute("aria-keyshortcuts", "Space")
    expect(estop.locator("kbd")).to_have_text("Esc")
    expect(stop.locator("kbd")).to_have_text("Space")
    # Who may press them, said on the page.
    who = page.locator("#stop-who").inner_text()
    assert "anyone logged in" in who and "lease" in who and "observers cannot" in who


def test_escape_estops_the_arm_even_from_a_text_field(page: Page, console: Console) -> None:
    ensure_idle(console)
    open_console(page, console)  # the token, no lease: anyone logged in may e-stop
    expect(page.locator("#lease")).to_have_attribute("data-mine", "false")
    field = page.locator("#mission-name")
    field.click()
    field.press("End")
    field.press("Escape")
    # The field kept the focus and its text: the key went to the page's stop, not to it.
    assert page.evaluate("document.activeElement.id") == "mission-name"
    wait_for(lambda: loop_state(console) in ("estop_parking", "estopped"), 5, "the key's e-stop")
    expect(page.locator("#topbar")).to_have_attribute("data-alert", "estop", timeout=5000)
    back_to_running(console)


def test_space_stops_the_arm_but_types_in_a_text_field(page: Page, console: Console) -> None:
    ensure_idle(console)
    open_console(page, console)
    field = page.locator("#mission-name")
    field.fill("port")
    field.press("End")
    field.press("Space")
    field.type("side")
    assert field.input_value() == "port side"
    assert loop_state(console) == "running"  # a space typed in a field is not a stop
    # Outside a field (here on a focused button: it is not pressed) Space is STOP.
    page.locator("#sp-preview").focus()
    page.keyboard.press("Space")
    wait_for(lambda: loop_state(console) == "protective_stop", 5, "the key's protective stop")
    expect(page.locator("#loop-state")).to_have_attribute(
        "data-state", "protective_stop", timeout=5000
    )
    expect(page.locator("#sp-plan")).to_be_hidden()  # the focused Preview was not pressed
    ensure_idle(console)
    assert script_errors(page) == []


def test_an_observer_key_sends_nothing_and_says_why(page: Page, console: Console) -> None:
    ensure_idle(console)
    open_console(page, console, token=False)
    page.locator("body").press("Escape")
    expect(page.locator("#messages .msg[data-kind='error']").first).to_contain_text(
        "E-STOP key: nothing sent"
    )
    expect(page.locator("#messages")).to_contain_text("log in")
    assert loop_state(console) == "running"


# --- 2. joints -----------------------------------------------------------------------------------


def _bar_share(page: Page, joint: str) -> float:
    """Where the joint's marker stands on its bar, 0 (lower limit) .. 1 (upper)."""
    share: float = page.evaluate(
        """(j) => {
            const bar = document.querySelector(`.joint[data-joint="${j}"] .qbar`);
            const mark = bar.querySelector('.mark').getBoundingClientRect();
            const b = bar.getBoundingClientRect();
            return (mark.left + mark.width / 2 - b.left) / b.width;
        }""",
        joint,
    )
    return share


def test_joint_bars_match_the_state(page: Page, console: Console) -> None:
    ensure_idle(console)
    arm = console.api("GET", "/api/arm").json()
    console.api("POST", "/api/setpoint", REACHABLE, lease=True).raise_for_status()
    open_console(page, console)
    expect(page.locator(".joint")).to_have_count(6, timeout=10_000)
    # J2's two servos side by side, one cell each.
    # (Both measured at once: the panels above still change height while data comes in.)
    mb, sb = page.evaluate(
        """() => ['J2 master', 'J2 slave'].map((n) => {
            const r = document.querySelector(
                `.joint[data-joint="J2"] .servo-cell[data-servo="${n}"]`).getBoundingClientRect();
            return {x: r.x, y: r.y, width: r.width};
        })"""
    )
    assert abs(mb["y"] - sb["y"]) < 2 and sb["x"] > mb["x"] + mb["width"] - 1, (mb, sb)
    # Once the arm has settled (the joints still), the bars show the measured angles.
    wait_for(
        lambda: max(abs(v) for v in console.state()["dq_rad_s"]) < 0.01, 90, "the arm to settle"
    )
    page.wait_for_timeout(500)
    state = console.state()
    for j, q in zip(arm["joints"], state["q_rad"], strict=True):
        want = (q - j["q_min_rad"]) / (j["q_max_rad"] - j["q_min_rad"])
        got = _bar_share(page, j["name"])
        assert abs(got - want) < 0.01, (j["name"], q, got, want)
        shown = float(
            page.locator(f'.joint[data-joint="{j["name"]}"] .qbar').get_attribute("data-q-rad")
            or "nan"
        )
        assert abs(shown - q) < 0.005, (j["name"], shown, q)
        to_limit = min(q - j["q_min_rad"], j["q_max_rad"] - q)
        zone = (
            "at-limit"
            if to_limit <= arm["at_limit_rad"]
            else "near"
            if to_limit <= arm["limit_zone_rad"]
            else "free"
        )
        expect(page.locator(f'.joint[data-joint="{j["name"]}"]')).to_have_attribute(
            "data-zone", zone
        )

    # The temperatures as the state has them (they rise while the arm pushes on the wall:
    # compared with a fresh state each time, not the one read above, 25.4 then 25.6 °C).
    def temperatures_match() -> bool:
        shown = page.evaluate(
            "() => Object.fromEntries([...document.querySelectorAll('.servo-cell')]"
            ".map((c) => [c.dataset.servo, c.querySelector('.temp').textContent]))"
        )
        now = {s["name"]: f"{s['temperature_c']:.0f}°" for s in console.state()["servos"]}
        return all(shown[n] == now[n] for n in now)

    wait_for(temperatures_match, 20, "the servo cells to show the state's temperatures")

    # The load moves tick by tick (the integral works in contact): the cells show the
    # state's loads within 5 % of the maximum at some moment, all servos at once.
    def loads_match() -> bool:
        shown = page.evaluate(
            "() => Object.fromEntries([...document.querySelectorAll('.servo-cell')]"
            ".map((c) => [c.dataset.servo, +c.dataset.load]))"
        )
        now = {s["name"]: s["load"] for s in console.state()["servos"]}
        return all(abs(shown[n] - now[n]) < 0.05 for n in now)

    wait_for(loads_match, 20, "the servo cells to show the state's loads")
    # The limit zone is drawn to scale: 0.3 rad of J2's 3.49 rad range at each end.
    j2 = next(j for j in arm["joints"] if j["name"] == "J2")
    zone_w = page.evaluate(
        "() => { const b = document.querySelector('.joint[data-joint=\"J2\"] .qbar');"
        " return b.querySelector('.zone.hi').getBoundingClientRect().width"
        " / b.getBoundingClientRect().width; }"
    )
    assert abs(zone_w - arm["limit_zone_rad"] / (j2["q_max_rad"] - j2["q_min_rad"])) < 0.01
    shot(page, "joints")
    ensure_idle(console)


# --- 3. plots ------------------------------------------------------------------------------------


def _plot(page: Page, name: str, expr: str) -> Any:
    return page.evaluate(
        f"() => {{ const u = window.roboshipPlots.charts.{name}.u; return {expr}; }}"
    )


#: The test's own WebSocket beside the page's: every frame the server sent it, by wall_time.
WATCH_FRAMES = """
if (window.top === window) {
  window.__frames = new Map();
  const ws = new WebSocket(`ws://${location.host}/ws/state`);
  ws.onmessage = (e) => {
    const f = JSON.parse(e.data);
    if (f.type === 'state') window.__frames.set(f.wall_time, f);
  };
}
"""


def test_plots_read_hover_link_pause_zoom_and_export_60_s(page: Page, console: Console) -> None:
    ensure_idle(console)
    page.add_init_script(WATCH_FRAMES)
    open_console(page, console)
    # Something that moves: a setpoint (the error and the torques change).
    r = console.api("POST", "/api/setpoint", REACHABLE_2, lease=True)
    assert r.status_code == 202, r.text
    page.wait_for_function(
        "() => { const u = window.roboshipPlots.charts.xyz.u;"
        " return u.data[1].filter((v) => v !== null).length > 60; }"
    )
    # Pause: the plots freeze while frames keep coming.
    page.click("#plots-pause")
    expect(page.locator("#plots-pause")).to_have_attribute("data-paused", "true")
    n_paused = _plot(page, "xyz", "u.data[0].length")
    seq = int(page.locator("#conn").get_attribute("data-seq") or "0")
    page.wait_for_function(f"() => +document.querySelector('#conn').dataset.seq > {seq + 30}")
    page.wait_for_timeout(300)
    assert _plot(page, "xyz", "u.data[0].length") == n_paused

    # Hover: the readout shows the values of the frame under the cursor, as the server
    # sent it (the test's own WebSocket keeps every frame by its wall_time).
    box = page.locator("#plot-xyz .u-over").bounding_box()
    assert box
    y = box["y"] + box["height"] / 2
    left0 = page.evaluate(
        """() => { const u = window.roboshipPlots.charts.xyz.u, x = u.data[0];
            for (let i = Math.floor(x.length * 0.8); i > 0; i--) {
                const f = window.__frames.get(x[i]);
                if (f && f.e_p_world_m) return u.valToPos(x[i], 'x');
            }
            return null; }"""
    )
    assert left0 is not None, "no frame both in the plot and seen by the test"
    frame: dict[str, Any] | None = None
    # Points are a third of a pixel apart over 60 s; the page and this test are offered
    # the same snapshots (one broadcaster), but either may drop one on a loaded machine:
    # look around for a point both saw.
    for dx in sorted(range(-40, 41), key=abs):
        page.mouse.move(box["x"] + left0 + dx, y)
        frame = page.evaluate(
            """() => { const u = window.roboshipPlots.charts.xyz.u;
                const i = u.cursor.idx;
                const f = i === null ? null : window.__frames.get(u.data[0][i]);
                return f && f.e_p_world_m ? f : null; }"""
        )
        if frame is not None:
            break
    assert frame is not None, "the cursor found no frame the test saw"
    idx = _plot(page, "xyz", "u.cursor.idx")
    # The point under the cursor is the one nearest to its x.
    t_cursor = _plot(page, "xyz", "u.posToVal(u.cursor.left, 'x')")
    ts = _plot(page, "xyz", "u.data[0]")
    assert min(range(len(ts)), key=lambda i: abs(ts[i] - t_cursor)) == idx
    legend = page.locator('.legend[data-for="plot-xyz"]')
    expect(legend.locator(".at")).to_have_attribute("data-mode", "cursor")
    for label, e_m in zip(("x", "y", "z"), frame["e_p_world_m"], strict=True):
        shown = legend.locator(f'.item[data-series="{label}"] .val').inner_text()
        assert shown.endswith(" cm") and abs(float(shown[:-3]) - e_m * 100) < 0.006, (shown, e_m)
    temps = page.locator('.legend[data-for="plot-temps"]')
    master = temps.locator('.item[data-series="J2 master"] .val').inner_text()
    assert float(master.split()[0]) == pytest.approx(frame["servos"][1]["temperature_c"], abs=0.06)
    # Linked cursors: the other plots' cursors stand at the same time.
    for other in ("position", "orientation", "torques", "temps"):
        t_other = _plot(page, other, "u.posToVal(u.cursor.left, 'x')")
        assert abs(t_other - t_cursor) < 0.1, (other, t_other, t_cursor)
        assert _plot(page, other, "u.cursor.idx") == idx
    temps_at = page.locator('.legend[data-for="plot-temps"] .at')
    expect(temps_at).to_have_attribute("data-mode", "cursor")
    shot(page, "plots-hover", full_page=False)

    # Zoom: a drag across one plot zooms all of them to that span.
    page.mouse.move(box["x"] + box["width"] * 0.3, y)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.5, y, steps=5)
    page.mouse.up()
    expect(page.locator("#plots-zoom-reset")).to_be_visible()
    span = _plot(page, "position", "u.scales.x.max - u.scales.x.min")
    assert 5 < span < 20, span  # a fifth of the 60 s window
    assert abs(_plot(page, "temps", "u.scales.x.max - u.scales.x.min") - span) < 0.01
    page.click("#plots-zoom-reset")
    expect(page.locator("#plots-pause")).to_have_attribute("data-paused", "false")
    page.wait_for_function(f"() => window.roboshipPlots.charts.xyz.u.data[0].length > {n_paused}")
    assert abs(_plot(page, "position", "u.scales.x.max - u.scales.x.min") - 60) < 0.5

    # CSV: once more than 60 s of frames came in, the export holds exactly the last 60 s.
    page.wait_for_function(
        "() => { const x = window.roboshipPlots.charts.xyz.u.data[0];"
        " return x.length && x[x.length - 1] - x[0] > 61; }",
        timeout=90_000,
    )
    with page.expect_download() as dl:
        page.click("#plots-csv")
    text = Path(dl.value.path()).read_text(encoding="utf-8")
    rows = list(csv.DictReader(io.StringIO(text)))
    assert dl.value.suggested_filename.endswith(".csv")
    walls = [float(r["wall_time_s"]) for r in rows]
    assert walls == sorted(walls)
    assert 59.5 <= walls[-1] - walls[0] <= 60.0, walls[-1] - walls[0]
    # ... every frame the page got, with no hole (the WebSocket sends up to 30 Hz, fewer
    # when this 2-core machine is loaded: 16 Hz measured beside Chromium) ...
    assert len(rows) > 60 * 8, len(rows)
    assert max(b - a for a, b in pairwise(walls)) < 1.0
    # ... with every plotted column, units in the names, and the values the plots show.
    header = set(rows[0])
    assert {"loop_t_s", "position_error_cm", "e_x_world_cm", "orientation_error_deg"} <= header
    assert {"tau_total_J2_nm", "temperature_J2_master_c", "temperature_J2_slave_c"} <= header
    # The rows are the frames as the server sent them (those the test's socket saw too).
    seen = page.evaluate(
        "() => [...window.__frames.values()].map((f) => [f.wall_time, f.position_error_m,"
        " f.servos ? f.servos[1].temperature_c : null])"
    )
    by_wall = {f"{w:.4f}": (e, t) for w, e, t in seen}
    matched = 0
    for r in rows:
        known = by_wall.get(r["wall_time_s"])
        if known is None:
            continue
        matched += 1
        e_m, temp_c = known
        got = r["position_error_cm"]
        assert (got == "" and e_m is None) or abs(float(got) - e_m * 100) < 1e-4, (r, e_m)
        assert float(r["temperature_J2_master_c"]) == pytest.approx(temp_c, abs=1e-4)
    assert matched > 300, matched
    # The newest row is a real frame: its loop time is at most a few seconds before now.
    assert console.state()["t_s"] - float(rows[-1]["loop_t_s"]) < 5
    ensure_idle(console)
    assert script_errors(page) == []


# --- 4. mission progress ---------------------------------------------------------------------


def test_a_mission_shows_its_progress_point_stage_and_eta(page: Page, console: Console) -> None:
    ensure_idle(console)
    open_console(page, console)
    points = [{**REACHABLE_2, "dwell_s": 1.0}, {**REACHABLE, "dwell_s": 1.0}]
    r = console.api("POST", "/api/missions", {"name": "progress", "points": points}, lease=True)
    r.raise_for_status()
    mission_id = r.json()["id"]
    # Started elsewhere (here the API), the running mission is selected by itself.
    row = page.locator(f'#mission-list tr[data-mission-id="{mission_id}"]')
    expect(row).to_have_class(re.compile("selected"), timeout=10_000)
    box = page.locator("#mission-progress")
    expect(box).to_be_visible(timeout=5000)
    expect(box).to_have_attribute("data-total", "2")
    expect(box).to_have_attribute("data-state", "running", timeout=10_000)
    text = page.locator("#mission-progress-point")
    # First, maybe, the carriage goes to the mission's stop: the progress says so.
    expect(text).to_have_attribute(
        "data-phase", re.compile(r"^(park|move|send|wait|dwell|settle)$"), timeout=20_000
    )
    expect(text).to_have_attribute("data-point", re.compile(r"^[01]$"), timeout=120_000)
    # The point in flight, with its stage, and an ETA (the plan's before a point is done).
    expect(text).to_contain_text(re.compile(r"point #[12] \(inner_hull"))
    expect(page.locator("#mission-eta")).to_contain_text("ETA")
    shot(page, "mission-progress", full_page=False)
    expect(page.locator("#mission-progress")).to_have_attribute("data-done", "1", timeout=120_000)
    expect(page.locator("#mission-eta")).to_have_attribute("data-source", "pace")
    expect(page.locator("#mission-progress-bar")).to_have_js_property("value", 1)
    final = wait_for(
        lambda: (
            (m := console.api("GET", f"/api/missions/{mission_id}").json())["state"]
            in ("done", "failed", "cancelled", "interrupted")
            and m
        ),
        180,
        "the mission",
    )
    expect(box).to_have_attribute("data-state", final["state"], timeout=5000)
    done = sum(
        1 for p in final["results"] if p["state"] in ("reached", "failed", "stalled", "skipped")
    )
    expect(box).to_have_attribute("data-done", str(done))
    expect(page.locator("#mission-progress-title")).to_contain_text(f"{done} of 2")
    ensure_idle(console)
    assert script_errors(page) == []


# --- 6. daylight and tablets ---------------------------------------------------------------------


@pytest.fixture
def tablet(browser: Browser, request: pytest.FixtureRequest) -> Iterator[Page]:
    """A page at a tablet's 1024 x 768 that follows a light system setting."""
    context = browser.new_context(viewport={"width": 1024, "height": 768}, color_scheme="light")
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    pg.console_errors = errors  # type: ignore[attr-defined]
    try:
        yield pg
    finally:
        context.close()


def _colours(page: Page) -> dict[str, str]:
    colours: dict[str, str] = page.evaluate(
        """() => {
            const c = (sel, p) => getComputedStyle(document.querySelector(sel))[p];
            return {bg: c('body', 'backgroundColor'), text: c('body', 'color'),
                    panel: c('.panel', 'backgroundColor'), plotAxis:
                    getComputedStyle(document.documentElement).getPropertyValue('--plot-axis').trim()};
        }"""
    )
    return colours


def test_light_theme_follows_the_system_switches_and_is_kept(
    tablet: Page, console: Console
) -> None:
    page = tablet
    open_console(page, console)
    html = page.locator("html")
    expect(html).to_have_attribute("data-theme", "light")  # the system setting (light)
    light = _colours(page)
    assert light["bg"] == "rgb(255, 255, 255)" and light["text"] == "rgb(11, 15, 20)"
    shot(page, "theme-light-1024", full_page=False)
    # auto -> light -> dark: the colours change, and the plots are redrawn with the axes'.
    page.click("#theme-toggle")
    expect(html).to_have_attribute("data-theme-choice", "light")
    page.click("#theme-toggle")
    expect(html).to_have_attribute("data-theme", "dark")
    dark = _colours(page)
    assert dark["bg"] == "rgb(13, 18, 23)" and dark["bg"] != light["bg"]
    assert dark["panel"] != light["panel"] and dark["plotAxis"] != light["plotAxis"]
    shot(page, "theme-dark-1024", full_page=False)
    # Kept in this browser: a reload is still dark though the system says light.
    page.reload()
    expect(html).to_have_attribute("data-theme", "dark")
    expect(html).to_have_attribute("data-theme-choice", "dark")
    page.click("#theme-toggle")  # back to auto: the system's light again
    expect(html).to_have_attribute("data-theme", "light")
    expect(page.locator("#theme-toggle")).to_have_text("theme: auto (light)")


def test_a_tablet_gets_44_px_command_buttons_and_no_sideways_scroll(
    tablet: Page, console: Console
) -> None:
    page = tablet
    page.add_init_script("localStorage.setItem('roboship.viser', 'off')")
    page.goto(f"{console.url}/#token={console.token}")
    expect(page.locator("#conn")).to_have_attribute("data-state", "connected", timeout=20_000)
    expect(page.locator(".joint")).to_have_count(6, timeout=10_000)
    small = []
    for sel in TOUCH_BUTTONS:
        b = page.locator(sel)
        b.scroll_into_view_if_needed()
        bb = b.bounding_box()
        assert bb, f"{sel} is not laid out"
        if bb["width"] < 44 or bb["height"] < 44:
            small.append((sel, round(bb["width"]), round(bb["height"])))
    assert not small, f"command buttons under 44 x 44 px at 1024 x 768: {small}"
    # Every other command button the page made (data-needs: stop, recover, ack...) too.
    others = page.evaluate(
        """() => [...document.querySelectorAll('button[data-needs]')]
            .filter((b) => b.offsetParent !== null)
            .map((b) => [b.id || b.textContent.trim(), b.getBoundingClientRect().width,
                         b.getBoundingClientRect().height])
            .filter(([, w, h]) => w < 44 || h < 44)"""
    )
    assert others == []
    page.evaluate("window.scrollTo(0, 0)")
    assert page.evaluate("document.documentElement.scrollWidth") <= 1024
    # The header leaves the screen to the panels, and the stops are in it, whole.
    header = page.locator("#topbar").bounding_box()
    assert header and header["height"] < 200, header
    for sel in ("#estop", "#stop"):
        bb = page.locator(sel).bounding_box()
        assert (
            bb
            and bb["x"] >= 0
            and bb["x"] + bb["width"] <= 1024
            and bb["y"] + bb["height"] <= header["height"]
        )
    shot(page, "tablet-1024", full_page=False)
    assert page.console_errors == []  # type: ignore[attr-defined]


# --- 2 again: a servo that shut down (last: it leaves the arm where it sagged) ---------------


def test_a_shut_down_servo_shows_in_its_joint_cell(page: Page, console: Console) -> None:
    """Last in the file: J2 limp, the arm sags (into the robot body at times), and the
    poses the other tests start from would be the sagged one."""
    ensure_idle(console)
    open_console(page, console)
    expect(page.locator(".joint")).to_have_count(6, timeout=10_000)
    console.inject_fault("overload", servo=2).raise_for_status()  # J2 slave
    wait_for(lambda: console.state()["servos"][2]["torque_limit"] <= 0, 10, "the shutdown")
    cell = page.locator('.servo-cell[data-servo="J2 slave"]')
    expect(cell).to_have_attribute("data-state", "shutdown", timeout=5000)
    expect(cell.locator(".tl-state")).to_have_text("shut down (limit 0)")
    expect(page.locator('.servo-cell[data-servo="J2 master"]')).not_to_have_attribute(
        "data-state", "shutdown"
    )
    shot(page, "joints-shutdown")
    ensure_idle(console)  # recovers the servo and resumes
    expect(cell).not_to_have_attribute("data-state", "shutdown", timeout=10_000)
