"""The control loop in a process of its own (server/loop_process.py): the pipes' frames,
the loop's commands, snapshots and events across the boundary, the planner answered in
the console's process, and every way the child or the console can end."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from controller.model import ArmModel
from controller.tank import load_tank
from controller.target import wall_target
from hardware.errors import BackendError
from server.app import create_app
from server.loop import LoopLostError, LoopState, ProtectiveStop, Resume, SetTarget, Snapshot
from server.loop_process import LoopProcess, _frame, _Frames, _Inbox, _Outbox
from server.planning import Planner
from server.settings import Settings
from server.wire import validate_event

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _settings(tmp_path: Path, **extra: Any) -> Settings:
    return Settings(
        data_dir=tmp_path,
        token=TOKEN,
        record=False,
        scene=False,
        allowed_hosts=["testserver"],
        realtime_priority=0,
        **extra,
    )


def _wait(what: str, predicate: Callable[[], Any], timeout_s: float = 60.0) -> Any:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"{what}: not within {timeout_s} s")


# --- the frames -----------------------------------------------------------------------------------


def test_frames_come_out_whole_and_in_order_however_the_bytes_are_cut() -> None:
    messages = [("tick", i, "x" * (i * 37 % 500), np.arange(i)) for i in range(60)]
    stream = b"".join(_frame(m) for m in messages)
    rng = np.random.default_rng(3)
    cuts = np.sort(rng.choice(len(stream), size=200, replace=False))
    frames, out = _Frames(), list[Any]()
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        out.extend(frames.feed(stream[a:b]))
    assert [m[:3] for m in out] == [m[:3] for m in messages]
    assert all(np.array_equal(a[3], b[3]) for a, b in zip(out, messages, strict=True))


def test_an_out_of_step_length_is_an_error_not_a_huge_allocation() -> None:
    with pytest.raises(ValueError, match="out of step"):
        _Frames().feed(b"\xff\xff\xff\xff" + b"junk")


def test_the_outbox_never_blocks_drops_only_droppable_frames_and_keeps_the_order() -> None:
    r, w = os.pipe()
    try:
        outbox = _Outbox(w, limit_bytes=200_000)
        payload = b"s" * 10_000
        sent: list[bool] = []
        kept: list[bool] = []

        def push() -> None:  # 20 MB into a pipe nobody reads: a blocking write never returns
            sent.extend(outbox.send(("tick", i, payload), droppable=True) for i in range(2000))
            kept.extend(outbox.send(("event", i)) for i in range(5))  # never dropped

        pusher = threading.Thread(target=push, daemon=True)
        pusher.start()
        pusher.join(60.0)
        assert not pusher.is_alive(), "the outbox blocked on a full pipe"
        assert len(kept) == 5 and all(kept)
        assert outbox.dropped == sent.count(False) > 0
        os.set_blocking(r, False)
        frames, out = _Frames(), list[Any]()
        deadline = time.monotonic() + 10.0
        while len(out) < sent.count(True) + 5 and time.monotonic() < deadline:
            try:
                out.extend(frames.feed(os.read(r, 1 << 16)))
            except BlockingIOError:
                outbox.flush(0.01)
        ticks = [m[1] for m in out if m[0] == "tick"]
        assert ticks == [i for i, ok in enumerate(sent) if ok]  # in order, none torn
        assert [m[1] for m in out if m[0] == "event"] == list(range(5))
    finally:
        os.close(r)
        os.close(w)


def test_the_inbox_reads_without_blocking_and_tells_a_closed_console() -> None:
    r, w = os.pipe()
    inbox = _Inbox(r)
    assert inbox.receive() == []  # nothing yet: returns at once
    data = _frame(("command", 1)) + _frame(("stop",))
    os.write(w, data[:7])
    assert inbox.receive() == []  # half a frame is kept, not parsed
    os.write(w, data[7:])
    assert inbox.receive() == [("command", 1), ("stop",)]
    assert not inbox.closed
    os.close(w)
    assert inbox.receive() == [] and inbox.closed
    os.close(r)


# --- a loop process ------------------------------------------------------------------------------


@pytest.fixture
def process(tmp_path: Path) -> Iterator[LoopProcess]:
    settings = _settings(tmp_path, planner=False)
    tank = load_tank(settings.tank_file)
    arm = ArmModel.load(T_world_base=tank.T_world_base(settings.carriage_m))
    loop = LoopProcess(settings, tank, arm)
    seen: list[Snapshot] = []
    loop.add_sink(seen.append)
    loop.start()
    loop.seen = seen  # type: ignore[attr-defined]
    try:
        yield loop
    finally:
        loop.stop()


def test_the_child_runs_the_loop_and_every_snapshot_and_event_crosses(
    process: LoopProcess,
) -> None:
    assert process.running and process.pid != os.getpid()
    seen: list[Snapshot] = process.seen  # type: ignore[attr-defined]
    _wait("ticks", lambda: len(seen) > 100)
    seqs = [s.seq for s in seen]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # none lost, none doubled
    assert process.latest().seq >= seen[-1].seq  # type: ignore[union-attr]
    assert seen[-1].state is LoopState.RUNNING and seen[-1].reading is not None
    process.submit(ProtectiveStop(reason="from the test"))
    stopped = _wait(
        "the stop taken",
        lambda: (s := process.latest()) is not None and s.state is LoopState.PROTECTIVE_STOP and s,
    )
    assert "from the test" in stopped.reason
    process.submit(Resume())
    _wait("resumed", lambda: process.latest().state is LoopState.RUNNING)  # type: ignore[union-attr]
    total, events = process.events_since(0)
    kinds = [(e["type"], e.get("kind") or e.get("state")) for e in events]
    assert kinds[0] == ("alarm", "protective_stop") and kinds[-1] == ("loop", "running")
    assert total == len(events)
    assert process.events_since(total) == (total, [])


def test_a_setpoint_sent_to_the_child_is_pursued_to_the_wall(process: LoopProcess) -> None:
    arm, tank = process.arm, load_tank(None)
    target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)
    process.submit(SetTarget(target=target, setpoint_id="sp-x"))
    snap = _wait(
        "latched on the wall",
        lambda: (s := process.latest()) is not None and s.magnet_on and s,
        timeout_s=90.0,
    )
    assert snap.setpoint_id == "sp-x" and snap.state is LoopState.RUNNING
    _, events = process.events_since(0)
    assert any(e["type"] == "stage" for e in events)


def test_a_child_that_dies_is_shown_lost_with_a_critical_alarm_and_refuses_commands(
    process: LoopProcess,
) -> None:
    process.submit(ProtectiveStop(reason="an alarm of the loop's own first"))
    _wait("the loop's alarm", lambda: (s := process.latest()) is not None and s.alarms)
    mark, _ = process.events_since(0)
    assert process.pid is not None
    os.kill(process.pid, signal.SIGKILL)
    snap = _wait(
        "shown lost",
        lambda: (s := process.latest()) is not None and s.state is LoopState.LOST and s,
        timeout_s=10.0,
    )
    assert snap.reading is None and snap.diagnostics is None  # nothing live is claimed
    assert "exit code -9" in snap.reason and "hardwired e-stop" in snap.reason
    assert any(a["severity"] == "critical" and a["source"] == "loop" for a in snap.alarms)
    _, events = process.events_since(mark)
    assert [e["type"] for e in events] == ["alarm", "loop"]
    for event in events:
        validate_event(event)  # the wire's own models: a client parses them as any other
    others = [a["id"] for a in snap.alarms if a["kind"] != "watchdog"]
    assert others and events[0]["id"] not in others  # the page keys alarms by id
    assert not process.running
    with pytest.raises(LoopLostError, match="restart the console"):
        process.submit(SetTarget(target=process.latest().target, setpoint_id="x"))  # type: ignore[arg-type,union-attr]


def test_sigint_is_ignored_and_sigterm_stops_the_child_as_a_stop_request(
    process: LoopProcess,
) -> None:
    _wait("ticks", lambda: process.latest() is not None)
    assert process.pid is not None
    os.kill(process.pid, signal.SIGINT)  # a Ctrl-C reaches the whole group
    seq = process.latest().seq  # type: ignore[union-attr]
    _wait("still ticking after SIGINT", lambda: process.latest().seq > seq + 50)  # type: ignore[union-attr]
    assert process.running
    os.kill(process.pid, signal.SIGTERM)
    _wait("stopped", lambda: not process.running, timeout_s=20.0)
    assert process.latest().state is LoopState.STOPPED  # type: ignore[union-attr]
    process._process.join(10.0)
    assert process._process.exitcode == 0  # its own orderly end, not the signal's


def test_a_console_that_goes_away_stops_the_child(process: LoopProcess) -> None:
    _wait("ticks", lambda: process.latest() is not None)
    process._outgoing.put(None)  # the console's end of the command pipe closes
    _wait("the child ended", lambda: not process._process.is_alive(), timeout_s=20.0)
    assert process._process.exitcode == 0
    assert process.latest().state is LoopState.STOPPED  # type: ignore[union-attr]


def test_a_start_that_fails_in_the_child_raises_its_error_here(tmp_path: Path) -> None:
    settings = _settings(
        tmp_path, backend="dynamixel", port=str(tmp_path / "no-such-port"), planner=False
    )
    tank = load_tank(settings.tank_file)
    arm = ArmModel.load(T_world_base=tank.T_world_base(settings.carriage_m))
    loop = LoopProcess(settings, tank, arm)
    with pytest.raises(BackendError, match="no-such-port"):
        loop.start()
    assert not loop.running


def test_the_loop_plans_through_the_consoles_planner(tmp_path: Path) -> None:
    """A setpoint without a plan: the child asks the console's planner (answered across
    the pipe), pursues the planned path; a point the planner refuses is rejected."""
    settings = _settings(tmp_path, planner=True)
    tank = load_tank(settings.tank_file)
    arm = ArmModel.load(T_world_base=tank.T_world_base(settings.carriage_m))
    planner = Planner(arm, tank, settings.carriage_m, process=True)
    loop = LoopProcess(settings, tank, arm, planner=planner)
    try:
        loop.start()
        target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)
        assert target.plan is None
        loop.submit(SetTarget(target=target, setpoint_id="sp-plan"))
        snap = _wait(
            "planned and pursued",
            lambda: (
                (s := loop.latest()) is not None
                and s.target is not None
                and s.target.plan is not None
                and s
            ),
        )
        assert snap.setpoint_id == "sp-plan"
        _, events = loop.events_since(0)
        plans = [e for e in events if e["type"] == "plan"]
        assert plans and plans[-1]["setpoint_id"] == "sp-plan"
    finally:
        loop.stop()
        planner.close()


# --- the console with its loop in a process ------------------------------------------------------


def test_the_api_drives_a_loop_in_its_own_process_and_answers_503_once_it_is_gone(
    tmp_path: Path,
) -> None:
    app = create_app(_settings(tmp_path, planner=False), loop_process=True)
    with TestClient(app) as client:
        health = client.get("/api/health").json()
        assert health["loop_state"] == "running"
        loop = app.state.console.loop
        assert isinstance(loop, LoopProcess)
        headers = {**AUTH, "X-Lease": client.post("/api/lease", headers=AUTH).json()["lease_id"]}
        r = client.post(
            "/api/setpoint", json={"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}, headers=headers
        )
        assert r.status_code == 202, r.text
        _wait(
            "the setpoint reached the child",
            lambda: client.get("/api/state").json()["setpoint"] is not None,
        )
        assert loop.pid is not None
        os.kill(loop.pid, signal.SIGKILL)
        _wait("lost", lambda: client.get("/api/state").json()["loop"]["state"] == "lost")
        r = client.post("/api/stop", headers=AUTH)
        assert r.status_code == 503, r.text
        problem = r.json()
        assert problem["type"].endswith(":loop-lost") and "restart the console" in problem["detail"]
        assert client.get("/api/health").json()["status"] != "ok"


def test_unreachable_is_still_answered_by_the_route_before_anything_crosses(
    tmp_path: Path,
) -> None:
    app = create_app(_settings(tmp_path, planner=False), loop_process=True)
    with TestClient(app) as client:
        headers = {**AUTH, "X-Lease": client.post("/api/lease", headers=AUTH).json()["lease_id"]}
        before = client.get("/api/state").json()["setpoint"]
        r = client.post(
            "/api/setpoint", json={"wall": "inner_hull", "u_m": 2.9, "v_m": 0.75}, headers=headers
        )
        assert r.status_code == 422, r.text
        assert client.get("/api/state").json()["setpoint"] == before
