"""Inspection results where they were taken: one record per mission point with a verdict.

A mission (:mod:`server.mission_run`) gives each point a verdict; this module turns the
verdict and what the loop saw into an :class:`InspectionRecord`: where the point is (tank
frame, wall and ``(u, v)``), where the carriage stood, the joint angles at the latch (or
at the verdict, for a point that never latched), the errors at the latch, the time spent
in each stage, the result, and the alarms raised during the point. The store keeps it with
the point's result in one transaction (:meth:`server.missions.MissionStore.record_result`),
so it survives ``kill -9`` like the mission. The 3D view draws the records as markers
(:mod:`server.scene`), the page lists them, and :mod:`server.inspection_report` writes the
mission's report (HTML with inline figures, and CSV).

The result of a point, one of :class:`Finding`:

* ``latched``: the magnet latched inside the margin, the point was dwelt on and released;
* ``refused``: the point was not attempted — it could not be resolved (off the wall, out of
  reach), the planner found no collision-free path to it, or the loop refused it (a servo
  cannot hold the arm);
* ``stalled``: the loop gave up on it (its stall verdict), or it did not latch in time;
* ``faulted``: the loop stopped (protective stop, e-stop, fault) while the point was
  pursued or latched.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from controller.errors import InvalidTargetError
from controller.tank import Tank
from server.verdicts import STAGE_KEYS, Finding, PointOutcome

if TYPE_CHECKING:
    from server.missions import MissionPoint

#: Version of a stored record's JSON form (``InspectionRecord.to_dict``).
RECORD_VERSION = 1


#: Marker colour of each result (RGB 0..255), the same in the 3D view, the page and the
#: report: green latched, grey refused, amber stalled, red faulted.
FINDING_COLOURS: Mapping[Finding, tuple[int, int, int]] = {
    Finding.LATCHED: (40, 200, 110),
    Finding.REFUSED: (150, 150, 165),
    Finding.STALLED: (245, 170, 30),
    Finding.FAULTED: (230, 50, 50),
}


def _finite(x: Any) -> float | None:
    if x is None:
        return None
    value = float(x)
    return value if math.isfinite(value) else None


def _vec(x: Any) -> tuple[float, ...] | None:
    if x is None:
        return None
    values = tuple(float(v) for v in np.asarray(x, dtype=np.float64).ravel())
    return values if all(math.isfinite(v) for v in values) else None


@dataclass(frozen=True, kw_only=True)
class InspectionRecord:
    """One mission point, where and how it was inspected (or why it was not).

    Attributes:
        index: The point's index in the mission.
        wall: Wall name.
        u_m: First wall coordinate [m].
        v_m: Second wall coordinate [m].
        p_world_m: The wall point in the tank frame [m] (x, y, z).
        normal_world: The wall's inward unit normal there, tank frame [-].
        carriage_m: Carriage position along the rail while the point was pursued [m].
        result: See :class:`Finding`.
        verdict: The mission runner's verdict (``reached``, ``stalled``, ``failed``).
        detail: Why, for a point that did not latch (``""`` for a latched one).
        q_rad: Joint angles J1..J6 [rad] at the latch (``q_at == "latch"``) or at the
            verdict (``"verdict"``); ``None`` without a joint reading.
        q_at: When ``q_rad`` and ``p_tool_world_m`` were taken.
        p_tool_world_m: The tool point then, tank frame [m].
        residual_m: Position error when the magnet latched [m] (inside the 2 cm margin).
        orientation_error_deg: Tool-axis misalignment then [deg].
        final_error_m: Position error at the verdict [m] (for a latched point the
            error after the dwell; for a stalled one how far short it held).
        latch_offset_m: Tool distance from the wall point after the dwell [m].
        within_small_stroke: The latch point is within the small stroke's reach.
        time_to_margin_s: From the point's start to inside the margin [s].
        time_to_latch_s: From the point's start to the latch [s].
        duration_s: From the point's start to its verdict [s].
        stage_s: Time spent per stage bucket (:data:`STAGE_KEYS`) [s]; the buckets sum to
            ``duration_s`` within one step of the runner.
        alarms: Messages of the alarms raised or changed during the point.
        t_start_s: The point's start on the loop clock [s].
        t_end_s: Its verdict on the loop clock [s].
        started_at: The start, ISO 8601 UTC (``None`` if unknown).
        finished_at: The verdict, ISO 8601 UTC.
    """

    index: int
    wall: str
    u_m: float
    v_m: float
    p_world_m: tuple[float, ...] | None
    normal_world: tuple[float, ...] | None
    carriage_m: float | None
    result: Finding
    verdict: str
    detail: str = ""
    q_rad: tuple[float, ...] | None = None
    q_at: str = "verdict"
    p_tool_world_m: tuple[float, ...] | None = None
    residual_m: float | None = None
    orientation_error_deg: float | None = None
    final_error_m: float | None = None
    latch_offset_m: float | None = None
    within_small_stroke: bool | None = None
    time_to_margin_s: float | None = None
    time_to_latch_s: float | None = None
    duration_s: float = 0.0
    stage_s: Mapping[str, float] = field(default_factory=dict)
    alarms: tuple[str, ...] = ()
    t_start_s: float = 0.0
    t_end_s: float = 0.0
    started_at: str | None = None
    finished_at: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (finite numbers or ``None``; what the store keeps)."""
        return {
            "version": RECORD_VERSION,
            "index": self.index,
            "wall": self.wall,
            "u_m": self.u_m,
            "v_m": self.v_m,
            "p_world_m": None if self.p_world_m is None else list(self.p_world_m),
            "normal_world": None if self.normal_world is None else list(self.normal_world),
            "carriage_m": self.carriage_m,
            "result": str(self.result),
            "verdict": self.verdict,
            "detail": self.detail,
            "q_rad": None if self.q_rad is None else list(self.q_rad),
            "q_at": self.q_at,
            "p_tool_world_m": None if self.p_tool_world_m is None else list(self.p_tool_world_m),
            "residual_m": self.residual_m,
            "orientation_error_deg": self.orientation_error_deg,
            "final_error_m": self.final_error_m,
            "latch_offset_m": self.latch_offset_m,
            "within_small_stroke": self.within_small_stroke,
            "time_to_margin_s": self.time_to_margin_s,
            "time_to_latch_s": self.time_to_latch_s,
            "duration_s": self.duration_s,
            "stage_s": {k: float(v) for k, v in self.stage_s.items()},
            "alarms": list(self.alarms),
            "t_start_s": self.t_start_s,
            "t_end_s": self.t_end_s,
            "started_at": self.started_at,
            "finished_at": self.finished_at,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> InspectionRecord:
        """The record from its stored form (:meth:`to_dict`)."""

        def vec(key: str) -> tuple[float, ...] | None:
            value = d.get(key)
            return None if value is None else tuple(float(x) for x in value)

        small = d.get("within_small_stroke")
        return cls(
            index=int(d["index"]),
            wall=str(d["wall"]),
            u_m=float(d["u_m"]),
            v_m=float(d["v_m"]),
            p_world_m=vec("p_world_m"),
            normal_world=vec("normal_world"),
            carriage_m=_finite(d.get("carriage_m")),
            result=Finding(d["result"]),
            verdict=str(d["verdict"]),
            detail=str(d.get("detail", "")),
            q_rad=vec("q_rad"),
            q_at=str(d.get("q_at", "verdict")),
            p_tool_world_m=vec("p_tool_world_m"),
            residual_m=_finite(d.get("residual_m")),
            orientation_error_deg=_finite(d.get("orientation_error_deg")),
            final_error_m=_finite(d.get("final_error_m")),
            latch_offset_m=_finite(d.get("latch_offset_m")),
            within_small_stroke=None if small is None else bool(small),
            time_to_margin_s=_finite(d.get("time_to_margin_s")),
            time_to_latch_s=_finite(d.get("time_to_latch_s")),
            duration_s=float(d.get("duration_s", 0.0)),
            stage_s={str(k): float(v) for k, v in (d.get("stage_s") or {}).items()},
            alarms=tuple(str(a) for a in d.get("alarms", ())),
            t_start_s=float(d.get("t_start_s", 0.0)),
            t_end_s=float(d.get("t_end_s", 0.0)),
            started_at=d.get("started_at"),
            finished_at=d.get("finished_at"),
        )

    def summary(self) -> str:
        """One line for an operator: the point, the result and its main figure."""
        where = f"point {self.index + 1}: {self.wall} ({self.u_m:.2f}, {self.v_m:.2f}) m"
        if self.result is Finding.LATCHED and self.residual_m is not None:
            what = f"latched, {1000.0 * self.residual_m:.1f} mm at the latch"
        else:
            what = f"{self.result}: {self.detail}" if self.detail else str(self.result)
        return f"{where} — {what}"


def carriage_now_m(snapshot: Any, configured_m: float | None, tank: Tank) -> float:
    """Where the carriage stands [m]: the snapshot's ``carriage_m`` when the loop publishes
    it, else the configured position, else the tank file's default."""
    value = getattr(snapshot, "carriage_m", None) if snapshot is not None else None
    if value is None:
        value = configured_m
    if value is None:
        value = tank.carriage.position_m
    return float(value)


def build_record(
    point: MissionPoint,
    outcome: PointOutcome,
    *,
    tank: Tank,
    carriage_m: float | None,
    started_at: str | None = None,
    finished_at: str | None = None,
) -> InspectionRecord:
    """The record of one point from its mission point and the runner's verdict.

    Args:
        point: The mission's point (wall and ``(u, v)``).
        outcome: The runner's verdict on it (:class:`server.verdicts.PointOutcome`).
        tank: The compartment (for the tank-frame point and normal).
        carriage_m: The carriage position during the point [m].
        started_at: When the point started (ISO 8601 UTC).
        finished_at: When its verdict came (ISO 8601 UTC).
    """
    try:
        p_world, normal = tank.point_on_wall(point.wall, point.u_m, point.v_m)
        p_world_m, normal_world = _vec(p_world), _vec(normal)
    except InvalidTargetError:  # the mission was validated; a changed tank file says so
        p_world_m = normal_world = None
    return InspectionRecord(
        index=outcome.index,
        wall=point.wall,
        u_m=float(point.u_m),
        v_m=float(point.v_m),
        p_world_m=p_world_m,
        normal_world=normal_world,
        carriage_m=_finite(carriage_m),
        result=Finding(outcome.finding),
        verdict=str(outcome.outcome),
        detail=outcome.detail,
        q_rad=_vec(outcome.q_rad),
        q_at=outcome.q_at,
        p_tool_world_m=_vec(outcome.p_tool_world_m),
        residual_m=_finite(outcome.residual_m),
        orientation_error_deg=_finite(outcome.orientation_error_deg),
        final_error_m=_finite(outcome.final_error_m),
        latch_offset_m=_finite(outcome.latch_offset_m),
        within_small_stroke=outcome.within_small_stroke,
        time_to_margin_s=_finite(outcome.time_to_margin_s),
        time_to_latch_s=_finite(outcome.time_to_latch_s),
        duration_s=max(0.0, float(outcome.t_end_s - outcome.t_start_s)),
        stage_s=dict(outcome.stage_s),
        alarms=tuple(outcome.alarms),
        t_start_s=float(outcome.t_start_s),
        t_end_s=float(outcome.t_end_s),
        started_at=started_at,
        finished_at=finished_at,
    )


def records_from_dicts(rows: Sequence[Mapping[str, Any]]) -> list[InspectionRecord]:
    """Stored records (:meth:`server.missions.MissionStore.inspections`) as records."""
    return [InspectionRecord.from_dict(r) for r in rows]


def _mm(x: float | None) -> str:
    return "—" if x is None else f"{1000.0 * x:.1f} mm"


def _xyz(v: Sequence[float] | None, scale: float = 1.0, digits: int = 3) -> str:
    return "—" if v is None else "(" + ", ".join(f"{scale * x:.{digits}f}" for x in v) + ")"


def record_lines(record: InspectionRecord) -> list[str]:
    """The record in words, one fact a line (the 3D view's panel, the report's table)."""
    stages = ", ".join(
        f"{k} {record.stage_s[k]:.1f} s" for k in STAGE_KEYS if record.stage_s.get(k, 0.0) > 0.0
    )
    small = {True: "yes", False: "NO", None: "—"}[record.within_small_stroke]
    q_deg = None if record.q_rad is None else [math.degrees(q) for q in record.q_rad]
    return [
        f"point {record.index + 1}: {record.wall} u {record.u_m:.3f} m, v {record.v_m:.3f} m",
        f"result: {record.result}" + (f" — {record.detail}" if record.detail else ""),
        f"tank frame: {_xyz(record.p_world_m)} m",
        "carriage: " + ("—" if record.carriage_m is None else f"{record.carriage_m:.3f} m"),
        f"joints at the {record.q_at} [deg]: {_xyz(q_deg, digits=1)}",
        f"residual at the latch: {_mm(record.residual_m)}"
        + (
            ""
            if record.orientation_error_deg is None
            else f", {record.orientation_error_deg:.1f}° off the normal"
        ),
        f"latch offset after the dwell: {_mm(record.latch_offset_m)} (within the small "
        f"stroke: {small})",
        f"time: {record.duration_s:.1f} s" + (f" ({stages})" if stages else ""),
        "alarms: " + ("; ".join(record.alarms) if record.alarms else "none"),
    ]
