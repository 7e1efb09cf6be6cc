"""The controller's gains: read (open), replace (token and lease)."""

from __future__ import annotations

from fastapi import APIRouter

from controller.impedance import gains_for
from server.console import ConsoleDep, Controlling
from server.gains_body import gains_from_model, gains_model
from server.loop import SetGains
from server.routes._common import LEASE, OPEN
from server.schemas import GainsModel

router = APIRouter(tags=["gains"])


@router.get("/gains", response_model=GainsModel, responses=OPEN)
def get_gains(console: ConsoleDep) -> GainsModel:
    """The gains in use."""
    return gains_model(console.loop.gains)


@router.put("/gains", response_model=GainsModel, responses=LEASE)
def put_gains(body: GainsModel, console: Controlling) -> GainsModel:
    """New gains (validated), applied between two ticks."""
    # The optional terms (avoidance, redundancy, load sharing) are not in this body: they
    # stay as the console runs them (a new mode takes the console's settings for them).
    current = console.loop.gains
    if body.mode == current.mode:
        base = current
    else:
        settings = console.settings
        base = gains_for(
            body.mode,
            avoidance=settings.avoidance,
            redundancy=settings.redundancy,
            load_sharing=settings.load_sharing,
        )

    gains = gains_from_model(base, body)
    console.loop.submit(SetGains(gains=gains))
    return gains_model(gains)
