"""Hostile JSON reaches no 500 on any route (issue 12, items 2 and 3).

Every operation of the app's own OpenAPI is called, so a new route is covered
without touching this file: each float or integer field of its body in turn gets
``NaN``, ``Infinity``, ``-Infinity`` and ``1e999`` as raw JSON literals, each
string field a lone surrogate (``"\\ud800"`` as a JSON escape), and every route
(with or without a body) gets whole bodies that are not strict JSON. The answer
must be a 422 in strict, UTF-8 JSON that names the field, and nothing may have
reached the loop. Against a real app: the lifespan runs the loop thread on the
simulator.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.errors import STOP_PATHS
from server.settings import Settings

TOKEN = "hostile-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
JSON = {"content-type": "application/json"}
HOLE = "@@hostile@@"

NUMBER_LITERALS = ("NaN", "Infinity", "-Infinity", "1e999", "-1e999")
STRING_LITERALS = ('"\\ud800"', '"wall\\udfff"', '"\\udc00\\ud800"')
#: Whole bodies that are not strict JSON, for every route (raw bytes as sent).
WHOLE_BODIES: tuple[bytes, ...] = (
    b"NaN",
    b"-Infinity",
    b"1e999",
    b'"\\ud800"',
    b'{"\\ud800": 1}',
    b'{"reason": "\\ud800"}',
    b'{"wall": "\xed\xa0\x80"}',  # a surrogate encoded in bytes (CESU-8): not UTF-8
    b"\xff\xfe\x00{",
    b'{"a": 1' + b"0" * 5000 + b"}",  # an integer too long to convert
    b"[" * 50_000,  # nested too deeply to decode
    b'{"u_m": 0.5, "u_m": NaN}',
)


@pytest.fixture(scope="module")
def app_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("hostile"),
        token=TOKEN,
        record=False,
        scene=False,
        allowed_hosts=["testserver"],
    )
    # raise_server_exceptions=False: a 500 must come back as a 500, for the asserts.
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        yield client


@pytest.fixture(scope="module")
def lease_id(app_client: TestClient) -> str:
    r = app_client.post("/api/lease", json={"holder": "hostile-test"}, headers=AUTH)
    assert r.status_code == 201, r.text
    return str(r.json()["lease_id"])


@pytest.fixture
def headers(app_client: TestClient, lease_id: str) -> dict[str, str]:
    """The token and the module's lease, kept fresh (the cases outlast its 10 s TTL on a
    busy machine)."""
    h = {**AUTH, "X-Lease": lease_id}
    r = app_client.post("/api/lease/heartbeat", headers=h)
    assert r.status_code == 200, r.text
    return h


# --- the routes and their bodies, from the OpenAPI --------------------------------------------


def _resolve(schema: dict[str, Any], spec: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[-1]
        schema = spec["components"]["schemas"][name]
    return schema


def _example(
    schema: dict[str, Any], spec: dict[str, Any], path: list[str | int], holes: list[Any]
) -> Any:
    """A body for ``schema`` with every field present; ``holes`` gets each leaf's path and
    JSON type (``number`` for floats and integers, ``string``)."""
    schema = _resolve(schema, spec)
    for key in ("anyOf", "oneOf"):
        if key in schema:
            options = [o for o in schema[key] if _resolve(o, spec).get("type") != "null"]
            return _example(options[0], spec, path, holes)
    kind = schema.get("type")
    if kind == "object" or "properties" in schema:
        return {
            name: _example(sub, spec, [*path, name], holes)
            for name, sub in schema.get("properties", {}).items()
        }
    if kind == "array":
        n = max(int(schema.get("minItems", 1)), 1)
        return [_example(schema.get("items", {}), spec, [*path, i], holes) for i in range(n)]
    if kind in ("number", "integer"):
        holes.append((path, "number"))
        lo = schema.get("minimum", schema.get("exclusiveMinimum", 0))
        return lo + 1 if kind == "integer" else lo + 0.25
    if kind == "string":
        holes.append((path, "string"))
        if "enum" in schema:
            return schema["enum"][0]
        if "const" in schema:
            return schema["const"]
        return "x" * max(int(schema.get("minLength", 1)), 1)
    if kind == "boolean":
        return True
    return None


def _with_hole(body: Any, path: list[str | int]) -> str:
    """``body`` as JSON text with the leaf at ``path`` replaced by :data:`HOLE`."""
    copy = json.loads(json.dumps(body))
    node = copy
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = HOLE
    return json.dumps(copy)


def _operations() -> list[tuple[str, str, dict[str, Any]]]:
    """(method, URL, operation) of every route of a freshly built app (none started)."""
    app = create_app(Settings(token=TOKEN, record=False, scene=False))
    spec = app.openapi()
    out = []
    for template, ops in spec["paths"].items():
        for method, op in ops.items():
            url = template
            for p in op.get("parameters", []):
                if p["in"] == "path":
                    value = "1" if _resolve(p["schema"], spec).get("type") == "integer" else "x"
                    url = url.replace("{" + p["name"] + "}", value)
            out.append((method.upper(), url, op))
    return out


SPEC = create_app(Settings(token=TOKEN, record=False, scene=False)).openapi()
ALL_OPERATIONS = _operations()
#: The stops are never refused for their body: they have their own test below.
OPERATIONS = [op for op in ALL_OPERATIONS if op[1] not in STOP_PATHS]


def _field_cases() -> list[Any]:
    cases = []
    for method, url, op in OPERATIONS:
        content = op.get("requestBody", {}).get("content", {}).get("application/json")
        if content is None:
            continue
        holes: list[Any] = []
        body = _example(content["schema"], SPEC, [], holes)
        for path, kind in holes:
            for literal in NUMBER_LITERALS if kind == "number" else STRING_LITERALS:
                text = _with_hole(body, path).replace(json.dumps(HOLE), literal)
                name = f"{method} {url} {'.'.join(map(str, path))}={literal}"
                cases.append(pytest.param(method, url, text.encode(), path, id=name))
    return cases


FIELD_CASES = _field_cases()


def _strict_json(response: Any) -> Any:
    """The response body, decoded as strict JSON from strict UTF-8 (raises otherwise)."""

    def refuse(literal: str) -> None:
        raise ValueError(f"{literal} in a response")

    text = response.content.decode("utf-8")  # strict: no lone surrogates either
    return json.loads(text, parse_constant=refuse)


def _assert_clear_422(response: Any) -> list[dict[str, Any]]:
    """A 422 problem (RFC 9457): a sentence in ``detail``, each problem in ``errors``."""
    assert response.status_code == 422, (response.status_code, response.text[:300])
    assert response.headers["content-type"] == "application/problem+json"
    body = _strict_json(response)
    assert body["status"] == 422 and body["title"] and body["type"]
    assert isinstance(body["detail"], str) and len(body["detail"]) > 10
    errors = body["errors"]
    assert isinstance(errors, list) and errors
    for problem in errors:
        assert isinstance(problem["msg"], str) and len(problem["msg"]) > 10
        assert problem["loc"][0] == "body"
    return errors


# --- the tests --------------------------------------------------------------------------------


def test_the_enumeration_covers_every_route_and_every_body_field() -> None:
    """The generator is not vacuous: all routes, and the fields we know, are in the cases."""
    routes = {(m, u) for m, u, _ in ALL_OPERATIONS}
    assert {("POST", p) for p in STOP_PATHS} <= routes
    assert {("POST", "/api/setpoint"), ("PUT", "/api/gains"), ("POST", "/api/sim/fault")} <= routes
    assert len(routes) >= 20
    ids = " ".join(str(c.id) for c in FIELD_CASES)
    for field in ("u_m", "p_world_m.2", "free.damping_nm_s_rad.5", "points.0.dwell_s", "holder"):
        assert re.search(rf"\s{re.escape(field)}=", " " + ids), field
    assert len(FIELD_CASES) > 200


@pytest.mark.parametrize(("method", "url", "body", "path"), FIELD_CASES)
def test_a_non_finite_number_or_a_lone_surrogate_in_any_field_is_a_clear_422(
    app_client: TestClient,
    headers: dict[str, str],
    method: str,
    url: str,
    body: bytes,
    path: list[str | int],
) -> None:
    r = app_client.request(method, url, content=body, headers={**headers, **JSON})
    errors = _assert_clear_422(r)
    assert errors[0]["loc"] == ["body", *path], errors
    assert any(word in errors[0]["msg"] for word in ("finite number", "surrogate"))
    assert r.json()["field"] == ".".join(map(str, path))


@pytest.mark.parametrize("body", WHOLE_BODIES, ids=lambda b: repr(b[:24]))
@pytest.mark.parametrize(("method", "url"), [(m, u) for m, u, _ in OPERATIONS])
def test_a_body_that_is_not_strict_json_is_a_clear_422_on_every_route(
    app_client: TestClient, headers: dict[str, str], method: str, url: str, body: bytes
) -> None:
    for extra in (JSON, {"content-type": "application/merge-patch+json"}, {}):
        h = {k: v for k, v in {**headers, **extra}.items()}
        r = app_client.request(method, url, content=body, headers=h)
        _assert_clear_422(r)


@pytest.mark.parametrize(
    ("content_type", "body"),
    [("text/plain", b"\xff\xfe\x00"), ("application/octet-stream", b"\xed\xa0\x80NaN")],
)
def test_a_body_of_another_content_type_is_a_422_that_echoes_no_raw_bytes(
    app_client: TestClient, headers: dict[str, str], content_type: str, body: bytes
) -> None:
    """Not JSON at all: FastAPI hands the raw bytes to validation; the 422 must not try to
    echo them (they are not UTF-8)."""
    r = app_client.post(
        "/api/setpoint", content=body, headers={**headers, "content-type": content_type}
    )
    errors = _assert_clear_422(r)
    assert all("input" not in problem for problem in errors)


@pytest.mark.parametrize(
    "body",
    [
        {"kind": "overload", "servo": -0.0},
        {"kind": "overload", "servo": 1.0},
        {"kind": "overload", "servo": True},
        {"kind": "overload", "servo": "1"},
        {"kind": "overload", "servo": 7},
        {"kind": "overload", "servo": -1},
        {"kind": "overload", "servo": 2, "value": 3.0},
        {"kind": "voltage", "value": 1e308},
        {"kind": "voltage", "value": -1.0},
        {"kind": "voltage", "value": 25.6},
        {"kind": "overheat", "servo": 6, "value": 1e308},
        {"kind": "overheat", "servo": 6, "value": 120.5},
        {"kind": "overheat", "servo": 6, "value": -21.0},
    ],
    ids=json.dumps,
)
def test_fault_values_outside_their_physical_range_are_refused_and_reach_no_servo(
    app_client: TestClient, headers: dict[str, str], body: dict[str, Any]
) -> None:
    r = app_client.post("/api/sim/fault", json=body, headers=headers)
    errors = _assert_clear_422(r)
    field = errors[0]["loc"][-1]
    assert field in ("servo", "value"), errors
    if field == "value" and body["kind"] != "overload":
        assert re.search(r"\[(0, 25\.5\] V|-20, 120\] °C)", errors[0]["msg"]), errors


def test_fault_values_in_range_are_accepted_and_act(tmp_path: Path) -> None:
    """Its own app: the overheat it injects stops the loop (protective stop)."""
    settings = Settings(
        data_dir=tmp_path, token=TOKEN, record=False, scene=False, allowed_hosts=["testserver"]
    )
    with TestClient(create_app(settings)) as client:
        r = client.post("/api/lease", json={"holder": "fault-test"}, headers=AUTH)
        h = {**AUTH, "X-Lease": r.json()["lease_id"]}
        r = client.post(
            "/api/sim/fault", json={"kind": "overheat", "servo": 6, "value": 95.0}, headers=h
        )
        assert r.status_code == 202, r.text
        r = client.post("/api/sim/fault", json={"kind": "voltage", "value": 20.0}, headers=h)
        assert r.status_code == 202, r.text
        state = _wait_state(
            client,
            lambda s: (
                s["servos"] is not None
                and s["servos"][6]["torque_limit"] == 0.0
                and s["servos"][0]["voltage_v"] > 16.0
            ),
        )
        assert state["servos"][6]["temperature_c"] >= 90


def test_nothing_hostile_reached_the_loop_or_the_stores(
    app_client: TestClient, headers: dict[str, str]
) -> None:
    """Run after the hostile cases (file order): no setpoint, no mission, no stop, the lease
    unchanged, and every servo still has its torque."""
    state = _wait_state(app_client, lambda s: s["q_rad"] is not None)
    assert state["setpoint"] is None
    assert state["loop"]["state"] == "running", state["loop"]
    assert all(s["torque_limit"] == 1.0 for s in state["servos"]), state["servos"]
    missions = app_client.get("/api/missions", headers=headers)
    assert missions.status_code == 200 and _strict_json(missions) == []
    lease = app_client.get("/api/lease", headers=headers)
    assert lease.status_code == 200 and lease.json()["holder"] == "hostile-test"
    assert app_client.get("/api/health").status_code == 200


def test_the_strict_decoder_names_each_problem() -> None:
    from server.errors import json_body_problems

    problems = json_body_problems(b'{"a": [1, NaN, {"b": "\\ud83d"}], "c": 1e400}')
    assert [p["loc"] for p in problems] == [["body", "a", 1], ["body", "a", 2, "b"], ["body", "c"]]
    assert json_body_problems(b'{"a": [1.5, "\\ud83d\\ude00"], "b": null}') == []


def _wait_state(client: TestClient, predicate: Any, timeout_s: float = 10.0) -> dict[str, Any]:
    import time

    t0 = time.monotonic()
    state: dict[str, Any] = {}
    while time.monotonic() - t0 < timeout_s:
        r = client.get("/api/state")
        if r.status_code == 200:
            state = r.json()
            if predicate(state):
                return state
        time.sleep(0.05)
    raise AssertionError(f"condition not met in {timeout_s} s; last {state.get('loop')}")


@pytest.mark.parametrize("path", sorted(STOP_PATHS))
def test_a_stop_is_never_refused_for_its_body(tmp_path: Path, path: str) -> None:
    """Whatever the body (none of the hostile ones, a wrong type, a lone surrogate), the
    stop goes through with the default reason, and the frame stays strict UTF-8 JSON."""
    settings = Settings(
        data_dir=tmp_path, token=TOKEN, record=False, scene=False, allowed_hosts=["testserver"]
    )
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        _wait_state(client, lambda s: s["q_rad"] is not None)
        for body in (*WHOLE_BODIES, b'{"reason": 7}', b'{"reason": "' + b"x" * 300 + b'"}'):
            for extra in (JSON, {}):
                r = client.post(path, content=body, headers={**AUTH, **extra})
                assert r.status_code == 202, (body[:30], r.text[:200])
        state = _wait_state(client, lambda s: s["loop"]["state"] != "running")
        assert state["loop"]["state"] in ("protective_stop", "estop_parking", "estopped")
        alarms = _strict_json(client.get("/api/alarms"))["history"]
        assert any("stop: operator" in a["message"] for a in alarms), alarms
