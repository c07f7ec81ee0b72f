"""NVM record codec and A/B slot selection (SPEC §7)."""

from __future__ import annotations

import dataclasses
import math
import struct
import zlib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_protocol.errors import (
    MessageError,
    NvmBindingError,
    NvmCrcError,
    NvmError,
    NvmFormatError,
)
from firmware_protocol.nvm import (
    BODY_SIZE,
    CRC_OFFSET,
    ERASED,
    LAYOUT_VERSION,
    MAGIC,
    RECORD_SIZE,
    STATE_LEN,
    UID_LEN,
    NvmRecord,
    SlotCheck,
    check_slot,
    decode_record,
    encode_record,
    next_sequence,
    record_crc,
    seal,
    select_boot_slot,
    seq_newer,
)

UID = bytes(range(1, 13))
OTHER_UID = bytes(range(101, 113))
U32 = 1 << 32


def make_record(**changes: object) -> NvmRecord:
    gyro = tuple(float(i) * 0.5 - 3.0 for i in range(STATE_LEN - 1)) + (31.5,)
    accel = (0.0,) * (STATE_LEN - 1) + (math.nan,)
    base = NvmRecord(
        sequence=5,
        uid=UID,
        model=0,
        flags=NvmRecord.FLAG_CENTRED,
        breakpoint=25.0,
        t_ref=25.0,
        min_dt=1.0,
        n_cap=3000.0,
        decay=0.75,
        t_min=-20.0,
        t_max=85.0,
        min_spread=2.0,
        cal_time=1_767_225_600,
        station_id="LINE1-ST3",
        gyro_state=gyro,
        accel_state=accel,
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def rec_bytes(seq: int, uid: bytes = UID) -> bytes:
    return encode_record(make_record(sequence=seq, uid=uid))


def patch(data: bytes, offset: int, new: bytes, *, reseal: bool = True) -> bytes:
    out = data[:offset] + new + data[offset + len(new) :]
    assert len(out) == len(data)
    return seal(out) if reseal else out


def same_floats(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """Bitwise float equality (NaN == NaN with the same payload)."""
    return len(a) == len(b) and all(
        struct.pack("<d", x) == struct.pack("<d", y) for x, y in zip(a, b, strict=True)
    )


# -- layout ----------------------------------------------------------------------


def test_layout_constants_follow_the_field_table() -> None:
    # 84 header bytes + 2 x 35 f64 + CRC-32 (SPEC §7.1 field table)
    assert BODY_SIZE == 84 + 2 * 35 * 8 == 644
    assert CRC_OFFSET == BODY_SIZE
    assert RECORD_SIZE == BODY_SIZE + 4 == 648
    assert len(ERASED) == RECORD_SIZE and set(ERASED) == {0xFF}
    assert MAGIC == b"IMUC" and LAYOUT_VERSION == 1 and UID_LEN == 12 and STATE_LEN == 35


def test_fields_at_spec_offsets() -> None:
    rec = make_record(sequence=0x01020304, model=2, cal_time=0x1122334455667788)
    data = encode_record(rec)
    assert len(data) == RECORD_SIZE
    assert data[0:4] == bytes.fromhex("494d5543")
    assert struct.unpack_from("<HHI", data, 4) == (1, RECORD_SIZE, 0x01020304)
    assert data[12:24] == UID
    assert data[24:28] == bytes([2, 1, 0, 0])
    assert struct.unpack_from("<8f", data, 28) == (25.0, 25.0, 1.0, 3000.0, 0.75, -20.0, 85.0, 2.0)
    assert data[60:68] == bytes.fromhex("8877665544332211")
    assert data[68:84] == b"LINE1-ST3" + bytes(7)
    assert same_floats(struct.unpack_from("<35d", data, 84), rec.gyro_state)
    assert same_floats(struct.unpack_from("<35d", data, 364), rec.accel_state)
    assert data[636:644] == bytes.fromhex("000000000000f87f")  # NaN t_last, canonical quiet NaN
    assert struct.unpack_from("<I", data, 644)[0] == zlib.crc32(data[:644])


def test_crc_is_crc32_iso_hdlc() -> None:
    assert zlib.crc32(b"123456789") == 0xCBF43926
    data = rec_bytes(9)
    assert record_crc(data) == zlib.crc32(data[:BODY_SIZE]) == int.from_bytes(data[-4:], "little")


# -- round trip --------------------------------------------------------------------

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
f64 = st.floats(allow_nan=False, allow_infinity=False)
t_last = st.one_of(f64, st.just(math.nan))
state = st.tuples(st.lists(f64, min_size=34, max_size=34), t_last).map(lambda p: (*p[0], p[1]))


@st.composite
def records(draw: st.DrawFn) -> NvmRecord:
    lo, hi = sorted((draw(f32), draw(f32)))
    return NvmRecord(
        sequence=draw(st.integers(0, U32 - 1)),
        uid=draw(st.binary(min_size=12, max_size=12)),
        model=draw(st.integers(0, 255)),
        flags=draw(st.integers(0, 255)),
        breakpoint=draw(f32),
        t_ref=draw(f32),
        min_dt=draw(f32),
        n_cap=draw(f32),
        decay=draw(f32),
        t_min=lo,
        t_max=hi,
        min_spread=draw(f32),
        cal_time=draw(st.integers(0, (1 << 64) - 1)),
        station_id=draw(st.text(st.characters(min_codepoint=1, max_codepoint=127), max_size=16)),
        gyro_state=draw(state),
        accel_state=draw(state),
    )


@given(records())
def test_round_trip(rec: NvmRecord) -> None:
    data = encode_record(rec)
    assert len(data) == RECORD_SIZE
    back = decode_record(data, expected_uid=rec.uid)
    assert encode_record(back) == data
    plain = ("sequence", "uid", "model", "flags", "cal_time", "station_id")
    for name in plain:
        assert getattr(back, name) == getattr(rec, name), name
    assert same_floats(back.header_floats(), rec.header_floats())
    assert same_floats(back.gyro_state, rec.gyro_state)
    assert same_floats(back.accel_state, rec.accel_state)
    assert check_slot(data, rec.uid) == SlotCheck(True, rec.sequence, None)


def test_round_trip_equality_without_nan() -> None:
    rec = make_record(accel_state=(1.0,) * 35)
    assert decode_record(encode_record(rec)) == rec


@pytest.mark.parametrize("cal_time", [0, 1 << 63, (1 << 64) - 1])
def test_cal_time_is_u64(cal_time: int) -> None:
    data = encode_record(make_record(cal_time=cal_time))
    assert data[60:68] == cal_time.to_bytes(8, "little")
    assert decode_record(data).cal_time == cal_time


def test_header_floats_are_rounded_to_f32() -> None:
    back = decode_record(encode_record(make_record(decay=0.9)))
    assert back.decay == struct.unpack("<f", struct.pack("<f", 0.9))[0] != 0.9


# -- corruption ----------------------------------------------------------------------


def test_every_single_bit_flip_is_detected() -> None:
    data = rec_bytes(42)
    buf = bytearray(data)
    for i in range(len(data) * 8):
        buf[i >> 3] ^= 1 << (i & 7)
        flipped = bytes(buf)
        buf[i >> 3] ^= 1 << (i & 7)
        with pytest.raises(NvmError):
            decode_record(flipped, UID)
        check = check_slot(flipped, UID)
        assert not check.valid and check.sequence is None and check.reason, i
    assert bytes(buf) == data and check_slot(data, UID).valid


def test_flip_reasons() -> None:
    data = rec_bytes(42)
    assert check_slot(patch(data, 0, b"J", reseal=False), UID).reason == "magic"
    assert check_slot(patch(data, 4, b"\x00", reseal=False), UID).reason == "layout"
    assert check_slot(patch(data, 100, b"\x01", reseal=False), UID).reason == "crc"
    assert check_slot(patch(data, CRC_OFFSET, b"\x00", reseal=False), UID).reason == "crc"


def test_erased_slot() -> None:
    assert check_slot(ERASED, UID) == SlotCheck(False, None, "erased")
    with pytest.raises(NvmFormatError, match="erased"):
        decode_record(ERASED)


@pytest.mark.parametrize("size", [0, 1, RECORD_SIZE - 1, RECORD_SIZE + 1, 628])
def test_wrong_length(size: int) -> None:
    data = (rec_bytes(1) * 2)[:size]
    with pytest.raises(NvmFormatError):
        decode_record(data)
    assert check_slot(data, UID).reason == "length"


def test_format_errors_with_good_crc() -> None:
    data = rec_bytes(3)
    with pytest.raises(NvmFormatError):
        decode_record(patch(data, 0, b"IMUD"))
    layout2 = patch(data, 4, struct.pack("<H", 2))
    with pytest.raises(NvmFormatError):
        decode_record(layout2)
    assert check_slot(layout2, UID).reason == "layout"
    short_len = patch(data, 6, struct.pack("<H", 628))
    with pytest.raises(NvmFormatError):
        decode_record(short_len)
    assert check_slot(short_len, UID).reason == "length"
    assert check_slot(patch(data, 68, b"\xe9"), UID).reason == "station_id"
    assert check_slot(patch(data, 68, b"A\x00B"), UID).reason == "station_id"


def test_crc_error_type() -> None:
    data = rec_bytes(3)
    with pytest.raises(NvmCrcError):
        decode_record(patch(data, 200, b"\x55", reseal=False))


def test_wrong_uid_is_a_binding_error() -> None:
    data = rec_bytes(3)
    with pytest.raises(NvmBindingError):
        decode_record(data, expected_uid=OTHER_UID)
    assert check_slot(data, OTHER_UID) == SlotCheck(False, None, "uid")
    assert decode_record(data).uid == UID  # no binding check without expected_uid


@pytest.mark.parametrize(
    ("offset", "value"),
    [
        (84, struct.pack("<d", math.nan)),  # gyro N
        (84 + 8 * 33, struct.pack("<d", math.inf)),  # gyro high sum
        (364 + 8 * 5, struct.pack("<d", -math.inf)),  # accel sum
        (84 + 8 * 34, struct.pack("<d", math.inf)),  # t_last infinite
        (28, struct.pack("<f", math.nan)),  # breakpoint
        (48, struct.pack("<f", math.nan)),  # t_min NaN (would slip past t_min > t_max)
        (56, struct.pack("<f", math.inf)),  # min_spread
        (48, struct.pack("<ff", 30.0, 20.0)),  # t_min > t_max
    ],
)
def test_bad_values_with_good_crc(offset: int, value: bytes) -> None:
    data = patch(rec_bytes(3), offset, value)
    with pytest.raises(NvmError) as info:
        decode_record(data, UID)
    assert type(info.value) is NvmError
    assert check_slot(data, UID).reason == "values"


def test_nan_t_last_with_any_payload_is_valid() -> None:
    data = patch(rec_bytes(3), 84 + 8 * 34, bytes.fromhex("0100000000f0ff7f"))
    rec = decode_record(data, UID)
    assert math.isnan(rec.gyro_state[34])
    assert encode_record(rec) == data  # the payload survives


def test_t_min_equal_t_max_is_valid() -> None:
    assert check_slot(encode_record(make_record(t_min=30.0, t_max=30.0)), UID).valid


@given(st.binary(max_size=2 * RECORD_SIZE))
def test_check_slot_never_raises(data: bytes) -> None:
    assert not check_slot(data, UID).valid


@given(st.integers(0, RECORD_SIZE - 1), st.binary(min_size=1, max_size=8))
def test_check_slot_never_raises_on_resealed_garbage(offset: int, junk: bytes) -> None:
    data = rec_bytes(3)
    junk = junk[: RECORD_SIZE - offset]
    mutated = patch(data, offset, junk, reseal=offset + len(junk) <= BODY_SIZE)
    check = check_slot(mutated, UID)
    assert check.valid == (check.reason is None)


# -- encode refuses what it cannot store -----------------------------------------------


@pytest.mark.parametrize(
    "changes",
    [
        {"gyro_state": (0.0,) * 34},
        {"accel_state": (0.0,) * 36},
        {"uid": bytes(11)},
        {"uid": bytes(13)},
        {"station_id": "X" * 17},
        {"station_id": "Stäion"},
        {"station_id": "A\x00B"},
        {"sequence": -1},
        {"sequence": U32},
        {"model": 256},
        {"flags": -1},
        {"cal_time": -1},
        {"t_min": 90.0},
        {"breakpoint": math.nan},
        {"n_cap": 1e39},
        {"gyro_state": (math.nan,) * 35},
        {"accel_state": (0.0,) * 34 + (math.inf,)},
        {"gyro_state": ("x",) * 35},
    ],
)
def test_encode_rejects_bad_fields(changes: dict[str, object]) -> None:
    with pytest.raises(MessageError):
        encode_record(make_record(**changes))


def test_seal_rejects_wrong_size() -> None:
    with pytest.raises(MessageError):
        seal(bytes(10))


# -- sequence arithmetic and A/B selection -----------------------------------------------


@pytest.mark.parametrize(
    ("a", "b", "newer"),
    [
        (1, 0, True),
        (0, 1, False),
        (5, 5, False),
        (0, 0xFFFFFFFF, True),
        (0xFFFFFFFF, 0, False),
        (3, 0xFFFFFFF0, True),
        (0x7FFFFFFF, 0, True),
        (0x80000000, 0, False),  # exactly half-way: undefined, neither is newer
        (0, 0x80000000, False),
    ],
)
def test_seq_newer(a: int, b: int, newer: bool) -> None:
    assert seq_newer(a, b) is newer


@given(st.integers(0, U32 - 1), st.integers(1, (1 << 31) - 1))
def test_seq_newer_by_distance(b: int, k: int) -> None:
    a = (b + k) % U32
    assert seq_newer(a, b)
    assert not seq_newer(b, a)


@pytest.mark.parametrize("bad", [-1, U32])
def test_seq_newer_range(bad: int) -> None:
    with pytest.raises(MessageError):
        seq_newer(bad, 0)


@pytest.mark.parametrize(
    ("seq_a", "seq_b", "boot"),
    [
        (1, 2, 1),
        (2, 1, 0),
        (7, 7, 0),
        (0xFFFFFFFF, 0, 1),
        (0, 0xFFFFFFFF, 0),
        (0xFFFFFFFE, 0xFFFFFFFF, 1),
    ],
)
def test_higher_sequence_wins(seq_a: int, seq_b: int, boot: int) -> None:
    assert select_boot_slot(rec_bytes(seq_a), rec_bytes(seq_b), UID) == boot


def test_one_slot_corrupt_boots_the_other() -> None:
    good_old, good_new = rec_bytes(1), rec_bytes(2)
    bad_new = patch(good_new, 300, b"\x00\x01", reseal=False)
    assert select_boot_slot(good_old, bad_new, UID) == 0
    assert select_boot_slot(bad_new, good_old, UID) == 1
    assert select_boot_slot(ERASED, good_old, UID) == 1
    assert select_boot_slot(good_old, ERASED, UID) == 0
    assert select_boot_slot(good_old, rec_bytes(9, OTHER_UID), UID) == 0


def test_both_invalid_is_none() -> None:
    assert select_boot_slot(ERASED, ERASED, UID) is None
    assert select_boot_slot(rec_bytes(1, OTHER_UID), b"", UID) is None


@pytest.mark.parametrize(
    ("slot_a", "slot_b", "expected"),
    [
        (ERASED, ERASED, 1),
        (None, ERASED, 6),
        (ERASED, None, 6),
        (0xFFFFFFFF, ERASED, 0),
        (0xFFFFFFFF, 0, 1),
        (0, 0xFFFFFFFF, 1),
        (3, 4, 5),
        (9, 2, 10),
    ],
)
def test_next_sequence(slot_a: object, slot_b: object, expected: int) -> None:
    def slot(v: object) -> bytes:
        if v is None:
            return rec_bytes(5)
        if isinstance(v, bytes):
            return v
        assert isinstance(v, int)
        return rec_bytes(v)

    assert next_sequence(slot(slot_a), slot(slot_b), UID) == expected


def test_next_sequence_ignores_foreign_and_corrupt_slots() -> None:
    foreign = rec_bytes(50, OTHER_UID)
    corrupt = patch(rec_bytes(60), 500, b"\xaa", reseal=False)
    assert next_sequence(foreign, corrupt, UID) == 1
    assert next_sequence(foreign, rec_bytes(7), UID) == 8


# -- torn writes (power lost at any byte of a COMMIT, SPEC §7.4) -----------------------


@pytest.mark.parametrize("background", ["erased", "old"])
def test_torn_write_never_yields_a_new_valid_slot(background: str) -> None:
    old = encode_record(make_record(sequence=10, station_id="OLD", t_max=60.0))
    new = encode_record(make_record(sequence=11, station_id="NEW", t_max=70.0))
    under = ERASED if background == "erased" else old
    other_slot = rec_bytes(10)
    seen_invalid = 0
    for k in range(RECORD_SIZE):  # bytes 0 .. k-1 programmed, the rest as before
        torn = new[:k] + under[k:]
        check = check_slot(torn, UID)
        if torn == new:
            assert check.valid and check.sequence == 11
        elif torn == under:
            assert check == (
                SlotCheck(True, 10, None) if under == old else SlotCheck(False, None, "erased")
            )
        else:
            assert not check.valid, k
            assert check.reason in {"crc", "magic", "layout", "length", "erased"}
            seen_invalid += 1
            # the slot being written never takes over from the other (previous) slot
            assert select_boot_slot(other_slot, torn, UID) == 0
            assert select_boot_slot(torn, other_slot, UID) == 1
            assert next_sequence(other_slot, torn, UID) == 11
    assert seen_invalid > RECORD_SIZE - 20
    assert check_slot(new, UID).valid
