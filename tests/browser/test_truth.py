"""Issue 14 in a real Chromium: the page keeps control on a busy machine, keeps alarms in
view, and never contradicts itself.

Two kinds of tests. Against the real console (its own ``roboship serve`` for this
module): the lease with the page's main thread blocked, alarms, servo recovery, the
e-stop park, setpoint refusals. With the state WebSocket replaced by frames the test
writes (Playwright's WebSocket routing; REST still goes to the real console): the
states that produced each contradiction the issue lists and that the simulator cannot
be made to produce on demand (a blocked park, a stall, a mission's release), each taken
from a real frame with only the keys of that state changed.
"""

from __future__ import annotations

import copy
import json
import re
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from playwright.sync_api import Page, WebSocketRoute, expect

from tests.browser.conftest import TOKEN, Console, shot
from tests.browser.test_page import (
    REACHABLE,
    ensure_idle,
    ensure_running,
    open_console,
    script_errors,
    take_control,
    wait_for,
)

CLOCK = re.compile(r"\b\d\d:\d\d:\d\d\b")
BLOCK_4S = "() => { const t = Date.now(); while (Date.now() - t < 4000) {} }"
RESUMED = "resumed: holding the measured pose; send a setpoint to move"
IS_ON_TOP = """b => { const r = b.getBoundingClientRect();
  const e = document.elementFromPoint(r.x + r.width / 2, r.y + r.height / 2);
  return e === b || b.contains(e); }"""
J2_SLAVE = 2


# --- helpers ---------------------------------------------------------------------------------


def lease_id(page: Page) -> str | None:
    value: str | None = page.evaluate("() => window.roboship.session.leaseId")
    return value


def page_holder(page: Page) -> str:
    text = page.locator("#lease").inner_text()
    m = re.search(r"\((operator \(page \w+\))\)", text)
    assert m, text
    return m.group(1)


def reset_servos(console: Console) -> None:
    """Cool every servo the tests heated and recover any that is shut down, until nothing
    blocks resume (the next test starts from a running loop)."""
    for i in range(7):
        console.inject_fault("overheat", servo=i, value=30.0)

    def clear() -> bool:
        state = console.state()
        down = [i for i, s in enumerate(state["servos"] or []) if s["torque_limit"] <= 0]
        for i in down:
            console.api("POST", f"/api/servos/{i}/recover", lease=True)
        return not down and not state.get("resume_blockers")

    wait_for(clear, 20, "the servos to be cool and recovered")


def ack_all(console: Console) -> None:
    console.api("POST", "/api/alarms/ack")


class FakeState:
    """The page's /ws/state served by the test: frames are real ones with keys changed."""

    def __init__(self, page: Page, base: dict[str, Any]) -> None:
        self.page = page
        self.base = base
        self.seq = int(base["seq"]) + 1000
        self.ws: WebSocketRoute | None = None
        page.route_web_socket(re.compile(r".*/ws/state(\?.*)?$"), self._accept)

    def _accept(self, ws: WebSocketRoute) -> None:
        self.ws = ws  # never connected to the server: only our frames reach the page

    def frame(self, **changes: Any) -> dict[str, Any]:
        f = copy.deepcopy(self.base)
        for key, value in changes.items():
            if key == "loop":
                f["loop"] = {**f["loop"], **value}
            else:
                f[key] = value
        return f

    def show(self, frame: dict[str, Any], seconds: float = 0.8) -> None:
        """Send ``frame`` at 20 Hz for ``seconds`` (advancing seq and the clocks)."""
        t_end = time.monotonic() + seconds
        wait_for(lambda: self.ws is not None, 10, "the page's WebSocket")
        assert self.ws is not None
        while True:
            self.seq += 1
            f = {**frame, "seq": self.seq, "t_s": frame["t_s"], "wall_time": time.time()}
            f["t_s"] = frame["t_s"] + (f["wall_time"] - self.base["wall_time"])
            self.ws.send(json.dumps(f))
            if time.monotonic() > t_end:
                break
            self.page.wait_for_timeout(50)


@pytest.fixture
def fake(page: Page, console: Console) -> Iterator[FakeState]:
    ensure_running(console)
    base = console.state()
    fs = FakeState(page, base)
    open_console(page, console)
    fs.show(fs.frame(), 0.5)
    yield fs


# --- 1. the lease ----------------------------------------------------------------------------


def test_lease_survives_a_blocked_main_thread(page: Page, console: Console) -> None:
    ensure_idle(console)
    page.set_viewport_size({"width": 1400, "height": 900})
    open_console(page, console)
    take_control(page)
    page.wait_for_function("() => window.roboship.lease.beats >= 2", timeout=10_000)
    ttl = console.api("GET", "/api/lease").json()["expires_in_s"]
    holder = page_holder(page)

    # The server's view while the page's main thread is blocked for 4 s: polled from here.
    seen: list[float] = []
    page.evaluate("() => { window.__beatsBefore = window.roboship.lease.beats; }")
    page.evaluate(f"() => setTimeout({BLOCK_4S}, 0)")  # returns at once; blocks right after
    t0 = time.monotonic()
    while time.monotonic() - t0 < 4.5:
        info = httpx.get(f"{console.url}/api/lease", timeout=2).json()
        assert info["fresh"] and info["holder"] == holder, info
        seen.append(info["expires_in_s"])
        time.sleep(0.2)
    page.wait_for_timeout(500)

    stats = page.evaluate("() => window.roboship.lease")
    print(f"heartbeat gaps [ms] {stats['gaps'][-8:]}; server expires_in_s min {min(seen)} of {ttl}")
    assert stats["worker"] is True
    assert stats["losses"] == [], stats["losses"]
    # Heartbeats went on during the block (a main-thread timer would leave a 4 s gap)...
    assert stats["maxGapMs"] < 2500, stats["gaps"]
    assert page.evaluate("() => window.roboship.lease.beats - window.__beatsBefore") >= 3
    # ...so the server never saw the lease near expiry.
    assert min(seen) > ttl - 2.5, seen
    expect(page.locator("#lease")).to_have_attribute("data-mine", "true")
    expect(page.locator("#lease-alert")).to_be_hidden()
    # And the page still commands the arm with it.
    page.click("#sp-clear")
    expect(page.locator("#sp-result")).to_contain_text("Setpoint cleared")
    assert script_errors(page) == []


def test_a_lost_lease_is_said_loudly_and_taken_back_when_nobody_holds_it(
    page: Page, console: Console
) -> None:
    ensure_idle(console)
    open_console(page, console)
    take_control(page)
    old = lease_id(page)
    assert old
    # The lease dies on the server (as an expiry would): nobody else takes it.
    r = httpx.request(
        "DELETE",
        f"{console.url}/api/lease",
        headers={"Authorization": f"Bearer {TOKEN}", "X-Lease": old},
    )
    assert r.status_code == 200, r.text
    alert = page.locator("#lease-alert")
    expect(alert).to_be_visible(timeout=5000)
    expect(alert).to_contain_text("Control was lost")
    expect(alert).to_contain_text("taken back automatically")
    assert CLOCK.search(alert.inner_text())
    expect(page.locator("#lease")).to_have_attribute("data-mine", "true")
    new = lease_id(page)
    assert new and new != old
    info = console.api("GET", "/api/lease").json()
    assert info["fresh"] and info["holder"] == page_holder(page)
    shot(page, "lease-retaken")
    assert script_errors(page) == []


def test_a_lease_taken_over_is_said_and_not_fought_for(page: Page, console: Console) -> None:
    ensure_idle(console)
    open_console(page, console)
    take_control(page)
    r = console.api("POST", "/api/lease/take", {"holder": "planner"})
    assert r.status_code == 201
    alert = page.locator("#lease-alert")
    expect(alert).to_be_visible(timeout=5000)
    expect(alert).to_contain_text("CONTROL LOST")
    expect(alert).to_contain_text("planner")
    expect(alert).to_have_attribute("data-tone", "error")
    expect(page.locator("#lease")).to_have_attribute("data-mine", "false")
    expect(page.locator("#take-over")).to_be_visible()
    page.wait_for_timeout(2500)  # it must not take it back by itself
    assert console.api("GET", "/api/lease").json()["holder"] == "planner"
    expect(page.locator("#sp-send")).to_be_disabled()
    console.api("DELETE", "/api/lease", lease=True)
    assert script_errors(page) == []


# --- 2. alarms -------------------------------------------------------------------------------


def test_alarms_are_in_the_header_at_1400_and_ack_all_acknowledges_them(
    page: Page, console: Console
) -> None:
    ensure_idle(console)
    ack_all(console)
    page.set_viewport_size({"width": 1400, "height": 900})
    open_console(page, console)
    r = console.inject_fault("overload", servo=J2_SLAVE)
    assert r.status_code == 202, r.text
    wait_for(lambda: console.state()["loop"]["state"] == "protective_stop", 10, "the stop")
    state = console.state()
    alarms = state["alarms"]
    critical = max((a for a in alarms if a["severity"] == "critical"), key=lambda a: a["id"])
    head = page.locator("#header-alarms")
    expect(head).to_have_attribute("data-level", "critical", timeout=5000)
    expect(page.locator("#header-alarm-newest")).to_contain_text(critical["kind"].replace("_", " "))
    expect(page.locator("#header-alarm-newest")).to_contain_text(critical["source"])
    expect(page.locator("#header-alarm-count")).to_contain_text(str(len(alarms)))
    box = head.bounding_box()
    assert box is not None and box["y"] + box["height"] <= 900 and box["x"] + box["width"] <= 1400
    # One time format: the alarm's raise time and the messages' time are both HH:MM:SS.
    assert CLOCK.search(page.locator("#header-alarm-newest").inner_text())
    assert CLOCK.search(page.locator("#alarms .alarm .raised").first.inner_text())
    assert " s" not in page.locator("#alarms .alarm .raised").first.inner_text()
    shot(page, "alarms-header-1400", full_page=False)

    take_control(page)
    expect(page.locator("#alarm-ack-all")).to_be_enabled()
    page.click("#alarm-ack-all")
    wait_for(
        lambda: all(a["acknowledged"] for a in console.state()["alarms"]), 5, "every alarm acked"
    )
    expect(page.locator("#alarms .alarm[data-acked='false']")).to_have_count(0, timeout=5000)
    expect(page.locator("#messages")).to_contain_text("Acknowledged")
    assert CLOCK.search(page.locator("#messages .msg .time").first.inner_text())
    reset_servos(console)
    assert script_errors(page) == []


def test_ack_buttons_do_not_move_under_the_pointer(page: Page, console: Console) -> None:
    ensure_idle(console)
    ack_all(console)
    open_console(page, console)
    console.inject_fault("overheat", servo=4, value=75.0)  # J4 early warning
    first = page.locator("#alarms .alarm[data-kind='overheat_warning']").first
    expect(first).to_be_visible(timeout=10_000)
    ack = first.locator(".ack")
    before = ack.bounding_box()
    assert before is not None
    rows = page.locator("#alarms .alarm")
    n0 = rows.count()
    page.mouse.move(before["x"] + 5, before["y"] + 5)  # the operator is about to click it
    console.inject_fault("overheat", servo=5, value=75.0)  # J5: a newer alarm arrives
    expect(page.locator("#alarms-pending")).to_be_visible(timeout=10_000)
    expect(page.locator("#alarms-pending")).to_contain_text("new alarm")
    after = ack.bounding_box()
    assert after == before, (before, after)
    assert rows.count() == n0
    page.mouse.move(5, 880)  # away: now the list takes the new one
    expect(rows).not_to_have_count(n0, timeout=5000)
    expect(page.locator("#alarms .alarm[data-kind='overheat_warning']")).to_have_count(2)
    expect(page.locator("#alarms-pending")).to_be_hidden()
    # Newest first, by raise order.
    ids = [
        int(x)
        for x in page.locator("#alarms .alarm").evaluate_all(
            "rows => rows.map(r => r.dataset.alarmId)"
        )
    ]
    assert ids == sorted(ids, reverse=True)
    reset_servos(console)
    ack_all(console)
    assert script_errors(page) == []


def test_loop_panel_does_not_say_no_collisions_beside_a_collision_alarm(
    page: Page, fake: FakeState
) -> None:
    base = fake.base
    alarm = {
        "id": 90,
        "kind": "collision",
        "source": "link3/rail",
        "message": "link3 hit rail (12 mm deep)",
        "severity": "critical",
        "active": False,
        "acknowledged": False,
        "raised_at_s": base["t_s"] - 30,
        "cleared_at_s": base["t_s"] - 29,
        "count": 1,
    }
    fake.show(fake.frame(alarms=[alarm], collisions=[]))
    expect(page.locator("#alarms .alarm[data-kind='collision']")).to_be_visible()
    panel = page.locator("#loop-stats").inner_text()
    assert "collisions" not in panel.lower() or "none" not in panel.lower(), panel
    assert "colliding now" in panel
    expect(page.locator("#loop-collisions")).to_contain_text("see the alarms")
    fake.show(
        fake.frame(
            alarms=[alarm], collisions=[{"link": "link3", "obstacle": "rail", "depth_m": 0.012}]
        )
    )
    expect(page.locator("#loop-collisions")).to_contain_text("link3/rail 12 mm")


# --- 3. one fact, one text: the contradictions of the issue --------------------------------


def test_estop_holding_with_torque_on_is_not_called_torque_off(page: Page, fake: FakeState) -> None:
    reason = (
        "emergency stop: the park did not arrive (J3 40° short, blocked?); holding here with "
        "torque on, since a brakeless arm would fall; clear the obstruction, then resume"
    )
    fake.show(fake.frame(loop={"state": "estopped", "reason": reason}, torque_on=True, park=None))
    pill = page.locator("#loop-state")
    expect(pill).to_have_attribute("data-state", "estopped")
    expect(pill).to_have_attribute("data-torque", "true")
    assert "torque off" not in pill.inner_text()
    expect(pill).to_contain_text("torque on")
    expect(page.locator("#stop-banner")).to_contain_text("torque on")
    assert "torque off" not in page.locator("#topbar").inner_text()
    shot(page, "estop-holding", full_page=False)
    # The same state after a park that arrived: torque off, said once and the same way.
    fake.show(
        fake.frame(
            loop={"state": "estopped", "reason": "parked and torque off (emergency stop)"},
            torque_on=False,
        )
    )
    expect(pill).to_have_text("E-STOPPED (torque off)")
    expect(page.locator("#stop-facts")).to_contain_text("torque off")
    assert "torque on" not in page.locator("#stop-facts").inner_text()


def test_after_resume_the_stage_line_does_not_say_magnet_on_with_the_magnet_off(
    page: Page, fake: FakeState
) -> None:
    t = fake.base["t_s"]
    latched = {
        "stage": "compliant",
        "t_s": t - 20,
        "reason": "within margin: 0.4 cm ≤ 2 cm, 1.0° ≤ 10°; integral frozen, springs softened, "
        "magnet on",
    }
    # Resumed into hold, the magnet off; the last transition is still the latch.
    fake.show(
        fake.frame(
            stage="hold",
            magnet_on=False,
            setpoint=None,
            transitions=[*fake.base["transitions"], latched],
            loop={"state": "running", "reason": RESUMED},
        )
    )
    expect(page.locator("#magnet")).to_have_attribute("data-on", "false")
    line = page.locator("#stage-reason")
    expect(line).to_contain_text("hold")
    assert "magnet on" not in line.inner_text(), line.inner_text()
    assert "magnet on" not in page.locator("#loop-reason").inner_text()


def test_running_latched_is_not_called_resumed(page: Page, fake: FakeState) -> None:
    t = fake.base["t_s"]
    sp = {
        "id": "sp-9",
        "wall": "inner_hull",
        "u_m": 0.9,
        "v_m": 0.75,
        "p_world_m": [0, 0, 0],
        "normal_world": [0, -1, 0],
        "p_desired_world_m": [0, 0, 0],
    }
    latched = {"stage": "compliant", "t_s": t - 60, "reason": "within margin: …; magnet on"}
    fake.show(
        fake.frame(
            stage="compliant",
            magnet_on=True,
            setpoint=sp,
            transitions=[latched],
            loop={"state": "running", "reason": RESUMED},
        )
    )
    activity = page.locator("#loop-reason")
    expect(activity).to_contain_text("latched on inner_hull")
    assert "resumed" not in page.locator("#topbar").inner_text()
    assert "holding the measured pose" not in page.locator("#topbar").inner_text()


def test_within_the_margin_in_integrate_is_said_not_outside(page: Page, fake: FakeState) -> None:
    t = fake.base["t_s"]
    sp = {
        "id": "sp-3",
        "wall": "inner_hull",
        "u_m": 1.05,
        "v_m": 0.6,
        "p_world_m": [0, 0, 0],
        "normal_world": [0, -1, 0],
        "p_desired_world_m": [0, 0, 0],
    }
    integ = {
        "stage": "integrate",
        "t_s": t - 400,
        "reason": "steady for 0.50 s at 0.1 cm, 2.8° outside the margin: integral action on",
    }
    fake.show(
        fake.frame(
            stage="integrate",
            setpoint=sp,
            transitions=[integ],
            position_error_m=0.001,
            orientation_error_rad=0.049,
            within_margin=True,
        )
    )
    line = page.locator("#stage-reason").inner_text()
    # The old reason is history with its time; the live fact is stated beside it.
    assert CLOCK.search(line), line
    assert "within the margin now" in line, line
    expect(page.locator("#err-readout")).to_contain_text("✓")


def test_the_timeline_names_who_released_the_latch(page: Page, fake: FakeState) -> None:
    t = fake.base["t_s"]
    trs = [
        {"stage": "compliant", "t_s": t - 30, "reason": "within margin: …; magnet on"},
        {"stage": "approach", "t_s": t - 10, "reason": "mission released the latch"},
    ]
    fake.show(fake.frame(stage="approach", transitions=trs, magnet_on=False))
    first = page.locator("#timeline li.transition").first
    expect(first).to_contain_text("mission released the latch")
    assert "operator" not in page.locator("#timeline").inner_text()
    assert CLOCK.search(first.locator(".t").inner_text())


def test_a_stall_is_shown_on_the_timeline_and_the_stage_line(page: Page, fake: FakeState) -> None:
    t = fake.base["t_s"]
    stalled = {
        "setpoint_id": "sp-4",
        "t_s": t - 5,
        "cause": "blocked by the rail",
        "detail": "link 3 against the rail, 6.1 cm short",
    }
    trs = [{"stage": "stalled", "t_s": t - 5, "reason": "gave up on sp-4: blocked by the rail"}]
    fake.show(
        fake.frame(
            stage="stalled",
            stalled=stalled,
            transitions=trs,
            setpoint=None,
            position_error_m=0.015,  # to the pose held since the verdict
            within_margin=True,
        )
    )
    expect(page.locator("#stage")).to_have_text("stalled")
    # The readout is the error to the hold, not a margin tick beside "6.1 cm short".
    expect(page.locator("#err-readout")).to_contain_text("(hold)")
    expect(page.locator("#err-readout")).not_to_contain_text("✓")
    expect(page.locator("#stage-reason")).to_contain_text("blocked by the rail")
    expect(page.locator("#stage-reason")).to_contain_text("6.1 cm short")
    expect(page.locator("#timeline li.transition[data-stage='stalled']")).to_be_visible()
    expect(page.locator("#stop-banner")).to_contain_text("SETPOINT GIVEN UP")


def test_a_point_reached_over_the_margin_is_flagged(page: Page, console: Console) -> None:
    mission = {
        "id": "m-fake",
        "name": "fake mission",
        "state": "done",
        "current_index": 0,
        "created_at": "2025-01-01T00:00:00Z",
        "points": [{"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75, "dwell_s": 1.0}],
        "results": [
            {"state": "reached", "residual_m": 0.023, "time_to_margin_s": 4.0, "alarms": []}
        ],
    }
    page.route(
        re.compile(r".*/api/missions$"),
        lambda route: route.fulfill(json=[mission]),
    )
    page.route(re.compile(r".*/api/missions/m-fake$"), lambda route: route.fulfill(json=mission))
    open_console(page, console)
    row = page.locator("#mission-list tr", has_text="fake mission").first
    expect(row).to_be_visible(timeout=10_000)
    row.click()
    cell = page.locator("#mission-results tr[data-point='0'] td.residual")
    expect(cell).to_have_attribute("data-over-margin", "true", timeout=5000)
    expect(cell).to_contain_text("23.0 mm > 20 mm")


# --- 4 and 3: a latched protective stop and resume, on the real arm model ------------------


def test_protective_stop_while_latched_says_latched_and_resume_says_what_it_kept(
    page: Page, console: Console
) -> None:
    ensure_idle(console)
    open_console(page, console)
    take_control(page)
    page.select_option("#sp-wall", str(REACHABLE["wall"]))
    page.fill("#sp-u", str(REACHABLE["u_m"]))
    page.fill("#sp-v", str(REACHABLE["v_m"]))
    for _attempt in range(3):
        page.click("#sp-send")

        def latched_or_stopped() -> str | None:
            st = console.state()
            if st["stage"] == "compliant" and st["magnet_on"]:
                return "latched"
            return "stopped" if st["loop"]["state"] != "running" else None

        # On this shared VM a burst of load can trip the loop's watchdog mid-approach.
        if wait_for(latched_or_stopped, 90, "the latch") == "latched":
            break
        ensure_running(console)
        take_control(page)
    expect(page.locator("#stage")).to_have_text("compliant", timeout=5000)
    expect(page.locator("#magnet")).to_have_attribute("data-on", "true", timeout=5000)
    page.click("#stop")
    pill = page.locator("#loop-state")
    expect(pill).to_have_attribute("data-state", "protective_stop", timeout=5000)
    state = console.state()
    banner = page.locator("#stop-banner")
    if state["stage"] == "compliant" and state["magnet_on"]:
        expect(page.locator("#loop-state")).to_contain_text("latched")
        expect(banner).to_contain_text("latched on the wall (magnet on)")
        expect(banner).to_contain_text("Resume continues latched")
    shot(page, "stop-latched", full_page=False)
    page.click("#resume")
    expect(page.locator("#loop-state")).to_have_attribute("data-state", "running", timeout=10_000)
    page.wait_for_timeout(500)
    after = console.state()
    msg = page.locator("#messages .msg[data-key='resume']")
    expect(msg).to_have_count(1, timeout=5000)
    if after["stage"] == "compliant" and after["magnet_on"]:
        expect(msg).to_contain_text("still latched")
        expect(page.locator("#loop-reason")).to_contain_text("latched on inner_hull")
    else:  # a server that drops the latch on resume: the page says so, loudly
        expect(msg).to_have_attribute("data-kind", "error")
        expect(msg).to_contain_text("latch is gone")
    # Whatever the server did, nothing on the page claims a magnet that is off.
    if not after["magnet_on"]:
        assert "magnet on" not in page.locator("#topbar").inner_text()
    assert "resumed" not in page.locator("#loop-reason").inner_text()
    assert script_errors(page) == []


# --- 5. recovery from the page --------------------------------------------------------------


@pytest.mark.parametrize(("width", "height"), [(1400, 900), (1920, 1080)])
def test_j2_pair_is_recovered_from_the_page_with_the_outcome_in_words(
    page: Page, console: Console, width: int, height: int
) -> None:
    ensure_idle(console)
    page.set_viewport_size({"width": width, "height": height})
    open_console(page, console)
    take_control(page)
    r = console.inject_fault("overload", servo=J2_SLAVE)
    assert r.status_code == 202, r.text
    wait_for(lambda: console.state()["servos"][J2_SLAVE]["torque_limit"] <= 0, 10, "J2 slave down")
    take_control(page)  # the fault injection took the lease over for the test client
    # In the servo panel, the buttons and the servo names are in view: no sideways scroll.
    panel = page.locator("#servos").locator("xpath=ancestor::section[1]")
    panel.scroll_into_view_if_needed()
    for name in ("J2 master", "J2 slave"):
        row = page.locator(f"#servos tr[data-servo='{name}']")
        button = row.locator("button.recover")
        expect(button).to_be_visible()
        expect(button).to_have_text("Recover J2 pair")
        button.scroll_into_view_if_needed()
        pbox = panel.bounding_box()
        assert pbox
        for b in (button.bounding_box(), row.locator(".n").bounding_box()):
            assert b
            assert pbox["x"] <= b["x"] and b["x"] + b["width"] <= pbox["x"] + pbox["width"]
            assert b["y"] >= 0 and b["y"] + b["height"] <= height
        # Not hidden under the sticky header either: the button is what is at its centre.
        assert button.evaluate(IS_ON_TOP), f"{name}'s recover button is covered"
    assert panel.evaluate("p => p.scrollWidth <= p.clientWidth + 1"), "the panel scrolls sideways"
    guide = page.locator("#recovery .recover-item")
    expect(guide.first).to_contain_text("J2 pair")
    shot(page, f"recover-before-{width}", full_page=False)
    guide.first.locator("button.recover").click()
    status = page.locator("#recover-last, #recovery .recover-status").filter(
        has_text="Recover J2 pair"
    )
    expect(status.first).to_contain_text("done", timeout=10_000)
    expect(page.locator("#messages")).to_contain_text("J2 master and J2 slave have torque again")
    servos = console.state()["servos"]
    assert servos[1]["torque_limit"] > 0 and servos[J2_SLAVE]["torque_limit"] > 0
    shot(page, f"recover-done-{width}", full_page=False)
    ack_all(console)
    assert script_errors(page) == []


def test_a_refused_recover_says_why(page: Page, console: Console) -> None:
    ensure_idle(console)
    open_console(page, console)
    take_control(page)
    console.inject_fault("overheat", servo=3, value=85.0)  # J3 over its 80 °C shutdown
    wait_for(lambda: console.state()["servos"][3]["torque_limit"] <= 0, 15, "J3 shut down")
    take_control(page)
    item = page.locator("#recovery .recover-item[data-group='3']")
    expect(item).to_be_visible(timeout=5000)
    item.locator("button.recover").click()
    status = item.locator(".recover-status")
    expect(status).to_contain_text("refused", timeout=10_000)
    text = status.inner_text()
    assert "°C" in text or "hot" in text or "overheat" in text.lower(), text
    assert "(409)" not in text and "(422)" not in text
    assert console.state()["servos"][3]["torque_limit"] <= 0
    shot(page, "recover-refused", full_page=False)
    reset_servos(console)
    ack_all(console)
    assert script_errors(page) == []


# --- 6. the e-stop park ----------------------------------------------------------------------


def test_the_estop_park_shows_its_progress_not_dashes(page: Page, console: Console) -> None:
    ensure_idle(console)
    # A pose away from the park, so the park has a way to go.
    console.api("POST", "/api/setpoint", REACHABLE, lease=True).raise_for_status()
    wait_for(lambda: console.state()["stage"] in ("integrate", "compliant"), 60, "the approach")
    console.api("DELETE", "/api/lease", lease=True)
    open_console(page, console)
    page.click("#estop")
    pill = page.locator("#loop-state")
    expect(pill).to_have_attribute("data-state", "estop_parking", timeout=3000)
    readout = page.locator("#err-readout")
    expect(readout).to_have_attribute("data-kind", "park")
    assert readout.inner_text().strip() not in ("—", "–", "")
    expect(page.locator("#plots-note")).to_be_visible()
    if console.state().get("park"):
        expect(readout).to_contain_text(re.compile(r"park \d+ %"))
        expect(page.locator("#park-progress")).to_be_visible()
        first = float(page.locator("#park-progress").evaluate("p => p.value"))
        page.wait_for_timeout(2000)
        if page.locator("#loop-state").get_attribute("data-state") == "estop_parking":
            assert float(page.locator("#park-progress").evaluate("p => p.value")) >= first
    shot(page, "estop-park", full_page=False)
    expect(page.locator("#loop-state")).to_have_attribute("data-state", "estopped", timeout=90_000)
    state = console.state()
    if state.get("torque_on") is False:
        expect(page.locator("#loop-state")).to_have_text("E-STOPPED (torque off)")
    elif state.get("torque_on") is True:
        expect(page.locator("#loop-state")).to_contain_text("torque on")
    take_control(page)
    page.click("#resume")
    expect(page.locator("#loop-state")).to_have_attribute("data-state", "running", timeout=10_000)
    assert script_errors(page) == []


# --- 7. forms, messages, the 3D view's proposal ---------------------------------------------


def test_refusals_are_words_and_messages_do_not_push_the_form_down(
    page: Page, console: Console
) -> None:
    ensure_idle(console)
    page.set_viewport_size({"width": 1400, "height": 900})
    open_console(page, console)
    take_control(page)
    form = page.locator("#setpoint-form")
    before = form.bounding_box()
    line = page.locator("#messages").bounding_box()
    for u in ("9.0", "8.0", "9.0", "9.0"):
        page.fill("#sp-u", u)
        page.click("#sp-send")
        expect(page.locator("#sp-result")).to_have_attribute("data-kind", "error", timeout=10_000)
        page.wait_for_timeout(200)
    after = form.bounding_box()
    assert before == after, (before, after)
    assert page.locator("#messages").bounding_box() == line
    text = page.locator("#messages").inner_text() + page.locator("#sp-result").inner_text()
    assert "(422)" not in text and "422" not in text, text
    assert "u_m" not in text and "v_m" not in text, text
    expect(page.locator("#sp-result")).to_contain_text("refused")
    # The same refusal twice is one message with a count, not a stack.
    expect(page.locator("#messages .msg .repeats").first).to_have_text(re.compile(r"×\d"))
    shot(page, "refusal-words", full_page=False)
    assert script_errors(page) == []


def test_a_field_error_names_the_field_in_words(page: Page, console: Console) -> None:
    open_console(page, console)
    words = page.evaluate(
        """async () => {
            const { formatDetail } = await import('/static/js/api.js');
            return formatDetail({
                type: 'tag:roboship.console,2025:invalid-request', status: 422,
                title: 'The request is not valid', field: 'u_m', extra: {},
                detail: 'u_m: Input should be a finite number; a wall setpoint needs u_m and v_m',
                errors: [
                    {loc: ['body', 'u_m'], msg: 'Input should be a finite number'},
                    {loc: ['body'], msg: 'Value error, a wall setpoint needs u_m and v_m'},
                ],
            }, 422);
        }"""
    )
    assert words == "u: should be a finite number; a wall setpoint needs u and v", words


def test_confirm_and_send_is_disabled_once_sent(page: Page, console: Console) -> None:
    ensure_idle(console)
    scene = console.api("GET", "/api/scene").json()
    proposal = {
        "id": 777,
        "wall": "inner_hull",
        "u_m": 0.9,
        "v_m": 0.75,
        "p_world_m": [0.9, 1.2, 0.75],
        "normal_world": [0.0, -1.0, 0.0],
        "reachable": True,
        "detail": "reachable",
    }
    scene_json = {**scene, "proposal": proposal}
    page.route(re.compile(r".*/api/scene$"), lambda route: route.fulfill(json=scene_json))
    sent: list[dict[str, Any]] = []

    def accept(route: Any) -> None:
        body = json.loads(route.request.post_data or "{}")
        sent.append(body)
        route.fulfill(
            status=202,
            json={
                "id": "sp-77",
                "wall": body["wall"],
                "u_m": body["u_m"],
                "v_m": body["v_m"],
                "p_world_m": proposal["p_world_m"],
            },
        )

    page.route(re.compile(r".*/api/setpoint$"), accept)
    open_console(page, console)
    take_control(page)
    confirm = page.locator("#proposal-confirm")
    expect(confirm).to_be_enabled(timeout=5000)
    confirm.click()
    expect(page.locator("#proposal-result")).to_contain_text("accepted as sp-77")
    expect(confirm).to_be_disabled()
    assert "was sent" in (confirm.get_attribute("title") or "")
    page.wait_for_timeout(1500)  # polls of the same proposal do not enable it again
    expect(confirm).to_be_disabled()
    assert len(sent) == 1 and sent[0]["proposal_id"] == 777
    # A new proposal can be sent.
    scene_json["proposal"] = {**proposal, "id": 778, "u_m": 1.0}
    expect(confirm).to_be_enabled(timeout=5000)
    assert script_errors(page) == []
