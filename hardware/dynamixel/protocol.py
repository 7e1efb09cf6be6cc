"""Dynamixel Protocol 1.0 packets: build, checksum, parse.

Instruction: ``FF FF ID LEN INST P1..PN CHK`` with ``LEN = N + 2`` and
``CHK = ~(ID + LEN + INST + ΣP) & 0xFF``; status: ``FF FF ID LEN ERR P1..PN CHK``.
https://emanual.robotis.com/docs/en/dxl/protocol1/
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

HEADER = b"\xff\xff"
BROADCAST_ID = 0xFE
MAX_ID = 0xFD


class Instruction(IntEnum):
    """Protocol 1.0 instructions."""

    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    SYNC_WRITE = 0x83
    BULK_READ = 0x92


def checksum(body: bytes) -> int:
    """``~(sum of ID, LEN, INST/ERR and parameters) & 0xFF``."""
    return (~sum(body)) & 0xFF


def instruction_packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete instruction packet."""
    body = bytes([servo_id, len(params) + 2, instruction]) + params
    return HEADER + body + bytes([checksum(body)])


def status_packet(servo_id: int, error: int, params: bytes = b"") -> bytes:
    """A complete status packet."""
    body = bytes([servo_id, len(params) + 2, error]) + params
    return HEADER + body + bytes([checksum(body)])


@dataclass(frozen=True)
class Packet:
    """A parsed packet (instruction or status: ``code`` is INST or ERR)."""

    servo_id: int
    code: int
    params: bytes
    checksum_ok: bool


def parse_packet(buffer: bytes | bytearray) -> tuple[Packet | None, int]:
    """Find the first packet in ``buffer``.

    Returns ``(packet, consumed)``: ``(None, n)`` when more bytes are needed (``n``
    leading garbage bytes may be dropped); a packet with ``checksum_ok=False`` is
    returned (and consumed) so the receiver can answer with the checksum error bit.
    """
    start = buffer.find(HEADER)
    if start < 0:
        # Keep a trailing 0xFF: it may be the first half of a header.
        return None, len(buffer) - (1 if buffer.endswith(b"\xff") else 0)
    # A run of 0xFF: the header is the last two of them.
    while start + 2 < len(buffer) and buffer[start + 2] == 0xFF:
        start += 1
    if len(buffer) < start + 4:
        return None, start
    servo_id, length = buffer[start + 2], buffer[start + 3]
    if length < 2:
        return None, start + 2  # impossible length: resynchronise after this header
    end = start + 4 + length
    if len(buffer) < end:
        return None, start
    body = bytes(buffer[start + 2 : end - 1])
    ok = checksum(body) == buffer[end - 1]
    return Packet(servo_id=servo_id, code=body[2], params=body[3:], checksum_ok=ok), end


def wire_time_s(n_bytes: int, baud: int) -> float:
    """Time ``n_bytes`` take on the wire: 10 bits per byte (start, 8 data, stop) [s]."""
    return n_bytes * 10.0 / baud
