"""Progress of long command-line work (``campaign``, ``calibrate``, ``report``, a
mission): one helper for all of them.

On a terminal it is a rich progress bar (done/total, failures, elapsed, ETA); otherwise
(a pipe, a log file, CI) plain lines, at most one every ``interval_s`` and always the
last. Always on **stderr**: stdout carries the command's result (``--json``: one JSON
object and nothing else).

    with Progress("campaign", total=len(tasks)) as progress:
        for result in results:
            progress.advance(failed=result.failed)

``total=None`` is work of unknown length (stages only): :meth:`Progress.stage` names
what is being done now.
"""

from __future__ import annotations

import math
import os
import sys
import time
from types import TracebackType
from typing import TextIO

#: ``ROBOSHIP_PROGRESS=0`` turns progress off (bar and lines); ``plain`` forces lines.
PROGRESS_ENV = "ROBOSHIP_PROGRESS"


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = max(0.0, seconds)
    if seconds < 60.0:
        return f"{seconds:.0f} s"
    minutes, s = divmod(round(seconds), 60)
    if minutes < 60:
        return f"{minutes} min {s:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


class Progress:
    """Done/total, failures and ETA of one piece of work, on stderr.

    Args:
        label: What is in progress (``campaign``, ``calibrate``), the lines' prefix.
        total: Number of steps; ``None``: unknown (stages only).
        stream: Where to write (default: ``sys.stderr``).
        interval_s: Smallest time between two plain lines [s] (the first and the last
            line are always written).
        enabled: ``False``: nothing at all is written.
        done: Steps already done before this run (``campaign --resume``): counted in
            done/total, not in the rate the ETA is computed from.
    """

    def __init__(
        self,
        label: str,
        total: int | None = None,
        *,
        stream: TextIO | None = None,
        interval_s: float = 2.0,
        enabled: bool = True,
        done: int = 0,
    ) -> None:
        setting = os.environ.get(PROGRESS_ENV, "").strip().lower()
        self.label = label
        self.total = total
        self.done = done
        self.failed = 0
        self._start_done = done
        self._stream = stream if stream is not None else sys.stderr
        self._interval_s = interval_s
        self._enabled = enabled and setting not in ("0", "off", "no", "false")
        isatty = getattr(self._stream, "isatty", None)
        self._rich = self._enabled and setting != "plain" and callable(isatty) and bool(isatty())
        self._stage = ""
        self._t0 = time.monotonic()
        self._last_line = -math.inf
        self._bar: object | None = None
        self._task: object | None = None

    # -- figures ----------------------------------------------------------------------

    def eta_s(self) -> float:
        """Estimated time to the end [s] (``nan`` when unknown)."""
        if self.total is None:
            return math.nan
        ran = self.done - self._start_done
        elapsed = time.monotonic() - self._t0
        if ran <= 0 or elapsed <= 0.0:
            return math.nan
        return (self.total - self.done) * elapsed / ran

    def line(self) -> str:
        """The plain line for the state now."""
        elapsed = _duration(time.monotonic() - self._t0)
        stage = f" {self._stage}:" if self._stage else ""
        if self.total is None:
            return f"{self.label}:{stage} {elapsed} elapsed"
        left = self.total - self.done
        eta = "" if left <= 0 else f", ETA {_duration(self.eta_s())}"
        return (
            f"{self.label}:{stage} {self.done}/{self.total} done, {self.failed} failed, "
            f"{elapsed} elapsed{eta}"
        )

    # -- updates ----------------------------------------------------------------------

    def advance(self, n: int = 1, *, failed: int = 0, stage: str | None = None) -> None:
        """``n`` more steps done, ``failed`` of them failed (``stage``: what was done)."""
        if stage is not None:
            self._stage = stage
        self.done += n
        self.failed += failed
        self._show(final=self.total is not None and self.done >= self.total)

    def stage(self, text: str) -> None:
        """Name the stage in progress (shown beside the bar, or as a line of its own)."""
        self._stage = text
        self._show(final=False, force=True)

    def _show(self, *, final: bool, force: bool = False) -> None:
        if not self._enabled:
            return
        if self._rich:
            self._update_bar()
            return
        now = time.monotonic()
        if force or final or now - self._last_line >= self._interval_s:
            self._last_line = now
            print(self.line(), file=self._stream, flush=True)

    # -- the bar ----------------------------------------------------------------------

    def _update_bar(self) -> None:
        from rich.progress import Progress as RichProgress

        bar = self._bar
        if not isinstance(bar, RichProgress) or self._task is None:
            return
        description = f"{self.label}" + (f" [dim]{self._stage}[/]" if self._stage else "")
        bar.update(
            self._task,  # type: ignore[arg-type]
            completed=self.done,
            description=description,
            failed=self.failed,
        )

    def __enter__(self) -> Progress:
        self._t0 = time.monotonic()
        if self._rich:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                ProgressColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            columns: list[ProgressColumn] = [TextColumn("{task.description}")]
            if self.total is not None:
                columns += [
                    BarColumn(),
                    MofNCompleteColumn(),
                    TextColumn("{task.fields[failed]} failed"),
                    TimeElapsedColumn(),
                    TextColumn("ETA"),
                    TimeRemainingColumn(),
                ]
            else:
                columns += [TimeElapsedColumn()]
            bar = RichProgress(*columns, console=Console(file=self._stream), transient=False)
            bar.start()
            self._bar = bar
            self._task = bar.add_task(
                self.label, total=self.total, completed=self.done, failed=self.failed
            )
        elif self.total is not None:  # stages-only work: its first stage is the first line
            self._show(final=False, force=True)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._bar is not None:
            from rich.progress import Progress as RichProgress

            assert isinstance(self._bar, RichProgress)
            self._update_bar()
            self._bar.stop()
            self._bar = None
        elif self._enabled and exc_type is None and self.total is None:
            self._stage = "done"
            print(self.line(), file=self._stream, flush=True)
