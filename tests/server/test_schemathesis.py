"""Schemathesis against the console's own OpenAPI: no input makes the server fail (5xx).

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
    case.validate_response(response, checks=[not_a_server_error])
