"""Hardware configuration of the real arm: bus, servo IDs, actuator offsets, directions.

One TOML file (default ``hardware/models/arm.toml``) that the Dynamixel driver
reads and ``roboship calibrate`` rewrites with measured actuator offsets. Every
problem is reported as a :class:`~controller.errors.ModelFileError` naming the
file and the field.

Joint angle of a servo (eq. B.1 of the report):
``q = direction · (counts − offset_counts) · 2π / 4096``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

from controller.errors import ModelFileError
from hardware.servos import MX_28, MX_106, SERVOS, ServoSpec

DEFAULT_HARDWARE_PATH = Path(__file__).parent / "models" / "arm.toml"
_SPECS = {MX_106.name: MX_106, MX_28.name: MX_28}


@dataclass(frozen=True, kw_only=True)
class ServoConfig:
    """One servo on the bus.

    Attributes:
        name: Label, as in :data:`hardware.servos.SERVOS` (``"J2 master"``).
        bus_id: Dynamixel ID (1–252).
        joint: Joint index it drives (0 = J1).
        model: ``"MX-106"`` or ``"MX-28"``.
        offset_counts: Encoder count at q = 0 (the actuator offset of appendix B).
        offset_std_counts: Uncertainty of that offset from the last calibration
            (``nan`` if never calibrated).
        direction: +1 if the servo's counts grow with the joint angle, −1 if not.
    """

    name: str
    bus_id: int
    joint: int
    model: str
    offset_counts: float
    offset_std_counts: float = math.nan
    direction: int = 1

    @property
    def spec(self) -> ServoSpec:
        """Datasheet facts of this servo's model."""
        return _SPECS[self.model]


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    """The serial bus.

    Attributes:
        port: Serial device, e.g. ``/dev/ttyUSB0`` (empty: none configured).
        baud: Baud rate [bit/s]; 200 000 (the report's) works too.
        latency_timer_ms: The SDK's ``LATENCY_TIMER`` (reply timeout budget); keep it
            at or above the USB adapter's latency timer [ms].
        retries: Attempts per transaction before a communication error.
        max_consecutive_failures: Failed cycles in a row before the driver reports
            a fault the server must act on.
        joint2_pairing: ``hardware``: the slave follows the master (Drive Mode bit 1,
            sync cable), only the master is commanded; ``commanded``: both get the
            same Goal Torque in one SYNC_WRITE.
        magnet_id: Bus ID of the electromagnet's switch board (see
            :data:`hardware.dynamixel.control_table.MAGNET_TABLE`); 0 = none fitted.
        scheme: How a control cycle talks to the servos. ``bulk``: one BULK_READ of
            every device and one SYNC_WRITE of the goals (the console's). ``per_servo``:
            the report's: one READ and one WRITE per servo, each answered by its status
            packet before the next goes out (8 READs, the seven servos and the magnet
            board, and 6–7 WRITEs a cycle: at 200 kbps the wire alone allows about 50
            cycles/s; with the adapter's turnaround per transaction this is what held
            the report's MATLAB loop to 16 Hz; ``docs/emulator.md``).
    """

    port: str = ""
    baud: int = 1_000_000
    latency_timer_ms: float = 4.0
    retries: int = 3
    max_consecutive_failures: int = 5
    joint2_pairing: Literal["hardware", "commanded"] = "commanded"
    magnet_id: int = 100
    scheme: Literal["bulk", "per_servo"] = "bulk"


@dataclass(frozen=True, kw_only=True)
class HardwareConfig:
    """Everything the driver needs to know about the real arm.

    Attributes:
        bus: The serial bus.
        servos: The seven servos in bus order (J1, J2 master, J2 slave, J3..J6).
        torque_constant_nm_per_a: Output torque per ampere of the MX-106 in torque
            mode, for N·m ↔ Goal Torque units [N·m/A] (calibrate on the arm).
        path: The file this came from.
    """

    bus: BusConfig
    servos: tuple[ServoConfig, ...]
    torque_constant_nm_per_a: float = MX_106.torque_constant_nm_per_a
    path: Path | None = None

    def joint_servo(self, joint: int) -> ServoConfig:
        """The servo whose encoder gives a joint's angle (the master on J2)."""
        return next(s for s in self.servos if s.joint == joint)

    def with_offsets(
        self, offsets_counts: dict[int, float], std_counts: dict[int, float] | None = None
    ) -> HardwareConfig:
        """A copy with new actuator offsets per joint, given in counts of the joint's
        master servo. Other servos of the joint (the J2 slave) move their offset by
        the same joint angle, in their own direction."""
        servos = []
        for s in self.servos:
            if s.joint in offsets_counts:
                master = self.joint_servo(s.joint)
                shift = offsets_counts[s.joint] - master.offset_counts  # master counts
                std = (std_counts or {}).get(s.joint, math.nan)
                new = s.offset_counts + s.direction * master.direction * shift
                s = replace(s, offset_counts=new, offset_std_counts=std)
            servos.append(s)
        return replace(self, servos=tuple(servos))


def _field(data: dict[str, Any], key: str, kind: type, path: Path, where: str) -> Any:
    if key not in data:
        raise ModelFileError(path, f"{where}{key}", "missing")
    value = data[key]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ModelFileError(path, f"{where}{key}", f"must be {kind.__name__}, got {value!r}")
    if isinstance(value, float) and not math.isfinite(value) and key != "offset_std_counts":
        raise ModelFileError(path, f"{where}{key}", "must be finite")
    return value


def load_hardware_config(path: str | Path | None = None) -> HardwareConfig:
    """Read the hardware TOML (``None``: the packaged default)."""
    path = Path(path) if path is not None else DEFAULT_HARDWARE_PATH
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ModelFileError(path, "", "file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ModelFileError(path, "", f"not valid TOML: {exc}") from None
    unknown = set(data) - {"bus", "servos", "torque_constant_nm_per_a"}
    if unknown:
        raise ModelFileError(path, sorted(unknown)[0], "unknown key")
    bus_data = data.get("bus", {})
    bus_keys = {"port", "baud", "latency_timer_ms", "retries", "max_consecutive_failures",
                "joint2_pairing", "magnet_id", "scheme"}  # fmt: skip
    for key in bus_data:
        if key not in bus_keys:
            raise ModelFileError(path, f"bus.{key}", "unknown key")
    defaults = BusConfig()
    kinds = {"port": str, "baud": int, "latency_timer_ms": float, "retries": int,
             "max_consecutive_failures": int, "joint2_pairing": str, "magnet_id": int,
             "scheme": str}  # fmt: skip
    values = {k: _field(bus_data, k, kinds[k], path, "bus.") for k in bus_data}
    bus = replace(defaults, **values)
    if bus.baud <= 0:
        raise ModelFileError(path, "bus.baud", "must be positive")
    if bus.joint2_pairing not in ("hardware", "commanded"):
        raise ModelFileError(path, "bus.joint2_pairing", "must be 'hardware' or 'commanded'")
    if bus.scheme not in ("bulk", "per_servo"):
        raise ModelFileError(path, "bus.scheme", "must be 'bulk' or 'per_servo'")
    if not 0 <= bus.magnet_id <= 252:
        raise ModelFileError(path, "bus.magnet_id", "must be 0 (none) or a bus ID 1–252")
    if bus.retries < 1 or bus.max_consecutive_failures < 1:
        raise ModelFileError(path, "bus.retries", "retries and failures must be at least 1")
    rows = data.get("servos")
    if not isinstance(rows, list) or len(rows) != len(SERVOS):
        raise ModelFileError(path, "servos", f"need {len(SERVOS)} [[servos]] entries in bus order")
    servos = []
    for i, (row, slot) in enumerate(zip(rows, SERVOS, strict=True)):
        where = f"servos[{i}]."
        for key in row:
            if key not in {"name", "bus_id", "offset_counts", "offset_std_counts", "direction"}:
                raise ModelFileError(path, f"{where}{key}", "unknown key")
        name = _field(row, "name", str, path, where)
        if name != slot.name:
            raise ModelFileError(path, f"{where}name", f"expected {slot.name!r} (bus order)")
        bus_id = _field(row, "bus_id", int, path, where)
        if not 1 <= bus_id <= 252:
            raise ModelFileError(path, f"{where}bus_id", "must be 1–252")
        direction = row.get("direction", 1)
        if direction not in (1, -1):
            raise ModelFileError(path, f"{where}direction", "must be 1 or -1")
        servos.append(
            ServoConfig(
                name=name, bus_id=bus_id, joint=slot.joint, model=slot.spec.name,
                offset_counts=_field(row, "offset_counts", float, path, where),
                offset_std_counts=float(row.get("offset_std_counts", math.nan)),
                direction=direction,
            )
        )  # fmt: skip
    ids = [s.bus_id for s in servos]
    if len(set(ids)) != len(ids):
        raise ModelFileError(path, "servos", f"duplicate bus IDs {ids}")
    kt = float(data.get("torque_constant_nm_per_a", MX_106.torque_constant_nm_per_a))
    if not (math.isfinite(kt) and kt > 0):
        raise ModelFileError(path, "torque_constant_nm_per_a", "must be positive")
    return HardwareConfig(bus=bus, servos=tuple(servos), torque_constant_nm_per_a=kt, path=path)


def dump_hardware_config(config: HardwareConfig) -> str:
    """The TOML text of a configuration (what :func:`save_hardware_config` writes)."""
    b = config.bus
    lines = [
        "# RoboShip arm hardware: bus, servo IDs, actuator offsets (appendix B).",
        "# q = direction * (counts - offset_counts) * 2*pi / 4096. Rewritten by",
        "# `roboship calibrate --write`.",
        "",
        f"torque_constant_nm_per_a = {config.torque_constant_nm_per_a!r}",
        "",
        "[bus]",
        f'port = "{b.port}"',
        f"baud = {b.baud}",
        f"latency_timer_ms = {b.latency_timer_ms!r}",
        f"retries = {b.retries}",
        f"max_consecutive_failures = {b.max_consecutive_failures}",
        f'joint2_pairing = "{b.joint2_pairing}"',
        f"magnet_id = {b.magnet_id}",
        f'scheme = "{b.scheme}"',
    ]
    for s in config.servos:
        lines += [
            "",
            "[[servos]]",
            f'name = "{s.name}"',
            f"bus_id = {s.bus_id}",
            f"offset_counts = {s.offset_counts!r}",
        ]
        if math.isfinite(s.offset_std_counts):
            lines.append(f"offset_std_counts = {s.offset_std_counts!r}")
        lines.append(f"direction = {s.direction}")
    return "\n".join(lines) + "\n"


def save_hardware_config(config: HardwareConfig, path: str | Path) -> None:
    """Write the configuration atomically (temp file + rename)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(dump_hardware_config(config))
    tmp.replace(path)
