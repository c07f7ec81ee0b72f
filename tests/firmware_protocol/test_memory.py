"""The v1.1 address map and its codecs (SPEC §5.10): what a request looks like on the wire,
which ranges exist, and how a range is cut into segments and checked."""

from __future__ import annotations

import zlib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_protocol import memory
from firmware_protocol.errors import MessageError
from firmware_protocol.memory import MemoryRegion
from firmware_protocol.nvm import RECORD_SIZE
from firmware_protocol.services import FIELD_STATE_LEN


def test_the_map() -> None:
    assert memory.ALFID == 0x22  # 2-byte size, 2-byte address
    got = {r.name: (memory.region_info(r).base, memory.region_info(r).length,
                    memory.region_info(r).writable) for r in MemoryRegion}
    assert got == {
        "SLOT_A": (0x1000, RECORD_SIZE, False),
        "SLOT_B": (0x2000, RECORD_SIZE, False),
        "ACTIVE": (0x3000, RECORD_SIZE, False),
        "STAGING": (0x4000, RECORD_SIZE, True),
        "FIELD_STATE": (0x5000, FIELD_STATE_LEN, False),
    }


@pytest.mark.parametrize(("address", "size", "where"), [
    (0x1000, 648, (MemoryRegion.SLOT_A, 0)),
    (0x1000 + 600, 48, (MemoryRegion.SLOT_A, 600)),
    (0x5000 + 587, 1, (MemoryRegion.FIELD_STATE, 587)),
    (0x1000 + 600, 49, None),  # one byte past the slot
    (0x1000, 0, None),  # empty range
    (0x0FFF, 2, None),  # below the map
    (0x6000, 1, None),  # no region there
    (0x5000 + 588, 1, None),
    (0x2FFF, 2, None),  # straddles past slot B's end
])
def test_locate(address: int, size: int, where: tuple[MemoryRegion, int] | None) -> None:
    hit = memory.locate(address, size)
    assert (None if hit is None else (hit[0].region, hit[1])) == where


def test_request_bytes() -> None:
    assert memory.read_memory_request(0x1040, 64).hex() == "2322104000" + "40"
    assert memory.write_memory_request(0x4000, b"\xaa\xbb").hex() == "3d224000000" + "2aabb"
    assert memory.write_memory_response(0x4000, 2).hex() == "7d2240000002"
    assert memory.stage_request().hex() == "31010203"
    assert memory.check_memory_request(0x1000, 648, 64).hex() == "3101020422100002880040"
    assert memory.parse_check_memory(memory.check_memory_option(0x1000, 648, 64)) == (
        0x22, 0x1000, 648, 64)
    assert memory.parse_read_memory(bytes.fromhex("232210400040")) == (0x22, 0x1040, 64)
    assert memory.parse_write_memory(bytes.fromhex("3d2240000002aabb")) == (
        0x22, 0x4000, 2, b"\xaa\xbb")
    with pytest.raises(MessageError):
        memory.parse_read_memory(bytes.fromhex("2322104000"))
    with pytest.raises(MessageError):
        memory.read_memory_request(0x10000, 1)  # does not fit the 2-byte address


def test_segments_and_their_crcs() -> None:
    assert memory.segments(648, 64)[-2:] == [(576, 64), (640, 8)]
    assert len(memory.segments(648, 64)) == memory.check_memory_count(648, 64) == 11
    assert memory.segments(0, 64) == []
    data = bytes(range(256)) * 3
    crcs = memory.segment_crcs(data, 100)
    assert crcs == tuple(zlib.crc32(data[i:i + 100]) for i in range(0, len(data), 100))
    assert memory.decode_crc_list(memory.encode_crc_list(crcs), len(crcs)) == crcs
    with pytest.raises(MessageError):
        memory.decode_crc_list(memory.encode_crc_list(crcs), len(crcs) + 1)
    with pytest.raises(MessageError):
        memory.segments(10, 0)


@given(st.integers(1, 700), st.integers(1, 700))
def test_segments_cover_exactly(length: int, seg: int) -> None:
    plan = memory.segments(length, seg)
    assert sum(n for _, n in plan) == length
    assert all(off == i * seg for i, (off, _) in enumerate(plan))
    assert all(0 < n <= seg for _, n in plan)
