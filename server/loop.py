"""The control loop: the one thread that owns the arm.

Rules (ARCHITECTURE.md): only this thread calls the backend and touches the
controller memory; everyone else sends a :data:`Command` through :meth:`ControlLoop.submit`
and reads the latest immutable :class:`Snapshot` from :meth:`ControlLoop.latest`.

Safety for a brakeless arm (zero torque means it falls):

* **protective stop** (``POST /api/stop``, K overruns, bus failures, a servo
  shutdown): hold the pose with gravity compensation — or stay latched on the wall
  if the magnet holds it; latched until resume.
* **emergency stop**: acts within one control period (the command is taken at the
  start of the next tick and the hold torque written in it), then parks the arm at
  low speed (:mod:`controller.park`) and only then removes torque; latched.
  This is a software stop; it supplements, never replaces, a hardwired e-stop.
* **resume** never starts motion: it re-seeds the controller from the measured
  pose (hold, no jump) and clears the setpoint; the operator sends a new one.
* An exception in the loop holds the joints where they are (spring + gravity), marks the
  loop faulted and raises an alarm; the thread never dies silently.
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from controller.avoidance import Obstacles
from controller.errors import RoboshipError, UnreachableTargetError
from controller.impedance import (
    ArmState,
    ControlCommand,
    Diagnostics,
    Gains,
    Memory,
    Stage,
    Transition,
    extend_leg,
    initial_memory,
    release,
    step,
)
from controller.model import ArmModel
from controller.park import (
    PARK_Q_RAD,
    ParkGains,
    ParkMemory,
    escape_route,
    park_step,
    start_park,
    start_route,
)
from controller.path import Plan
from controller.stall import (
    StallCause,
    StallConfig,
    StallMemory,
    StallVerdict,
    integral_clamped,
    stall_step,
)
from controller.tank import Tank
from controller.target import Target
from hardware.backend import ArmBackend, JointCommand, JointReading, SimControls
from hardware.carriage import CarriageDrive, CarriageError, CarriageStatus
from hardware.clock import Clock
from hardware.errors import CommunicationError
from hardware.realtime import current_thread_is_realtime, promote_current_thread
from hardware.servos import SERVOS
from server.alarms import Alarm, AlarmBook, AlarmKind, Severity
from server.commands import (
    AckAlarm,
    AckAllAlarms,
    ClearTarget,
    Command,
    ConfirmCarriage,
    EmergencyStop,
    ExternalAlarm,
    InjectFault,
    MoveCarriage,
    Park,
    ProtectiveStop,
    RecoverServo,
    ReleaseLatch,
    Resume,
    SetGains,
    SetTarget,
)
from server.degraded import J2Pair
from server.guards import (
    ServoBlocker,
    cause_present,
    recover_group,
    servo_blockers,
)
from server.mounting import Mount, mount_at
from server.planning import Planner, plan_starts_near
from server.safety import (
    Action,
    Announce,
    CaptureJointHold,
    ClearStopAlarms,
    Closed,
    ControllerFailed,
    DropSetpoint,
    EstopAsked,
    Event,
    HandoverDone,
    Hold,
    LawStops,
    LoopState,
    Opened,
    Parked,
    ParkHeld,
    ParkOverdue,
    RaiseAlarm,
    Reject,
    ReseedHold,
    ResumeAsked,
    Safety,
    StartHandover,
    StartPark,
    StopAsked,
    TorqueOff,
    TorqueOn,
    transition,
)

# Imported here, at import time in the importing thread: the wire's pydantic models and
# adapters must not be first built in the loop thread while another thread builds
# schemas (pydantic's first build is not thread-safe: a collection-time race was seen).
from server.snapshot import Snapshot, Timing
from server.wire import validate_event

__all__ = [  # the commands and the state are importable from here, as before
    "AckAlarm",
    "AckAllAlarms",
    "ClearTarget",
    "Command",
    "ControlLoop",
    "EmergencyStop",
    "ExternalAlarm",
    "InjectFault",
    "LoopHandle",
    "LoopLostError",
    "LoopState",
    "ProtectiveStop",
    "RecoverServo",
    "ReleaseLatch",
    "Resume",
    "SetGains",
    "SetTarget",
    "Snapshot",
    "Timing",
]

log = logging.getLogger(__name__)
#: An e-stop park that has not arrived this long after its travel at park speed is
#: taken as blocked [s].
PARK_SETTLE_MARGIN_S = 10.0
#: The carriage moves only with every joint this close to the rest pose [rad]: the park's
#: joint PD has no integral and leaves J5 up to 0.1 rad short on the simulator (more on a
#: loaded machine); 0.2 rad (11°) from the rest pose the arm is still folded on the
#: carriage, clear of the walls.
CARRIAGE_PARK_TOLERANCE_RAD = 0.2
#: An e-stop while latched keeps the magnet on this long while the controller's torque
#: is handed over to the joint hold [s]: the wall keeps the arm still meanwhile, so
#: letting go afterwards starts no motion (letting go at once threw J5 at 0.62 rad/s).
ESTOP_LATCHED_HANDOVER_S = 0.5
#: ... and the controller's frozen integral (the real arm's load the nominal gravity
#: misses, which the wall carried while latched) fades out over this much of the walk [s].
ESTOP_FEEDFORWARD_FADE_S = 3.0
#: The same tick error is logged with its traceback once, then summarised this often [s].
ERROR_LOG_PERIOD_S = 10.0
FloatArray = npt.NDArray[np.float64]


# --- the snapshot --------------------------------------------------------------------------------


@dataclass(frozen=True)
class _JointHold:
    """A joint-space hold (spring + gravity, no law) of ``q_rad``, captured at the first
    reading after it was asked for (``None`` until then)."""

    q_rad: FloatArray | None = None
    memory: ParkMemory | None = None


@dataclass(frozen=True)
class _Handover:
    """Latched e-stop: the torque fades from the law's last command to a joint hold of
    the pose, the magnet on, over :data:`ESTOP_LATCHED_HANDOVER_S`.

    Attributes:
        t0_s: When it began [s].
        tau_from_nm: The law's last command [N·m].
        feedforward_nm: The law's frozen integral, carried into the walk [N·m].
        hold: The joint hold it fades into.
    """

    t0_s: float
    tau_from_nm: FloatArray
    feedforward_nm: FloatArray
    hold: _JointHold = _JointHold()


@dataclass(frozen=True)
class _Walk:
    """The e-stop's slow park: to the rest pose, or along an escape route.

    Attributes:
        memory: The park's moving reference (``None`` until the first reading).
        goal_q_rad: Where the walk ends: the rest pose, or the escape route's end.
        route_kind: ``""`` (the direct walk) or the escape route's kind
            (:class:`controller.park.EscapeRoute`).
        route_parks: The walk ends at the rest pose (torque off then); else it holds there.
        deadline_s: Overdue after this [s].
        travel_rad: The largest joint distance at the start [rad].
        feedforward_nm: A latched arm's frozen integral, fading over the first seconds.
        fade_from_s: When that fade began [s].
    """

    memory: ParkMemory | None = None
    deadline_s: float = math.inf
    travel_rad: float = 0.0
    feedforward_nm: FloatArray | None = None
    fade_from_s: float = math.nan
    goal_q_rad: FloatArray | None = None
    route_kind: str = ""
    route_parks: bool = True


#: What holds the arm outside the law: one plan at a time.
_Plan = _JointHold | _Handover | _Walk


class EventLog:
    """The last ``keep`` events (transitions, alarms) and how many there have been:
    written by one thread, read by any (the loop's, and the console's copy of a loop in a
    process of its own, :mod:`server.loop_process`)."""

    def __init__(self, keep: int = 1000) -> None:
        self._events: deque[dict[str, Any]] = deque(maxlen=keep)
        self._total = 0
        #: Guards both together: copying a deque while another thread appends raises
        #: "deque mutated during iteration" (the recorder died of it).
        self._lock = threading.Lock()

    def extend(self, events: list[dict[str, Any]]) -> None:
        with self._lock:
            self._events.extend(events)
            self._total += len(events)

    def since(self, index: int) -> tuple[int, list[dict[str, Any]]]:
        """Events appended after ``index``; returns the new index."""
        with self._lock:
            total = self._total
            events = list(self._events)
        first = total - len(events)
        return total, events[max(index - first, 0) :]


@dataclass
class _Shared:
    """The only mutable state shared across threads: the snapshot reference (swapped
    atomically) and the event log."""

    snapshot: Snapshot | None = None
    events: EventLog = field(default_factory=EventLog)


@dataclass
class _PendingPlan:
    """A planning request the loop waits for (on the planner's thread, never this one).

    ``purpose`` is ``setpoint`` (a new setpoint, planned from the measured pose) or
    ``replan`` (after a stall verdict, once, from where the arm stopped)."""

    future: Future[Target]
    target: Target
    setpoint_id: str
    purpose: str
    t_s: float
    verdict: StallVerdict | None = None
    attempts: int = 1

    def about(self) -> dict[str, Any]:
        """What the request is for, as ``plan`` events and the frame's ``planning`` say it."""
        return {
            "purpose": self.purpose,
            "setpoint_id": self.setpoint_id,
            "wall": self.target.wall,
            "u_m": self.target.u_m,
            "v_m": self.target.v_m,
        }


#: Plans from the measured pose a setpoint gets when the arm keeps moving away from each
#: plan's start while it is made (a hold still settling); then it is refused.
MAX_PLAN_ATTEMPTS = 3


class LoopLostError(RoboshipError):
    """A command for a loop whose process is gone (:mod:`server.loop_process`): nothing
    commands the arm; the console must be restarted."""


class LoopHandle(Protocol):
    """What the console's routes, recorder and views use of a loop: a
    :class:`ControlLoop` in this process, or :class:`server.loop_process.LoopProcess`
    driving one in a process of its own."""

    period_s: float
    backend_name: str
    realtime: str
    mount: Mount | None

    @property
    def arm(self) -> ArmModel: ...
    @property
    def gains(self) -> Gains: ...
    @property
    def running(self) -> bool: ...
    def add_sink(self, sink: Callable[[Snapshot], None]) -> None: ...
    def submit(self, command: Command) -> None: ...
    def latest(self) -> Snapshot | None: ...
    def events_since(self, index: int) -> tuple[int, list[dict[str, Any]]]: ...
    def start(self, timeout_s: float = ...) -> None: ...
    def stop(self, timeout_s: float = ...) -> None: ...


class ControlLoop:
    """The control loop thread.

    Args:
        backend: The arm (not yet opened; the loop thread opens and closes it).
        arm: The nominal model, mounted where the arm is.
        gains: Initial controller gains.
        clock: The clock shared with the backend (real time in the server).
        period_s: Control period [s].
        backend_name: ``sim`` or ``dynamixel`` (for snapshots).
        overrun_limit: Consecutive overruns that trigger a protective stop.
        comm_failure_limit: Consecutive failed reads that trigger a protective stop.
        park_q_rad: The rest pose of the emergency stop's park move [rad].
        park_on_shutdown: Park before removing torque when the loop stops (a real,
            brakeless arm); a simulator can skip it.
        alarms: The alarm book (owned by this thread once started).
        obstacles: The compartment for obstacle avoidance (built once, e.g.
            ``Obstacles.from_tank(tank, carriage_m)``, matching ``arm``'s mounting).
            Without it, gains that enable avoidance run without it, and the snapshots
            say so (``options``, ``avoidance.enabled`` false, ``requested`` true).
        planner: The console's global planner (:class:`server.planning.Planner`). With
            it every setpoint is pursued along a collision-free planned path: one that
            comes without a plan, or whose plan starts away from the arm, is planned from
            the measured pose first (the arm holds meanwhile, the request runs on the
            planner's thread); a stall verdict is followed by one replan before the loop
            gives up. Without it, the law pursues the setpoint directly (as the report).
        tank: The compartment; with ``carriage`` the loop can move the carriage.
        carriage: The carriage drive (:mod:`hardware.carriage`). The loop moves it only
            with the arm parked (:class:`server.commands.Park`, or after an e-stop's
            park) and the magnet off; once it stands, the loop re-mounts the arm's
            model, the obstacles and the planner there (:attr:`mount`).
        carriage_m: Where the carriage stands at the start [m] (``arm`` must be mounted
            there); ``None``: the tank's default.
    """

    def __init__(
        self,
        backend: ArmBackend,
        arm: ArmModel,
        gains: Gains,
        clock: Clock,
        period_s: float,
        *,
        backend_name: str = "sim",
        overrun_limit: int = 5,
        comm_failure_limit: int = 5,
        park_q_rad: npt.ArrayLike = PARK_Q_RAD,
        park_on_shutdown: bool = True,
        alarms: AlarmBook | None = None,
        obstacles: Obstacles | None = None,
        realtime_priority: int = 0,
        planner: Planner | None = None,
        tank: Tank | None = None,
        carriage: CarriageDrive | None = None,
        carriage_m: float | None = None,
    ) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError("period_s must be positive")
        self.backend = backend
        #: The simulator's extras (contacts, fault injection), or None on a real arm.
        self._sim: SimControls | None = backend if isinstance(backend, SimControls) else None
        self.arm = arm
        self.clock = clock
        self.period_s = period_s
        self.backend_name = backend_name
        self._gains = gains
        self._obstacles = obstacles
        self._warned_no_obstacles = False
        self._options_gains: Gains | None = None
        self._options_cache: dict[str, bool] = {}
        self._overrun_limit = overrun_limit
        self._comm_failure_limit = comm_failure_limit
        self._park_q = np.asarray(park_q_rad, dtype=np.float64)
        self._park_gains = ParkGains()
        self._park_on_shutdown = park_on_shutdown
        self.alarms = alarms or AlarmBook()
        self._commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self._sinks: list[Callable[[Snapshot], None]] = []
        self._shared = _Shared()
        self._ready = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._start_error: BaseException | None = None
        self._realtime_priority = realtime_priority
        #: What the OS granted the loop thread (``hardware.realtime``); for /api/health.
        self.realtime = "not started"
        # Loop-thread state (never touched by other threads).
        self._data = arm.create_data()
        self._safety = Safety()
        self._plan: _Plan | None = None
        self._memory: Memory | None = None
        self._target: Target | None = None
        self._setpoint_id: str | None = None
        self._magnet = False
        self._torque_on = False
        self._last_command: ControlCommand | None = None
        self._blockers: tuple[ServoBlocker, ...] = ()
        self._last_reading: JointReading | None = None
        self._bus_error = ""
        self._park_info: dict[str, Any] | None = None
        # Repeated tick errors: (text, first time, count since the last log line).
        self._error_log: tuple[str, float, int] | None = None
        self._transitions: deque[Transition] = deque(maxlen=50)
        # The stall detector of the setpoint pursued, and its verdict once given.
        self._stall_config = StallConfig()
        self._stall = StallMemory()
        self._stalled: dict[str, Any] | None = None
        self._stall_hold = False  # the hold after a verdict is shown as ``stalled``
        self._colliding: set[str] = set()
        # Joint 2's servo pair: early warning, a lost servo (server/degraded.py).
        self.joint2 = J2Pair(arm, planner)
        # Global planning: the request under way, and whether this setpoint was replanned.
        self.planner = planner
        self._pending: _PendingPlan | None = None
        self._replanned = False
        # The plan of the setpoint last pursued and the law's memory on it: where an e-stop
        # may retreat along checked ground (None: no plan; the park walks straight).
        self._escape: tuple[Plan, Memory] | None = None
        self._seq = 0
        self._overruns = 0
        self._consecutive_overruns = 0
        self._comm_failures = 0
        self._consecutive_comm = 0
        self._last_tick_start = 0.0
        self._last_work = 0.0
        self._last_period = 0.0
        # The last minute of measured periods, summarised once a second (not every tick).
        self._periods = np.zeros(max(int(60.0 / period_s), 1))
        self._period_stats = (0.0, 0.0, 0.0)
        # The carriage: where the arm is mounted (swapped by this thread, read by all),
        # the drive, and the park the loop runs while RUNNING (for a carriage move).
        if carriage is not None and tank is None:
            raise ValueError("a carriage drive needs the tank")
        self._tank = tank
        self._drive = carriage
        #: Where the arm is mounted now (``None`` without a tank); replaced, never mutated.
        self.mount: Mount | None = None if tank is None else mount_at(tank, arm, carriage_m)
        if self.mount is not None:
            self.arm = self.mount.arm
        self._carriage_status: CarriageStatus | None = None
        self._carriage_moving = False
        self._rest: _Walk | _JointHold | None = None

    # --- lifecycle (called from other threads) ---------------------------------------------------

    def start(self, timeout_s: float = 10.0) -> None:
        """Start the thread; returns once the arm is open and held, or raises why not."""
        if self._thread is not None:
            raise RuntimeError("the control loop is already started")
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self._stop.set()
            raise TimeoutError("the control loop did not become ready")
        if self._start_error is not None:
            self._thread.join(timeout_s)
            raise self._start_error

    def stop(self, timeout_s: float = 15.0) -> None:
        """Park the arm (if torque is on), remove torque, close the backend, join."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("control loop did not stop within %.1f s", timeout_s)
            self._thread = None

    @property
    def _state(self) -> LoopState:
        return self._safety.state

    @property
    def _reason(self) -> str:
        return self._safety.reason

    @property
    def obstacles(self) -> Obstacles | None:
        """The obstacle model avoidance uses (fixed at construction)."""
        return self._obstacles

    @property
    def gains(self) -> Gains:
        """The gains in use (an immutable value; read from any thread)."""
        return self._gains

    @property
    def running(self) -> bool:
        """The thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def add_sink(self, sink: Callable[[Snapshot], None]) -> None:
        """Call ``sink(snapshot)`` from the loop thread after every tick; it must not block
        (the recorder's queue put, for instance). Add sinks before :meth:`start`."""
        if self._thread is not None:
            raise RuntimeError("add sinks before starting the loop")
        self._sinks.append(sink)

    def submit(self, command: Command) -> None:
        """Queue a command for the next tick (never blocks)."""
        self._commands.put_nowait(command)

    def latest(self) -> Snapshot | None:
        """The snapshot of the last tick."""
        return self._shared.snapshot

    def events_since(self, index: int) -> tuple[int, list[dict[str, Any]]]:
        """Events (transitions, alarms) appended after ``index``; returns the new index."""
        return self._shared.events.since(index)

    # --- lock-step: the same tick in the caller's thread (simulate, campaign, tests) --------------

    def open_lockstep(self) -> Snapshot:
        """Open the arm and hold it, in the caller's thread, which becomes its one owner.

        Then :meth:`tick_once` / :meth:`run_lockstep` drive the loop on the clock the
        backend shares (a :class:`~hardware.clock.LockstepClock` runs as fast as the CPU
        allows); :meth:`close_lockstep` ends it. Do not mix with :meth:`start`.
        """
        if self._thread is not None:
            raise RuntimeError("the loop runs in its own thread; use submit()")
        self._open()
        return self.tick_once()

    def tick_once(self) -> Snapshot:
        """One tick now; returns its snapshot. A planning request under way is waited for
        first: in lock-step the simulated clock stands still while the planner works (its
        wall-clock time is in the plan's ``plan_time_s``)."""
        pending = self._pending
        if pending is not None:
            concurrent.futures.wait([pending.future])
        self._tick(self.clock.now())
        snapshot = self._shared.snapshot
        assert snapshot is not None
        return snapshot

    def run_lockstep(
        self, duration_s: float, *, on_tick: Callable[[Snapshot], bool | None] | None = None
    ) -> Snapshot | None:
        """Tick at the fixed period for ``duration_s``; ``on_tick`` returning True stops."""
        t0 = self.clock.now()
        last: Snapshot | None = None
        for k in range(round(duration_s / self.period_s)):
            last = self.tick_once()
            if on_tick is not None and on_tick(last):
                break
            self.clock.sleep_until(t0 + (k + 1) * self.period_s)
        return last

    def close_lockstep(self) -> None:
        """Park if configured, remove torque, close the backend."""
        self._shutdown()

    # --- the thread -----------------------------------------------------------------------------

    def _open(self) -> None:
        self.backend.open()
        try:
            reading = self.backend.read()
            self._memory = initial_memory(self.arm, self._data, _state(reading))
            self.backend.enable_torque()
            self._torque_on = True
            self._last_reading = reading
        except BaseException:
            self.backend.close()
            raise
        self._dispatch(self.clock.now(), Opened())

    def _run(self) -> None:
        self.realtime = promote_current_thread(
            self._realtime_priority,
            lock_memory_too=self._realtime_priority > 0,
            name="control-loop",
        )
        if self._realtime_priority > 0:
            if current_thread_is_realtime():
                log.info("control loop: %s", self.realtime)
            else:  # the loop runs, at normal priority: say so, and how to grant it
                log.warning("control loop: %s", self.realtime)
        try:
            self._open()
        except BaseException as exc:
            self._start_error = exc
            self._dispatch(self.clock.now(), Closed())
            self._ready.set()
            return
        self._ready.set()
        next_t = self.clock.now()
        self._last_tick_start = next_t
        try:
            while not self._stop.is_set():
                start = self.clock.now()
                self._last_period = start - self._last_tick_start
                self._last_tick_start = start
                self._periods[self._seq % self._periods.size] = self._last_period
                self._tick(start)
                self._last_work = self.clock.now() - start
                if self._seq % max(int(1.0 / self.period_s), 1) == 0:
                    # After the tick, in its slack: the percentiles of a minute of periods
                    # take 0.1-0.3 ms, which before the tick made every hundredth one late
                    # (the loop's whole jitter p99 in its own process, bench_server).
                    window = self._periods[self._periods > 0.0]
                    if window.size > 10:
                        p50, p99 = np.percentile(window, [50, 99])
                        self._period_stats = (float(p50), float(p99), float(window.max()))
                next_t += self.period_s
                if self._last_work > self.period_s:
                    self._overruns += 1
                    self._consecutive_overruns += 1
                    if self._consecutive_overruns == self._overrun_limit:
                        self._alarm(
                            AlarmKind.WATCHDOG,
                            "loop",
                            f"{self._overrun_limit} control periods overran in a row",
                            Severity.CRITICAL,
                        )
                        self._protective_stop("watchdog: the loop overran its period")
                    if self.clock.now() > next_t:
                        next_t = self.clock.now()  # skip missed periods, don't burst
                else:
                    self._consecutive_overruns = 0
                self.clock.sleep_until(next_t)
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        """Park if torque is on, then close (torque off)."""
        try:
            if self._park_on_shutdown and self._state not in (
                LoopState.ESTOPPED,
                LoopState.STOPPED,
            ):
                deadline = self.clock.now() + 10.0
                self._estop("console shutting down: parking before torque off")
                while self._state is LoopState.ESTOP_PARKING and self.clock.now() < deadline:
                    t = self.clock.now()
                    self._tick(t)
                    if self._consecutive_comm >= self._comm_failure_limit:
                        # No bus, no park: the servos keep their last Goal Torque and
                        # nothing can reach them; waiting out the deadline helps no one.
                        log.error("parking at shutdown abandoned: the bus does not answer")
                        break
                    self.clock.sleep_until(t + self.period_s)
        except Exception:
            log.exception("parking at shutdown failed")
        finally:
            try:
                self.backend.close()
            except Exception:
                log.exception("closing the backend")
            self._dispatch(self.clock.now(), Closed())
            self._torque_on = False
            self._publish(self.clock.now(), None, None)

    def _tick(self, t: float) -> None:
        try:
            self._drain_commands(t)
            self._take_plan(t)
            self._carriage_tick(t)
            try:
                reading = self.backend.read()
                _check_finite(reading)
            except CommunicationError as exc:
                self._read_failed(t, exc)
                return
            self._last_reading = reading
            self._torque_on = bool(reading.torque_enabled)
            self._blockers = servo_blockers(reading)
            self._bus_error = ""
            if self._consecutive_comm:
                self.alarms.clear(AlarmKind.COMMUNICATION, "bus", t)
            self._consecutive_comm = 0
            changed = self.alarms.update_from_reading(t, reading)
            if any(a.kind == AlarmKind.SERVO_SHUTDOWN and a.active for a in changed) and (
                self._state is LoopState.RUNNING
            ):
                names = ", ".join(a.source for a in changed if a.kind == AlarmKind.SERVO_SHUTDOWN)
                self._protective_stop(f"servo shutdown on {names} (limp; the other joints hold)")
            self._joint2_pair(t, reading, changed)
            for a in changed:
                self._event({"type": "alarm", **self.alarms.to_dict(a)})
            self._collision_alarms(t)
            diag = self._control(t, reading)
            self._publish(t, reading, diag)
            if self._error_log is not None:
                self._log_error_summary(t, final=True)
        except Exception as exc:
            self._log_tick_error(t, exc)
            self._fault(t, exc)

    def _log_tick_error(self, t: float, exc: BaseException) -> None:
        """The first occurrence of an error with its traceback; repeats only counted
        and summarised every :data:`ERROR_LOG_PERIOD_S` (a fault repeating every tick
        must not write a traceback 100 times a second)."""
        text = f"{type(exc).__name__}: {exc}"
        if self._error_log is None or self._error_log[0] != text:
            if self._error_log is not None:
                self._log_error_summary(t, final=True)
            log.error("control loop tick failed", exc_info=exc)
            self._error_log = (text, t, 0)
            return
        first, count = self._error_log[1], self._error_log[2] + 1
        self._error_log = (text, first, count)
        if t - first >= ERROR_LOG_PERIOD_S:
            self._log_error_summary(t, final=False)

    def _log_error_summary(self, t: float, *, final: bool) -> None:
        assert self._error_log is not None
        text, first, count = self._error_log
        if count:
            log.error(
                "control loop tick failed %d more times in %.1f s: %s", count, t - first, text
            )
        self._error_log = None if final else (text, t, 0)

    def _control(self, t: float, reading: JointReading) -> Diagnostics | None:
        state = _state(reading)
        hold = self._safety.hold
        if hold is Hold.TORQUE_OFF:
            return None
        if hold is Hold.JOINT_HOLD:
            # A fault, or a park that did not arrive: hold where the arm is with a joint
            # spring and gravity, torque on (a brakeless arm with its torque off falls).
            assert isinstance(self._plan, _JointHold)
            self._plan = self._joint_hold(state, self._plan)
            return None
        if hold is Hold.HANDOVER:
            self._handover_tick(t, state)
            return None
        if hold is Hold.PARK:
            self._walk_tick(t, state)
            return None
        if self._rest is not None:
            self._rest_tick(t, state)
            return None
        assert self._memory is not None
        if self._target is not None:
            self.joint2.cancel_relief()  # a new setpoint: the operator's call
        override = self.joint2.command(state, self._gains.torque_limit_nm)
        if override is not None:
            self._send(override)
            return None
        if self.joint2.take_handback():
            self._memory = initial_memory(self.arm, self._data, state)
        if (
            self._gains.avoidance_enabled
            and self.obstacles is None
            and not self._warned_no_obstacles
        ):
            log.warning("avoidance is enabled in the gains but the loop has no obstacle model")
            self._warned_no_obstacles = True
        command, self._memory, diag = step(
            self.arm, self._data, state, self._target, self._gains, self._memory, self.obstacles
        )
        if self._target is not None:
            plan = self._target.plan
            self._escape = None if plan is None else (plan, self._memory)
        # Holding after a planned setpoint (cleared, stalled, released), the arm is still on
        # that plan's ground: its escape route and the law's memory on it are kept.
        if self._stall_hold and diag.transition is not None:
            # The hold that follows a stall verdict: the timeline already says why.
            diag = replace(diag, transition=None)
        if diag.transition is not None:
            self._transitions.append(diag.transition)
            self._event(
                {
                    "type": "stage",
                    "stage": diag.transition.stage.value,
                    "t_s": diag.transition.t_s,
                    "reason": diag.transition.reason,
                }
            )
        self._send(command)
        if self._target is not None and self._state is LoopState.RUNNING:
            self._judge(t, state, diag)
        return diag

    def _judge(self, t: float, state: ArmState, diag: Diagnostics) -> None:
        """The stall verdict (:mod:`controller.stall`): give up on a setpoint that the
        error stopped approaching, hold the pose, and say why."""
        assert self._memory is not None and self._target is not None
        self._stall, verdict = stall_step(
            self._stall_config,
            self._stall,
            t,
            diag,
            state.q_rad,
            self.arm.q_min_rad,
            self.arm.q_max_rad,
            self._gains.torque_limit_nm,
            integral_clamped=integral_clamped(self._gains, self._memory),
        )
        if verdict is None:
            return
        target = self._target
        reading = self._last_reading
        if self.planner is not None and not self._replanned and reading is not None:
            # Plan once more from where the arm stopped (on another goal branch when the
            # cause is the branch's: a joint limit or an obstacle), then give up.
            self._replanned = True
            other_branch = target.plan is not None and verdict.cause in (
                StallCause.JOINT_LIMIT,
                StallCause.OBSTACLE_REPULSION,
            )
            exclude = (target.plan.goal.branch,) if other_branch and target.plan else ()
            self._target = None  # the law holds while the planner works
            self._stage_change(
                t,
                Stage.HOLD,
                f"stalled ({verdict.cause.value}): {verdict.detail}; planning again from here"
                + (f", avoiding branch {exclude[0]}" if exclude else ""),
            )
            assert self._setpoint_id is not None
            self._request_plan(
                t,
                target,
                self._setpoint_id,
                "replan",
                reading.q_rad,
                exclude_branches=exclude,
                verdict=verdict,
            )
            return
        self._give_up(t, verdict, target)

    def _give_up(
        self, t: float, verdict: StallVerdict, target: Target, replan_failed: str | None = None
    ) -> None:
        """The stall verdict: hold here, say why, raise the stall alarm."""
        detail = verdict.detail
        if replan_failed is not None:
            detail += f"; replanning from there found no path ({replan_failed})"
            verdict = replace(verdict, detail=detail)
        self._stalled = {
            "setpoint_id": self._setpoint_id,
            "wall": target.wall,
            "u_m": target.u_m,
            "v_m": target.v_m,
            **verdict.to_dict(),
        }
        reason = f"stalled ({verdict.cause.value}): {detail}; holding here"
        self._target = None  # the law fades its task torque into a hold of this pose
        self._stall_hold = True
        self._transitions.append(Transition(stage=Stage.STALLED, t_s=t, reason=reason))
        self._event({"type": "stage", "stage": Stage.STALLED.value, "t_s": t, "reason": reason})
        self._event({"type": "verdict", "outcome": "stalled", **self._stalled})
        self._alarm(
            AlarmKind.STALL,
            "setpoint",
            f"setpoint {self._setpoint_id} ({target.wall} {target.u_m:.2f}, {target.v_m:.2f}) "
            f"not reachable from here: {detail}. The arm holds; send another point",
            Severity.WARNING,
        )

    def _clear_verdict(self, t: float) -> None:
        self._stall = StallMemory()
        self._stall_hold = False
        if self._stalled is not None:
            self._stalled = None
            cleared = self.alarms.clear(AlarmKind.STALL, "setpoint", t)
            if cleared is not None:
                self._event({"type": "alarm", **self.alarms.to_dict(cleared)})

    def _collision_alarms(self, t: float) -> None:
        """Collisions the simulator reports (a real arm has no such sensor)."""
        if self._sim is None:
            return
        now = {f"{c.link}/{c.obstacle}": c for c in self._sim.collisions}
        for source, c in now.items():
            if source not in self._colliding:
                self._alarm(
                    AlarmKind.COLLISION,
                    source,
                    f"{c.link} hit {c.obstacle} ({c.depth_m * 1000:.0f} mm deep)",
                    Severity.CRITICAL,
                )
        for source in self._colliding - now.keys():
            self.alarms.clear(AlarmKind.COLLISION, source, t)
        self._colliding = set(now)

    def _joint2_pair(self, t: float, reading: JointReading, changed: list[Alarm]) -> None:
        """Joint 2's servo pair (:mod:`server.degraded`): an early warning stops the
        approach, a lost servo changes the command map and folds the arm; the alarm says
        what is held and what to do."""
        notice = self.joint2.observe(
            t,
            reading,
            changed,
            latched=self._latched(),
            may_move=self._safety.hold is Hold.LAW and self._torque_on,
        )
        if notice is None:
            return
        if notice.drop_target and self._target is not None:
            self._target, self._setpoint_id = None, None
            self._clear_verdict(t)
            self._stage_change(t, Stage.HOLD, "approach stopped: a J2 servo warms toward 80 °C")
        if notice.drop_target:
            self._drop_pending("a J2 servo warms toward 80 °C")
        if notice.message:
            severity = Severity.CRITICAL if notice.critical else Severity.WARNING
            self._alarm(AlarmKind.JOINT2, "J2 pair", notice.message, severity)
        elif (cleared := self.alarms.clear(AlarmKind.JOINT2, "J2 pair", t)) is not None:
            self._event({"type": "alarm", **self.alarms.to_dict(cleared)})

    def _joint_hold(self, state: ArmState, plan: _JointHold) -> _JointHold:
        """One tick of a joint hold (the park move toward the pose it is already at)."""
        if plan.q_rad is None or plan.memory is None:
            plan = _JointHold(q_rad=np.array(state.q_rad), memory=start_park(state))
        assert plan.q_rad is not None and plan.memory is not None
        command, memory, _ = park_step(
            self.arm,
            self._data,
            state,
            plan.q_rad,
            self._park_gains,
            plan.memory,
            self._gains.torque_limit_nm,
        )
        self._send(command)
        return replace(plan, memory=memory)

    def _handover_tick(self, t: float, state: ArmState) -> None:
        """E-stop while latched: the magnet stays on while the torque fades from the
        law's last command to a joint hold of the measured pose; then the magnet lets go
        and the park walks from where the arm is."""
        plan = self._plan
        assert isinstance(plan, _Handover)
        hold = plan.hold
        if hold.q_rad is None or hold.memory is None:
            hold = _JointHold(q_rad=np.array(state.q_rad), memory=start_park(state))
        assert hold.q_rad is not None and hold.memory is not None
        command, memory, _ = park_step(
            self.arm,
            self._data,
            state,
            hold.q_rad,
            self._park_gains,
            hold.memory,
            self._gains.torque_limit_nm,
            plan.feedforward_nm,
        )
        self._plan = replace(plan, hold=replace(hold, memory=memory))
        if self._escape is not None:
            # The magnet still pulls the arm along the leg onto the wall (an e-stop just
            # after the compliant stage began): that too is travelled ground, and the
            # walk's retreat starts from where the pull left the arm.
            followed, law_memory = self._escape
            leg = extend_leg(law_memory.leg_q_rad, np.asarray(state.q_rad), self._gains.path)
            if leg is not law_memory.leg_q_rad:
                self._escape = (followed, replace(law_memory, leg_q_rad=leg))
        k = min(max((t - plan.t0_s) / ESTOP_LATCHED_HANDOVER_S, 0.0), 1.0)
        done = k >= 1.0
        self._send(
            ControlCommand(
                torque_nm=(1.0 - k) * plan.tau_from_nm + k * command.torque_nm,
                q6_goal_rad=command.q6_goal_rad,
                magnet_on=not done,
            )
        )
        self._park_info = _park_info("handover", self._park_q, state.q_rad, travel_rad=0.0)
        if done:
            self._dispatch(t, HandoverDone())

    def _walk_tick(self, t: float, state: ArmState) -> None:
        """One tick of the e-stop's park: walk, and tell the state machine when it arrived
        or is overdue."""
        plan = self._plan
        assert isinstance(plan, _Walk)
        if plan.memory is None:
            started = self._start_walk(t, state, plan)
            if started is None:
                return
            plan = started
        elif t > plan.deadline_s:
            assert plan.goal_q_rad is not None
            off = np.abs(np.asarray(state.q_rad) - plan.goal_q_rad)
            worst = int(np.argmax(off))
            self._dispatch(t, ParkOverdue(joint=f"J{worst + 1}", short_deg=np.degrees(off[worst])))
            return
        assert plan.memory is not None
        feedforward = None
        if plan.feedforward_nm is not None:
            k = 1.0 - (t - plan.fade_from_s) / ESTOP_FEEDFORWARD_FADE_S
            feedforward = plan.feedforward_nm * k if k > 0.0 else None
        command, memory, parked = park_step(
            self.arm,
            self._data,
            state,
            self._park_q,
            self._park_gains,
            plan.memory,
            self._gains.torque_limit_nm,
            feedforward,
        )
        self._plan = replace(plan, memory=memory)
        self._send(command)
        assert plan.goal_q_rad is not None
        self._park_info = _park_info("walking", plan.goal_q_rad, state.q_rad, plan.travel_rad)
        if memory.route is not None:
            # Along a route the distance to its end is not monotonic (it goes round things):
            # the progress is the route's own clock.
            self._park_info["progress"] = round(memory.route_progress, 3)
        if parked and plan.route_parks:
            self._dispatch(t, Parked())
        elif parked:
            where = (
                "the start of the planned path"
                if plan.route_kind == "transit_back"
                else "the pre-pose in front of the wall"
            )
            self._dispatch(
                t,
                ParkHeld(
                    reason=f"retreated along the planned path to {where}; the plan has no "
                    "collision-free path from there to the rest pose"
                ),
            )

    def _start_walk(self, t: float, state: ArmState, plan: _Walk) -> _Walk | None:
        """The walk's first tick: along the escape route of the last planned setpoint if
        there was one (the e-stop never waits for a planner: that route was planned with
        the setpoint), else straight to the rest pose; ``None`` (and a hold) when a plan
        was followed but the arm is on none of its checked ground."""
        walk = self._walk_plan(t, state, plan)
        if isinstance(walk, str):
            self._dispatch(t, ParkHeld(reason=walk))
            return None
        return walk

    def _walk_plan(self, t: float, state: ArmState, plan: _Walk) -> _Walk | str:
        """:meth:`_start_walk`'s walk, or why there is none."""
        q = np.asarray(state.q_rad, dtype=np.float64)
        if self._escape is None:
            travel = float(np.abs(self._park_q - q).max())
            return replace(
                plan,
                memory=start_park(state),
                travel_rad=travel,
                deadline_s=t + travel / self._park_gains.speed_rad_s + PARK_SETTLE_MARGIN_S,
                fade_from_s=t,
                goal_q_rad=self._park_q,
            )
        followed, memory = self._escape
        route = escape_route(q, followed, memory, gains=self._park_gains, q_park_rad=self._park_q)
        if route is None:
            return (
                "the arm is on none of the planned setpoint's checked paths, so "
                "no collision-free park route is known from here"
            )
        park_memory = start_route(state, route.path, self._park_gains)
        goal = np.array(route.path.q_end_rad)
        duration = park_memory.route_remaining_s  # the start blend and the slow-down included
        log.info("park along the %s route (%.1f s)", route.kind, duration)
        return replace(
            plan,
            memory=park_memory,
            travel_rad=float(np.abs(goal - q).max()),
            deadline_s=t + duration + PARK_SETTLE_MARGIN_S,
            fade_from_s=t,
            goal_q_rad=goal,
            route_kind=route.kind,
            route_parks=route.parks,
        )

    # --- the safety state machine (server/safety.py) decides; this carries it out ------------

    def _dispatch(self, t: float, event: Event, reading: JointReading | None = None) -> None:
        """Feed one event to :func:`server.safety.transition` and carry out its actions."""
        self._safety, actions = transition(self._safety, event)
        if self._safety.hold is Hold.LAW or self._safety.hold is Hold.TORQUE_OFF:
            self._plan = None
        if self._safety.hold is not Hold.LAW:
            self._rest = None
        elif isinstance(event, StopAsked) and isinstance(self._rest, _Walk):
            self._rest = _JointHold()  # a protective stop holds: the park stops where it is
        if self._safety.state is not LoopState.ESTOP_PARKING:
            self._park_info = None
        for action in actions:
            self._act(t, action, reading)

    def _act(self, t: float, action: Action, reading: JointReading | None) -> None:
        if isinstance(action, RaiseAlarm):
            self._alarm(action.kind, action.source, action.message, action.severity)
        elif isinstance(action, ClearStopAlarms):
            for kind, source in (
                (AlarmKind.PROTECTIVE_STOP, "loop"),
                (AlarmKind.ESTOP, "operator"),
                (AlarmKind.ESTOP, "park"),
                (AlarmKind.CONTROLLER_FAULT, "loop"),
            ):
                self.alarms.clear(kind, source, t)
        elif isinstance(action, DropSetpoint):
            self._target, self._setpoint_id = None, None
            self._clear_verdict(t)
            self._drop_pending(f"the loop stopped: {self._safety.reason}")
        elif isinstance(action, ReseedHold):
            assert reading is not None, "a re-seed needs the measured pose"
            self._memory = initial_memory(self.arm, self._data, _state(reading))
            self._magnet = bool(reading.magnet_on)
            self._rest = None
            self._stage_change(t, Stage.HOLD, self._safety.reason)
        elif isinstance(action, LawStops):
            if self._memory is not None and self._memory.stage is not Stage.HOLD:
                self._memory = replace(self._memory, stage=Stage.HOLD, target=None, t_stage_s=t)
                self._stage_change(t, Stage.HOLD, action.reason)
        elif isinstance(action, StartHandover):
            assert self._last_command is not None and self._memory is not None
            self._plan = _Handover(
                t0_s=t,
                tau_from_nm=np.array(self._last_command.torque_nm),
                feedforward_nm=np.array(self._memory.constant_nm),
            )
        elif isinstance(action, StartPark):
            carried = self._plan.feedforward_nm if isinstance(self._plan, _Handover) else None
            self._plan = _Walk(feedforward_nm=carried)
        elif isinstance(action, CaptureJointHold):
            self._plan = _JointHold()
        elif isinstance(action, TorqueOff):
            self.backend.disable_torque()
            self._torque_on = False
        elif isinstance(action, TorqueOn):
            self.backend.enable_torque()
            self._torque_on = True
        elif isinstance(action, Reject):
            self._reject(action.command, action.reason)
        elif isinstance(action, Announce):
            self._event(
                {"type": "loop", "state": self._safety.state.value, "reason": self._safety.reason}
            )

    def _stage_change(self, t: float, stage: Stage, reason: str) -> None:
        self._transitions.append(Transition(stage=stage, t_s=t, reason=reason))
        self._event({"type": "stage", "stage": stage.value, "t_s": t, "reason": reason})

    def _latched(self) -> bool:
        """The magnet holds the tool on the wall in the compliant stage."""
        return (
            self._magnet
            and self._memory is not None
            and self._memory.stage is Stage.COMPLIANT
            and self._last_command is not None
        )

    def _send(self, command: ControlCommand) -> None:
        self._last_command = command
        if command.magnet_on != self._magnet:
            self.backend.set_magnet(command.magnet_on)
            self._magnet = command.magnet_on
        self.backend.write(
            JointCommand(
                torque_nm=self.joint2.shape(command.torque_nm)[:5],
                q6_goal_rad=command.q6_goal_rad,
                joint2_master_share=self.joint2.master_share,
            )
        )

    # --- commands --------------------------------------------------------------------------------

    def _drain_commands(self, t: float) -> None:
        while True:
            try:
                command = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                self._apply(t, command)
            except CommunicationError as exc:
                # A command that reads or writes the bus (resume, recover) and finds it
                # gone is refused; the loop itself goes on (the tick's read decides).
                self._event(
                    {
                        "type": "rejected",
                        "command": _VERBS.get(type(command), type(command).__name__.lower()),
                        "reason": f"the bus did not answer ({exc}); check it and try again",
                    }
                )

    def _apply(self, t: float, command: Command) -> None:
        moving_allowed = self._state is LoopState.RUNNING
        if isinstance(command, SetTarget):
            refusal = (
                f"loop is {self._state.value}: resume first"
                if not moving_allowed
                else _blocked_text(self._blockers)
            )
            if not refusal and self._carriage_moving:
                refusal = "the carriage is moving: the arm stays parked until it stands"
            if (
                not refusal
                and command.carriage_m is not None
                and self.mount is not None
                and abs(command.carriage_m - self.mount.carriage_m) > 1e-6
            ):
                refusal = (
                    f"the setpoint was checked at carriage {command.carriage_m:.2f} m but the "
                    f"carriage stands at {self.mount.carriage_m:.2f} m: send it again"
                )
            if refusal:
                self._event(
                    {
                        "type": "rejected",
                        "command": "setpoint",
                        "setpoint_id": command.setpoint_id,
                        "reason": refusal,
                    }
                )
                return
            self._clear_verdict(t)
            self._drop_pending("a new setpoint came")
            self._replanned = False
            self._leave_rest()
            self._pursue(t, command.target, command.setpoint_id)
        elif isinstance(command, ClearTarget):
            self._clear_verdict(t)
            self._drop_pending("the setpoint was cleared")
            self._target, self._setpoint_id = None, None
        elif isinstance(command, ProtectiveStop):
            self._protective_stop(command.reason)
        elif isinstance(command, EmergencyStop):
            self._estop(command.reason)
        elif isinstance(command, Resume):
            if self._carriage_moving:
                self._reject("resume", "the carriage is moving: resume once it stands")
            else:
                self._resume(t)
        elif isinstance(command, Park):
            self._park(t)
        elif isinstance(command, MoveCarriage):
            self._move_carriage(t, command.position_m)
        elif isinstance(command, ConfirmCarriage):
            if self._drive is None:
                self._reject("carriage", "this console has no carriage drive")
            else:
                try:
                    self._drive.confirm(command.position_m)
                except CarriageError as exc:
                    self._reject("carriage", str(exc))
        elif isinstance(command, ReleaseLatch):
            if self._memory is not None and self._memory.stage is Stage.COMPLIANT:
                self._memory, transition = release(self._memory, t, command.by)
                self._transitions.append(transition)
                self._event(
                    {
                        "type": "stage",
                        "stage": transition.stage.value,
                        "t_s": t,
                        "reason": transition.reason,
                    }
                )
        elif isinstance(command, SetGains):
            self._gains = command.gains
        elif isinstance(command, AckAlarm):
            try:
                alarm = self.alarms.ack(command.alarm_id, t)
                self._event({"type": "alarm", **self.alarms.to_dict(alarm)})
            except KeyError:
                self._event(
                    {"type": "rejected", "command": "ack", "reason": f"no alarm {command.alarm_id}"}
                )
        elif isinstance(command, AckAllAlarms):
            for alarm in self.alarms.ack_all(t):
                self._event({"type": "alarm", **self.alarms.to_dict(alarm)})
        elif isinstance(command, ExternalAlarm):
            if command.active:
                self._alarm(command.kind, command.source, command.message, command.severity)
            else:
                cleared = self.alarms.clear(command.kind, command.source, t)
                if cleared is not None:
                    self._event({"type": "alarm", **self.alarms.to_dict(cleared)})
        elif isinstance(command, RecoverServo):
            self._recover(t, command.servo)
        elif isinstance(command, InjectFault):
            try:
                self._inject(command)
            except ValueError as exc:  # out of the simulator's physical range
                self._reject("inject", str(exc))

    # --- global planning ----------------------------------------------------------------------

    def _pursue(self, t: float, target: Target, setpoint_id: str) -> None:
        """Pursue ``target``: at once if there is no planner or its plan starts where the
        arm is; otherwise hold and plan from the measured pose first."""
        reading = self._last_reading
        if self.planner is None or (
            reading is not None and plan_starts_near(target, reading.q_rad)
        ):
            self._target, self._setpoint_id = target, setpoint_id
            return
        if reading is None:
            self._reject(
                "setpoint",
                "no joint reading to plan from yet; send it again",
                setpoint_id=setpoint_id,
            )
            return
        self._target, self._setpoint_id = None, setpoint_id  # the law holds meanwhile
        self._request_plan(t, target, setpoint_id, "setpoint", reading.q_rad)

    def _request_plan(
        self,
        t: float,
        target: Target,
        setpoint_id: str,
        purpose: str,
        q_rad: npt.ArrayLike,
        *,
        exclude_branches: tuple[str, ...] = (),
        verdict: StallVerdict | None = None,
    ) -> None:
        assert self.planner is not None
        bare = replace(target, plan=None)
        try:
            future = self.planner.submit(bare, q_rad, exclude_branches=exclude_branches)
        except RuntimeError as exc:  # the planner is closed: the console is shutting down
            self._reject("setpoint", f"no planner: {exc}", setpoint_id=setpoint_id)
            return
        self._pending = _PendingPlan(
            future=future,
            target=bare,
            setpoint_id=setpoint_id,
            purpose=purpose,
            t_s=t,
            verdict=verdict,
        )
        self._event(
            {
                "type": "plan",
                "outcome": "planning",
                **self._pending.about(),
                "reason": "planning a collision-free path from the measured pose",
            }
        )

    def _drop_pending(self, why: str) -> None:
        pending, self._pending = self._pending, None
        if pending is None:
            return
        pending.future.cancel()  # if it has not started; else its answer is dropped
        self._event({"type": "plan", "outcome": "dropped", **pending.about(), "reason": why})

    def _take_plan(self, t: float) -> None:
        """Start the planned setpoint once its plan is ready (polled every tick; never
        waits), or give the verdict when there is none."""
        pending = self._pending
        if pending is None or not pending.future.done():
            return
        self._pending = None
        where = pending.about()
        try:
            planned = pending.future.result()
        except UnreachableTargetError as exc:
            self._event({"type": "plan", "outcome": "failed", **where, "reason": str(exc)})
            if pending.purpose == "replan":
                assert pending.verdict is not None
                self._give_up(t, pending.verdict, pending.target, replan_failed=str(exc))
            else:
                self._setpoint_id = None
                # The joint-2 guard's refusal is of paths that are collision-free.
                guard = "one J2 servo could hold" in exc.reason
                self._reject(
                    "setpoint",
                    str(exc) if guard else f"no collision-free path: {exc}",
                    setpoint_id=pending.setpoint_id,
                    kind="no_plan",
                )
            return
        except Exception as exc:  # a planner bug: refuse the setpoint, keep the loop
            log.exception("planning failed")
            self._event({"type": "plan", "outcome": "failed", **where, "reason": repr(exc)})
            self._setpoint_id = None
            self._reject(
                "setpoint",
                f"the planner failed ({exc!r}); the arm holds",
                setpoint_id=pending.setpoint_id,
                kind="no_plan",
            )
            return
        reading = self._last_reading
        if self._state is not LoopState.RUNNING:
            return  # a stop came meanwhile (it dropped the request already)
        if reading is not None and not plan_starts_near(planned, reading.q_rad):
            # The arm moved while the planner worked (a hold settling): plan again from here.
            if pending.attempts >= MAX_PLAN_ATTEMPTS and pending.verdict is not None:
                self._give_up(t, pending.verdict, pending.target, replan_failed="it kept moving")
                return
            if pending.attempts >= MAX_PLAN_ATTEMPTS:
                self._setpoint_id = None
                self._reject(
                    "setpoint",
                    f"the arm kept moving while {MAX_PLAN_ATTEMPTS} plans were made from it "
                    "(each plan's start was left before it was ready); let it settle and send "
                    "the setpoint again",
                    setpoint_id=pending.setpoint_id,
                    kind="no_plan",
                )
                return
            self._request_plan(
                t,
                pending.target,
                pending.setpoint_id,
                pending.purpose,
                reading.q_rad,
                verdict=pending.verdict,
            )
            if self._pending is not None:
                self._pending.attempts = pending.attempts + 1
            return
        assert planned.plan is not None
        self._event(
            {
                "type": "plan",
                "outcome": "planned",
                **where,
                "reason": f"{planned.plan.planner}, branch {planned.plan.goal.branch}",
                "plan": planned.plan.summary(),
            }
        )
        if pending.purpose == "replan":
            self._stall = StallMemory()
            self._stall_hold = False
        self._target, self._setpoint_id = planned, pending.setpoint_id

    # --- the park for a carriage move, and the carriage -----------------------------------------

    def _park(self, t: float) -> None:
        """:class:`Park`: drop the setpoint, walk to the rest pose, hold there."""
        if self._state is LoopState.ESTOPPED and self._safety.hold is Hold.TORQUE_OFF:
            return  # parked by the e-stop already
        if self._state is not LoopState.RUNNING:
            self._reject("park", f"loop is {self._state.value}: resume first")
            return
        if self._latched():
            self._reject("park", "latched on the wall: release the latch first")
            return
        if self._rest is not None:
            return
        self._clear_verdict(t)
        self._drop_pending("the arm is parking")
        self._target, self._setpoint_id = None, None
        self._rest = _Walk()
        self._stage_change(t, Stage.HOLD, "parking: walking to the rest pose")

    def _leave_rest(self) -> None:
        """A setpoint after a park: the law takes over from the measured pose."""
        if self._rest is None:
            return
        self._rest = None
        if self._last_reading is not None:
            self._memory = initial_memory(self.arm, self._data, _state(self._last_reading))

    def _rest_tick(self, t: float, state: ArmState) -> None:
        """One tick of the park asked for while running: the e-stop's walk (along the last
        plan's checked route if there was one), then a joint hold at the rest pose."""
        plan = self._rest
        if isinstance(plan, _JointHold):
            self._rest = self._joint_hold(state, plan)
            return
        assert isinstance(plan, _Walk)
        if plan.memory is None:
            walk = self._walk_plan(t, state, plan)
            if isinstance(walk, str):
                self._reject("park", f"cannot park: {walk}; holding here")
                self._rest = _JointHold()
                return
            plan = walk
        elif t > plan.deadline_s:
            self._reject("park", "the park did not arrive in time (blocked?); holding here")
            self._rest = _JointHold()
            return
        assert plan.memory is not None
        command, memory, parked = park_step(
            self.arm,
            self._data,
            state,
            self._park_q,
            self._park_gains,
            plan.memory,
            self._gains.torque_limit_nm,
        )
        self._send(command)
        if parked and not plan.route_parks:
            self._reject(
                "park",
                "retreated along the planned path; it has no collision-free path from there "
                "to the rest pose: holding here",
            )
        self._rest = _JointHold() if parked else replace(plan, memory=memory)

    def _unparked(self) -> str:
        """Why the carriage may not move now (``""``: the arm is parked, the magnet off)."""
        reading = self._last_reading
        if reading is None:
            return "no joint reading yet"
        if self._magnet or bool(reading.magnet_on):
            return "the magnet is on: release the latch and park the arm first"
        if self._target is not None or self._pending is not None:
            return "a setpoint is pursued: park the arm first"
        state, hold = self._state, self._safety.hold
        if state is LoopState.ESTOPPED and hold is Hold.TORQUE_OFF:
            pass  # the e-stop parked the arm
        elif state in (LoopState.RUNNING, LoopState.PROTECTIVE_STOP):
            if not isinstance(self._rest, _JointHold):
                return "the arm is not parked: park it first"
        else:
            return f"the loop is {state.value}: the carriage moves only with the arm parked"
        off = np.abs(np.asarray(reading.q_rad) - self._park_q)
        if float(off.max()) > CARRIAGE_PARK_TOLERANCE_RAD:
            worst = int(np.argmax(off))
            return (
                f"the arm is not at the rest pose (J{worst + 1} "
                f"{np.degrees(off[worst]):.0f}° off): park it first"
            )
        return ""

    def _move_carriage(self, t: float, position_m: float) -> None:
        if self._drive is None or self._tank is None:
            self._reject("carriage", "this console has no carriage drive")
            return
        if self._carriage_moving:
            self._reject("carriage", "the carriage is already moving")
            return
        why = self._unparked()
        if why:
            self._reject("carriage", f"the carriage cannot move: {why}")
            return
        try:
            self._drive.start(position_m, t)
        except CarriageError as exc:
            self._reject("carriage", str(exc))
            return
        self._carriage_moving = True
        self._carriage_status = self._drive.poll(t)

    def _carriage_tick(self, t: float) -> None:
        """Poll the drive; once the carriage stands after a move, re-mount everything at the
        new stop. A move that finds the arm unparked (it cannot, by the refusals above)
        stops the carriage and the arm."""
        if self._drive is None:
            return
        status = self._drive.poll(t)
        why = self._unparked() if self._carriage_moving and status.moving else ""
        if why and self._state is LoopState.RUNNING:
            self._drive.halt(t)
            self._protective_stop(f"the arm left its park while the carriage moved: {why}")
            status = self._drive.poll(t)
        self._carriage_status = status
        if self._carriage_moving and not status.moving:
            self._carriage_moving = False
            self._remount(t, status.position_m)

    def _remount(self, t: float, carriage_m: float) -> None:
        """The arm's mounting at ``carriage_m``: the model, the obstacles, the planner's
        collision model; the simulator's base moved with its drive."""
        assert self._tank is not None
        if self.mount is not None and abs(self.mount.carriage_m - carriage_m) < 1e-9:
            return
        mount = mount_at(self._tank, self.arm, carriage_m)
        self.arm = mount.arm
        self._data = mount.arm.create_data()
        if self._obstacles is not None:
            self._obstacles = mount.obstacles
        self._escape = None  # the last plan was checked at the old stop
        if self.planner is not None:
            self.planner.set_carriage(carriage_m)
        if self.joint2.collision is not None:
            # Joint 2's folds are proved at the new stop too (3.5 ms to build).
            from controller.collision import CollisionModel

            self.joint2.remount(mount.arm, CollisionModel.build(mount.arm, self._tank, carriage_m))
        if self._last_reading is not None:
            self._memory = initial_memory(self.arm, self._data, _state(self._last_reading))
        self.mount = mount
        log.info("carriage at %.3f m: model, obstacles and planner re-mounted", carriage_m)
        self._event({"type": "loop", "state": self._state.value, "reason": self._reason})

    def _carriage_info(self) -> dict[str, Any] | None:
        status = self._carriage_status
        if self._drive is None or status is None:
            return None
        return {
            "position_m": round(status.position_m, 4),
            "target_m": round(status.target_m, 4),
            "moving": self._carriage_moving,
            "awaiting": status.awaiting,
            "parked": not self._unparked(),
            "drive": self._drive.kind,
        }

    def _protective_stop(self, reason: str) -> None:
        if self._drive is not None and self._carriage_moving:
            self._drive.halt(self.clock.now())
        latched = self._memory is not None and self._memory.stage is Stage.COMPLIANT
        self._dispatch(self.clock.now(), StopAsked(reason=reason, latched=latched))

    def _estop(self, reason: str) -> None:
        if self._drive is not None and self._carriage_moving:
            self._drive.halt(self.clock.now())
        self._dispatch(self.clock.now(), EstopAsked(reason=reason, latched=self._latched()))

    def _resume(self, t: float) -> None:
        if self._state in (LoopState.RUNNING, LoopState.STOPPED, LoopState.STARTING):
            self._dispatch(t, ResumeAsked(blockers=(), latched=False))
            return
        reading = self.backend.read()
        _check_finite(reading)
        self._blockers = servo_blockers(reading)
        latched = (
            self._memory is not None
            and self._memory.stage is Stage.COMPLIANT
            and self._target is not None
            and bool(reading.magnet_on)
        )
        blockers = tuple(b.sentence for b in self._blockers)
        self._dispatch(t, ResumeAsked(blockers=blockers, latched=latched), reading)

    def _reject(self, command: str, reason: str, **extra: Any) -> None:
        self._event({"type": "rejected", "command": command, "reason": reason, **extra})

    def _recover(self, t: float, servo: int) -> None:
        if not 0 <= servo < len(SERVOS):
            self._reject("recover", f"no servo {servo} (bus order 0..{len(SERVOS) - 1})")
            return
        group = recover_group(servo)
        names = " and ".join(SERVOS[i].name for i in group)
        reading = self.backend.read()
        _check_finite(reading)
        causes = [c for i in group if (c := cause_present(reading, i)) is not None]
        if causes:
            reason = "; ".join(causes)
            self._event({"type": "recover", "servo": names, "outcome": "refused", "reason": reason})
            return
        # Both servos of joint 2 in the same tick: one alone would carry the whole joint
        # and overload again before the other is back.
        for i in group:
            self.backend.restore_torque_limit(i)
        after = self.backend.read()
        _check_finite(after)
        still = [SERVOS[i].name for i in group if after.torque_limit[i] <= 0.0]
        if still:
            self._event(
                {
                    "type": "recover",
                    "servo": names,
                    "outcome": "refused",
                    "reason": f"{', '.join(still)} still read Torque Limit 0 after the "
                    "rewrite: check the servo and its cable",
                }
            )
            return
        latched = (
            self._memory is not None
            and self._memory.stage is Stage.COMPLIANT
            and bool(after.magnet_on)
            and self._target is not None
        )
        if self._memory is not None and self._state is not LoopState.ESTOPPED and not latched:
            # The joint comes back where it sagged to: hold there, no jump.
            self._memory = initial_memory(self.arm, self._data, _state(after))
            self._target, self._setpoint_id = None, None
        self._blockers = servo_blockers(after)
        if isinstance(self._plan, _JointHold):
            self._plan = _JointHold()  # hold where the arm is now
        left = _blocked_text(self._blockers)
        self._event(
            {
                "type": "recover",
                "servo": names,
                "outcome": "done",
                "reason": "torque limit restored"
                + (f"; resume is still blocked: {left}" if left else "; you may resume"),
                "t_s": t,
            }
        )

    def _inject(self, command: InjectFault) -> None:
        sim = self._sim
        if sim is None:
            self._reject("inject", "fault injection exists on the simulator only")
            return
        if command.kind == "overload":
            sim.force_overload(command.servo)
        elif command.kind == "overheat":
            sim.set_temperature(command.servo, command.value or 85.0)
        elif command.kind == "voltage":
            sim.set_supply_voltage(command.value)

    # --- failures ------------------------------------------------------------------------------

    def _read_failed(self, t: float, exc: CommunicationError) -> None:
        self._bus_error = str(exc)
        self._blockers = servo_blockers(None, bus_error=self._bus_error)
        self._comm_failures += 1
        self._consecutive_comm += 1
        self._alarm(AlarmKind.COMMUNICATION, "bus", f"bus read failed: {exc}", Severity.WARNING)
        if self._consecutive_comm == self._comm_failure_limit:
            self._alarm(
                AlarmKind.BUS_FAULT,
                "bus",
                f"{self._comm_failure_limit} bus cycles failed in a row: the servos hold "
                "their last torque; check cable and power",
                Severity.CRITICAL,
            )
            self._protective_stop("bus failure")
        self._publish(t, None, None)

    def _fault(self, t: float, exc: BaseException) -> None:
        try:
            self._dispatch(t, ControllerFailed(text=f"{type(exc).__name__}: {exc}"))
            self._publish(t, None, None)
        except Exception:
            log.exception("publishing the fault")

    def _shown_stage(self) -> Stage:
        if self._memory is None:
            return Stage.HOLD
        if self._stall_hold and self._target is None:
            return Stage.STALLED
        return self._memory.stage

    def _options(self) -> dict[str, bool]:
        # Recomputed only when the gains are replaced (SetGains), not every tick.
        if self._options_gains is not self._gains:
            self._options_gains = self._gains
            self._options_cache = _options_of(self._gains, self.obstacles is not None)
        return self._options_cache

    def _alarm(self, kind: AlarmKind, source: str, message: str, severity: Severity) -> None:
        alarm = self.alarms.raise_alarm(self.clock.now(), kind, source, message, severity=severity)
        self._event({"type": "alarm", **self.alarms.to_dict(alarm)})

    def _event(self, record: dict[str, Any]) -> None:
        event = {"t_s": round(self.clock.now(), 3), **record}
        if __debug__:
            # Every event is one of the wire's models (server/wire.py): a made-up dict
            # fails here, where it is made, not in a client. (Rare: a few per second.)
            validate_event(event)
        self._shared.events.extend([event])

    def _publish(self, t: float, reading: JointReading | None, diag: Diagnostics | None) -> None:
        self._seq += 1
        collisions: tuple[dict[str, Any], ...] = ()
        if self._sim is not None:
            collisions = tuple(
                {"link": c.link, "obstacle": c.obstacle, "depth_m": round(c.depth_m, 4)}
                for c in self._sim.collisions
            )
        snapshot = Snapshot(
            seq=self._seq,
            t_s=t,
            wall_time=time.time(),
            state=self._state,
            reason=self._reason,
            reading=reading,
            diagnostics=diag,
            stage=self._shown_stage(),
            transitions=tuple(self._transitions),
            setpoint_id=self._setpoint_id,
            target=self._target,
            magnet_on=self._magnet,
            alarms=tuple(self.alarms.to_dict(a) for a in self.alarms.latched()),
            collisions=collisions,
            timing=Timing(
                period_s=self.period_s,
                last_period_s=self._last_period,
                last_work_s=self._last_work,
                cycles=self._seq,
                overruns=self._overruns,
                consecutive_overruns=self._consecutive_overruns,
                comm_failures=self._comm_failures,
                period_p50_s=self._period_stats[0],
                period_p99_s=self._period_stats[1],
                period_max_s=self._period_stats[2],
                sim_lag_s=float(getattr(self.clock, "lag_s", 0.0)),
            ),
            backend=self.backend_name,
            options=self._options(),
            resume_blockers=self._blockers,
            torque_on=self._torque_on,
            park=self._park_info,
            stalled=self._stalled,
            planning=None
            if self._pending is None
            else {**self._pending.about(), "since_s": round(self._pending.t_s, 3)},
            carriage_m=None if self.mount is None else self.mount.carriage_m,
            carriage=self._carriage_info(),
            joint2=self.joint2.status(),
        )
        self._shared.snapshot = snapshot
        for sink in self._sinks:
            try:
                sink(snapshot)
            except Exception:
                log.exception("snapshot sink failed")


def _options_of(gains: Gains, has_obstacles: bool) -> dict[str, bool]:
    return {
        "avoidance": gains.avoidance_enabled and has_obstacles,
        "avoidance_requested": gains.avoidance_enabled,
        "redundancy": gains.redundancy_enabled,
        "load_sharing": gains.load_sharing_enabled,
    }


#: The verb a ``rejected`` event names a command by (as the other refusals do).
_VERBS: dict[type, str] = {
    SetTarget: "setpoint",
    Resume: "resume",
    RecoverServo: "recover",
    InjectFault: "inject",
    AckAlarm: "ack",
    ReleaseLatch: "release",
    Park: "park",
    MoveCarriage: "carriage",
    ConfirmCarriage: "carriage",
}


def _park_info(
    phase: str, q_park_rad: FloatArray, q_rad: npt.ArrayLike, travel_rad: float
) -> dict[str, Any]:
    """The frame's ``park``: the phase, the progress over the travel, the farthest joint."""
    off = np.abs(q_park_rad - np.asarray(q_rad))
    worst = int(np.argmax(off))
    remaining = float(off[worst])
    progress = 0.0 if travel_rad <= 0.0 else min(max(1.0 - remaining / travel_rad, 0.0), 1.0)
    return {
        "phase": phase,
        "progress": round(progress, 3),
        "remaining_rad": round(remaining, 4),
        "worst_joint": f"J{worst + 1}",
    }


def _blocked_text(blockers: tuple[ServoBlocker, ...]) -> str:
    """The refusal for a command that would move the arm ("" when nothing blocks)."""
    if not blockers:
        return ""
    return "a servo cannot hold the arm: " + "; ".join(b.sentence for b in blockers)


_FINITE_FIELDS = ("q_rad", "dq_rad_s", "temperature_c", "voltage_v", "load", "torque_limit")


def _check_finite(reading: JointReading) -> None:
    """A reading with a non-finite value is a failed read (the controller must not see
    it); it clears by itself once the values are real numbers again."""
    # Every tick: one check of all the values; the field is looked for only on a failure.
    values = [getattr(reading, name) for name in _FINITE_FIELDS]
    if np.isfinite(np.concatenate(values)).all():
        return
    for name, v in zip(_FINITE_FIELDS, values, strict=True):
        if not np.isfinite(v).all():
            raise CommunicationError(f"the bus returned non-finite {name}: {v.tolist()}")


def _state(reading: JointReading) -> ArmState:
    return ArmState(t_s=reading.t_s, q_rad=np.asarray(reading.q_rad), dq_rad_s=reading.dq_rad_s)
