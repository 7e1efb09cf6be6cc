"""A mission's inspection results (open, like the mission itself): the records as JSON,
and the report as one self-contained HTML document or as CSV of the points."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, status
from fastapi.responses import HTMLResponse, Response

from server.console import ConsoleDep
from server.errors import PROBLEM_MEDIA_TYPE, ApiProblem
from server.inspection import InspectionRecord, records_from_dicts
from server.inspection_report import render_csv, render_html
from server.missions import Mission, MissionNotFoundError
from server.routes._common import OPEN, problems
from server.schemas import InspectionRecordInfo

router = APIRouter(tags=["missions"])

#: The error answers of the routes that answer HTML or CSV: FastAPI files a ``responses=``
#: model under the route's own media type (``create_app`` moves only JSON ones), so the
#: problem details are declared as what they are here.
_DOC_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {
        "description": answer["description"],
        "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}},
    }
    for code, answer in {**OPEN, **problems(404)}.items()
}


def _load(console: ConsoleDep, mission_id: str) -> tuple[Mission, list[InspectionRecord]]:
    mission = console.store.get(mission_id)
    try:
        if mission is None:
            raise MissionNotFoundError(mission_id)
        rows = console.store.inspections(mission_id)
    except MissionNotFoundError:
        raise ApiProblem(
            status.HTTP_404_NOT_FOUND,
            f"no mission {mission_id!r}: GET /api/missions lists the missions",
        ) from None
    return mission, records_from_dicts(rows)


@router.get(
    "/missions/{mission_id}/inspections",
    response_model=list[InspectionRecordInfo],
    responses={**OPEN, **problems(404)},
)
def mission_inspections(mission_id: str, console: ConsoleDep) -> list[InspectionRecordInfo]:
    """The inspection record of every point with a verdict, by point index: where it is
    (tank frame, wall, u, v), the carriage, the joints at the latch, the errors, the time
    per stage, the result (latched, refused, stalled, faulted) and the alarms."""
    _, records = _load(console, mission_id)
    return [InspectionRecordInfo.model_validate(r.to_dict()) for r in records]


@router.get(
    "/missions/{mission_id}/report",
    response_class=HTMLResponse,
    responses=_DOC_ERRORS,
)
def mission_report(mission_id: str, console: ConsoleDep) -> HTMLResponse:
    """The mission's report: one HTML document that needs no network (figures as inline
    SVG, the points' CSV as a ``data:`` link). ``roboship report --mission ID`` writes the
    same offline."""
    mission, records = _load(console, mission_id)
    return HTMLResponse(
        render_html(mission, records, console.tank),
        headers={"Content-Disposition": f'inline; filename="mission-{mission.id}.html"'},
    )


@router.get(
    "/missions/{mission_id}/report.csv",
    response_class=Response,
    responses={
        200: {
            "content": {"text/csv": {"schema": {"type": "string"}}},
            "description": "the points, one row each (columns: "
            "server.inspection_report.CSV_COLUMNS)",
        },
        **_DOC_ERRORS,
    },
)
def mission_report_csv(mission_id: str, console: ConsoleDep) -> Response:
    """The mission's points as CSV (one row per point with a verdict)."""
    mission, records = _load(console, mission_id)
    return Response(
        render_csv(records),
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="mission-{mission.id}.csv"'},
    )
