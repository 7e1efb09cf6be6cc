"""Recorder: MCAP round trip, non-blocking submit, alarm dumps, kill -9 durability."""

from __future__ import annotations

import gc
import io
import json
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from server.recorder import (
    ALARM_TOPIC,
    EVENTS_TOPIC,
    STATE_TOPIC,
    ReadStatus,
    Recorder,
    iter_recording,
)

REPO = Path(__file__).resolve().parents[2]


def _snap(i: int, dt_s: float = 0.01, **extra: Any) -> dict[str, Any]:
    return {"t_s": i * dt_s, "seq": i, "stage": "approach", "q_rad": [0.1 * i] * 6, **extra}


def _messages(path: Path, topic: str | None = None) -> list[tuple[str, int, dict[str, Any]]]:
    """Read a cleanly closed file with mcap's own (seeking, indexed) reader."""
    with open(path, "rb") as f:
        return [
            (channel.topic, message.log_time, json.loads(message.data))
            for _schema, channel, message in make_reader(f).iter_messages()
            if topic is None or channel.topic == topic
        ]


@pytest.fixture
def recorder(tmp_path: Path) -> Iterator[Recorder]:
    rec = Recorder(tmp_path)
    yield rec
    rec.stop()


def test_round_trip_500_snapshots(recorder: Recorder) -> None:
    path = recorder.start()
    assert (
        path.name.startswith("run-")
        and path.suffix == ".mcap"
        and path.parent == recorder.directory
    )
    for i in range(500):
        extra: dict[str, Any] = {}
        if i == 7:
            extra = {"position_error_m": math.nan, "e_p_world_m": None}
        if i == 8:
            extra = {"torques_nm": {"total": np.arange(6, dtype=np.float64)}}
        recorder.submit(_snap(i, **extra))
    recorder.event({"kind": "stage", "stage": "integrate", "t_s": 2.0, "reason": "stalled"})
    recorder.stop()
    recorder.stop()  # idempotent
    assert not recorder.running
    assert recorder.written == 501 and recorder.dropped == 0 and recorder.errors == 0

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None  # finished cleanly: summary and footer present
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {STATE_TOPIC, EVENTS_TOPIC}
        assert topics[STATE_TOPIC].message_encoding == "json"
        schema = summary.schemas[topics[STATE_TOPIC].schema_id]
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data)["required"] == ["t_s", "seq"]
    states = _messages(path, STATE_TOPIC)
    assert [m[2]["seq"] for m in states] == list(range(500))
    assert states[42][2] == _snap(42)
    assert states[7][2]["position_error_m"] is None  # NaN written as null
    assert states[8][2]["torques_nm"]["total"] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    (event,) = _messages(path, EVENTS_TOPIC)
    assert event[2]["reason"] == "stalled"

    status = ReadStatus()
    assert len(list(iter_recording(path, topics=[STATE_TOPIC], status=status))) == 500
    assert status.complete and status.error == ""


def test_bad_records_are_counted_not_raised(recorder: Recorder) -> None:
    recorder.start()
    recorder.submit({"seq": 1})  # no t_s
    recorder.submit("not a dict")  # type: ignore[arg-type]
    recorder.submit({"t_s": 0.0, "seq": 2, "obj": object()})
    recorder.event({"bad": object()})
    recorder.submit(_snap(3))
    recorder.stop()
    assert recorder.errors == 4 and recorder.written == 1
    recorder.submit(_snap(4))  # after stop: dropped, not raised
    assert recorder.dropped == 1
    with pytest.raises(RuntimeError):
        recorder.start()


def test_a_failing_disk_is_reported_not_raised(recorder: Recorder) -> None:
    path = recorder.start()
    recorder.submit(_snap(0))
    deadline = time.monotonic() + 5
    while recorder.written < 1 and time.monotonic() < deadline:
        time.sleep(0.01)

    def disk_full(*args: object, **kwargs: object) -> None:
        raise OSError(28, "No space left on device")

    assert recorder._writer is not None
    recorder._writer.add_message = disk_full  # type: ignore[method-assign]
    for i in range(1, 11):
        recorder.submit(_snap(i))
    recorder.stop()
    assert "No space left" in recorder.error
    assert recorder.written == 1 and recorder.dropped == 10
    assert [m.data["seq"] for m in iter_recording(path)] == [0]  # what was written is readable


def test_submit_never_blocks_with_a_stalled_writer(tmp_path: Path) -> None:
    """10 000 submits while the writer thread is stuck (for 30 s unless released):
    each call takes < 50 µs, and the overflow is counted in ``dropped``.

    This shared VM stalls any thread now and then for 30 µs to a few ms (a bare
    ``deque.append`` shows it too), at random calls. So the 10 000 submits are
    timed in 5 rounds and call k's cost is its fastest round: a stall hits one
    round, a cost of the code path (e.g. waiting for the writer) hits every round.
    No call in any round may take 100 ms (a waiting submit would take seconds).
    """
    n, n_rounds = 10_000, 5
    rec = Recorder(tmp_path, queue_size=2000)
    entered, release = threading.Event(), threading.Event()
    real_write = rec._write_snapshot

    def stalled(t_ns: int, snapshot: dict[str, Any]) -> None:
        entered.set()
        release.wait(30)
        real_write(t_ns, snapshot)

    rec._write_snapshot = stalled  # type: ignore[method-assign]
    rec.start()
    snaps = [_snap(i) for i in range(1, n + 1)]
    durations_ns = np.empty((n_rounds, n), dtype=np.int64)
    try:
        rec.submit(_snap(0))
        assert entered.wait(5), "writer thread never picked up the first snapshot"
        clock = time.perf_counter_ns
        for r in range(n_rounds):
            gc.collect()
            row = durations_ns[r]
            for k, s in enumerate(snaps):
                t0 = clock()
                rec.submit(s)
                row[k] = clock() - t0
        assert rec.dropped == n_rounds * n - 2000  # the oldest went; the queue kept the newest
    finally:
        release.set()
        rec.stop()
    per_call_us = durations_ns.min(axis=0) / 1e3
    summary = (
        f"per call (fastest of {n_rounds}): max {per_call_us.max():.1f} µs, "
        f"median {np.median(per_call_us):.2f} µs; any round: max {durations_ns.max() / 1e3:.0f} µs"
    )
    assert durations_ns.max() < 100_000_000, summary  # never waited for the writer
    assert per_call_us.max() < 50.0, summary
    assert rec.written == 1 + 2000 and rec.written + rec.dropped == 1 + n_rounds * n
    seqs = [m[2]["seq"] for m in _messages(rec.path, STATE_TOPIC)]  # type: ignore[arg-type]
    assert seqs == [0, *range(n - 1999, n + 1)]


def test_alarm_dump_holds_the_last_seconds(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, dump_seconds=2.0)
    rec.start()
    for i in range(1001):  # t_s 0 … 10 s at 100 Hz
        rec.submit(_snap(i))
    alarm = {"id": "overload/J2", "kind": "alarm", "joint": 2, "t_s": 10.0}
    rec.dump_alarm(alarm)
    rec.submit(_snap(1001))  # after the alarm: not required in the dump
    rec.stop()
    (dump,) = rec.dumps
    assert dump.name.startswith("alarm-overload_J2-") and dump.suffix == ".mcap"
    assert not list(tmp_path.glob("*.part"))
    states = [m[2] for m in _messages(dump, STATE_TOPIC)]
    times = [s["t_s"] for s in states]
    assert min(times) >= 10.0 - 2.0 - 1e-9 and max(times) >= 10.0
    assert len([t for t in times if t <= 10.0]) == 201  # every snapshot of [8 s, 10 s]
    (alarm_msg,) = _messages(dump, ALARM_TOPIC)
    assert alarm_msg[2] == alarm
    assert len(_messages(rec.path, STATE_TOPIC)) == 1002  # type: ignore[arg-type]


def test_flushes_and_fsyncs_on_schedule(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rec = Recorder(tmp_path, flush_period_s=0.05, fsync_period_s=0.2)
    rec.start()
    assert rec.path is not None
    inode = rec.path.stat().st_ino
    synced: list[float] = []
    real_fsync = os.fsync

    def counting_fsync(fd: int) -> None:
        if os.fstat(fd).st_ino == inode:
            synced.append(time.monotonic())
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", counting_fsync)
    t_end = time.monotonic() + 1.0
    i = 0
    sizes = []
    while time.monotonic() < t_end:
        rec.submit(_snap(i))
        i += 1
        time.sleep(0.005)
        sizes.append(rec.path.stat().st_size)
    rec.stop()
    assert 3 <= len(synced) <= 8, synced
    assert len(set(sizes)) >= 10  # the file grew during the run, not only at the end


class _Unseekable(io.RawIOBase):
    """A file seen as a pipe, so ``make_reader`` reads it linearly (no summary)."""

    def __init__(self, f: io.BufferedReader) -> None:
        self._f = f

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readinto(self, b: Any) -> int:
        return self._f.readinto(b)


_CHILD = textwrap.dedent(
    """
    import sys, time
    from server.recorder import Recorder
    rec = Recorder(sys.argv[1])  # default flush_period_s=1.0
    print(rec.start(), flush=True)
    i = 0
    t0 = time.monotonic()
    while True:
        rec.submit({"t_s": time.time(), "seq": i, "q_rad": [0.0] * 6, "stage": "hold"})
        i += 1
        time.sleep(max(0.0, t0 + i * 0.01 - time.monotonic()))
    """
)


def test_kill_9_loses_at_most_about_a_second(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert child.stdout is not None
        path = Path(child.stdout.readline().strip())
        time.sleep(2.7)  # a couple of flushes, then die in the middle of a flush period
        assert child.poll() is None, "recorder child died on its own"
        kill_time_s = time.time()
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
        if child.stdout is not None:
            child.stdout.close()
    assert child.returncode == -signal.SIGKILL

    # The indexed reader needs the footer that a killed writer never wrote…
    with open(path, "rb") as f, pytest.raises((McapError, struct.error)):
        list(make_reader(f).iter_messages())
    # …so read the data section linearly and keep what is readable.
    seqs: list[int] = []
    last_log_s = 0.0
    with open(path, "rb") as f:
        try:
            for _schema, channel, message in make_reader(_Unseekable(f)).iter_messages(  # type: ignore[arg-type]
                log_time_order=False
            ):
                assert channel.topic == STATE_TOPIC
                seqs.append(json.loads(message.data)["seq"])
                last_log_s = message.log_time / 1e9
        except (McapError, struct.error):
            pass  # the truncated tail
    assert seqs == list(range(len(seqs))) and len(seqs) > 100
    assert kill_time_s - last_log_s <= 1.5, f"lost {kill_time_s - last_log_s:.2f} s"

    status = ReadStatus()
    salvaged = list(iter_recording(path, status=status))
    assert not status.complete and len(salvaged) == len(seqs)


def test_producers_on_several_threads_at_once_lose_nothing_and_never_break_the_writer(
    tmp_path: Path,
) -> None:
    """The loop's thread (``submit``), the alarm/event feed (``event``) and alarm dumps
    (``dump_alarm``), hammered together with a tiny GIL switch interval so that a
    producer is often interrupted between picking a queue and appending to it. Every
    record must reach the file and the writer must never fail (it died with "deque
    mutated during iteration" when a producer appended to a queue it was draining)."""
    rec = Recorder(tmp_path, flush_period_s=0.05, fsync_period_s=0.5, queue_size=1_000_000)
    path = rec.start()
    n_threads, per_thread = 6, 4000
    go = threading.Barrier(n_threads)

    def produce(k: int) -> None:
        go.wait()
        for i in range(per_thread):
            n = k * per_thread + i
            if k % 3 == 0:
                rec.submit(_snap(n))
            elif k % 3 == 1:
                rec.event({"type": "alarm", "id": n, "severity": "warning"})
            elif i % 400 == 0:
                rec.dump_alarm({"type": "alarm", "id": f"{k}-{i}", "severity": "critical"})
            else:
                rec.event({"type": "stage", "n": n})

    old_interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=produce, args=(k,)) for k in range(n_threads)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    finally:
        sys.setswitchinterval(old_interval)
    rec.stop()
    assert rec.error == "" and rec.errors == 0, rec.error
    total = n_threads * per_thread
    n_dumps = (n_threads // 3) * (per_thread // 400)
    assert rec.dropped == 0
    assert rec.written == total - n_dumps
    messages = _messages(path)
    assert len(messages) == total - n_dumps
    seqs = sorted(m[2]["seq"] for m in messages if m[0] == STATE_TOPIC)
    expected = sorted(k * per_thread + i for k in (0, 3) for i in range(per_thread))
    assert seqs == expected
    assert len(rec.dumps) == n_dumps


def _wait(predicate: Any, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s")
        time.sleep(0.01)


def test_a_failed_run_file_is_reported_and_recording_restarts_on_a_new_file(
    tmp_path: Path,
) -> None:
    failures: list[str] = []
    recovered: list[Path] = []
    rec = Recorder(
        tmp_path,
        flush_period_s=0.05,
        retry_period_s=0.3,
        on_failure=failures.append,
        on_recovered=recovered.append,
    )
    first = rec.start()
    assert rec.health()["state"] == "recording"
    for i in range(10):
        rec.submit(_snap(i))
    _wait(lambda: rec.written == 10)

    def io_error(*args: object, **kwargs: object) -> None:
        raise OSError(5, "Input/output error")

    assert rec._writer is not None
    rec._writer.add_message = io_error  # type: ignore[method-assign]
    rec.submit(_snap(10))  # fails, lost with its batch
    _wait(lambda: bool(failures))
    health = rec.health()
    assert health["state"] == "failed" and "Input/output error" in health["error"]
    assert health["file"] == str(first) and rec.failed
    for i in range(11, 21):  # while failed: kept queued for the new file
        rec.submit(_snap(i))
    _wait(lambda: bool(recovered))
    assert recovered == [rec.path] and rec.path != first and rec.paths == [first, rec.path]
    for i in range(21, 31):
        rec.submit(_snap(i))
    rec.stop()
    health = rec.health()
    assert health["state"] == "stopped" and health["restarts"] == 1 and not rec.failed
    assert len(failures) == 1 and "Input/output error" in failures[0]
    # The new file is complete and indexed; the failed one is readable up to the failure.
    assert [m[2]["seq"] for m in _messages(rec.path)] == list(range(11, 31))
    assert [m.data["seq"] for m in iter_recording(first)] == list(range(10))
    assert rec.dropped == 1


def test_a_recorder_that_cannot_restart_keeps_trying_and_keeps_the_queue(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A full disk: no new file can be made either. The recorder stays failed (and says
    why), leaves no empty files behind, and records again once the disk has room."""
    import server.recorder as recorder_module

    failures: list[str] = []
    recovered: list[Path] = []
    rec = Recorder(
        tmp_path,
        flush_period_s=0.05,
        retry_period_s=0.1,
        on_failure=failures.append,
        on_recovered=recovered.append,
    )
    first = rec.start()
    real_new_writer = recorder_module._new_writer
    disk_full = threading.Event()
    disk_full.set()

    def new_writer(f: Any) -> Any:
        if disk_full.is_set():
            raise OSError(28, "No space left on device")
        return real_new_writer(f)

    monkeypatch.setattr(recorder_module, "_new_writer", new_writer)

    def no_space(*args: object, **kwargs: object) -> None:
        raise OSError(28, "No space left on device")

    assert rec._writer is not None
    rec._writer.add_message = no_space  # type: ignore[method-assign]
    rec.submit(_snap(-1))  # the write that finds the disk full
    _wait(lambda: bool(failures))
    for i in range(5):
        rec.submit(_snap(i))
    time.sleep(0.8)  # several attempts
    assert rec.health()["state"] == "failed" and "No space left" in rec.health()["error"]
    assert sorted(tmp_path.glob("run-*.mcap")) == [first]  # no empty files from the attempts
    assert not recovered
    disk_full.clear()
    _wait(lambda: bool(recovered), timeout_s=15.0)
    rec.stop()
    assert [m[2]["seq"] for m in _messages(rec.path)] == list(range(5))


def test_the_console_raises_an_alarm_and_health_degrades_while_recording_failed(
    tmp_path: Path,
) -> None:
    """A real app (lifespan, loop thread, recorder feed): a failing run file is a
    recorder alarm and a degraded /api/health naming the file and the error; once the
    recorder writes a new file, the alarm clears and health is ok again."""
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import Settings

    settings = Settings(
        data_dir=tmp_path, token="rec-token-0123456789", scene=False, allowed_hosts=["testserver"]
    )
    with TestClient(create_app(settings)) as client:
        console = client.app.state.console  # type: ignore[attr-defined]
        rec: Recorder = console.recorder
        health = client.get("/api/health").json()
        assert health["status"] == "ok" and health["recorder"]["state"] == "recording"
        first = rec.path
        assert first is not None and health["recorder"]["file"] == str(first)
        _wait(lambda: rec.written > 5)

        def io_error(*args: object, **kwargs: object) -> None:
            raise OSError(5, "Input/output error")

        rec._writer.add_message = io_error  # type: ignore[union-attr, method-assign]
        _wait(lambda: client.get("/api/health").json()["status"] == "degraded")
        health = client.get("/api/health").json()
        assert health["recorder"]["state"] == "failed", health
        assert "Input/output error" in health["recorder"]["error"]

        def recorder_alarm() -> dict[str, Any] | None:
            state = client.get("/api/state").json()
            return next((a for a in state["alarms"] if a["kind"] == "recorder"), None)

        _wait(lambda: recorder_alarm() is not None)
        alarm = recorder_alarm()
        assert alarm is not None and alarm["active"] and "Input/output" in alarm["message"]
        # The recorder restarts on a new file (default retry 2 s): alarm cleared, health ok.
        _wait(lambda: client.get("/api/health").json()["status"] == "ok", timeout_s=15.0)
        health = client.get("/api/health").json()
        assert health["recorder"]["file"] != str(first) and health["recorder"]["restarts"] == 1
        _wait(lambda: not (recorder_alarm() or {}).get("active", False))
        written = rec.written
        _wait(lambda: rec.written > written + 20)
    assert rec.paths[-1] != first and len(_messages(rec.paths[-1], STATE_TOPIC)) > 20


def test_a_console_whose_loop_cannot_start_leaves_no_recording(tmp_path: Path) -> None:
    """The serial port is missing: the lifespan fails before the loop holds the arm, and
    no (empty) run file may be left behind."""
    from fastapi.testclient import TestClient

    from hardware.errors import BackendError
    from server.app import create_app
    from server.settings import Settings

    settings = Settings(
        backend="dynamixel",
        port=str(tmp_path / "no-such-tty"),
        data_dir=tmp_path,
        token="rec-token-0123456789",
        scene=False,
        allowed_hosts=["testserver"],
    )
    with pytest.raises(BackendError), TestClient(create_app(settings)):
        pass
    assert not list(tmp_path.glob("recordings/*.mcap")), list(tmp_path.glob("recordings/*"))


def test_repair_makes_a_recording_cut_anywhere_readable_by_the_indexed_reader(
    tmp_path: Path,
) -> None:
    """A recording cut at arbitrary byte offsets (as kill -9 or a power cut leaves it):
    the repaired file opens with mcap's make_reader and holds exactly what a linear read
    of the cut file recovers, with times and sequence numbers kept."""
    from server.recorder import RecordingBusyError, repair_recording

    rec = Recorder(tmp_path / "rec", flush_period_s=0.02)
    path = rec.start()
    for i in range(600):
        rec.submit(_snap(i))
        if i % 100 == 0:
            rec.event({"type": "stage", "i": i})
        if i % 50 == 0:
            time.sleep(0.03)  # several chunks
    # A live recording is refused (repairing it in place would cut the recorder off).
    _wait(lambda: rec.written > 100)
    with pytest.raises(RecordingBusyError):
        repair_recording(path)
    rec.stop()
    whole = path.read_bytes()
    full = _messages(path)
    for cut in (len(whole) // 7, len(whole) // 3, len(whole) // 2, len(whole) - 40):
        broken = tmp_path / f"cut-{cut}.mcap"
        broken.write_bytes(whole[:cut])
        with open(broken, "rb") as f, pytest.raises((McapError, struct.error)):
            list(make_reader(f).iter_messages())
        linear = [(m.topic, m.log_time_ns, m.data) for m in iter_recording(broken)]
        result = repair_recording(broken)
        assert result.output == broken and not result.was_complete and result.error
        assert result.messages == len(linear)
        repaired = _messages(broken)
        assert sorted(repaired, key=lambda m: m[1]) == sorted(linear, key=lambda m: m[1])
        if cut == len(whole) - 40:  # cut in the summary: the data section is whole
            assert len(repaired) == len(full) == 606
    assert repair_recording(path).output is None  # complete: nothing to do
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "text.mcap").write_bytes(b"hello, not a recording at all")
    for bad in ("empty.mcap", "text.mcap"):
        with pytest.raises(ValueError):
            repair_recording(tmp_path / bad)
    assert sorted(p.name for p in tmp_path.glob("*.part")) == []
