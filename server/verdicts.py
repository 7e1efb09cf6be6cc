"""The verdict on a mission's point, shared by the runner that gives it
(:mod:`server.mission_run`) and the inspection record built from it
(:mod:`server.inspection`): the outcome, the finding, the stage-time buckets."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any


class Outcome(StrEnum):
    """The verdict on one point."""

    REACHED = "reached"  #: latched on the wall within the margin, dwelt, released
    STALLED = "stalled"  #: the loop gave up on it (the cause in ``detail``)
    FAILED = "failed"  #: not latched in time, refused, stopped, or not resolvable


class Finding(StrEnum):
    """What a mission's point came to (compares equal to its string value)."""

    LATCHED = "latched"
    REFUSED = "refused"
    STALLED = "stalled"
    FAULTED = "faulted"


#: The stage-time buckets, in the order a point goes through them: waiting for the
#: planner, following the planned transit, the three stages of the law, latched on the
#: wall (the dwell), and holding (``hold``, or ``stalled`` after a stall verdict).
STAGE_KEYS = ("planning", "transit", "approach", "integrate", "compliant", "dwell", "hold")


@dataclass(frozen=True, kw_only=True)
class PointOutcome:
    """What happened at one point (the loop clock's times).

    Attributes:
        index: The point's index.
        outcome: The verdict.
        detail: Why, for a point that was not reached.
        t_start_s: When the point's setpoint was sent [s].
        t_end_s: When its verdict was given [s].
        time_to_margin_s: From the start to inside the 2 cm / 10° margin [s], or None.
        time_to_latch_s: From the start to the latch [s], or None.
        residual_m: Position error when the magnet latched [m] (inside the margin).
        orientation_error_deg: Orientation error then [deg].
        latch_offset_m: Tool distance from the wall point after the dwell [m] (the
            magnet pulls it onto the wall: larger than the residual).
        within_small_stroke: The latch point is within the small stroke's reach.
        alarms: Messages of the alarms raised or changed during the point.
        stalled: The stall verdict (the frame's ``stalled``), if any.
        finding: What the point came to for its inspection record
            (:class:`Finding`: latched, refused, stalled, faulted).
        q_rad: Joint angles [rad] at the latch (``q_at == "latch"``) or at the verdict.
        q_at: ``latch`` or ``verdict``.
        p_tool_world_m: The tool point then, tank frame [m].
        final_error_m: Position error at the verdict [m].
        stage_s: Time per stage bucket (:data:`STAGE_KEYS`) [s], each
            step's interval counted in the bucket its snapshot shows.
    """

    index: int
    outcome: Outcome
    detail: str = ""
    t_start_s: float = 0.0
    t_end_s: float = 0.0
    time_to_margin_s: float | None = None
    time_to_latch_s: float | None = None
    residual_m: float | None = None
    orientation_error_deg: float | None = None
    latch_offset_m: float | None = None
    within_small_stroke: bool | None = None
    alarms: tuple[str, ...] = ()
    stalled: dict[str, Any] | None = None
    finding: Finding = Finding.REFUSED
    q_rad: tuple[float, ...] | None = None
    q_at: str = "verdict"
    p_tool_world_m: tuple[float, ...] | None = None
    final_error_m: float | None = None
    stage_s: dict[str, float] = field(default_factory=dict)
