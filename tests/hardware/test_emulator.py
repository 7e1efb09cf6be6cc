"""The emulated Protocol 1.0 bus: the unmodified dynamixel-sdk against the emulator
process on a pty (real bytes, real timing), and the in-process core."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any, Literal

import numpy as np
import pytest
from dynamixel_sdk import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupBulkRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)
from dynamixel_sdk import port_handler as sdk_port_handler

from hardware.backend import JointCommand, JointReading
from hardware.config import HardwareConfig, load_hardware_config
from hardware.dynamixel import control_table as ct
from hardware.dynamixel.emulator import (
    FT232H_PACKET_BYTES,
    FT232R_PACKET_BYTES,
    REPLY_PROCESSING_S,
    BusEmulator,
    EmulatorProcess,
    FtdiAdapter,
    adapter_latency_ms,
    baud_register,
)
from hardware.dynamixel.protocol import (
    BROADCAST_ID,
    Instruction,
    instruction_packet,
    parse_packet,
    status_packet,
    wire_time_s,
)
from hardware.servos import (
    AMPS_PER_TORQUE_UNIT,
    RAD_PER_COUNT,
    RAD_S_PER_SPEED_UNIT,
    ServoError,
    decode_sign_magnitude,
    encode_sign_magnitude,
)

# Real-time bus traffic over a pty: run after the parallel tests, with the machine to itself
# (under three pytest-xdist workers at load 7 a closed loop over the bus saw timeouts).
pytestmark = pytest.mark.alone

BAUD = 200_000
REG = ct.MX106_TABLE
CONFIG = load_hardware_config()
SERVO_IDS = [s.bus_id for s in CONFIG.servos]
MX106_IDS = [s.bus_id for s in CONFIG.servos if s.model == "MX-106"]
MAGNET_ID = CONFIG.bus.magnet_id


class AnyBaudPortHandler(PortHandler):
    """dynamixel-sdk 4.1.0 refuses 200 kbps; pyserial sets it with BOTHER on Linux."""

    def getCFlagBaud(self, baudrate: int) -> int:
        return int(baudrate)


# --- the emulator process and the SDK on its pty -------------------------------------------------


@pytest.fixture(scope="module", autouse=True)
def short_timeouts() -> Iterator[None]:
    old = sdk_port_handler.LATENCY_TIMER
    sdk_port_handler.LATENCY_TIMER = 4  # a missing reply is noticed after ≈ 10 ms
    yield
    sdk_port_handler.LATENCY_TIMER = old


@pytest.fixture(scope="module")
def emu() -> Iterator[EmulatorProcess]:
    # No USB adapter: these tests measure the bus itself (wire time, Return Delay Time);
    # an FTDI latency timer would round every reply up to its next expiry. The adapter
    # has its own tests below and the driver's run with it.
    with EmulatorProcess(baud=BAUD, seed=3, adapter_latency_ms=0) as process:
        yield process
    assert not process.running


class Bus:
    """The unmodified SDK on the emulator's pty.

    Transactions expected to succeed are repeated after a timeout, as the driver does:
    this machine (a VM) now and then stalls a process for 10–40 ms, longer than the
    short reply timeout used here. After a retry, late replies are let through and
    flushed so that they cannot pass for the answer to the next request.
    """

    def __init__(self, port: PortHandler) -> None:
        self.port = port
        self.ph = PacketHandler(1.0)

    def retry(self, call: Callable[[], tuple[Any, ...]], comm_index: int) -> tuple[Any, ...]:
        result = call()
        for _ in range(3):
            if result[comm_index] != COMM_RX_TIMEOUT:
                break
            time.sleep(0.05)
            self.port.clearPort()
            result = call()
        return result

    def read(
        self, bus_id: int, name: str, *, table: dict[str, ct.Register] = REG, retry: bool = True
    ) -> tuple[int, int, int]:
        reg = table[name]
        fn = self.ph.read1ByteTxRx if reg.size == 1 else self.ph.read2ByteTxRx

        def call() -> tuple[Any, ...]:
            return tuple(fn(self.port, bus_id, reg.address))

        value, comm, error = self.retry(call, 1) if retry else call()
        return int(value), int(comm), int(error)

    def write(
        self, bus_id: int, name: str, value: int, *, table: dict[str, ct.Register] = REG
    ) -> tuple[int, int]:
        reg = table[name]
        fn = self.ph.write1ByteTxRx if reg.size == 1 else self.ph.write2ByteTxRx
        comm, error = self.retry(lambda: tuple(fn(self.port, bus_id, reg.address, value)), 0)
        return int(comm), int(error)

    def ping(self, bus_id: int, *, retry: bool = True) -> tuple[int, int, int]:
        def call() -> tuple[Any, ...]:
            return tuple(self.ph.ping(self.port, bus_id))

        model, comm, error = self.retry(call, 1) if retry else call()
        return int(model), int(comm), int(error)

    def bulk_read(
        self, blocks: list[tuple[int, int, int]], *, retry: bool = True
    ) -> list[tuple[list[int], int, int]]:
        """BULK_READ of ``(id, address, length)`` blocks the 4.1.0 way: ``bulkReadTx`` by
        hand (``GroupBulkRead.txPacket`` raises TypeError), then ``readRx`` per ID (keeps
        the error byte)."""
        group = GroupBulkRead(self.port, self.ph)
        for bus_id, address, length in blocks:
            assert group.addParam(bus_id, address, length)
        group.makeParam()
        out: list[tuple[list[int], int, int]] = []
        for _ in range(4 if retry else 1):
            self.port.clearPort()
            assert self.ph.bulkReadTx(self.port, group.param, 3 * len(blocks)) == COMM_SUCCESS
            out = []
            for bus_id, _, length in blocks:
                data, comm, error = self.ph.readRx(self.port, bus_id, length)
                out.append((list(data), int(comm), int(error)))
            self.port.is_using = False
            if all(c != COMM_RX_TIMEOUT for _, c, _ in out):
                break
            time.sleep(0.05)
        return out

    def sync_write(self, name: str, values: dict[int, int]) -> None:
        reg = REG[name]
        group = GroupSyncWrite(self.port, self.ph, reg.address, reg.size)
        for bus_id, value in values.items():
            data = [value & 0xFF] if reg.size == 1 else [value & 0xFF, value >> 8]
            assert group.addParam(bus_id, data)
        assert group.txPacket() == COMM_SUCCESS

    def raw(self, packet: bytes, reply_bytes: int = 6) -> tuple[list[int], int]:
        """Send hand-made bytes, wait for one status packet."""
        self.port.clearPort()
        self.port.writePort(packet)
        self.port.setPacketTimeout(reply_bytes)
        rx, result = self.ph.rxPacket(self.port)
        return list(rx), int(result)

    def ping_raw(self, bus_id: int) -> int:
        """A PING alone (the SDK's ``ping`` also READs the model number)."""
        return int(self.ph.txRxPacket(self.port, [0xFF, 0xFF, bus_id, 2, Instruction.PING, 0])[1])

    def assert_silent(self, wait_s: float = 0.02) -> None:
        time.sleep(wait_s)
        assert self.port.getBytesAvailable() == 0


@pytest.fixture(scope="module")
def bus(emu: EmulatorProcess) -> Iterator[Bus]:
    handler = AnyBaudPortHandler(emu.port)
    handler.baudrate = BAUD
    assert handler.openPort()
    yield Bus(handler)
    handler.closePort()


@pytest.fixture(autouse=True)
def clear_faults(request: pytest.FixtureRequest) -> Iterator[None]:
    yield
    if "emu" in request.fixturenames:
        assert request.getfixturevalue("emu").command("clear")["ok"]


OK = (COMM_SUCCESS, 0)


def test_ping_every_id_reports_its_model(bus: Bus) -> None:
    for s in CONFIG.servos:
        assert bus.ping(s.bus_id) == (s.spec.model_number, *OK), s.name
    models = [bus.ping(i)[0] for i in SERVO_IDS]
    assert models == [ct.MODEL_MX106] * 6 + [ct.MODEL_MX28]
    assert bus.ping(MAGNET_ID) == (ct.MODEL_MAGNET_BOARD, *OK)
    assert bus.ping(42, retry=False)[1] == COMM_RX_TIMEOUT


def test_sdk_refuses_200k_without_the_cflag_override(emu: EmulatorProcess) -> None:
    plain = PortHandler(emu.port)
    assert plain.openPort()  # at the SDK's default 1 Mbps
    try:
        assert plain.setBaudRate(BAUD) is False
    finally:
        plain.closePort()
    fixed = AnyBaudPortHandler(emu.port)
    assert fixed.setBaudRate(BAUD)
    assert fixed.ser.baudrate == BAUD
    fixed.closePort()


def test_factory_values_and_write_read_back(bus: Bus) -> None:
    assert bus.read(4, "ID") == (4, *OK)
    assert bus.read(4, "Baud Rate")[0] == baud_register(BAUD) == 9
    assert bus.read(4, "Status Return Level")[0] == 2
    assert bus.read(4, "Torque Limit")[0] == 1023
    assert bus.read(4, "Shutdown")[0] == 36
    assert bus.write(4, "P Gain", 40) == OK
    assert bus.read(4, "P Gain") == (40, *OK)
    assert bus.write(4, "P Gain", 32) == OK
    assert bus.write(5, "Punch", 300) == OK
    assert bus.read(5, "Punch") == (300, *OK)
    # Read-only register, value out of range, past the end of the table: Range error.
    assert bus.write(5, "Present Position", 7) == (COMM_SUCCESS, ServoError.RANGE)
    assert bus.write(5, "Punch", 5000) == (COMM_SUCCESS, ServoError.RANGE)
    assert bus.read(5, "Punch")[0] == 300
    past_end = {"x": replace(REG["LED"], address=ct.TABLE_BYTES)}
    assert bus.write(5, "x", 1, table=past_end) == (COMM_SUCCESS, ServoError.RANGE)
    assert bus.write(5, "Punch", 0) == OK


def _ping_ms(bus: Bus, bus_id: int, n: int = 15) -> float:
    times: list[float] = []
    while len(times) < n:
        t0 = time.perf_counter()
        if bus.ping_raw(bus_id) == COMM_SUCCESS:
            times.append(time.perf_counter() - t0)
        else:  # a stall of this machine (see Bus): let the late reply come, then flush it
            time.sleep(0.05)
            bus.port.clearPort()
    return min(times) * 1000.0


def test_return_delay_time_and_wire_time_show_in_a_ping(bus: Bus) -> None:
    wire_ms = wire_time_s(6 + 6, BAUD) * 1000.0  # 6-byte PING + 6-byte status = 0.6 ms
    slow = _ping_ms(bus, 1)  # factory RDT 250 = 500 µs
    assert bus.write(1, "Return Delay Time", 0) == OK
    try:
        fast = _ping_ms(bus, 1)
    finally:
        assert bus.write(1, "Return Delay Time", 250) == OK
    assert slow >= wire_ms + 0.5
    assert fast >= wire_ms
    assert 0.3 < slow - fast < 2.0


def test_bulk_read_returns_all_seven_and_the_magnet(bus: Bus) -> None:
    group = GroupBulkRead(bus.port, bus.ph)
    group.addParam(1, 36, 2)
    with pytest.raises(TypeError):  # the 4.1.0 defect the workaround exists for
        group.txPacket()
    bus.port.is_using = False
    blocks = [(i, ct.CYCLE_READ_ADDRESS, ct.CYCLE_READ_LENGTH) for i in SERVO_IDS]
    blocks.append((MAGNET_ID, ct.MAGNET_TABLE["Magnet Energised"].address, 1))
    results = bus.bulk_read(blocks)
    assert [c for _, c, _ in results] == [COMM_SUCCESS] * 8
    for data, _, error in results[:7]:
        assert len(data) == ct.CYCLE_READ_LENGTH and error == 0
        assert data[0] | data[1] << 8 == 1023  # Torque Limit
        assert 110 <= data[8] <= 130  # Present Voltage ≈ 12 V
        assert 20 <= data[9] <= 40  # Present Temperature
    assert results[7][0] in ([0], [1])


def test_magnet_board_switches_the_magnet(bus: Bus) -> None:
    table = ct.MAGNET_TABLE
    assert bus.write(MAGNET_ID, "Magnet Enable", 1, table=table) == OK
    assert bus.read(MAGNET_ID, "Magnet Energised", table=table) == (1, *OK)
    assert bus.write(MAGNET_ID, "Magnet Enable", 0, table=table) == OK
    assert bus.read(MAGNET_ID, "Magnet Energised", table=table) == (0, *OK)


def test_sync_written_goal_torque_moves_the_arm(bus: Bus) -> None:
    bus.sync_write("Torque Ctrl Mode Enable", dict.fromkeys(MX106_IDS, 1))
    bus.sync_write("Goal Torque", dict.fromkeys(MX106_IDS, 0))
    bus.sync_write("Torque Enable", dict.fromkeys(SERVO_IDS, 1))
    try:
        q0 = bus.read(1, "Present Position")[0]
        goals = dict.fromkeys(MX106_IDS, 0)
        goals[1] = encode_sign_magnitude(200)  # J1 ≈ 1.5 N·m, 20 % of the maximum
        bus.sync_write("Goal Torque", goals)
        time.sleep(0.02)
        load, comm, _ = bus.read(1, "Present Load")  # until back-EMF caps it (≈ 0.3 s)
        assert comm == COMM_SUCCESS and decode_sign_magnitude(load) > 100
        time.sleep(0.1)
        assert decode_sign_magnitude(bus.read(1, "Present Speed")[0]) > 0
        q1 = bus.read(1, "Present Position")[0]
        assert 10 < (q1 - q0) % 4096 < 2048  # moved in the positive direction
    finally:
        bus.sync_write("Goal Torque", dict.fromkeys(MX106_IDS, 0))
        bus.sync_write("Torque Enable", dict.fromkeys(SERVO_IDS, 0))
    assert bus.read(1, "Torque Enable")[0] == 0


def test_overload_sets_the_error_bit_until_torque_limit_is_rewritten(
    emu: EmulatorProcess, bus: Bus
) -> None:
    answer = emu.command("overload 2")
    assert answer["ok"] and answer["errors"] & ServoError.OVERLOAD
    value, comm, error = bus.read(2, "Torque Limit")
    assert (value, comm) == (0, COMM_SUCCESS) and error & ServoError.OVERLOAD
    blocks = [(i, ct.CYCLE_READ_ADDRESS, ct.CYCLE_READ_LENGTH) for i in SERVO_IDS]
    errors = [e for _, _, e in bus.bulk_read(blocks)]
    assert errors[1] & ServoError.OVERLOAD and errors[0] == errors[2] == 0
    assert bus.ping(2)[2] & ServoError.OVERLOAD
    assert bus.write(2, "Torque Limit", 1023) == OK
    assert bus.read(2, "Torque Limit") == (1023, *OK)


def test_overheat_shuts_down_until_cooled(emu: EmulatorProcess, bus: Bus) -> None:
    assert emu.command("overheat 4")["ok"]
    assert bus.read(4, "Present Temperature")[0] == 85
    value, _, error = bus.read(4, "Torque Limit")
    assert value == 0 and error & ServoError.OVERHEATING
    # Still hot: the rewrite is accepted, and the servo shuts down again at once.
    assert bus.write(4, "Torque Limit", 1023)[0] == COMM_SUCCESS
    assert bus.read(4, "Torque Limit")[0] == 0
    assert emu.command("overheat 4 30")["ok"]
    assert bus.write(4, "Torque Limit", 1023) == OK
    assert bus.read(4, "Torque Limit") == (1023, *OK)


def test_low_supply_voltage_sets_the_voltage_bit(emu: EmulatorProcess, bus: Bus) -> None:
    assert emu.command("voltage 5")["ok"]
    try:
        time.sleep(0.05)  # the servos sample the supply every 10 ms
        value, _, error = bus.read(6, "Present Voltage")
        assert value <= 50 and error & ServoError.INPUT_VOLTAGE
    finally:
        assert emu.command("voltage 12")["ok"]
    time.sleep(0.05)
    assert bus.read(6, "Present Voltage")[2] == 0


def test_missing_servo_times_out_and_silences_the_rest_of_a_bulk_read(
    emu: EmulatorProcess, bus: Bus
) -> None:
    assert emu.command("missing 3")["missing"] == [3]
    assert bus.ping(3, retry=False)[1] == COMM_RX_TIMEOUT
    blocks = [(i, 36, 2) for i in SERVO_IDS]
    comms = [c for _, c, _ in bus.bulk_read(blocks, retry=False)]
    assert comms[2:] == [COMM_RX_TIMEOUT] * 5
    assert emu.command("present 3")["missing"] == []
    comms = [c for _, c, _ in bus.bulk_read(blocks)]
    assert comms == [COMM_SUCCESS] * 7


def test_corrupted_replies_are_reported_by_the_sdk(emu: EmulatorProcess, bus: Bus) -> None:
    assert emu.command("corrupt 1.0")["ok"]
    assert bus.read(1, "ID")[1] == COMM_RX_CORRUPT
    assert bus.write(1, "LED", 0)[0] == COMM_RX_CORRUPT
    assert emu.command("corrupt 0")["ok"]
    assert bus.read(1, "ID") == (1, *OK)
    assert emu.command("stats")["stats"]["corrupted"] >= 2


def test_drop_and_delay_faults(emu: EmulatorProcess, bus: Bus) -> None:
    assert emu.command("drop 1")["ok"]
    assert bus.read(1, "ID", retry=False)[1] == COMM_RX_TIMEOUT
    assert emu.command("drop 0")["ok"]
    assert emu.command("delay 5")["delay_ms"] == 5.0
    t0 = time.perf_counter()
    assert bus.read(1, "ID")[1] == COMM_SUCCESS
    assert time.perf_counter() - t0 >= 0.005
    stats = emu.command("stats")["stats"]
    assert stats["dropped"] >= 1 and stats["packets"] > stats["dropped"]
    assert emu.command("bogus")["ok"] is False
    assert emu.command("drop 2")["ok"] is False
    assert emu.command("missing 77")["ok"] is False


def test_bad_checksum_gets_the_checksum_error_bit(emu: EmulatorProcess, bus: Bus) -> None:
    before = emu.command("stats")["stats"]["checksum_errors"]
    bad = bytearray(instruction_packet(1, Instruction.READ, bytes([3, 1])))
    bad[-1] ^= 0x55
    rx, comm = bus.raw(bytes(bad))
    if comm == COMM_RX_TIMEOUT:  # a stall of this machine, see Bus
        rx, comm = bus.raw(bytes(bad))
    assert comm == COMM_SUCCESS and rx[2] == 1 and rx[4] & ServoError.CHECKSUM
    led = REG["LED"].address
    bad = bytearray(instruction_packet(BROADCAST_ID, Instruction.WRITE, bytes([led, 1])))
    bad[-1] ^= 0x55
    bus.port.clearPort()
    bus.port.writePort(bytes(bad))
    bus.assert_silent()
    assert bus.read(1, "LED")[0] == 0  # dropped, not executed
    assert emu.command("stats")["stats"]["checksum_errors"] >= before + 2


def test_broadcast_write_gets_no_reply(bus: Bus) -> None:
    led = REG["LED"].address
    bus.port.clearPort()
    bus.port.writePort(instruction_packet(BROADCAST_ID, Instruction.WRITE, bytes([led, 1])))
    bus.assert_silent()
    assert [bus.read(i, "LED")[0] for i in SERVO_IDS] == [1] * 7
    assert bus.ph.write1ByteTxOnly(bus.port, BROADCAST_ID, led, 0) == COMM_SUCCESS
    bus.assert_silent()
    assert [bus.read(i, "LED")[0] for i in SERVO_IDS] == [0] * 7


def test_status_return_level_0_answers_only_ping(bus: Bus) -> None:
    # The reply follows the level the packet arrived under.
    assert bus.write(4, "Status Return Level", 0) == OK
    try:
        assert bus.read(4, "ID", retry=False)[1] == COMM_RX_TIMEOUT
        assert bus.retry(lambda: (bus.ping_raw(4),), 0)[0] == COMM_SUCCESS
        assert bus.ping(4, retry=False)[1] == COMM_RX_TIMEOUT  # the SDK's ping READs too
        assert bus.bulk_read([(4, 3, 1)], retry=False)[0][1] == COMM_RX_TIMEOUT
    finally:
        srl = REG["Status Return Level"].address
        assert bus.ph.write1ByteTxOnly(bus.port, 4, srl, 2) == COMM_SUCCESS
        time.sleep(0.01)
    assert bus.read(4, "ID") == (4, *OK)


def test_emulator_process_exits_cleanly() -> None:
    process = EmulatorProcess(baud=1_000_000, wire_timing=False, seed=1).start()
    try:
        assert process.info["wire_timing"] is False
        assert process.command("stats")["stats"]["packets"] == 0
        proc = process._proc
    finally:
        process.close()
    assert proc is not None and proc.returncode == 0  # reaped, exited cleanly
    process.close()  # idempotent
    assert not os.path.exists(process.port)  # the pty went with the process


def test_the_adapter_is_on_by_default_and_3_mbps_works_through_the_pty() -> None:
    """The port line says which adapter sits in front of the bus: by default an FT232H
    (512-byte packets) with the hardware file's latency timer; ``--adapter-latency-ms 0``
    removes it. At 3 Mbps (termios B3000000 on the pty, the SDK's own list) the
    unmodified SDK pings every servo through it."""
    with EmulatorProcess(baud=3_000_000, seed=1) as process:
        assert process.info["adapter"] == {
            "latency_timer_ms": CONFIG.bus.latency_timer_ms,
            "packet_bytes": FT232H_PACKET_BYTES,
        }
        assert process.info["reply_processing_us"] == pytest.approx(REPLY_PROCESSING_S * 1e6)
        port = PortHandler(process.port)
        port.baudrate = 3_000_000
        assert port.openPort()
        try:
            ph = PacketHandler(1.0)
            answers = []
            for s in CONFIG.servos:
                for _ in range(3):  # a stall of this machine, see Bus
                    try:
                        answer = ph.ping(port, s.bus_id)
                    except IndexError:
                        # The SDK's ping is a PING then a READ of the model number; after
                        # a stall the late status of the PING came as the READ's (no
                        # data: the SDK indexes an empty list). Seen at load 7.
                        answer = (0, COMM_RX_CORRUPT, 0)
                    if answer[1] == COMM_SUCCESS:
                        break
                    time.sleep(0.05)
                    port.clearPort()  # a late status left over must not answer the next
                answers.append(answer)
        finally:
            port.closePort()
        assert [a[0] for a in answers if a[1] == COMM_SUCCESS] == [
            s.spec.model_number for s in CONFIG.servos
        ]
        assert process.command("stats")["stats"]["replies"] >= 2 * len(CONFIG.servos)
    with EmulatorProcess(baud=3_000_000, seed=1, adapter_latency_ms=0) as bare:
        assert bare.info["adapter"] is None


def test_the_emulator_asks_for_real_time_priority_and_says_what_it_got() -> None:
    """Servo firmware answers whatever the host does: the emulator runs SCHED_FIFO where
    the OS grants it (root here and in CI) and says so in its port line; with
    ``--realtime-priority 0`` it does not ask."""
    with EmulatorProcess(baud=1_000_000, seed=1) as process:
        granted = str(process.info["realtime"])
    if sys.platform.startswith("linux") and os.geteuid() == 0:
        assert granted.startswith("SCHED_FIFO priority 60"), granted
    else:
        assert granted.startswith(("SCHED_FIFO", "normal scheduling")), granted
    with EmulatorProcess(baud=1_000_000, seed=1, extra_args=["--realtime-priority", "0"]) as p:
        assert str(p.info["realtime"]).startswith("normal scheduling (real-time priority not")


# --- the core, in-process --------------------------------------------------------------------


class FakeSim:
    """Just enough of SimulatedArm to see what the emulator asks of it."""

    def __init__(self) -> None:
        self.q = np.zeros(6)
        self.dq = np.zeros(6)
        self.load = np.zeros(7)
        self.errors = np.zeros(7, dtype=np.int64)
        self.limit = np.ones(7)
        self.temperature = np.full(7, 30.0)
        self.voltage = 12.0
        self.magnet = False
        self.enabled = False
        self.commands: list[JointCommand] = []
        self.restored: list[int | None] = []

    def read(self) -> JointReading:
        return JointReading(
            t_s=1.0,
            q_rad=self.q,
            dq_rad_s=self.dq,
            load=self.load,
            temperature_c=self.temperature,
            voltage_v=np.full(7, self.voltage),
            errors=self.errors,
            torque_limit=self.limit,
            torque_enabled=self.enabled,
            magnet_on=self.magnet,
        )

    def write(self, command: JointCommand) -> JointCommand:
        assert self.enabled
        self.commands.append(command)
        return command

    def enable_torque(self) -> None:
        self.enabled = True

    def disable_torque(self) -> None:
        self.enabled = False

    def set_magnet(self, on: bool) -> None:
        self.magnet = on

    def restore_torque_limit(self, servo: int | None = None) -> None:
        assert servo is not None
        self.restored.append(servo)
        self.errors[servo] &= ~int(ServoError.OVERLOAD)
        self.limit[servo] = 1.0

    def force_overload(self, servo: int) -> None:
        self.errors[servo] |= int(ServoError.OVERLOAD)
        self.limit[servo] = 0.0

    def set_temperature(self, servo: int, temperature_c: float) -> None:
        self.temperature[servo] = temperature_c

    def set_supply_voltage(self, voltage_v: float) -> None:
        self.voltage = voltage_v


def make(
    config: HardwareConfig = CONFIG, *, wire_timing: bool = True, seed: int = 0
) -> tuple[BusEmulator, FakeSim]:
    sim = FakeSim()
    return BusEmulator(config, sim, baud=1_000_000, wire_timing=wire_timing, seed=seed), sim


def parse(reply: bytes) -> tuple[int, int, bytes]:
    pkt, _ = parse_packet(reply)
    assert pkt is not None and pkt.checksum_ok
    return pkt.servo_id, pkt.code, pkt.params


def read(emu: BusEmulator, bus_id: int, name: str, table: dict[str, ct.Register] = REG) -> int:
    reg = table[name]
    replies = emu.handle(
        instruction_packet(bus_id, Instruction.READ, bytes([reg.address, reg.size]))
    )
    _, _, data = parse(replies[0][1])
    return int.from_bytes(data, "little")


def write(emu: BusEmulator, bus_id: int, name: str, value: int) -> list[tuple[float, bytes]]:
    reg = REG[name]
    data = bytes([reg.address]) + value.to_bytes(reg.size, "little")
    return emu.handle(instruction_packet(bus_id, Instruction.WRITE, data))


def sync(emu: BusEmulator, name: str, values: dict[int, int]) -> None:
    reg = REG[name]
    params = bytes([reg.address, reg.size])
    for bus_id, value in values.items():
        params += bytes([bus_id]) + value.to_bytes(reg.size, "little")
    assert emu.handle(instruction_packet(BROADCAST_ID, Instruction.SYNC_WRITE, params)) == []


def test_reg_write_waits_for_action() -> None:
    emu, sim = make()
    sync(emu, "Torque Enable", dict.fromkeys(SERVO_IDS, 1))
    assert sim.enabled
    goal = REG["Goal Position"]
    before = read(emu, 7, "Goal Position")
    params = bytes([goal.address]) + (1000).to_bytes(2, "little")
    replies = emu.handle(instruction_packet(7, Instruction.REG_WRITE, params))
    assert parse(replies[0][1]) == (7, 0, b"")
    assert read(emu, 7, "Registered") == 1
    assert read(emu, 7, "Goal Position") == before
    n = len(sim.commands)
    assert emu.handle(instruction_packet(BROADCAST_ID, Instruction.ACTION)) == []
    assert read(emu, 7, "Goal Position") == 1000
    assert read(emu, 7, "Registered") == 0
    assert len(sim.commands) == n + 1
    assert sim.commands[-1].q6_goal_rad == pytest.approx((1000 - 2048) * RAD_PER_COUNT)
    # Nothing registered any more: ACTION to one ID is an Instruction error.
    replies = emu.handle(instruction_packet(7, Instruction.ACTION))
    assert parse(replies[0][1])[1] == ServoError.INSTRUCTION
    # A REG_WRITE that could not be written is refused at once, and nothing is registered.
    bad = bytes([REG["Present Load"].address, 1, 0])
    assert parse(emu.handle(instruction_packet(7, Instruction.REG_WRITE, bad))[0][1])[1] == 8
    assert read(emu, 7, "Registered") == 0


def test_bulk_read_order_duplicates_and_timing() -> None:
    emu, sim = make()
    sim.q[1] = 0.5
    params = bytes([0, 2, 3, 36, 2, 1, 36, 4, 3, 0])  # ID 3, ID 1, ID 3 again (ignored)
    packet = instruction_packet(BROADCAST_ID, Instruction.BULK_READ, params)
    replies = emu.handle(packet, t_s=10.0)
    assert [parse(r)[0] for _, r in replies] == [3, 1]
    slave = CONFIG.servos[2]
    expected = round(slave.offset_counts + slave.direction * 0.5 / RAD_PER_COUNT) % 4096
    assert parse(replies[0][1])[2] == expected.to_bytes(2, "little")
    # Wire timing at 1 Mbps: 16-byte request, then per reply the servo's processing
    # time, 500 µs RDT and 8 bytes.
    each = REPLY_PROCESSING_S + 500e-6 + wire_time_s(8, 1_000_000)
    first = wire_time_s(len(packet), 1_000_000) + each
    assert replies[0][0] == pytest.approx(first)
    assert replies[1][0] == pytest.approx(first + each)
    # A device that does not answer silences every later one.
    params = bytes([0, 2, 1, 36, 2, 9, 36, 2, 2, 36])
    replies = emu.handle(instruction_packet(BROADCAST_ID, Instruction.BULK_READ, params))
    assert [parse(r)[0] for _, r in replies] == [1]
    emu.faults.missing.add(2)
    params = bytes([0, 2, 1, 36, 2, 2, 36, 2, 3, 36])
    replies = emu.handle(instruction_packet(BROADCAST_ID, Instruction.BULK_READ, params))
    assert [parse(r)[0] for _, r in replies] == [1]
    # BULK_READ is a broadcast instruction.
    replies = emu.handle(instruction_packet(1, Instruction.BULK_READ, bytes([0, 2, 1, 36])))
    assert parse(replies[0][1])[1] == ServoError.INSTRUCTION


def test_busy_bus_delays_the_next_transaction() -> None:
    emu, _ = make()
    ping = instruction_packet(1, Instruction.PING)
    one = wire_time_s(6, 1_000_000) + REPLY_PROCESSING_S + 500e-6 + wire_time_s(6, 1_000_000)
    assert emu.handle(ping, t_s=0.0)[0][0] == pytest.approx(one)
    assert emu.handle(ping, t_s=0.0001)[0][0] == pytest.approx(2 * one - 0.0001)
    assert emu.handle(ping, t_s=5.0)[0][0] == pytest.approx(one)
    emu, _ = make(wire_timing=False)
    assert emu.handle(ping, t_s=0.0)[0][0] == 0.0


def test_present_registers_follow_the_simulator() -> None:
    config = replace(
        CONFIG,
        servos=tuple(
            replace(s, offset_counts=1000.0 + 10 * i) for i, s in enumerate(CONFIG.servos)
        ),
    )
    emu, sim = make(config)
    sim.q[:] = [0.1, -0.3, 0.2, 0.0, 1.0, -0.5]
    sim.dq[1] = 1.0
    sim.load[2] = 0.25
    sim.temperature[4] = 61.0
    sim.voltage = 11.7
    for s in config.servos:
        counts = round(s.offset_counts + s.direction * sim.q[s.joint] / RAD_PER_COUNT) % 4096
        assert read(emu, s.bus_id, "Present Position") == counts
    speed = round(1.0 / RAD_S_PER_SPEED_UNIT)
    assert read(emu, 2, "Present Speed") == speed  # master, direction +1: CCW
    assert read(emu, 3, "Present Speed") == speed | 0x400  # slave, direction −1: CW
    assert read(emu, 3, "Present Load") == 250 | 0x400
    assert read(emu, 3, "Current") == 2048 - round(0.25 * 1023)
    assert read(emu, 5, "Present Temperature") == 61
    assert read(emu, 1, "Present Voltage") == 117
    assert read(emu, 2, "Moving") == 1 and read(emu, 1, "Moving") == 0
    assert read(emu, 1, "Model Number") == 320 and read(emu, 7, "Model Number") == 29
    magnet = ct.MAGNET_TABLE
    assert read(emu, MAGNET_ID, "Model Number", magnet) == ct.MODEL_MAGNET_BOARD
    write(emu, MAGNET_ID, "Torque Enable", 1)  # address 24 = Magnet Enable on the board
    assert sim.magnet and read(emu, MAGNET_ID, "Magnet Energised", magnet) == 1


@pytest.mark.parametrize("pairing", ["commanded", "hardware"])
def test_goal_torque_becomes_joint_torque(pairing: Literal["commanded", "hardware"]) -> None:
    config = replace(CONFIG, bus=replace(CONFIG.bus, joint2_pairing=pairing))
    emu, sim = make(config)
    unit = AMPS_PER_TORQUE_UNIT * config.torque_constant_nm_per_a
    assert read(emu, 3, "Drive Mode") == (ct.DRIVE_MODE_SLAVE if pairing == "hardware" else 0)
    sync(emu, "Torque Ctrl Mode Enable", {i: 1 for i in MX106_IDS if i != 4})  # not J3
    sync(emu, "Torque Enable", dict.fromkeys(SERVO_IDS[:-1], 1))
    assert not sim.enabled  # J6 still off: the simulator has one enable for all
    sync(emu, "Torque Enable", {7: 1})
    assert sim.enabled
    raw = {1: 100, 2: 200, 3: encode_sign_magnitude(-150), 4: 300, 5: encode_sign_magnitude(-5)}
    sync(emu, "Goal Torque", raw)
    tau = sim.commands[-1].torque_nm
    j2 = 2 * 200 if pairing == "hardware" else 200 + 150  # slave's direction is −1
    assert tau == pytest.approx(np.array([100, j2, 0, -5, 0]) * unit)
    # Commanded apart, each servo's own goal is its share of joint 2 (issue 18).
    share = 0.5 if pairing == "hardware" else 200 / 350
    assert sim.commands[-1].joint2_master_share == pytest.approx(share)
    write(emu, 1, "Torque Limit", 50)  # Goal Torque is capped by Torque Limit
    assert sim.commands[-1].torque_nm[0] == pytest.approx(50 * unit)
    write(emu, 2, "Torque Enable", 0)
    assert not sim.enabled


def test_torque_limit_shutdown_and_restore() -> None:
    emu, sim = make()
    assert emu.command("overload 2")["errors"] == ServoError.OVERLOAD
    assert read(emu, 2, "Torque Limit") == 0
    replies = emu.handle(instruction_packet(2, Instruction.PING))
    assert parse(replies[0][1])[1] == ServoError.OVERLOAD
    replies = write(emu, 2, "Torque Limit", 800)
    assert sim.restored == [1] and parse(replies[0][1])[1] == 0
    assert read(emu, 2, "Torque Limit") == 800
    write(emu, 2, "Torque Limit", 900)  # not shut down: just a write
    assert sim.restored == [1]


def test_protocol_errors_and_status_return_levels() -> None:
    emu, _ = make()

    def error_of(packet: bytes) -> int:
        return parse(emu.handle(packet)[0][1])[1]

    assert error_of(instruction_packet(1, 0x33)) == ServoError.INSTRUCTION
    assert error_of(instruction_packet(1, Instruction.READ, bytes([3]))) == ServoError.INSTRUCTION
    beyond = emu.handle(instruction_packet(1, Instruction.READ, bytes([72, 4])))
    _, error, data = parse(beyond[0][1])
    assert error == ServoError.RANGE and len(data) == 4
    assert error_of(instruction_packet(7, Instruction.READ, bytes([71, 2]))) == 0  # gap: zeros
    goal_torque = bytes([REG["Goal Torque"].address, 10, 0])
    assert error_of(instruction_packet(7, Instruction.WRITE, goal_torque)) == ServoError.RANGE
    bad = bytearray(instruction_packet(1, Instruction.PING))
    bad[-1] ^= 1
    assert error_of(bytes(bad)) == ServoError.CHECKSUM
    bad = bytearray(instruction_packet(BROADCAST_ID, Instruction.PING))
    bad[-1] ^= 1
    assert emu.handle(bytes(bad)) == []
    assert emu.stats.checksum_errors == 2
    # Lock: EEPROM refuses writes until power-off.
    write(emu, 1, "Lock", 1)
    assert parse(write(emu, 1, "Return Delay Time", 0)[0][1])[1] == ServoError.RANGE
    # SRL 1: READ answered, WRITE not; SRL 0: only PING.
    write(emu, 5, "Status Return Level", 1)
    assert write(emu, 5, "LED", 1) == []
    assert read(emu, 5, "LED") == 1
    write(emu, 5, "Status Return Level", 0)
    assert emu.handle(instruction_packet(5, Instruction.READ, bytes([3, 1]))) == []
    assert parse(emu.handle(instruction_packet(5, Instruction.PING))[0][1])[0] == 5
    # An ID change answers from the old ID, then the device is at the new one.
    assert parse(write(emu, 6, "ID", 42)[0][1])[0] == 6
    assert read(emu, 42, "ID") == 42
    assert emu.handle(instruction_packet(6, Instruction.PING)) == []
    # FACTORY_RESET: factory values, ID kept.
    replies = emu.handle(instruction_packet(42, Instruction.FACTORY_RESET))
    assert parse(replies[0][1]) == (42, 0, b"")
    assert read(emu, 42, "Return Delay Time") == 250


def test_stream_parsing_and_faults_in_process() -> None:
    emu, _ = make(seed=7)
    ping = instruction_packet(1, Instruction.PING)
    out = emu.feed(b"\x00\x13" + ping + ping[:3], t_s=0.0)
    assert len(out) == 1
    assert len(emu.feed(ping[3:], t_s=0.001)) == 1  # the rest of the split packet
    emu.feed(ping[:4], t_s=1.0)
    assert emu.feed(ping[4:], t_s=1.5) == []  # more than 100 ms between bytes: dropped
    t = time.perf_counter() + 10.0
    assert emu.command("corrupt 1")["ok"]
    _, reply = emu.handle(ping)[0]
    pkt, _ = parse_packet(reply)
    assert pkt is not None and not pkt.checksum_ok and reply[:5] == status_packet(1, 0)[:5]
    assert emu.command("corrupt 0")["ok"] and emu.command("drop 1")["ok"]
    assert emu.handle(ping) == []
    assert emu.command("clear")["faults"]["drop"] == 0.0
    assert emu.command("delay 3")["ok"]
    assert emu.handle(ping, t_s=t)[0][0] == pytest.approx(0.003 + 0.00062 + REPLY_PROCESSING_S)
    stats = emu.command("stats")["stats"]
    assert (stats["dropped"], stats["corrupted"]) == (1, 1)
    assert emu.command("overheat 9")["ok"] is False
    assert "quit" in emu.command("help")["commands"]


def test_baud_register_values() -> None:
    assert [baud_register(b) for b in (1_000_000, 200_000, 57_600, 3_000_000)] == [1, 9, 34, 252]


# --- the USB adapter (FTDI chip), in-process and deterministic ----------------------------------


def test_adapter_holds_a_short_reply_until_its_latency_timer_expires() -> None:
    """16 ms timer, an expiry at t = 0: a 20-byte reply whose bytes arrive from 20.1 ms on
    waits for the expiry at 32 ms, in one transfer; the timer keeps its phase while the
    chip is idle (next reply, arriving at 40 ms, goes at 48 ms); a reply that straddles
    an expiry is split across two transfers."""
    byte_s = wire_time_s(1, 1_000_000)
    chip = FtdiAdapter(0.016, phase_s=0.0)
    reply = bytes(range(20))
    assert chip.receive(reply, 0.0201, byte_s) == [(pytest.approx(0.032), reply)]
    assert chip.last_transfer_s == 0.0 and chip.buffered == 20  # not yet sent
    assert chip.receive(reply, 0.0400, byte_s) == [(pytest.approx(0.048), reply)]
    assert chip.last_transfer_s == pytest.approx(0.032)  # the first went out then
    # Bytes 0..9 arrive before the 64 ms expiry, 10..19 after it.
    chunks = chip.receive(reply, 0.064 - 9.5 * byte_s, byte_s)
    assert chunks == [(pytest.approx(0.064), reply[:10]), (pytest.approx(0.080), reply[10:])]
    assert chip.next_expiry_s(0.0801) == pytest.approx(0.096)


def test_adapter_releases_a_full_usb_packet_at_once() -> None:
    """FT232H: 512-byte packets, 2 modem status bytes, so the 510th data byte sends the
    packet at once and restarts the timer; the rest waits one period from then. FT232R
    (full speed): 64-byte packets, 62 data bytes."""
    byte_s = wire_time_s(1, 1_000_000)
    data = bytes(i % 251 for i in range(600))
    chip = FtdiAdapter(0.016, phase_s=0.0)
    fill_s = 0.1 + 509 * byte_s
    assert chip.receive(data, 0.1, byte_s) == [
        (pytest.approx(fill_s), data[:510]),
        (pytest.approx(fill_s + 0.016), data[510:]),
    ]
    assert chip.payload_bytes == FT232H_PACKET_BYTES - 2 == 510
    slow = FtdiAdapter(0.001, packet_bytes=FT232R_PACKET_BYTES, phase_s=0.0)
    chunks = slow.receive(data[:100], 0.0101, byte_s)
    assert [len(c) for _, c in chunks] == [62, 38]
    assert chunks[0][0] == pytest.approx(0.0101 + 61 * byte_s)
    assert chunks[1][0] == pytest.approx(0.0101 + 61 * byte_s + 0.001)
    with pytest.raises(ValueError, match="latency_s"):
        FtdiAdapter(0.0)


def test_emulator_replies_wait_for_the_adapter_and_keep_their_bytes() -> None:
    """Through the bus: a PING at 1.0005 s (1 Mbps, factory RDT) is off the wire at
    1.0011625 s and reaches the host at the 1 ms timer's next expiry, 1.002 s; the seven
    status packets of a BULK_READ under a 16 ms timer all go in the one transfer at the
    next expiry, byte for byte what the bus sent."""
    sim = FakeSim()
    chip = FtdiAdapter(0.001, phase_s=0.0)
    emu = BusEmulator(CONFIG, sim, baud=1_000_000, adapter=chip)
    ping = instruction_packet(1, Instruction.PING)
    off_wire = 1.0005 + wire_time_s(6, 1_000_000) + REPLY_PROCESSING_S + 500e-6
    off_wire += wire_time_s(6, 1_000_000)
    assert off_wire == pytest.approx(1.0011625)
    replies = emu.handle(ping, t_s=1.0005)
    assert replies == [(pytest.approx(1.002 - 1.0005), status_packet(1, 0))]
    bare = BusEmulator(CONFIG, FakeSim(), baud=1_000_000)  # no adapter: off the wire
    assert bare.handle(ping, t_s=1.0005)[0][0] == pytest.approx(off_wire - 1.0005)

    emu = BusEmulator(CONFIG, FakeSim(), baud=1_000_000, adapter=FtdiAdapter(0.016))
    params = bytes([0]) + b"".join(bytes([2, i, 36]) for i in SERVO_IDS)
    # The 16 ms lattice from 0: next expiry at 5.008 s; the last status packet (factory
    # RDT) is off the wire at 5.0056 s.
    t = 5.001
    replies = emu.handle(instruction_packet(BROADCAST_ID, Instruction.BULK_READ, params), t)
    assert {round(delay, 9) for delay, _ in replies} == {round(5.008 - t, 9)}
    assert [parse(r)[0] for _, r in replies] == SERVO_IDS


def test_adapter_latency_defaults_to_the_hardware_files() -> None:
    assert adapter_latency_ms(CONFIG, None) == CONFIG.bus.latency_timer_ms == 4.0
    assert adapter_latency_ms(CONFIG, 1.0) == 1.0
    assert adapter_latency_ms(CONFIG, 0.0) == 0.0  # the option's "no adapter"
