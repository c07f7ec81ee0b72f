"""NVM record (layout 1) and A/B slot selection, SPEC §7.

Bytes in, values out: nothing here touches flash. A slot is the raw bytes of
one record as stored; :func:`check_slot` and :func:`select_boot_slot` are
what the board runs at boot, :func:`next_sequence` is what the host needs to
stage the next record.

Validation order (SPEC §5.4, first failure wins)::

    data length           -> NvmFormatError   reason "length"
    all 0xFF              -> NvmFormatError   reason "erased"
    magic                 -> NvmFormatError   reason "magic"
    layout version        -> NvmFormatError   reason "layout"
    record_length field   -> NvmFormatError   reason "length"
    CRC-32                -> NvmCrcError      reason "crc"
    uid (when given)      -> NvmBindingError  reason "uid"
    station_id not ASCII  -> NvmFormatError   reason "station_id"
    values                -> NvmError         reason "values"

"values": every header f32 and every state f64 is finite, except ``t_last``
(index 34) which may also be NaN ("no point accepted"); ``t_min <= t_max``.

:func:`encode_record` only emits records that pass these checks for their own
uid; it raises :class:`MessageError` otherwise. Header fields are f32 on the
wire, so they are rounded on encoding: ``decode_record(encode_record(r))``
equals ``r`` when the header floats are float32-representable (and,
as floats go, when ``t_last`` is not NaN; compare encodings then).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import ClassVar, Final

from firmware_protocol._fields import ascii_pack, check_uint, to_f32
from firmware_protocol.crc import crc32_iso_hdlc
from firmware_protocol.errors import (
    MessageError,
    NvmBindingError,
    NvmCrcError,
    NvmError,
    NvmFormatError,
)

__all__ = [
    "ACCEL_OFFSET",
    "BODY_SIZE",
    "CRC_OFFSET",
    "ERASED",
    "GYRO_OFFSET",
    "LAYOUT_VERSION",
    "MAGIC",
    "RECORD_SIZE",
    "STATE_LEN",
    "STATION_ID_LEN",
    "T_LAST_INDEX",
    "UID_LEN",
    "NvmRecord",
    "SlotCheck",
    "check_slot",
    "decode_record",
    "encode_record",
    "next_sequence",
    "record_crc",
    "seal",
    "select_boot_slot",
    "seq_newer",
]

MAGIC: Final = b"IMUC"
LAYOUT_VERSION: Final = 1
STATE_LEN: Final = 35
UID_LEN: Final = 12
STATION_ID_LEN: Final = 16
T_LAST_INDEX: Final = 34

# magic, layout, record_length, sequence, uid, model, flags, reserved,
# 8 x f32 (breakpoint, t_ref, min_dt, n_cap, decay, t_min, t_max, min_spread),
# cal_time, station_id
_HEADER: Final = struct.Struct("<4sHHI12sBBH8fQ16s")
_STATE: Final = struct.Struct(f"<{STATE_LEN}d")
_CRC: Final = struct.Struct("<I")

GYRO_OFFSET: Final = _HEADER.size  # 84
ACCEL_OFFSET: Final = GYRO_OFFSET + _STATE.size  # 364
BODY_SIZE: Final = ACCEL_OFFSET + _STATE.size  # bytes covered by the CRC
CRC_OFFSET: Final = BODY_SIZE
RECORD_SIZE: Final = BODY_SIZE + _CRC.size

ERASED: Final = b"\xff" * RECORD_SIZE
"""An erased flash slot."""

_U32: Final = 1 << 32
_HALF: Final = 1 << 31


@dataclass(frozen=True)
class NvmRecord:
    """One calibration record, field for field as SPEC §7.1 (minus the framing
    fields magic / layout_version / record_length / crc32)."""

    sequence: int
    uid: bytes
    model: int
    flags: int
    breakpoint: float
    t_ref: float
    min_dt: float
    n_cap: float
    decay: float
    t_min: float
    t_max: float
    min_spread: float
    cal_time: int
    station_id: str
    gyro_state: tuple[float, ...]
    accel_state: tuple[float, ...]

    FLAG_CENTRED: ClassVar[int] = 1

    @property
    def centred(self) -> bool:
        return bool(self.flags & self.FLAG_CENTRED)

    def header_floats(self) -> tuple[float, ...]:
        """The eight f32 fields in wire order."""
        return (
            self.breakpoint,
            self.t_ref,
            self.min_dt,
            self.n_cap,
            self.decay,
            self.t_min,
            self.t_max,
            self.min_spread,
        )


@dataclass(frozen=True)
class SlotCheck:
    """Outcome of :func:`check_slot`; ``sequence`` is set only when valid."""

    valid: bool
    sequence: int | None
    reason: str | None


class _Invalid(Exception):
    """Internal: carries the error to raise and the short reason for SlotCheck."""

    def __init__(self, reason: str, error: NvmError) -> None:
        super().__init__(reason)
        self.reason = reason
        self.error = error


def record_crc(data: bytes) -> int:
    """CRC-32/ISO-HDLC over the first ``BODY_SIZE`` bytes (what VERIFY reports)."""
    return crc32_iso_hdlc(bytes(data[:BODY_SIZE]))


def seal(body: bytes) -> bytes:
    """Return ``body[:BODY_SIZE]`` followed by its CRC-32 (for building test and
    fault-injection records by hand). ``body`` may be a full record."""
    if len(body) not in (BODY_SIZE, RECORD_SIZE):
        raise MessageError(f"seal needs {BODY_SIZE} or {RECORD_SIZE} bytes, got {len(body)}")
    head = bytes(body[:BODY_SIZE])
    return head + _CRC.pack(record_crc(head))


def _values_problem(
    header_floats: tuple[float, ...],
    gyro: tuple[float, ...],
    accel: tuple[float, ...],
) -> str | None:
    """SPEC §7.3 / §5.4 value checks; None when fine."""
    names = ("breakpoint", "t_ref", "min_dt", "n_cap", "decay", "t_min", "t_max", "min_spread")
    for name, v in zip(names, header_floats, strict=True):
        if not math.isfinite(v):
            return f"{name} is not finite ({v!r})"
    for sensor, state in (("gyro", gyro), ("accel", accel)):
        for i, v in enumerate(state):
            if i == T_LAST_INDEX:
                if not (math.isfinite(v) or math.isnan(v)):
                    return f"{sensor} t_last is infinite"
            elif not math.isfinite(v):
                return f"{sensor} state[{i}] is not finite ({v!r})"
    t_min, t_max = header_floats[5], header_floats[6]
    if t_min > t_max:
        return f"t_min {t_min} > t_max {t_max}"
    return None


def encode_record(rec: NvmRecord) -> bytes:
    """Serialise ``rec`` to ``RECORD_SIZE`` bytes, CRC-32 last.

    Raises :class:`MessageError` for a value that cannot be stored or that would
    make the record invalid (SPEC §7.3).
    """
    check_uint("sequence", rec.sequence, 32)
    if not isinstance(rec.uid, bytes | bytearray) or len(rec.uid) != UID_LEN:
        raise MessageError(f"uid must be {UID_LEN} bytes")
    check_uint("model", rec.model, 8)
    check_uint("flags", rec.flags, 8)
    check_uint("cal_time", rec.cal_time, 64)
    names = ("breakpoint", "t_ref", "min_dt", "n_cap", "decay", "t_min", "t_max", "min_spread")
    floats = tuple(to_f32(n, v) for n, v in zip(names, rec.header_floats(), strict=True))
    station = ascii_pack("station_id", rec.station_id, STATION_ID_LEN)
    states: list[tuple[float, ...]] = []
    for sensor, state in (("gyro_state", rec.gyro_state), ("accel_state", rec.accel_state)):
        if len(state) != STATE_LEN:
            raise MessageError(f"{sensor} has {len(state)} terms, expected {STATE_LEN}")
        try:
            states.append(tuple(float(v) for v in state))
        except (TypeError, ValueError) as exc:
            raise MessageError(f"{sensor} holds a non-number") from exc
    problem = _values_problem(floats, states[0], states[1])
    if problem is not None:
        raise MessageError(problem)
    header = _HEADER.pack(
        MAGIC,
        LAYOUT_VERSION,
        RECORD_SIZE,
        rec.sequence,
        bytes(rec.uid),
        rec.model,
        rec.flags,
        0,
        *floats,
        rec.cal_time,
        station,
    )
    return seal(header + _STATE.pack(*states[0]) + _STATE.pack(*states[1]))


def _parse(data: bytes, expected_uid: bytes | None) -> NvmRecord:
    if len(data) != RECORD_SIZE:
        raise _Invalid(
            "length", NvmFormatError(f"record is {len(data)} bytes, expected {RECORD_SIZE}")
        )
    data = bytes(data)
    if data == ERASED:
        raise _Invalid("erased", NvmFormatError("slot is erased"))
    fields = _HEADER.unpack_from(data, 0)
    magic, layout, length, sequence, uid, model, flags, _reserved = fields[:8]
    floats: tuple[float, ...] = tuple(fields[8:16])
    cal_time, station_raw = fields[16], fields[17]
    if magic != MAGIC:
        raise _Invalid("magic", NvmFormatError(f"bad magic {magic.hex()}"))
    if layout != LAYOUT_VERSION:
        raise _Invalid("layout", NvmFormatError(f"unknown layout version {layout}"))
    if length != RECORD_SIZE:
        raise _Invalid("length", NvmFormatError(f"record_length field is {length}"))
    (stored_crc,) = _CRC.unpack_from(data, CRC_OFFSET)
    actual_crc = record_crc(data)
    if stored_crc != actual_crc:
        raise _Invalid(
            "crc", NvmCrcError(f"CRC-32 stored {stored_crc:08x}, computed {actual_crc:08x}")
        )
    if expected_uid is not None and uid != bytes(expected_uid):
        raise _Invalid(
            "uid",
            NvmBindingError(f"record bound to uid {uid.hex()}, not {bytes(expected_uid).hex()}"),
        )
    text = station_raw.rstrip(b"\x00")
    if b"\x00" in text or any(b >= 0x80 for b in text):
        raise _Invalid("station_id", NvmFormatError(f"station_id {station_raw!r} is not ASCII"))
    gyro: tuple[float, ...] = _STATE.unpack_from(data, GYRO_OFFSET)
    accel: tuple[float, ...] = _STATE.unpack_from(data, ACCEL_OFFSET)
    problem = _values_problem(floats, gyro, accel)
    if problem is not None:
        raise _Invalid("values", NvmError(problem))
    return NvmRecord(
        sequence=sequence,
        uid=uid,
        model=model,
        flags=flags,
        breakpoint=floats[0],
        t_ref=floats[1],
        min_dt=floats[2],
        n_cap=floats[3],
        decay=floats[4],
        t_min=floats[5],
        t_max=floats[6],
        min_spread=floats[7],
        cal_time=cal_time,
        station_id=text.decode("ascii"),
        gyro_state=gyro,
        accel_state=accel,
    )


def decode_record(data: bytes, expected_uid: bytes | None = None) -> NvmRecord:
    """Parse and validate one record (SPEC §7.3); ``expected_uid`` None skips the
    binding check. Raises an :class:`NvmError` subclass (see module docstring)."""
    try:
        return _parse(data, expected_uid)
    except _Invalid as bad:
        raise bad.error from None


def check_slot(data: bytes, uid: bytes) -> SlotCheck:
    """Is this slot valid for the board ``uid``? Never raises."""
    try:
        rec = _parse(data, uid)
    except _Invalid as bad:
        return SlotCheck(valid=False, sequence=None, reason=bad.reason)
    except Exception as exc:  # defensive: "never raises" is part of the contract
        return SlotCheck(valid=False, sequence=None, reason=f"error: {type(exc).__name__}")
    return SlotCheck(valid=True, sequence=rec.sequence, reason=None)


def seq_newer(a: int, b: int) -> bool:
    """RFC 1982 serial-number arithmetic, 32 bits: ``a`` is newer than ``b`` when
    ``(a - b) mod 2**32`` is in 1 … 2**31 - 1. (A distance of exactly 2**31 is
    undefined in RFC 1982: neither is newer.)"""
    check_uint("a", a, 32)
    check_uint("b", b, 32)
    return 0 < (a - b) % _U32 < _HALF


def _select(a: SlotCheck, b: SlotCheck) -> int | None:
    if a.valid and b.valid:
        assert a.sequence is not None and b.sequence is not None
        return 1 if seq_newer(b.sequence, a.sequence) else 0
    if a.valid:
        return 0
    if b.valid:
        return 1
    return None


def select_boot_slot(slot_a: bytes, slot_b: bytes, uid: bytes) -> int | None:
    """SPEC §7.4: 0 (A) or 1 (B), the valid slot with the newer sequence; A when
    the sequences are equal (or 2**31 apart); None when neither is valid."""
    return _select(check_slot(slot_a, uid), check_slot(slot_b, uid))


def next_sequence(slot_a: bytes, slot_b: bytes, uid: bytes) -> int:
    """The sequence the next staged record must carry: the boot slot's sequence
    + 1 mod 2**32, or 1 when no slot is valid (SPEC §5.4 accepts any value then)."""
    checks = (check_slot(slot_a, uid), check_slot(slot_b, uid))
    chosen = _select(*checks)
    if chosen is None:
        return 1
    seq = checks[chosen].sequence
    assert seq is not None
    return (seq + 1) % _U32
