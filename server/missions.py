"""Durable inspection missions: a list of wall points, visited one after the other.

:class:`MissionStore` keeps missions, their points and one result per point in
SQLite (WAL journal, ``synchronous=FULL``): a committed call survives ``kill -9``
and power loss (safety notes §5.5, goal H33). Every state change is one
transaction, so the database never shows half a transition.

Lifecycle of a mission::

    pending ──start──▶ running ──finish──▶ done | failed
       │                  │
       └──────cancel──────┴──▶ cancelled
                          └──recover_after_restart──▶ interrupted

Each point's result goes ``pending → running → reached | failed | skipped``. When
a mission ends (any terminal state) no result is left pending or running: the
point in flight becomes ``failed`` and the points not visited become ``skipped``,
each with a ``detail`` saying why. Motion never restarts by itself: after a
restart :meth:`MissionStore.recover_after_restart` marks every mission that was
``running`` as ``interrupted``; resuming means an operator creating a new mission.

Each commit waits for an fsync (milliseconds), so the control loop must never
call the store itself; the mission worker thread or the API does.
"""

from __future__ import annotations

import builtins
import json
import math
import sqlite3
import threading
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import Any

from controller.errors import RoboshipError

#: Schema version written to ``PRAGMA user_version``.
SCHEMA_VERSION = 3
#: Longest mission name [characters].
MAX_NAME_CHARS = 200
#: Longest wall name [characters].
MAX_WALL_CHARS = 64
#: Most points in one mission.
MAX_POINTS = 1000
#: Longest result detail text [characters] (longer text is cut).
MAX_DETAIL_CHARS = 2000

#: ``detail`` of the point in flight when the server restarted.
DETAIL_RESTARTED = "server restarted"
#: ``detail`` of the point in flight when an operator cancelled the mission.
DETAIL_CANCELLED = "cancelled by operator"


class MissionState(StrEnum):
    """State of a mission (compares equal to its string value)."""

    PENDING = "pending"
    RUNNING = "running"
    DONE = "done"
    CANCELLED = "cancelled"
    INTERRUPTED = "interrupted"
    FAILED = "failed"


class PointState(StrEnum):
    """State of one point's result (compares equal to its string value)."""

    PENDING = "pending"
    RUNNING = "running"
    REACHED = "reached"
    FAILED = "failed"
    STALLED = "stalled"
    SKIPPED = "skipped"


#: Mission states that never change again.
TERMINAL_MISSION_STATES = frozenset(
    {MissionState.DONE, MissionState.CANCELLED, MissionState.INTERRUPTED, MissionState.FAILED}
)
#: Point states a recorded result may have.
TERMINAL_POINT_STATES = frozenset(
    {PointState.REACHED, PointState.FAILED, PointState.STALLED, PointState.SKIPPED}
)


class MissionError(RoboshipError, ValueError):
    """A request the mission's current state (or its input) does not allow."""


class MissionNotFoundError(RoboshipError, LookupError):
    """No mission has this id.

    Attributes:
        mission_id: The id asked for.
    """

    def __init__(self, mission_id: str) -> None:
        self.mission_id = mission_id
        super().__init__(f"no mission with id {mission_id!r}")


@dataclass(frozen=True, kw_only=True)
class MissionPoint:
    """One wall point to visit.

    Attributes:
        wall: Wall name in the tank file (e.g. ``inner_hull``).
        u_m: First wall coordinate [m].
        v_m: Second wall coordinate [m].
        dwell_s: Time to stay latched at the point before moving on [s].
    """

    wall: str
    u_m: float
    v_m: float
    dwell_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"wall": self.wall, "u_m": self.u_m, "v_m": self.v_m, "dwell_s": self.dwell_s}


@dataclass(frozen=True, kw_only=True)
class PointResult:
    """What happened at one point. Non-finite numbers are stored as ``None``.

    Attributes:
        state: ``pending``, ``running``, ``reached``, ``failed``, ``stalled`` (the loop gave
            up: the ``detail`` says why) or ``skipped``.
        reached: The tool got within the position margin.
        time_to_margin_s: Time from the point's start to the margin [s]; ``None`` if never.
        residual_m: Final position error [m].
        orientation_error_deg: Final tool-axis misalignment [deg].
        latch_offset_m: Distance from the setpoint where the magnet latched [m].
        within_small_stroke: The latch point is within the small stroke's reach.
        alarms: Alarms raised during the point (JSON-able values: codes or records).
        started_at: When the point started (UTC).
        finished_at: When the point ended (UTC).
        detail: Free text (why it failed or was skipped).
    """

    state: PointState = PointState.PENDING
    reached: bool = False
    time_to_margin_s: float | None = None
    residual_m: float | None = None
    orientation_error_deg: float | None = None
    latch_offset_m: float | None = None
    within_small_stroke: bool | None = None
    alarms: tuple[Any, ...] = ()
    started_at: datetime | None = None
    finished_at: datetime | None = None
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (times as ISO 8601 strings)."""
        return {
            "state": str(self.state),
            "reached": self.reached,
            "time_to_margin_s": self.time_to_margin_s,
            "residual_m": self.residual_m,
            "orientation_error_deg": self.orientation_error_deg,
            "latch_offset_m": self.latch_offset_m,
            "within_small_stroke": self.within_small_stroke,
            "alarms": list(self.alarms),
            "started_at": _iso_or_none(self.started_at),
            "finished_at": _iso_or_none(self.finished_at),
            "detail": self.detail,
        }


@dataclass(frozen=True, kw_only=True)
class Mission:
    """A mission as stored.

    Attributes:
        id: UUID (string form).
        name: Operator's name for it.
        state: See :class:`MissionState`.
        created_at: Creation time (UTC).
        updated_at: Time of the last change (UTC).
        current_index: Index of the point in flight, or of the next point to visit.
        points: The points, in visiting order.
        results: One result per point, ``results[i]`` for ``points[i]``.
    """

    id: str
    name: str
    state: MissionState
    created_at: datetime
    updated_at: datetime
    current_index: int
    points: tuple[MissionPoint, ...]
    results: tuple[PointResult, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (times as ISO 8601 strings)."""
        return {
            "id": self.id,
            "name": self.name,
            "state": str(self.state),
            "created_at": self.created_at.isoformat(),
            "updated_at": self.updated_at.isoformat(),
            "current_index": self.current_index,
            "points": [p.to_dict() for p in self.points],
            "results": [r.to_dict() for r in self.results],
        }


_SCHEMA_V1 = f"""
CREATE TABLE missions (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    state TEXT NOT NULL CHECK (state IN ({", ".join(f"'{s}'" for s in MissionState)})),
    current_index INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX missions_by_created ON missions (created_at);
CREATE INDEX missions_by_state ON missions (state);
CREATE TABLE points (
    mission_id TEXT NOT NULL REFERENCES missions (id) ON DELETE CASCADE,
    idx INTEGER NOT NULL CHECK (idx >= 0),
    wall TEXT NOT NULL,
    u_m REAL NOT NULL,
    v_m REAL NOT NULL,
    dwell_s REAL NOT NULL CHECK (dwell_s >= 0),
    PRIMARY KEY (mission_id, idx)
) WITHOUT ROWID;
CREATE TABLE results (
    mission_id TEXT NOT NULL,
    idx INTEGER NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('pending', 'running', 'reached', 'failed', 'skipped')),
    reached INTEGER NOT NULL DEFAULT 0 CHECK (reached IN (0, 1)),
    time_to_margin_s REAL,
    residual_m REAL,
    orientation_error_deg REAL,
    latch_offset_m REAL,
    within_small_stroke INTEGER CHECK (within_small_stroke IN (0, 1)),
    alarms TEXT NOT NULL DEFAULT '[]',
    started_at TEXT,
    finished_at TEXT,
    detail TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (mission_id, idx),
    FOREIGN KEY (mission_id, idx) REFERENCES points (mission_id, idx) ON DELETE CASCADE
) WITHOUT ROWID;
"""

# Version 2: a point's result may be ``stalled`` (the loop's verdict). SQLite cannot
# change a CHECK in place: the table is rebuilt and its rows copied.
_SCHEMA_V2 = f"""
CREATE TABLE results_v2 (
    mission_id TEXT NOT NULL,
    idx INTEGER NOT NULL,
    state TEXT NOT NULL CHECK (state IN ({", ".join(f"'{s}'" for s in PointState)})),
    reached INTEGER NOT NULL DEFAULT 0 CHECK (reached IN (0, 1)),
    time_to_margin_s REAL,
    residual_m REAL,
    orientation_error_deg REAL,
    latch_offset_m REAL,
    within_small_stroke INTEGER CHECK (within_small_stroke IN (0, 1)),
    alarms TEXT NOT NULL DEFAULT '[]',
    started_at TEXT,
    finished_at TEXT,
    detail TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (mission_id, idx),
    FOREIGN KEY (mission_id, idx) REFERENCES points (mission_id, idx) ON DELETE CASCADE
) WITHOUT ROWID;
INSERT INTO results_v2 SELECT * FROM results;
DROP TABLE results;
ALTER TABLE results_v2 RENAME TO results;
"""

# Version 3: each point with a verdict may carry its inspection record
# (:class:`server.inspection.InspectionRecord` as JSON), written with the result.
_SCHEMA_V3 = """
CREATE TABLE inspections (
    mission_id TEXT NOT NULL,
    idx INTEGER NOT NULL,
    record TEXT NOT NULL,
    PRIMARY KEY (mission_id, idx),
    FOREIGN KEY (mission_id, idx) REFERENCES points (mission_id, idx) ON DELETE CASCADE
) WITHOUT ROWID;
"""

#: ``_MIGRATIONS[v]`` takes a database from version ``v`` to ``v + 1`` (version 1's text
#: is frozen: it is what older files were made with).
_MIGRATIONS: dict[int, str] = {0: _SCHEMA_V1, 1: _SCHEMA_V2, 2: _SCHEMA_V3}

_RESULT_COLUMNS = (
    "state, reached, time_to_margin_s, residual_m, orientation_error_deg, latch_offset_m, "
    "within_small_stroke, alarms, started_at, finished_at, detail"
)


class MissionStore:
    """Missions in one SQLite file; safe to share between threads.

    One connection guarded by a lock; every public method is one transaction.
    Several stores (or processes) may open the same file: SQLite serialises the
    writers, waiting up to ``busy_timeout_s`` for the file lock.

    Args:
        path: Database file (created with its directory if missing).
        busy_timeout_s: How long to wait for another connection's write lock [s].

    Raises:
        MissionError: The file was written by a newer version of this program,
            or WAL cannot be enabled on it.
    """

    def __init__(self, path: str | Path, *, busy_timeout_s: float = 10.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._conn: sqlite3.Connection | None = sqlite3.connect(
            self.path, timeout=busy_timeout_s, isolation_level=None, check_same_thread=False
        )
        try:
            self._configure()
            self._migrate()
        except BaseException:
            self._conn.close()
            self._conn = None
            raise

    # -- lifecycle -----------------------------------------------------------------------

    def close(self) -> None:
        """Close the database (idempotent). Later calls raise :class:`MissionError`."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def __enter__(self) -> MissionStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- queries -------------------------------------------------------------------------

    def get(self, mission_id: str) -> Mission | None:
        """The mission with this id, or ``None``."""
        with self._tx(write=False) as cur:
            return self._load(cur, mission_id)

    def list(self, limit: int = 100) -> builtins.list[Mission]:
        """Up to ``limit`` missions, newest first."""
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 0:
            raise MissionError(f"limit must be a non-negative integer (got {limit!r})")
        with self._tx(write=False) as cur:
            ids = [
                row[0]
                for row in cur.execute(
                    "SELECT id FROM missions ORDER BY created_at DESC, rowid DESC LIMIT ?",
                    (limit,),
                )
            ]
            missions = [self._load(cur, i) for i in ids]
        return [m for m in missions if m is not None]

    def inspections(self, mission_id: str) -> builtins.list[dict[str, Any]]:
        """The inspection records of a mission's points, by point index (JSON forms of
        :class:`server.inspection.InspectionRecord`; points without a verdict have none).

        Raises:
            MissionNotFoundError: Unknown id.
        """
        with self._tx(write=False) as cur:
            self._state(cur, mission_id)
            return [
                json.loads(row[0])
                for row in cur.execute(
                    "SELECT record FROM inspections WHERE mission_id = ? ORDER BY idx",
                    (mission_id,),
                )
            ]

    # -- transitions ---------------------------------------------------------------------

    def create(self, name: str, points: Sequence[MissionPoint]) -> Mission:
        """Store a new ``pending`` mission.

        Args:
            name: 1 to 200 characters (surrounding blanks removed).
            points: 1 to :data:`MAX_POINTS` points: a non-empty wall name, finite
                ``u_m``/``v_m``, finite ``dwell_s >= 0``.

        Returns:
            The stored mission, every result ``pending``.

        Raises:
            MissionError: (a ``ValueError``) naming the first invalid field.
        """
        clean_name = _validate_name(name)
        clean_points = _validate_points(points)
        mission_id = str(uuid.uuid4())
        now = _now_iso()
        with self._tx() as cur:
            cur.execute(
                "INSERT INTO missions (id, name, created_at, updated_at, state, current_index)"
                " VALUES (?, ?, ?, ?, ?, 0)",
                (mission_id, clean_name, now, now, MissionState.PENDING.value),
            )
            cur.executemany(
                "INSERT INTO points (mission_id, idx, wall, u_m, v_m, dwell_s)"
                " VALUES (?, ?, ?, ?, ?, ?)",
                [
                    (mission_id, i, p.wall, p.u_m, p.v_m, p.dwell_s)
                    for i, p in enumerate(clean_points)
                ],
            )
            cur.executemany(
                "INSERT INTO results (mission_id, idx, state) VALUES (?, ?, ?)",
                [(mission_id, i, PointState.PENDING.value) for i in range(len(clean_points))],
            )
            return self._require(cur, mission_id)

    def start(self, mission_id: str) -> Mission:
        """``pending → running``.

        Raises:
            MissionNotFoundError: Unknown id.
            MissionError: The mission is not pending.
        """
        with self._tx() as cur:
            state, _ = self._state(cur, mission_id)
            if state is not MissionState.PENDING:
                raise MissionError(f"mission {mission_id} is {state}; only a pending one starts")
            self._set_mission(cur, mission_id, MissionState.RUNNING, current_index=0)
            return self._require(cur, mission_id)

    def point_started(self, mission_id: str, idx: int) -> Mission:
        """Point ``idx`` of a running mission is now being pursued.

        Raises:
            MissionNotFoundError: Unknown id.
            MissionError: The mission is not running, ``idx`` is out of range, the
                point is not pending, or another point is still running.
        """
        with self._tx() as cur:
            state, _ = self._state(cur, mission_id)
            if state is not MissionState.RUNNING:
                raise MissionError(f"mission {mission_id} is {state}, not running")
            point_state, _ = self._point_state(cur, mission_id, idx)
            if point_state is not PointState.PENDING:
                raise MissionError(f"point {idx} of mission {mission_id} is {point_state}")
            busy = cur.execute(
                "SELECT idx FROM results WHERE mission_id = ? AND state = ?",
                (mission_id, PointState.RUNNING.value),
            ).fetchone()
            if busy is not None:
                raise MissionError(
                    f"point {busy[0]} of mission {mission_id} is still running; "
                    "record its result first"
                )
            cur.execute(
                "UPDATE results SET state = ?, started_at = ? WHERE mission_id = ? AND idx = ?",
                (PointState.RUNNING.value, _now_iso(), mission_id, idx),
            )
            self._set_mission(cur, mission_id, MissionState.RUNNING, current_index=idx)
            return self._require(cur, mission_id)

    def record_result(
        self,
        mission_id: str,
        idx: int,
        result: PointResult,
        *,
        inspection: dict[str, Any] | None = None,
    ) -> Mission:
        """Store the outcome of point ``idx`` (and its inspection record, in the same
        transaction: :meth:`inspections` reads it back).

        Allowed while the mission runs, for a point that is pending (skipped
        without starting) or running; and after :meth:`cancel` for the point that
        was in flight, so the worker can still record what it measured.
        ``started_at`` and ``finished_at`` default to the stored start and now.

        Raises:
            MissionNotFoundError: Unknown id.
            MissionError: ``result.state`` is not reached/failed/skipped, or the
                mission or point state does not allow a result.
        """
        try:
            result_state = PointState(result.state)
        except ValueError:
            raise MissionError(f"result state must be one of {_names(PointState)}") from None
        if result_state not in TERMINAL_POINT_STATES:
            raise MissionError(
                "a recorded result must be reached, failed, stalled or skipped "
                f"(got {result_state})"
            )
        try:
            alarms = json.dumps(list(result.alarms), allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise MissionError(f"alarms must be JSON-able: {exc}") from None
        record: str | None = None
        if inspection is not None:
            try:
                record = json.dumps(inspection, allow_nan=False)
            except (TypeError, ValueError) as exc:
                raise MissionError(f"the inspection record must be finite JSON: {exc}") from None
        with self._tx() as cur:
            state, current = self._state(cur, mission_id)
            point_state, point_detail = self._point_state(cur, mission_id, idx)
            in_flight_at_cancel = (
                state is MissionState.CANCELLED
                and idx == current
                and point_state is PointState.FAILED
                and point_detail == DETAIL_CANCELLED
            )
            if not in_flight_at_cancel:
                if state is not MissionState.RUNNING:
                    raise MissionError(f"mission {mission_id} is {state}, not running")
                if point_state not in (PointState.PENDING, PointState.RUNNING):
                    raise MissionError(
                        f"point {idx} of mission {mission_id} already has a result ({point_state})"
                    )
            started = cur.execute(
                "SELECT started_at FROM results WHERE mission_id = ? AND idx = ?",
                (mission_id, idx),
            ).fetchone()[0]
            now = _now_iso()
            cur.execute(
                "UPDATE results SET state = ?, reached = ?, time_to_margin_s = ?, residual_m = ?,"
                " orientation_error_deg = ?, latch_offset_m = ?, within_small_stroke = ?,"
                " alarms = ?, started_at = ?, finished_at = ?, detail = ?"
                " WHERE mission_id = ? AND idx = ?",
                (
                    result_state.value,
                    int(bool(result.reached)),
                    _finite_or_none(result.time_to_margin_s),
                    _finite_or_none(result.residual_m),
                    _finite_or_none(result.orientation_error_deg),
                    _finite_or_none(result.latch_offset_m),
                    None if result.within_small_stroke is None else int(result.within_small_stroke),
                    alarms,
                    _iso_or_none(result.started_at) or started,
                    _iso_or_none(result.finished_at) or now,
                    str(result.detail)[:MAX_DETAIL_CHARS],
                    mission_id,
                    idx,
                ),
            )
            if record is not None:
                cur.execute(
                    "INSERT OR REPLACE INTO inspections (mission_id, idx, record) VALUES (?, ?, ?)",
                    (mission_id, idx, record),
                )
            n = self._count_points(cur, mission_id)
            next_index = current if in_flight_at_cancel else min(idx + 1, n)
            self._set_mission(cur, mission_id, state, current_index=next_index)
            return self._require(cur, mission_id)

    def finish(self, mission_id: str, state: MissionState | str) -> Mission:
        """``running → done | failed``. A point still running becomes ``failed``, the
        points never visited ``skipped``.

        Raises:
            MissionNotFoundError: Unknown id.
            MissionError: ``state`` is not done/failed, or the mission is not running.
        """
        try:
            final = MissionState(state)
        except ValueError:
            raise MissionError(f"finish state must be done or failed (got {state!r})") from None
        if final not in (MissionState.DONE, MissionState.FAILED):
            raise MissionError(
                f"finish state must be done or failed (got {final}); use cancel() to cancel"
            )
        with self._tx() as cur:
            current, _ = self._state(cur, mission_id)
            if current is not MissionState.RUNNING:
                raise MissionError(f"mission {mission_id} is {current}, not running")
            self._close_points(
                cur,
                mission_id,
                running_detail=f"mission finished ({final}) while the point was running",
                pending_detail=f"mission finished ({final})",
            )
            self._set_mission(cur, mission_id, final)
            return self._require(cur, mission_id)

    def cancel(self, mission_id: str) -> Mission:
        """``pending | running → cancelled``. The point in flight becomes ``failed``
        (detail :data:`DETAIL_CANCELLED`), the others ``skipped``.

        Stopping the arm is the caller's job; this only records the decision.

        Returns:
            The cancelled mission.

        Raises:
            MissionNotFoundError: Unknown id.
            MissionError: The mission is already done, cancelled, interrupted or failed.
        """
        with self._tx() as cur:
            current, _ = self._state(cur, mission_id)
            if current not in (MissionState.PENDING, MissionState.RUNNING):
                raise MissionError(
                    f"mission {mission_id} is {current}; only a pending or running one "
                    "can be cancelled"
                )
            self._close_points(
                cur, mission_id, running_detail=DETAIL_CANCELLED, pending_detail="mission cancelled"
            )
            self._set_mission(cur, mission_id, MissionState.CANCELLED)
            return self._require(cur, mission_id)

    def recover_after_restart(self) -> builtins.list[str]:
        """Call once at server start, before any worker: every ``running`` mission
        becomes ``interrupted``, its running point ``failed`` (detail
        :data:`DETAIL_RESTARTED`) and its unvisited points ``skipped``. Nothing is
        restarted.

        Returns:
            The ids of the interrupted missions (oldest first).
        """
        with self._tx() as cur:
            ids = [
                row[0]
                for row in cur.execute(
                    "SELECT id FROM missions WHERE state = ? ORDER BY created_at, rowid",
                    (MissionState.RUNNING.value,),
                )
            ]
            for mission_id in ids:
                self._close_points(
                    cur,
                    mission_id,
                    running_detail=DETAIL_RESTARTED,
                    pending_detail="mission interrupted by a server restart",
                )
                self._set_mission(cur, mission_id, MissionState.INTERRUPTED)
            return ids

    # -- internals -----------------------------------------------------------------------

    def _configure(self) -> None:
        assert self._conn is not None
        mode = self._conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise MissionError(f"{self.path}: cannot enable the WAL journal (got {mode!r})")
        self._conn.execute("PRAGMA synchronous=FULL")
        self._conn.execute("PRAGMA foreign_keys=ON")

    def _migrate(self) -> None:
        assert self._conn is not None
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                version = int(self._conn.execute("PRAGMA user_version").fetchone()[0])
                if version > SCHEMA_VERSION:
                    raise MissionError(
                        f"{self.path} has schema version {version}; this program knows up to "
                        f"{SCHEMA_VERSION}. Use a newer program or another file."
                    )
                while version < SCHEMA_VERSION:
                    for statement in _MIGRATIONS[version].split(";"):
                        if statement.strip():
                            self._conn.execute(statement)
                    version += 1
                    self._conn.execute(f"PRAGMA user_version = {version}")
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise

    @contextmanager
    def _tx(self, *, write: bool = True) -> Iterator[sqlite3.Cursor]:
        """One transaction under the lock (``BEGIN IMMEDIATE`` for writers)."""
        with self._lock:
            if self._conn is None:
                raise MissionError(f"mission store {self.path} is closed")
            cur = self._conn.cursor()
            cur.execute("BEGIN IMMEDIATE" if write else "BEGIN")
            try:
                yield cur
            except BaseException:
                cur.execute("ROLLBACK")
                raise
            else:
                cur.execute("COMMIT")
            finally:
                cur.close()

    @staticmethod
    def _state(cur: sqlite3.Cursor, mission_id: str) -> tuple[MissionState, int]:
        row = cur.execute(
            "SELECT state, current_index FROM missions WHERE id = ?", (mission_id,)
        ).fetchone()
        if row is None:
            raise MissionNotFoundError(mission_id)
        return MissionState(row[0]), int(row[1])

    @staticmethod
    def _point_state(cur: sqlite3.Cursor, mission_id: str, idx: int) -> tuple[PointState, str]:
        if isinstance(idx, bool) or not isinstance(idx, int):
            raise MissionError(f"point index must be an integer (got {idx!r})")
        row = cur.execute(
            "SELECT state, detail FROM results WHERE mission_id = ? AND idx = ?",
            (mission_id, idx),
        ).fetchone()
        if row is None:
            n = MissionStore._count_points(cur, mission_id)
            raise MissionError(f"mission {mission_id} has points 0..{n - 1}; no point {idx}")
        return PointState(row[0]), str(row[1])

    @staticmethod
    def _count_points(cur: sqlite3.Cursor, mission_id: str) -> int:
        return int(
            cur.execute(
                "SELECT COUNT(*) FROM points WHERE mission_id = ?", (mission_id,)
            ).fetchone()[0]
        )

    @staticmethod
    def _set_mission(
        cur: sqlite3.Cursor,
        mission_id: str,
        state: MissionState,
        *,
        current_index: int | None = None,
    ) -> None:
        if current_index is None:
            cur.execute(
                "UPDATE missions SET state = ?, updated_at = ? WHERE id = ?",
                (state.value, _now_iso(), mission_id),
            )
        else:
            cur.execute(
                "UPDATE missions SET state = ?, updated_at = ?, current_index = ? WHERE id = ?",
                (state.value, _now_iso(), current_index, mission_id),
            )

    @staticmethod
    def _close_points(
        cur: sqlite3.Cursor, mission_id: str, *, running_detail: str, pending_detail: str
    ) -> None:
        now = _now_iso()
        cur.execute(
            "UPDATE results SET state = ?, finished_at = ?, detail = ?"
            " WHERE mission_id = ? AND state = ?",
            (PointState.FAILED.value, now, running_detail, mission_id, PointState.RUNNING.value),
        )
        cur.execute(
            "UPDATE results SET state = ?, detail = ? WHERE mission_id = ? AND state = ?",
            (PointState.SKIPPED.value, pending_detail, mission_id, PointState.PENDING.value),
        )

    def _require(self, cur: sqlite3.Cursor, mission_id: str) -> Mission:
        mission = self._load(cur, mission_id)
        if mission is None:
            raise MissionNotFoundError(mission_id)
        return mission

    @staticmethod
    def _load(cur: sqlite3.Cursor, mission_id: str) -> Mission | None:
        row = cur.execute(
            "SELECT id, name, state, created_at, updated_at, current_index FROM missions"
            " WHERE id = ?",
            (mission_id,),
        ).fetchone()
        if row is None:
            return None
        points = tuple(
            MissionPoint(wall=w, u_m=u, v_m=v, dwell_s=d)
            for w, u, v, d in cur.execute(
                "SELECT wall, u_m, v_m, dwell_s FROM points WHERE mission_id = ? ORDER BY idx",
                (mission_id,),
            )
        )
        results = tuple(
            _result_from_row(r)
            for r in cur.execute(
                f"SELECT {_RESULT_COLUMNS} FROM results WHERE mission_id = ? ORDER BY idx",
                (mission_id,),
            )
        )
        return Mission(
            id=row[0],
            name=row[1],
            state=MissionState(row[2]),
            created_at=datetime.fromisoformat(row[3]),
            updated_at=datetime.fromisoformat(row[4]),
            current_index=int(row[5]),
            points=points,
            results=results,
        )


def _result_from_row(row: Sequence[Any]) -> PointResult:
    (state, reached, t_margin, residual, orient, latch, small, alarms, t0, t1, detail) = row
    return PointResult(
        state=PointState(state),
        reached=bool(reached),
        time_to_margin_s=t_margin,
        residual_m=residual,
        orientation_error_deg=orient,
        latch_offset_m=latch,
        within_small_stroke=None if small is None else bool(small),
        alarms=tuple(json.loads(alarms)),
        started_at=None if t0 is None else datetime.fromisoformat(t0),
        finished_at=None if t1 is None else datetime.fromisoformat(t1),
        detail=detail,
    )


def _validate_name(name: object) -> str:
    if not isinstance(name, str):
        raise MissionError(f"name must be a string (got {type(name).__name__})")
    clean = name.strip()
    if not clean:
        raise MissionError("name must not be empty")
    if len(clean) > MAX_NAME_CHARS:
        raise MissionError(f"name must be at most {MAX_NAME_CHARS} characters (got {len(clean)})")
    return clean


def _validate_points(points: object) -> builtins.list[MissionPoint]:
    if isinstance(points, str | bytes) or not isinstance(points, Sequence):
        raise MissionError("points must be a list of mission points")
    if not points:
        raise MissionError("a mission needs at least one point")
    if len(points) > MAX_POINTS:
        raise MissionError(f"a mission has at most {MAX_POINTS} points (got {len(points)})")
    clean: builtins.list[MissionPoint] = []
    for i, p in enumerate(points):
        if not isinstance(p, MissionPoint):
            raise MissionError(f"points[{i}] must be a MissionPoint (got {type(p).__name__})")
        if not isinstance(p.wall, str) or not p.wall.strip():
            raise MissionError(f"points[{i}].wall must be a non-empty wall name")
        if len(p.wall) > MAX_WALL_CHARS:
            raise MissionError(f"points[{i}].wall must be at most {MAX_WALL_CHARS} characters")
        values = {}
        for field in ("u_m", "v_m", "dwell_s"):
            value = getattr(p, field)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise MissionError(f"points[{i}].{field} must be a number (got {value!r})")
            if not math.isfinite(value):
                raise MissionError(f"points[{i}].{field} must be finite (got {value!r})")
            values[field] = float(value)
        if values["dwell_s"] < 0:
            raise MissionError(f"points[{i}].dwell_s must be >= 0 (got {values['dwell_s']})")
        clean.append(MissionPoint(wall=p.wall.strip(), **values))
    return clean


def _finite_or_none(value: float | None) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MissionError(f"result numbers must be numbers or None (got {value!r})")
    return float(value) if math.isfinite(value) else None


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="microseconds")


def _iso_or_none(t: datetime | None) -> str | None:
    if t is None:
        return None
    if t.tzinfo is None:
        raise MissionError("result times must be timezone-aware (UTC)")
    return t.astimezone(UTC).isoformat(timespec="microseconds")


def _names(enum: type[StrEnum]) -> str:
    return ", ".join(e.value for e in enum)
