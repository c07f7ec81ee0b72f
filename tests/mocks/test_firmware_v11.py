"""The board's v1.1 services (SPEC §5.10, §1 rule 7, §8.6, §8.7), driven directly.

What a v1.1 host relies on: the memory map answers exactly the bytes the DIDs answer, the
staging buffer becomes the staged record only through every check an NVM_STAGE write
gets, CHECK_MEMORY's CRCs are the bytes' CRCs, and a board made to speak v1.0 has none
of it, so a v1.1 host falls back to the v1.0 transfers.
"""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest

from firmware_protocol import memory
from firmware_protocol.messages import Status
from firmware_protocol.nvm import RECORD_SIZE, NvmRecord, decode_record, encode_record, seal
from firmware_protocol.services import Identity, NvmStatus, StageResult
from mocks.firmware import BoardIdentity, BoardSpec, python_board
from mocks.physics import BoardTruth, draw_truth

from .test_firmware import SECRET, UID, Board, ConstantSource, _bad_records, nrc


def make_board(truth: BoardTruth, protocol: str = "1.1", temp_c: float = 30.0) -> Board:
    fw = python_board(BoardSpec(BoardIdentity(uid=UID, serial="IMU-S0001"), SECRET,
                       ConstantSource(truth, temp_c), rng=np.random.default_rng(1),
                       protocol=protocol))  # type: ignore[arg-type]
    return Board(fw, truth)


@pytest.fixture
def truth() -> BoardTruth:
    return draw_truth(np.random.default_rng(7))


@pytest.fixture
def board(truth: BoardTruth) -> Board:
    return make_board(truth)


def stage_via_memory(board: Board, record: bytes, segment: int = 64, now: float = 0.0) -> bytes:
    """Write ``record`` into the staging buffer in segments, then STAGE; the STAGE answer."""
    for off, n in memory.segments(len(record), segment):
        addr = memory.MemoryRegion.STAGING + off
        assert board.req(memory.write_memory_request(addr, record[off:off + n]), now) == \
            memory.write_memory_response(addr, n)
    return board.req("31010203", now)


def read_region(board: Board, region: memory.MemoryRegion, segment: int = 64,
                now: float = 0.0) -> bytes:
    info = memory.region_info(region)
    out = b""
    for off, n in memory.segments(info.length, segment):
        resp = board.req(memory.read_memory_request(info.base + off, n), now)
        assert resp[:1] == b"\x63", resp.hex()
        out += resp[1:]
    return out


def test_identity_says_1_1_and_a_v1_0_board_has_no_v1_1_services(truth: BoardTruth) -> None:
    b = make_board(truth)
    assert Identity.decode(b.req("22f180")[3:]).speaks_v1_1()
    old = make_board(truth, protocol="1.0")
    ident = Identity.decode(old.req("22f180")[3:])
    assert ident.protocol_version == 0x0100 and not ident.speaks_v1_1()
    assert old.req("232210000040") == nrc(0x23, 0x11)
    assert old.req("3d2240000001aa") == nrc(0x3D, 0x11)
    assert old.req("31010203") == nrc(0x31, 0x31)  # STAGE: an unknown routine in v1.0
    assert old.req("3101020422100002880040") == nrc(0x31, 0x31)
    assert old.req("22f1a4") == nrc(0x22, 0x31) and old.req("22f186") == nrc(0x22, 0x31)
    assert old.fw.link_nak("crc") is None
    assert old.fw.uds_frame(b"\x7e\x00") == bytes.fromhex("03017e03d0fa00")  # one delimiter
    assert b.fw.uds_frame(b"\x7e\x00") == bytes.fromhex("03017e03d0fa0000")  # v1.1: two
    with pytest.raises(ValueError):
        make_board(truth, protocol="2.0")


def test_memory_reads_answer_what_the_dids_answer(board: Board, make_record) -> None:
    assert read_region(board, memory.MemoryRegion.SLOT_A) == board.req("22f1a1")[3:]
    assert board.req("232230000040") == nrc(0x23, 0x22)  # no active record yet
    board.unlock()
    board.write(make_record(UID, 1, board.truth))
    board.req("1101")
    for region, did in ((memory.MemoryRegion.SLOT_A, "22f1a1"), (memory.MemoryRegion.SLOT_B, "22f1a2"),
                        (memory.MemoryRegion.ACTIVE, "22f1a3")):
        assert read_region(board, region, 100, now=1.0) == board.req(did, now=1.0)[3:]
    assert read_region(board, memory.MemoryRegion.FIELD_STATE, now=1.0) == \
        board.req("22f1a4", 1.0)[3:]
    whole = board.req(memory.read_memory_request(memory.MemoryRegion.SLOT_A, RECORD_SIZE), 1.0)
    assert whole[1:] == board.fw.flash.read(0)  # one segment of 648 is allowed too


def test_check_memory_is_the_crc_of_every_segment(board: Board, make_record) -> None:
    board.unlock()
    board.write(make_record(UID, 1, board.truth))
    data = board.fw.flash.read(0)
    resp = board.req(memory.check_memory_request(memory.MemoryRegion.SLOT_A, RECORD_SIZE, 64))
    assert resp[:4] == bytes.fromhex("71010204")
    assert memory.decode_crc_list(resp[4:], 11) == tuple(
        zlib.crc32(data[i:i + 64]) for i in range(0, RECORD_SIZE, 64))
    resp = board.req(memory.check_memory_request(memory.MemoryRegion.SLOT_A + 600, 48, 48))
    assert memory.decode_crc_list(resp[4:], 1) == (zlib.crc32(data[600:]),)


def test_stage_through_the_buffer_then_commit_as_in_v1_0(board: Board, make_record) -> None:
    record = make_record(UID, 1, board.truth)
    board.unlock()
    resp = stage_via_memory(board, record, 48)
    assert resp[:4] == bytes.fromhex("71010203")
    assert StageResult.decode(resp[4:]).crc32 == zlib.crc32(record[:644])
    assert read_region(board, memory.MemoryRegion.STAGING) == record
    assert NvmStatus.decode(board.req("22f1a0")[3:]).staged
    assert board.req("31010201")[:4] == bytes.fromhex("71010201")
    assert board.fw.flash.read(0) == record


def test_the_buffer_lives_as_long_as_the_unlock(board: Board, make_record) -> None:
    board.unlock()
    stage_via_memory(board, make_record(UID, 1, board.truth))
    board.req("1003")  # re-entering a session re-locks: staged record and buffer are gone
    assert read_region(board, memory.MemoryRegion.STAGING) == b"\xff" * RECORD_SIZE
    assert not NvmStatus.decode(board.req("22f1a0")[3:]).staged
    assert board.req("31010203") == nrc(0x31, 0x33)  # locked again


def _more_bad_records(make_record, truth: BoardTruth) -> dict[str, bytes]:
    """Records that fail a §7.3 rule §5.4 v1.0 did not list (issue 11, gap 8)."""
    rec = decode_record(make_record(UID, 1, truth), UID)
    inf_state = list(rec.gyro_state)
    inf_state[3] = math.inf
    raw = bytearray(make_record(UID, 1, truth))
    struct.pack_into("<280s", raw, 84, struct.pack("<35d", *inf_state))
    station = bytearray(make_record(UID, 1, truth))
    station[68] = 0xE9  # 'é' in Latin-1: not ASCII
    return {"inf_state": seal(bytes(raw)), "station_not_ascii": seal(bytes(station))}


@pytest.mark.parametrize("name", ["bad_crc", "bad_magic", "wrong_uid", "t_min_gt_t_max", "erased",
                                  "inf_state", "station_not_ascii"])
def test_stage_refuses_what_nvm_stage_refuses(board: Board, make_record, name: str) -> None:
    records = {**_bad_records(make_record, board.truth), **_more_bad_records(make_record, board.truth)}
    good = records["good"]
    board.unlock()
    # both paths refuse the record with 0x31 ...
    assert board.req(b"\x2e\xf1\xb0" + records[name]) == nrc(0x2E, 0x31)
    # ... and a refusal keeps an earlier staged record (SPEC §5.4, v1.1)
    assert stage_via_memory(board, good)[:4] == bytes.fromhex("71010203")
    assert stage_via_memory(board, records[name]) == nrc(0x31, 0x31)
    assert board.fw.staged == good
    assert board.req("31010201")[:4] == bytes.fromhex("71010201")
    assert board.fw.flash.read(0) == good


V11_REFUSALS: list[tuple[str, str, str, int]] = [
    # (name, state, request hex, NRC) in the order of SPEC §5.10's checks
    ("rmba no alfid", "default", "23", 0x13),
    ("rmba bad alfid", "default", "231410000040", 0x31),
    ("rmba short", "default", "2322100000", 0x13),
    ("rmba long", "default", "23221000004000", 0x13),
    ("rmba size 0", "default", "232210000000", 0x31),
    ("rmba past slot", "default", "232212600040", 0x31),
    ("rmba no region", "default", "232260000001", 0x31),
    ("rmba active none", "default", "232230000001", 0x22),
    ("wmba no alfid", "unlocked", "3d", 0x13),
    ("wmba bad alfid", "unlocked", "3d44400000000001aa", 0x31),
    ("wmba short", "unlocked", "3d224000", 0x13),
    ("wmba read-only", "unlocked", "3d2210000001aa", 0x31),
    ("wmba past buffer", "unlocked", "3d2242870002aaaa", 0x31),
    ("wmba default session", "default", "3d2240000001aa", 0x7F),
    ("wmba locked", "extended", "3d2240000001aa", 0x33),
    ("wmba data short", "unlocked", "3d2240000002aa", 0x13),
    ("stage default session", "default", "31010203", 0x7F),
    ("stage locked", "extended", "31010203", 0x33),
    ("stage too long", "unlocked", "3101020300", 0x13),
    ("stage stop", "unlocked", "31020203", 0x12),
    ("stage erased buffer", "unlocked", "31010203", 0x31),
    ("check short", "default", "310102042210000288", 0x13),
    ("check bad alfid", "default", "3101020412100002880040", 0x31),
    ("check no region", "default", "3101020422600000100010", 0x31),
    ("check segment 0", "default", "3101020422100002880000", 0x31),
    ("check 81 segments", "default", "3101020422100002880008", 0x31),
    ("check results", "default", "3103020422100002880040", 0x12),
    ("rdbi field state long", "default", "22f1a400", 0x13),
]


@pytest.mark.parametrize(("name", "state", "request_", "code"), V11_REFUSALS,
                         ids=[m[0] for m in V11_REFUSALS])
def test_every_v1_1_refusal(board: Board, name: str, state: str, request_: str, code: int) -> None:
    if state == "unlocked":
        board.unlock()
    elif state == "extended":
        board.req("1003")
    req = bytes.fromhex(request_)
    assert board.req(req) == nrc(req[0], code), name


def test_active_session_did(board: Board) -> None:
    assert board.req("22f186") == bytes.fromhex("62f18601")
    board.req("1003")
    assert board.req("22f186") == bytes.fromhex("62f18603")


def test_link_nak_and_the_second_delimiter(board: Board) -> None:
    nak = board.fw.link_nak("crc")
    assert nak is not None and nak.endswith(b"\x00\x00") and board.fw.counters.naks == 1
    from firmware_protocol.framing import FrameDecoder

    dec = FrameDecoder()
    assert dec.feed_payloads(nak) == [b"\x04\x01"]
    assert dec.feed_payloads(board.fw.uds_frame(b"\x7e\x00")) == [b"\x01\x7e\x00"]
    assert dec.stats.frames == 2 and dec.stats.errors == 0  # the empty frame is not counted


def test_out_of_range_only_when_a_clamped_temperature_was_used(truth: BoardTruth, make_record) -> None:
    b = make_board(truth, temp_c=30.0)
    rec = decode_record(make_record(UID, 1, truth, t_min=-20.0, t_max=20.0), UID)
    unknown = encode_record(NvmRecord(**{**rec.__dict__, "model": 9}))  # a model byte nobody knows
    b.unlock()
    b.write(unknown)
    b.req("1101")
    b.req("31010200", now=1.0)
    out = b.fw.stream(0.5)
    assert out and all(not s.status & (Status.COMPENSATED | Status.OUT_OF_RANGE | Status.NO_CAL)
                       for s in out)


def test_a_constant_correction_leaves_no_fixed_half_lsb_bias(truth: BoardTruth, make_record) -> None:
    """Gap 7: at a clamped (so constant) temperature the mean output is the exact correction."""
    b = make_board(truth, temp_c=30.0)
    b.unlock()
    b.write(make_record(UID, 1, truth, t_min=-20.0, t_max=20.0))
    b.req("1101")
    b.req("31010200", now=1.0)
    b.req(b"\x31\x01\x02\x00" + struct.pack("<H", 1000), now=1.0)  # 1 kHz: many samples
    out = b.fw.stream(2.0)
    n = len(out)
    assert n > 1500
    comp = b.fw.core.nvm.comp
    assert comp is not None and comp.gyro is not None
    from firmware_protocol.compensation import corrections, quantise

    raw, _ = quantise(truth.gyro.offset(np.array([30.0]))[0], 1 / 131)
    c, ok = corrections(comp.gyro, comp.record.t_ref, np.array([20.0]))
    exact = raw - c[0] * 131  # what the mean must be, in LSB
    mean = np.mean([s.gyro for s in out], axis=0)
    assert ok[0] and np.all(np.abs(mean - exact) <= 1.0 / n + 1e-9)
    # v1.0's rounding would have been off by the fraction of the correction:
    assert np.any(np.abs((raw - np.rint(c[0] * 131)) - exact) > 0.05)
