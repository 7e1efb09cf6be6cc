"""The page shows joint 2 on one servo (issue 18): a real console on the simulator, the
J2 master shut down by an overheat as ``POST /api/sim/fault`` does, Chromium."""

from __future__ import annotations

import re

import pytest
from playwright.sync_api import Page, expect

from tests.browser.conftest import Console, shot
from tests.browser.test_page import ensure_idle, open_console, script_errors, wait_for

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning")


def test_a_lost_j2_servo_shows_what_is_held_what_is_not_and_what_to_do(
    page: Page, console: Console
) -> None:
    ensure_idle(console)
    open_console(page, console)
    banner = page.locator("#joint2-banner")
    expect(banner).to_be_hidden()
    assert console.state()["joint2"] is None

    r = console.inject_fault("overheat", servo=1, value=85.0)  # the J2 master, shut down
    assert r.status_code == 202, r.text
    expect(banner).to_be_visible(timeout=10_000)
    expect(banner).to_have_attribute("data-mode", "fold")
    expect(page.locator("#joint2-title")).to_contain_text("J2 master lost")
    expect(page.locator("#joint2-title")).to_contain_text("J2 slave carries joint 2")
    expect(page.locator("#joint2-held")).to_contain_text("joint 2 on J2 slave alone")
    expect(page.locator("#joint2-not-held")).not_to_be_empty()
    expect(page.locator("#joint2-action")).to_contain_text("recover the J2 pair")
    expect(page.locator("#joint2-load")).to_have_text(re.compile(r"joint 2 load \d+\.\d N·m"))
    # The page says what the frame says (one fact, one key).
    frame = wait_for(lambda: console.state()["joint2"], 5, "the frame's joint2")
    assert frame["mode"] == "fold" and frame["live_servo"] == "J2 slave"
    expect(page.locator("#joint2-action")).to_have_text(frame["action"])
    shot(page, "joint2-lost", full_page=False)
    # Resume is refused while the master is down (the guards of the safety issue).
    assert console.api("POST", "/api/resume", lease=True).status_code == 409
    expect(page.locator("#stop-blockers")).to_contain_text("J2 master")

    # Cooled and recovered: the degraded mode ends, the banner goes.
    assert console.inject_fault("overheat", servo=1, value=40.0).status_code == 202
    wait_for(lambda: console.state()["servos"][1]["temperature_c"] <= 41.0, 10, "cooling")
    assert console.api("POST", "/api/servos/1/recover", lease=True).status_code == 202
    expect(banner).to_be_hidden(timeout=10_000)
    assert console.state()["joint2"] is None
    assert console.api("POST", "/api/resume", lease=True).status_code == 202
    assert script_errors(page) == []
