"""UART framing (SPEC §1) against an independent byte-at-a-time reference receiver.

The reference below is written from the SPEC text with a hand-rolled COBS
decoder and a bitwise CRC, deliberately slow and obvious; the real decoder
(split on 0x00, C cobs) must produce the same events and counters for every
stream and every way of chunking it.
"""

from __future__ import annotations

import random

import pytest
from cobs import cobs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol.errors import FramingError, MessageError
from firmware_protocol.framing import (
    MAX_FRAME,
    MAX_PAYLOAD,
    DecoderStats,
    Frame,
    FrameDecoder,
    FrameError,
    decode_frame,
    encode_frame,
    max_encoded_len,
)

Event = Frame | FrameError

# -- reference model ----------------------------------------------------------


def ref_crc16_ccitt_false(data: bytes) -> int:
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = (((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)) & 0xFFFF
    return crc


def ref_cobs_decode(body: bytes) -> bytes:
    out = bytearray()
    i, n = 0, len(body)
    while i < n:
        code = body[i]
        if code == 0 or i + code > n:
            raise ValueError("bad code")
        block = body[i + 1 : i + code]
        if 0 in block:
            raise ValueError("zero in block")
        out += block
        i += code
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


def ref_classify(body: bytes) -> Event:
    try:
        decoded = ref_cobs_decode(body)
    except ValueError:
        return FrameError("cobs")
    if len(decoded) < 3:
        return FrameError("short")
    payload, trailer = decoded[:-2], decoded[-2:]
    if ref_crc16_ccitt_false(payload) != int.from_bytes(trailer, "big"):
        return FrameError("crc")
    if len(payload) > MAX_PAYLOAD:
        return FrameError("oversize")
    return Frame(payload)


def ref_receive(data: bytes, max_frame: int = MAX_FRAME) -> list[Event]:
    """SPEC §1 receiver rules 1-4, one byte at a time."""
    events: list[Event] = []
    buf = bytearray()
    skipping = False
    for b in data:
        if skipping:
            skipping = b != 0
            continue
        if b == 0:
            if buf:
                events.append(ref_classify(bytes(buf)))
            buf.clear()
            continue
        buf.append(b)
        if len(buf) > max_frame - 1:
            events.append(FrameError("oversize"))
            buf.clear()
            skipping = True
    return events


def stats_of(events: list[Event]) -> dict[str, int]:
    out = {"frames": 0, "oversize": 0, "cobs": 0, "short": 0, "crc": 0}
    for e in events:
        out["frames" if isinstance(e, Frame) else e.kind] += 1
    return out


def counters(s: DecoderStats) -> dict[str, int]:
    return {
        "frames": s.frames,
        "oversize": s.oversize,
        "cobs": s.cobs,
        "short": s.short,
        "crc": s.crc,
    }


# -- strategies ----------------------------------------------------------------

payloads = st.binary(min_size=1, max_size=MAX_PAYLOAD)
small_payloads = st.binary(min_size=1, max_size=64)


@st.composite
def streams(draw: st.DrawFn, max_segments: int = 12) -> tuple[bytes, list[bytes]]:
    """A line with good frames, each preceded by a flush delimiter, and faults between.

    Returns the bytes and the payloads of the good frames, in order.
    """
    out = bytearray()
    good: list[bytes] = []
    for _ in range(draw(st.integers(0, max_segments))):
        kind = draw(st.sampled_from(["good", "garbage", "garbage0", "trunc", "crc", "oversize"]))
        if kind == "good":
            p = draw(small_payloads)
            out += b"\x00" + encode_frame(p)
            good.append(p)
        elif kind == "garbage":
            out += draw(st.binary(max_size=80)).replace(b"\x00", b"\x5a")
        elif kind == "garbage0":
            out += draw(st.binary(max_size=80))
        elif kind == "trunc":
            f = encode_frame(draw(small_payloads))
            cut = draw(st.integers(1, len(f) - 1))
            out += b"\x00" + f[: len(f) - 1 - cut] + b"\x00"
        elif kind == "crc":
            p = draw(small_payloads)
            crc = ref_crc16_ccitt_false(p) ^ draw(st.integers(1, 0xFFFF))
            out += b"\x00" + cobs.encode(p + crc.to_bytes(2, "big")) + b"\x00"
        else:
            n = draw(st.integers(MAX_FRAME - 1, MAX_FRAME + 600))
            out += b"\x00" + b"\x33" * n
    return bytes(out), good


def chunkings(data: bytes, rng: random.Random) -> list[bytes]:
    chunks, i = [], 0
    while i < len(data):
        n = rng.choice((1, 2, 3, 7, 25, 26, 100, 1031, 1032, 5000))
        chunks.append(data[i : i + n])
        i += n
    return chunks


def feed_all(dec: FrameDecoder, chunks: list[bytes]) -> list[Event]:
    out: list[Event] = []
    for c in chunks:
        out += dec.feed(c)
    return out


# -- encoder -------------------------------------------------------------------


def test_max_frame_arithmetic() -> None:
    assert max_encoded_len(MAX_PAYLOAD) == MAX_FRAME == 1032
    # A sample: 22-byte payload -> 26 bytes on the wire (SPEC §3).
    assert max_encoded_len(22) == 26


def test_worst_case_frame_is_max_frame() -> None:
    # A payload with no zero byte whose CRC has no zero byte either: no
    # stuffing shortcut, every 254 bytes cost a code byte.
    for fill in range(1, 256):
        p = bytes([fill]) * MAX_PAYLOAD
        crc = ref_crc16_ccitt_false(p)
        if crc & 0xFF and crc >> 8:
            break
    f = encode_frame(p)
    assert len(f) == MAX_FRAME
    assert FrameDecoder().feed(f) == [Frame(p)]


@pytest.mark.parametrize("n", [0, MAX_PAYLOAD + 1])
def test_encode_refuses_bad_length(n: int) -> None:
    with pytest.raises(MessageError):
        encode_frame(b"\x01" * n)


def test_encoded_frame_has_single_trailing_delimiter() -> None:
    f = encode_frame(b"\x00" * 300)
    assert f.endswith(b"\x00") and f.count(0) == 1


@settings(max_examples=300)
@given(payloads)
def test_round_trip(p: bytes) -> None:
    f = encode_frame(p)
    assert len(f) <= max_encoded_len(len(p)) <= MAX_FRAME
    assert decode_frame(f) == p
    assert decode_frame(f[:-1]) == p
    dec = FrameDecoder()
    assert dec.feed(f) == [Frame(p)]
    assert dec.feed_payloads(f) == [p]
    assert dec.stats.frames == 2 and dec.stats.errors == 0 and dec.stats.bytes_in == 2 * len(f)


def test_decode_frame_raises_framing_error() -> None:
    good = encode_frame(b"\x01\x3e\x00")
    for bad in (b"\x05\x01", b"\x01", good[:-2], b"\x02\x01\x00\x01", b"\x01" * 2000):
        with pytest.raises(FramingError):
            decode_frame(bad)
    corrupt = bytearray(good)
    corrupt[2] ^= 0x40
    with pytest.raises(FramingError):
        decode_frame(bytes(corrupt))


# -- receiver: equivalence with the reference ------------------------------------


@settings(max_examples=250, suppress_health_check=[HealthCheck.too_slow])
@given(streams(), st.randoms(use_true_random=False))
def test_matches_reference_for_any_chunking(
    stream: tuple[bytes, list[bytes]], rng: random.Random
) -> None:
    data, _ = stream
    expected = ref_receive(data)

    whole = FrameDecoder()
    assert whole.feed(data) == expected
    assert counters(whole.stats) == stats_of(expected)
    assert whole.stats.bytes_in == len(data)

    chunked = FrameDecoder()
    assert feed_all(chunked, chunkings(data, rng)) == expected
    assert chunked.stats == whole.stats

    fast = FrameDecoder()
    got: list[bytes] = []
    for c in chunkings(data, rng):
        got += fast.feed_payloads(c)
    assert got == [e.payload for e in expected if isinstance(e, Frame)]
    assert fast.stats == whole.stats


@settings(max_examples=60, suppress_health_check=[HealthCheck.too_slow])
@given(streams(max_segments=6))
def test_one_byte_at_a_time_equals_one_chunk(stream: tuple[bytes, list[bytes]]) -> None:
    data, _ = stream
    whole = FrameDecoder()
    expected = whole.feed(data)
    single = FrameDecoder()
    events: list[Event] = []
    for i in range(len(data)):
        single.receive_data(data[i : i + 1])
        while (e := single.next_event()) is not None:
            events.append(e)
        assert single.buffered <= MAX_FRAME - 1
    assert events == expected
    assert single.stats == whole.stats


@settings(max_examples=250, suppress_health_check=[HealthCheck.too_slow])
@given(streams(), st.randoms(use_true_random=False))
def test_every_good_frame_survives_faults(
    stream: tuple[bytes, list[bytes]], rng: random.Random
) -> None:
    data, good = stream
    dec = FrameDecoder()
    frames: list[bytes] = []
    for c in chunkings(data, rng):
        frames += dec.feed_payloads(c)
    # Garbage can, rarely, form a valid frame by chance (CRC-16: 1 in 65536);
    # the good frames must still all be there, in order.
    it = iter(frames)
    assert all(any(p == q for q in it) for p in good)
    assert dec.stats.frames == len(frames)


# -- receiver: specific rules ---------------------------------------------------------


def test_empty_frames_are_ignored_and_not_counted() -> None:
    dec = FrameDecoder()
    assert dec.feed(b"\x00" * 50) == []
    assert counters(dec.stats) == stats_of([])
    assert dec.stats.bytes_in == 50 and dec.stats.errors == 0


def test_each_error_kind_then_good_frame() -> None:
    good = encode_frame(b"\x02" + bytes(21))
    p = b"\x01\x22\xf1\x80"
    bad_crc = cobs.encode(p + (ref_crc16_ccitt_false(p) ^ 1).to_bytes(2, "big")) + b"\x00"
    stream = (
        b"\x05\x01\x00"  # cobs: code runs past the end
        + b"\x02\x01\x00"  # short: one byte after COBS
        + bad_crc
        + good[:-5]
        + b"\x00"  # truncated
        + b"\x77" * 3000
        + b"\x00"  # oversize, delimited in the same chunk
        + good
    )
    events = FrameDecoder().feed(stream)
    kinds = [e.kind if isinstance(e, FrameError) else "frame" for e in events]
    assert kinds[:3] == ["cobs", "short", "crc"]
    assert kinds[-2:] == ["oversize", "frame"]
    assert events == ref_receive(stream)


def test_oversize_boundary() -> None:
    # MAX_FRAME - 1 bytes without a delimiter are still a frame (it fails COBS
    # or CRC); one more byte is an oversize run.
    at_limit = FrameDecoder()
    at_limit.receive_data(b"\x11" * (MAX_FRAME - 1))
    assert at_limit.stats.oversize == 0 and not at_limit.resyncing
    assert at_limit.buffered == MAX_FRAME - 1
    assert at_limit.feed(b"\x00") == [FrameError("cobs")]

    over = FrameDecoder()
    over.receive_data(b"\x11" * (MAX_FRAME - 1))
    assert over.feed(b"\x11") == [FrameError("oversize")]
    assert over.resyncing and over.buffered == 0


def test_oversize_counts_once_and_resynchronises() -> None:
    good = encode_frame(b"\x01\x3e\x00")
    dec = FrameDecoder()
    events: list[Event] = []
    for _ in range(1000):  # 1 MB without a delimiter, in odd chunks
        events += dec.feed(b"\xaa" * 997 + b"\xbb" * 3)
        assert dec.buffered <= MAX_FRAME - 1
    assert events == [FrameError("oversize")]
    # The flush delimiter ends the run, so the frame after it is delivered.
    assert dec.feed(b"\x00" + good) == [Frame(b"\x01\x3e\x00")]
    assert dec.stats.oversize == 1 and dec.stats.frames == 1
    assert dec.stats.bytes_in == 1_000_000 + 1 + len(good)


def test_oversize_run_swallows_until_delimiter() -> None:
    good = encode_frame(b"\x01\x3e\x00")
    dec = FrameDecoder()
    # The bytes of `good` (minus its delimiter) are part of the oversize run.
    out = dec.feed(b"\x44" * 1500 + good + good)
    assert out == [FrameError("oversize"), Frame(b"\x01\x3e\x00")]


def test_oversize_run_across_chunks_then_frame_in_same_chunk() -> None:
    good = encode_frame(b"\x01\x3e\x00")
    dec = FrameDecoder()
    assert dec.feed(b"\x44" * 1000) == []
    assert dec.feed(b"\x44" * 100 + b"\x00" + good) == [
        FrameError("oversize"),
        Frame(b"\x01\x3e\x00"),
    ]
    assert dec.stats.oversize == 1


@pytest.mark.parametrize("n", [MAX_PAYLOAD + 1, MAX_PAYLOAD + 4])
def test_decoded_payload_over_max_payload_is_oversize(n: int) -> None:
    # Up to 1028 zero bytes encode to at most 1031 COBS bytes: within MAX_FRAME
    # on the wire, but the payload breaks the 1..1024 rule, so it is dropped.
    p = bytes(n)
    body = cobs.encode(p + ref_crc16_ccitt_false(p).to_bytes(2, "big"))
    assert len(body) <= MAX_FRAME - 1
    dec = FrameDecoder()
    assert dec.feed(body + b"\x00") == [FrameError("oversize")]
    assert dec.feed_payloads(body + b"\x00") == []
    assert dec.stats.oversize == 2
    edge = bytes(MAX_PAYLOAD)
    body = cobs.encode(edge + ref_crc16_ccitt_false(edge).to_bytes(2, "big"))
    assert dec.feed_payloads(body + b"\x00") == [edge]


def test_small_max_frame() -> None:
    dec = FrameDecoder(max_frame=40)
    big, small = encode_frame(b"\x01" + b"\x55" * 60), encode_frame(b"\x01\x3e\x00")
    assert dec.feed(big + small) == [FrameError("oversize"), Frame(b"\x01\x3e\x00")]
    assert dec.feed(b"\x55" * 10_000) == [FrameError("oversize")]
    assert dec.buffered == 0
    with pytest.raises(ValueError):
        FrameDecoder(max_frame=3)


def test_receive_data_and_next_event() -> None:
    frames = [encode_frame(bytes([1, i])) for i in range(1, 6)]
    dec = FrameDecoder()
    dec.receive_data(b"".join(frames))
    got = []
    while (e := dec.next_event()) is not None:
        got.append(e)
    assert got == [Frame(bytes([1, i])) for i in range(1, 6)]
    assert dec.next_event() is None


def test_mixing_styles_keeps_order() -> None:
    dec = FrameDecoder()
    dec.receive_data(encode_frame(b"\x01\x01") + b"\x05\x00")
    assert dec.feed_payloads(encode_frame(b"\x01\x02")) == [b"\x01\x01", b"\x01\x02"]
    assert dec.next_event() is None
    assert dec.stats.frames == 2 and dec.stats.cobs == 1


def test_accepts_bytearray_and_memoryview() -> None:
    f = encode_frame(b"\x01\x3e\x00")
    dec = FrameDecoder()
    assert dec.feed(bytearray(f)) == [Frame(b"\x01\x3e\x00")]
    assert dec.feed_payloads(memoryview(f)) == [b"\x01\x3e\x00"]


def test_reset_drops_partial_frame_keeps_stats() -> None:
    f = encode_frame(b"\x01\x3e\x00")
    dec = FrameDecoder()
    dec.feed(f + f[:3])
    dec.reset()
    assert dec.buffered == 0
    assert dec.feed(f) == [Frame(b"\x01\x3e\x00")]
    assert dec.stats.frames == 2 and dec.stats.errors == 0


def test_frame_events_are_frozen() -> None:
    with pytest.raises(AttributeError):
        Frame(b"x").payload = b"y"  # type: ignore[misc]
    with pytest.raises(AttributeError):
        FrameError("crc").kind = "cobs"  # type: ignore[misc]


# -- fuzz (regular suite) ---------------------------------------------------------------


@settings(max_examples=4000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.one_of(st.binary(max_size=600), streams(max_segments=3).map(lambda s: s[0])),
    st.lists(st.integers(0, 1200), max_size=5),
    st.booleans(),
)
def test_fuzz_frame_decoder_never_raises(data: bytes, cuts: list[int], fast: bool) -> None:
    dec = FrameDecoder()
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    n_events = 0
    n_payloads = 0
    for a, b in zip(points, points[1:], strict=False):
        if fast:
            n_payloads += len(dec.feed_payloads(data[a:b]))
        else:
            n_events += len(dec.feed(data[a:b]))
        assert dec.buffered <= MAX_FRAME - 1
    s = dec.stats
    assert s.bytes_in == len(data)
    if fast:
        assert n_payloads == s.frames
    else:
        assert n_events == s.frames + s.errors
