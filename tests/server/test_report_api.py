"""A mission's inspection results over the API and the command line, from a real mission
run by the console (TestClient: the lifespan's loop thread on the simulator): the
records, the report (HTML, self-contained), the CSV that parses back, ``roboship report
--mission`` writing the same, and 404s for an unknown mission."""

from __future__ import annotations

import csv
import io
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from fastapi.testclient import TestClient

from controller.model import ArmModel
from controller.tank import load_tank
from server.app import create_app
from server.cli import main as cli_main
from server.inspection_report import CSV_COLUMNS
from server.settings import Settings

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
POINTS = [
    {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75, "dwell_s": 0.3},
    {"wall": "inner_hull", "u_m": 1.05, "v_m": 0.6, "dwell_s": 0.3},
]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    data_dir = tmp_path_factory.mktemp("data")
    # Not a test of the loop's watchdog: on a loaded 2-core machine 5 overruns in a row
    # (the default) can stop the arm mid-mission (as the browser tests, 50).
    settings = Settings(
        data_dir=data_dir,
        token=TOKEN,
        record=False,
        scene=False,
        allowed_hosts=["testserver"],
        overrun_limit=50,
    )
    with TestClient(create_app(settings)) as client:
        r = client.post("/api/lease", json={"holder": "test"}, headers=AUTH)
        headers = {**AUTH, "X-Lease": r.json()["lease_id"]}
        r = client.post(
            "/api/missions", json={"name": "two <b>points</b>", "points": POINTS}, headers=headers
        )
        assert r.status_code == 201, r.text
        mission_id = r.json()["id"]
        t0 = time.monotonic()
        mission: dict[str, Any] = {}
        while time.monotonic() - t0 < 120:
            client.post("/api/lease/heartbeat", headers=headers)
            mission = client.get(f"/api/missions/{mission_id}").json()
            if mission["state"] in ("done", "failed", "cancelled"):
                break
            time.sleep(0.3)
        assert mission["state"] in ("done", "failed"), mission["results"]  # it ended
        yield {
            "client": client,
            "data_dir": data_dir,
            "mission": mission,
            "records": client.get(f"/api/missions/{mission_id}/inspections"),
            "html": client.get(f"/api/missions/{mission_id}/report"),
            "csv": client.get(f"/api/missions/{mission_id}/report.csv"),
        }


def test_the_records_of_a_console_mission(run: dict[str, Any]) -> None:
    r = run["records"]
    assert r.status_code == 200, r.text
    records = r.json()
    tank = load_tank()
    results = run["mission"]["results"]
    # Every point with a verdict has its record (a failed mission skips the rest).
    with_verdict = [i for i, r in enumerate(results) if r["state"] != "skipped"]
    assert [x["index"] for x in records] == with_verdict and with_verdict[0] == 0
    # On a loaded machine the planner may refuse a point or the loop give up on it: each
    # record must say what the stored result says, with the figures of its kind.
    expected = {"reached": ("latched", "latch"), "stalled": ("stalled", "verdict")}
    for rec in records:
        point, result = POINTS[rec["index"]], results[rec["index"]]
        result_of, q_at = expected.get(result["state"], ("refused", "verdict"))
        if rec["result"] == "faulted":  # a stop: stored as failed, like a refusal
            result_of = "faulted"
        assert (rec["result"], rec["q_at"]) == (result_of, q_at), (rec, result)
        assert rec["verdict"] == result["state"]
        assert (rec["wall"], rec["u_m"], rec["v_m"]) == (point["wall"], point["u_m"], point["v_m"])
        p, n = tank.point_on_wall(point["wall"], point["u_m"], point["v_m"])
        assert np.allclose(rec["p_world_m"], p) and np.allclose(rec["normal_world"], n)
        # The carriage where it stood (missions by stop may move it): on the rail, and
        # the arm mounted there with the recorded joints puts the tool where recorded.
        c = tank.carriage
        assert c.travel_min_m <= rec["carriage_m"] <= c.travel_max_m
        assert len(rec["q_rad"]) == 6
        if rec["p_tool_world_m"] is not None:
            arm = ArmModel.load(T_world_base=tank.T_world_base(rec["carriage_m"]))
            data = arm.create_data()
            pin.framesForwardKinematics(arm.model, data, np.asarray(rec["q_rad"]))
            p_tool = np.array(data.oMf[arm.ee_frame_id].translation)
            assert np.allclose(p_tool, rec["p_tool_world_m"], atol=1e-6)
        # The record and the point's stored result are the same measurement.
        assert rec["residual_m"] == result["residual_m"]
        assert rec["latch_offset_m"] == result["latch_offset_m"]
        assert rec["detail"] == result["detail"]
        if rec["result"] == "latched":
            assert rec["residual_m"] <= 0.02 and rec["within_small_stroke"] is True
            assert rec["stage_s"]["dwell"] >= point["dwell_s"] - 1e-9
        assert sum(rec["stage_s"].values()) == pytest.approx(rec["duration_s"], abs=1e-6)
        assert rec["started_at"] == result["started_at"]
        assert rec["finished_at"] == result["finished_at"]


def test_the_report_is_one_self_contained_html_and_the_csv_parses_back(
    run: dict[str, Any],
) -> None:
    r = run["html"]
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    page = r.text
    mission_id = run["mission"]["id"]
    assert f'data-mission-id="{mission_id}"' in page
    assert "two &lt;b&gt;points&lt;/b&gt;" in page  # the operator's text is escaped
    # Nothing to fetch: no script, no external reference; the figures are inline SVG.
    assert "<script" not in page and "<link" not in page and "<img" not in page
    assert not re.search(r"""(?:src|href)\s*=\s*["'](?:https?:)?//""", page)
    assert "default-src 'none'" in page
    n = len(run["records"].json())
    assert page.count("<svg") == 3 and page.count('class="marker"') == n
    c = run["csv"]
    assert c.status_code == 200 and c.headers["content-type"].startswith("text/csv")
    assert "attachment" in c.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(c.text)))
    assert tuple(rows[0]) == CSV_COLUMNS
    records = run["records"].json()
    assert len(rows) == len(records)
    for row, rec in zip(rows, records, strict=True):
        assert row["result"] == rec["result"] and float(row["u_m"]) == rec["u_m"]
        assert [float(row[k]) for k in ("x_m", "y_m", "z_m")] == rec["p_world_m"]
        assert [float(row[f"q{j}_rad"]) for j in range(1, 7)] == rec["q_rad"]
        assert float(row["residual_m"]) == rec["residual_m"]
        assert float(row["carriage_m"]) == rec["carriage_m"]
    # The CSV rides along in the HTML too (a data: link), the same text.
    import base64

    href = re.search(
        r'id="csv-link" download="[^"]+" href="data:text/csv;charset=utf-8;base64,([^"]+)"', page
    )
    assert href is not None and base64.b64decode(href.group(1)).decode() == c.text


def test_the_command_line_writes_the_same_report_offline(
    run: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mission_id = run["mission"]["id"]
    out = tmp_path / "out"
    code = cli_main(
        ["report", "--mission", mission_id, "--data-dir", str(run["data_dir"]), "--out", str(out)]
    )
    assert code == 0
    written = capsys.readouterr().out.split()
    html_path, csv_path = (Path(p) for p in written)
    assert html_path == out / f"mission-{mission_id}.html"
    assert html_path.read_text() == run["html"].text
    assert csv_path.read_text() == run["csv"].text


def test_an_unknown_mission_is_a_404_that_says_so_and_the_cli_exits_2(
    run: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    client = run["client"]
    for suffix in ("inspections", "report", "report.csv"):
        r = client.get(f"/api/missions/no-such-id/{suffix}")
        assert r.status_code == 404, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        assert "no mission 'no-such-id'" in r.json()["detail"]
    code = cli_main(["report", "--mission", "no-such-id", "--data-dir", str(run["data_dir"])])
    err = capsys.readouterr().err
    assert code == 2 and "no mission 'no-such-id'" in err
    empty = tmp_path / "empty"
    code = cli_main(["report", "--mission", "x", "--data-dir", str(empty), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "no missions database" in err
    assert not (empty / "missions.sqlite").exists()  # a report creates no database
