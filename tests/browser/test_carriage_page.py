"""The page shows the carriage: where the arm is mounted, the move while it runs, and a
mission's plan by stop from the editor before it starts (a real console, Chromium)."""

from __future__ import annotations

import re
import time

import pytest
from playwright.sync_api import Page, expect

from tests.browser.conftest import Console
from tests.browser.test_page import errors_of, open_console

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning")


def _until(console: Console, key: str, predicate: object, timeout_s: float = 30.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if predicate(console.state()[key]):  # type: ignore[operator]
            return
        time.sleep(0.2)
    raise AssertionError(f"{key} never as expected: {console.state()[key]}")


def test_the_header_shows_the_carriage_and_follows_a_move(page: Page, console: Console) -> None:
    open_console(page, console)
    carriage = page.locator("#carriage")
    expect(carriage).to_have_text("0.90 m")
    assert console.api("POST", "/api/park", lease=True).status_code == 202
    _until(console, "carriage", lambda c: c["parked"])
    moved = console.api("POST", "/api/carriage", {"position_m": 1.3}, lease=True)
    assert moved.status_code == 202, moved.text
    expect(carriage).to_have_attribute("data-moving", "true", timeout=5000)
    expect(carriage).to_have_text(re.compile(r"\d\.\d\d → 1\.30 m"))
    expect(carriage).to_have_text("1.30 m", timeout=20_000)
    expect(carriage).to_have_attribute("data-moving", "false")
    assert errors_of(page) == []


def test_the_mission_editor_shows_the_plan_by_stop_before_it_starts(
    page: Page, console: Console
) -> None:
    open_console(page, console)
    expect(page.locator("#mission-points tbody tr")).not_to_have_count(0, timeout=10_000)
    page.click("#mission-add")  # the setpoint form's point again: one stop serves both
    page.click("#mission-plan-stops")
    plan = page.locator("#mission-plan")
    expect(plan).to_be_visible(timeout=60_000)
    expect(plan.locator("tbody tr")).to_have_count(1)
    expect(plan.locator(".stop-plan-summary")).to_contain_text("1 carriage stop")
    expect(plan.locator("tbody tr td").nth(2)).to_have_text("#1, #2")
    assert errors_of(page) == []
