"""The C frame receiver and writer against firmware_protocol.framing on fuzzed streams.

Streams are built from real frames, line noise, stray delimiters, truncated and
corrupted frames and runs longer than MAX_FRAME, then fed to the Python decoder
in random chunks and to the C receiver one byte at a time: the same events in
the same order (payloads byte for byte) and the same counters.
"""

from __future__ import annotations

import binascii

from cobs import cobs
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_protocol.framing import Frame, FrameDecoder, encode_frame
from firmware_protocol.messages import payload_fault
from mocks.cfirmware import CFrameReceiver, CLibrary

payloads = st.one_of(
    st.binary(min_size=1, max_size=40),
    st.binary(min_size=250, max_size=300),
    st.binary(min_size=1020, max_size=1024),
    st.builds(lambda n: b"\x00" * n, st.integers(1, 600)),
    st.builds(lambda n: b"\x01" + bytes(range(1, 256)) * n, st.integers(1, 4)),
)


def corrupt(frame: bytes, i: int, b: int) -> bytes:
    i %= len(frame)
    return frame[:i] + bytes([b]) + frame[i + 1 :]


pieces = st.one_of(
    payloads.map(encode_frame),
    st.tuples(payloads, st.integers(0, 2000), st.integers(0, 255)).map(
        lambda t: corrupt(encode_frame(t[0]), t[1], t[2])),
    st.tuples(payloads, st.integers(1, 50)).map(lambda t: encode_frame(t[0])[: -t[1]]),
    st.binary(max_size=64),
    st.just(b"\x00"),
    st.integers(1025, 3000).map(lambda n: b"\x55" * n),
    st.integers(1025, 1036).map(lambda n: b"\x11" * n + b"\x00"),
    st.integers(1028, 1036).map(lambda n: b"\xff" * n + b"\x00"),
    # bodies that decode to a payload over 1024 bytes, with a good CRC
    st.integers(1025, 1028).map(lambda n: _raw_frame(b"\x01" + b"\x00" * (n - 1))),
)


def _raw_frame(payload: bytes) -> bytes:
    crc = binascii.crc_hqx(payload, 0xFFFF)
    return cobs.encode(payload + crc.to_bytes(2, "big")) + b"\x00"


def python_events(stream: bytes, cuts: list[int]) -> tuple[list[tuple[str, bytes | None]],
                                                           dict[str, int]]:
    dec = FrameDecoder()
    out: list[tuple[str, bytes | None]] = []
    pos = 0
    for cut in sorted(c % (len(stream) + 1) for c in cuts) + [len(stream)]:
        for e in dec.feed(stream[pos:cut]):
            out.append(("frame", e.payload) if isinstance(e, Frame) else (e.kind, None))
        pos = max(pos, cut)
    s = dec.stats
    return out, {"frames": s.frames, "oversize": s.oversize, "cobs": s.cobs, "short": s.short,
                 "crc": s.crc, "bytes_in": s.bytes_in}


@settings(max_examples=200, deadline=None)
@given(parts=st.lists(pieces, max_size=12), cuts=st.lists(st.integers(0, 20000), max_size=8))
def test_receiver_equals_the_reference(host_lib: CLibrary, parts: list[bytes],
                                       cuts: list[int]) -> None:
    stream = b"".join(parts)
    want, counters = python_events(stream, cuts)
    rx = CFrameReceiver(host_lib)
    got = rx.feed(stream)
    assert got == want
    assert rx.stats == counters


@settings(max_examples=200, deadline=None)
@given(payload=payloads)
def test_writer_equals_the_reference(host_lib: CLibrary, payload: bytes) -> None:
    assert CFrameReceiver(host_lib).encode(payload) == encode_frame(payload)


@settings(max_examples=300, deadline=None)
@given(payload=st.one_of(st.binary(max_size=30),
                         st.tuples(st.sampled_from([1, 2, 3, 4, 5]), st.binary(max_size=24)).map(
                             lambda t: bytes([t[0]]) + t[1])))
@example(payload=b"\x04\x01")
@example(payload=b"\x04")
@example(payload=b"\x04\x01\x02")
def test_payload_classification_equals_the_reference(host_lib: CLibrary,
                                                     payload: bytes) -> None:
    fault = payload_fault(payload)
    kind = CFrameReceiver(host_lib).classify(payload)
    if fault is None:
        assert kind == {0x01: "uds", 0x02: "sample", 0x04: "link_nak"}[payload[0]]
    else:
        assert kind == fault
