"""Crash-tolerant telemetry recording to MCAP (JSON messages).

:class:`Recorder` takes state snapshots and events from the control loop without
ever blocking it: :meth:`Recorder.submit` and :meth:`Recorder.event` append to a
bounded in-memory queue (the oldest entry is dropped and counted when it is
full) and return. A writer thread encodes and writes them to
``run-<UTC>.mcap``: channel ``/state`` (snapshots) and ``/events`` (alarm and
stage events).

Durability (safety notes §5.5, goals H32/H33): mcap's ``Writer`` keeps a chunk in
memory until it passes ``chunk_size``, so the writer thread calls
``Writer.flush()`` (finish the chunk in progress, write it, flush the stream)
every ``flush_period_s``, and ``os.fsync`` every ``fsync_period_s``. A
``kill -9`` loses at most about ``flush_period_s`` of data (it is in the page
cache); a power cut at most ``fsync_period_s``. A crashed file has no summary or
footer; :func:`iter_recording` reads what is readable from such a file (so does
``mcap recover``) and :func:`repair_recording` rewrites it with a summary and index.

A write failure (disk full, I/O error, a bug) never ends the recording: the
writer reports it (``on_failure``), keeps what is queued, and after
``retry_period_s`` restarts on a new ``run-<UTC>.mcap`` (``on_recovered``);
:meth:`Recorder.health` says which file is being written and the last error.

:meth:`Recorder.dump_alarm` writes ``alarm-<id>-<UTC>.mcap``: the last
``dump_seconds`` of snapshots (by their ``t_s``), kept in a ring buffer by the
writer thread, plus the alarm record on channel ``/alarm``.

Beside the JSON state, a :class:`RecordingExtras` (the console gives
:class:`server.foxglove_view.FoxgloveRecording`) adds, from the writer thread, more
channels computed from each snapshot (Foxglove's ``/tf``, ``/joint_states``), messages
at the start of every file (``/robot_description``, ``/scene``), attachments (URDF,
tank and hardware files) and metadata records (version, mode, gains); alarm dumps carry
them too. Whatever the extras cost is paid on the writer thread, never by the loop.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any, Protocol

from mcap.exceptions import InvalidMagic
from mcap.reader import NonSeekingReader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

try:
    import fcntl
except ImportError:  # not POSIX: no advisory locks, repair cannot tell a live file
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

STATE_TOPIC = "/state"
EVENTS_TOPIC = "/events"
ALARM_TOPIC = "/alarm"

#: JSON schema of ``/state`` (the keys every snapshot has; others are free).
STATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "roboship.State",
    "description": "One control-loop state snapshot.",
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "controller time [s]"},
        "seq": {"type": "integer", "description": "tick counter"},
    },
    "required": ["t_s", "seq"],
    "additionalProperties": True,
}
#: JSON schema of ``/events`` and ``/alarm``.
EVENT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "roboship.Event",
    "description": "An alarm or a stage event.",
    "type": "object",
    "additionalProperties": True,
}

#: Most snapshots the alarm ring holds whatever their times (memory bound).
_RING_MAX = 100_000
#: Most alarm dumps waiting to be written.
_DUMPS_MAX = 64
#: Longest time the writer thread sleeps between looks at the queue [s].
_POLL_S = 0.02


class RecordingExtras(Protocol):
    """What a recording carries besides ``/state``, ``/events`` and ``/alarm``.

    Every method is called from the recorder's writer thread only (an implementation may
    own thread-unsafe state, e.g. a ``pin.Data``); one that raises costs the record it
    was asked for (counted in :attr:`Recorder.errors`), never the recording.
    """

    def channels(self) -> Sequence[tuple[str, dict[str, Any]]]:
        """``(topic, JSON schema)`` of the extra channels; ``title`` names the schema."""
        ...

    def attachments(self) -> Sequence[tuple[str, str, bytes]]:
        """``(name, media type, data)`` attached to every file."""
        ...

    def metadata(self) -> Mapping[str, Mapping[str, str]]:
        """Metadata records (name → string map) of every file."""
        ...

    def opening(self, t_ns: int) -> Sequence[tuple[str, dict[str, Any]]]:
        """``(topic, message)`` written at the start of every file, at UNIX time ``t_ns``."""
        ...

    def per_snapshot(
        self, snapshot: dict[str, Any], t_ns: int
    ) -> Sequence[tuple[str, dict[str, Any]]]:
        """``(topic, message)`` derived from one snapshot (may be none: decimated)."""
        ...


@dataclass(frozen=True, kw_only=True)
class RecordedMessage:
    """One message read back from a recording.

    Attributes:
        topic: Channel topic (``/state``, ``/events``, ``/alarm``).
        log_time_ns: When it was submitted (UNIX time) [ns].
        sequence: MCAP sequence number (the snapshot's ``seq`` modulo 2³²).
        data: The decoded JSON object.
    """

    topic: str
    log_time_ns: int
    sequence: int
    data: dict[str, Any]


@dataclass(kw_only=True)
class ReadStatus:
    """How far :func:`iter_recording` got (filled in while it iterates).

    Attributes:
        messages: Messages yielded so far.
        complete: The file ended with its footer (it was closed cleanly).
        error: Why reading stopped early (truncated or corrupt), else empty.
    """

    messages: int = 0
    complete: bool = False
    error: str = ""


def iter_recording(
    path: str | Path, *, topics: Iterable[str] | None = None, status: ReadStatus | None = None
) -> Iterator[RecordedMessage]:
    """Messages of an MCAP recording in file order, also from a crashed (truncated) file.

    Reads the data section linearly (no summary needed) and stops quietly at the
    first truncated or corrupt record; ``status`` tells whether that happened.

    Args:
        path: The ``.mcap`` file.
        topics: Only these topics (``None``: all).
        status: Filled in as messages are read.

    Raises:
        ValueError: The file is empty or not an MCAP file.
        OSError: It cannot be opened.
    """
    st = status if status is not None else ReadStatus()
    wanted = None if topics is None else set(topics)
    with open(path, "rb") as f:
        if os.fstat(f.fileno()).st_size == 0:
            raise ValueError(f"{path}: empty file (the recorder wrote nothing)")
        try:
            reader = NonSeekingReader(f, validate_crcs=True)
            messages = reader.iter_messages(topics=None, log_time_order=False)
            for _schema, channel, message in messages:
                if wanted is not None and channel.topic not in wanted:
                    continue
                try:
                    data = json.loads(message.data)
                except ValueError:
                    continue
                if not isinstance(data, dict):
                    continue
                st.messages += 1
                yield RecordedMessage(
                    topic=channel.topic,
                    log_time_ns=message.log_time,
                    sequence=message.sequence,
                    data=data,
                )
            st.complete = True
        except InvalidMagic:
            raise ValueError(f"{path}: not an MCAP file (bad magic bytes)") from None
        except Exception as exc:
            # Truncated by a crash or corrupt: keep what was read (like `mcap recover`).
            st.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


class Recorder:
    """Records snapshots and events to ``run-<UTC>.mcap`` from a writer thread.

    ``submit``, ``event`` and ``dump_alarm`` never block and never raise: the
    control loop may call them every tick. The recorder keeps a reference to
    each dict and encodes it later in its thread, so callers must not mutate a
    dict after handing it over. Snapshots need ``"t_s"`` (number) and ``"seq"``
    (integer); others are counted in :attr:`errors` and not written. Non-finite
    floats are written as ``null``; numpy values as numbers or lists.

    Args:
        directory: Where recordings and alarm dumps go (created if missing).
        flush_period_s: Write the chunk in progress at least this often [s]: the
            data a ``kill -9`` may lose.
        fsync_period_s: ``fsync`` the file at least this often [s]: the data a
            power cut may lose.
        dump_seconds: Snapshot history in an alarm dump [s of ``t_s``].
        queue_size: Snapshots (and, separately, events) that may wait for the
            writer; beyond that the oldest are dropped and counted.
        stop_timeout_s: How long :meth:`stop` waits for the writer thread [s].
        retry_period_s: After a write failure, how long to wait before starting a new
            run file (and between attempts while that fails) [s]. Meanwhile records
            stay queued (up to ``queue_size``).
        on_failure: Called (from the writer thread) with the error when the run file
            fails; for the console, an alarm.
        on_recovered: Called (from the writer thread) with the new run file once
            recording restarted after a failure; for the console, the alarm cleared.
        extras: More channels, attachments and metadata (see :class:`RecordingExtras`).
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        flush_period_s: float = 1.0,
        fsync_period_s: float = 5.0,
        dump_seconds: float = 10.0,
        queue_size: int = 2000,
        stop_timeout_s: float = 10.0,
        retry_period_s: float = 2.0,
        on_failure: Callable[[str], None] | None = None,
        on_recovered: Callable[[Path], None] | None = None,
        extras: RecordingExtras | None = None,
    ) -> None:
        for name, value in (
            ("flush_period_s", flush_period_s),
            ("fsync_period_s", fsync_period_s),
            ("dump_seconds", dump_seconds),
            ("stop_timeout_s", stop_timeout_s),
            ("retry_period_s", retry_period_s),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number of seconds (got {value!r})")
        if isinstance(queue_size, bool) or not isinstance(queue_size, int) or queue_size < 1:
            raise ValueError(f"queue_size must be a positive integer (got {queue_size!r})")
        self.directory = Path(directory)
        self.flush_period_s = float(flush_period_s)
        self.fsync_period_s = float(fsync_period_s)
        self.dump_seconds = float(dump_seconds)
        self.queue_size = queue_size
        self.stop_timeout_s = float(stop_timeout_s)
        self.retry_period_s = float(retry_period_s)
        self._on_failure = on_failure
        self._on_recovered = on_recovered
        self._extras = extras

        self._lock = threading.Lock()
        # Queued (submission number, UNIX time [ns], record); the numbers order dumps
        # against snapshots.
        self._states: deque[tuple[int, int, dict[str, Any]]] = deque()
        self._events: deque[tuple[int, int, dict[str, Any]]] = deque()
        self._dumps: deque[tuple[int, int, dict[str, Any]]] = deque()
        self._submitted = 0
        self._accepting = True
        self._dropped = 0  # by producers, under the lock
        self._lost = 0  # by the writer thread (run file unusable)
        self._written = 0
        self._errors = 0
        self._error = ""
        self._path: Path | None = None
        self._paths: list[Path] = []
        self._dump_paths: list[Path] = []
        # Writer-thread written, read by health(): the run file failed at this
        # monotonic time (None while recording) and how often recording restarted.
        self._failed_at: float | None = None
        self._failure = ""
        self._restarts = 0

        self._ready = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._start_error: BaseException | None = None

        # Writer-thread state (touched only by the writer thread once started).
        # (t_s, UNIX time [ns], sequence, /state data, the extras' (topic, data)).
        self._ring: deque[tuple[float, int, int, bytes, tuple[tuple[str, bytes], ...]]] = deque(
            maxlen=_RING_MAX
        )
        self._stream: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._retries = 0
        self._state_channel = 0
        self._events_channel = 0
        self._extra_channels: dict[str, int] = {}

    # -- properties ----------------------------------------------------------------------

    @property
    def path(self) -> Path | None:
        """The run file (``None`` before :meth:`start`)."""
        return self._path

    @property
    def paths(self) -> list[Path]:
        """Every run file of this recorder, oldest first (more than one after a restart)."""
        with self._lock:
            return list(self._paths)

    @property
    def failed(self) -> bool:
        """The run file failed and no new one is being written yet."""
        return self._failed_at is not None

    def health(self) -> dict[str, Any]:
        """For ``/api/health``: ``state`` (``recording``, ``failed``, ``stopped`` or
        ``not started``), the ``file`` being (or last) written, the last ``error`` of
        the run file, ``restarts``, and ``written``/``dropped`` counts."""
        if self._failed_at is not None and self.running:
            state = "failed"
        elif self.running:
            state = "recording"
        elif self._thread is None:
            state = "not started"
        else:
            state = "stopped"
        path = self._path
        return {
            "state": state,
            "file": None if path is None else str(path),
            "error": self._failure,
            "failed_for_s": None
            if self._failed_at is None
            else round(time.monotonic() - self._failed_at, 1),
            "restarts": self._restarts,
            "written": self.written,
            "dropped": self.dropped,
        }

    @property
    def written(self) -> int:
        """Messages written to the run file (snapshots and events)."""
        return self._written

    @property
    def dropped(self) -> int:
        """Snapshots and events lost: to a full queue, submitted after :meth:`stop`, or
        not written because the run file failed (see :attr:`error`)."""
        return self._dropped + self._lost

    @property
    def errors(self) -> int:
        """Records that could not be encoded, or snapshots without ``t_s``/``seq``."""
        return self._errors

    @property
    def error(self) -> str:
        """The last write failure (e.g. disk full), empty if none."""
        return self._error

    @property
    def dumps(self) -> list[Path]:
        """Alarm dumps written so far."""
        with self._lock:
            return list(self._dump_paths)

    @property
    def running(self) -> bool:
        """The writer thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    # -- lifecycle -----------------------------------------------------------------------

    def start(self, *, timeout_s: float = 5.0) -> Path:
        """Create the run file and start the writer thread.

        Returns:
            The run file's path.

        Raises:
            RuntimeError: Already started, or the writer did not come up in time.
            OSError: The file could not be created.
        """
        if self._thread is not None or self._stop.is_set():
            raise RuntimeError("recorder already started or stopped (one run file per Recorder)")
        self._thread = threading.Thread(target=self._run, name="roboship-recorder", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self._stop.set()
            raise RuntimeError(f"recorder writer did not start within {timeout_s} s")
        if self._start_error is not None:
            self._thread.join(timeout_s)
            raise self._start_error
        assert self._path is not None
        return self._path

    def stop(self) -> None:
        """Stop accepting, write what is queued, finish the file (summary and footer),
        fsync it and join the writer thread. Idempotent."""
        with self._lock:
            self._accepting = False
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(self.stop_timeout_s)
            if thread.is_alive():
                log.error("recorder writer did not stop within %.1f s", self.stop_timeout_s)

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- producer side (non-blocking) ----------------------------------------------------

    def submit(self, snapshot: dict[str, Any]) -> None:
        """Queue a state snapshot. Never blocks, never raises."""
        self._enqueue(STATE_TOPIC, snapshot)

    def event(self, record: dict[str, Any]) -> None:
        """Queue an alarm or stage event for ``/events``. Never blocks, never raises."""
        self._enqueue(EVENTS_TOPIC, record)

    def _enqueue(self, topic: str, item: dict[str, Any]) -> None:
        try:
            t_ns = time.time_ns()
            with self._lock:
                # The queue is looked up under the lock: the writer swaps in a fresh one
                # under it and then iterates the old one, which nobody may append to.
                queue = self._states if topic == STATE_TOPIC else self._events
                if not self._accepting:
                    self._dropped += 1
                    return
                if len(queue) >= self.queue_size:
                    queue.popleft()
                    self._dropped += 1
                self._submitted += 1
                queue.append((self._submitted, t_ns, item))
        except Exception:  # never into the control loop
            self._dropped += 1

    def dump_alarm(self, alarm: dict[str, Any]) -> None:
        """Ask for ``alarm-<id>-<UTC>.mcap`` with the last ``dump_seconds`` of snapshots
        and ``alarm`` (its ``"id"`` names the file). Never blocks, never raises; the
        file appears (atomically renamed) once written, see :attr:`dumps`."""
        try:
            t_ns = time.time_ns()
            with self._lock:
                if not self._accepting:
                    return
                if len(self._dumps) >= _DUMPS_MAX:
                    self._dumps.popleft()
                self._submitted += 1
                self._dumps.append((self._submitted, t_ns, alarm))
        except Exception:
            pass

    # -- writer thread -------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._open()
        except BaseException as exc:
            self._start_error = exc
            self._ready.set()
            return
        self._ready.set()
        last_flush = last_fsync = time.monotonic()
        unflushed = unsynced = False
        poll_s = min(_POLL_S, self.flush_period_s / 4)
        try:
            while not self._stop.wait(poll_s):
                try:
                    if self._writer is None:
                        # Failed: keep the records queued until a new file is open.
                        self._restart_if_due()
                        continue
                    if self._drain():
                        unflushed = unsynced = True
                    now = time.monotonic()
                    if unflushed and now - last_flush >= self.flush_period_s:
                        self._flush()
                        unflushed, last_flush = False, now
                    if unsynced and now - last_fsync >= self.fsync_period_s:
                        if unflushed:
                            self._flush()
                            unflushed, last_flush = False, now
                        self._fsync()
                        unsynced, last_fsync = False, now
                except Exception as exc:  # whatever it was, the run file goes on elsewhere
                    self._fail(exc)
        except BaseException as exc:  # keep the file readable whatever happened
            self._fail(exc)
        finally:
            self._close()

    def _restart_if_due(self) -> None:
        """After a failure, start a new run file every ``retry_period_s`` until one opens."""
        failed_at = self._failed_at
        if failed_at is None:  # a failure before any report (cannot happen); retry now
            failed_at = self._failed_at = time.monotonic()
        if time.monotonic() - failed_at < self.retry_period_s * (1 + self._retries):
            return
        old = self._stream
        self._stream = None
        if old is not None:
            with contextlib.suppress(Exception):
                old.close()  # unfinished: iter_recording and repair_recording read it
        try:
            self._open()
        except Exception as exc:
            self._retries = min(self._retries + 1, 14)  # at most every 30 s with 2 s
            self._failure = f"{type(exc).__name__}: {exc}"
            self._error = f"restarting the recording failed: {self._failure}"
            log.error("recorder: %s", self._error)
            return
        self._restarts += 1
        self._retries = 0
        self._failed_at = None
        log.warning("recorder: recording again, to %s", self._path)
        if self._on_recovered is not None and self._path is not None:
            try:
                self._on_recovered(self._path)
            except Exception:
                log.exception("recorder: on_recovered callback failed")

    def _drain(self) -> bool:
        """Write everything queued; True if anything went to the run file."""
        with self._lock:
            states, self._states = self._states, deque()
            events, self._events = self._events, deque()
            dumps, self._dumps = self._dumps, deque()
        for n, t_ns, snapshot in states:
            while dumps and dumps[0][0] < n:  # a dump sees exactly the snapshots before it
                _, dump_ns, alarm = dumps.popleft()
                self._write_dump(dump_ns, alarm)
            self._write_snapshot(t_ns, snapshot)
        for _, dump_ns, alarm in dumps:
            self._write_dump(dump_ns, alarm)
        for _, t_ns, record in events:
            self._write_event(t_ns, record)
        return bool(states or events)

    def _write_snapshot(self, t_ns: int, snapshot: dict[str, Any]) -> None:
        if not isinstance(snapshot, dict):
            self._errors += 1
            return
        t_s, seq = snapshot.get("t_s"), snapshot.get("seq")
        if (
            isinstance(t_s, bool)
            or not isinstance(t_s, int | float)
            or not math.isfinite(t_s)
            or isinstance(seq, bool)
            or not isinstance(seq, int)
        ):
            self._errors += 1
            return
        data = self._encode(snapshot)
        if data is None:
            return
        extra = self._derived(snapshot, t_ns)
        t = float(t_s)
        if self._ring and t < self._ring[-1][0]:
            self._ring.clear()  # time base restarted: history no longer comparable
        self._ring.append((t, t_ns, seq & 0xFFFFFFFF, data, extra))
        while self._ring and self._ring[0][0] < t - self.dump_seconds:
            self._ring.popleft()
        self._add(self._state_channel, t_ns, data, seq & 0xFFFFFFFF)
        for topic, extra_data in extra:
            channel = self._extra_channels.get(topic)
            if channel is not None:
                self._add(channel, t_ns, extra_data, seq & 0xFFFFFFFF)

    def _derived(self, snapshot: dict[str, Any], t_ns: int) -> tuple[tuple[str, bytes], ...]:
        """The extras' messages of one snapshot, encoded (none if they fail)."""
        if self._extras is None:
            return ()
        try:
            messages = self._extras.per_snapshot(snapshot, t_ns)
        except Exception:
            self._errors += 1
            return ()
        out = []
        for topic, message in messages:
            encoded = self._encode(message)
            if encoded is not None:
                out.append((topic, encoded))
        return tuple(out)

    def _write_event(self, t_ns: int, record: dict[str, Any]) -> None:
        if not isinstance(record, dict):
            self._errors += 1
            return
        data = self._encode(record)
        if data is not None:
            self._add(self._events_channel, t_ns, data, 0)

    def _add(self, channel: int, t_ns: int, data: bytes, seq: int) -> None:
        if self._writer is None:  # the run file failed earlier: count and go on
            self._lost += 1
            return
        try:
            self._writer.add_message(
                channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq
            )
        except Exception as exc:
            self._fail(exc, salvage=True)
            self._lost += 1
            return
        self._written += 1

    def _encode(self, record: dict[str, Any]) -> bytes | None:
        try:
            return _dumps(record)
        except (TypeError, ValueError, RecursionError):
            self._errors += 1
            return None

    def _write_dump(self, t_ns: int, alarm: dict[str, Any]) -> None:
        alarm_data = self._encode(alarm) if isinstance(alarm, dict) else None
        if alarm_data is None:
            alarm_data = _dumps({"alarm": repr(alarm)})
        raw_id = alarm.get("id", "unknown") if isinstance(alarm, dict) else "unknown"
        alarm_id = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(raw_id))[:64] or "unknown"
        stem = f"alarm-{alarm_id}-{_utc_stamp(t_ns)}"
        part: Path | None = None
        try:
            part, f = _create_unique(self.directory, stem, ".mcap", part=True)
            with f:
                w = _new_writer(f)
                state_ch, alarm_ch = _register(
                    w, (STATE_TOPIC, STATE_SCHEMA), (ALARM_TOPIC, EVENT_SCHEMA)
                )
                first_ns = self._ring[0][1] if self._ring else t_ns
                extra_ch = self._write_extras(w, first_ns)
                for _t, log_ns, seq, data, extra in self._ring:
                    w.add_message(
                        state_ch, log_time=log_ns, data=data, publish_time=log_ns, sequence=seq
                    )
                    for topic, extra_data in extra:
                        if topic in extra_ch:
                            w.add_message(
                                extra_ch[topic],
                                log_time=log_ns,
                                data=extra_data,
                                publish_time=log_ns,
                                sequence=seq,
                            )
                w.add_message(alarm_ch, log_time=t_ns, data=alarm_data, publish_time=t_ns)
                w.finish()
                f.flush()
                os.fsync(f.fileno())
            target = part.with_name(part.name.removesuffix(".part"))
            os.replace(part, target)
            _fsync_dir(self.directory)
            with self._lock:
                self._dump_paths.append(target)
        except Exception as exc:
            log.error("alarm dump %s failed: %s", stem, exc)
            self._error = f"alarm dump failed: {exc}"
            if part is not None:
                with contextlib.suppress(OSError):
                    part.unlink()

    def _open(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        path, f = _create_unique(self.directory, f"run-{_utc_stamp(time.time_ns())}", ".mcap")
        try:
            _lock(f)  # repair_recording refuses a file a live recorder holds
            writer = _new_writer(f)
            self._state_channel, self._events_channel = _register(
                writer, (STATE_TOPIC, STATE_SCHEMA), (EVENTS_TOPIC, EVENT_SCHEMA)
            )
            self._extra_channels = self._write_extras(writer, time.time_ns())
            writer.flush()  # header, schemas and channels on disk at once
            os.fsync(f.fileno())
            _fsync_dir(self.directory)
        except BaseException:
            f.close()
            with contextlib.suppress(OSError):
                path.unlink()  # a file without even its header is of no use
            raise
        self._stream, self._writer, self._path = f, writer, path
        with self._lock:
            self._paths.append(path)

    def _write_extras(self, writer: Writer, t_ns: int) -> dict[str, int]:
        """The extras' channels, attachments, metadata and opening messages in a new file;
        returns the channel id of each extra topic. Extras that fail are left out (and
        counted): the file itself must still open."""
        extras = self._extras
        if extras is None:
            return {}
        try:
            ids = dict(zip(
                (topic for topic, _ in extras.channels()),
                _register(writer, *extras.channels()),
                strict=True,
            ))  # fmt: skip
            for name, media_type, data in extras.attachments():
                writer.add_attachment(
                    create_time=t_ns, log_time=t_ns, name=name, media_type=media_type, data=data
                )
            for name, record in extras.metadata().items():
                writer.add_metadata(name, dict(record))
            for topic, message in extras.opening(t_ns):
                encoded = self._encode(message)
                if encoded is not None and topic in ids:
                    writer.add_message(ids[topic], log_time=t_ns, data=encoded, publish_time=t_ns)
        except Exception:
            log.exception("recorder: the recording's extras failed (written without them)")
            self._errors += 1
            return {}
        return ids

    def _flush(self) -> None:
        if self._writer is None:
            return
        try:
            self._writer.flush()
        except Exception as exc:
            self._fail(exc)

    def _fsync(self) -> None:
        if self._stream is None or self._writer is None:
            return
        try:
            os.fsync(self._stream.fileno())
        except Exception as exc:
            self._fail(exc)

    def _fail(self, exc: BaseException, *, salvage: bool = False) -> None:
        """The run file is unusable (disk full, I/O error): stop writing to it.

        With ``salvage`` (the failure was not in a flush), first try to write the
        chunk in progress, so the data before the failure stays readable.
        """
        log.error("recorder: writing %s failed: %s", self._path, exc)
        self._error = self._failure = f"{type(exc).__name__}: {exc}"
        if salvage and self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.flush()
        was_writing = self._writer is not None
        self._writer = None
        if not was_writing:
            return
        self._failed_at = time.monotonic()
        if self._on_failure is not None:
            try:
                self._on_failure(self._failure)
            except Exception:
                log.exception("recorder: on_failure callback failed")

    def _close(self) -> None:
        try:
            with self._lock:
                self._accepting = False
            self._drain()
            if self._writer is not None and self._stream is not None:
                self._writer.finish()
                self._stream.flush()
                os.fsync(self._stream.fileno())
        except Exception as exc:
            self._fail(exc)
        finally:
            if self._stream is not None:
                with contextlib.suppress(OSError):
                    self._stream.close()
            self._writer = None


class RecordingBusyError(ValueError):
    """The recording is still being written by a running recorder (it holds its lock)."""


@dataclass(frozen=True, kw_only=True)
class RepairResult:
    """What :func:`repair_recording` did.

    Attributes:
        source: The file read.
        output: The file written (``source`` itself when repaired in place), or ``None``
            when nothing was written (the source was complete and no output was asked).
        messages: Messages copied (all that a linear read recovers).
        per_topic: Messages copied per topic.
        was_complete: The source already ended with its footer (it was closed cleanly).
        error: Why reading the source stopped early (its truncated tail), else empty.
        first_log_time_ns: Log time of the earliest message (UNIX time) [ns], 0 if none.
        last_log_time_ns: Log time of the latest message [ns], 0 if none.
    """

    source: Path
    output: Path | None
    messages: int
    per_topic: dict[str, int]
    was_complete: bool
    error: str
    first_log_time_ns: int = 0
    last_log_time_ns: int = 0

    @property
    def duration_s(self) -> float:
        """Span of the recovered messages' log times [s]."""
        return max(self.last_log_time_ns - self.first_log_time_ns, 0) / 1e9


def repair_recording(
    path: str | Path, output: str | Path | None = None, *, force: bool = False
) -> RepairResult:
    """Rewrite a recording left unfinished (``kill -9``, power cut) with a summary and index.

    Reads the data section linearly (as :func:`iter_recording`), keeps every schema,
    channel, message (log and publish times, sequence), metadata and attachment up
    to the truncated or corrupt tail, and writes them with mcap's own writer, which
    adds the summary, the chunk and message indexes and the footer, so that
    ``mcap.reader.make_reader(f).iter_messages()`` and other tools open the result.
    The new file is written next to its destination as ``*.part``, fsynced and
    renamed over it: an interrupted repair leaves the source as it was.

    Args:
        path: The recording.
        output: Where to write; ``None``: replace ``path`` (only if it needs repair).
        force: Repair even a file whose recorder seems alive (it holds its lock).

    Returns:
        What was recovered and written.

    Raises:
        ValueError: The file is empty or not MCAP.
        RecordingBusyError: A running recorder is still writing it (replacing it would
            lose everything it writes from now on).
        OSError: It cannot be read, or the output cannot be written.
    """
    src = Path(path)
    dst = src if output is None else Path(output)
    dst.parent.mkdir(parents=True, exist_ok=True)
    part = dst.with_name(dst.name + ".repair.part")
    copy = _Copy()
    try:
        with open(src, "rb") as f:
            if os.fstat(f.fileno()).st_size == 0:
                raise ValueError(f"{src}: empty file (the recorder wrote nothing)")
            if not force and _locked_by_someone(f):
                raise RecordingBusyError(
                    f"{src}: a running console is still recording to it; stop it first "
                    "(or pass --force to copy what is on disk now)"
                )
            with open(part, "wb") as out:
                copy.run(f, src, out)
                out.flush()
                os.fsync(out.fileno())
        if copy.was_complete and output is None:
            part.unlink()  # nothing to repair
        else:
            os.replace(part, dst)
            _fsync_dir(dst.parent)
    except BaseException:
        with contextlib.suppress(OSError):
            part.unlink()
        raise
    return RepairResult(
        source=src,
        output=None if copy.was_complete and output is None else dst,
        messages=copy.messages,
        per_topic=dict(copy.per_topic),
        was_complete=copy.was_complete,
        error=copy.error,
        first_log_time_ns=copy.first_ns,
        last_log_time_ns=copy.last_ns,
    )


class _Copy:
    """Streams the readable records of one MCAP file into a new writer (one pass: a
    long shift does not have to fit in memory)."""

    def __init__(self) -> None:
        self.messages = 0
        self.per_topic: dict[str, int] = {}
        self.was_complete = False
        self.error = ""
        self.first_ns = 0
        self.last_ns = 0

    def run(self, f: IO[bytes], src: Path, out: IO[bytes]) -> None:
        writer: Writer | None = None
        schema_ids: dict[int, int] = {0: 0}
        channel_ids: dict[int, int] = {}
        topics: dict[int, str] = {}

        def started() -> Writer:
            nonlocal writer
            if writer is None:  # a file cut before its header still gets one
                writer = Writer(out, compression=CompressionType.ZSTD)
                writer.start(profile="", library="roboship (repaired)")
            return writer

        try:
            for r in StreamReader(f, validate_crcs=True).records:
                if isinstance(r, Header) and writer is None:
                    writer = Writer(out, compression=CompressionType.ZSTD)
                    writer.start(profile=r.profile, library=r.library or "roboship")
                elif isinstance(r, Schema) and r.id not in schema_ids:
                    schema_ids[r.id] = started().register_schema(
                        name=r.name, encoding=r.encoding, data=r.data
                    )
                elif isinstance(r, Channel) and r.id not in channel_ids:
                    channel_ids[r.id] = started().register_channel(
                        topic=r.topic,
                        message_encoding=r.message_encoding,
                        schema_id=schema_ids.get(r.schema_id, 0),
                        metadata=dict(r.metadata),
                    )
                    topics[r.id] = r.topic
                elif isinstance(r, Message) and r.channel_id in channel_ids:
                    started().add_message(
                        channel_ids[r.channel_id],
                        log_time=r.log_time,
                        data=r.data,
                        publish_time=r.publish_time,
                        sequence=r.sequence,
                    )
                    topic = topics[r.channel_id]
                    self.per_topic[topic] = self.per_topic.get(topic, 0) + 1
                    self.first_ns = (
                        r.log_time if self.messages == 0 else min(self.first_ns, r.log_time)
                    )
                    self.last_ns = max(self.last_ns, r.log_time)
                    self.messages += 1
                elif isinstance(r, Metadata):
                    started().add_metadata(r.name, dict(r.metadata))
                elif isinstance(r, Attachment):
                    started().add_attachment(
                        create_time=r.create_time,
                        log_time=r.log_time,
                        name=r.name,
                        media_type=r.media_type,
                        data=r.data,
                    )
            self.was_complete = True
        except InvalidMagic:
            raise ValueError(f"{src}: not an MCAP file (bad magic bytes)") from None
        except Exception as exc:  # the truncated tail of a crash: keep what came before
            self.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        started().finish()


def _lock(f: IO[bytes]) -> None:
    """Hold an advisory lock on a run file while it is being written (released by the
    kernel when the process dies, kill -9 included)."""
    if fcntl is None:
        return
    with contextlib.suppress(OSError):
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)


def _locked_by_someone(f: IO[bytes]) -> bool:
    if fcntl is None:
        return False
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    fcntl.flock(f.fileno(), fcntl.LOCK_UN)
    return False


def _new_writer(f: IO[bytes]) -> Writer:
    writer = Writer(f, compression=CompressionType.ZSTD)
    writer.start(profile="", library="roboship")
    return writer


def _register(writer: Writer, *channels: tuple[str, dict[str, Any]]) -> tuple[int, ...]:
    ids = []
    for topic, schema in channels:
        schema_id = writer.register_schema(
            name=str(schema["title"]), encoding="jsonschema", data=json.dumps(schema).encode()
        )
        ids.append(
            writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)
        )
    return tuple(ids)


def _create_unique(
    directory: Path, stem: str, suffix: str, *, part: bool = False
) -> tuple[Path, IO[bytes]]:
    """Create ``directory/stem+suffix`` exclusively (``-2``, ``-3``… if it exists).

    With ``part``, create ``<that name>.part`` instead, for an atomic rename once
    complete; the final name is also checked to be free.
    """
    for n in range(1, 1000):
        path = directory / (f"{stem}{suffix}" if n == 1 else f"{stem}-{n}{suffix}")
        if part:
            if path.exists():
                continue
            path = path.with_name(path.name + ".part")
        try:
            return path, open(path, "xb")  # closed by the caller
        except FileExistsError:
            continue
    raise FileExistsError(f"{directory / stem}{suffix}: too many files with this name")


def _fsync_dir(directory: Path) -> None:
    """Make a new directory entry durable (POSIX; a no-op where unsupported)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _utc_stamp(t_ns: int) -> str:
    t = datetime.fromtimestamp(t_ns / 1e9, UTC)
    return f"{t:%Y%m%dT%H%M%S}.{t.microsecond // 1000:03d}Z"


def _json_default(value: Any) -> Any:
    tolist = getattr(value, "tolist", None)  # numpy arrays and scalars
    if callable(tolist):
        return tolist()
    if isinstance(value, set | frozenset | tuple):
        return list(value)
    if hasattr(value, "value") and isinstance(value.value, str | int | float):  # enums
        return value.value
    raise TypeError(f"{type(value).__name__} is not JSON-able")


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    tolist = getattr(value, "tolist", None)
    if callable(tolist):
        return _finite(tolist())
    return value


def _dumps(record: dict[str, Any]) -> bytes:
    try:
        text = json.dumps(record, separators=(",", ":"), allow_nan=False, default=_json_default)
    except ValueError:  # NaN or infinity somewhere: write them as null
        text = json.dumps(
            _finite(record), separators=(",", ":"), allow_nan=False, default=_json_default
        )
    return text.encode()
