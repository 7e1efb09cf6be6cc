"""The control lease: who controls the arm (open); acquire, take over, heartbeat and
release (token)."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Header, status

from server.console import Authorized, Console, ConsoleDep
from server.routes._common import OPEN, TOKEN, problems
from server.schemas import LeaseInfo, LeaseRequest

router = APIRouter(tags=["lease"])
#: Refused when someone else holds it, or the id is not the current one (409).
_LEASE_ERRORS = {**TOKEN, **problems(409)}


def _lease_info(console: Console) -> LeaseInfo:
    lease = console.gate.current()
    if lease is None:
        return LeaseInfo(lease_id=None, holder=None, expires_in_s=None, fresh=False)
    return LeaseInfo(
        lease_id=None,
        holder=lease.holder,
        expires_in_s=round(lease.expires_at - time.monotonic(), 2),
        fresh=True,
    )


@router.get("/lease", response_model=LeaseInfo, responses=OPEN)
def get_lease(console: ConsoleDep) -> LeaseInfo:
    """Who controls the arm (the id is only given to the holder)."""
    return _lease_info(console)


@router.post(
    "/lease", status_code=status.HTTP_201_CREATED, response_model=LeaseInfo, responses=_LEASE_ERRORS
)
def acquire_lease(console: Authorized, body: LeaseRequest | None = None) -> LeaseInfo:
    """Take control if nobody holds a fresh lease; send heartbeats to keep it."""
    lease = console.gate.acquire((body or LeaseRequest()).holder)
    return LeaseInfo(
        lease_id=lease.lease_id,
        holder=lease.holder,
        expires_in_s=console.settings.lease_ttl_s,
        fresh=True,
    )


@router.post(
    "/lease/take", status_code=status.HTTP_201_CREATED, response_model=LeaseInfo, responses=TOKEN
)
def take_lease(console: Authorized, body: LeaseRequest | None = None) -> LeaseInfo:
    """Take control over from the current holder (logged; their commands stop working)."""
    lease = console.gate.take((body or LeaseRequest()).holder)
    return LeaseInfo(
        lease_id=lease.lease_id,
        holder=lease.holder,
        expires_in_s=console.settings.lease_ttl_s,
        fresh=True,
    )


@router.post("/lease/heartbeat", response_model=LeaseInfo, responses=_LEASE_ERRORS)
def heartbeat(console: Authorized, x_lease: Annotated[str | None, Header()] = None) -> LeaseInfo:
    """Keep the lease fresh (send at least every TTL/3)."""
    lease = console.gate.heartbeat(x_lease)
    return LeaseInfo(
        lease_id=lease.lease_id,
        holder=lease.holder,
        expires_in_s=console.settings.lease_ttl_s,
        fresh=True,
    )


@router.delete("/lease", response_model=LeaseInfo, responses=_LEASE_ERRORS)
def release_lease(
    console: Authorized, x_lease: Annotated[str | None, Header()] = None
) -> LeaseInfo:
    """Give control back."""
    console.gate.release(x_lease)
    return _lease_info(console)
