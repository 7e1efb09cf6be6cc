"""The recordings panel in a real Chromium against a real ``roboship serve``: it lists the
console's run file (recording) and an alarm dump left by an earlier run with their size
and duration, its download link fetches the MCAP file itself, and "figures" shows the
report's PNG figures drawn (decoded by the browser, not only linked)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Page, expect

from server.recorder import Recorder
from tests.browser.conftest import Console


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    data_dir = tmp_path_factory.mktemp("console")
    rec = Recorder(data_dir / "recordings", flush_period_s=0.05)
    rec.start()
    for seq in range(200):
        rec.submit({"t_s": seq * 0.01, "seq": seq, "position_error_m": 0.05, "stage": "approach"})
    rec.dump_alarm({"id": "9", "message": "J3 stalled", "severity": "critical"})
    t0 = time.monotonic()
    while not rec.dumps and time.monotonic() - t0 < 20:
        time.sleep(0.05)
    rec.stop()
    srv = Console(data_dir).start()
    try:
        yield srv
    finally:
        srv.stop()


def test_the_panel_lists_downloads_and_shows_figures(console: Console, page: Page) -> None:
    page.goto(f"{console.url}/")
    panel = page.locator("#recordings-panel")
    expect(panel.get_by_role("heading", name="Recordings")).to_be_visible()
    rows = panel.locator("#recordings tbody tr")
    expect(rows).to_have_count(3, timeout=60_000)  # the live run, the old run, the dump
    listed = httpx.get(f"{console.url}/api/recordings").json()
    for rec in listed:
        row = panel.locator(f'tr[data-name="{rec["name"]}"]')
        expect(row).to_be_visible()
        if not rec["live"]:
            expect(row.locator(".rec-size")).to_contain_text("B")
            expect(row.locator(".rec-duration")).to_contain_text(" s")
    dump = next(r for r in listed if r["kind"] == "alarm")
    dump_row = panel.locator(f'tr[data-name="{dump["name"]}"]')
    expect(dump_row).to_contain_text("alarm 9")
    expect(panel.locator("#recordings-status")).to_contain_text("1 alarm dump", timeout=60_000)

    # The download link is the file (MCAP magic), fetched as the browser would.
    href = dump_row.locator("a.rec-download").get_attribute("href")
    assert href is not None
    body = page.request.get(f"{console.url}{href}").body()
    assert body[:8] == b"\x89MCAP0\r\n"
    assert body == (console.data_dir / "recordings" / dump["name"]).read_bytes()

    # Figures of the old run: drawn in the page.
    old = next(r for r in listed if r["kind"] == "run" and not r["live"])
    panel.locator(f'tr[data-name="{old["name"]}"] button.rec-figures').click(timeout=120_000)
    figures = panel.locator("#recording-figures img.rec-figure")
    expect(figures.first).to_be_visible(timeout=120_000)
    page.wait_for_function(
        "() => [...document.querySelectorAll('#recording-figures img')]"
        ".every((i) => i.complete && i.naturalWidth > 100)",
        timeout=60_000,
    )
    assert figures.count() >= 1
    assert not [e for e in page.console_errors if "recording" in e.lower()]  # type: ignore[attr-defined]


def test_a_failing_report_says_why(console: Console, page: Page, tmp_path: Path) -> None:
    # A run file with no snapshot (only an event): the panel shows the server's reason.
    rec = Recorder(tmp_path)
    rec.start()
    rec.event({"type": "stage", "t_s": 0.0})
    rec.stop()
    assert rec.path is not None
    target = console.data_dir / "recordings" / "run-20000101T000000.000Z.mcap"
    target.write_bytes(rec.path.read_bytes())
    try:
        page.goto(f"{console.url}/")
        panel = page.locator("#recordings-panel")
        row = panel.locator(f'tr[data-name="{target.name}"]')
        expect(row).to_be_visible(timeout=60_000)
        row.locator("button.rec-figures").click(timeout=120_000)
        alert = panel.locator("#recording-figures [role=alert]")
        expect(alert).to_contain_text("snapshot", timeout=120_000)
    finally:
        target.unlink()
