"""The alarm book: servo readings and reported events become latched, acknowledgeable alarms.

Pure logic: no threads, no I/O, no wall clock. The control-loop thread owns one
:class:`AlarmBook` and calls :meth:`AlarmBook.update_from_reading` every tick with
the reading's time; events found elsewhere (communication errors, collisions,
watchdog overruns, stops, controller exceptions) come in through
:meth:`AlarmBook.raise_alarm` and :meth:`AlarmBook.clear`. The book is not
thread-safe: other threads should read the alarms the loop publishes (they are
frozen), not call the book.

Intent (``shared/notes/safety.md`` §6 D): every servo error bit becomes an alarm
within one tick; a servo shutdown says which joint is limp and offers recovery
only once its cause has cleared and it has cooled; the temperature trend warns
before the servo's own 80 °C shutdown.

Rules:

* One alarm per ``(kind, source)`` while it is *latched*: latched means its
  condition is still present (``active``) or it has not been acknowledged. A
  repeat of a latched alarm updates it (``count`` goes up; a cleared one becomes
  active again); only after it is both cleared and acknowledged does the next
  occurrence get a new alarm with a new id.
* Alarms derived from readings (sources are servo labels, e.g. ``"J2 master"``,
  or ``"J2 master/status"`` for packet-error bits) are owned by the readings: they
  clear when the condition has been absent for ``clear_delay_s`` (bits) or falls
  ``hysteresis_c`` below its trigger (temperatures), so they do not chatter.
* Severity never drops while an alarm is latched (a repeat may escalate it).
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from types import MappingProxyType
from typing import Any

from hardware.backend import JointReading
from hardware.servos import MX_106, RECOVER_MARGIN_C, SERVOS, ServoError


class AlarmKind(StrEnum):
    """What an alarm is about."""

    OVERLOAD = "overload"
    OVERHEAT = "overheat"
    OVERHEAT_WARNING = "overheat_warning"
    VOLTAGE = "voltage"
    SERVO_SHUTDOWN = "servo_shutdown"
    COMMUNICATION = "communication"
    BUS_FAULT = "bus_fault"
    COLLISION = "collision"
    NEAR_COLLISION = "near_collision"
    WATCHDOG = "watchdog"
    ESTOP = "estop"
    PROTECTIVE_STOP = "protective_stop"
    CONTROLLER_FAULT = "controller_fault"
    RECORDER = "recorder"
    STALL = "stall"
    #: Joint 2's servo pair degraded: one servo warns or is lost (``server.degraded``).
    JOINT2 = "joint2"


class Severity(StrEnum):
    """How urgent an alarm is."""

    INFO = "info"
    WARNING = "warning"
    CRITICAL = "critical"


_RANK: Mapping[Severity, int] = MappingProxyType(
    {Severity.INFO: 0, Severity.WARNING: 1, Severity.CRITICAL: 2}
)

#: Severity used by :meth:`AlarmBook.raise_alarm` when the caller gives none.
DEFAULT_SEVERITY: Mapping[AlarmKind, Severity] = MappingProxyType(
    {
        AlarmKind.OVERLOAD: Severity.CRITICAL,
        AlarmKind.OVERHEAT: Severity.CRITICAL,
        AlarmKind.OVERHEAT_WARNING: Severity.WARNING,
        AlarmKind.VOLTAGE: Severity.WARNING,
        AlarmKind.SERVO_SHUTDOWN: Severity.CRITICAL,
        AlarmKind.COMMUNICATION: Severity.WARNING,
        AlarmKind.BUS_FAULT: Severity.CRITICAL,
        AlarmKind.COLLISION: Severity.CRITICAL,
        AlarmKind.NEAR_COLLISION: Severity.WARNING,
        AlarmKind.WATCHDOG: Severity.WARNING,
        AlarmKind.ESTOP: Severity.CRITICAL,
        AlarmKind.PROTECTIVE_STOP: Severity.CRITICAL,
        AlarmKind.CONTROLLER_FAULT: Severity.CRITICAL,
        AlarmKind.RECORDER: Severity.WARNING,
        AlarmKind.STALL: Severity.WARNING,
        AlarmKind.JOINT2: Severity.CRITICAL,
    }
)

#: Status bits that mean a packet was rejected (not a servo-health fault).
PACKET_ERROR_BITS = (
    ServoError.CHECKSUM | ServoError.INSTRUCTION | ServoError.RANGE | ServoError.ANGLE_LIMIT
)

_EMPTY: Mapping[str, Any] = MappingProxyType({})
_OVERLOAD = int(ServoError.OVERLOAD)
_OVERHEATING = int(ServoError.OVERHEATING)
_INPUT_VOLTAGE = int(ServoError.INPUT_VOLTAGE)
_PACKET = int(PACKET_ERROR_BITS)
#: Slopes below this are "not rising" [°C/s] (0.3 °C per minute).
_MIN_SLOPE_C_S = 0.005
#: Fastest temperature change a servo can physically have [°C/s]; a larger step in the
#: readings is a jump (sensor, reconnect, injected fault), not a trend.
_MAX_RATE_C_S = 1.0


@dataclass(frozen=True, kw_only=True)
class Alarm:
    """One alarm, as it stands after its latest change (frozen: changes make a new one).

    Attributes:
        id: Unique, increasing in order of creation.
        kind: What it is about.
        severity: How urgent it is (never lowered while latched).
        source: What raised it: a servo label (``"J2 master"``), ``"bus"``, ``"loop"``,
            ``"link4/rail"``...
        message: What happened and what to do, for an operator.
        raised_at_s: When it was created [s, caller's clock].
        active: Whether its condition is still present.
        acknowledged: Whether an operator acknowledged it.
        acked_at_s: When it was acknowledged (first time), if it was.
        cleared_at_s: When its condition last went away, if it is not active.
        recoverable: Whether the operator may now recover (e.g. a shut-down servo whose
            cause has cleared).
        details: Read-only extra facts (numbers, bit names), JSON-able through
            :func:`alarm_to_dict`.
        count: How many times it occurred (raised, or re-activated) while latched.
        updated_at_s: When it last changed [s].
    """

    id: int
    kind: AlarmKind
    severity: Severity
    source: str
    message: str
    raised_at_s: float
    active: bool = True
    acknowledged: bool = False
    acked_at_s: float | None = None
    cleared_at_s: float | None = None
    recoverable: bool = False
    details: Mapping[str, Any] = field(default_factory=lambda: _EMPTY)
    count: int = 1
    updated_at_s: float = 0.0

    @property
    def latched(self) -> bool:
        """Active, or not yet acknowledged: still listed by :meth:`AlarmBook.latched`."""
        return self.active or not self.acknowledged


def _jsonable(value: Any) -> Any:
    """A JSON-safe copy: numpy scalars/arrays to Python, tuples/sets to lists, NaN/inf to None."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [_jsonable(v) for v in value]
    tolist = getattr(value, "tolist", None)  # numpy scalars and arrays
    if callable(tolist):
        return _jsonable(tolist())
    return str(value)


def alarm_to_dict(alarm: Alarm) -> dict[str, Any]:
    """The alarm as a JSON-able dict (enums as their string values)."""
    return {
        "id": alarm.id,
        "kind": alarm.kind.value,
        "severity": alarm.severity.value,
        "source": alarm.source,
        "message": alarm.message,
        "raised_at_s": _jsonable(alarm.raised_at_s),
        "active": alarm.active,
        "acknowledged": alarm.acknowledged,
        "acked_at_s": _jsonable(alarm.acked_at_s),
        "cleared_at_s": _jsonable(alarm.cleared_at_s),
        "recoverable": alarm.recoverable,
        "details": _jsonable(alarm.details),
        "count": alarm.count,
        "updated_at_s": _jsonable(alarm.updated_at_s),
    }


def _bit_names(bits: int) -> list[str]:
    return [b.name.lower() for b in ServoError if b.name and b.value and bits & b.value]


class _Tracker:
    """A reading-driven condition on one key: when its absence started (for the clear delay)."""

    __slots__ = ("key", "off_since")

    def __init__(self, kind: AlarmKind, source: str) -> None:
        self.key = (kind, source)
        self.off_since: float | None = None


class _Servo:
    """Per-servo state kept between readings."""

    __slots__ = (
        "auto_recoverable",
        "cause",
        "err_free_since",
        "index",
        "joint_label",
        "name",
        "overheat",
        "overload",
        "packet",
        "partner",
        "predict_on",
        "prev_err",
        "shutdown",
        "voltage",
        "warning",
    )

    def __init__(self, index: int) -> None:
        slot = SERVOS[index]
        self.index = index
        self.name = slot.name
        self.joint_label = f"J{slot.joint + 1}"
        partners = [s.name for s in SERVOS if s.joint == slot.joint and s.name != slot.name]
        self.partner = partners[0] if partners else None
        self.overload = _Tracker(AlarmKind.OVERLOAD, slot.name)
        self.overheat = _Tracker(AlarmKind.OVERHEAT, slot.name)
        self.voltage = _Tracker(AlarmKind.VOLTAGE, slot.name)
        self.packet = _Tracker(AlarmKind.COMMUNICATION, f"{slot.name}/status")
        self.shutdown = _Tracker(AlarmKind.SERVO_SHUTDOWN, slot.name)
        self.warning = _Tracker(AlarmKind.OVERHEAT_WARNING, slot.name)
        self.prev_err = 0
        self.cause = 0  # error bits seen around / during the current shutdown
        self.err_free_since: float | None = None
        self.auto_recoverable = False
        self.predict_on = False  # trend part of the early warning, with its own hysteresis

    def trackers(self) -> tuple[_Tracker, ...]:
        return (
            self.overload,
            self.overheat,
            self.voltage,
            self.packet,
            self.shutdown,
            self.warning,
        )


class AlarmBook:
    """Latched alarms of one arm, and their bounded history.

    Args:
        warn_temperature_c: Early warning at or above this temperature [°C].
        limit_temperature_c: The servos' shutdown temperature [°C] (factory 80 °C).
        horizon_s: Early warning when the trend reaches the limit within this time [s].
        slope_window_s: Least-squares window of the temperature trend [s].
        history_size: How many alarms :meth:`history` keeps (latched ones are never lost).
        hysteresis_c: A temperature alarm clears this far below its trigger [°C].
        clear_delay_s: A bit alarm clears once the bit has been absent this long [s].
        recover_margin_c: A shut-down servo is recoverable only this far under the limit [°C].
        sample_period_s: Temperatures are averaged into one sample per period [s]
            (default ``min(1, slope_window_s / 10)``), which bounds memory.
    """

    def __init__(
        self,
        *,
        warn_temperature_c: float = 70.0,
        limit_temperature_c: float = MX_106.temperature_limit_c,
        horizon_s: float = 120.0,
        slope_window_s: float = 30.0,
        history_size: int = 1000,
        hysteresis_c: float = 3.0,
        clear_delay_s: float = 0.5,
        recover_margin_c: float = RECOVER_MARGIN_C,
        sample_period_s: float | None = None,
    ) -> None:
        if not warn_temperature_c < limit_temperature_c:
            raise ValueError("warn_temperature_c must be below limit_temperature_c")
        if horizon_s <= 0 or slope_window_s <= 0 or history_size < 1:
            raise ValueError("horizon_s, slope_window_s and history_size must be positive")
        if hysteresis_c < 0 or clear_delay_s < 0 or recover_margin_c < 0:
            raise ValueError("hysteresis_c, clear_delay_s and recover_margin_c must be >= 0")
        self.warn_temperature_c = float(warn_temperature_c)
        self.limit_temperature_c = float(limit_temperature_c)
        self.horizon_s = float(horizon_s)
        self.slope_window_s = float(slope_window_s)
        self.history_size = int(history_size)
        self.hysteresis_c = float(hysteresis_c)
        self.clear_delay_s = float(clear_delay_s)
        self.recover_margin_c = float(recover_margin_c)
        self.sample_period_s = (
            min(1.0, self.slope_window_s / 10.0) if sample_period_s is None else sample_period_s
        )
        if self.sample_period_s <= 0:
            raise ValueError("sample_period_s must be positive")

        self._next_id = 0
        self._latched: dict[tuple[AlarmKind, str], Alarm] = {}
        self._id_key: dict[int, tuple[AlarmKind, str]] = {}
        self._history: OrderedDict[int, Alarm] = OrderedDict()  # oldest first
        self._servos = tuple(_Servo(i) for i in range(len(SERVOS)))
        self._n = len(SERVOS)
        # Temperature trend: 1 sample per period (bucket means), bounded by the window.
        n_max = math.ceil(self.slope_window_s / self.sample_period_s) + 2
        self._samples: deque[tuple[float, list[float]]] = deque(maxlen=n_max)
        self._min_samples = 5
        self._min_span_s = 0.3 * self.slope_window_s
        self._bucket_t0 = 0.0
        self._bucket_tsum = 0.0
        self._bucket_sum: list[float] = [0.0] * self._n
        self._bucket_n = 0
        self._fit: list[tuple[float, float, float] | None] = [
            None
        ] * self._n  # (t_mean, T_mean, slope)
        self._last_t: float | None = None

    # --- queries ---------------------------------------------------------------------------

    def latched(self) -> list[Alarm]:
        """Alarms still active or not yet acknowledged, newest first."""
        return sorted(self._latched.values(), key=lambda a: a.id, reverse=True)

    def active_or_unacked(self) -> list[Alarm]:
        """Same as :meth:`latched`."""
        return self.latched()

    def history(self) -> list[Alarm]:
        """The last ``history_size`` alarms in their latest state, newest first."""
        return list(reversed(self._history.values()))

    def has_critical(self, *, active_only: bool = False) -> bool:
        """Whether a critical alarm is latched (or, with ``active_only``, still active)."""
        return any(
            a.severity is Severity.CRITICAL and (a.active or not active_only)
            for a in self._latched.values()
        )

    def get(self, alarm_id: int) -> Alarm:
        """The alarm with this id (latched or in the history); KeyError otherwise."""
        key = self._id_key.get(alarm_id)
        if key is not None:
            return self._latched[key]
        return self._history[alarm_id]

    def to_dict(self, alarm: Alarm) -> dict[str, Any]:
        """The alarm as a JSON-able dict (see :func:`alarm_to_dict`)."""
        return alarm_to_dict(alarm)

    def time_to_limit_s(self, source: str, t_s: float) -> float | None:
        """Predicted time for a servo to reach the limit from its trend [s] (None: unknown)."""
        for sv in self._servos:
            if sv.name == source:
                ttl, _, _ = self._trend(sv.index, t_s)
                return ttl if math.isfinite(ttl) else None
        raise KeyError(source)

    # --- events from elsewhere --------------------------------------------------------------

    def raise_alarm(
        self,
        t_s: float,
        kind: AlarmKind | str,
        source: str,
        message: str,
        severity: Severity | str | None = None,
        details: Mapping[str, Any] | None = None,
    ) -> Alarm:
        """Raise (or repeat) an alarm for an event found elsewhere; returns its new state.

        Severity defaults to :data:`DEFAULT_SEVERITY` of the kind. A repeat of a
        latched alarm updates it (message, merged details, count) and makes it active
        again if it had cleared; an acknowledgement stays.
        """
        kind = AlarmKind(kind)
        sev = DEFAULT_SEVERITY[kind] if severity is None else Severity(severity)
        changes: dict[int, Alarm] = {}
        return self._activate(t_s, kind, source, message, sev, details or _EMPTY, changes)

    def clear(self, kind: AlarmKind | str, source: str, t_s: float) -> Alarm | None:
        """Mark the condition of ``(kind, source)`` gone; None if nothing active matched.

        The alarm stays latched until it is acknowledged.
        """
        alarm = self._latched.get((AlarmKind(kind), source))
        if alarm is None or not alarm.active:
            return None
        changes: dict[int, Alarm] = {}
        return self._deactivate(alarm, t_s, changes)

    def ack(self, alarm_id: int, t_s: float) -> Alarm:
        """Acknowledge an alarm; KeyError for an id the book does not know. Idempotent.

        A cleared alarm leaves :meth:`latched` when acknowledged; an active one stays
        until its condition clears.
        """
        alarm = self.get(alarm_id)
        if alarm.acknowledged:
            return alarm
        new = replace(alarm, acknowledged=True, acked_at_s=t_s, updated_at_s=t_s)
        self._store(new, {}, is_new=False)
        return new

    def ack_all(self, t_s: float) -> list[Alarm]:
        """Acknowledge every latched alarm; returns those that changed."""
        return [self.ack(a.id, t_s) for a in self.latched() if not a.acknowledged]

    def set_recoverable(self, source: str, value: bool) -> list[Alarm]:
        """Set ``recoverable`` on every latched alarm of ``source``; returns those that changed.

        For a servo shutdown this overrides the automatic value until the cause
        changes again (the automatic value is applied only when it flips).
        """
        out: list[Alarm] = []
        for key, alarm in list(self._latched.items()):
            if key[1] == source and alarm.recoverable != value:
                new = replace(alarm, recoverable=value)
                self._store(new, {}, is_new=False)
                out.append(new)
        return out

    # --- readings ---------------------------------------------------------------------------

    def update_from_reading(self, t_s: float, reading: JointReading) -> list[Alarm]:
        """Derive the servo alarms from one reading; returns the alarms new or changed by it.

        ``t_s`` is the caller's time [s] (normally ``reading.t_s``).
        """
        changes: dict[int, Alarm] = {}
        errs: list[int] = reading.errors.tolist()
        lims: list[float] = reading.torque_limit.tolist()
        temps: list[float] = reading.temperature_c.tolist()
        last_t = self._last_t
        if last_t is not None and t_s < last_t:
            self._reset_time()
        self._last_t = t_s
        sampled = self._accumulate(t_s, temps)

        latched = self._latched
        limit = self.limit_temperature_c
        hot_clear = limit - self.hysteresis_c
        warn = self.warn_temperature_c
        warn_clear = warn - self.hysteresis_c
        for sv in self._servos:
            i = sv.index
            e = errs[i]
            temp = temps[i]

            # Overload bit.
            present = bool(e & _OVERLOAD)
            if (
                present or sv.overload.off_since is not None or sv.overload.key in latched
            ) and self._track(sv.overload, present, t_s, changes):
                self._activate(
                    t_s,
                    AlarmKind.OVERLOAD,
                    sv.name,
                    f"{sv.name} overload: it reports more load than it can hold and may "
                    f"shut down ({sv.joint_label} would go limp). Reduce the load or move "
                    "to a less loaded pose.",
                    Severity.CRITICAL,
                    {"errors": _bit_names(e), "load": reading.load[i].item()},
                    changes,
                )

            # Overheating bit, or the temperature at the limit (with hysteresis).
            tr = sv.overheat
            on = tr.key in latched and latched[tr.key].active
            present = bool(e & _OVERHEATING) or temp >= limit or (on and temp > hot_clear)
            if (present or on or tr.off_since is not None) and self._track(
                tr, present, t_s, changes
            ):
                self._activate(
                    t_s,
                    AlarmKind.OVERHEAT,
                    sv.name,
                    f"{sv.name} overheating at {temp:.0f} °C (limit {limit:.0f} °C): it "
                    "shuts itself down at its limit. Park the arm and let it cool "
                    "(20 min after a shutdown).",
                    Severity.CRITICAL,
                    {"errors": _bit_names(e), "temperature_c": temp},
                    changes,
                )

            # Input voltage bit.
            present = bool(e & _INPUT_VOLTAGE)
            if (
                present or sv.voltage.off_since is not None or sv.voltage.key in latched
            ) and self._track(sv.voltage, present, t_s, changes):
                volts = reading.voltage_v[i].item()
                self._activate(
                    t_s,
                    AlarmKind.VOLTAGE,
                    sv.name,
                    f"{sv.name} input voltage out of range ({volts:.1f} V): check the "
                    "supply and the power cable before it browns out.",
                    Severity.WARNING,
                    {"errors": _bit_names(e), "voltage_v": volts},
                    changes,
                )

            # Packet-error bits: the servo rejected a packet.
            present = bool(e & _PACKET)
            if (
                present or sv.packet.off_since is not None or sv.packet.key in latched
            ) and self._track(sv.packet, present, t_s, changes):
                names = _bit_names(e & _PACKET)
                self._activate(
                    t_s,
                    AlarmKind.COMMUNICATION,
                    sv.packet.key[1],
                    f"{sv.name} rejected a packet ({', '.join(names)}): the bus may be "
                    "degraded or a command was out of range. Check the cable; if it "
                    "persists, stop and report it.",
                    Severity.WARNING,
                    {"errors": names},
                    changes,
                )

            # Shutdown: Torque Limit dropped to 0 (Protocol 1.0).
            present = lims[i] <= 0.0
            tr = sv.shutdown
            if present or tr.off_since is not None or tr.key in latched:
                self._shutdown(sv, present, e, temp, t_s, changes)
            sv.prev_err = e

            # Early warning: level, or the trend (re-evaluated once per sample).
            tr = sv.warning
            on = tr.key in latched and latched[tr.key].active
            present = temp >= warn or (on and temp > warn_clear) or sv.predict_on
            if present or on or tr.off_since is not None:
                if self._track(tr, present, t_s, changes, delay_s=0.0):
                    message, details = self._warning_text(sv, temp, t_s)
                    self._activate(
                        t_s,
                        AlarmKind.OVERHEAT_WARNING,
                        sv.name,
                        message,
                        Severity.WARNING,
                        details,
                        changes,
                    )
                elif sampled and present:
                    self._refresh_warning(sv, temp, t_s, changes)
        return list(changes.values())

    # --- internals --------------------------------------------------------------------------

    def _track(
        self,
        tr: _Tracker,
        present: bool,
        t_s: float,
        changes: dict[int, Alarm],
        delay_s: float | None = None,
    ) -> bool:
        """Follow one condition; clears its alarm after the delay. True: (re)raise needed."""
        alarm = self._latched.get(tr.key)
        on = alarm is not None and alarm.active
        if present:
            tr.off_since = None
            return not on
        if alarm is None or not on:
            tr.off_since = None
            return False
        if tr.off_since is None:
            tr.off_since = t_s
        if t_s - tr.off_since >= (self.clear_delay_s if delay_s is None else delay_s):
            tr.off_since = None
            self._deactivate(alarm, t_s, changes)
        return False

    def _shutdown(
        self,
        sv: _Servo,
        present: bool,
        e: int,
        temp: float,
        t_s: float,
        changes: dict[int, Alarm],
    ) -> None:
        tr = sv.shutdown
        if self._track(tr, present, t_s, changes):
            sv.cause = e | sv.prev_err
            sv.err_free_since = None
            sv.auto_recoverable = False
            self._activate(
                t_s,
                AlarmKind.SERVO_SHUTDOWN,
                sv.name,
                self._shutdown_text(sv, temp, recoverable=False),
                Severity.CRITICAL,
                {"cause": _bit_names(sv.cause), "temperature_c": temp},
                changes,
                recoverable=False,
            )
        alarm = self._latched.get(tr.key)
        if alarm is None or not alarm.active:
            return
        if not present:  # torque restored, clear pending: nothing to recover
            return
        sv.cause |= e
        if e:
            sv.err_free_since = None
        elif sv.err_free_since is None:
            sv.err_free_since = t_s
        auto = (
            sv.err_free_since is not None
            and t_s - sv.err_free_since >= self.clear_delay_s
            and temp <= self.limit_temperature_c - self.recover_margin_c
        )
        if auto != sv.auto_recoverable:
            sv.auto_recoverable = auto
            details = dict(alarm.details)
            details.update(cause=_bit_names(sv.cause), temperature_c=temp)
            new = replace(
                alarm,
                recoverable=auto,
                message=self._shutdown_text(sv, temp, recoverable=auto),
                details=MappingProxyType(details),
                updated_at_s=t_s,
            )
            self._store(new, changes, is_new=False)

    def _shutdown_text(self, sv: _Servo, temp: float, *, recoverable: bool) -> str:
        cause = ", ".join(_bit_names(sv.cause)) or "cause not reported"
        if sv.partner is not None:
            limp = (
                f"{sv.joint_label} has lost {sv.name}: {sv.partner} carries the joint alone "
                "(the J2 pair alarm says what holds)"
            )
        else:
            limp = f"{sv.joint_label} is limp"
        head = f"{sv.name} shut down (torque limit 0; {cause}): {limp}; the other joints hold."
        if recoverable:
            return f"{head} The cause has cleared and it is at {temp:.0f} °C: you may recover it."
        margin = self.limit_temperature_c - self.recover_margin_c
        return (
            f"{head} Recovery is offered once the fault bits clear and it is at or below "
            f"{margin:.0f} °C (now {temp:.0f} °C)."
        )

    def _warning_text(self, sv: _Servo, temp: float, t_s: float) -> tuple[str, dict[str, Any]]:
        ttl, slope, _ = self._trend(sv.index, t_s)
        limit = self.limit_temperature_c
        advice = (
            "park the arm now"
            if temp >= self.warn_temperature_c + 5.0
            else "lower the load or park"
        )
        if math.isfinite(ttl):
            message = (
                f"{sv.name} at {temp:.0f} °C rising {slope:.2f} °C/s: {limit:.0f} °C in "
                f"about {ttl:.0f} s; {advice}"
            )
        else:
            message = (
                f"{sv.name} at {temp:.0f} °C (warning at {self.warn_temperature_c:.0f} °C, "
                f"shutdown at {limit:.0f} °C); {advice}"
            )
        details: dict[str, Any] = {
            "temperature_c": temp,
            "slope_c_per_s": slope,
            "time_to_limit_s": ttl if math.isfinite(ttl) else None,
            "trend": sv.predict_on,
        }
        return message, details

    def _refresh_warning(
        self, sv: _Servo, temp: float, t_s: float, changes: dict[int, Alarm]
    ) -> None:
        alarm = self._latched[sv.warning.key]
        message, details = self._warning_text(sv, temp, t_s)
        if message != alarm.message:
            new = replace(
                alarm, message=message, details=MappingProxyType(details), updated_at_s=t_s
            )
            self._store(new, changes, is_new=False)

    def _trend(self, i: int, t_s: float) -> tuple[float, float, float]:
        """(time to limit [s] or inf, slope [°C/s] or nan, fitted temperature now [°C])."""
        fit = self._fit[i]
        if fit is None:
            return math.inf, math.nan, math.nan
        t_mean, temp_mean, slope = fit
        t_now = temp_mean + slope * (t_s - t_mean)
        if not slope > _MIN_SLOPE_C_S:
            return math.inf, slope, t_now
        return max(0.0, (self.limit_temperature_c - t_now) / slope), slope, t_now

    def _accumulate(self, t_s: float, temps: list[float]) -> bool:
        """Average temperatures into one sample per period; True when a sample was added."""
        if self._bucket_n == 0:
            self._bucket_t0 = t_s
            self._bucket_tsum = t_s
            self._bucket_sum = list(temps)
            self._bucket_n = 1
        else:
            self._bucket_tsum += t_s
            self._bucket_sum = [a + b for a, b in zip(self._bucket_sum, temps, strict=True)]
            self._bucket_n += 1
        if t_s - self._bucket_t0 < self.sample_period_s:
            return False
        n = self._bucket_n
        self._samples.append((self._bucket_tsum / n, [s / n for s in self._bucket_sum]))
        self._bucket_n = 0
        self._fit_trend(t_s)
        return True

    def _fit_trend(self, t_s: float) -> None:
        """Least-squares slope of each servo over the window; updates the trend warnings."""
        samples = self._samples
        while samples and samples[0][0] < t_s - self.slope_window_s:
            samples.popleft()
        fit: list[tuple[float, float, float] | None] = []
        for j in range(self._n):
            # A step no servo's thermal mass allows (a sensor jump, a reconnect, an
            # injected fault) starts the trend afresh: fitting across it would predict
            # the limit "in 0 s".
            start = 0
            for k in range(1, len(samples)):
                dt = samples[k][0] - samples[k - 1][0]
                if abs(samples[k][1][j] - samples[k - 1][1][j]) > _MAX_RATE_C_S * dt + 1.0:
                    start = k
            part = list(samples)[start:]
            n = len(part)
            if n < self._min_samples or part[-1][0] - part[0][0] < self._min_span_s:
                fit.append(None)
                continue
            ts = [p[0] for p in part]
            t_mean = sum(ts) / n
            dts = [t - t_mean for t in ts]
            stt = sum(d * d for d in dts)
            ys = [p[1][j] for p in part]
            slope = sum(d * y for d, y in zip(dts, ys, strict=True)) / stt
            fit.append((t_mean, sum(ys) / n, slope))
        self._fit = fit
        for sv in self._servos:
            ttl, _, _ = self._trend(sv.index, t_s)
            bound = self.horizon_s * (1.5 if sv.predict_on else 1.0)
            sv.predict_on = ttl <= bound

    def _reset_time(self) -> None:
        """Time went backwards (a new clock): forget the trend and pending clears."""
        self._samples.clear()
        self._bucket_n = 0
        self._fit = [None] * self._n
        for sv in self._servos:
            sv.predict_on = False
            sv.err_free_since = None
            for tr in sv.trackers():
                tr.off_since = None

    def _activate(
        self,
        t_s: float,
        kind: AlarmKind,
        source: str,
        message: str,
        severity: Severity,
        details: Mapping[str, Any],
        changes: dict[int, Alarm],
        *,
        recoverable: bool | None = None,
    ) -> Alarm:
        old = self._latched.get((kind, source))
        if old is None:
            self._next_id += 1
            alarm = Alarm(
                id=self._next_id,
                kind=kind,
                severity=severity,
                source=source,
                message=message,
                raised_at_s=t_s,
                recoverable=bool(recoverable),
                details=MappingProxyType(dict(details)),
                updated_at_s=t_s,
            )
            self._store(alarm, changes, is_new=True)
            return alarm
        merged = dict(old.details)
        merged.update(details)
        if recoverable is None:
            recoverable = old.recoverable if old.active else False
        alarm = replace(
            old,
            severity=severity if _RANK[severity] > _RANK[old.severity] else old.severity,
            message=message,
            active=True,
            cleared_at_s=None,
            recoverable=recoverable,
            details=MappingProxyType(merged),
            count=old.count + 1,
            updated_at_s=t_s,
        )
        self._store(alarm, changes, is_new=False)
        return alarm

    def _deactivate(self, alarm: Alarm, t_s: float, changes: dict[int, Alarm]) -> Alarm:
        recoverable = False if alarm.kind is AlarmKind.SERVO_SHUTDOWN else alarm.recoverable
        new = replace(
            alarm, active=False, cleared_at_s=t_s, recoverable=recoverable, updated_at_s=t_s
        )
        self._store(new, changes, is_new=False)
        return new

    def _store(self, alarm: Alarm, changes: dict[int, Alarm], *, is_new: bool) -> None:
        key = (alarm.kind, alarm.source)
        if alarm.active or not alarm.acknowledged:
            self._latched[key] = alarm
            self._id_key[alarm.id] = key
        elif self._id_key.pop(alarm.id, None) is not None:
            del self._latched[key]
        history = self._history
        if is_new:
            history[alarm.id] = alarm
            while len(history) > self.history_size:
                history.popitem(last=False)
        elif alarm.id in history:
            history[alarm.id] = alarm
        changes[alarm.id] = alarm
