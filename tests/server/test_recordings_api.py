"""``/api/recordings`` on a real console (TestClient: the lifespan, its loop and recorder):
the list with sizes, durations and alarm dumps (a closed run, a crashed one, a dump, the
live file), the download byte for byte, the report's figures (PNG, made once), and clear
404s for names that are not recordings (path traversal included)."""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.recorder import Recorder
from server.settings import Settings

TOKEN = "test-token-0123456789"


def _frame(seq: int) -> dict[str, Any]:
    return {
        "t_s": seq * 0.01,
        "seq": seq,
        "q_rad": [0.0] * 6,
        "position_error_m": 0.1 - 0.001 * seq,
        "e_p_world_m": [0.01, 0.0, 0.0],
        "stage": "approach",
    }


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    data_dir = tmp_path_factory.mktemp("data")
    recordings = data_dir / "recordings"
    # Files of earlier runs: a closed one with a dump, and one cut as by kill -9.
    rec = Recorder(recordings, flush_period_s=0.05)
    rec.start()
    for seq in range(100):
        rec.submit(_frame(seq))
    rec.dump_alarm({"id": "3", "message": "J2 overheating", "severity": "critical"})
    t0 = time.monotonic()
    while not rec.dumps and time.monotonic() - t0 < 20:
        time.sleep(0.05)
    rec.stop()
    assert rec.path is not None
    closed = rec.path
    crashed = recordings / "run-20200101T000000.000Z.mcap"
    data = closed.read_bytes()
    crashed.write_bytes(data[: len(data) // 2])
    settings = Settings(
        data_dir=data_dir,
        token=TOKEN,
        record=True,
        scene=False,
        allowed_hosts=["testserver"],
        overrun_limit=50,
    )
    with TestClient(create_app(settings)) as client:
        yield {
            "client": client,
            "closed": closed,
            "crashed": crashed,
            "dump": rec.dumps[0],
            "data_dir": data_dir,
        }


def test_the_list_has_sizes_durations_and_alarm_dumps(console: dict[str, Any]) -> None:
    client: TestClient = console["client"]
    r = client.get("/api/recordings")
    assert r.status_code == 200, r.text
    by_name = {x["name"]: x for x in r.json()}
    closed = by_name[console["closed"].name]
    assert closed["kind"] == "run" and closed["complete"] and not closed["live"]
    assert closed["size_bytes"] == console["closed"].stat().st_size
    assert closed["messages"] == 100
    # 100 snapshots submitted over the writer's first flushes: a duration, not a guess.
    assert closed["duration_s"] is not None and closed["duration_s"] >= 0.0
    crashed = by_name[console["crashed"].name]
    assert not crashed["complete"] and crashed["messages"] <= 100  # read linearly
    dump = by_name[console["dump"].name]
    assert dump["kind"] == "alarm" and dump["alarm_id"] == "3"
    assert dump["alarm_message"] == "J2 overheating"
    (live,) = [x for x in r.json() if x["live"]]
    assert live["kind"] == "run" and live["messages"] is None
    # Newest first.
    starts = [x["start_unix_s"] or 0.0 for x in r.json()]
    assert starts == sorted(starts, reverse=True)


def test_download_is_the_file(console: dict[str, Any]) -> None:
    client: TestClient = console["client"]
    name = console["dump"].name
    r = client.get(f"/api/recordings/{name}")
    assert r.status_code == 200
    assert r.content == console["dump"].read_bytes()
    assert r.headers["content-type"] == "application/octet-stream"
    assert name in r.headers["content-disposition"]


@pytest.mark.parametrize(
    "name",
    [
        "%2e%2e%2fmissions.sqlite",
        "..%2F..%2Fetc%2Fpasswd",
        "missions.sqlite",
        "run-nope.mcap",
        "run-..mcap",
        "alarm-x.mcap.part",
    ],
)
def test_names_that_are_not_recordings_are_404_with_a_reason(
    console: dict[str, Any], name: str
) -> None:
    client: TestClient = console["client"]
    for method, path in (
        ("GET", f"/api/recordings/{name}"),
        ("POST", f"/api/recordings/{name}/report"),
        ("GET", f"/api/recordings/{name}/figures/01-position-error-xyz.png"),
    ):
        r = client.request(method, path)
        assert r.status_code == 404, (path, r.text)
        assert r.headers["content-type"].startswith("application/problem+json")
        if "%2f" not in name.lower():  # an encoded slash: no route matches at all
            assert "GET /api/recordings" in r.json()["detail"]


def test_report_makes_the_figures_once(console: dict[str, Any]) -> None:
    client: TestClient = console["client"]
    name = console["closed"].name
    r = client.post(f"/api/recordings/{name}/report")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["snapshots"] == 100 and body["complete"]
    assert body["figures"], body["notes"]
    for url in body["figures"]:
        fig = client.get(url)
        assert fig.status_code == 200 and fig.headers["content-type"] == "image/png"
        assert fig.content[:8] == b"\x89PNG\r\n\x1a\n"
    made = console["data_dir"] / "reports" / name.removesuffix(".mcap")
    mtimes = {p.name: p.stat().st_mtime_ns for p in made.glob("*.png")}
    again = client.post(f"/api/recordings/{name}/report")
    assert again.json() == body
    assert {p.name: p.stat().st_mtime_ns for p in made.glob("*.png")} == mtimes
    r = client.get(f"/api/recordings/{name}/figures/99-nothing.png")
    assert r.status_code == 404 and "report first" in r.json()["detail"]


def test_a_recording_without_state_is_a_400(console: dict[str, Any], tmp_path: Path) -> None:
    client: TestClient = console["client"]
    recordings = console["data_dir"] / "recordings"
    rec = Recorder(tmp_path)
    rec.start()
    rec.event({"type": "stage", "t_s": 0.0})
    rec.stop()
    assert rec.path is not None
    target = recordings / "run-20000101T000000.000Z.mcap"
    shutil.copy(rec.path, target)
    try:
        r = client.post(f"/api/recordings/{target.name}/report")
        assert r.status_code == 400
        assert "snapshot" in r.json()["detail"]
    finally:
        target.unlink()
