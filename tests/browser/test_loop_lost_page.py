"""The page in Chromium when the control loop's process dies (server/loop_process.py):
it says the loop is lost and that nothing commands the arm, shows no live error or
torque it no longer knows, offers no Resume, and a STOP answers why it cannot help.

A console of its own (module scope): its loop is killed."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Page, expect

from hardware.realtime import find_thread
from tests.browser.conftest import Console, shot
from tests.browser.test_page import open_console, script_errors, wait_for


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    srv = Console(tmp_path_factory.mktemp("lost")).start()
    try:
        yield srv
    finally:
        srv.stop()


def _loop_process(pid: int) -> int | None:
    """The child of ``pid`` that runs the thread ``control-loop``."""
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            if find_thread(int(child), "control-loop") is not None:
                return int(child)
    return None


def test_a_lost_loop_is_said_as_lost_with_nothing_claimed_about_the_arm(
    page: Page, console: Console
) -> None:
    open_console(page, console)
    expect(page.locator("#loop-state")).to_have_text("running", timeout=20_000)
    assert console.proc is not None
    child = wait_for(lambda: _loop_process(console.proc.pid), 20, "the loop's process")  # type: ignore[union-attr]
    os.kill(child, signal.SIGKILL)

    pill = page.locator("#loop-state")
    expect(pill).to_have_text("LOOP LOST: nothing commands the arm", timeout=10_000)
    expect(pill).to_have_attribute("data-state", "lost")
    expect(page.locator("#stop-banner")).to_be_visible()
    expect(page.locator("#stop-next")).to_contain_text("hardwired e-stop")
    expect(page.locator("#stop-cause")).to_contain_text("exit code -9")
    expect(page.locator("#err-readout")).to_have_text("— (no live data)")
    expect(page.locator("#stage-reason")).to_contain_text("stage: unknown (the loop is gone")
    banner = page.locator("#stop-banner").inner_text()
    assert "holding" not in banner and "torque on" not in banner, banner
    expect(page.locator("#resume")).to_have_attribute(
        "data-blocked", "The control loop's process is gone: restart the console"
    )
    page.locator("#stop").click()
    expect(page.locator("#messages")).to_contain_text("restart the console", timeout=10_000)
    assert console.state()["loop"]["state"] == "lost"
    shot(page, "loop-lost")
    assert not script_errors(page), script_errors(page)
