"""The alarm book: servo readings and reported events → latched, acknowledgeable alarms.

Behaviour only: one alarm per condition, latching until cleared *and* acknowledged,
the temperature early warning and its time-to-limit, shutdown recovery, and a
Hypothesis state machine over random readings, events and acknowledgements.
"""

from __future__ import annotations

import json
import math
import re
import statistics
import time
from collections.abc import Mapping

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from hardware.backend import JointReading
from hardware.servos import N_SERVOS, SERVOS, ServoError
from server.alarms import Alarm, AlarmBook, AlarmKind, Severity

J1, J2M, J2S, J3, J4, J5, J6 = range(N_SERVOS)
NAMES = [s.name for s in SERVOS]
DT = 0.01


def reading(
    t: float = 0.0,
    *,
    errors: Mapping[int, int] | None = None,
    temps: Mapping[int, float] | float = 40.0,
    lims: Mapping[int, float] | None = None,
    volts: float = 12.0,
) -> JointReading:
    """A quiet arm at ``t``, with per-servo overrides (servo index → value)."""
    err = np.zeros(N_SERVOS, dtype=np.int64)
    for i, e in (errors or {}).items():
        err[i] = int(e)
    if isinstance(temps, Mapping):
        temp = np.full(N_SERVOS, 40.0)
        for i, v in temps.items():
            temp[i] = v
    else:
        temp = np.full(N_SERVOS, float(temps))
    lim = np.ones(N_SERVOS)
    for i, v in (lims or {}).items():
        lim[i] = v
    return JointReading(
        t_s=t,
        q_rad=np.zeros(6),
        dq_rad_s=np.zeros(6),
        load=np.zeros(N_SERVOS),
        temperature_c=temp,
        voltage_v=np.full(N_SERVOS, volts),
        errors=err,
        torque_limit=lim,
        torque_enabled=True,
        magnet_on=False,
    )


def feed(book: AlarmBook, t0: float, t1: float, **kw: object) -> tuple[float, list[Alarm]]:
    """Feed the same reading every 10 ms from t0 (inclusive) to t1 (exclusive)."""
    changes: list[Alarm] = []
    n = round((t1 - t0) / DT)
    for k in range(n):
        t = t0 + k * DT
        changes += book.update_from_reading(t, reading(t, **kw))  # type: ignore[arg-type]
    return t0 + n * DT, changes


def only(alarms: list[Alarm], kind: AlarmKind, source: str | None = None) -> list[Alarm]:
    return [a for a in alarms if a.kind is kind and (source is None or a.source == source)]


# --- servo error bits ----------------------------------------------------------------------


def test_overload_bit_raises_one_critical_alarm_and_no_duplicates() -> None:
    book = AlarmBook()
    first = book.update_from_reading(0.0, reading(errors={J2M: ServoError.OVERLOAD}))
    assert len(first) == 1
    (alarm,) = first
    assert (alarm.kind, alarm.severity, alarm.source) == (
        AlarmKind.OVERLOAD,
        Severity.CRITICAL,
        "J2 master",
    )
    assert alarm.active and not alarm.acknowledged and "J2 master" in alarm.message

    _, later = feed(book, DT, 100 * DT, errors={J2M: ServoError.OVERLOAD})
    assert later == []
    assert book.latched() == [alarm]
    assert book.has_critical()


def test_each_bit_maps_to_its_kind() -> None:
    book = AlarmBook()
    errors = {
        J1: ServoError.OVERHEATING,
        J3: ServoError.INPUT_VOLTAGE,
        J6: ServoError.CHECKSUM | ServoError.RANGE,
    }
    got = {
        (a.kind, a.source, a.severity)
        for a in book.update_from_reading(0.0, reading(errors=errors))
    }
    assert got == {
        (AlarmKind.OVERHEAT, "J1", Severity.CRITICAL),
        (AlarmKind.VOLTAGE, "J3", Severity.WARNING),
        (AlarmKind.COMMUNICATION, "J6/status", Severity.WARNING),
    }


def test_condition_gone_then_ack_leaves_latched() -> None:
    book = AlarmBook()
    t, raised = feed(book, 0.0, 1.0, errors={J4: ServoError.OVERLOAD})
    (alarm,) = raised
    t, changes = feed(book, t, t + 1.0)  # bit gone for 1 s > clear delay
    (cleared,) = changes
    assert cleared.id == alarm.id and not cleared.active and cleared.cleared_at_s is not None
    assert book.latched() == [cleared], "cleared but unacknowledged: still latched"

    acked = book.ack(alarm.id, t)
    assert acked.acknowledged and acked.acked_at_s == t
    assert book.latched() == []
    assert not book.has_critical()
    assert book.history()[0] == acked


def test_ack_before_the_condition_clears_stays_latched_until_it_clears() -> None:
    book = AlarmBook()
    t, (alarm,) = feed(book, 0.0, 0.5, errors={J4: ServoError.OVERLOAD})
    book.ack(alarm.id, t)
    t, changes = feed(book, t, t + 2.0, errors={J4: ServoError.OVERLOAD})
    assert changes == []
    assert [a.id for a in book.latched()] == [alarm.id]
    assert book.latched()[0].acknowledged and book.latched()[0].active

    t, changes = feed(book, t, t + 1.0)
    assert len(changes) == 1 and not changes[0].active
    assert book.latched() == []


def test_ack_twice_is_harmless_and_unknown_ids_raise() -> None:
    book = AlarmBook()
    (alarm,) = book.update_from_reading(0.0, reading(errors={J1: ServoError.OVERLOAD}))
    first = book.ack(alarm.id, 1.0)
    assert book.ack(alarm.id, 2.0) == first
    with pytest.raises(KeyError):
        book.ack(alarm.id + 100, 2.0)


def test_reoccurrence_before_ack_reactivates_the_same_alarm() -> None:
    book = AlarmBook()
    t, (alarm,) = feed(book, 0.0, 0.1, errors={J5: ServoError.OVERLOAD})
    t, _ = feed(book, t, t + 1.0)
    t, (again,) = feed(book, t, t + 0.1, errors={J5: ServoError.OVERLOAD})
    assert again.id == alarm.id and again.active and again.cleared_at_s is None
    assert again.count == 2
    # Cleared and acknowledged: the next occurrence is a new alarm.
    t, _ = feed(book, t, t + 1.0)
    book.ack(alarm.id, t)
    t, (new,) = feed(book, t, t + 0.1, errors={J5: ServoError.OVERLOAD})
    assert new.id > alarm.id and new.count == 1


def test_a_flickering_bit_does_not_chatter() -> None:
    book = AlarmBook()
    changes: list[Alarm] = []
    for k in range(300):
        errors = {J3: ServoError.OVERLOAD} if k % 3 == 0 else {}
        changes += book.update_from_reading(k * DT, reading(k * DT, errors=errors))
    assert len(changes) == 1 and changes[0].active


# --- temperatures ---------------------------------------------------------------------------

_TTL = re.compile(
    r"^J2 master at \d+ °C rising (\d+\.\d\d) °C/s: 80 °C in about (\d+) s; "
    r"(?:lower the load or park|park the arm now)$"
)


def test_temperature_ramp_warns_early_with_time_to_limit_within_20_percent() -> None:
    """0.2 °C/s from 60 °C, quantised to 1 °C as Present Temperature is; truth: 80 °C at 100 s."""
    book = AlarmBook()
    warning: Alarm | None = None
    checked = 0
    for k in range(9500):  # to 95 s (79 °C)
        t = k * DT
        true_c = 60.0 + 0.2 * t
        changes = book.update_from_reading(t, reading(t, temps={J2M: float(round(true_c))}))
        for a in only(changes, AlarmKind.OVERHEAT_WARNING):
            assert a.source == "J2 master" and a.severity is Severity.WARNING and a.active
            if warning is None:
                assert true_c < 65.0, "the trend should warn well before the 70 °C level"
            warning = a
            truth = (80.0 - true_c) / 0.2
            m = _TTL.match(a.message)
            assert m is not None, a.message
            if truth > 10.0:  # near the limit the rounding of the message dominates
                assert abs(float(m.group(2)) - truth) <= 0.2 * truth, (t, a.message)
                assert abs(a.details["time_to_limit_s"] - truth) <= 0.2 * truth
            assert abs(float(m.group(1)) - 0.2) <= 0.03
            checked += 1
        assert not only(changes, AlarmKind.OVERHEAT), "80 °C is never reached"
    assert warning is not None and checked > 50  # refreshed about once a second
    assert [a.kind for a in book.latched()] == [AlarmKind.OVERHEAT_WARNING]


def test_a_jump_in_temperature_is_not_a_trend() -> None:
    """A servo read at 40 °C that suddenly reads 75 °C (sensor step, reconnect, injected
    fault) is warned about at its level, but no time to the limit is made up from the
    jump; a real rise after it is a trend again."""
    book = AlarmBook()
    t, _ = feed(book, 0.0, 40.0, temps={J2M: 40.0})
    t, changes = feed(book, t, t + 5.0, temps={J2M: 75.0})
    warnings = only(changes, AlarmKind.OVERHEAT_WARNING, "J2 master")
    assert warnings and warnings[-1].details["time_to_limit_s"] is None, warnings[-1].message
    assert "in about" not in warnings[-1].message
    assert book.time_to_limit_s("J2 master", t) is None
    # Then a genuine 0.1 °C/s rise: the trend comes back with its real time to 80 °C.
    for k in range(3000):
        tk = t + k * DT
        book.update_from_reading(tk, reading(tk, temps={J2M: float(round(75.0 + 0.1 * k * DT))}))
    ttl = book.time_to_limit_s("J2 master", t + 30.0)
    assert ttl is not None and 10.0 < ttl < 35.0  # truth: 80 °C at +50 s, 20 s from now


@pytest.mark.parametrize("noise_c", [0.0, 0.5])
def test_a_steady_65_c_raises_nothing(noise_c: float) -> None:
    rng = np.random.default_rng(7)
    book = AlarmBook()
    for k in range(30_000):  # 300 s
        t = k * DT
        temps = np.round(65.0 + noise_c * rng.standard_normal(N_SERVOS))
        changes = book.update_from_reading(t, reading(t, temps=dict(enumerate(temps))))
        assert changes == [], (t, changes)
    assert book.history() == []


def test_level_warning_clears_3_c_below_its_trigger() -> None:
    book = AlarmBook()
    t, changes = feed(book, 0.0, 60.0, temps={J6: 70.0})
    (warning,) = changes  # a constant 70 °C gives no trend: the level message
    assert warning.source == "J6" and "at 70 °C (warning at 70 °C" in warning.message
    t, changes = feed(book, t, t + 60.0, temps={J6: 68.0})
    assert all(a.active for a in changes), "68 °C is within the 3 °C hysteresis"
    t, changes = feed(book, t, t + 1.0, temps={J6: 66.0})
    assert [a.active for a in only(changes, AlarmKind.OVERHEAT_WARNING)] == [False]


def test_temperature_wobbling_at_the_threshold_does_not_chatter() -> None:
    book = AlarmBook()
    changes: list[Alarm] = []
    for k in range(12_000):
        t = k * DT
        temp = 70.0 if (k // 150) % 2 else 69.0
        changes += book.update_from_reading(t, reading(t, temps={J1: temp}))
    assert len({a.id for a in changes}) == 1
    assert all(a.active for a in changes)


def test_temperature_at_the_limit_raises_overheat_even_without_the_bit() -> None:
    book = AlarmBook()
    t, changes = feed(book, 0.0, 1.0, temps={J4: 80.0})
    assert only(changes, AlarmKind.OVERHEAT, "J4")
    t, changes = feed(book, t, t + 1.0, temps={J4: 78.0})
    assert not only(changes, AlarmKind.OVERHEAT)
    t, changes = feed(book, t, t + 1.0, temps={J4: 76.0})
    assert [a.active for a in only(changes, AlarmKind.OVERHEAT)] == [False]


# --- shutdown and recovery ------------------------------------------------------------------


def test_shutdown_is_recoverable_only_after_the_cause_clears_and_the_servo_cooled() -> None:
    book = AlarmBook()
    hot = ServoError.OVERHEATING
    t, changes = feed(book, 0.0, 1.0, errors={J3: hot}, temps={J3: 81.0}, lims={J3: 0.0})
    (shutdown,) = only(changes, AlarmKind.SERVO_SHUTDOWN)
    assert only(changes, AlarmKind.OVERHEAT, "J3")
    assert shutdown.severity is Severity.CRITICAL and shutdown.source == "J3"
    assert "J3 is limp" in shutdown.message and "other joints hold" in shutdown.message
    assert "overheating" in shutdown.message and not shutdown.recoverable

    # Cool, but the bit is still set: not yet.
    t, changes = feed(book, t, t + 5.0, errors={J3: hot}, temps={J3: 70.0}, lims={J3: 0.0})
    assert not any(a.recoverable for a in changes)
    # The bit has cleared but it is still hot: not yet.
    t, changes = feed(book, t, t + 5.0, temps={J3: 79.0}, lims={J3: 0.0})
    assert not any(a.recoverable for a in changes)
    t, changes = feed(book, t, t + 5.0, temps={J3: 76.0}, lims={J3: 0.0})
    assert not any(a.recoverable for a in changes)
    # 5 °C under the limit and no bit: recovery is offered.
    t, changes = feed(book, t, t + 1.0, temps={J3: 75.0}, lims={J3: 0.0})
    (offered,) = only(changes, AlarmKind.SERVO_SHUTDOWN)
    assert offered.id == shutdown.id and offered.recoverable and offered.active
    assert "may recover" in offered.message

    # The console restores Torque Limit: the shutdown clears, nothing left to recover.
    t, changes = feed(book, t, t + 1.0, temps={J3: 75.0})
    (done,) = only(changes, AlarmKind.SERVO_SHUTDOWN)
    assert not done.active and not done.recoverable
    for a in book.latched():
        book.ack(a.id, t)
    # At 75 °C the early warning is still on (it clears at 67 °C); the faults are gone.
    assert [a.kind for a in book.latched()] == [AlarmKind.OVERHEAT_WARNING]


def test_shutdown_of_one_j2_servo_names_its_partner() -> None:
    book = AlarmBook()
    changes = book.update_from_reading(
        0.0, reading(errors={J2M: ServoError.OVERLOAD}, lims={J2M: 0.0})
    )
    (shutdown,) = only(changes, AlarmKind.SERVO_SHUTDOWN)
    assert "J2 slave carries the joint alone" in shutdown.message
    assert shutdown.details["cause"] == ["overload"]


def test_set_recoverable_overrides_until_the_automatic_value_flips() -> None:
    book = AlarmBook()
    t, changes = feed(book, 0.0, 1.0, lims={J1: 0.0})  # no cause reported, cool
    assert only(book.latched(), AlarmKind.SERVO_SHUTDOWN)[0].recoverable
    (vetoed,) = book.set_recoverable("J1", False)  # e.g. a recovery is under way
    assert not vetoed.recoverable
    t, changes = feed(book, t, t + 1.0, lims={J1: 0.0})
    assert changes == [] and not book.latched()[0].recoverable
    assert book.set_recoverable("J1", False) == []


# --- events from elsewhere -----------------------------------------------------------------


def test_raised_events_latch_update_and_clear() -> None:
    book = AlarmBook()
    a = book.raise_alarm(1.0, AlarmKind.COLLISION, "link4/rail", "link 4 hit the rail")
    assert a.severity is Severity.CRITICAL and a.active and a.raised_at_s == 1.0
    b = book.raise_alarm(1.5, "collision", "link4/rail", "again", details={"depth_m": 0.01})
    assert b.id == a.id and b.count == 2 and b.message == "again"
    assert b.details["depth_m"] == 0.01
    c = book.raise_alarm(2.0, AlarmKind.WATCHDOG, "loop", "3 overruns", severity="info")
    assert c.id > a.id and c.severity is Severity.INFO

    cleared = book.clear(AlarmKind.COLLISION, "link4/rail", 3.0)
    assert cleared is not None and not cleared.active and cleared.cleared_at_s == 3.0
    assert book.clear(AlarmKind.COLLISION, "link4/rail", 3.1) is None
    assert book.clear(AlarmKind.ESTOP, "nowhere", 3.1) is None
    book.ack(a.id, 4.0)
    assert [x.id for x in book.latched()] == [c.id]


def test_severity_is_never_lowered_while_latched() -> None:
    book = AlarmBook()
    book.raise_alarm(0.0, AlarmKind.COMMUNICATION, "bus", "timeouts", severity=Severity.CRITICAL)
    a = book.raise_alarm(1.0, AlarmKind.COMMUNICATION, "bus", "one timeout", severity="info")
    assert a.severity is Severity.CRITICAL


def test_history_is_bounded_newest_first_and_latched_alarms_are_never_lost() -> None:
    book = AlarmBook(history_size=3)
    ids = [
        book.raise_alarm(float(k), AlarmKind.WATCHDOG, f"loop{k}", "overrun").id for k in range(10)
    ]
    assert [a.id for a in book.history()] == ids[:-4:-1]
    assert len(book.latched()) == 10
    assert book.ack(ids[0], 20.0).acknowledged  # evicted from the history, still latched


def test_to_dict_is_json() -> None:
    book = AlarmBook()
    a = book.raise_alarm(
        0.0,
        AlarmKind.CONTROLLER_FAULT,
        "controller",
        "step() raised",
        details={"q": np.arange(3.0), "n": np.int64(2), "bad": math.nan, "pair": (1, 2)},
    )
    d = book.to_dict(a)
    text = json.dumps(d, allow_nan=False)
    back = json.loads(text)
    assert back["kind"] == "controller_fault" and back["severity"] == "critical"
    assert back["details"] == {"q": [0.0, 1.0, 2.0], "n": 2, "bad": None, "pair": [1, 2]}


def test_time_going_backwards_restarts_the_trend() -> None:
    book = AlarmBook()
    feed(book, 100.0, 140.0, temps={J1: 60.0})
    _, changes = feed(book, 0.0, 40.0, temps={J1: 60.0})
    assert changes == []


def test_bad_settings_are_rejected() -> None:
    with pytest.raises(ValueError):
        AlarmBook(warn_temperature_c=80.0, limit_temperature_c=80.0)
    with pytest.raises(ValueError):
        AlarmBook(history_size=0)


# --- random sequences -----------------------------------------------------------------------

_BITS = st.sampled_from(
    [
        0,
        0,
        0,
        int(ServoError.OVERLOAD),
        int(ServoError.OVERHEATING),
        int(ServoError.INPUT_VOLTAGE),
        int(ServoError.CHECKSUM),
        int(ServoError.OVERLOAD | ServoError.OVERHEATING),
    ]
)
_EXTERNAL = st.sampled_from([AlarmKind.COLLISION, AlarmKind.WATCHDOG, AlarmKind.COMMUNICATION])
_SOURCES = st.sampled_from(["bus", "loop", "J1", "J2 master/status"])


class AlarmMachine(RuleBasedStateMachine):
    """Every change is reported; latched() is exactly the reported alarms still latched."""

    @initialize()
    def start(self) -> None:
        self.book = AlarmBook(history_size=6, slope_window_s=5.0, horizon_s=30.0)
        self.t = 0.0
        self.max_id = 0
        self.seen: dict[int, Alarm] = {}

    def _note(self, alarms: list[Alarm]) -> None:
        for a in alarms:
            if a.id not in self.seen:
                assert a.id > self.max_id, "ids strictly increase"
                self.max_id = a.id
            self.seen[a.id] = a

    @rule(
        dt=st.floats(0.001, 1.5),
        errors=st.lists(_BITS, min_size=N_SERVOS, max_size=N_SERVOS),
        temps=st.lists(st.floats(20.0, 95.0), min_size=N_SERVOS, max_size=N_SERVOS),
        lims=st.lists(st.sampled_from([0.0, 1.0, 1.0]), min_size=N_SERVOS, max_size=N_SERVOS),
        repeat=st.integers(1, 30),
    )
    def read(
        self, dt: float, errors: list[int], temps: list[float], lims: list[float], repeat: int
    ) -> None:
        r = reading(
            errors=dict(enumerate(errors)), temps=dict(enumerate(temps)), lims=dict(enumerate(lims))
        )
        for _ in range(repeat):
            self.t += dt
            self._note(self.book.update_from_reading(self.t, r))
        active = {(a.kind, a.source) for a in self.book.latched() if a.active}
        for name, e, lim in zip(NAMES, errors, lims, strict=True):
            if e & ServoError.OVERLOAD:
                assert (AlarmKind.OVERLOAD, name) in active
            if e & ServoError.OVERHEATING:
                assert (AlarmKind.OVERHEAT, name) in active
            if lim <= 0:
                assert (AlarmKind.SERVO_SHUTDOWN, name) in active

    @rule(data=st.data())
    def ack(self, data: st.DataObject) -> None:
        ids = [*sorted(self.seen), self.max_id + 1]
        alarm_id = data.draw(st.sampled_from(ids))
        if alarm_id in self.seen and (
            self.seen[alarm_id].latched or alarm_id in {a.id for a in self.book.history()}
        ):
            self._note([self.book.ack(alarm_id, self.t)])
        elif alarm_id > self.max_id:
            with pytest.raises(KeyError):
                self.book.ack(alarm_id, self.t)

    @rule()
    def ack_all(self) -> None:
        self._note(self.book.ack_all(self.t))

    @rule(kind=_EXTERNAL, source=_SOURCES)
    def raise_external(self, kind: AlarmKind, source: str) -> None:
        self._note([self.book.raise_alarm(self.t, kind, source, "event")])

    @rule(kind=st.sampled_from(list(AlarmKind)), source=_SOURCES)
    def clear_external(self, kind: AlarmKind, source: str) -> None:
        cleared = self.book.clear(kind, source, self.t)
        if cleared is not None:
            self._note([cleared])

    @rule(source=st.sampled_from(NAMES), value=st.booleans())
    def set_recoverable(self, source: str, value: bool) -> None:
        self._note(self.book.set_recoverable(source, value))

    @rule(back=st.floats(0.1, 50.0))
    def clock_restart(self, back: float) -> None:
        self.t = max(0.0, self.t - back)

    @invariant()
    def consistent(self) -> None:
        latched = self.book.latched()
        by_id = {a.id: a for a in latched}
        assert len(by_id) == len(latched)
        assert len({(a.kind, a.source) for a in latched}) == len(latched), "no duplicates"
        for alarm_id, a in self.seen.items():
            if a.latched:  # active or unacknowledged: must be listed, as last reported
                assert by_id.get(alarm_id) == a
            else:
                assert alarm_id not in by_id
        assert set(by_id) <= set(self.seen), "nothing latched that was never reported"
        history = self.book.history()
        assert len(history) <= 6
        assert [a.id for a in history] == sorted((a.id for a in history), reverse=True)
        for a in history:
            assert a == self.seen[a.id]


TestAlarmMachine = AlarmMachine.TestCase
TestAlarmMachine.settings = settings(
    max_examples=60,
    stateful_step_count=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


# --- cost -----------------------------------------------------------------------------------


@pytest.mark.parametrize("latched", [False, True])
def test_update_is_cheap_when_nothing_changes(latched: bool) -> None:
    """Not a benchmark: asserts loosely (< 500 µs median).

    Measured on the dev machine (Python 3.11, 20 000 calls): median 4.0 µs quiet at 55 °C,
    4.3 µs with an overload latched, 5.5 µs with an overheat warning latched at 72 °C;
    p99 ≈ 26-36 µs, the once-a-second trend fit.
    """
    book = AlarmBook()
    errors = {J2M: ServoError.OVERLOAD} if latched else {}
    r = reading(errors=errors, temps=55.0)
    for k in range(300):
        book.update_from_reading(k * DT, r)
    durations = []
    for k in range(300, 3300):
        t0 = time.perf_counter_ns()
        book.update_from_reading(k * DT, r)
        durations.append(time.perf_counter_ns() - t0)
    median_us = statistics.median(durations) / 1000.0
    assert median_us < 500.0, median_us
