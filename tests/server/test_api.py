"""The REST API through FastAPI's TestClient (the lifespan runs: a real loop thread on the sim)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.settings import Settings
from tests.net import free_port

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = Settings(
        data_dir=tmp_path, token=TOKEN, record=False, scene=False, allowed_hosts=["testserver"]
    )
    with TestClient(create_app(settings)) as c:
        yield c


#: A wait gives up after this many times its timeout in wall time (a loop that stalled).
WALL_FACTOR = 4.0


def lease(client: TestClient) -> dict[str, str]:
    r = client.post("/api/lease", json={"holder": "test"}, headers=AUTH)
    assert r.status_code == 201, r.text
    return {**AUTH, "X-Lease": r.json()["lease_id"]}


def wait_for(client: TestClient, predicate: Any, timeout_s: float = 15.0) -> dict[str, Any]:
    """The state once ``predicate`` holds, within ``timeout_s`` of the loop's clock: the
    served simulator's time, which a loaded machine slows (``hardware.clock.PacedClock``)
    so that a wall-clock deadline would fail a test of behaviour for the machine's speed.
    A loop that stops ticking fails it after ``WALL_FACTOR`` times as long in wall time."""
    t0 = time.monotonic()
    loop_t0: float | None = None
    state: dict[str, Any] = {}
    elapsed = 0.0
    while elapsed < timeout_s and time.monotonic() - t0 < WALL_FACTOR * timeout_s:
        r = client.get("/api/state")
        if r.status_code == 200:  # 503 until the loop's first tick
            state = r.json()
            if predicate(state):
                return state
            if loop_t0 is None:
                loop_t0 = float(state["t_s"])
            elapsed = float(state["t_s"]) - loop_t0
        time.sleep(0.05)
    raise AssertionError(
        f"condition not met in {timeout_s} s of the loop's clock ({elapsed:.1f} s passed, "
        f"{time.monotonic() - t0:.1f} s of wall time); last state {state.get('loop')}"
    )


def test_health_state_and_tank_are_open_to_observers(client: TestClient) -> None:
    assert client.get("/api/health").json()["status"] == "ok"
    state = wait_for(client, lambda s: s["q_rad"] is not None)
    assert state["stage"] == "hold" and state["loop"]["state"] == "running"
    tank = client.get("/api/tank").json()
    assert {w["name"] for w in tank["walls"]} >= {"floor", "ceiling", "shell", "inner_hull"}
    assert client.get("/openapi.json").status_code == 200


def test_arm_gives_the_joint_ranges_the_servos_and_the_torque_limits(client: TestClient) -> None:
    """``GET /api/arm`` (open): what the page's joint panel draws the frame against."""
    arm = client.get("/api/arm").json()
    assert [j["name"] for j in arm["joints"]] == ["J1", "J2", "J3", "J4", "J5", "J6"]
    by_name = {j["name"]: j for j in arm["joints"]}
    assert by_name["J2"]["servos"] == ["J2 master", "J2 slave"]
    assert all(len(j["servos"]) == 1 for n, j in by_name.items() if n != "J2")
    assert [s["name"] for s in arm["servos"]] == [
        s["name"] for s in wait_for(client, lambda s: s["servos"] is not None)["servos"]
    ]
    state = wait_for(client, lambda s: s["q_rad"] is not None)
    for j, q in zip(arm["joints"], state["q_rad"], strict=True):
        assert j["q_min_rad"] < q < j["q_max_rad"], (j, q)
    gains = client.get("/api/gains").json()
    assert [j["torque_limit_nm"] for j in arm["joints"]] == gains["torque_limit_nm"]
    assert 0 < arm["at_limit_rad"] < arm["limit_zone_rad"]


@pytest.mark.parametrize(
    ("body", "field", "words"),
    [
        ({"wall": "inner_hull", "u_m": 9.0, "v_m": 0.5}, "u_m", "outside wall"),
        ({"wall": "attic", "u_m": 1.0, "v_m": 0.5}, "wall", "unknown wall"),
        ({"wall": "ceiling", "u_m": 0.1, "v_m": 2.9}, "target", "out of reach"),
        ({"p_world_m": [1.0, 0.6, 0.7]}, "p_world_m", "not on a wall"),
        ({"p_world_m": [1.0, 5.0, 0.7]}, "p_world_m", "outside the tank"),
        ({"wall": "aft_bulkhead", "u_m": 0.6, "v_m": 0.5}, "u_m,v_m", "opening"),
    ],
)
def test_bad_setpoints_are_422_with_the_reason_and_change_nothing(
    client: TestClient, body: dict[str, Any], field: str, words: str
) -> None:
    headers = lease(client)
    before = wait_for(client, lambda s: s["q_rad"] is not None)
    r = client.post("/api/setpoint", json=body, headers=headers)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field and words in r.json()["detail"]
    after = client.get("/api/state").json()
    assert after["setpoint"] is None and after["stage"] == before["stage"] == "hold"


@pytest.mark.parametrize(
    "body",
    [
        {"wall": "inner_hull", "u_m": "NaN", "v_m": 0.5},
        {"wall": "inner_hull", "u_m": 0.9},
        {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.5, "p_world_m": [1, 1, 1]},
        {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.5, "speed": 3},
        {"p_world_m": [1.0, 1.0]},
        {"wall": "x" * 500, "u_m": 0.9, "v_m": 0.5},
        [1, 2, 3],
    ],
)
def test_malformed_bodies_are_422(client: TestClient, body: Any) -> None:
    r = client.post("/api/setpoint", json=body, headers=lease(client))
    assert r.status_code == 422


def test_commands_need_the_token_and_the_lease(client: TestClient) -> None:
    sp = {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}
    assert client.post("/api/setpoint", json=sp).status_code == 401
    wrong = {"Authorization": "Bearer nope-nope-nope-nope"}
    assert client.post("/api/setpoint", json=sp, headers=wrong).status_code == 401
    r = client.post("/api/setpoint", json=sp, headers=AUTH)
    assert r.status_code == 409 and "lease" in r.json()["detail"]
    mine = lease(client)
    # A second operator cannot acquire a fresh lease, but may take it over explicitly.
    assert client.post("/api/lease", json={"holder": "other"}, headers=AUTH).status_code == 409
    taken = client.post("/api/lease/take", json={"holder": "other"}, headers=AUTH).json()
    r = client.post("/api/setpoint", json=sp, headers=mine)
    assert r.status_code == 409 and "not the current one" in r.json()["detail"]
    theirs = {**AUTH, "X-Lease": taken["lease_id"]}
    assert client.post("/api/setpoint", json=sp, headers=theirs).status_code == 202
    assert client.get("/api/lease").json()["holder"] == "other"
    # Stopping needs the token only: anyone trusted may stop the arm.
    assert client.post("/api/stop", headers=AUTH).status_code == 202


def test_every_error_is_a_problem_document(client: TestClient) -> None:
    """RFC 9457: ``application/problem+json`` with type, title, status, detail, instance,
    and the members the page reads (``field``, ``extra``; ``errors`` for validation)."""
    problem_keys = {"type", "title", "status", "detail", "instance", "field", "extra"}
    sp = {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}
    r = client.post("/api/setpoint", json=sp)
    assert r.status_code == 401
    assert r.headers["www-authenticate"].startswith("Bearer")
    wrong = client.post("/api/setpoint", json=sp, headers={"Authorization": "Bearer nope"})
    assert 'error="invalid_token"' in wrong.headers["www-authenticate"]
    headers = lease(client)
    answers = {
        "unauthorized": r,
        "wrong token": wrong,
        "lease": client.post("/api/setpoint", json=sp, headers=AUTH),
        "invalid target": client.post("/api/setpoint", json={**sp, "u_m": 9.0}, headers=headers),
        "validation": client.post("/api/setpoint", json={**sp, "speed": 3}, headers=headers),
        "not found": client.get("/api/missions/nope"),
        "no route": client.get("/api/nothing-here"),
        "method": client.put("/api/health"),
    }
    for name, answer in answers.items():
        assert answer.headers["content-type"] == "application/problem+json", name
        body = answer.json()
        assert problem_keys <= set(body), (name, body)
        assert body["status"] == answer.status_code, name
        assert isinstance(body["detail"], str) and body["detail"], name
        assert body["instance"].startswith("/api/"), name
    assert [a.status_code for a in answers.values()] == [401, 401, 409, 422, 422, 404, 404, 405]
    unreachable = client.post(
        "/api/setpoint", json={"wall": "ceiling", "u_m": 0.1, "v_m": 2.9}, headers=headers
    ).json()
    assert unreachable["field"] == "target" and unreachable["extra"]["residual_m"] > 0
    validation = answers["validation"].json()
    assert validation["errors"][0]["loc"] == ["body", "speed"]
    assert validation["field"] == "speed" and "speed" in validation["detail"]


def test_a_setpoint_drives_the_stages_to_compliant_and_latched(client: TestClient) -> None:
    headers = lease(client)
    r = client.post(
        "/api/setpoint", json={"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}, headers=headers
    )
    assert r.status_code == 202 and r.json()["id"]
    state = wait_for(client, lambda s: s["stage"] == "compliant" and s["magnet_on"], 20.0)
    stages = [t["stage"] for t in state["transitions"]]
    assert stages[0] == "approach" and stages[-1] == "compliant"
    assert state["position_error_m"] < 0.05
    assert all(t["reason"] for t in state["transitions"])


def test_stop_holds_and_resume_never_moves_by_itself(client: TestClient) -> None:
    headers = lease(client)
    client.post(
        "/api/setpoint", json={"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}, headers=headers
    )
    wait_for(client, lambda s: s["stage"] == "approach")
    assert client.post("/api/stop", headers=AUTH).status_code == 202
    stopped = wait_for(client, lambda s: s["loop"]["state"] == "protective_stop")
    assert stopped["setpoint"] is None
    # While stopped, a new setpoint is refused.
    r = client.post(
        "/api/setpoint", json={"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}, headers=headers
    )
    assert r.status_code == 409 and "resume" in r.json()["detail"]
    assert client.post("/api/resume", headers=headers).status_code == 202
    resumed = wait_for(client, lambda s: s["loop"]["state"] == "running")
    q0 = resumed["q_rad"]
    time.sleep(1.0)
    later = client.get("/api/state").json()
    assert later["setpoint"] is None and later["stage"] == "hold"
    assert max(abs(a - b) for a, b in zip(q0, later["q_rad"], strict=True)) < 0.02


def test_estop_holds_parks_then_removes_torque(client: TestClient) -> None:
    headers = lease(client)
    client.post("/api/estop", headers=AUTH)
    state = wait_for(client, lambda s: s["loop"]["state"] == "estopped", 30.0)
    assert state["alarms"] and any(a["kind"] == "estop" for a in state["alarms"])
    assert client.post("/api/resume", headers=headers).status_code == 202
    wait_for(client, lambda s: s["loop"]["state"] == "running")


def test_alarm_from_an_injected_overload_is_acknowledged(client: TestClient) -> None:
    headers = lease(client)
    r = client.post("/api/sim/fault", json={"kind": "overload", "servo": 3}, headers=headers)
    assert r.status_code == 202
    state = wait_for(client, lambda s: any(a["kind"] == "overload" for a in s["alarms"]))
    assert state["loop"]["state"] == "protective_stop"  # a servo shut down: hold with the others
    alarm = next(a for a in state["alarms"] if a["kind"] == "overload")
    assert client.post(f"/api/alarms/{alarm['id']}/ack", headers=AUTH).status_code == 202
    assert client.post("/api/alarms/99999/ack", headers=AUTH).status_code == 404
    assert client.post("/api/servos/3/recover", headers=headers).status_code == 202
    wait_for(client, lambda s: s["servos"][3]["torque_limit"] == 1.0)


def test_gains_round_trip_and_validation(client: TestClient) -> None:
    headers = lease(client)
    gains = client.get("/api/gains").json()
    gains["free"]["k_t_n_m"] = 350.0
    r = client.put("/api/gains", json=gains, headers=headers)
    assert r.status_code == 200 and r.json()["free"]["k_t_n_m"] == 350.0
    gains["torque_limit_nm"][1] = 99.0
    assert client.put("/api/gains", json=gains, headers=headers).status_code == 422
    gains["torque_limit_nm"][1] = 12.0
    gains["free"]["integral"][0] = -1.0
    assert client.put("/api/gains", json=gains, headers=headers).status_code == 422


def test_new_gains_keep_the_options_the_console_runs_with(tmp_path: Path) -> None:
    """A console started with avoidance off and load sharing off keeps them off through a
    PUT /api/gains (whose body does not carry them), also when the mode changes."""
    settings = Settings(
        data_dir=tmp_path,
        token=TOKEN,
        record=False,
        scene=False,
        allowed_hosts=["testserver"],
        avoidance=False,
        load_sharing=False,
    )
    with TestClient(create_app(settings)) as c:
        loop = c.app.state.console.loop  # type: ignore[attr-defined]
        assert not loop.gains.avoidance_enabled and not loop.gains.load_sharing_enabled
        headers = lease(c)
        gains = c.get("/api/gains").json()
        gains["free"]["k_t_n_m"] = 350.0
        assert c.put("/api/gains", json=gains, headers=headers).status_code == 200
        _wait_for(lambda: loop.gains.free.spring.K_t[0, 0] == 350.0)
        assert not loop.gains.avoidance_enabled and not loop.gains.load_sharing_enabled
        gains["mode"] = "seed"
        assert c.put("/api/gains", json=gains, headers=headers).status_code == 200
        _wait_for(lambda: loop.gains.mode == "seed")
        assert not loop.gains.avoidance_enabled and not loop.gains.load_sharing_enabled


def _wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
    t0 = time.monotonic()
    while not predicate():
        assert time.monotonic() - t0 < timeout_s, "not applied in time"
        time.sleep(0.02)


def test_mission_visits_points_and_records_results(client: TestClient) -> None:
    headers = lease(client)
    body = {
        "name": "two points",
        "points": [
            {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75, "dwell_s": 0.5},
            {"wall": "inner_hull", "u_m": 1.05, "v_m": 0.6, "dwell_s": 0.5},
        ],
    }
    r = client.post("/api/missions", json=body, headers=headers)
    assert r.status_code == 201, r.text
    mission_id = r.json()["id"]
    t0 = time.monotonic()
    while time.monotonic() - t0 < 40:
        client.post("/api/lease/heartbeat", headers=headers)
        mission = client.get(f"/api/missions/{mission_id}").json()
        if mission["state"] in ("done", "failed", "cancelled"):
            break
        time.sleep(0.5)
    assert mission["state"] == "done", mission
    results = mission["results"]
    assert [r["state"] for r in results] == ["reached", "reached"]
    assert all(r["within_small_stroke"] for r in results)
    bad = {
        "points": [
            {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75},
            {"wall": "ceiling", "u_m": 0.1, "v_m": 2.9},
        ]
    }
    r = client.post("/api/missions", json=bad, headers=headers)
    assert r.status_code == 422 and "point 1" in r.json()["detail"]
    assert client.get("/api/missions/nope").status_code == 404


def test_runs_are_recorded_and_a_critical_alarm_dumps_its_last_seconds(tmp_path: Path) -> None:
    from server.report import render_report

    settings = Settings(
        data_dir=tmp_path, token=TOKEN, record=True, scene=False, allowed_hosts=["testserver"]
    )
    with TestClient(create_app(settings)) as c:
        headers = lease(c)
        c.post(
            "/api/setpoint", json={"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}, headers=headers
        )
        wait_for(c, lambda s: s["stage"] == "compliant", 20.0)
        c.post("/api/sim/fault", json={"kind": "overload", "servo": 3}, headers=headers)
        wait_for(c, lambda s: any(a["kind"] == "overload" for a in s["alarms"]))
        time.sleep(1.5)
    recordings = tmp_path / "recordings"
    runs = sorted(recordings.glob("run-*.mcap"))
    dumps = sorted(recordings.glob("alarm-*.mcap"))
    assert runs and runs[0].stat().st_size > 10_000
    assert dumps, list(recordings.iterdir())
    figures = render_report(runs[0], tmp_path / "report")
    assert len(figures) == 6 and all(f.stat().st_size > 5_000 for f in figures)


def test_root_leads_somewhere_useful(client: TestClient) -> None:
    r = client.get("/", follow_redirects=False)
    assert r.status_code in (200, 307)
    assert client.get("/", follow_redirects=True).status_code == 200


def test_a_foreign_host_header_is_refused(client: TestClient) -> None:
    """DNS rebinding: a page on evil.example resolving to 127.0.0.1 sends its own Host."""
    r = client.get("/api/health", headers={"Host": "evil.example"})
    assert r.status_code == 400
    assert r.headers["content-type"] == "application/problem+json"
    assert "evil.example" in r.json()["detail"]


def test_confirming_a_proposal_needs_it_to_be_the_latest(tmp_path: Path) -> None:
    """A confirmation names the proposal the operator saw: accepted while it is the latest
    and the point matches; refused (409, nothing sent) once a newer click replaced it."""
    settings = Settings(
        data_dir=tmp_path, token=TOKEN, record=False, scene=True, viser_port=free_port()
    )
    settings.allowed_hosts.append("testserver")
    with TestClient(create_app(settings)) as c:
        desk = c.app.state.console.scene.proposals  # type: ignore[attr-defined]
        headers = lease(c)
        first = desk.propose("inner_hull", 0.9, 0.75)
        body = {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75, "proposal_id": first.id}
        r = c.post("/api/setpoint", json=body, headers=headers)
        assert r.status_code == 202, r.text
        wrong_point = {**body, "u_m": 1.0}
        r = c.post("/api/setpoint", json=wrong_point, headers=headers)
        assert r.status_code == 409 and "not the point of proposal" in r.json()["detail"]
        second = desk.propose("inner_hull", 1.0, 0.7)
        r = c.post("/api/setpoint", json=body, headers=headers)
        assert r.status_code == 409 and f"now #{second.id}" in r.json()["detail"]
        assert c.get("/api/state").json()["setpoint"]["id"] == "sp-1"  # nothing new sent


@pytest.mark.parametrize("freeze_heap", [True, False])
def test_serve_freezes_the_heap_before_the_loop_starts_and_unfreezes_at_shutdown(
    tmp_path: Path, freeze_heap: bool
) -> None:
    """``roboship serve`` (``freeze_heap``) collects and freezes what the start-up built,
    so that the collector's full passes, which hold the GIL while they walk the heap,
    walk only what came since; the lifespan's end unfreezes it. An app built without it
    (the tests' own) leaves the collector as it was."""
    import gc

    settings = Settings(
        data_dir=tmp_path, token=TOKEN, record=False, scene=False, allowed_hosts=["testserver"]
    )
    assert gc.get_freeze_count() == 0
    try:
        with TestClient(create_app(settings, freeze_heap=freeze_heap)) as c:
            assert c.get("/api/health").status_code == 200
            frozen = gc.get_freeze_count()
        if freeze_heap:
            assert frozen > 10_000  # the models, the modules, the app
        else:
            assert frozen == 0
        assert gc.get_freeze_count() == 0
    finally:
        gc.unfreeze()
