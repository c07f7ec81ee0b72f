"""Field checks shared by the record and message codecs.

One place decides what "fits a u16", "is a float32" and "is a NUL-padded ASCII
field" mean, so the NVM record and the DID records can never disagree on it.
"""

from __future__ import annotations

import math
import struct

from .errors import MessageError


def check_uint(name: str, value: int, bits: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise MessageError(f"{name} must be an int, got {type(value).__name__}")
    if not 0 <= value < (1 << bits):
        raise MessageError(f"{name}={value} does not fit u{bits}")
    return value


def to_f32(name: str, value: float, finite: bool = False) -> float:
    """The value as the float32 the wire carries; with `finite`, NaN and inf are refused."""
    if finite and not math.isfinite(value):
        raise MessageError(f"{name}={value!r} is not finite")
    try:
        (rounded,) = struct.unpack("<f", struct.pack("<f", value))
    except (OverflowError, struct.error, TypeError) as exc:
        raise MessageError(f"{name}={value!r} is not a float32") from exc
    return float(rounded)


def ascii_pack(name: str, value: str, size: int) -> bytes:
    if not isinstance(value, str):
        raise MessageError(f"{name} must be a str")
    try:
        raw = value.encode("ascii")
    except UnicodeEncodeError as exc:
        raise MessageError(f"{name} {value!r} is not ASCII") from exc
    if len(raw) > size:
        raise MessageError(f"{name} {value!r} is longer than {size} bytes")
    if b"\x00" in raw:
        raise MessageError(f"{name} must not contain NUL")
    return raw.ljust(size, b"\x00")
