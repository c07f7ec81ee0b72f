"""SPEC §10.1 wire vectors: the exact bytes, both directions, and the document.

The hex strings are written out here rather than recomputed, so a change to
the encoder that alters the wire fails loudly instead of regenerating its own
expectations. Every string must also appear verbatim (whitespace aside) in the
vector document, so the tests and the text a firmware author reads cannot drift.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from firmware_protocol.crc import crc16_ccitt_false, crc32_iso_hdlc
from firmware_protocol.framing import (
    DecoderStats,
    Frame,
    FrameDecoder,
    FrameError,
    decode_frame,
    encode_frame,
)
from firmware_protocol.messages import (
    CanSampleAssembler,
    RawSample,
    decode_payload,
    encode_can_sample,
    encode_sample,
    sample_payload,
    uds_payload,
)

PKG = Path(__file__).resolve().parents[2] / "firmware_protocol"
SPEC = PKG / "SPEC.md"

V1_PAYLOAD = "01 3E 00"
V1_FRAME = "03 01 3E 03 DD 36 00"
V2_PAYLOAD = "01 22 F1 80"
V2_FRAME = "07 01 22 F1 80 AB AA 00"

V3_SAMPLE_OBJ = RawSample(
    seq=0x1234,
    t_us=123456789,
    temp=2537,
    gyro=(131, -262, 0),
    accel=(0, -16384, 16384),
    status=0x11,
)
V3_SAMPLE = "34 12 15 CD 5B 07 E9 09 83 00 FA FE 00 00 00 00 00 C0 00 40 11"
V3_PAYLOAD = "02 34 12 15 CD 5B 07 E9 09 83 00 FA FE 00 00 00 00 00 C0 00 40 11"
V3_FRAME = "0B 02 34 12 15 CD 5B 07 E9 09 83 03 FA FE 01 01 01 01 02 C0 05 40 11 5D F1 00"

V4_NODE = 5
V4_CAN = [
    (0x105, "34 11 E9 09 15 CD 5B 07"),
    (0x145, "34 00 83 00 FA FE 00 00"),
    (0x185, "34 00 00 00 00 C0 00 40"),
]

V5_PAYLOAD = bytes([1]) + bytes((i % 255) + 1 for i in range(299))
V5_FRAME = (
    "FF 01 01 02 03 04 05 06 07 08 09 0A 0B 0C 0D 0E 0F 10 11 12 13 14 15 16 17 18 19 1A 1B 1C 1D 1E"
    "1F 20 21 22 23 24 25 26 27 28 29 2A 2B 2C 2D 2E 2F 30 31 32 33 34 35 36 37 38 39 3A 3B 3C 3D 3E"
    "3F 40 41 42 43 44 45 46 47 48 49 4A 4B 4C 4D 4E 4F 50 51 52 53 54 55 56 57 58 59 5A 5B 5C 5D 5E"
    "5F 60 61 62 63 64 65 66 67 68 69 6A 6B 6C 6D 6E 6F 70 71 72 73 74 75 76 77 78 79 7A 7B 7C 7D 7E"
    "7F 80 81 82 83 84 85 86 87 88 89 8A 8B 8C 8D 8E 8F 90 91 92 93 94 95 96 97 98 99 9A 9B 9C 9D 9E"
    "9F A0 A1 A2 A3 A4 A5 A6 A7 A8 A9 AA AB AC AD AE AF B0 B1 B2 B3 B4 B5 B6 B7 B8 B9 BA BB BC BD BE"
    "BF C0 C1 C2 C3 C4 C5 C6 C7 C8 C9 CA CB CC CD CE CF D0 D1 D2 D3 D4 D5 D6 D7 D8 D9 DA DB DC DD DE"
    "DF E0 E1 E2 E3 E4 E5 E6 E7 E8 E9 EA EB EC ED EE EF F0 F1 F2 F3 F4 F5 F6 F7 F8 F9 FA FB FC FD 31"
    "FE FF 01 02 03 04 05 06 07 08 09 0A 0B 0C 0D 0E 0F 10 11 12 13 14 15 16 17 18 19 1A 1B 1C 1D 1E"
    "1F 20 21 22 23 24 25 26 27 28 29 2A 2B 2C E7 50 00"
)

V6_STREAM = "00 05 01 00 03 01 3E 03 DD 37 00 02 01 00 03 01 3E 03 DD 36 00"

ALL_HEX = [
    V1_PAYLOAD,
    V1_FRAME,
    V2_PAYLOAD,
    V2_FRAME,
    V3_SAMPLE,
    V3_PAYLOAD,
    V3_FRAME,
    *(d for _, d in V4_CAN),
    V5_FRAME,
    V6_STREAM,
]


def hx(s: str) -> bytes:
    return bytes.fromhex(s)


def squash(text: str) -> str:
    return re.sub(r"\s+", "", text).upper()


def test_crc_check_values() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc32_iso_hdlc(b"123456789") == 0xCBF43926
    assert crc16_ccitt_false(hx(V1_PAYLOAD)) == 0xDD36
    assert crc16_ccitt_false(hx(V3_PAYLOAD)) == 0x5DF1
    assert crc16_ccitt_false(V5_PAYLOAD) == 0xE750


@pytest.mark.parametrize(
    ("payload", "frame"), [(V1_PAYLOAD, V1_FRAME), (V2_PAYLOAD, V2_FRAME), (V3_PAYLOAD, V3_FRAME)]
)
def test_uart_frames(payload: str, frame: str) -> None:
    assert encode_frame(hx(payload)) == hx(frame)
    assert decode_frame(hx(frame)) == hx(payload)
    assert FrameDecoder().feed(hx(frame)) == [Frame(hx(payload))]


def test_uds_vectors() -> None:
    assert uds_payload(b"\x3e\x00") == hx(V1_PAYLOAD)
    assert uds_payload(b"\x22\xf1\x80") == hx(V2_PAYLOAD)


def test_sample_vector() -> None:
    assert encode_sample(V3_SAMPLE_OBJ) == hx(V3_SAMPLE)
    assert sample_payload(V3_SAMPLE_OBJ) == hx(V3_PAYLOAD)
    assert len(hx(V3_FRAME)) == 26
    assert decode_payload(decode_frame(hx(V3_FRAME))) == V3_SAMPLE_OBJ


def test_can_vector() -> None:
    frames = encode_can_sample(V3_SAMPLE_OBJ, V4_NODE)
    assert frames == [(i, hx(d)) for i, d in V4_CAN]
    asm = CanSampleAssembler(V4_NODE)
    got = [asm.feed(i, hx(d)) for i, d in V4_CAN]
    assert got[:2] == [None, None]
    # Only the low byte of seq travels on CAN; the rest must match exactly.
    assert got[2] == RawSample(0x34, 123456789, 2537, (131, -262, 0), (0, -16384, 16384), 0x11)


def test_long_frame_vector() -> None:
    f = hx(V5_FRAME)
    assert len(f) == 305 and f[0] == 0xFF and f[255] == 0x31
    assert encode_frame(V5_PAYLOAD) == f
    assert decode_frame(f) == V5_PAYLOAD


def test_receiver_vector() -> None:
    dec = FrameDecoder()
    assert dec.feed(hx(V6_STREAM)) == [
        FrameError("cobs"),
        FrameError("crc"),
        FrameError("short"),
        Frame(hx(V1_PAYLOAD)),
    ]
    assert dec.stats == DecoderStats(frames=1, cobs=1, crc=1, short=1, oversize=0, bytes_in=21)
    over = FrameDecoder()
    assert over.feed(b"\x11" * 1032 + b"\x00" + hx(V1_FRAME)) == [
        FrameError("oversize"),
        Frame(hx(V1_PAYLOAD)),
    ]


def test_spec_carries_these_bytes() -> None:
    text = SPEC.read_text(encoding="utf-8")
    assert "Wire vectors" in text
    doc = squash(text)
    assert [h for h in ALL_HEX if squash(h) not in doc] == []
