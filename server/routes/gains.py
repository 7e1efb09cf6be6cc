"""The controller's gains: read (open), replace (token and lease)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from fastapi import APIRouter

from controller.impedance import Gains, StageGains, gains_for
from controller.spatial import SpringStiffness
from server.console import ConsoleDep, Controlling
from server.loop import SetGains
from server.routes._common import LEASE, OPEN, as_list
from server.schemas import GainsModel, StageGainsModel

router = APIRouter(tags=["gains"])


def _gains_model(g: Gains) -> GainsModel:
    def stage(s: StageGains) -> StageGainsModel:
        return StageGainsModel(
            k_t_n_m=float(s.spring.K_t[0, 0]),
            k_o_nm_rad=float(s.spring.K_o[0, 0]),
            damping_nm_s_rad=as_list(s.damping_nm_s_rad),
            integral=as_list(s.integral),
        )

    return GainsModel(
        mode=g.mode,
        free=stage(g.free),
        compliant=stage(g.compliant),
        integral_enabled=g.integral_enabled,
        gravity_compensation=g.gravity_compensation,
        torque_limit_nm=as_list(g.torque_limit_nm),
    )


@router.get("/gains", response_model=GainsModel, responses=OPEN)
def get_gains(console: ConsoleDep) -> GainsModel:
    """The gains in use."""
    return _gains_model(console.loop.gains)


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

    def stage(m: StageGainsModel) -> StageGains:
        return StageGains(
            spring=SpringStiffness.diagonal(m.k_t_n_m, m.k_o_nm_rad),
            damping_nm_s_rad=np.asarray(m.damping_nm_s_rad),
            integral=np.asarray(m.integral),
        )

    gains = replace(
        base,
        free=stage(body.free),
        compliant=stage(body.compliant),
        integral_enabled=body.integral_enabled,
        gravity_compensation=body.gravity_compensation,
        torque_limit_nm=np.asarray(body.torque_limit_nm),
    )
    console.loop.submit(SetGains(gains=gains))
    return _gains_model(gains)
