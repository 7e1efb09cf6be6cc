"""MissionStore: durability across kill -9, validation, state rules, concurrent writers."""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from server.missions import (
    DETAIL_CANCELLED,
    DETAIL_RESTARTED,
    SCHEMA_VERSION,
    MissionError,
    MissionNotFoundError,
    MissionPoint,
    MissionState,
    MissionStore,
    PointResult,
    PointState,
)

REPO = Path(__file__).resolve().parents[2]

POINTS = [
    MissionPoint(wall="inner_hull", u_m=0.9, v_m=0.75, dwell_s=2.0),
    MissionPoint(wall="ceiling", u_m=0.9, v_m=0.6, dwell_s=0.0),
    MissionPoint(wall="shell", u_m=2.0, v_m=0.6, dwell_s=1.5),
]


def _reached(**kw: object) -> PointResult:
    fields: dict[str, object] = {
        "state": PointState.REACHED,
        "reached": True,
        "time_to_margin_s": 4.2,
        "residual_m": 0.011,
        "orientation_error_deg": 3.5,
        "latch_offset_m": 0.02,
        "within_small_stroke": True,
        "alarms": ("overload_j2",),
    }
    fields.update(kw)
    return PointResult(**fields)  # type: ignore[arg-type]


@pytest.fixture
def store(tmp_path: Path) -> Iterator[MissionStore]:
    s = MissionStore(tmp_path / "missions.db")
    yield s
    s.close()


def test_pragmas_and_schema_version(tmp_path: Path) -> None:
    path = tmp_path / "m.db"
    with MissionStore(path):
        pass
    conn = sqlite3.connect(path)
    try:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    finally:
        conn.close()
    with MissionStore(path) as again:  # reopening an up-to-date file is a no-op
        assert again.list() == []
    conn = sqlite3.connect(path)
    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    conn.close()
    with pytest.raises(MissionError, match="schema version"):
        MissionStore(path)


def test_create_get_list_roundtrip(store: MissionStore) -> None:
    a = store.create("  first  ", POINTS)
    b = store.create("second", POINTS[:1])
    assert a.name == "first" and a.state == MissionState.PENDING == "pending"
    assert a.points == tuple(POINTS)
    assert [r.state for r in a.results] == ["pending"] * 3
    assert a.created_at.tzinfo is not None and a.current_index == 0
    assert store.get(a.id) == a
    assert store.get("no-such-id") is None
    assert [m.id for m in store.list()] == [b.id, a.id]  # newest first
    assert [m.id for m in store.list(limit=1)] == [b.id]
    d = a.to_dict()
    assert d["points"][0] == {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75, "dwell_s": 2.0}
    assert d["results"][0]["state"] == "pending"


@pytest.mark.parametrize(
    ("name", "points", "message"),
    [
        ("m", [], "at least one point"),
        ("", POINTS, "name must not be empty"),
        ("x" * 201, POINTS, "at most 200 characters"),
        (
            "m",
            [MissionPoint(wall="shell", u_m=math.nan, v_m=0.0)],
            r"points\[0\].u_m must be finite",
        ),
        (
            "m",
            [MissionPoint(wall="shell", u_m=0.0, v_m=math.inf)],
            r"points\[0\].v_m must be finite",
        ),
        (
            "m",
            [POINTS[0], MissionPoint(wall="shell", u_m=0.0, v_m=0.0, dwell_s=-1.0)],
            r"points\[1\].dwell_s must be >= 0",
        ),
        ("m", [MissionPoint(wall=" ", u_m=0.0, v_m=0.0)], "non-empty wall"),
        ("m", [MissionPoint(wall="shell", u_m="1", v_m=0.0)], "must be a number"),  # type: ignore[arg-type]
        ("m", [{"wall": "shell"}], "must be a MissionPoint"),
    ],
)
def test_create_validation(store: MissionStore, name: str, points: list[Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        store.create(name, points)
    assert store.list() == []  # nothing half-written


def test_name_of_exactly_200_chars_is_fine(store: MissionStore) -> None:
    assert len(store.create("x" * 200, POINTS).name) == 200


def test_full_run_records_results(store: MissionStore) -> None:
    m = store.create("run", POINTS)
    assert store.start(m.id).state == "running"
    store.point_started(m.id, 0)
    after = store.record_result(m.id, 0, _reached())
    assert after.current_index == 1
    r0 = after.results[0]
    assert r0.state == "reached" and r0.reached and r0.alarms == ("overload_j2",)
    assert r0.started_at is not None and r0.finished_at is not None
    assert r0.started_at <= r0.finished_at
    store.point_started(m.id, 1)
    with pytest.raises(MissionError, match="still running"):
        store.point_started(m.id, 2)
    store.record_result(
        m.id, 1, PointResult(state=PointState.FAILED, residual_m=math.nan, detail="no margin")
    )
    done = store.finish(m.id, "done")
    assert done.state == "done"
    assert [r.state for r in done.results] == ["reached", "failed", "skipped"]
    assert done.results[1].residual_m is None  # NaN is stored as unknown
    assert done.results[2].detail == "mission finished (done)"
    with pytest.raises(MissionError, match="not running"):
        store.record_result(m.id, 2, _reached())


def test_state_rules(store: MissionStore) -> None:
    m = store.create("rules", POINTS)
    with pytest.raises(MissionError, match="not running"):
        store.point_started(m.id, 0)
    with pytest.raises(MissionError, match="not running"):
        store.finish(m.id, "done")
    store.start(m.id)
    with pytest.raises(MissionError, match="only a pending one starts"):
        store.start(m.id)
    with pytest.raises(MissionError, match="no point 7"):
        store.point_started(m.id, 7)
    with pytest.raises(MissionError, match="reached, failed, stalled or skipped"):
        store.record_result(m.id, 0, PointResult(state=PointState.RUNNING))
    with pytest.raises(MissionError, match="done or failed"):
        store.finish(m.id, "cancelled")
    with pytest.raises(MissionError, match="done or failed"):
        store.finish(m.id, "bogus")
    with pytest.raises(MissionNotFoundError):
        store.start("missing")
    store.record_result(m.id, 0, PointResult(state=PointState.SKIPPED, detail="operator"))
    with pytest.raises(MissionError, match="already has a result"):
        store.record_result(m.id, 0, _reached())
    with pytest.raises(MissionError, match="is skipped"):
        store.point_started(m.id, 0)


def test_cancel_rules(store: MissionStore) -> None:
    pending = store.create("p", POINTS)
    cancelled = store.cancel(pending.id)
    assert cancelled.state == "cancelled"
    assert [r.state for r in cancelled.results] == ["skipped"] * 3
    with pytest.raises(ValueError, match="only a pending or running one"):
        store.cancel(pending.id)
    with pytest.raises(MissionError):
        store.start(pending.id)

    running = store.create("r", POINTS)
    store.start(running.id)
    store.point_started(running.id, 0)
    c = store.cancel(running.id)
    assert c.state == "cancelled" and c.current_index == 0
    assert c.results[0].state == "failed" and c.results[0].detail == DETAIL_CANCELLED
    assert [r.state for r in c.results[1:]] == ["skipped", "skipped"]
    # The worker may still record what it measured at the point in flight, once.
    late = store.record_result(
        running.id, 0, PointResult(state=PointState.FAILED, residual_m=0.05, detail="stopped")
    )
    assert late.state == "cancelled" and late.results[0].residual_m == 0.05
    with pytest.raises(MissionError):
        store.record_result(running.id, 0, _reached())
    with pytest.raises(MissionError):
        store.record_result(running.id, 1, _reached())
    with pytest.raises(MissionError, match="not running"):
        store.finish(running.id, "done")

    finished = store.create("f", POINTS[:1])
    store.start(finished.id)
    store.finish(finished.id, MissionState.FAILED)
    with pytest.raises(ValueError, match="failed; only a pending or running one"):
        store.cancel(finished.id)
    with pytest.raises(MissionNotFoundError):
        store.cancel("missing")


def test_recover_after_restart_in_process(store: MissionStore) -> None:
    idle = store.create("idle", POINTS)
    busy = store.create("busy", POINTS)
    store.start(busy.id)
    store.point_started(busy.id, 0)
    assert store.recover_after_restart() == [busy.id]
    m = store.get(busy.id)
    assert m is not None and m.state == "interrupted"
    assert m.results[0].state == "failed" and m.results[0].detail == DETAIL_RESTARTED
    assert store.get(idle.id) == idle  # pending missions are untouched and do not start
    assert store.recover_after_restart() == []


_CHILD = textwrap.dedent(
    """
    import sys, time
    from server.missions import MissionPoint, MissionStore, PointResult, PointState
    store = MissionStore(sys.argv[1])
    pts = [MissionPoint(wall="shell", u_m=0.1 * i, v_m=0.5, dwell_s=1.0) for i in range(4)]
    m = store.create("killed mid-way", pts)
    store.start(m.id)
    store.point_started(m.id, 0)
    store.record_result(m.id, 0, PointResult(state=PointState.REACHED, reached=True,
                                             residual_m=0.012, alarms=("a1",)),
                        inspection={"index": 0, "result": "latched", "residual_m": 0.012})
    store.point_started(m.id, 1)
    print(m.id, flush=True)
    time.sleep(60)
    """
)


def test_mission_survives_kill_9(tmp_path: Path) -> None:
    db = tmp_path / "missions.db"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(db)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert child.stdout is not None
        mission_id = child.stdout.readline().strip()
        assert mission_id, "child died before creating the mission"
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
        if child.stdout is not None:
            child.stdout.close()
    assert child.returncode == -signal.SIGKILL

    with MissionStore(db) as store:
        before = store.get(mission_id)
        assert before is not None and before.state == "running"
        assert before.results[0].state == "reached" and before.results[0].residual_m == 0.012
        assert before.results[0].alarms == ("a1",)
        # The point's inspection record was committed with its result.
        record = {"index": 0, "result": "latched", "residual_m": 0.012}
        assert store.inspections(mission_id) == [record]
        assert store.recover_after_restart() == [mission_id]
        after = store.get(mission_id)
        assert after is not None and after.state == "interrupted"
        assert after.results[0].state == "reached"  # the recorded result is kept
        assert after.results[1].state == "failed" and after.results[1].detail == DETAIL_RESTARTED
        assert [r.state for r in after.results[2:]] == ["skipped", "skipped"]
        assert all(m.state != "running" for m in store.list())
        assert not any(r.state in ("pending", "running") for r in after.results)
        assert store.inspections(mission_id) == [record]  # the point in flight has none


def _worker(store: MissionStore, k: int, n_missions: int, errors: list[BaseException]) -> None:
    try:
        for j in range(n_missions):
            m = store.create(f"t{k}-{j}", POINTS)
            store.start(m.id)
            for i in range(len(POINTS)):
                store.point_started(m.id, i)
                store.record_result(m.id, i, _reached(residual_m=k + i / 10))
                store.list(limit=5)
            store.finish(m.id, "done")
    except BaseException as exc:
        errors.append(exc)


@pytest.mark.parametrize("shared", [True, False], ids=["one-store", "store-per-thread"])
def test_concurrent_writers_do_not_corrupt(tmp_path: Path, shared: bool) -> None:
    db = tmp_path / "missions.db"
    stores = [MissionStore(db)] if shared else [MissionStore(db) for _ in range(4)]
    errors: list[BaseException] = []
    n_missions = 6
    threads = [
        threading.Thread(target=_worker, args=(stores[k % len(stores)], k, n_missions, errors))
        for k in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not any(t.is_alive() for t in threads)
    assert errors == []
    for s in stores:
        s.close()
    with MissionStore(db) as store:
        missions = store.list(limit=1000)
        assert len(missions) == 4 * n_missions
        for m in missions:
            k = int(m.name[1 : m.name.index("-")])
            assert m.state == "done" and m.current_index == len(POINTS)
            assert [r.residual_m for r in m.results] == [k + i / 10 for i in range(len(POINTS))]
    conn = sqlite3.connect(db)
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert conn.execute("PRAGMA foreign_key_check").fetchall() == []
    finally:
        conn.close()


def test_closed_store_refuses(tmp_path: Path) -> None:
    store = MissionStore(tmp_path / "m.db")
    store.close()
    store.close()
    with pytest.raises(MissionError, match="closed"):
        store.list()


def test_a_version_1_file_migrates_keeping_its_results_and_takes_a_stalled_point(
    tmp_path: Path,
) -> None:
    """Files made before the stall verdict (schema 1, whose CHECK knows no ``stalled``)
    open, keep every result, and record a stalled point."""
    from server.missions import _SCHEMA_V1

    path = tmp_path / "v1.db"
    conn = sqlite3.connect(path)
    conn.executescript(_SCHEMA_V1)
    now = "2026-12-01T00:00:00+00:00"
    conn.execute("INSERT INTO missions VALUES ('m1', 'old', ?, ?, 'done', 0)", (now, now))
    conn.execute("INSERT INTO points VALUES ('m1', 0, 'inner_hull', 0.9, 0.75, 0)")
    conn.execute(
        "INSERT INTO results (mission_id, idx, state, reached, residual_m)"
        " VALUES ('m1', 0, 'reached', 1, 0.012)"
    )
    with pytest.raises(sqlite3.IntegrityError):
        conn.execute("UPDATE results SET state = 'stalled'")
    conn.execute("PRAGMA user_version = 1")
    conn.commit()
    conn.close()
    with MissionStore(path) as store:
        old = store.get("m1")
        assert old is not None and old.results[0].residual_m == 0.012
        mission = store.create("new", POINTS[:1])
        store.start(mission.id)
        store.point_started(mission.id, 0)
        store.record_result(
            mission.id, 0, PointResult(state=PointState.STALLED, detail="stalled (joint_limit)")
        )
        got = store.get(mission.id)
        assert got is not None and got.results[0].state == "stalled"
        # Schema 3: an old mission has no inspection records.
        assert store.inspections("m1") == []
        with pytest.raises(MissionNotFoundError):
            store.inspections("no-such-mission")
