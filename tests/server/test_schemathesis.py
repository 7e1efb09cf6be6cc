"""Schemathesis against the console's own OpenAPI: no input makes the server fail (5xx),
and every answer is one the document declares — its status, its media type
(``application/problem+json`` for errors), its schema and its headers.

Runs with the token and a fresh lease, so generated commands reach the loop too.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from server.app import create_app
from server.settings import Settings

TOKEN = "fuzz-token-0123456789ab"
_DATA = Path(tempfile.gettempdir()) / f"roboship-fuzz-{os.getpid()}"
_app = create_app(
    Settings(data_dir=_DATA, token=TOKEN, record=False, allowed_hosts=["testserver", "localhost"])
)
schema = schemathesis.openapi.from_asgi("/openapi.json", _app)


@pytest.fixture(scope="module")
def live() -> Iterator[dict[str, str]]:
    with TestClient(_app) as client:
        lease = client.post(
            "/api/lease", json={"holder": "fuzz"}, headers={"Authorization": f"Bearer {TOKEN}"}
        ).json()["lease_id"]
        yield {"Authorization": f"Bearer {TOKEN}", "X-Lease": lease}


@schema.parametrize()
@settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_input_breaks_the_server(case: schemathesis.Case, live: dict[str, str]) -> None:
    if case.path == "/api/lease" and case.method in ("DELETE",):
        pytest.skip("releasing the fuzzer's own lease only makes the rest 409")
    response = case.call(headers=live)
    case.validate_response(response, checks=CHECKS)


#: The server never fails, and the OpenAPI document is true of every answer.
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    response_headers_conformance,
]


def test_every_operation_declares_its_errors_as_problem_details() -> None:
    """Each route's error statuses are in the document, as ``application/problem+json``
    with the Problem schema; commands declare 401 and the bearer scheme."""
    spec = _app.openapi()
    assert spec["components"]["securitySchemes"]["ConsoleToken"] == {
        "type": "http",
        "scheme": "bearer",
        "description": spec["components"]["securitySchemes"]["ConsoleToken"]["description"],
    }
    for path, operations in spec["paths"].items():
        for method, op in operations.items():
            name = f"{method.upper()} {path}"
            ok = [c for c in op["responses"] if c.startswith("2")]
            assert ok, name
            for code in ok:
                content = op["responses"][code]["content"]
                media = (
                    "application/schema+json"
                    if path.startswith("/api/schema/")
                    else "text/html"  # a mission's report, one self-contained document
                    if path == "/api/missions/{mission_id}/report"
                    else "text/csv"
                    if path.endswith("/report.csv")
                    else "application/octet-stream"  # a recording, the MCAP file itself
                    if path == "/api/recordings/{name}"
                    else "image/png"  # a recording's report figure
                    if "/figures/" in path
                    else "application/json"
                )
                assert content[media]["schema"], name
            errors = {c: r for c, r in op["responses"].items() if c[0] in "45"}
            if not path.startswith("/api/schema/"):
                assert errors, name
            for code, answer in errors.items():
                assert list(answer["content"]) == ["application/problem+json"], (name, code)
                ref = answer["content"]["application/problem+json"]["schema"]["$ref"]
                assert ref.endswith("/Problem"), (name, code)
            if op.get("security"):
                assert "401" in errors, name
