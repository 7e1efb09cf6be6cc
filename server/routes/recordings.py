"""The recordings (open, like the state they hold): the list with sizes, durations and
alarm dumps, a download, and the report's figures (``roboship report FILE``)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, status
from fastapi.responses import FileResponse

from server.console import Console, ConsoleDep
from server.errors import PROBLEM_MEDIA_TYPE, ApiProblem
from server.recordings import RecordingIndex, RecordingNotFoundError
from server.routes._common import OPEN, problems
from server.schemas import RecordingInfoModel, RecordingReport

router = APIRouter(tags=["recordings"])

_FILE_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {
        "description": answer["description"],
        "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}},
    }
    for code, answer in {**OPEN, **problems(404)}.items()
}


def _index(console: Console) -> RecordingIndex:
    if console.recordings is None:
        data = console.settings.data_dir
        console.recordings = RecordingIndex(data / "recordings", data / "reports")
    return console.recordings


def _not_found(exc: Exception) -> ApiProblem:
    return ApiProblem(status.HTTP_404_NOT_FOUND, str(exc))


@router.get("/recordings", response_model=list[RecordingInfoModel], responses=OPEN)
def list_recordings(console: ConsoleDep) -> list[RecordingInfoModel]:
    """Every recording, newest first: run files (``run-<UTC>.mcap``, one per console start
    or restart of the recorder) and alarm dumps (``alarm-<id>-<UTC>.mcap``: the seconds
    before a critical alarm), with size, duration and whether it was closed cleanly."""
    live = console.recorder.path if console.recorder is not None else None
    if console.recorder is not None and not console.recorder.running:
        live = None
    return [RecordingInfoModel.model_validate(r.to_dict()) for r in _index(console).list(live)]


@router.get(
    "/recordings/{name}",
    response_class=FileResponse,
    responses={
        200: {
            "content": {"application/octet-stream": {"schema": {"type": "string"}}},
            "description": "the MCAP file (Foxglove opens it)",
        },
        **_FILE_ERRORS,
    },
)
def download_recording(name: str, console: ConsoleDep) -> FileResponse:
    """The MCAP file itself (the one being written is sent as far as it is on disk)."""
    try:
        path = _index(console).path(name)
    except RecordingNotFoundError as exc:
        raise _not_found(exc) from None
    return FileResponse(path, media_type="application/octet-stream", filename=name)


@router.post(
    "/recordings/{name}/report",
    response_model=RecordingReport,
    responses={**OPEN, **problems(400, 404)},
)
def make_report(name: str, console: ConsoleDep) -> RecordingReport:
    """The report's figures of a recording (``roboship report FILE``: position and
    orientation errors, stages, integral action, torques), made once and kept while the
    file does not change; each figure at ``GET /api/recordings/{name}/figures/{figure}``."""
    index = _index(console)
    try:
        result = index.report(name)
    except RecordingNotFoundError as exc:
        raise _not_found(exc) from None
    except ValueError as exc:
        raise ApiProblem(status.HTTP_400_BAD_REQUEST, str(exc)) from None
    return RecordingReport(
        name=name,
        figures=[f"/api/recordings/{name}/figures/{f}" for f in result["figures"]],
        notes=result["notes"],
        snapshots=result["snapshots"],
        complete=result["complete"],
    )


@router.get(
    "/recordings/{name}/figures/{figure}",
    response_class=FileResponse,
    responses={
        200: {"content": {"image/png": {"schema": {"type": "string"}}}, "description": "PNG"},
        **_FILE_ERRORS,
    },
)
def report_figure(name: str, figure: str, console: ConsoleDep) -> FileResponse:
    """One figure made by ``POST /api/recordings/{name}/report``."""
    try:
        path = _index(console).figure(name, figure)
    except RecordingNotFoundError as exc:
        raise _not_found(exc) from None
    return FileResponse(path, media_type="image/png")
