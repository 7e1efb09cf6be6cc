"""``GET /api/schema/state`` and ``/api/schema/events``: the wire's JSON Schemas.

A client (the page's tests, a mission planner, Foxglove) reads what a state frame and a
loop event contain from here rather than from the code (:mod:`server.wire`). Open, like
every ``GET``: no token.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from server.wire import event_schema, state_schema

router = APIRouter(prefix="/api", tags=["schema"])


class SchemaResponse(JSONResponse):
    """A JSON Schema document, sent with its own media type (as the OpenAPI says)."""

    media_type = "application/schema+json"


_SCHEMA_DOC: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "A JSON Schema (draft 2020-12)",
        "content": {"application/schema+json": {"schema": {"type": "object"}}},
    }
}


@router.get("/schema/state", response_class=SchemaResponse, responses=_SCHEMA_DOC)
def schema_state() -> dict[str, Any]:
    """The JSON Schema of a state frame (``/ws/state``, ``GET /api/state``, the
    recording's ``/state``)."""
    return state_schema()


@router.get("/schema/events", response_class=SchemaResponse, responses=_SCHEMA_DOC)
def schema_events() -> dict[str, Any]:
    """The JSON Schema of a loop event (``/ws/state?events=true`` inside
    ``{"type": "event", "event": ...}``, the recording's ``/events``): a union
    discriminated on ``type``."""
    return event_schema()
