"""The CRCs against their catalogue check values and a bit-by-bit reference."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.crc import CRC16_CHECK, CRC32_CHECK, crc16_ccitt_false, crc32_iso_hdlc


def ref_crc16_ccitt_false(data: bytes) -> int:
    """Straight from the catalogue definition, so the wrapper is not checked against itself."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def ref_crc32_iso_hdlc(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xEDB88320 if crc & 1 else crc >> 1
    return crc ^ 0xFFFFFFFF


def test_check_values() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1 == CRC16_CHECK
    assert crc32_iso_hdlc(b"123456789") == 0xCBF43926 == CRC32_CHECK


def test_empty_input_is_init() -> None:
    assert crc16_ccitt_false(b"") == 0xFFFF
    assert crc32_iso_hdlc(b"") == 0


@settings(max_examples=300)
@given(st.binary(max_size=300))
def test_matches_bitwise_reference(data: bytes) -> None:
    assert crc16_ccitt_false(data) == ref_crc16_ccitt_false(data)
    assert crc32_iso_hdlc(data) == ref_crc32_iso_hdlc(data)


@settings(max_examples=300)
@given(st.binary(max_size=200), st.binary(max_size=200))
def test_crc16_continues_over_pieces(a: bytes, b: bytes) -> None:
    assert crc16_ccitt_false(b, crc16_ccitt_false(a)) == crc16_ccitt_false(a + b)


@settings(max_examples=300)
@given(st.binary(max_size=300))
def test_crc16_residue_is_zero(data: bytes) -> None:
    # The frame decoder checks payload||CRC_BE in one call because of this.
    crc = crc16_ccitt_false(data)
    assert crc16_ccitt_false(data + crc.to_bytes(2, "big")) == 0


def test_crc32_is_unsigned() -> None:
    assert crc32_iso_hdlc(b"\xff" * 4) == 0xFFFFFFFF
    assert all(0 <= crc32_iso_hdlc(bytes([i])) <= 0xFFFFFFFF for i in range(256))
