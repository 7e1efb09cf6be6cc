"""``DynamixelArm``: the real arm over dynamixel-sdk, Protocol 1.0.

Every cycle is **one BULK_READ** (Torque Limit .. Present Temperature, addresses
34–43, of all seven servos, plus the magnet board's state) and **one SYNC_WRITE**
of Goal Torque to the MX-106s, plus a SYNC_WRITE of the MX-28's Goal Position
when it changes. With ``bus.scheme = "per_servo"`` it is the report's scheme
instead: one READ of the same registers per device and one WRITE of each goal, every
one answered by its status packet before the next is sent (retried one by one).
Workarounds for dynamixel-sdk 4.1.0 (``shared/notes/dynamixel.md``):

* ``GroupBulkRead.txPacket`` passes an extra argument to the Protocol 1.0
  handler (TypeError) and ``GroupBulkRead.rxPacket`` drops each servo's status
  error byte: we call ``bulkReadTx`` and ``readRx`` per ID ourselves.
* ``PortHandler.setBaudRate`` refuses 200 kbps (not in its list): a subclass
  passes any rate to pyserial, which sets it with BOTHER on Linux.
* ``LATENCY_TIMER`` (16 ms) only sets the reply timeout; it is set from the
  configuration (keep it ≥ the USB adapter's latency timer, see README).

At ``open`` the driver reads the USB adapter's FTDI latency timer from
``/sys/bus/usb-serial/devices/<tty>/latency_timer`` (``<tty>``: the port's real
path's name, so ``/dev/serial/by-id/...`` links work; a pty has none) into
:attr:`DynamixelArm.adapter_latency_ms`, and logs a warning with the remedy when it is
above 1 ms (every BULK_READ's replies wait that long in the chip) or above
``bus.latency_timer_ms`` (replies would time out).

Joint 2: with ``joint2_pairing = "commanded"`` (the default) both servos get their
share of the joint torque — half each, the slave in its own direction, unless the
command's ``joint2_master_share`` puts it all on the one servo left of the pair — in
the same SYNC_WRITE packet, so they can never be commanded apart. With
``"hardware"`` the slave runs in dual mode (Drive Mode bit 1) and follows the
master's output; only the master is commanded (and then gives half the joint
torque, its slave the other half).

Communication errors are retried ``bus.retries`` times, counted, and raised as
:class:`CommunicationError`; a reading is never reused as fresh. After
``bus.max_consecutive_failures`` failed cycles the error is a :class:`BusFaultError`.

Retries are bounded in **time** as well as in number, so that one lost status
packet does not cost the control period. The SDK alone waits wire + 2 x
``LATENCY_TIMER`` + 2 ms for a reply (11 ms at 1 Mbps with the packaged 4 ms:
more than the 10 ms period), three times. Here an attempt gives its replies up one
``bus.latency_timer_ms`` (the adapter's turnaround) + 1 ms after their wire time,
or at its share of ``read_budget_s`` if that is later, never later than the SDK
would; a retry is made only while the budget (from the start of the read) still
has room for one (as long as recent reads took), and waits no longer than what is
left of it; otherwise the read fails for this cycle (the loop holds the last
command) instead of overrunning it. The bound is opt-in (``read_budget_s``,
:data:`RECOMMENDED_READ_BUDGET_S` for a 10 ms period): it trades overruns for
failed reads, which on a host that delays replies beyond one latency timer (a
loaded machine running the emulator) are many more. With a 1 ms adapter latency
timer, set ``latency_timer_ms`` to 2: a lost reply then costs 4.2 ms and its retry
fits the budget at 1 Mbps.
The first read after ``open`` learns the timing with the SDK's timeouts and all
retries.

A serial port that disappears (USB adapter unplugged, emulator gone) is a
:class:`CommunicationError` too, at once and on every later call, never an
``OSError``/``termios.error`` from inside the SDK; :meth:`DynamixelArm.close` then
only releases the file descriptor (there is no bus left to send torque-off on).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import termios
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, NoReturn

import dynamixel_sdk
import numpy as np
from dynamixel_sdk import COMM_SUCCESS, GroupSyncWrite, PacketHandler, PortHandler

from hardware.backend import N_TORQUE_JOINTS, JointCommand, JointReading
from hardware.clock import Clock, RealTimeClock
from hardware.config import HardwareConfig
from hardware.dynamixel import control_table as ct
from hardware.errors import BackendStateError, CommunicationError
from hardware.servos import (
    AMPS_PER_TORQUE_UNIT,
    COUNTS_PER_REV,
    MAGNITUDE_MAX,
    RAD_PER_COUNT,
    RECOVER_MARGIN_C,
    SERVOS,
    ServoError,
    counts_to_rad,
    decode_sign_magnitude,
    encode_sign_magnitude,
    speed_units_to_rad_s,
)

_ADDR = ct.MX106_TABLE
_TORQUE_ENABLE = _ADDR["Torque Enable"].address
_GOAL_TORQUE = _ADDR["Goal Torque"].address
_TORQUE_LIMIT = _ADDR["Torque Limit"].address
_MAGNET_ENABLE = ct.MAGNET_TABLE["Magnet Enable"].address
_MAGNET_STATE = ct.MAGNET_TABLE["Magnet Energised"].address

PORT_REMEDY = (
    "check the USB adapter is plugged in (ls /dev/serial/by-id), give the port with "
    "--port or bus.port in the hardware file, and make sure your user may open it "
    "(member of the 'dialout' group)"
)


def missing_port(port: str | None) -> CommunicationError | None:
    """What is wrong with ``port`` before it is opened (none given, no such device), or
    ``None``: what :meth:`DynamixelArm.open` raises, and ``serve`` checks first."""
    if not port:
        return CommunicationError("no serial port configured", remedy=PORT_REMEDY)
    if not os.path.exists(port):
        return CommunicationError(
            f"serial port {port} does not exist", port=port, remedy=PORT_REMEDY
        )
    return None


log = logging.getLogger(__name__)

#: Where Linux's usb-serial drivers (``ftdi_sio``) publish each port's attributes.
SYSFS_USB_SERIAL = Path("/sys/bus/usb-serial/devices")
#: Above this the adapter's FTDI latency timer holds every reply too long [ms].
MAX_ADAPTER_LATENCY_MS = 1
#: How to set the adapter's latency timer to 1 ms (``{tty}``: the port's kernel name).
LATENCY_REMEDY = (
    "set the USB adapter's latency timer to 1 ms: "
    "echo 1 | sudo tee /sys/bus/usb-serial/devices/{tty}/latency_timer (until it is "
    "unplugged), and for good a udev rule, e.g. /etc/udev/rules.d/99-dynamixel.rules: "
    'ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", ATTR{{latency_timer}}="1"'
)


def read_adapter_latency_ms(port: str, sysfs_root: Path = SYSFS_USB_SERIAL) -> int | None:
    """The FTDI latency timer of the USB adapter behind ``port`` [ms], from sysfs.

    ``port`` may be a symlink (``/dev/serial/by-id/...``): its real path's name
    (``ttyUSB0``) names the sysfs entry. ``None`` where there is none: a pty (the
    emulator), a port that is not an FTDI usb-serial device, or an unreadable value.
    """
    tty = os.path.basename(os.path.realpath(port))
    try:
        text = (sysfs_root / tty / "latency_timer").read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError):
        return None
    try:
        return int(text.strip())
    except ValueError:
        return None


#: A read budget for the console's 10 ms period [s]: 70 %, leaving the rest for the
#: controller step and the SYNC_WRITE (pass ``read_budget_s=0.7 * period_s``).
RECOMMENDED_READ_BUDGET_S = 0.007
#: Margin over the wire time of the replies below which no attempt times out [s].
_WIRE_MARGIN_S = 0.001
#: Errors of a serial port that went away (pyserial raises SerialException, an OSError;
#: termios raises its own).
_PORT_ERRORS = (OSError, termios.error)


class BusFaultError(CommunicationError):
    """Consecutive failed cycles beyond ``bus.max_consecutive_failures``: the server
    must stop the arm (the bus, a cable or a servo is gone)."""


@dataclass
class BusStats:
    """Counters of the bus since ``open``.

    Attributes:
        cycles: Successful reads.
        retries: Transactions repeated after a failure.
        timeouts: Replies that never came.
        corrupt: Replies with a bad checksum or length.
        failed_cycles: Reads that failed after all retries.
        consecutive_failures: Failed reads since the last good one.
        last_error: The last communication problem, for the operator.
    """

    cycles: int = 0
    retries: int = 0
    timeouts: int = 0
    corrupt: int = 0
    failed_cycles: int = 0
    consecutive_failures: int = 0
    last_error: str = ""


class _PortHandler(PortHandler):
    """dynamixel-sdk's port handler, accepting any baud rate (200 kbps included), whose
    reads wait in the kernel instead of spinning.

    The SDK's ``rxPacket`` polls a ``timeout=0`` port in a loop until its packet is in
    or its timeout is up: a whole core spent while the replies are on the wire or held
    in the USB adapter (up to its latency timer; at low baud rates a status packet often
    comes in two USB transfers, one expiry apart). It is the core that the host's tty
    layer needs to deliver those very bytes: Linux hands received bytes to the reader
    from a normal-priority kworker, which the console's SCHED_FIFO loop thread, spinning
    on its CPU, starves (seen on the 2-core VM: at priority 50 a spinning driver lost
    3-4 bulk reads in 300, and every ping of its open against the emulated bus). So
    :meth:`readPort` with nothing in blocks in ``select`` until bytes arrive or the
    packet's timeout is up; the SDK's loop and its timeouts are unchanged.
    """

    def getCFlagBaud(self, baudrate: int) -> int:
        return int(baudrate)

    def readPort(self, length: int) -> Any:
        ser = self.ser
        if ser is not None:
            with contextlib.suppress(ValueError, TypeError, OSError):  # closed: the SDK says
                if ser.in_waiting == 0:
                    left_s = (self.packet_timeout - self.getTimeSinceStart()) / 1000.0
                    if left_s > 0.0:
                        select.select([ser.fileno()], [], [], left_s)
        return super().readPort(length)


@dataclass(frozen=True)
class _Cycle:
    """Raw registers of one bulk read, per servo in bus order."""

    torque_limit: list[int] = field(default_factory=list)
    position: list[int] = field(default_factory=list)
    speed: list[int] = field(default_factory=list)
    load: list[int] = field(default_factory=list)
    voltage: list[int] = field(default_factory=list)
    temperature: list[int] = field(default_factory=list)
    errors: list[int] = field(default_factory=list)
    magnet: bool = False


#: What to do about a failed cycle (the loop holds the arm meanwhile).
_HELD_REMEDY = (
    "check the bus cable and power; the arm is held by the last good command until the "
    "loop stops it"
)


class DynamixelArm:
    """The real arm (or the emulated bus). Implements :class:`hardware.backend.ArmBackend`.

    Args:
        config: The hardware configuration (bus, IDs, offsets, directions).
        port: Serial device, overriding ``config.bus.port``.
        baud: Baud rate, overriding ``config.bus.baud``.
        clock: Time source of reading timestamps (default: real time).
        read_budget_s: Longest a read may take, retries included [s] (see the module
            docstring); at least one attempt is always made, with the time the wire
            needs. ``None``: no time bound, the SDK's timeouts and every retry (a
            lost reply then costs wire + 2 x LATENCY_TIMER + 2 ms per attempt).
        sysfs_root: Where the adapter's ``<tty>/latency_timer`` is read at ``open``.

    Attributes:
        adapter_latency_ms: The USB adapter's FTDI latency timer as read at ``open``
            [ms]; ``None`` when the port has none in sysfs (a pty, the emulator) or
            before ``open``. Above 1 ms ``open`` logs a warning with the remedy.
    """

    def __init__(
        self,
        config: HardwareConfig,
        *,
        port: str | None = None,
        baud: int | None = None,
        clock: Clock | None = None,
        read_budget_s: float | None = None,
        sysfs_root: Path = SYSFS_USB_SERIAL,
    ) -> None:
        if read_budget_s is not None and not (math.isfinite(read_budget_s) and read_budget_s > 0):
            raise ValueError(f"read_budget_s must be a positive time [s], got {read_budget_s!r}")
        self.read_budget_s = read_budget_s
        self.sysfs_root = sysfs_root
        self.adapter_latency_ms: int | None = None
        # Successful attempts' duration [s], a moving average: how long a retry takes.
        self._attempt_s = 0.0
        self._port_lost = ""
        self.config = config
        self.port_name = port if port is not None else config.bus.port
        self.baud = baud if baud is not None else config.bus.baud
        self._clock = clock or RealTimeClock()
        self._port: _PortHandler | None = None
        self._packet = PacketHandler(1.0)
        self._torque_enabled = False
        self._magnet_on = False
        self._last_q6_goal: int | None = None
        self.stats = BusStats()
        self._servos = config.servos
        self._mx106 = [s for s in self._servos if s.model == "MX-106"]
        self._mx28 = [s for s in self._servos if s.model == "MX-28"]
        self._slave = next(
            (s for s in self._servos if s.joint == 1 and s is not config.joint_servo(1)), None
        )
        self._torque_unit_nm = AMPS_PER_TORQUE_UNIT * config.torque_constant_nm_per_a
        # One BULK_READ: [length, id, address] per device.
        params: list[int] = []
        for s in self._servos:
            params += [ct.CYCLE_READ_LENGTH, s.bus_id, ct.CYCLE_READ_ADDRESS]
        if config.bus.magnet_id:
            params += [1, config.bus.magnet_id, _MAGNET_STATE]
        self._bulk_params = params

    # --- lifecycle -----------------------------------------------------------------------------

    def open(self) -> None:
        """Open the port, check every servo, configure them; torque stays off.

        Raises:
            CommunicationError: No port, a port that does not open, or servos that
                are missing or of the wrong model (all listed at once, with a remedy).
        """
        missing = missing_port(self.port_name)
        if missing is not None:
            raise missing
        self._check_adapter_latency()
        dynamixel_sdk.port_handler.LATENCY_TIMER = self.config.bus.latency_timer_ms
        port = _PortHandler(self.port_name)
        try:
            opened = port.openPort() and port.setBaudRate(self.baud)
        except Exception as exc:  # pyserial raises SerialException / OSError
            raise CommunicationError(
                f"cannot open {self.port_name}: {exc}", port=self.port_name, remedy=PORT_REMEDY
            ) from None
        if not opened:
            raise CommunicationError(
                f"cannot open {self.port_name} at {self.baud} baud",
                port=self.port_name,
                remedy=PORT_REMEDY,
            )
        self._port = port
        self._port_lost = ""
        self._attempt_s = 0.0
        try:
            self._check_servos()
            self._configure()
        except Exception:
            self._close_port()
            raise
        self.stats = BusStats()

    def _check_adapter_latency(self) -> None:
        """Read the adapter's latency timer; warn above 1 ms (every BULK_READ's replies
        wait that long in the FTDI chip) and when it exceeds the reply budget
        ``bus.latency_timer_ms`` (the SDK would give up on replies that are coming)."""
        latency = read_adapter_latency_ms(self.port_name, self.sysfs_root)
        self.adapter_latency_ms = latency
        if latency is None:
            return
        tty = os.path.basename(os.path.realpath(self.port_name))
        budget_ms = self.config.bus.latency_timer_ms
        if latency > MAX_ADAPTER_LATENCY_MS:
            log.warning(
                "USB adapter latency timer of %s is %d ms: each read waits up to that "
                "long for its replies (at most %.0f cycles/s); %s",
                self.port_name,
                latency,
                1000.0 / latency,
                LATENCY_REMEDY.format(tty=tty),
            )
        if latency > budget_ms:
            log.warning(
                "USB adapter latency timer of %s (%d ms) exceeds bus.latency_timer_ms "
                "(%g ms): replies may time out; lower the adapter's timer or raise "
                "bus.latency_timer_ms in the hardware file",
                self.port_name,
                latency,
                budget_ms,
            )

    def close(self) -> None:
        """Torque off on every servo (best effort), then close the port. Idempotent."""
        if self._port is None:
            return
        try:
            if not self._port_lost:  # a vanished port has no bus to send torque-off on
                self._sync_write_byte(_TORQUE_ENABLE, [s.bus_id for s in self._servos], 0)
                self._set_magnet_raw(False)
        except CommunicationError:
            pass
        finally:
            self._torque_enabled = False
            self._close_port()

    def __enter__(self) -> DynamixelArm:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _close_port(self) -> None:
        if self._port is not None:
            try:
                with contextlib.suppress(*_PORT_ERRORS):  # already gone: nothing to flush
                    self._port.closePort()
            finally:
                self._port = None

    @contextlib.contextmanager
    def _port_io(self) -> Iterator[None]:
        """SDK calls inside: a port that went away becomes a :class:`CommunicationError`,
        now and on every later call (no more system calls on a dead descriptor)."""
        if self._port_lost:
            raise CommunicationError(
                f"serial port {self.port_name} is gone ({self._port_lost})",
                port=self.port_name,
                remedy=PORT_REMEDY,
            )
        try:
            yield
        except _PORT_ERRORS as exc:
            self._port_lost = f"{type(exc).__name__}: {exc}"
            self.stats.last_error = self._port_lost
            if self._port is not None:
                self._port.is_using = False
            raise CommunicationError(
                f"serial port {self.port_name} failed: {self._port_lost}; the adapter or "
                "its cable is gone",
                port=self.port_name,
                remedy=PORT_REMEDY,
            ) from None

    def _require_open(self) -> _PortHandler:
        if self._port is None:
            raise BackendStateError("the Dynamixel bus is not open; call open() first")
        return self._port

    def _check_servos(self) -> None:
        problems = []
        devices = [(s.name, s.bus_id, s.spec.model_number) for s in self._servos]
        if self.config.bus.magnet_id:
            devices.append(("magnet board", self.config.bus.magnet_id, ct.MODEL_MAGNET_BOARD))
        port = self._require_open()
        for name, bus_id, expected in devices:
            model, result, _ = self._with_retries(partial(self._packet.ping, port, bus_id), 1)
            if result != COMM_SUCCESS:
                problems.append(f"{name} (ID {bus_id}): no answer")
            elif model != expected:
                got = ct.MODEL_NAMES.get(model, "unknown")
                want = ct.MODEL_NAMES.get(expected, "?")
                problems.append(
                    f"{name} (ID {bus_id}): model {model} ({got}), expected {expected} ({want})"
                )
        if problems:
            raise CommunicationError(
                f"servo check on {self.port_name} at {self.baud} baud failed: "
                + "; ".join(problems),
                port=self.port_name,
                remedy="check the 12 V supply and the daisy chain from the last servo that "
                "answers; set IDs and baud with Dynamixel Wizard 2.0; the expected IDs are "
                f"in {self.config.path or 'the hardware file'}",
            )

    def _configure(self) -> None:
        ids = [s.bus_id for s in self._servos]
        self._sync_write_byte(_TORQUE_ENABLE, ids, 0)
        for s in self._servos:
            self._write(s.bus_id, "Return Delay Time", 0)
            self._write(s.bus_id, "Status Return Level", 2)
            self._write(s.bus_id, "Torque Limit", MAGNITUDE_MAX)
            if s.model == "MX-106":
                slave = s is self._slave and self.config.bus.joint2_pairing == "hardware"
                self._write(s.bus_id, "Drive Mode", ct.DRIVE_MODE_SLAVE if slave else 0)
                self._write(s.bus_id, "Torque Ctrl Mode Enable", 1)
                self._write(s.bus_id, "Goal Torque", 0)
            else:
                # Joint mode over the whole turn; software limits keep the joint in range.
                self._write(s.bus_id, "CW Angle Limit", 0)
                self._write(s.bus_id, "CCW Angle Limit", COUNTS_PER_REV - 1)
        if self.config.bus.magnet_id:
            self._set_magnet_raw(False)

    # --- the backend contract ------------------------------------------------------------------

    def enable_torque(self) -> None:
        """Goal Torque 0, the MX-28 held where it is, then Torque Enable on all servos."""
        port = self._require_open()
        cycle = self._read_cycle(port)
        self._sync_goal_torque([0] * len(self._mx106))
        for s in self._mx28:
            counts = cycle.position[self._servos.index(s)]
            self._goal_word("Goal Position", s.bus_id, counts)
            self._last_q6_goal = counts
        self._sync_write_byte(_TORQUE_ENABLE, [s.bus_id for s in self._servos], 1)
        self._torque_enabled = True

    def disable_torque(self) -> None:
        """Goal Torque 0 and Torque Enable off on every servo: the arm falls."""
        self._require_open()
        self._sync_goal_torque([0] * len(self._mx106))
        self._sync_write_byte(_TORQUE_ENABLE, [s.bus_id for s in self._servos], 0)
        self._torque_enabled = False

    def read(self) -> JointReading:
        """One BULK_READ of every servo (retried); never returns stale values."""
        port = self._require_open()
        cycle = self._read_cycle(port)
        t = self._clock.now()
        q = np.zeros(6)
        dq = np.zeros(6)
        for joint in range(6):
            s = self.config.joint_servo(joint)
            i = self._servos.index(s)
            q[joint] = counts_to_rad(
                cycle.position[i], offset_counts=s.offset_counts, direction=s.direction
            )
            dq[joint] = s.direction * speed_units_to_rad_s(decode_sign_magnitude(cycle.speed[i]))
        directions = np.array([s.direction for s in self._servos], dtype=np.float64)
        loads = np.array([decode_sign_magnitude(v) for v in cycle.load], dtype=np.float64)
        self._magnet_on = cycle.magnet
        return JointReading(
            t_s=t,
            q_rad=q,
            dq_rad_s=dq,
            load=directions * loads / 1000.0,
            temperature_c=np.array(cycle.temperature, dtype=np.float64),
            voltage_v=np.array(cycle.voltage, dtype=np.float64) / 10.0,
            errors=np.array(cycle.errors, dtype=np.int64),
            torque_limit=np.array(cycle.torque_limit, dtype=np.float64) / MAGNITUDE_MAX,
            torque_enabled=self._torque_enabled,
            magnet_on=cycle.magnet,
        )

    def write(self, command: JointCommand) -> JointCommand:
        """One SYNC_WRITE of Goal Torque (and of the MX-28's Goal Position if it changed)."""
        self._require_open()
        if not self._torque_enabled:
            raise BackendStateError("torque is disabled; call enable_torque() before write()")
        tau = np.asarray(command.torque_nm, dtype=np.float64)
        units = []
        sent = np.zeros(N_TORQUE_JOINTS)
        master_share = command.joint2_master_share
        hardware_pair = self.config.bus.joint2_pairing == "hardware"
        if hardware_pair:
            # The slave follows its master's output: only the pair's total can be set,
            # half of it on the master's Goal Torque (a lost master takes both down).
            master_share = 0.5
        for s in self._mx106:
            share = 1.0
            if s.joint == 1:
                share = master_share if s is not self._slave else 1.0 - master_share
            raw = round(share * tau[s.joint] * s.direction / self._torque_unit_nm)
            raw = max(-MAGNITUDE_MAX, min(MAGNITUDE_MAX, raw))
            units.append(raw)
            sent[s.joint] += raw * s.direction * self._torque_unit_nm
            if s is self._slave and hardware_pair:
                # The slave follows its master's output and ignores its own goal.
                units[-1] = 0
        self._sync_goal_torque(units)
        q6 = command.q6_goal_rad
        s6 = self._mx28[0]
        counts = round(s6.offset_counts + s6.direction * q6 / RAD_PER_COUNT)
        counts = max(0, min(COUNTS_PER_REV - 1, counts))
        if counts != self._last_q6_goal:
            self._goal_word("Goal Position", s6.bus_id, counts)
            self._last_q6_goal = counts
        q6_sent = counts_to_rad(counts, offset_counts=s6.offset_counts, direction=s6.direction)
        return JointCommand(torque_nm=sent, q6_goal_rad=q6_sent, joint2_master_share=master_share)

    def set_magnet(self, on: bool) -> None:
        """Switch the electromagnet through its board on the bus."""
        self._require_open()
        if not self.config.bus.magnet_id:
            raise BackendStateError(
                "no magnet board configured (bus.magnet_id = 0): the magnet cannot be "
                "switched from the console; set bus.magnet_id in the hardware file"
            )
        self._set_magnet_raw(on)

    def restore_torque_limit(self, servo: int | None = None) -> None:
        """Rewrite Torque Limit = 1023 on one servo (bus index) or all, after a shutdown."""
        self._require_open()
        targets = self._servos if servo is None else [self._servos[servo]]
        for s in targets:
            self._write(s.bus_id, "Torque Limit", MAGNITUDE_MAX)

    # --- recovery helpers (non-blocking; the server decides when) -----------------------------

    @staticmethod
    def cause_cleared(
        reading: JointReading, servo: int, *, margin_c: float = RECOVER_MARGIN_C
    ) -> bool:
        """Whether a shut-down servo may get its Torque Limit back: no error bit left
        and, after an overheat, cooled ``margin_c`` below its Temperature Limit."""
        errors = ServoError(int(reading.errors[servo]))
        hot = reading.temperature_c[servo] > SERVOS[servo].spec.temperature_limit_c - margin_c
        return not (errors & (ServoError.OVERHEATING | ServoError.INPUT_VOLTAGE)) and not hot

    # --- bus primitives ------------------------------------------------------------------------

    def _with_retries(
        self, call: Callable[[], tuple[int, ...]], comm_index: int
    ) -> tuple[int, ...]:
        """Call an SDK transaction until its communication result is success."""
        result: tuple[int, ...] = ()
        for attempt in range(self.config.bus.retries):
            with self._port_io():
                try:
                    result = call()
                except IndexError:
                    # dynamixel-sdk 4.1 indexes the data of a status packet that was too
                    # short (a late reply to an earlier instruction): a corrupt reply.
                    if self._port is not None:
                        self._port.is_using = False
                    result = tuple(
                        dynamixel_sdk.COMM_RX_CORRUPT if i == comm_index else 0
                        for i in range(comm_index + 2)
                    )
            comm = result[comm_index]
            if comm == COMM_SUCCESS:
                return result
            self._count_failure(comm)
            if attempt + 1 < self.config.bus.retries:
                self.stats.retries += 1
        return result

    def _count_failure(self, comm: int) -> None:
        if comm == dynamixel_sdk.COMM_RX_TIMEOUT:
            self.stats.timeouts += 1
        elif comm == dynamixel_sdk.COMM_RX_CORRUPT:
            self.stats.corrupt += 1
        self.stats.last_error = str(self._packet.getTxRxResult(comm))

    def _write(self, bus_id: int, register: str, value: int) -> None:
        port = self._require_open()
        model = next((s.spec.model_number for s in self._servos if s.bus_id == bus_id), None)
        table = ct.TABLES.get(model or ct.MODEL_MX106, ct.MX106_TABLE)
        reg = table[register]
        writer = self._packet.write1ByteTxRx if reg.size == 1 else self._packet.write2ByteTxRx
        comm, _ = self._with_retries(lambda: writer(port, bus_id, reg.address, value), 0)
        if comm != COMM_SUCCESS:
            raise CommunicationError(
                f"writing {register} = {value} to ID {bus_id} failed after "
                f"{self.config.bus.retries} attempts: {self.stats.last_error}",
                port=self.port_name,
                servo_id=bus_id,
            )

    def _set_magnet_raw(self, on: bool) -> None:
        if self.config.bus.magnet_id:
            port = self._require_open()
            comm, _ = self._with_retries(
                lambda: self._packet.write1ByteTxRx(
                    port, self.config.bus.magnet_id, _MAGNET_ENABLE, int(on)
                ),
                0,
            )
            if comm != COMM_SUCCESS:
                raise CommunicationError(
                    f"switching the magnet {'on' if on else 'off'} failed: {self.stats.last_error}",
                    port=self.port_name,
                    servo_id=self.config.bus.magnet_id,
                )

    def _sync_write(self, address: int, size: int, ids: list[int], raws: list[int]) -> None:
        port = self._require_open()
        group = GroupSyncWrite(port, self._packet, address, size)
        for bus_id, raw in zip(ids, raws, strict=True):
            data = [raw & 0xFF] if size == 1 else [raw & 0xFF, (raw >> 8) & 0xFF]
            group.addParam(bus_id, data)
        with self._port_io():
            comm = group.txPacket()
        if comm != COMM_SUCCESS:
            self._count_failure(comm)
            raise CommunicationError(
                f"SYNC_WRITE at address {address} failed: {self.stats.last_error}",
                port=self.port_name,
            )

    def _sync_write_byte(self, address: int, ids: list[int], value: int) -> None:
        self._sync_write(address, 1, ids, [value] * len(ids))

    def _sync_write_word(self, address: int, ids: list[int], values: list[int]) -> None:
        self._sync_write(address, 2, ids, values)

    def _sync_goal_torque(self, units: list[int]) -> None:
        raws = [encode_sign_magnitude(u) for u in units]
        if self.config.bus.scheme == "per_servo":
            for s, raw in zip(self._mx106, raws, strict=True):
                self._goal_word("Goal Torque", s.bus_id, raw)
            return
        self._sync_write(_GOAL_TORQUE, 2, [s.bus_id for s in self._mx106], raws)

    def _goal_word(self, register: str, bus_id: int, raw: int) -> None:
        """A goal of one servo: in the SYNC_WRITE scheme a SYNC_WRITE of its own (no
        reply), in the report's a WRITE answered by its status packet (retried)."""
        if self.config.bus.scheme == "per_servo":
            self._write(bus_id, register, raw)
        else:
            self._sync_write_word(_ADDR[register].address, [bus_id], [raw])

    def _read_cycle(self, port: _PortHandler) -> _Cycle:
        """One cycle's reading in the configured scheme."""
        if self.config.bus.scheme == "per_servo":
            return self._poll_read(port)
        return self._bulk_read(port)

    def _poll_read(self, port: _PortHandler) -> _Cycle:
        """The report's scheme: a READ per device, each answered before the next goes
        out, each retried on its own (``bus.retries``)."""
        devices = [(s.bus_id, ct.CYCLE_READ_ADDRESS, ct.CYCLE_READ_LENGTH) for s in self._servos]
        if self.config.bus.magnet_id:
            devices.append((self.config.bus.magnet_id, _MAGNET_STATE, 1))
        cycle = _Cycle()
        magnet = False
        for bus_id, address, length in devices:
            result: tuple[Any, ...] = self._with_retries(
                partial(self._packet.readTxRx, port, bus_id, address, length), 1
            )
            data, comm, error = result
            if comm != COMM_SUCCESS or not isinstance(data, list) or len(data) != length:
                if comm == COMM_SUCCESS:
                    self._count_failure(dynamixel_sdk.COMM_RX_CORRUPT)
                self._cycle_failed(f"READ of ID {bus_id} failed {self.config.bus.retries} times")
            if length == 1:
                magnet = bool(data[0])
            else:
                _add_status(cycle, data, int(error))
        cycle = _Cycle(**{**cycle.__dict__, "magnet": magnet})
        self.stats.cycles += 1
        self.stats.consecutive_failures = 0
        return cycle

    def _cycle_failed(self, what: str) -> NoReturn:
        """Count a failed cycle and raise it (a :class:`BusFaultError` after
        ``bus.max_consecutive_failures`` in a row)."""
        self.stats.failed_cycles += 1
        self.stats.consecutive_failures += 1
        kind = (
            BusFaultError
            if self.stats.consecutive_failures >= self.config.bus.max_consecutive_failures
            else CommunicationError
        )
        raise kind(
            f"{what} ({self.stats.consecutive_failures} cycles in a row): {self.stats.last_error}",
            port=self.port_name,
            remedy=_HELD_REMEDY,
        )

    def _bulk_read(self, port: _PortHandler) -> _Cycle:
        budget_s = math.inf if self.read_budget_s is None else self.read_budget_s
        deadline = time.perf_counter() + budget_s
        # Until a first read succeeded (after open) nothing is known of the bus's timing:
        # the SDK's timeouts and every retry, as a start-up may need.
        learned = self._attempt_s > 0.0
        attempts = 0
        started = time.perf_counter()
        for attempt in range(self.config.bus.retries):
            if attempt > 0:
                # A reply found corrupt ends the attempt early while the later servos'
                # status packets are still coming (the bus is busy with them anyway):
                # let them pass, so that the retry does not have to wade through them.
                quiet_at = started + self._attempt_s
                if learned and deadline - max(time.perf_counter(), quiet_at) < max(
                    self._attempt_s, self._wire_s()
                ):
                    break  # no room left in this period for another attempt
                while (wait_s := quiet_at - time.perf_counter()) > 0:
                    time.sleep(wait_s)
                self.stats.retries += 1
            started = time.perf_counter()
            attempts += 1
            with self._port_io():
                cycle, comm = self._bulk_read_once(
                    port,
                    deadline,
                    retry=attempt > 0,
                    attempts_left=self.config.bus.retries - attempt,
                )
            if cycle is not None:
                spent = time.perf_counter() - started
                self._attempt_s += 0.1 * (spent - self._attempt_s) if learned else spent
                self.stats.cycles += 1
                self.stats.consecutive_failures = 0
                return cycle
            self._count_failure(comm)
        self._cycle_failed(
            f"bulk read failed {attempts} times"
            + ("" if self.read_budget_s is None else f" in its {budget_s * 1000:.1f} ms budget")
        )

    def _reply_timeout_s(self) -> float:
        """When a BULK_READ's replies are given up: their wire time + 1 ms + one
        ``bus.latency_timer_ms`` (the USB adapter's turnaround) [s]."""
        return self._wire_s() + self.config.bus.latency_timer_ms / 1000.0

    def _wire_s(self) -> float:
        """Time the BULK_READ's status packets need on the wire, plus a margin [s]."""
        reply_bytes = sum(self._bulk_params[k] + 6 for k in range(0, len(self._bulk_params), 3))
        return reply_bytes * 10.0 / max(self.baud, 1) + _WIRE_MARGIN_S

    def _bulk_read_once(
        self,
        port: _PortHandler,
        deadline: float,
        *,
        retry: bool = False,
        attempts_left: int = 1,
    ) -> tuple[_Cycle | None, int]:
        comm = self._packet.bulkReadTx(port, self._bulk_params, len(self._bulk_params))
        if comm != COMM_SUCCESS:
            return None, comm
        # The SDK waits wire + 2 x LATENCY_TIMER + 2 ms (11 ms at 1 Mbps) for a lost
        # reply, whatever the period. A reply that has not come one latency timer after
        # its wire time (+ 1 ms) is lost; wait that long, or this attempt's share of the
        # budget if it is longer (a generous budget keeps the SDK's patience); a retry
        # no longer than the budget has left.
        if self._attempt_s > 0.0:  # the first read after open learns with the SDK's own
            left_s = deadline - time.perf_counter()
            wait_s = max(self._reply_timeout_s(), left_s / max(attempts_left, 1))
            if retry:
                wait_s = min(wait_s, max(left_s, self._wire_s()))
            port.packet_timeout = min(port.packet_timeout, wait_s * 1000.0)
        cycle = _Cycle()
        for s in self._servos:
            data, comm, error = self._packet.readRx(port, s.bus_id, ct.CYCLE_READ_LENGTH)
            if comm != COMM_SUCCESS or len(data) != ct.CYCLE_READ_LENGTH:
                port.is_using = False
                return None, comm if comm != COMM_SUCCESS else dynamixel_sdk.COMM_RX_CORRUPT
            _add_status(cycle, data, int(error))
        magnet = False
        if self.config.bus.magnet_id:
            data, comm, _ = self._packet.readRx(port, self.config.bus.magnet_id, 1)
            if comm != COMM_SUCCESS or len(data) != 1:
                port.is_using = False
                return None, comm if comm != COMM_SUCCESS else dynamixel_sdk.COMM_RX_CORRUPT
            magnet = bool(data[0])
        port.is_using = False
        return _Cycle(**{**cycle.__dict__, "magnet": magnet}), COMM_SUCCESS


def _add_status(cycle: _Cycle, data: list[int], error: int) -> None:
    """One servo's registers 34–43 (and its status error byte) into ``cycle``."""
    word = [data[k] | (data[k + 1] << 8) for k in (0, 2, 4, 6)]
    cycle.torque_limit.append(word[0])
    cycle.position.append(word[1])
    cycle.speed.append(word[2])
    cycle.load.append(word[3])
    cycle.voltage.append(data[8])
    cycle.temperature.append(data[9])
    cycle.errors.append(error)


def cycle_bytes(n_servos: int = 7, n_torque: int = 6, *, read_length: int = 10) -> int:
    """Bytes on the wire per cycle: the BULK_READ request, its replies and the
    Goal Torque SYNC_WRITE (the MX-28's goal only when it changes)."""
    request = 6 + 1 + 3 * n_servos
    replies = n_servos * (6 + read_length)
    sync = 8 + 3 * n_torque
    return request + replies + sync


def wire_limited_rate_hz(baud: int, n_bytes: int) -> float:
    """Cycle rate if the wire were the only cost (10 bits per byte)."""
    return baud / (10.0 * n_bytes) if n_bytes else math.inf


__all__ = [
    "LATENCY_REMEDY",
    "SYSFS_USB_SERIAL",
    "BusFaultError",
    "BusStats",
    "DynamixelArm",
    "cycle_bytes",
    "read_adapter_latency_ms",
    "wire_limited_rate_hz",
]
