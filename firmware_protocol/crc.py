"""The two CRCs of the protocol, named by their catalogue names.

Both are thin wrappers over C implementations in the standard library so that
the host never carries a hand-written table that could drift from the board's.
The catalogue parameters are spelled out because "CRC-16" alone names a dozen
incompatible algorithms; a firmware author matches these, not a function name.
"""

from __future__ import annotations

import binascii
import zlib

__all__ = ["CRC16_CHECK", "CRC32_CHECK", "crc16_ccitt_false", "crc32_iso_hdlc"]

#: Check values over the ASCII bytes ``123456789`` (the catalogue's convention).
CRC16_CHECK = 0x29B1
CRC32_CHECK = 0xCBF43926


def crc16_ccitt_false(data: bytes, init: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0.

    ``init`` is exposed so a CRC can be continued over data that arrives in
    pieces: ``crc16_ccitt_false(b, crc16_ccitt_false(a)) == crc16_ccitt_false(a + b)``.
    Because there is no reflection and no final XOR, the CRC of a message
    followed by its own CRC (big-endian) is 0; the frame decoder relies on that
    to check a frame without slicing the trailer off first.
    """
    return binascii.crc_hqx(data, init)


def crc32_iso_hdlc(data: bytes) -> int:
    """CRC-32/ISO-HDLC (the zlib/Ethernet CRC), check 0xCBF43926.

    Masked so the result is the unsigned 32-bit value on every platform.
    """
    return zlib.crc32(data) & 0xFFFFFFFF
