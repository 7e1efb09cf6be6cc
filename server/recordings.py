"""The recordings directory as the operator sees it: what is there, how long, which are
alarm dumps, and the report's figures of one (``/api/recordings``).

A closed file's duration comes from its MCAP summary (cheap); a crashed one (no summary)
is read linearly once and remembered by size and modification time; the file being
written now is not read at all (its start from its name, its end from its mtime).
"""

from __future__ import annotations

import json
import re
import threading
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from server.recorder import ALARM_TOPIC, ReadStatus, iter_recording

#: A recording's name: what the recorder writes (``run-<UTC>.mcap``,
#: ``alarm-<id>-<UTC>.mcap``, ``-2``... when taken). Anything else is refused.
NAME_RE = re.compile(r"^(run|alarm)-[A-Za-z0-9_.-]{1,120}\.mcap$")
_STAMP_RE = re.compile(r"(\d{8}T\d{6})\.(\d{3})Z")


class RecordingNotFoundError(LookupError):
    """No recording of that name (or the name is not one the recorder writes)."""


@dataclass(frozen=True, kw_only=True)
class RecordingInfo:
    """One recording.

    Attributes:
        name: File name (``run-...mcap`` or ``alarm-...mcap``).
        kind: ``run`` or ``alarm`` (an alarm dump: the seconds before a critical alarm).
        size_bytes: File size [bytes].
        start_unix_s: First message's log time (UNIX) [s], None if unknown.
        duration_s: Span of the messages [s], None if unknown.
        messages: Messages in the file, None if not counted (the live file).
        complete: Closed cleanly (summary and footer); False for a crashed or live file.
        live: The console is writing it now.
        alarm_id: The alarm of a dump, else None.
        alarm_message: What the alarm said (dumps only).
    """

    name: str
    kind: str
    size_bytes: int
    start_unix_s: float | None
    duration_s: float | None
    messages: int | None
    complete: bool
    live: bool
    alarm_id: str | None = None
    alarm_message: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class RecordingIndex:
    """Lists the recordings of a directory and makes their figures (thread-safe: the
    routes run on FastAPI's thread pool).

    Args:
        directory: Where the recorder writes.
        reports_dir: Where figures go (one folder per recording).
    """

    def __init__(self, directory: Path, reports_dir: Path) -> None:
        self.directory = Path(directory)
        self.reports_dir = Path(reports_dir)
        self._lock = threading.Lock()
        self._cache: dict[str, tuple[tuple[int, int], RecordingInfo]] = {}
        self._report_lock = threading.Lock()

    def path(self, name: str) -> Path:
        """The file of a recording.

        Raises:
            RecordingNotFoundError: Not a recording name, or no such file.
        """
        if not isinstance(name, str) or not NAME_RE.match(name) or ".." in name:
            raise RecordingNotFoundError(
                f"{name!r} is not a recording name (run-<UTC>.mcap or alarm-<id>-<UTC>.mcap; "
                "GET /api/recordings lists them)"
            )
        path = self.directory / name
        if not path.is_file():
            raise RecordingNotFoundError(f"no recording {name!r} (GET /api/recordings lists them)")
        return path

    def list(self, live: Path | None = None) -> list[RecordingInfo]:
        """Every recording, newest first."""
        if not self.directory.is_dir():
            return []
        out = []
        for path in self.directory.iterdir():
            if not NAME_RE.match(path.name) or not path.is_file():
                continue
            try:
                out.append(self.info(path, live=live is not None and path == live))
            except OSError:
                continue  # deleted meanwhile
        out.sort(key=lambda r: (r.start_unix_s or 0.0, r.name), reverse=True)
        return out

    def info(self, path: Path, *, live: bool = False) -> RecordingInfo:
        st = path.stat()
        kind = "alarm" if path.name.startswith("alarm-") else "run"
        if live:
            start = _stamp_of(path.name)
            return RecordingInfo(
                name=path.name,
                kind=kind,
                size_bytes=st.st_size,
                start_unix_s=start,
                duration_s=None if start is None else max(st.st_mtime - start, 0.0),
                messages=None,
                complete=False,
                live=True,
            )
        key = (st.st_size, st.st_mtime_ns)
        with self._lock:
            cached = self._cache.get(path.name)
        if cached is not None and cached[0] == key:
            return cached[1]
        info = self._read(path, kind, st.st_size)
        with self._lock:
            self._cache[path.name] = (key, info)
        return info

    def _read(self, path: Path, kind: str, size: int) -> RecordingInfo:
        first = last = None
        messages = 0
        complete = False
        alarm: dict[str, Any] | None = None
        try:
            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
            if summary is not None and summary.statistics is not None:
                stats = summary.statistics
                messages = stats.message_count
                if messages:
                    first, last = stats.message_start_time, stats.message_end_time
                complete = True
        except Exception:
            summary = None
        if not complete or kind == "alarm":
            status = ReadStatus()
            n = 0
            try:
                for m in iter_recording(path, status=status):
                    n += 1
                    first = m.log_time_ns if first is None else min(first, m.log_time_ns)
                    last = m.log_time_ns if last is None else max(last, m.log_time_ns)
                    if m.topic == ALARM_TOPIC:
                        alarm = m.data
            except ValueError:
                pass  # empty or not MCAP: listed with what is known
            if not complete:
                messages = n
        alarm_id = _alarm_id(path.name) if kind == "alarm" else None
        return RecordingInfo(
            name=path.name,
            kind=kind,
            size_bytes=size,
            start_unix_s=None if first is None else first / 1e9,
            duration_s=None if first is None or last is None else (last - first) / 1e9,
            messages=messages,
            complete=complete,
            live=False,
            alarm_id=str(alarm.get("id")) if alarm and alarm.get("id") else alarm_id,
            alarm_message=str(alarm.get("message")) if alarm and alarm.get("message") else None,
        )

    def report(self, name: str) -> dict[str, Any]:
        """The report's figures of a recording (``roboship report FILE``), written once
        into ``reports_dir/<name>/`` and kept while the file does not change.

        Returns:
            ``figures`` (file names), ``notes``, ``snapshots``, ``complete``.

        Raises:
            RecordingNotFoundError: No such recording.
            ValueError: It holds no usable ``/state`` snapshot.
        """
        from server.report import build_report

        path = self.path(name)
        out = self.reports_dir / name.removesuffix(".mcap")
        st = path.stat()
        key = f"{st.st_size}:{st.st_mtime_ns}"
        index = out / "index.json"
        with self._report_lock:  # matplotlib is CPU: one report at a time
            try:
                done = json.loads(index.read_text())
                if done.get("key") == key:
                    return dict(done["result"])
            except (OSError, ValueError, KeyError, TypeError):
                pass
            for old in out.glob("*.png") if out.is_dir() else ():
                old.unlink(missing_ok=True)
            result = build_report(path, out)
            answer = {
                "figures": [p.name for p in result.figures],
                "notes": list(result.notes),
                "snapshots": result.snapshots,
                "complete": result.complete,
            }
            index.write_text(json.dumps({"key": key, "result": answer}))
            return answer

    def figure(self, name: str, figure: str) -> Path:
        """A figure made by :meth:`report`.

        Raises:
            RecordingNotFoundError: No such recording or figure (make the report first).
        """
        self.path(name)
        if not re.fullmatch(r"[0-9]{2}-[a-z0-9-]{1,60}\.png", figure):
            raise RecordingNotFoundError(f"{figure!r} is not a figure name (NN-name.png)")
        p = self.reports_dir / name.removesuffix(".mcap") / figure
        if not p.is_file():
            raise RecordingNotFoundError(
                f"no figure {figure!r} of {name!r}: POST /api/recordings/{name}/report first"
            )
        return p


def _stamp_of(name: str) -> float | None:
    m = _STAMP_RE.search(name)
    if m is None:
        return None
    t = datetime.strptime(m.group(1), "%Y%m%dT%H%M%S").replace(tzinfo=UTC)
    return t.timestamp() + int(m.group(2)) / 1000.0


def _alarm_id(name: str) -> str | None:
    m = re.match(r"^alarm-(.+)-\d{8}T\d{6}\.\d{3}Z(?:-\d+)?\.mcap$", name)
    return m.group(1) if m else None
