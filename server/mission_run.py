"""One mission runner, for the console and for ``simulate``: a mission is a sequence of
wall points, each reached, latched, dwelt on and released, with a verdict per point.

:class:`MissionRun` is a state machine driven from outside: each call of
:meth:`MissionRun.step` gets the loop's latest snapshot and the events since the last
call, and returns the commands to send. The console drives it from an asyncio task at
20 Hz (``server/app.py``); ``simulate`` drives it from the lock-step loop's ``on_tick``
(``server/simulate.py``). Time is the loop's clock (``snapshot.t_s``), so both read the
same way. It never calls the backend and never blocks: the points' targets are
resolved (IK, obstacle check) before it starts.

Per point: *send* the setpoint → *wait* until it is latched on the wall (compliant,
magnet on), or the loop refuses it (a ``rejected`` event: a servo cannot hold the arm),
or gives up on it (a stall verdict), or stops (protective stop, e-stop, fault), or the
point's timeout passes → *dwell* latched → *release* (``mission``) → *settle* → next.
A refused or stopped point ends the mission (``failed``: the arm cannot go on); a stall
or a timeout fails that point only and the mission goes on from where the arm holds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from controller.impedance import Stage
from controller.target import SMALL_STROKE_REACH_M, Target
from server.commands import ClearTarget, Command, MoveCarriage, Park, ReleaseLatch, SetTarget
from server.loop import Snapshot
from server.safety import LoopState
from server.verdicts import Finding, Outcome, PointOutcome

#: Longest a point may take to latch, by default [s].
POINT_TIMEOUT_S = 60.0
#: After a release, the arm is given this long before the next setpoint [s].
SETTLE_S = 0.5
#: Longest a park or a carriage move between stops may take [s].
MOVE_TIMEOUT_S = 120.0


class _Phase(StrEnum):
    PARK = "park"
    MOVE = "move"
    SEND = "send"
    WAIT = "wait"
    DWELL = "dwell"
    SETTLE = "settle"
    DONE = "done"


@dataclass(frozen=True, kw_only=True)
class PlannedPoint:
    """A point of the mission, resolved before the run.

    Attributes:
        wall: Wall name.
        u_m: First wall coordinate [m].
        v_m: Second wall coordinate [m].
        dwell_s: Time latched at the point [s].
        target: The validated setpoint, or ``None`` when it could not be resolved.
        error: Why it could not (the target error's words), else ``""``.
        carriage_m: The carriage stop it is visited from [m] (``target`` is resolved with
            the arm mounted there); ``None``: wherever the carriage stands.
    """

    wall: str
    u_m: float
    v_m: float
    dwell_s: float
    target: Target | None
    error: str = ""
    carriage_m: float | None = None


@dataclass(frozen=True)
class PointStarted:
    """A point's setpoint is about to be sent (loop clock [s])."""

    index: int
    t_s: float


@dataclass
class _Current:
    index: int
    setpoint_id: str
    t_start_s: float
    t_margin_s: float | None = None
    t_latch_s: float | None = None
    residual_m: float | None = None
    orientation_deg: float | None = None
    t_phase_s: float = 0.0
    t_seen_s: float = 0.0
    stage_s: dict[str, float] = field(default_factory=dict)
    q_latch_rad: tuple[float, ...] | None = None
    p_tool_latch_m: tuple[float, ...] | None = None


@dataclass
class MissionRun:
    """A mission's progress; drive it with :meth:`step` (see the module docstring).

    Args:
        points: The resolved points, in the mission's order.
        setpoint_prefix: Setpoint ids are ``{prefix}-{index}``.
        point_timeout_s: Longest a point may take to latch [s].
        settle_s: Time after a release before the next setpoint [s].
        order: The points' indices in visiting order (``None``: the mission's order);
            with carriage stops, stop by stop (:func:`controller.stand.plan_stops`).
            Before a point whose ``carriage_m`` is not where the carriage stands, the arm
            parks (:class:`~server.commands.Park`) and the carriage moves there.
    """

    points: Sequence[PlannedPoint]
    setpoint_prefix: str = "mission"
    point_timeout_s: float = POINT_TIMEOUT_S
    settle_s: float = SETTLE_S
    order: Sequence[int] | None = None
    #: Carriage moves done, and the travel [m].
    moves: int = 0
    travel_m: float = 0.0
    #: ``running`` until done; then ``done``, ``failed`` or ``cancelled``.
    final: str = "running"
    #: Why the mission ended early, if it did.
    stopped: str | None = None
    _phase: _Phase = _Phase.SEND
    _next: int = 0
    _current: _Current | None = None
    _progress: list[PointStarted | PointOutcome] = field(default_factory=list)
    _cancel: bool = False
    _move_to: float | None = None
    _t_move_s: float = 0.0
    _retried: set[int] = field(default_factory=set)

    @property
    def phase(self) -> str:
        """``park`` and ``move`` between stops; ``send``, ``wait``, ``dwell``, ``settle``
        at a point; ``done``."""
        return self._phase.value

    @property
    def carriage_target_m(self) -> float | None:
        """The stop the carriage is being moved to, while parking or moving."""
        return self._move_to if self._phase in (_Phase.PARK, _Phase.MOVE) else None

    @property
    def done(self) -> bool:
        """The mission has ended (every point has a verdict, or it stopped)."""
        return self._phase is _Phase.DONE

    @property
    def current_index(self) -> int | None:
        """The point being worked on, or ``None``."""
        return None if self._current is None else self._current.index

    @property
    def latched(self) -> bool:
        """The current point is latched and dwelling."""
        return self._phase is _Phase.DWELL

    def cancel(self) -> None:
        """End at the next step: the arm holds where it is, the rest is not visited."""
        self._cancel = True

    def take_progress(self) -> list[PointStarted | PointOutcome]:
        """What happened since the last call, in order: points started and verdicts (a
        point's start always comes before its verdict; one step can hold a verdict and
        the next point's start)."""
        out, self._progress = self._progress, []
        return out

    def take_results(self) -> list[PointOutcome]:
        """Only the verdicts since the last call (drops the starts)."""
        return [p for p in self.take_progress() if isinstance(p, PointOutcome)]

    def step(self, snapshot: Snapshot | None, events: Sequence[dict[str, Any]]) -> list[Command]:
        """Advance with the latest snapshot and the events since the last call; returns the
        commands to send the loop, in order."""
        if self._phase is _Phase.DONE or snapshot is None:
            return []
        t = snapshot.t_s
        if self._cancel:
            return self._finish(snapshot, "cancelled", None)
        if self._phase is _Phase.SEND:
            return self._send(snapshot)
        if self._phase in (_Phase.PARK, _Phase.MOVE):
            return self._between_stops(snapshot, events)
        cur = self._current
        assert cur is not None
        if self._phase in (_Phase.WAIT, _Phase.DWELL):
            _count_stage_time(cur, snapshot, dwell=self._phase is _Phase.DWELL)
        if self._phase is _Phase.WAIT:
            return self._wait(snapshot, events, cur)
        if self._phase is _Phase.DWELL:
            if snapshot.state is not LoopState.RUNNING:
                # A stop while latched ends the mission; the stop keeps the latch.
                self._verdict(
                    snapshot,
                    cur,
                    Outcome.FAILED,
                    f"stopped while latched: {snapshot.reason}",
                    finding=Finding.FAULTED,
                )
                return self._finish(snapshot, "failed", snapshot.reason)
            if t - cur.t_phase_s >= self.points[cur.index].dwell_s:
                self._verdict(snapshot, cur, Outcome.REACHED, finding=Finding.LATCHED)
                self._phase, cur.t_phase_s = _Phase.SETTLE, t
                return [ReleaseLatch(by="mission")]
            return []
        if self._phase is _Phase.SETTLE and t - cur.t_phase_s >= self.settle_s:
            return self._send(snapshot)
        return []

    # --- phases ----------------------------------------------------------------------------

    def _visit(self) -> list[int]:
        return list(range(len(self.points))) if self.order is None else list(self.order)

    def _between_stops(self, snapshot: Snapshot, events: Sequence[dict[str, Any]]) -> list[Command]:
        """Park, then move the carriage to the next point's stop, then go on."""
        assert self._move_to is not None
        for event in events:
            if event.get("type") == "rejected" and event.get("command") in ("park", "carriage"):
                why = f"carriage move to {self._move_to:.2f} m refused: {event.get('reason')}"
                return self._finish(snapshot, "failed", why)
        if snapshot.state is not LoopState.RUNNING:
            why = f"loop {snapshot.state.value} while moving the carriage: {snapshot.reason}"
            return self._finish(snapshot, "failed", why)
        if snapshot.t_s - self._t_move_s > MOVE_TIMEOUT_S:
            why = f"the carriage did not reach {self._move_to:.2f} m in {MOVE_TIMEOUT_S:.0f} s"
            return self._finish(snapshot, "failed", why)
        carriage = snapshot.carriage or {}
        if self._phase is _Phase.PARK:
            if carriage.get("parked") and not carriage.get("moving"):
                here = snapshot.carriage_m
                if here is not None and abs(here - self._move_to) < 1e-6:
                    self._phase = _Phase.SEND  # parked at the point's own stop: plan again
                    return self._send(snapshot)
                self._phase = _Phase.MOVE
                return [MoveCarriage(position_m=self._move_to)]
            return []
        there = snapshot.carriage_m is not None and abs(snapshot.carriage_m - self._move_to) < 1e-6
        if there and not carriage.get("moving"):
            self.moves += 1
            self._phase = _Phase.SEND
            return self._send(snapshot)
        return []

    def _send(self, snapshot: Snapshot) -> list[Command]:
        visit = self._visit()
        if self._next >= len(visit):
            return self._finish(snapshot, "done", None)
        index = visit[self._next]
        point = self.points[index]
        if (
            point.target is not None
            and point.carriage_m is not None
            and snapshot.carriage_m is not None
            and abs(point.carriage_m - snapshot.carriage_m) > 1e-6
        ):
            # Another stop: park, move the carriage, then this point (planned from there).
            self.travel_m += abs(point.carriage_m - snapshot.carriage_m)
            self._move_to, self._t_move_s = point.carriage_m, snapshot.t_s
            self._phase, self._current = _Phase.PARK, None
            return [Park()]
        self._next += 1
        cur = _Current(
            index=index,
            setpoint_id=f"{self.setpoint_prefix}-{index}",
            t_start_s=snapshot.t_s,
            t_seen_s=snapshot.t_s,
        )
        self._current = cur
        self._progress.append(PointStarted(index=index, t_s=snapshot.t_s))
        if point.target is None:
            self._verdict(
                snapshot,
                cur,
                Outcome.FAILED,
                point.error or "not resolvable",
                finding=Finding.REFUSED,
            )
            return self._send(snapshot)
        self._phase, cur.t_phase_s = _Phase.WAIT, snapshot.t_s
        return [
            SetTarget(target=point.target, setpoint_id=cur.setpoint_id, carriage_m=point.carriage_m)
        ]

    def _wait(
        self, snapshot: Snapshot, events: Sequence[dict[str, Any]], cur: _Current
    ) -> list[Command]:
        for event in events:
            if event.get("type") == "rejected" and event.get("setpoint_id") == cur.setpoint_id:
                reason = str(event.get("reason", ""))
                point = self.points[cur.index]
                if (
                    event.get("kind") == "no_plan"
                    and point.carriage_m is not None
                    and cur.index not in self._retried
                ):
                    # By stop, each point was proved from the rest pose at its stop: no
                    # path from where the last point left the arm, so park and plan it
                    # again from there (once).
                    self._retried.add(cur.index)
                    self._next -= 1
                    self._move_to, self._t_move_s = point.carriage_m, snapshot.t_s
                    self._phase, self._current = _Phase.PARK, None
                    return [Park()]
                if event.get("kind") == "no_plan":
                    # A valid point the planner found no path to from here: this point
                    # fails, the mission goes on (the arm held where it was).
                    self._verdict(snapshot, cur, Outcome.FAILED, reason, finding=Finding.REFUSED)
                    return self._send(snapshot)
                self._verdict(
                    snapshot, cur, Outcome.FAILED, f"refused: {reason}", finding=Finding.REFUSED
                )
                return self._finish(snapshot, "failed", f"point {cur.index} refused: {reason}")
        stalled = snapshot.stalled
        if stalled is not None and stalled.get("setpoint_id") == cur.setpoint_id:
            detail = f"stalled ({stalled['cause']}): {stalled['detail']}"
            self._verdict(
                snapshot, cur, Outcome.STALLED, detail, stalled=stalled, finding=Finding.STALLED
            )
            return self._send(snapshot)  # the loop holds; on to the next point
        if snapshot.state is not LoopState.RUNNING and snapshot.setpoint_id != cur.setpoint_id:
            detail = f"loop {snapshot.state.value}: {snapshot.reason}"
            self._verdict(snapshot, cur, Outcome.FAILED, detail, finding=Finding.FAULTED)
            return self._finish(snapshot, "failed", detail)
        d = snapshot.diagnostics
        if snapshot.setpoint_id == cur.setpoint_id and d is not None:
            if d.within_margin and cur.t_margin_s is None:
                cur.t_margin_s = snapshot.t_s
            if snapshot.stage is Stage.COMPLIANT and snapshot.magnet_on:
                cur.t_latch_s = snapshot.t_s
                cur.residual_m = d.position_error_m
                cur.orientation_deg = math.degrees(d.orientation_error_rad)
                cur.p_tool_latch_m = tuple(float(x) for x in d.p_ee_world_m)
                if snapshot.reading is not None:
                    cur.q_latch_rad = tuple(float(x) for x in snapshot.reading.q_rad)
                self._phase, cur.t_phase_s = _Phase.DWELL, snapshot.t_s
                return []
        if snapshot.t_s - cur.t_start_s >= self.point_timeout_s:
            self._verdict(
                snapshot,
                cur,
                Outcome.FAILED,
                f"not latched within {self.point_timeout_s:.0f} s",
                finding=Finding.STALLED,
            )
            return [ClearTarget(), *self._send(snapshot)]
        return []

    def _verdict(
        self,
        snapshot: Snapshot,
        cur: _Current,
        outcome: Outcome,
        detail: str = "",
        *,
        finding: Finding,
        stalled: dict[str, Any] | None = None,
    ) -> None:
        offset: float | None = None
        target = self.points[cur.index].target
        d = snapshot.diagnostics
        if outcome is Outcome.REACHED and d is not None and target is not None:
            offset = float(np.linalg.norm(d.p_ee_world_m - target.p_wall_world_m))
        # Where the arm was: at the latch for a latched point, else at the verdict.
        q_rad, p_tool, q_at = cur.q_latch_rad, cur.p_tool_latch_m, "latch"
        if finding is not Finding.LATCHED or q_rad is None:
            q_at = "verdict"
            q_rad = None if snapshot.reading is None else tuple(map(float, snapshot.reading.q_rad))
            p_tool = None if d is None else tuple(float(x) for x in d.p_ee_world_m)
        final_error: float | None = None
        if d is not None and snapshot.setpoint_id == cur.setpoint_id:
            final_error = float(d.position_error_m)
        elif stalled is not None:
            final_error = float(stalled.get("position_error_m", math.nan))
        self._progress.append(
            PointOutcome(
                index=cur.index,
                outcome=outcome,
                detail=detail,
                t_start_s=cur.t_start_s,
                t_end_s=snapshot.t_s,
                time_to_margin_s=None if cur.t_margin_s is None else cur.t_margin_s - cur.t_start_s,
                time_to_latch_s=None if cur.t_latch_s is None else cur.t_latch_s - cur.t_start_s,
                residual_m=cur.residual_m,
                orientation_error_deg=cur.orientation_deg,
                latch_offset_m=offset,
                within_small_stroke=None if offset is None else offset <= SMALL_STROKE_REACH_M,
                alarms=_alarms_since(snapshot, cur.t_start_s),
                stalled=stalled,
                finding=finding,
                q_rad=q_rad,
                q_at=q_at,
                p_tool_world_m=p_tool,
                final_error_m=final_error,
                stage_s=dict(cur.stage_s),
            )
        )

    def _finish(self, snapshot: Snapshot, final: str, stopped: str | None) -> list[Command]:
        self._phase, self.final, self.stopped = _Phase.DONE, final, stopped
        self._current = None
        # Done with the wall: hold with no setpoint it would creep toward but never latch
        # on again (a stall verdict, which holds already, stays shown).
        return [ClearTarget()] if snapshot.setpoint_id is not None else []


def _count_stage_time(cur: _Current, snapshot: Snapshot, *, dwell: bool) -> None:
    """Add the time since the point's last step to the bucket this snapshot shows: the
    planner at work for this point, the planned transit, the law's stage, or the dwell."""
    dt = snapshot.t_s - cur.t_seen_s
    cur.t_seen_s = snapshot.t_s
    if dt <= 0.0:
        return
    planning = snapshot.planning
    d = snapshot.diagnostics
    if dwell:
        key = "dwell"
    elif planning is not None and planning.get("setpoint_id") == cur.setpoint_id:
        key = "planning"
    elif d is not None and getattr(d, "transit", False):
        key = "transit"
    elif snapshot.stage in (Stage.APPROACH, Stage.INTEGRATE, Stage.COMPLIANT):
        key = snapshot.stage.value
    else:
        key = "hold"  # hold, or stalled: the arm holds short of the point
    cur.stage_s[key] = cur.stage_s.get(key, 0.0) + dt


def _alarms_since(snapshot: Snapshot, t_s: float) -> tuple[str, ...]:
    """Messages of the latched alarms raised or changed since ``t_s`` (loop clock): what
    happened during one point, not what was already listed before it."""
    return tuple(a["message"] for a in snapshot.alarms if (a.get("updated_at_s") or 0.0) >= t_s)
