"""A mission's plan by carriage stop, as the API shows it (before and during the run)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from controller.stand import StopPlan
from hardware.carriage import SIM_CARRIAGE_SPEED_M_S
from server.mission_run import SETTLE_S

#: Per point beside its planned transit: the approach's integrate and compliant stages
#: to the latch, the release and the walk back to the rest pose [s] (a rough figure from
#: the campaign's times to latch; the plan says so).
POINT_OVERHEAD_S = 8.0
#: Per carriage move beside the travel: the park and the first plan at the new stop [s].
MOVE_OVERHEAD_S = 5.0


def plan_info(
    plan: StopPlan,
    dwell_s: Sequence[float],
    *,
    speed_m_s: float = SIM_CARRIAGE_SPEED_M_S,
    progress: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON-able plan (:class:`server.schemas.MissionPlanInfo`)."""

    def point_s(i: int) -> float:
        planned = plan.plan_time_s[i] or 0.0
        return planned + POINT_OVERHEAD_S + dwell_s[i] + SETTLE_S

    stops: list[dict[str, Any]] = []
    for stop in plan.stops_m:
        at = plan.points_at(stop)
        stops.append(
            {
                "carriage_m": stop,
                "points": list(at),
                "estimated_s": round(sum(point_s(i) for i in at), 1),
            }
        )
    moving = plan.travel_m / speed_m_s + plan.moves * MOVE_OVERHEAD_S
    return {
        "start_m": plan.start_m,
        "stops": stops,
        "moves": plan.moves,
        "travel_m": round(plan.travel_m, 3),
        "estimated_s": round(sum(float(s["estimated_s"]) for s in stops) + moving, 1),
        "refused": [
            {"index": i, "reason": r} for i, r in enumerate(plan.reasons) if plan.stop_of[i] is None
        ],
        "progress": progress,
    }
