"""Payloads, the sample message, its CAN mapping and the §3 unwrapping rules."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol.errors import MessageError
from firmware_protocol.framing import FrameDecoder, encode_frame
from firmware_protocol.messages import (
    INVALID_RAW,
    SAMPLE_DTYPE,
    SAMPLE_LEN,
    CanFrameKind,
    CanSampleAssembler,
    LinkNak,
    PayloadStats,
    PayloadType,
    RawSample,
    Scales,
    SeqUnwrapper,
    Status,
    TimeUnwrapper,
    UdsPayload,
    can_ids,
    classify_can_id,
    decode_payload,
    decode_sample,
    decode_sample_block,
    encode_can_sample,
    encode_sample,
    link_nak_payload,
    payload_fault,
    sample_payload,
    split_payloads,
    to_physical,
    uds_payload,
)

i16 = st.integers(-32768, 32767)
samples = st.builds(
    RawSample,
    seq=st.integers(0, 0xFFFF),
    t_us=st.integers(0, 0xFFFFFFFF),
    temp=i16,
    gyro=st.tuples(i16, i16, i16),
    accel=st.tuples(i16, i16, i16),
    status=st.integers(0, 0xFF),
)


def mk(seq: int, t_us: int = 0, temp: int = 2500) -> RawSample:
    return RawSample(seq, t_us, temp, (1, -2, 3), (-4, 5, 16384), int(Status.COMPENSATED))


# -- single payloads --------------------------------------------------------------


def test_sample_layout_matches_spec_table() -> None:
    s = RawSample(0x0102, 0x03040506, -2, (1, 2, 3), (4, 5, 6), 0x11)
    b = encode_sample(s)
    assert len(b) == SAMPLE_LEN == 21 == SAMPLE_DTYPE.itemsize
    assert b[0:2] == b"\x02\x01"  # seq u16 LE
    assert b[2:6] == b"\x06\x05\x04\x03"  # t_us u32 LE
    assert b[6:8] == b"\xfe\xff"  # temp i16
    assert struct.unpack("<3h", b[8:14]) == (1, 2, 3)
    assert struct.unpack("<3h", b[14:20]) == (4, 5, 6)
    assert b[20] == 0x11


@settings(max_examples=300)
@given(samples)
def test_sample_round_trip(s: RawSample) -> None:
    assert decode_sample(encode_sample(s)) == s
    p = sample_payload(s)
    assert len(p) == 22 and p[0] == PayloadType.SAMPLE
    assert decode_payload(p) == s
    # and through the framing layer
    assert decode_payload(FrameDecoder().feed_payloads(encode_frame(p))[0]) == s


@pytest.mark.parametrize(
    "bad",
    [
        RawSample(0x10000, 0, 0, (0, 0, 0), (0, 0, 0), 0),
        RawSample(-1, 0, 0, (0, 0, 0), (0, 0, 0), 0),
        RawSample(0, 1 << 32, 0, (0, 0, 0), (0, 0, 0), 0),
        RawSample(0, 0, 40000, (0, 0, 0), (0, 0, 0), 0),
        RawSample(0, 0, 0, (0, 0, 32768), (0, 0, 0), 0),
        RawSample(0, 0, 0, (0, 0), (0, 0, 0), 0),  # type: ignore[arg-type]
        RawSample(0, 0, 0, (0, 0, 0), (0, 0, 0), 256),
    ],
)
def test_encode_sample_refuses_out_of_range(bad: RawSample) -> None:
    with pytest.raises(MessageError):
        encode_sample(bad)
    with pytest.raises(MessageError):
        encode_can_sample(bad, 1)


def test_uds_payload() -> None:
    assert uds_payload(b"\x3e\x00") == b"\x01\x3e\x00"
    assert decode_payload(b"\x01\x3e\x00") == UdsPayload(b"\x3e\x00")
    with pytest.raises(MessageError):
        uds_payload(b"")


@pytest.mark.parametrize(
    ("payload", "fault"),
    [
        (b"", "bad_length"),
        (b"\x01", "bad_length"),
        (b"\x02" + bytes(20), "bad_length"),
        (b"\x02" + bytes(22), "bad_length"),
        (b"\x03" + bytes(40), "unknown_type"),  # SAMPLE_BATCH is reserved
        (b"\x04", "bad_length"),  # LINK_NAK (v1.1) is exactly 2 bytes
        (b"\x04\x01\x00", "bad_length"),
        (b"\x00\x01", "unknown_type"),
        (b"\xff" * 22, "unknown_type"),
    ],
)
def test_payload_faults(payload: bytes, fault: str) -> None:
    assert payload_fault(payload) == fault
    with pytest.raises(MessageError):
        decode_payload(payload)


def test_status_flags() -> None:
    assert [int(f) for f in Status] == [1, 2, 4, 8, 16]
    assert Status(0x09) == Status.COMPENSATED | Status.NO_CAL


def test_raw_sample_valid() -> None:
    assert mk(1).valid
    assert not RawSample(0, 0, INVALID_RAW, (0, 0, 0), (0, 0, 0), 0).valid
    assert not RawSample(0, 0, 0, (0, INVALID_RAW, 0), (0, 0, 0), 0).valid
    assert not RawSample(0, 0, 0, (0, 0, 0), (0, 0, INVALID_RAW), 0).valid


# -- blocks -----------------------------------------------------------------------


@settings(max_examples=100)
@given(st.lists(samples, max_size=40))
def test_decode_sample_block_equals_per_item(ss: list[RawSample]) -> None:
    block = decode_sample_block([sample_payload(s) for s in ss])
    assert block.dtype == SAMPLE_DTYPE and block.shape == (len(ss),)
    for row, s in zip(block, ss, strict=True):
        assert int(row["seq"]) == s.seq
        assert int(row["t_us"]) == s.t_us
        assert int(row["temp"]) == s.temp
        assert tuple(int(v) for v in row["gyro"]) == s.gyro
        assert tuple(int(v) for v in row["accel"]) == s.accel
        assert int(row["status"]) == s.status
    assert block.tobytes() == b"".join(encode_sample(s) for s in ss)


def test_decode_sample_block_refuses_foreign_payloads() -> None:
    good = sample_payload(mk(1))
    with pytest.raises(MessageError):
        decode_sample_block([good, b"\x01" + good[1:]])
    with pytest.raises(MessageError):
        decode_sample_block([good, good[:-1], good + b"\x00"])  # total length fits, items do not


def test_split_payloads_sorts_and_counts() -> None:
    ps = [
        sample_payload(mk(1)),
        b"\x01\x7e\x00",
        b"\x03" + bytes(30),
        sample_payload(mk(2)),
        b"\x02\x00",
        b"\x09",
        sample_payload(mk(3)),
    ]
    stats = PayloadStats()
    batch = split_payloads(ps, stats)
    assert batch.samples["seq"].tolist() == [1, 2, 3]
    assert batch.uds == (UdsPayload(b"\x7e\x00"),)
    assert (stats.samples, stats.uds, stats.unknown_type, stats.bad_length) == (3, 1, 2, 1)
    only = split_payloads([sample_payload(mk(i)) for i in range(5)], stats)
    assert only.samples["seq"].tolist() == list(range(5)) and only.uds == ()
    assert split_payloads([]).samples.shape == (0,)


def test_to_physical_scales_and_masks() -> None:
    ss = [
        RawSample(0, 10, 2550, (131, -262, 0), (16384, 0, -8192), 1),
        RawSample(1, 20, INVALID_RAW, (0, 0, 0), (0, 0, 0), 0),
        RawSample(2, 30, 0, (0, INVALID_RAW, 0), (0, 0, 0), 0),
        RawSample(3, 40, 0, (0, 0, 0), (INVALID_RAW, 0, 0), 0),
    ]
    ph = to_physical(decode_sample_block([sample_payload(s) for s in ss]))
    assert ph.t_us.tolist() == [10, 20, 30, 40] and ph.t_us.dtype == np.int64
    assert ph.temp_c[0] == pytest.approx(25.5)
    np.testing.assert_allclose(ph.gyro_dps[0], [1.0, -2.0, 0.0])
    np.testing.assert_allclose(ph.accel_g[0], [1.0, 0.0, -0.5])
    assert ph.gyro_dps.shape == (4, 3) and ph.accel_g.shape == (4, 3)
    assert ph.valid.tolist() == [True, False, False, False]
    assert ph.status.tolist() == [1, 0, 0, 0]
    nan = to_physical(decode_sample_block([sample_payload(ss[0])]), Scales(gyro_lsb=float("nan")))
    assert nan.valid.tolist() == [False]
    with pytest.raises(MessageError):
        to_physical(np.zeros(3, dtype=np.int16))


# -- unwrapping (§3 host rules) ---------------------------------------------------------


def test_seq_unwrap_across_wrap_with_gap() -> None:
    u = SeqUnwrapper()
    out = [u.update(s) for s in (65533, 65534, 65535, 0, 3, 4)]
    assert out == [65533, 65534, 65535, 65536, 65539, 65540]
    assert u.stats.lost == 2 and u.stats.accepted == 6


def test_seq_duplicate_and_backward() -> None:
    u = SeqUnwrapper()
    assert u.update(10) == 10
    assert u.update(10) is None
    assert u.update(5) == 11  # backward: re-anchored, index still moves on
    assert u.update(6) == 12
    assert (u.stats.duplicates, u.stats.backward, u.stats.lost) == (1, 1, 0)
    u.reset()
    assert u.last is None and u.update(0) == 0
    with pytest.raises(MessageError):
        u.update(65536)


@settings(max_examples=300)
@given(st.lists(st.integers(0, 0xFFFF), max_size=40), st.integers(0, 40))
def test_seq_update_array_equals_scalar(seqs: list[int], split: int) -> None:
    a, b = SeqUnwrapper(), SeqUnwrapper()
    scalar = [a.update(s) for s in seqs]
    arr = np.array(seqs, dtype=np.uint16)
    o1, k1 = b.update_array(arr[:split])
    o2, k2 = b.update_array(arr[split:])
    out, keep = np.concatenate([o1, o2]), np.concatenate([k1, k2])
    assert [int(o) if k else None for o, k in zip(out, keep, strict=True)] == scalar
    assert a.stats == b.stats
    assert np.all(np.diff(out) >= 0)


@settings(max_examples=200)
@given(st.integers(0, 0xFFFF), st.lists(st.integers(1, 300), max_size=50))
def test_seq_forward_steps_count_lost(start: int, steps: list[int]) -> None:
    u = SeqUnwrapper()
    u.update(start)
    idx = start
    for d in steps:
        idx += d
        assert u.update(idx & 0xFFFF) == idx
    assert u.stats.lost == sum(d - 1 for d in steps)


def test_time_unwrap() -> None:
    u = TimeUnwrapper()
    top = 0xFFFFFFFF
    assert [u.update(t) for t in (top - 10, top, 5, 1000)] == [top - 10, top, top + 6, top + 1001]
    assert u.stats.wraps == 1
    # A backward step of less than 2**31 is not a wrap: counted, zero elapsed.
    assert u.update(500) == top + 1001
    assert u.update(600) == top + 1101
    assert u.stats.backward == 1
    with pytest.raises(MessageError):
        u.update(-1)


@settings(max_examples=300)
@given(st.lists(st.integers(0, 0xFFFFFFFF), max_size=40), st.integers(0, 40))
def test_time_update_array_equals_scalar(ts: list[int], split: int) -> None:
    a, b = TimeUnwrapper(), TimeUnwrapper()
    scalar = [a.update(t) for t in ts]
    arr = np.array(ts, dtype=np.uint32)
    out = np.concatenate([b.update_array(arr[:split]), b.update_array(arr[split:])])
    assert out.tolist() == scalar
    assert a.stats == b.stats
    assert np.all(np.diff(out) >= 0)


@settings(max_examples=200)
@given(st.integers(0, 0xFFFFFFFF), st.lists(st.integers(0, (1 << 31) - 1), max_size=30))
def test_time_forward_steps_exact(start: int, steps: list[int]) -> None:
    u = TimeUnwrapper()
    u.update(start)
    t = start
    for d in steps:
        t += d
        assert u.update(t & 0xFFFFFFFF) == t


# -- CAN (§4) ---------------------------------------------------------------------------


def test_can_ids() -> None:
    ids = can_ids(5)
    assert (ids.sample_a, ids.sample_g, ids.sample_x, ids.request, ids.response) == (
        0x105,
        0x145,
        0x185,
        0x605,
        0x685,
    )
    for bad in (0, 64, -1):
        with pytest.raises(MessageError):
            can_ids(bad)
    assert classify_can_id(0x13F) == (CanFrameKind.SAMPLE_A, 63)
    assert classify_can_id(0x685) == (CanFrameKind.RESPONSE, 5)
    assert classify_can_id(0x100) is None and classify_can_id(0x7FF) is None


def test_can_frames_layout() -> None:
    s = RawSample(0x1234, 0xDEADBEEF, -100, (1, 2, 3), (-1, -2, -3), 0x09)
    frames = encode_can_sample(s, 7)
    assert [i for i, _ in frames] == [0x107, 0x147, 0x187]
    a, g, x = (d for _, d in frames)
    assert all(len(d) == 8 for _, d in frames)
    assert a == bytes([0x34, 0x09]) + struct.pack("<hI", -100, 0xDEADBEEF)
    assert g == b"\x34\x00" + struct.pack("<3h", 1, 2, 3)
    assert x == b"\x34\x00" + struct.pack("<3h", -1, -2, -3)


@settings(max_examples=200)
@given(st.lists(samples, min_size=1, max_size=20), st.integers(1, 63))
def test_can_round_trip(ss: list[RawSample], node: int) -> None:
    # Consecutive seqs so the 8-bit unwrap is exact; the 16-bit seq is
    # reconstructed from the first sample's low byte.
    start = ss[0].seq
    ss = [
        RawSample((start + i) & 0xFFFF, s.t_us, s.temp, s.gyro, s.accel, s.status)
        for i, s in enumerate(ss)
    ]
    asm = CanSampleAssembler(node)
    out = []
    for s in ss:
        for arb, data in encode_can_sample(s, node):
            r = asm.feed(arb, data)
            if r is not None:
                out.append(r)
    assert len(out) == len(ss)
    for i, (got, want) in enumerate(zip(out, ss, strict=True)):
        assert got.seq == ((start & 0xFF) + i) & 0xFFFF
        assert got.seq & 0xFF == want.seq & 0xFF
        assert (got.t_us, got.temp, got.gyro, got.accel, got.status) == (
            want.t_us,
            want.temp,
            want.gyro,
            want.accel,
            want.status,
        )
    assert asm.stats.samples == len(ss) and asm.stats.incomplete == 0


def test_can_lost_middle_frame_counts_incomplete() -> None:
    asm = CanSampleAssembler(3)
    f1, f2, f3 = (encode_can_sample(mk(i), 3) for i in (1, 2, 3))
    got = [asm.feed(*f) for f in f1 + [f2[0], f2[2]] + f3]
    samples_out = [g for g in got if g is not None]
    assert [s.seq for s in samples_out] == [1, 3]
    assert asm.stats.incomplete == 1 and asm.stats.samples == 2
    # SeqUnwrapper downstream sees one lost sample.
    u = SeqUnwrapper()
    for s in samples_out:
        u.update(s.seq)
    assert u.stats.lost == 1


def test_can_any_order_within_a_sample() -> None:
    asm = CanSampleAssembler(3)
    a, g, x = encode_can_sample(mk(9), 3)
    assert asm.feed(*x) is None and asm.feed(*a) is None
    r = asm.feed(*g)
    assert r is not None and r.seq == 9


def test_can_seq_unwrap_across_255() -> None:
    asm = CanSampleAssembler(1)
    out = []
    for seq in (253, 254, 255, 256, 257, 260):  # 8-bit: 253, 254, 255, 0, 1, 4
        for f in encode_can_sample(mk(seq & 0xFFFF), 1):
            r = asm.feed(*f)
            if r is not None:
                out.append(r.seq)
    assert out == [253, 254, 255, 256, 257, 260]
    # The reconstructed seq wraps at 16 bits like a UART seq.
    asm2 = CanSampleAssembler(1)
    asm2._seq16, asm2._last8 = 0xFFFF, 0xFF  # as after 65536 samples
    for f in encode_can_sample(mk(0x0100), 1):
        r = asm2.feed(*f)
    assert r is not None and r.seq == 0


def test_can_bad_length_foreign_duplicate_flush() -> None:
    asm = CanSampleAssembler(2)
    a, g, x = encode_can_sample(mk(4), 2)
    assert asm.feed(a[0], a[1][:7]) is None
    assert asm.feed(0x105, a[1]) is None  # another node's id
    assert asm.feed(0x602, bytes(8)) is None  # ISO-TP, not a sample frame
    assert asm.feed(*a) is None
    assert asm.feed(*a) is None
    assert asm.feed(*g) is None
    asm.flush()
    st_ = asm.stats
    assert (st_.bad_length, st_.ignored, st_.duplicate, st_.incomplete, st_.samples) == (
        1,
        2,
        1,
        1,
        0,
    )
    assert asm.feed(*x) is None  # the partial was dropped by flush
    asm.reset()
    assert [asm.feed(*f) for f in (a, g, x)][-1] is not None


# -- fuzz (regular suite) ---------------------------------------------------------------


@settings(max_examples=4000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.one_of(
        st.binary(max_size=64),
        st.tuples(st.sampled_from([1, 2, 3, 0, 0xFF]), st.binary(max_size=40)).map(
            lambda t: bytes([t[0]]) + t[1]
        ),
        st.binary(min_size=21, max_size=21).map(lambda b: b"\x02" + b),
    )
)
def test_fuzz_decode_payload_only_message_error(payload: bytes) -> None:
    try:
        msg = decode_payload(payload)
    except MessageError:
        assert payload_fault(payload) is not None
        return
    assert payload_fault(payload) is None
    if isinstance(msg, RawSample):
        assert sample_payload(msg) == payload
    elif isinstance(msg, LinkNak):  # v1.1, SPEC §1 rule 7
        assert link_nak_payload(msg.reason) == payload
    else:
        assert uds_payload(msg.data) == payload


FUZZ_IDS = (0x103, 0x143, 0x183, 0x603, 0x104, 0x7FF, 0, -5, 1 << 29)


def frames_from_bytes(blob: bytes) -> list[tuple[int, bytes]]:
    """Cut a random blob into (id, data) frames; seq bytes drawn from a few values
    so that some samples do assemble and the incomplete/duplicate paths run."""
    frames, i = [], 0
    while i + 2 <= len(blob):
        arb = FUZZ_IDS[blob[i] % len(FUZZ_IDS)]
        n = 6 + blob[i + 1] % 4
        data = blob[i + 2 : i + 2 + n]
        if data:
            data = bytes([data[0] % 3]) + data[1:]
        frames.append((arb, data))
        i += 2 + n
    return frames


@settings(max_examples=4000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200))
def test_fuzz_can_assembler_never_raises(blob: bytes) -> None:
    frames = frames_from_bytes(blob)
    asm = CanSampleAssembler(3)
    n = 0
    for arb, data in frames:
        if asm.feed(arb, data) is not None:
            n += 1
    asm.flush()
    s = asm.stats
    assert s.samples == n
    assert s.frames + s.ignored == len(frames)
    assert 3 * s.samples <= s.frames - s.bad_length
