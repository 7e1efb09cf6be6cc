"""The carriage over the REST API (TestClient: the lifespan runs a real loop thread on the
simulator, the planner in its own process): refused unparked and off the travel, moved
parked, the state carrying ``carriage_m``; a setpoint out of reach names the stop; a
mission's plan by stop before it starts."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.settings import Settings
from tests.server.test_api import AUTH, TOKEN, lease, wait_for


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = Settings(
        data_dir=tmp_path, token=TOKEN, record=False, scene=False, allowed_hosts=["testserver"]
    )
    with TestClient(create_app(settings)) as c:
        yield c


def test_the_carriage_moves_over_the_api_only_parked_and_the_state_follows(
    client: TestClient,
) -> None:
    headers = lease(client)
    state = wait_for(client, lambda s: s["q_rad"] is not None and s["carriage"] is not None)
    assert state["carriage_m"] == 0.9 and state["carriage"]["drive"] == "sim"
    assert client.post("/api/carriage", json={"position_m": 1.5}, headers=AUTH).status_code == 409
    off = client.post("/api/carriage", json={"position_m": 9.0}, headers=headers)
    assert off.status_code == 422 and off.json()["field"] == "position_m"
    unparked = client.post("/api/carriage", json={"position_m": 1.5}, headers=headers)
    assert unparked.status_code == 409 and "parked" in unparked.json()["detail"]
    assert client.post("/api/park", headers=headers).status_code == 202
    wait_for(client, lambda s: s["carriage"]["parked"])
    moved = client.post("/api/carriage", json={"position_m": 1.5}, headers=headers)
    assert moved.status_code == 202, moved.text
    assert moved.json()["from_m"] == 0.9 and moved.json()["estimated_s"] == pytest.approx(6.0)
    there = wait_for(client, lambda s: s["carriage_m"] == 1.5, 30.0)
    assert not there["carriage"]["moving"] and there["carriage"]["position_m"] == 1.5
    # From here a point by the aft bulkhead is out of reach: the refusal names the stop.
    far = client.post(
        "/api/setpoint", json={"wall": "inner_hull", "u_m": 0.3, "v_m": 0.75}, headers=headers
    )
    assert far.status_code == 422, far.text
    named = re.search(r"reachable from carriage (\d+\.\d+) m", far.json()["detail"])
    assert named and float(named.group(1)) < 1.0
    stand = client.get(
        "/api/carriage/stand", params={"wall": "inner_hull", "u_m": 0.3, "v_m": 0.75}
    ).json()
    assert stand["here_m"] == 1.5 and stand["carriage_m"] == float(named.group(1))


def test_a_missions_plan_by_stop_is_shown_before_it_starts(client: TestClient) -> None:
    wait_for(client, lambda s: s["q_rad"] is not None)
    body = {
        "points": [
            {"wall": "inner_hull", "u_m": 0.6, "v_m": 0.75, "dwell_s": 1.0},
            {"wall": "inner_hull", "u_m": 2.4, "v_m": 0.75, "dwell_s": 1.0},
            {"wall": "inner_hull", "u_m": 0.7, "v_m": 0.6, "dwell_s": 1.0},
        ]
    }
    assert client.post("/api/missions/plan", json=body).status_code == 401
    r = client.post("/api/missions/plan", json=body, headers=AUTH)
    assert r.status_code == 200, r.text
    plan = r.json()
    assert plan["start_m"] == 0.9 and len(plan["stops"]) == 2 and plan["moves"] == 2
    assert [s["points"] for s in plan["stops"]] == [[0, 2], [1]]
    assert plan["estimated_s"] > 0 and plan["refused"] == []
    bad = client.post(
        "/api/missions/plan",
        json={"points": [{"wall": "inner_hull", "u_m": 9.0, "v_m": 0.5}]},
        headers=AUTH,
    )
    assert bad.status_code == 422 and bad.json()["field"] == "points.0"


def test_a_mission_with_a_point_off_its_wall_is_refused_before_any_stop_is_searched(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The wall check of every point comes first: the point is named at once (not after
    seconds of searching stops for the points before it) and no mission is created."""
    headers = lease(client)
    wait_for(client, lambda s: s["q_rad"] is not None)
    console = client.app.state.console  # type: ignore[attr-defined]
    searched: list[object] = []
    monkeypatch.setattr(console, "plan_stops", lambda points: searched.append(points))
    body = {
        "name": "one bad point",
        "points": [
            {"wall": "inner_hull", "u_m": 0.6, "v_m": 0.75, "dwell_s": 1.0},
            {"wall": "inner_hull", "u_m": 7.5, "v_m": 0.75, "dwell_s": 1.0},
        ],
    }
    r = client.post("/api/missions", json=body, headers=headers)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == "points.1" and "point 1" in r.json()["detail"]
    assert searched == []
    assert client.get("/api/missions").json() == []
