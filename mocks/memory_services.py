"""The Python core's memory transfers (SPEC §5.10): the staging buffer and the memory map.

ReadMemoryByAddress (0x23) reads any region of the map; WriteMemoryByAddress (0x3D)
fills the staging buffer, which STAGE then checks and stages like an NVM_STAGE write,
and CHECK_MEMORY answers the CRC-32 of each segment of a range. The buffer lives as
long as the unlock that wrote it: entering a session erases it (:meth:`clear`).
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_protocol import memory
from firmware_protocol.errors import MessageError
from firmware_protocol.nvm import RECORD_SIZE, record_crc
from firmware_protocol.services import NRC, StageResult

from .nvm_state import NvmState
from .session import Refuse, SessionState, need_len, need_min

__all__ = ["MemoryServices"]

_ERASED_BUFFER = b"\xff" * RECORD_SIZE


class MemoryServices:
    """The staging buffer and the services that reach the memory map."""

    def __init__(self, session: SessionState, nvm: NvmState,
                 field_state: Callable[[float], bytes]) -> None:
        """``field_state(now)`` is the FIELD_STATE region's bytes (SPEC §8.7)."""
        self._session = session
        self._nvm = nvm
        self._field_state = field_state
        self.buffer = bytearray(_ERASED_BUFFER)

    def clear(self) -> None:
        """Erase the staging buffer (boot, and every session change)."""
        self.buffer[:] = _ERASED_BUFFER

    def stage(self, req: bytes, head: bytes) -> bytes:
        """STAGE (SPEC §5.10): the staging buffer becomes the staged record, after exactly
        the checks of an NVM_STAGE write; answers the CRC-32 of what it staged."""
        self._session.need_extended()
        self._session.need_unlocked()
        need_len(req, 4)
        data = bytes(self.buffer)
        self._nvm.check_stage(data)
        self._session.staged = data
        return b"\x71" + head[1:] + StageResult(record_crc(data)).encode()

    def check_memory(self, req: bytes, head: bytes, now: float) -> bytes:
        """CHECK_MEMORY (SPEC §5.10): CRC-32 of each segment of a range, any session."""
        need_len(req, 4 + 7)
        alfid, address, size, segment = memory.parse_check_memory(req[4:])
        if alfid != memory.ALFID:
            raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
        data = self._read(address, size, now)
        if segment < 1 or memory.check_memory_count(size, segment) > memory.CHECK_MEMORY_MAX_SEGMENTS:
            raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
        return b"\x71" + head[1:] + memory.encode_crc_list(memory.segment_crcs(data, segment))

    def _read(self, address: int, size: int, now: float) -> bytes:
        """The bytes at ``[address, address + size)`` of the SPEC §5.10 map, or the refusal."""
        hit = memory.locate(address, size)
        if hit is None:
            raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
        info, off = hit
        region = info.region
        if region is memory.MemoryRegion.SLOT_A:
            blob = self._nvm.flash.read(0)
        elif region is memory.MemoryRegion.SLOT_B:
            blob = self._nvm.flash.read(1)
        elif region is memory.MemoryRegion.ACTIVE:
            if self._nvm.active_bytes is None:
                raise Refuse(NRC.CONDITIONS_NOT_CORRECT)
            blob = self._nvm.active_bytes
        elif region is memory.MemoryRegion.STAGING:
            blob = bytes(self.buffer)
        else:
            blob = self._field_state(now)
        return blob[off:off + size]

    # 0x23
    def read_memory(self, req: bytes, now: float) -> list[bytes]:
        need_min(req, 2)
        if req[1] != memory.ALFID:
            raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
        try:
            _, address, size = memory.parse_read_memory(req)
        except MessageError:
            raise Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT) from None
        return [b"\x63" + self._read(address, size, now)]

    # 0x3D
    def write_memory(self, req: bytes, now: float) -> list[bytes]:
        need_min(req, 2)
        if req[1] != memory.ALFID:
            raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
        try:
            _, address, size, data = memory.parse_write_memory(req)
        except MessageError:
            raise Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT) from None
        hit = memory.locate(address, size)
        if hit is None or not hit[0].writable:
            raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
        self._session.need_extended()
        self._session.need_unlocked()
        if len(data) != size:
            raise Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)
        off = hit[1]
        self.buffer[off:off + size] = data
        return [memory.write_memory_response(address, size)]
