"""A mission's inspection results in a real Chromium against a real ``roboship serve``: the
page lists the points with their results, a click shows a record, the report button's
file opens with no network at all (no request leaves, its figures drawn)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from playwright.sync_api import Browser, Page, Request, expect

from tests.browser.conftest import ARTIFACTS, Console

POINTS = [
    {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75, "dwell_s": 0.3},
    {"wall": "inner_hull", "u_m": 1.05, "v_m": 0.6, "dwell_s": 0.3},
]


def _run_mission(console: Console) -> dict[str, Any]:
    r = console.api("POST", "/api/missions", {"name": "report test", "points": POINTS}, lease=True)
    assert r.status_code == 201, r.text
    mission_id = r.json()["id"]
    t0 = time.monotonic()
    mission: dict[str, Any] = {}
    while time.monotonic() - t0 < 120:
        mission = console.api("GET", f"/api/missions/{mission_id}").json()
        if mission["state"] in ("done", "failed", "cancelled"):
            break
        time.sleep(0.5)
    assert mission["state"] in ("done", "failed"), mission["results"]  # it ended
    return mission


def test_the_page_lists_the_results_and_the_report_opens_offline(
    console: Console, page: Page, browser: Browser, tmp_path: Path
) -> None:
    mission = _run_mission(console)
    mission_id = mission["id"]
    # What the console stored (on a loaded machine the planner may refuse a point: the
    # page and the report must say what was stored, whatever it is).
    records = console.api("GET", f"/api/missions/{mission_id}/inspections").json()
    results = [r["result"] for r in records]
    assert records and records[0]["index"] == 0  # a failed mission skips the rest
    # The embedded 3D view off (the page remembers it): its software WebGL is not under
    # test here and slows every action on a loaded 2-core machine.
    page.add_init_script("localStorage.setItem('roboship.viser', 'off')")
    page.goto(f"{console.url}/")
    row = page.locator(f'#mission-list tr[data-mission-id="{mission_id}"]')
    expect(row).to_be_visible(timeout=15_000)
    row.click()
    findings = page.locator("#mission-findings tr[data-point]")
    expect(findings).to_have_count(len(records), timeout=10_000)
    for i, result in enumerate(results):
        expect(findings.nth(i)).to_have_attribute("data-result", result)
    counts = [f"{results.count(k)} {k}" for k in ("latched", "refused", "stalled", "faulted")]
    summary = " · ".join(c for c in counts if not c.startswith("0 "))
    expect(page.locator("#findings-summary")).to_have_text(summary)
    last = records[-1]
    findings.nth(len(records) - 1).click()
    detail = page.locator("#finding-detail")
    expect(detail).to_be_visible()
    where = f"point {last['index'] + 1}: inner_hull u {last['u_m']:.3f} m, v {last['v_m']:.3f} m"
    expect(detail).to_contain_text(where)
    expect(detail).to_contain_text(f"result: {last['result']}")
    expect(detail).to_contain_text(f"joints at the {last['q_at']}")
    page.locator("#mission-inspections").screenshot(path=str(ARTIFACTS / "mission-results.png"))

    # The report button: a download of the one HTML file.
    with page.expect_download() as download:
        page.locator("#mission-report").click()
    report = tmp_path / "report.html"
    download.value.save_as(report)
    assert f'data-mission-id="{mission_id}"' in report.read_text()
    with page.expect_download() as download:
        page.locator("#mission-report-csv").click()
    csv_file = tmp_path / "points.csv"
    download.value.save_as(csv_file)
    assert len(csv_file.read_text().splitlines()) == 1 + len(records)

    # Opened from disk in a browser with no network: the only request is the file itself.
    context = browser.new_context(offline=True, viewport={"width": 1200, "height": 900})
    try:
        requests: list[str] = []
        offline = context.new_page()

        def on_request(request: Request) -> None:
            requests.append(request.url)

        offline.on("request", on_request)
        failed: list[str] = []
        offline.on("requestfailed", lambda r: failed.append(r.url))
        offline.goto(report.as_uri())
        offline.wait_for_load_state("load")
        assert requests == [report.as_uri()] and not failed
        figures = offline.locator("svg.figure")
        expect(figures).to_have_count(3)
        for i in range(3):
            box = figures.nth(i).bounding_box()
            assert box is not None and box["width"] > 200 and box["height"] > 100
        markers = offline.locator("#fig-walls g[data-wall='inner_hull'] g.marker circle")
        expect(markers).to_have_count(len(records))
        for i, result in enumerate(results):  # drawn on the inner hull's map, by result
            assert markers.nth(i).bounding_box() is not None
            marker = offline.locator(f"#fig-walls g.marker[data-point='{i}']")
            expect(marker).to_have_attribute("data-result", result)
        expect(offline.locator("#fig-stages rect.stage")).not_to_have_count(0)
        latched = results.count("latched")
        expect(offline.locator("#fig-residuals rect.residual")).to_have_count(latched)
        expect(offline.locator("#points tbody tr")).to_have_count(2)
        offline.screenshot(path=str(ARTIFACTS / "mission-report.png"), full_page=True)
    finally:
        context.close()
