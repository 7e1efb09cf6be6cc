"""Resume and setpoints through the REST API while a servo cannot hold the arm (issue 12):
409 naming the servo and what to do, from the latest snapshot; the loop thread runs."""

from __future__ import annotations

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


def test_resume_and_setpoints_are_409_until_the_servo_is_cooled_and_recovered(
    client: TestClient,
) -> None:
    headers = lease(client)
    wait_for(client, lambda s: s["q_rad"] is not None)
    fault = {"kind": "overheat", "servo": 4, "value": 85.0}  # J4
    assert client.post("/api/sim/fault", json=fault, headers=headers).status_code == 202
    state = wait_for(client, lambda s: any(b["servo"] == "J4" for b in s["resume_blockers"]))
    assert state["loop"]["state"] == "protective_stop"
    blocker = next(b for b in state["resume_blockers"] if b["servo"] == "J4")
    assert blocker["cause"] == "shutdown" and "cool" in blocker["action"]

    r = client.post("/api/resume", headers=headers)
    assert r.status_code == 409 and "J4" in r.json()["detail"] and "cool" in r.json()["detail"]
    sp = {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}
    r = client.post("/api/setpoint", json=sp, headers=headers)
    assert r.status_code == 409
    # Recovering too early is accepted as a request and refused by the loop.
    assert client.post("/api/servos/4/recover", headers=headers).status_code == 202
    state = wait_for(client, lambda s: s["seq"] > state["seq"] + 5)
    assert any(b["servo"] == "J4" for b in state["resume_blockers"])

    cool = {"kind": "overheat", "servo": 4, "value": 40.0}
    assert client.post("/api/sim/fault", json=cool, headers=headers).status_code == 202
    wait_for(client, lambda s: s["servos"][4]["temperature_c"] <= 41.0)
    assert client.post("/api/servos/4/recover", headers=headers).status_code == 202
    state = wait_for(client, lambda s: s["resume_blockers"] == [])
    assert client.post("/api/resume", headers=headers).status_code == 202
    state = wait_for(client, lambda s: s["loop"]["state"] == "running")
    assert state["stage"] == "hold" and state["torque_on"] is True


def test_the_frame_says_whether_torque_is_on_and_how_far_the_park_is(
    client: TestClient,
) -> None:
    headers = lease(client)
    wait_for(client, lambda s: s["q_rad"] is not None)
    assert client.get("/api/state").json()["torque_on"] is True
    sp = {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}
    assert client.post("/api/setpoint", json=sp, headers=headers).status_code == 202
    wait_for(client, lambda s: s["stage"] == "compliant")  # away from the rest pose
    assert client.post("/api/estop", headers=AUTH).status_code == 202
    parking = wait_for(client, lambda s: s["loop"]["state"] == "estop_parking")
    assert parking["park"] is not None and 0.0 <= parking["park"]["progress"] <= 1.0
    done = wait_for(client, lambda s: s["loop"]["state"] == "estopped", 40.0)
    assert done["torque_on"] is False and done["park"] is None, done["loop"]["reason"]
