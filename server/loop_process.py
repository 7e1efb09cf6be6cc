"""The control loop in a process of its own (``roboship serve``; issue 22).

In one process, every other thread of the console (uvicorn's event loop, the 3D view,
the recorder) can hold the GIL while a tick is due: on the 2-core VM of the README the
tick's period jitter p99 stayed at 0.3-0.5 ms whatever was left out of the process
(docs/server.md, "Timing"). Here the :class:`~server.loop.ControlLoop` runs, unchanged,
in a spawned child whose only busy thread is the loop thread; the console's process
keeps a :class:`LoopProcess`, which offers the routes what a ``ControlLoop`` offers them
(:class:`~server.loop.LoopHandle`).

The design card still holds: the child's loop thread is the one owner of the arm (it
opens, reads, commands and closes the backend); commands go in, immutable snapshots come
out. What crosses the boundary, each way over one pipe of length-prefixed pickles (both
ends are this program, at one version):

* console → loop: the commands (:data:`server.commands.Command`), the planner's answers,
  and the request to stop. The child reads its pipe without blocking, at the start of
  every tick (the command drain), and parses only whole frames.
* loop → console: every snapshot with the events made since the last one, the planner's
  requests, log records, and ``ready`` / ``failed`` / ``closed``. The child never blocks
  on its pipe: what the pipe cannot take waits in the child's outbox, flushed at the next
  tick; a console that stops reading for long enough (over :data:`OUTBOX_LIMIT_BYTES`)
  loses snapshots, never events or planner requests, and the next snapshot says how many
  it lost (:attr:`LoopProcess.dropped_snapshots`).

A pipe, not a seqlock over shared memory: the kernel orders the bytes and wakes the
reader, on any CPU (a console may run on an ARM board, where a seqlock needs memory
barriers Python does not expose), and the child's cost is one ``write`` a tick.

The one planner: the routes and the loop share the console's :class:`Planner`. The child
holds a :class:`_RemotePlanner` whose requests are answered in the console's process and
polled at the command drain, exactly as the loop polls a planner future in one process.
It keeps its own collision model of the arm's mounting (joint 2's folds are proved with
it, :mod:`server.degraded`).

Failure: a child that dies (a crash, the OOM killer) is noticed at once (its pipe
closes); the console shows the loop ``lost`` with a critical alarm and says that
nothing commands the servos. A console that dies is noticed by the child the same way:
it stops as on a stop request (parks a real arm, then torque off). The child ignores
SIGINT: a Ctrl-C in the terminal reaches the whole process group, and the console stops
the child itself, so the park on shutdown still runs. A SIGTERM (systemd's stop reaches
every process of the unit) is a stop request too.

Lock-step (``simulate``, ``campaign``, the tests' loops) keeps the in-process loop.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import logging
import multiprocessing
import os
import pickle
import queue
import runpy
import select
import signal
import struct
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.avoidance import Obstacles
from controller.impedance import Gains
from controller.model import ArmModel
from controller.tank import Tank, load_tank
from hardware.backend import ArmBackend
from hardware.clock import Clock, PacedClock, RealTimeClock
from hardware.sim import SimConfig
from server.alarms import AlarmBook, AlarmKind, Severity
from server.backends import build_backend, build_carriage_drive
from server.commands import Command, SetGains
from server.loop import ControlLoop, EventLog, LoopLostError, LoopState, Snapshot
from server.mounting import Mount, mount_at
from server.planning import Planner
from server.settings import Settings

log = logging.getLogger(__name__)

#: Snapshots the child keeps for a console that does not read, at most [bytes]: 13 s of
#: a holding arm's (3.2 kB pickled each) at 100 Hz, less with a planned path in them.
#: Events, planner requests and the last frames always go.
OUTBOX_LIMIT_BYTES = 4 << 20
#: The pipes' kernel buffer asked for [bytes] (Linux caps it at
#: ``/proc/sys/fs/pipe-max-size``, 1 MiB by default): what a console busy for a moment
#: leaves in the kernel rather than in the child's outbox.
PIPE_BYTES = 1 << 20
#: The child's start: spawn, imports, the backend, the collision model, the loop's own
#: start (open the arm, hold it) [s].
START_TIMEOUT_S = 90.0
#: A child that has not ended this long after the stop request (its park on shutdown
#: takes up to 10 s) is terminated [s].
STOP_TIMEOUT_S = 20.0
#: Run this Python file in the loop's process before the loop is built (benchmarks and
#: diagnostics: ``bench/bench_server.py`` times the ticks with it).
PRELUDE_ENV = "ROBOSHIP_LOOP_PRELUDE"
_HEADER = struct.Struct("<I")
_MAX_FRAME_BYTES = 256 << 20


# --- building the loop (in the console's process or in the child) ------------------------------


def build_control_loop(
    settings: Settings,
    tank: Tank,
    arm: ArmModel,
    *,
    backend: ArmBackend | None = None,
    planner: Any = None,
    obstacles: Obstacles | None = None,
    loop_class: type[ControlLoop] = ControlLoop,
    **extra: Any,
) -> ControlLoop:
    """The console's control loop on ``backend`` (or the one ``settings`` configure, on
    its clock), not yet started: one recipe for the thread and the process."""
    # The simulator's time waits for a late loop instead of jumping with the wall clock:
    # at most 1.5 periods per tick (the law holds still with every command that late,
    # tests/server/test_loop.py; at 2 periods it shakes); the servos' physics does not.
    clock: Clock = (
        PacedClock(max_lead_s=1.5 * settings.period_s)
        if settings.backend == "sim"
        else RealTimeClock()
    )
    arm_backend = backend or build_backend(
        settings.backend,
        clock=clock,
        tank=tank,
        arm=arm,
        sim=SimConfig(seed=settings.seed),
        hardware_file=settings.hardware_file,
        port=settings.port,
        baud=settings.baud,
        carriage_m=settings.carriage_m,
    )
    loop_clock: Clock = getattr(arm_backend, "_clock", clock)
    return loop_class(
        arm_backend,
        arm,
        settings.controller_gains(),
        loop_clock,
        settings.period_s,
        backend_name=settings.backend,
        overrun_limit=settings.overrun_limit,
        comm_failure_limit=settings.comm_failure_limit,
        park_on_shutdown=settings.backend == "dynamixel",
        obstacles=obstacles or Obstacles.from_tank(tank, settings.carriage_m),
        realtime_priority=settings.realtime_priority,
        planner=planner,
        tank=tank,
        carriage=build_carriage_drive(arm_backend, tank, settings.carriage_m),
        carriage_m=settings.carriage_m,
        **extra,
    )


# --- frames over a pipe -------------------------------------------------------------------------


def _frame(message: object) -> bytes:
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    return _HEADER.pack(len(data)) + data


class _Frames:
    """Whole frames out of a byte stream that arrives in pieces."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, chunk: bytes) -> list[Any]:
        self._buffer += chunk
        messages: list[Any] = []
        start = 0
        buffer = self._buffer
        while len(buffer) - start >= _HEADER.size:
            (size,) = _HEADER.unpack_from(buffer, start)
            if size > _MAX_FRAME_BYTES:
                raise ValueError(f"a frame of {size} bytes on the loop's pipe: out of step")
            end = start + _HEADER.size + size
            if end > len(buffer):
                break
            messages.append(pickle.loads(memoryview(buffer)[start + _HEADER.size : end]))
            start = end
        if start:
            del buffer[:start]
        return messages


def _grow_pipe(fd: int) -> None:
    with contextlib.suppress(OSError, AttributeError):
        import fcntl

        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)


class _Outbox:
    """The child's end of its pipe to the console: never blocks the loop thread."""

    def __init__(self, fd: int, limit_bytes: int = OUTBOX_LIMIT_BYTES) -> None:
        os.set_blocking(fd, False)
        _grow_pipe(fd)
        self._fd = fd
        self._limit = limit_bytes
        self._pending = bytearray()
        self._lock = threading.Lock()
        #: The console's end is closed (it died): nothing more is sent.
        self.broken = False
        #: Snapshots (and log records) dropped because the console did not read.
        self.dropped = 0

    def send(self, message: object, *, droppable: bool = False) -> bool:
        """Queue ``message`` and write what the pipe takes now; ``False``: dropped."""
        data = _frame(message)
        with self._lock:
            if self.broken:
                return False
            if droppable and len(self._pending) > self._limit:
                self.dropped += 1
                return False
            self._pending += data
            self._write()
            return True

    def _write(self) -> None:
        while self._pending:
            try:
                n = os.write(self._fd, self._pending)
            except BlockingIOError:
                return
            except OSError:  # EPIPE: the console is gone
                self.broken = True
                self._pending.clear()
                return
            del self._pending[:n]

    def flush(self, timeout_s: float) -> None:
        """Wait (up to ``timeout_s``) until everything queued is written: the last frames."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                self._write()
                if not self._pending or self.broken:
                    return
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            select.select([], [self._fd], [], remaining)


class _Inbox:
    """The child's end of the console's pipe: read without blocking, whole frames only."""

    def __init__(self, fd: int) -> None:
        os.set_blocking(fd, False)
        self._fd = fd
        self._frames = _Frames()
        #: The console's end closed (it died or stopped): the child stops.
        self.closed = False

    def receive(self) -> list[Any]:
        messages: list[Any] = []
        while not self.closed:
            try:
                chunk = os.read(self._fd, 1 << 16)
            except BlockingIOError:
                break
            except OSError:
                self.closed = True
                break
            if not chunk:
                self.closed = True
                break
            messages.extend(self._frames.feed(chunk))
        return messages


# --- the child ------------------------------------------------------------------------------


class _RemotePlanner:
    """The console's planner, seen from the loop's process: the same requests the loop
    and joint 2's pair make of a :class:`~server.planning.Planner`, answered over the
    pipe (futures resolved at the command drain)."""

    def __init__(self, outbox: _Outbox, arm: ArmModel, tank: Tank, carriage_m: float | None):
        from controller.collision import CollisionModel

        self._outbox = outbox
        #: Joint 2's folds are proved on this one (:class:`server.degraded.J2Pair`).
        self.collision = CollisionModel.build(arm, tank, carriage_m)
        self._futures: dict[int, Future[Any]] = {}
        self._next = 0

    def _ask(self, method: str, *args: Any, **kwargs: Any) -> Future[Any]:
        future: Future[Any] = Future()
        future.set_running_or_notify_cancel()
        self._next += 1
        if not self._outbox.send(("plan", self._next, method, args, kwargs)):
            future.set_exception(RuntimeError("the planner is closed: the console is gone"))
            return future
        self._futures[self._next] = future
        return future

    def submit(self, target: Any, q_start_rad: Any, *, exclude_branches: Any = ()) -> Future[Any]:
        q = np.array(q_start_rad, dtype=np.float64)
        return self._ask("submit", target, q, exclude_branches=tuple(exclude_branches))

    def submit_move(self, q_start_rad: Any, q_goal_rad: Any) -> Future[Any]:
        qa = np.array(q_start_rad, dtype=np.float64)
        qb = np.array(q_goal_rad, dtype=np.float64)
        return self._ask("submit_move", qa, qb)

    def set_carriage(self, carriage_m: float) -> Future[Any]:
        return self._ask("set_carriage", float(carriage_m))

    def answer(self, request: int, ok: bool, value: Any) -> None:
        future = self._futures.pop(request, None)
        if future is None:
            return
        if ok:
            future.set_result(value)
        else:
            future.set_exception(value)

    def abandon(self) -> None:
        for future in self._futures.values():
            future.set_exception(RuntimeError("the planner is closed: the console is gone"))
        self._futures.clear()


class _ChildLoop(ControlLoop):
    """The loop in its process: its command drain also reads the console's pipe."""

    _inbox: _Inbox
    _remote: _RemotePlanner | None

    def _drain_commands(self, t: float) -> None:
        for message in self._inbox.receive():
            kind = message[0]
            if kind == "command":
                self.submit(message[1])
            elif kind == "answer" and self._remote is not None:
                self._remote.answer(message[1], message[2], message[3])
            elif kind == "stop":
                self._stop.set()
        if self._inbox.closed and not self._stop.is_set():
            log.error("the console's process is gone: the loop stops (park, then torque off)")
            if self._remote is not None:
                self._remote.abandon()
            self._stop.set()
        super()._drain_commands(t)


class _Publisher:
    """The child's snapshot sink: each snapshot with the events made since the last one
    that went out."""

    def __init__(self, loop: ControlLoop, outbox: _Outbox) -> None:
        self._loop = loop
        self._outbox = outbox
        self._mark = 0

    def __call__(self, snapshot: Snapshot) -> None:
        total, events = self._loop.events_since(self._mark)
        # Events are never dropped: a snapshot that cannot go takes them to the next one.
        if self._outbox.send(
            ("tick", snapshot, events, self._outbox.dropped), droppable=not events
        ):
            self._mark = total


class _LogForward(logging.Handler):
    """The child's log records, re-logged in the console (its handlers, its levels)."""

    def __init__(self, outbox: _Outbox) -> None:
        super().__init__()
        self._outbox = outbox

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
            if record.exc_info:
                text += "\n" + logging.Formatter().formatException(record.exc_info)
            self._outbox.send(("log", record.name, record.levelno, text), droppable=True)
        except Exception:
            self.handleError(record)


@dataclass(frozen=True)
class LoopRecipe:
    """What the child needs to build the console's loop (pickled to it)."""

    settings: Settings
    planner: bool
    freeze_heap: bool
    #: The console's logging levels, by logger name (``""``: the root).
    log_levels: dict[str, int] = dataclasses.field(default_factory=dict)


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling, else a RuntimeError with its text."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _log_levels() -> dict[str, int]:
    """This process's logging levels: the root's and every logger's set (the CLI's)."""
    levels = {"": logging.getLogger().level}
    for name, logger in logging.Logger.manager.loggerDict.items():
        if isinstance(logger, logging.Logger) and logger.level != logging.NOTSET:
            levels[name] = logger.level
    return levels


def _child_logging(outbox: _Outbox, levels: dict[str, int]) -> None:
    """The loop process's logging, at the console's levels, every record sent to the
    console to be logged there. The child is an entry point of the program, as
    :func:`server.cli.main` is: the only other place that configures logging."""
    root = logging.getLogger()
    root.handlers[:] = [_LogForward(outbox)]
    for name, level in levels.items():
        logging.getLogger(name or None).setLevel(level)


def _child_main(recipe: LoopRecipe, commands: Any, frames: Any) -> None:
    """The loop's process: build the loop, start it, serve the pipes until it ends."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    outbox = _Outbox(frames.fileno())
    inbox = _Inbox(commands.fileno())
    _child_logging(outbox, recipe.log_levels)
    try:
        prelude = os.environ.get(PRELUDE_ENV)
        if prelude:
            runpy.run_path(prelude, run_name="__roboship_loop_prelude__")
        settings = recipe.settings
        tank = load_tank(settings.tank_file)
        arm = ArmModel.load(T_world_base=tank.T_world_base(settings.carriage_m))
        remote = _RemotePlanner(outbox, arm, tank, settings.carriage_m) if recipe.planner else None
        loop = build_control_loop(settings, tank, arm, planner=remote, loop_class=_ChildLoop)
        assert isinstance(loop, _ChildLoop)
        loop._inbox, loop._remote = inbox, remote
        loop.add_sink(_Publisher(loop, outbox))
        if recipe.freeze_heap:
            gc.collect()
            gc.freeze()
        loop.start(timeout_s=START_TIMEOUT_S)
    except BaseException as exc:
        outbox.send(("failed", _portable(exc)))
        outbox.flush(5.0)
        return
    # SIGTERM (systemd's stop reaches every process of the unit; ``timeout`` signals its
    # whole group) is a stop request: park, then torque off, as the console asks it.
    signal.signal(signal.SIGTERM, lambda _signo, _frame: loop._stop.set())
    outbox.send(("ready", loop.realtime))
    thread = loop._thread
    assert thread is not None
    thread.join()
    outbox.send(("closed",))
    outbox.flush(5.0)


# --- the console's side -------------------------------------------------------------------------


class LoopProcess:
    """The control loop in a child process, as the console's routes see a loop.

    Args:
        settings: The console's settings (the child builds its backend, model and loop
            from them, as :func:`build_control_loop` does in one process).
        tank: The compartment (for the mounting the routes read).
        arm: The nominal model, mounted where the arm starts.
        planner: The console's planner, which answers the loop's requests too.
        freeze_heap: The child collects and freezes its heap before its loop starts.
    """

    def __init__(
        self,
        settings: Settings,
        tank: Tank,
        arm: ArmModel,
        *,
        planner: Planner | None = None,
        freeze_heap: bool = False,
    ) -> None:
        self._tank = tank
        self._planner = planner
        self._recipe = LoopRecipe(settings, planner is not None, freeze_heap, _log_levels())
        self._gains = settings.controller_gains()
        self.period_s = settings.period_s
        self.backend_name: str = settings.backend
        self.mount: Mount | None = mount_at(tank, arm, settings.carriage_m)
        self._arm = arm
        #: What the OS granted the loop's thread (from the child, once it is ready).
        self.realtime = "not started"
        #: Snapshots the child dropped because this process did not read them.
        self.dropped_snapshots = 0
        self._sinks: list[Callable[[Snapshot], None]] = []
        self._snapshot: Snapshot | None = None
        self._events = EventLog()
        self._outgoing: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._process: Any = None
        self._reader: threading.Thread | None = None
        self._writer: threading.Thread | None = None
        self._started = threading.Event()
        self._start_outcome: BaseException | None = None
        self._closed = threading.Event()
        self._stopping = False
        #: Why the loop's process is gone, when it ended unasked ("": it has not).
        self._lost_reason = ""

    # --- what the routes use (server.loop.LoopHandle) -------------------------------------------

    @property
    def arm(self) -> ArmModel:
        """The nominal model, mounted where the arm is now."""
        return self._arm if self.mount is None else self.mount.arm

    @property
    def gains(self) -> Gains:
        """The gains in use (the last ones sent; the loop takes every :class:`SetGains`)."""
        return self._gains

    @property
    def running(self) -> bool:
        """The loop's process is alive and its loop has not ended."""
        return (
            self._process is not None
            and self._process.is_alive()
            and self._started.is_set()
            and not self._closed.is_set()
        )

    @property
    def pid(self) -> int | None:
        """The loop process's id (``None`` before the start)."""
        return None if self._process is None else self._process.pid

    def add_sink(self, sink: Callable[[Snapshot], None]) -> None:
        """Call ``sink(snapshot)`` for every snapshot, on this side's reader thread; it
        must not block. Add sinks before :meth:`start`."""
        if self._process is not None:
            raise RuntimeError("add sinks before starting the loop")
        self._sinks.append(sink)

    def submit(self, command: Command) -> None:
        """Queue a command for the loop's next tick (never blocks).

        Raises:
            LoopLostError: The loop's process is gone (nothing would take the command).
        """
        if self._lost_reason:
            raise LoopLostError(self._lost_reason)
        if isinstance(command, SetGains):
            self._gains = command.gains
        self._outgoing.put(_frame(("command", command)))

    def latest(self) -> Snapshot | None:
        """The snapshot of the loop's last tick that reached this process."""
        return self._snapshot

    def events_since(self, index: int) -> tuple[int, list[dict[str, Any]]]:
        """Events (transitions, alarms) appended after ``index``; returns the new index."""
        return self._events.since(index)

    # --- lifecycle -------------------------------------------------------------------------------

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Spawn the loop's process; returns once its loop holds the arm, or raises why not
        (the child's own exception when it pickles)."""
        if self._process is not None:
            raise RuntimeError("the control loop is already started")
        # spawn: this process's threads (uvicorn, the planner's pool) must not be forked.
        context = multiprocessing.get_context("spawn")
        commands_r, commands_w = context.Pipe(duplex=False)
        frames_r, frames_w = context.Pipe(duplex=False)
        _grow_pipe(commands_w.fileno())
        self._process = context.Process(
            target=_child_main,
            args=(self._recipe, commands_r, frames_w),
            name="roboship-loop",
            daemon=True,
        )
        self._process.start()
        # Only the child holds its ends now: when it dies, this side reads EOF.
        commands_r.close()
        frames_w.close()
        self._reader = threading.Thread(
            target=self._read, args=(frames_r,), name="loop-link-reader", daemon=True
        )
        self._writer = threading.Thread(
            target=self._write, args=(commands_w,), name="loop-link-writer", daemon=True
        )
        self._reader.start()
        self._writer.start()
        if not self._started.wait(timeout_s):
            self._join(0.0)  # terminated, and this side's threads ended
            raise TimeoutError(
                f"the control loop's process did not become ready in {timeout_s:.0f} s"
            )
        if self._start_outcome is not None:
            self._join(5.0)
            raise self._start_outcome
        # Its first snapshot follows at once: the routes then never see "no loop yet".
        deadline = time.monotonic() + 5.0
        while self._snapshot is None and time.monotonic() < deadline and self._reader.is_alive():
            time.sleep(0.001)

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """Ask the loop to stop (it parks a real arm, then removes torque), wait for its
        process to end; terminate it if it does not."""
        if self._process is None:
            return
        self._stopping = True
        self._outgoing.put(_frame(("stop",)))
        self._join(timeout_s)

    def _join(self, timeout_s: float) -> None:
        assert self._process is not None
        self._process.join(timeout_s)
        if self._process.is_alive():
            log.error("the control loop's process did not stop within %.1f s", timeout_s)
            self._kill()
        self._outgoing.put(None)
        for thread in (self._reader, self._writer):
            if thread is not None:
                thread.join(5.0)

    def _kill(self) -> None:
        assert self._process is not None
        self._process.terminate()
        self._process.join(2.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(2.0)

    # --- the link's threads ----------------------------------------------------------------------

    def _write(self, connection: Any) -> None:
        fd = connection.fileno()
        try:
            while (data := self._outgoing.get()) is not None:
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view) :]
        except OSError:  # the child is gone; the reader reports it
            pass
        finally:
            connection.close()

    def _read(self, connection: Any) -> None:
        fd = connection.fileno()
        frames = _Frames()
        try:
            while True:
                try:
                    chunk = os.read(fd, 1 << 20)
                except OSError:
                    chunk = b""
                if not chunk:
                    break
                for message in frames.feed(chunk):
                    self._take(message)
        except Exception:
            log.exception("the loop's pipe: an unreadable frame")
        finally:
            connection.close()
            self._ended()

    def _take(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "tick":
            _, snapshot, events, dropped = message
            self._events.extend(events)  # in order, none dropped: the loop's own indices
            if dropped > self.dropped_snapshots:
                log.warning(
                    "the loop's process dropped %d snapshots (%d in all): this process did "
                    "not read them in time; events are never dropped",
                    dropped - self.dropped_snapshots,
                    dropped,
                )
            self.dropped_snapshots = dropped
            self._follow_mount(snapshot)
            self._publish(snapshot)
        elif kind == "plan":
            self._plan(*message[1:])
        elif kind == "log":
            _, name, level, text = message
            logging.getLogger(name).log(level, "%s", text)
        elif kind == "ready":
            self.realtime = message[1]
            self._started.set()
        elif kind == "failed":
            self._start_outcome = message[1]
            self._started.set()
        elif kind == "closed":
            self._closed.set()

    def _publish(self, snapshot: Snapshot) -> None:
        self._snapshot = snapshot
        for sink in self._sinks:
            try:
                sink(snapshot)
            except Exception:
                log.exception("snapshot sink failed")

    def _follow_mount(self, snapshot: Snapshot) -> None:
        """The loop re-mounted the arm where the carriage stopped: so does this side (the
        setpoint checks, the 3D view)."""
        c = snapshot.carriage_m
        if c is not None and self.mount is not None and abs(c - self.mount.carriage_m) > 1e-9:
            self.mount = mount_at(self._tank, self.mount.arm, c)

    def _plan(
        self, request: int, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]
    ) -> None:
        planner = self._planner

        def answer(ok: bool, value: Any) -> None:
            self._outgoing.put(_frame(("answer", request, ok, _portable_value(ok, value))))

        if planner is None:
            answer(False, RuntimeError("the console has no planner"))
            return
        try:
            future = getattr(planner, method)(*args, **kwargs)
        except Exception as exc:  # closed: the console is shutting down
            answer(False, exc)
            return

        def done(f: Future[Any]) -> None:
            exc = f.exception()
            answer(exc is None, f.result() if exc is None else exc)

        future.add_done_callback(done)

    def _ended(self) -> None:
        """The child's pipe closed: at the end of a stop, or because the child died."""
        code = None
        if self._process is not None:
            self._process.join(1.0)  # its pipe closed as it exits: the code follows
            code = self._process.exitcode
        if not self._started.is_set():
            self._start_outcome = RuntimeError(
                f"the control loop's process ended before it was ready (exit code {code})"
            )
            self._started.set()
            return
        if self._stopping or self._closed.is_set():
            return
        reason = (
            f"the control loop's process ended unasked (exit code {code}): nothing commands "
            "the servos now (a real arm keeps its last torque: use the hardwired e-stop); "
            "restart the console"
        )
        log.critical(reason)
        self._lost_reason = reason
        self._lost_snapshot(reason)

    def _lost_snapshot(self, reason: str) -> None:
        last = self._snapshot
        if last is None:
            return
        book = AlarmBook()
        alarm = book.raise_alarm(
            last.t_s, AlarmKind.WATCHDOG, "loop", reason, severity=Severity.CRITICAL
        )
        # An id none of the loop's alarms has (the page keys alarms by it).
        ids = [a["id"] for a in (*last.alarms, *self._events.since(0)[1]) if "id" in a]
        alarm_dict = {**book.to_dict(alarm), "id": max(ids, default=0) + 1}
        event_loop = {
            "t_s": round(last.t_s, 3),
            "type": "loop",
            "state": LoopState.LOST.value,
            "reason": reason,
        }
        self._events.extend(
            [{"t_s": round(last.t_s, 3), "type": "alarm", **alarm_dict}, event_loop]
        )
        self._publish(
            dataclasses.replace(
                last,
                seq=last.seq + 1,
                wall_time=time.time(),
                state=LoopState.LOST,
                reason=reason,
                # Nothing is read any more: no live pose, error or servo state to show.
                reading=None,
                diagnostics=None,
                alarms=(*last.alarms, alarm_dict),
            )
        )


def _portable_value(ok: bool, value: Any) -> Any:
    return value if ok else _portable(value)


__all__ = ["LoopProcess", "LoopRecipe", "build_control_loop"]
