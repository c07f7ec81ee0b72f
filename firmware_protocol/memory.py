"""The v1.1 NVM address map and the codecs of its services (SPEC §5.10).

Large things (a 648-byte slot, the staging buffer, the live field state) are
moved in segments with the standard UDS memory services, ReadMemoryByAddress
(0x23) and WriteMemoryByAddress (0x3D), so that one damaged byte costs one
segment, not the whole record. Two RoutineControl routines complete them:
STAGE (0x0203) turns the staging buffer into the staged record after exactly
the checks of an ``NVM_STAGE`` write, and CHECK_MEMORY (0x0204) returns the
CRC-32 of each segment of a range, the end-to-end check a host runs on what it
read (a transport CRC protects one frame, not the reassembled record).

Every address and size is big-endian, as UDS carries them; the
addressAndLengthFormatIdentifier is fixed at ``0x22`` (2-byte address, 2-byte
size), which keeps a read request at 6 bytes: one UART frame of 11 bytes, one
CAN single frame. CRC values inside a routine record are little-endian like
every other value of this protocol.

Nothing here keeps state; the board's rules (sessions, security) live in the
board, the retry policy in the host.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Final

from firmware_protocol._fields import check_uint
from firmware_protocol.crc import crc32_iso_hdlc
from firmware_protocol.errors import MessageError
from firmware_protocol.nvm import RECORD_SIZE
from firmware_protocol.services import FIELD_STATE_LEN, SID, Routine, RoutineControlType

__all__ = [
    "ALFID",
    "CHECK_MEMORY_MAX_SEGMENTS",
    "MemoryRegion",
    "RegionInfo",
    "check_memory_count",
    "check_memory_option",
    "check_memory_request",
    "decode_crc_list",
    "encode_crc_list",
    "locate",
    "parse_check_memory",
    "parse_read_memory",
    "parse_write_memory",
    "read_memory_request",
    "region_info",
    "segment_crcs",
    "segments",
    "stage_request",
    "write_memory_request",
    "write_memory_response",
]

#: addressAndLengthFormatIdentifier: high nibble = size bytes, low nibble = address bytes.
ALFID: Final = 0x22
#: CHECK_MEMORY answers at most this many CRCs (a 4 + 256-byte response).
CHECK_MEMORY_MAX_SEGMENTS: Final = 64
_ADDR = struct.Struct(">BHH")  # ALFID, address, size
_CHECK = struct.Struct(">BHHH")  # ALFID, address, size, segment


class MemoryRegion(IntEnum):
    """Base address of each region (SPEC §5.10); the value is the first address."""

    SLOT_A = 0x1000
    SLOT_B = 0x2000
    ACTIVE = 0x3000
    STAGING = 0x4000
    FIELD_STATE = 0x5000


@dataclass(frozen=True)
class RegionInfo:
    region: MemoryRegion
    length: int
    writable: bool
    """Only the staging buffer is written by a host (extended session, unlocked)."""

    @property
    def base(self) -> int:
        return int(self.region)


_REGIONS: Final = {
    MemoryRegion.SLOT_A: RegionInfo(MemoryRegion.SLOT_A, RECORD_SIZE, False),
    MemoryRegion.SLOT_B: RegionInfo(MemoryRegion.SLOT_B, RECORD_SIZE, False),
    MemoryRegion.ACTIVE: RegionInfo(MemoryRegion.ACTIVE, RECORD_SIZE, False),
    MemoryRegion.STAGING: RegionInfo(MemoryRegion.STAGING, RECORD_SIZE, True),
    MemoryRegion.FIELD_STATE: RegionInfo(MemoryRegion.FIELD_STATE, FIELD_STATE_LEN, False),
}


def region_info(region: MemoryRegion) -> RegionInfo:
    return _REGIONS[MemoryRegion(region)]


def locate(address: int, size: int) -> tuple[RegionInfo, int] | None:
    """(region, offset) when ``[address, address + size)`` lies inside one region and
    ``size`` >= 1; None otherwise (the board answers NRC 0x31)."""
    if size < 1:
        return None
    base = address & 0xF000
    try:
        info = _REGIONS[MemoryRegion(base)]
    except ValueError:
        return None
    offset = address - base
    if offset + size > info.length:
        return None
    return info, offset


def segments(length: int, segment: int) -> list[tuple[int, int]]:
    """``(offset, size)`` pieces covering ``length`` bytes, all ``segment`` long but the last."""
    if segment < 1 or length < 0:
        raise MessageError(f"segment {segment} / length {length}: need segment >= 1, length >= 0")
    return [(off, min(segment, length - off)) for off in range(0, length, segment)]


def segment_crcs(data: bytes, segment: int) -> tuple[int, ...]:
    """The CRC-32/ISO-HDLC of every segment of ``data``, as CHECK_MEMORY computes them."""
    return tuple(crc32_iso_hdlc(data[off:off + n]) for off, n in segments(len(data), segment))


def _u16(name: str, value: int) -> int:
    return check_uint(name, value, 16)


# -- requests (host side) --------------------------------------------------------


def read_memory_request(address: int, size: int) -> bytes:
    """``23 22 <address u16> <size u16>`` (6 bytes)."""
    return bytes([SID.READ_MEMORY_BY_ADDRESS]) + _ADDR.pack(
        ALFID, _u16("address", address), _u16("size", size))


def write_memory_request(address: int, data: bytes) -> bytes:
    """``3D 22 <address u16> <size u16> <data>``."""
    return bytes([SID.WRITE_MEMORY_BY_ADDRESS]) + _ADDR.pack(
        ALFID, _u16("address", address), _u16("size", len(data))) + bytes(data)


def write_memory_response(address: int, size: int) -> bytes:
    """``7D 22 <address u16> <size u16>``: the board echoes what it wrote (ISO 14229-1)."""
    return bytes([SID.WRITE_MEMORY_BY_ADDRESS + 0x40]) + _ADDR.pack(
        ALFID, _u16("address", address), _u16("size", size))


def stage_request() -> bytes:
    """``31 01 02 03``: stage the staging buffer."""
    return bytes([SID.ROUTINE_CONTROL, RoutineControlType.START]) + struct.pack(">H", Routine.STAGE)


def check_memory_request(address: int, size: int, segment: int) -> bytes:
    """``31 01 02 04 22 <address u16> <size u16> <segment u16>`` (11 bytes)."""
    return (bytes([SID.ROUTINE_CONTROL, RoutineControlType.START])
            + struct.pack(">H", Routine.CHECK_MEMORY)
            + _CHECK.pack(ALFID, _u16("address", address), _u16("size", size),
                          _u16("segment", segment)))


def check_memory_option(address: int, size: int, segment: int) -> bytes:
    """The routine option record of :func:`check_memory_request` (what follows ``31 01 02 04``)."""
    return check_memory_request(address, size, segment)[4:]


# -- requests (board side) -------------------------------------------------------


def parse_read_memory(req: bytes) -> tuple[int, int, int]:
    """``(alfid, address, size)`` of a 6-byte 0x23 request; MessageError for another length."""
    if len(req) != 1 + _ADDR.size:
        raise MessageError(f"ReadMemoryByAddress is {1 + _ADDR.size} bytes, got {len(req)}")
    alfid, address, size = _ADDR.unpack(req[1:])
    return alfid, address, size


def parse_write_memory(req: bytes) -> tuple[int, int, int, bytes]:
    """``(alfid, address, size, data)`` of a 0x3D request (at least 6 bytes; the data
    length is not checked here: the board refuses a mismatch with NRC 0x13)."""
    if len(req) < 1 + _ADDR.size:
        raise MessageError(f"WriteMemoryByAddress needs {1 + _ADDR.size} bytes, got {len(req)}")
    alfid, address, size = _ADDR.unpack(req[1:1 + _ADDR.size])
    return alfid, address, size, bytes(req[1 + _ADDR.size:])


def parse_check_memory(option: bytes) -> tuple[int, int, int, int]:
    """``(alfid, address, size, segment)`` of CHECK_MEMORY's 7-byte option record."""
    if len(option) != _CHECK.size:
        raise MessageError(f"CHECK_MEMORY option is {_CHECK.size} bytes, got {len(option)}")
    alfid, address, size, segment = _CHECK.unpack(option)
    return alfid, address, size, segment


def check_memory_count(size: int, segment: int) -> int:
    """How many CRCs CHECK_MEMORY answers for ``size`` bytes in ``segment`` pieces."""
    return math.ceil(size / segment) if segment > 0 else 0


def encode_crc_list(crcs: tuple[int, ...] | list[int]) -> bytes:
    """The status record of CHECK_MEMORY: one u32 (little-endian) per segment."""
    return b"".join(struct.pack("<I", check_uint("crc32", c, 32)) for c in crcs)


def decode_crc_list(record: bytes, count: int) -> tuple[int, ...]:
    """Inverse of :func:`encode_crc_list`; the host knows ``count`` from its request."""
    if len(record) != 4 * count:
        raise MessageError(f"CHECK_MEMORY answer holds {len(record)} bytes, expected {4 * count}")
    return struct.unpack(f"<{count}I", record)
