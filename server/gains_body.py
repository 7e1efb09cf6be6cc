"""The gains as ``GET``/``PUT /api/gains`` carry them (:class:`server.schemas.GainsModel`),
and back: one conversion for the API and for ``campaign --sweep`` (whose keys are the
body's field names, e.g. ``free.k_t_n_m``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from controller.impedance import Gains, StageGains
from controller.spatial import SpringStiffness
from server.schemas import GainsModel, StageGainsModel


def _as_list(values: np.ndarray) -> list[float]:
    """As the API gives vectors: floats rounded to 1e-6."""
    return [round(float(x), 6) for x in np.asarray(values).ravel()]


def gains_model(g: Gains) -> GainsModel:
    """``g`` as the API body."""

    def stage(s: StageGains) -> StageGainsModel:
        return StageGainsModel(
            k_t_n_m=float(s.spring.K_t[0, 0]),
            k_o_nm_rad=float(s.spring.K_o[0, 0]),
            damping_nm_s_rad=_as_list(s.damping_nm_s_rad),
            integral=_as_list(s.integral),
        )

    return GainsModel(
        mode=g.mode,
        free=stage(g.free),
        compliant=stage(g.compliant),
        integral_enabled=g.integral_enabled,
        gravity_compensation=g.gravity_compensation,
        torque_limit_nm=_as_list(g.torque_limit_nm),
    )


def gains_from_model(base: Gains, body: GainsModel) -> Gains:
    """``base`` with the body's fields (the rest, e.g. the optional terms, as in ``base``)."""

    def stage(m: StageGainsModel) -> StageGains:
        return StageGains(
            spring=SpringStiffness.diagonal(m.k_t_n_m, m.k_o_nm_rad),
            damping_nm_s_rad=np.asarray(m.damping_nm_s_rad),
            integral=np.asarray(m.integral),
        )

    return replace(
        base,
        free=stage(body.free),
        compliant=stage(body.compliant),
        integral_enabled=body.integral_enabled,
        gravity_compensation=body.gravity_compensation,
        torque_limit_nm=np.asarray(body.torque_limit_nm),
    )
