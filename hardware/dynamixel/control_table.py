"""Protocol 1.0 control tables of the MX-106 (model 320) and MX-28 (model 29), as data.

Sources: https://emanual.robotis.com/docs/en/dxl/mx/mx-106/ and
https://emanual.robotis.com/docs/en/dxl/mx/mx-28/ (firmware "1.0"); the notes in
``shared/notes/dynamixel.md`` §1 reproduce them. The MX-28 has no Drive Mode (10),
Current (68), Torque Ctrl Mode Enable (70) or Goal Torque (71).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True, kw_only=True)
class Register:
    """One control-table item.

    Attributes:
        name: The e-Manual's name.
        address: First byte address.
        size: Size in bytes (little-endian).
        access: ``R`` read-only or ``RW``.
        initial: Factory value (``None`` where the manual gives none).
        eeprom: Whether it lives in EEPROM (addresses < 24).
    """

    name: str
    address: int
    size: Literal[1, 2]
    access: Literal["R", "RW"]
    initial: int | None

    @property
    def eeprom(self) -> bool:
        return self.address < 24


def _table(*rows: tuple[str, int, int, str, int | None]) -> dict[str, Register]:
    return {
        name: Register(name=name, address=a, size=s, access=acc, initial=init)  # type: ignore[arg-type]
        for name, a, s, acc, init in rows
    }


_COMMON = (
    ("Model Number", 0, 2, "R", None),
    ("Firmware Version", 2, 1, "R", None),
    ("ID", 3, 1, "RW", 1),
    ("Baud Rate", 4, 1, "RW", 34),
    ("Return Delay Time", 5, 1, "RW", 250),
    ("CW Angle Limit", 6, 2, "RW", 0),
    ("CCW Angle Limit", 8, 2, "RW", 4095),
    ("Temperature Limit", 11, 1, "RW", 80),
    ("Min Voltage Limit", 12, 1, "RW", 60),
    ("Max Voltage Limit", 13, 1, "RW", 160),
    ("Max Torque", 14, 2, "RW", 1023),
    ("Status Return Level", 16, 1, "RW", 2),
    ("Alarm LED", 17, 1, "RW", 36),
    ("Shutdown", 18, 1, "RW", 36),
    ("Multi Turn Offset", 20, 2, "RW", 0),
    ("Resolution Divider", 22, 1, "RW", 1),
    ("Torque Enable", 24, 1, "RW", 0),
    ("LED", 25, 1, "RW", 0),
    ("D Gain", 26, 1, "RW", 0),
    ("I Gain", 27, 1, "RW", 0),
    ("P Gain", 28, 1, "RW", 32),
    ("Goal Position", 30, 2, "RW", None),
    ("Moving Speed", 32, 2, "RW", None),
    ("Torque Limit", 34, 2, "RW", 1023),
    ("Present Position", 36, 2, "R", None),
    ("Present Speed", 38, 2, "R", None),
    ("Present Load", 40, 2, "R", None),
    ("Present Voltage", 42, 1, "R", None),
    ("Present Temperature", 43, 1, "R", None),
    ("Registered", 44, 1, "R", 0),
    ("Moving", 46, 1, "R", 0),
    ("Lock", 47, 1, "RW", 0),
    ("Punch", 48, 2, "RW", 0),
    ("Realtime Tick", 50, 2, "R", 0),
    ("Goal Acceleration", 73, 1, "RW", 0),
)

#: MX-106 (Protocol 1.0): the common table plus dual-joint Drive Mode and torque control.
MX106_TABLE = _table(
    *_COMMON,
    ("Drive Mode", 10, 1, "RW", 0),
    ("Current", 68, 2, "RW", 0),
    ("Torque Ctrl Mode Enable", 70, 1, "RW", 0),
    ("Goal Torque", 71, 2, "RW", 0),
)
#: MX-28 (Protocol 1.0): the common table only.
MX28_TABLE = _table(*_COMMON)

MODEL_MX106 = 320
MODEL_MX28 = 29
TABLES = {MODEL_MX106: MX106_TABLE, MODEL_MX28: MX28_TABLE}
MODEL_NAMES = {MODEL_MX106: "MX-106", MODEL_MX28: "MX-28"}
#: Size of the RAM image an emulated servo keeps (addresses 0..73).
TABLE_BYTES = 74

#: The block read every cycle: Torque Limit (34) .. Present Temperature (43).
CYCLE_READ_ADDRESS = 34
CYCLE_READ_LENGTH = 10

#: Drive Mode bit 1: this MX-106 is the slave of a dual joint.
DRIVE_MODE_SLAVE = 0x02

#: The electromagnet's switch board. The report does not say how the magnet is
#: switched; we assume a small Protocol 1.0 device on the same bus (e.g. an
#: OpenCM9.04 running a DYNAMIXEL-slave sketch driving a MOSFET): PING answers this
#: model number, address 24 switches the magnet (0/1), address 25 reads it back.
MODEL_MAGNET_BOARD = 0x4D47  # "MG"
MAGNET_TABLE = _table(
    ("Model Number", 0, 2, "R", MODEL_MAGNET_BOARD),
    ("Firmware Version", 2, 1, "R", 1),
    ("ID", 3, 1, "RW", 100),
    ("Return Delay Time", 5, 1, "RW", 0),
    ("Status Return Level", 16, 1, "RW", 2),
    ("Magnet Enable", 24, 1, "RW", 0),
    ("Magnet Energised", 25, 1, "R", 0),
)
TABLES[MODEL_MAGNET_BOARD] = MAGNET_TABLE
MODEL_NAMES[MODEL_MAGNET_BOARD] = "magnet board"
