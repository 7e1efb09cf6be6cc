"""The Dynamixel driver against the emulated bus (a separate process on a pty).

Real protocol bytes through the unmodified dynamixel-sdk; the emulator is backed
by the simulator, so the arm under the bus has real dynamics.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from collections.abc import Iterator
from dataclasses import replace
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest

from controller.impedance import Stage, gains_for
from hardware.backend import JointCommand
from hardware.clock import RealTimeClock
from hardware.config import HardwareConfig, load_hardware_config
from hardware.dynamixel.driver import (
    RECOMMENDED_READ_BUDGET_S,
    BusFaultError,
    DynamixelArm,
    read_adapter_latency_ms,
)
from hardware.dynamixel.emulator import EmulatorProcess
from hardware.errors import BackendStateError, CommunicationError
from hardware.servos import ServoError
from server.loop import ControlLoop, SetTarget, Snapshot
from server.simulate import Scenario, build

# Real-time bus traffic over a pty: run after the parallel tests, with the machine to itself
# (under three pytest-xdist workers at load 7 a closed loop over the bus saw timeouts).
pytestmark = pytest.mark.alone


def tolerant_config() -> HardwareConfig:
    """The packaged configuration with the SDK's default reply budget (16 ms): this
    shared test machine stalls processes for 10–40 ms now and then."""
    config = load_hardware_config()
    return replace(config, bus=replace(config.bus, latency_timer_ms=16.0))


@pytest.fixture(scope="module")
def emulator() -> Iterator[EmulatorProcess]:
    # The U2D2 as the console wants it set up: its FTDI latency timer at 1 ms (what the
    # driver's warning asks for). The hardware file's 4 ms, the emulator's default, would
    # add up to 4 ms to every read and slow the closed-loop test's 10 ms period.
    with EmulatorProcess(baud=1_000_000, seed=0, adapter_latency_ms=1.0) as emu:
        yield emu


@pytest.fixture
def arm(emulator: EmulatorProcess) -> Iterator[DynamixelArm]:
    emulator.command("drop 0")
    emulator.command("corrupt 0")
    emulator.command("delay 0")
    driver = DynamixelArm(tolerant_config(), port=emulator.port, baud=emulator.baud)
    driver.open()
    try:
        yield driver
    finally:
        driver.close()


def test_a_missing_port_is_an_error_with_a_remedy_never_a_fallback() -> None:
    config = load_hardware_config()
    with pytest.raises(CommunicationError) as info:
        DynamixelArm(config, port="/dev/ttyRoboShipNone").open()
    assert "does not exist" in str(info.value) and "dialout" in info.value.remedy
    with pytest.raises(CommunicationError, match="no serial port configured"):
        DynamixelArm(config).open()


def test_open_checks_ids_and_models_and_reports_all_problems(emulator: EmulatorProcess) -> None:
    config = load_hardware_config()
    servos = list(config.servos)
    # Expect J6 (an MX-28) at ID 6 (an MX-106), and J5 at an ID nobody has.
    servos[6] = replace(servos[6], bus_id=6)
    servos[5] = replace(servos[5], bus_id=42)
    wrong = HardwareConfig(bus=config.bus, servos=tuple(servos))
    with pytest.raises(CommunicationError) as info:
        DynamixelArm(wrong, port=emulator.port, baud=emulator.baud).open()
    text = str(info.value)
    assert "J5 (ID 42): no answer" in text
    assert "J6 (ID 6): model 320 (MX-106), expected 29 (MX-28)" in text
    assert "Dynamixel Wizard" in text


def test_full_cycle_reads_and_moves_the_arm(arm: DynamixelArm) -> None:
    first = arm.read()
    assert first.q_rad.shape == (6,) and not first.torque_enabled
    assert np.all(first.temperature_c >= 20) and np.all(first.voltage_v > 10)
    with pytest.raises(BackendStateError, match="enable_torque"):
        arm.write(JointCommand(torque_nm=np.zeros(5), q6_goal_rad=0.0))
    arm.enable_torque()
    t0 = time.perf_counter()
    sent = None
    q6_error = math.inf
    while time.perf_counter() - t0 < 0.5:
        sent = arm.write(JointCommand(torque_nm=np.array([1.5, 0, 0, 0, 0]), q6_goal_rad=0.2))
        reading = arm.read()
        q6_error = min(q6_error, abs(reading.q_rad[5] - 0.2))
    assert sent is not None
    assert sent.torque_nm[0] == pytest.approx(1.5, abs=0.004)
    assert reading.q_rad[0] - first.q_rad[0] > 0.02  # J1 turned the way it was pushed
    # The MX-28 went to its goal (the limp arm then falls onto the rail, which may knock
    # the tool off it again).
    assert q6_error < 0.05
    assert reading.torque_enabled and arm.stats.cycles > 10
    # Joint 2 on the slave alone (its master lost, issue 18): the slave's own Goal Torque
    # carries the whole joint, the master's is 0.
    j2_on_slave = JointCommand(
        torque_nm=np.array([0, 3.0, 0, 0, 0]), q6_goal_rad=0.2, joint2_master_share=0.0
    )
    for _ in range(5):
        sent = arm.write(j2_on_slave)
        reading = arm.read()
    assert sent.torque_nm[1] == pytest.approx(3.0, abs=0.01)
    assert abs(reading.load[1]) < 0.01
    assert abs(reading.load[2]) == pytest.approx(3.0 / 7.44, abs=0.05)
    arm.write(JointCommand(torque_nm=np.zeros(5), q6_goal_rad=0.2))


def test_closed_loop_reaches_a_wall_setpoint_over_the_bus() -> None:
    # A bus of its own, with the arm at rest where the simulator starts it: the module's
    # emulator holds whatever pose the tests before this one left (the full-cycle test pushes
    # J1 and lets the limp arm fall), and from one such pose a CI run saw J2 saturate and the
    # setpoint stall at 7.3 cm, 77 deg.
    with EmulatorProcess(baud=1_000_000, seed=0, adapter_latency_ms=1.0) as emulator:
        _closed_loop_to_the_wall(emulator)


def _closed_loop_to_the_wall(emulator: EmulatorProcess) -> None:
    _, model, target = build(Scenario(wall="inner_hull", u_m=0.9, v_m=0.75))
    clock = RealTimeClock()
    driver = DynamixelArm(tolerant_config(), port=emulator.port, baud=emulator.baud, clock=clock)
    loop = ControlLoop(
        driver,
        model,
        gains_for("improved"),
        clock,
        0.01,
        backend_name="dynamixel",
        park_on_shutdown=False,
    )
    opened = loop.open_lockstep()
    start_q = opened.reading.q_rad.round(3).tolist() if opened.reading is not None else None
    try:
        loop.submit(SetTarget(target=target, setpoint_id="bus"))
        latched: list[bool] = []

        def stop(rec: Snapshot) -> bool:
            done = rec.stage is Stage.COMPLIANT and rec.magnet_on
            latched.append(done)
            return (
                len(latched) > 1
                and latched[-2]
                and done
                and (
                    sum(latched) > 100  # 1 s latched
                )
            )

        # 30 s of real time at most (it latches in about 3 s and stops 1 s later): twice on
        # a loaded 2-core machine (load 4.5; a clean-clone CI beside a profiler) the
        # emulated arm had not latched within 15 s.
        last = loop.run_lockstep(30.0, on_tick=stop)
        assert last is not None
        # What the loop, the driver and the emulator saw, should it not latch (it failed
        # twice under load without saying why).
        story = (
            f"start q {start_q} rad, state {last.state} ({last.reason}), stage {last.stage}, "
            f"transitions {[(t.stage, t.reason) for t in last.transitions]}, "
            f"timing {last.timing}, alarms {[a.get('message') for a in last.alarms]}, "
            f"driver {driver.stats}, emulator {emulator.command('stats')}"
        )
        assert any(latched), story
        assert last.stage is Stage.COMPLIANT, story
        assert last.reading is not None and last.reading.magnet_on
    finally:
        loop.close_lockstep()


def test_corrupted_and_dropped_packets_are_retried_and_counted(
    arm: DynamixelArm, emulator: EmulatorProcess
) -> None:
    emulator.command("corrupt 0.01")
    emulator.command("drop 0.01")
    arm.enable_torque()
    failures = 0
    readings = []
    for _ in range(300):
        try:
            readings.append(arm.read())
        except CommunicationError:
            failures += 1
        arm.write(JointCommand(torque_nm=np.zeros(5), q6_goal_rad=0.0))
    assert arm.stats.retries > 0 and arm.stats.timeouts + arm.stats.corrupt > 0
    assert failures <= 3  # retries absorb 1 % loss
    # Every reading is fresh: timestamps strictly increase.
    times = [r.t_s for r in readings]
    assert all(b > a for a, b in pairwise(times))


def test_consecutive_failures_become_a_bus_fault(
    arm: DynamixelArm, emulator: EmulatorProcess
) -> None:
    arm.read()
    emulator.command("missing 1")
    try:
        errors: list[CommunicationError] = []
        for _ in range(arm.config.bus.max_consecutive_failures):
            with pytest.raises(CommunicationError) as info:
                arm.read()
            errors.append(info.value)
        assert not isinstance(errors[0], BusFaultError)
        assert isinstance(errors[-1], BusFaultError)
        assert arm.stats.consecutive_failures == arm.config.bus.max_consecutive_failures
    finally:
        emulator.command("present 1")
    arm.read()
    assert arm.stats.consecutive_failures == 0


def test_injected_overload_is_a_typed_fault_and_recovers(
    arm: DynamixelArm, emulator: EmulatorProcess
) -> None:
    arm.enable_torque()
    emulator.command("overload 4")  # J3
    reading = arm.read()
    j3 = 3
    assert reading.errors[j3] & ServoError.OVERLOAD
    assert reading.torque_limit[j3] == 0.0
    assert "J3" in reading.shut_down()
    assert arm.cause_cleared(reading, j3)
    arm.restore_torque_limit(j3)
    after = arm.read()
    assert after.torque_limit[j3] == 1.0 and not after.errors[j3] & ServoError.OVERLOAD


def test_200_kbps_works(emulator: EmulatorProcess) -> None:
    with EmulatorProcess(baud=200_000, seed=1) as slow:
        driver = DynamixelArm(tolerant_config(), port=slow.port, baud=200_000)
        driver.open()
        try:
            t0 = time.perf_counter()
            for _ in range(20):
                driver.read()
            per_cycle = (time.perf_counter() - t0) / 20
        finally:
            driver.close()
    # At least the wire time of the bulk read at 200 kbps (request + 7 replies + magnet).
    assert per_cycle > 0.005


def test_the_reports_scheme_polls_one_servo_at_a_time_at_200_kbps() -> None:
    """``bus.scheme = "per_servo"``: a READ per device and a WRITE per goal, each
    answered before the next. Its cycle at 200 kbps costs at least the wire time of its
    14 transactions (13.7 ms: why the report's MATLAB loop could not go past 16 Hz); the
    emulator counts 14 instruction packets and 14 status packets a cycle against the bulk
    scheme's 2 and 8; every status packet parses (no failed cycle) and the readings agree
    with the bulk scheme's on the joint that does not fall (J1, vertical, torque off
    between the two)."""
    base = tolerant_config()
    per_servo = replace(base, bus=replace(base.bus, scheme="per_servo"))
    # Bytes on the wire: 7 READs of 10 bytes (8-byte request, 16-byte status), the
    # magnet board's READ of 1 (8 + 7), 6 WRITEs of Goal Torque (9-byte request, 6-byte
    # status); 10 bits a byte.
    wire_s = (7 * (8 + 16) + (8 + 7) + 6 * (9 + 6)) * 10 / 200_000
    assert wire_s == pytest.approx(0.01365)
    cycles: dict[str, float] = {}
    traffic: dict[str, tuple[int, int]] = {}
    q: dict[str, np.ndarray] = {}
    with EmulatorProcess(baud=200_000, seed=1) as slow:
        for name, config in (("per_servo", per_servo), ("bulk", base)):
            driver = DynamixelArm(config, port=slow.port, baud=200_000)
            driver.open()
            try:
                driver.enable_torque()
                hold = JointCommand(torque_nm=np.zeros(5), q6_goal_rad=0.0)
                driver.read()
                driver.write(hold)  # the MX-28's goal changes once, here
                before = slow.command("stats")["stats"]
                t0 = time.perf_counter()
                for _ in range(10):
                    reading = driver.read()
                    driver.write(hold)
                cycles[name] = (time.perf_counter() - t0) / 10
                after = slow.command("stats")["stats"]
                traffic[name] = (
                    after["packets"] - before["packets"],
                    after["replies"] - before["replies"],
                )
                q[name] = reading.q_rad
                assert driver.stats.cycles >= 11 and driver.stats.failed_cycles == 0
            finally:
                driver.close()
    assert cycles["per_servo"] >= wire_s
    # Per cycle: 8 READs and 6 WRITEs, each answered; one BULK_READ (8 replies) and one
    # SYNC_WRITE (none).
    assert traffic == {"per_servo": (140, 140), "bulk": (20, 80)}
    assert abs(q["per_servo"][0] - q["bulk"][0]) < 0.01
    assert np.all(np.isfinite(q["per_servo"]))


@pytest.mark.hardware
def test_real_arm_answers() -> None:
    """Against the real arm: ``pytest --run-hardware -m hardware`` (port in the hardware file)."""
    config = load_hardware_config()
    if not config.bus.port:
        pytest.skip("no port configured for the real arm")
    with DynamixelArm(config) as driver:
        reading = driver.read()
        assert np.all(np.isfinite(reading.q_rad))


def test_a_lost_reply_costs_at_most_the_read_budget_not_three_sdk_timeouts(
    emulator: EmulatorProcess,
) -> None:
    """The retry time is bounded, with a read budget: with a servo that never answers
    (every attempt of the BULK_READ loses its reply), a read gives up within the read
    budget plus one short attempt, inside the 10 ms control period. dynamixel-sdk
    alone waits wire + 2 x LATENCY_TIMER + 2 ms (11.3 ms at 1 Mbps with the packaged
    4 ms) per attempt, three attempts: 34 ms, three and a half periods lost to one
    missing reply."""
    config = load_hardware_config()  # the packaged bus settings (4 ms latency timer)
    emulator.command("drop 0")
    emulator.command("corrupt 0")
    driver = DynamixelArm(
        config, port=emulator.port, baud=emulator.baud, read_budget_s=RECOMMENDED_READ_BUDGET_S
    )
    driver.open()
    try:
        for _ in range(30):  # the driver learns how long a good read takes
            with contextlib.suppress(CommunicationError):  # the host may stall one
                driver.read()
        assert driver.stats.cycles > 20
        emulator.command("missing 4")  # J3: it and every servo after it go silent
        for _ in range(2):  # replies of a read this stalled host made late may still come
            with contextlib.suppress(CommunicationError):
                driver.read()
        spent = []
        for _ in range(15):
            t0 = time.perf_counter()
            with contextlib.suppress(CommunicationError):
                driver.read()
                continue  # a late reply taken for this read's (see the module notes)
            spent.append(time.perf_counter() - t0)
    finally:
        emulator.command("present 4")
        driver.close()
    assert len(spent) >= 12
    median_s = float(np.median(spent))
    assert median_s < 0.0095, [round(t * 1000, 1) for t in spent]
    assert min(spent) < 0.007 + 0.0015
    assert pytest.approx(0.007) == RECOMMENDED_READ_BUDGET_S


def test_a_port_that_disappears_is_a_communication_error_and_close_is_quick() -> None:
    """The USB adapter unplugged (here: the emulator and its pty gone). Every call is a
    typed CommunicationError naming the port (never an OSError or termios.error from
    inside the SDK), and close() returns at once: there is no bus to send torque-off on."""
    with EmulatorProcess(baud=1_000_000, seed=2) as emu:
        driver = DynamixelArm(tolerant_config(), port=emu.port, baud=emu.baud)
        driver.open()
        driver.enable_torque()
        driver.read()
        port = emu.port
    # The emulator process is gone, and its pty with it.
    errors: list[CommunicationError] = []
    t0 = time.perf_counter()
    for _ in range(3):
        try:
            driver.read()
        except CommunicationError as exc:
            errors.append(exc)
        with contextlib.suppress(CommunicationError):
            driver.write(JointCommand(torque_nm=np.zeros(5), q6_goal_rad=0.0))
    took_s = time.perf_counter() - t0
    assert len(errors) == 3 and all(port in str(e) for e in errors), errors
    assert "gone" in str(errors[-1])
    assert took_s < 0.5
    t0 = time.perf_counter()
    driver.close()
    assert time.perf_counter() - t0 < 0.2
    driver.close()  # idempotent


# --- the USB adapter's latency timer, from sysfs ------------------------------------------------

DRIVER_LOG = "hardware.dynamixel.driver"


def fake_sysfs(root: Path, tty: str, latency: str | None) -> Path:
    """``root/<tty>/latency_timer`` as ``ftdi_sio`` publishes it (``None``: no entry)."""
    if latency is not None:
        (root / tty).mkdir(parents=True)
        (root / tty / "latency_timer").write_text(latency + "\n", encoding="ascii")
    return root


def test_the_latency_timer_is_read_from_the_ports_real_name(tmp_path: Path) -> None:
    """``/dev/serial/by-id/...`` is a symlink to ``/dev/ttyUSB0``: the sysfs entry is the
    real path's name. A pty, a missing entry or garbage: no reading."""
    sysfs = fake_sysfs(tmp_path / "sysfs", "ttyUSB0", "16")
    dev = tmp_path / "dev"
    dev.mkdir()
    (dev / "ttyUSB0").touch()
    by_id = dev / "usb-FTDI_USB__-__Serial_Converter_FT0ABCDE-if00-port0"
    by_id.symlink_to(dev / "ttyUSB0")
    assert read_adapter_latency_ms(str(by_id), sysfs) == 16
    assert read_adapter_latency_ms(str(dev / "ttyUSB0"), sysfs) == 16
    assert read_adapter_latency_ms("/dev/pts/3", sysfs) is None
    fake_sysfs(sysfs, "ttyUSB1", "sixteen")
    assert read_adapter_latency_ms(str(dev / "ttyUSB1"), sysfs) is None


@pytest.mark.parametrize(("latency", "expected"), [("16", 16), ("1", 1), (None, None)])
def test_open_reads_the_adapters_latency_timer_and_warns_above_1_ms(
    emulator: EmulatorProcess,
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    latency: str | None,
    expected: int | None,
) -> None:
    """Against the emulator's pty, with a sysfs root where that pty's name has a
    ``latency_timer`` (16: the factory value, a warning with the remedy; 1: none) or has
    none (a pty on a real machine: no reading, no warning)."""
    tty = os.path.basename(os.path.realpath(emulator.port))
    sysfs = fake_sysfs(tmp_path, tty, latency)
    driver = DynamixelArm(
        tolerant_config(), port=emulator.port, baud=emulator.baud, sysfs_root=sysfs
    )
    assert driver.adapter_latency_ms is None  # not read before open
    with caplog.at_level(logging.WARNING, logger=DRIVER_LOG):
        driver.open()
    try:
        assert driver.adapter_latency_ms == expected
        driver.read()
    finally:
        driver.close()
    warnings = [r.getMessage() for r in caplog.records if r.name == DRIVER_LOG]
    if expected == 16:
        assert len(warnings) == 1, warnings  # 16 ms is within the tolerant 16 ms budget
        text = warnings[0]
        assert "latency timer" in text and "16 ms" in text and emulator.port in text
        assert f"echo 1 | sudo tee /sys/bus/usb-serial/devices/{tty}/latency_timer" in text
        assert 'ATTR{latency_timer}="1"' in text and 'DRIVER=="ftdi_sio"' in text
    else:
        assert warnings == []


def test_an_adapter_slower_than_the_reply_budget_is_called_out(
    emulator: EmulatorProcess, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The packaged bus.latency_timer_ms is 4 ms: a factory 16 ms adapter behind it
    would have the SDK give up on replies still in the chip; open says so too."""
    tty = os.path.basename(os.path.realpath(emulator.port))
    sysfs = fake_sysfs(tmp_path, tty, "16")
    driver = DynamixelArm(
        load_hardware_config(), port=emulator.port, baud=emulator.baud, sysfs_root=sysfs
    )
    with caplog.at_level(logging.WARNING, logger=DRIVER_LOG):
        driver.open()
    driver.close()
    warnings = [r.getMessage() for r in caplog.records if r.name == DRIVER_LOG]
    assert len(warnings) == 2
    assert "exceeds bus.latency_timer_ms (4 ms)" in warnings[1]


def test_a_factory_16_ms_adapter_works_with_the_sdks_16_ms_budget() -> None:
    """Every reply held up to 16 ms in the (emulated) FTDI chip: with bus.latency_timer_ms
    = 16 the SDK waits wire + 2 x 16 + 2 ms, so open (pings, configuration writes) and
    reads go through, every status packet accounted for."""
    with EmulatorProcess(baud=1_000_000, seed=4, adapter_latency_ms=16.0) as emu:
        assert emu.info["adapter"]["latency_timer_ms"] == 16.0
        driver = DynamixelArm(tolerant_config(), port=emu.port, baud=emu.baud)
        driver.open()
        try:
            for _ in range(10):
                driver.read()
            assert driver.stats.cycles == 10 and driver.stats.failed_cycles == 0
        finally:
            driver.close()
