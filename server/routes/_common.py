"""What several routers share: the declared error answers, vectors as lists, the servo
check before motion."""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import status

from server.console import Console
from server.errors import ApiProblem
from server.schemas import Problem

_WHY: dict[int, str] = {
    400: "Refused by the console (the detail says why)",
    401: "No console token, or a wrong one (``WWW-Authenticate: Bearer``)",
    404: "No such resource",
    409: "Refused in this state: the lease, the loop or a servo (the detail says which)",
    422: "The body or a parameter is not valid, or the body is not strict JSON",
    503: "Not ready: the loop has not ticked yet",
}


def problems(*codes: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` for the error statuses a route can answer, all problem details
    (``create_app`` declares them as ``application/problem+json``)."""
    return {code: {"model": Problem, "description": _WHY[code]} for code in codes}


#: Every route: a body that is not strict JSON is a 422, whatever the route.
OPEN = problems(422)
#: Routes that need the token.
TOKEN = problems(401, 422)
#: Routes that need the token and the lease.
LEASE = problems(401, 409, 422)


def as_list(a: Any) -> list[float]:
    """A vector or matrix as a flat list of floats (rounded to 1e-6)."""
    return [round(float(x), 6) for x in np.asarray(a).ravel()]


def refuse_if_blocked(console: Console, what: str) -> None:
    """409 while a servo cannot hold the arm (the latest snapshot's ``resume_blockers``);
    the loop checks again when the command arrives."""
    snap = console.loop.latest()
    if snap is None or not snap.resume_blockers:
        return
    names = ", ".join(b.servo for b in snap.resume_blockers)
    raise ApiProblem(
        status.HTTP_409_CONFLICT,
        f"{what}: a servo cannot hold the arm ({names}). "
        + "; ".join(b.sentence for b in snap.resume_blockers),
        kind="servo-blocked",
        extra={"servos": [b.servo for b in snap.resume_blockers]},
    )


def measured_q(console: Console) -> np.ndarray:
    """The joint angles of the latest tick's reading, to plan from; 503 before the loop
    has read the arm (or while the bus does not answer)."""
    snap = console.loop.latest()
    if snap is None or snap.reading is None:
        raise ApiProblem(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            "no joint reading yet to plan from (the loop has not read the arm); try again",
            kind="not-ready",
        )
    return np.array(snap.reading.q_rad, dtype=np.float64)
