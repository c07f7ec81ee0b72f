"""UDS service constants and payload codecs shared by board and station (SPEC §5, §6).

Only the *data* of the services lives here: identifiers, timing constants, the
fixed-layout records carried by ReadDataByIdentifier and RoutineControl, the
security-access key function and negative responses. The session / security
state machine is the board's (mocks) and the client is udsoncan (station).

Byte order: identifiers (SID, DID, routine id) are big-endian as in UDS; every
value inside a record is little-endian (SPEC preamble).
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar, Final

from firmware_protocol._fields import ascii_pack, check_uint, to_f32
from firmware_protocol.errors import MessageError
from firmware_protocol.nvm import LAYOUT_VERSION, RECORD_SIZE, UID_LEN

__all__ = [
    "DID",
    "DID_LENGTHS",
    "FIELD_STATE_LEN",
    "KEY_LEN",
    "KEY_LABEL",
    "LOCKOUT_S",
    "MAX_KEY_ATTEMPTS",
    "MIN_SECRET_LEN",
    "NRC",
    "P2_MS",
    "P2_STAR_MS",
    "POSITIVE_RESPONSE_OFFSET",
    "PROTOCOL_V1_0",
    "PROTOCOL_V1_1",
    "PROTOCOL_VERSION",
    "S3_MS",
    "SEED_LEN",
    "SESSION_TIMING",
    "SID",
    "STREAM_RATE_DEFAULT",
    "STREAM_RATE_MAX",
    "STREAM_RATE_MIN",
    "SUPPRESS_POSITIVE_RESPONSE",
    "CommitResult",
    "Identity",
    "NvmStatus",
    "ResetType",
    "Routine",
    "RoutineControlType",
    "SecurityAccessType",
    "Session",
    "StageResult",
    "StreamResult",
    "VerifyResult",
    "compute_key",
    "decode_serial",
    "decode_stream_rate",
    "encode_serial",
    "encode_stream_rate",
    "negative_response",
    "parse_negative",
    "verify_key",
]


class SID(IntEnum):
    """Service identifiers (request SIDs; positive response = SID + 0x40)."""

    DIAGNOSTIC_SESSION_CONTROL = 0x10
    ECU_RESET = 0x11
    READ_DID = 0x22
    READ_MEMORY_BY_ADDRESS = 0x23  # v1.1, SPEC §5.10
    SECURITY_ACCESS = 0x27
    WRITE_DID = 0x2E
    ROUTINE_CONTROL = 0x31
    WRITE_MEMORY_BY_ADDRESS = 0x3D  # v1.1, SPEC §5.10
    TESTER_PRESENT = 0x3E
    NEGATIVE_RESPONSE = 0x7F


class NRC(IntEnum):
    """Negative response codes used by the board, SPEC §5.8."""

    GENERAL_REJECT = 0x10
    SERVICE_NOT_SUPPORTED = 0x11
    SUB_FUNCTION_NOT_SUPPORTED = 0x12
    INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT = 0x13
    CONDITIONS_NOT_CORRECT = 0x22
    REQUEST_SEQUENCE_ERROR = 0x24
    REQUEST_OUT_OF_RANGE = 0x31
    SECURITY_ACCESS_DENIED = 0x33
    INVALID_KEY = 0x35
    EXCEEDED_NUMBER_OF_ATTEMPTS = 0x36
    REQUIRED_TIME_DELAY_NOT_EXPIRED = 0x37
    GENERAL_PROGRAMMING_FAILURE = 0x72
    REQUEST_CORRECTLY_RECEIVED_RESPONSE_PENDING = 0x78
    SUB_FUNCTION_NOT_SUPPORTED_IN_ACTIVE_SESSION = 0x7E
    SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION = 0x7F
    RESPONSE_PENDING = 0x78  # alias, the short name everybody uses


class Session(IntEnum):
    DEFAULT = 0x01
    EXTENDED = 0x03


class SecurityAccessType(IntEnum):
    REQUEST_SEED = 0x01
    SEND_KEY = 0x02


class ResetType(IntEnum):
    HARD_RESET = 0x01


class DID(IntEnum):
    IDENTITY = 0xF180
    ACTIVE_SESSION = 0xF186  # v1.1: ISO 14229-1 activeDiagnosticSessionDataIdentifier
    SERIAL = 0xF18C
    NVM_STATUS = 0xF1A0
    NVM_SLOT_A = 0xF1A1
    NVM_SLOT_B = 0xF1A2
    NVM_ACTIVE = 0xF1A3
    FIELD_STATE = 0xF1A4  # v1.1, SPEC §8.7
    NVM_STAGE = 0xF1B0
    STREAM_RATE = 0xF1C0


class Routine(IntEnum):
    STREAM = 0x0200
    COMMIT = 0x0201
    VERIFY = 0x0202
    STAGE = 0x0203  # v1.1: stage the staging buffer, SPEC §5.10
    CHECK_MEMORY = 0x0204  # v1.1: CRC-32 per segment of a memory range, SPEC §5.10


class RoutineControlType(IntEnum):
    START = 0x01
    STOP = 0x02
    RESULTS = 0x03


PROTOCOL_V1_0: Final = 0x0100
PROTOCOL_V1_1: Final = 0x0101
PROTOCOL_VERSION: Final = PROTOCOL_V1_1
"""What this implementation speaks; a host uses the v1.1 services only with a board
whose identity says 1.1 or a later minor of major 1 (:meth:`Identity.speaks_v1_1`)."""
P2_MS: Final = 50
P2_STAR_MS: Final = 5000
S3_MS: Final = 5000
MAX_KEY_ATTEMPTS: Final = 3
LOCKOUT_S: Final = 10.0
SEED_LEN: Final = 16
KEY_LEN: Final = 16
MIN_SECRET_LEN: Final = 16
KEY_LABEL: Final = b"IMUCAL-SA1"
POSITIVE_RESPONSE_OFFSET: Final = 0x40
SUPPRESS_POSITIVE_RESPONSE: Final = 0x80
STREAM_RATE_MIN: Final = 1
STREAM_RATE_MAX: Final = 1000
STREAM_RATE_DEFAULT: Final = 100
SERIAL_LEN: Final = 16
MODEL_LEN: Final = 16

SESSION_TIMING: Final = struct.pack(">HH", P2_MS, P2_STAR_MS // 10)
"""The 4 bytes after ``50 <sub>``: P2 in ms, P2* in 10 ms units (``00 32 01 F4``)."""

IDENTITY_LEN: Final = 72
NVM_STATUS_LEN: Final = 16
FIELD_STATE_LEN: Final = 588

DID_LENGTHS: Final[dict[DID, int]] = {
    DID.ACTIVE_SESSION: 1,
    DID.IDENTITY: IDENTITY_LEN,
    DID.SERIAL: SERIAL_LEN,
    DID.NVM_STATUS: NVM_STATUS_LEN,
    DID.NVM_SLOT_A: RECORD_SIZE,
    DID.NVM_SLOT_B: RECORD_SIZE,
    DID.NVM_ACTIVE: RECORD_SIZE,
    DID.FIELD_STATE: FIELD_STATE_LEN,
    DID.NVM_STAGE: RECORD_SIZE,
    DID.STREAM_RATE: 2,
}


# -- small field helpers -------------------------------------------------------


def _flag(name: str, raw: int) -> bool:
    if raw not in (0, 1):
        raise MessageError(f"{name} must be 0 or 1, got {raw}")
    return raw == 1


def _slot(name: str, value: int) -> int:
    if isinstance(value, bool) or value not in (0, 1):
        raise MessageError(f"{name} must be 0 (A) or 1 (B), got {value!r}")
    return value


def _ascii_unpack(name: str, raw: bytes) -> str:
    text = raw.rstrip(b"\x00")
    if b"\x00" in text or any(b >= 0x80 for b in text):
        raise MessageError(f"{name} {raw!r} is not NUL-padded ASCII")
    return text.decode("ascii")


def _length(name: str, data: bytes, size: int) -> bytes:
    if len(data) != size:
        raise MessageError(f"{name} is {size} bytes, got {len(data)}")
    return bytes(data)


# -- DID records ---------------------------------------------------------------

_IDENTITY = struct.Struct("<12s16sH3BxHHHfffHH16s")
assert _IDENTITY.size == IDENTITY_LEN


@dataclass(frozen=True)
class Identity:
    """DID 0xF180, SPEC §5.3 (72 bytes)."""

    uid: bytes
    serial: str
    hw_version: int
    fw_version: tuple[int, int, int]
    protocol_version: int
    nvm_layout_version: int
    node_id: int
    gyro_lsb: float
    accel_lsb: float
    temp_lsb: float
    max_rate: int
    product_id: int
    model: str

    def encode(self) -> bytes:
        if not isinstance(self.uid, bytes | bytearray) or len(self.uid) != UID_LEN:
            raise MessageError(f"uid must be {UID_LEN} bytes")
        if len(self.fw_version) != 3:
            raise MessageError("fw_version must be (major, minor, patch)")
        return _IDENTITY.pack(
            bytes(self.uid),
            ascii_pack("serial", self.serial, SERIAL_LEN),
            check_uint("hw_version", self.hw_version, 16),
            *(check_uint("fw_version", v, 8) for v in self.fw_version),
            check_uint("protocol_version", self.protocol_version, 16),
            check_uint("nvm_layout_version", self.nvm_layout_version, 16),
            check_uint("node_id", self.node_id, 16),
            to_f32("gyro_lsb", self.gyro_lsb, finite=True),
            to_f32("accel_lsb", self.accel_lsb, finite=True),
            to_f32("temp_lsb", self.temp_lsb, finite=True),
            check_uint("max_rate", self.max_rate, 16),
            check_uint("product_id", self.product_id, 16),
            ascii_pack("model", self.model, MODEL_LEN),
        )

    @classmethod
    def decode(cls, data: bytes) -> Identity:
        f = _IDENTITY.unpack(_length("identity", data, IDENTITY_LEN))
        return cls(
            uid=f[0],
            serial=_ascii_unpack("serial", f[1]),
            hw_version=f[2],
            fw_version=(f[3], f[4], f[5]),
            protocol_version=f[6],
            nvm_layout_version=f[7],
            node_id=f[8],
            gyro_lsb=f[9],
            accel_lsb=f[10],
            temp_lsb=f[11],
            max_rate=f[12],
            product_id=f[13],
            model=_ascii_unpack("model", f[14]),
        )

    @property
    def protocol_major(self) -> int:
        return self.protocol_version >> 8

    def speaks_v1_1(self) -> bool:
        """SPEC §9: the v1.1 services (segmented NVM transfers, STAGE, CHECK_MEMORY,
        FIELD_STATE) exist on a board of major 1 whose minor is 1 or later."""
        return self.protocol_major == PROTOCOL_V1_1 >> 8 and self.protocol_version >= PROTOCOL_V1_1

    def host_can_write(self) -> bool:
        """SPEC §9: the host refuses a board whose protocol major or NVM layout is
        newer than this implementation."""
        return (
            self.protocol_major <= PROTOCOL_VERSION >> 8
            and self.nvm_layout_version <= LAYOUT_VERSION
        )


def encode_serial(serial: str) -> bytes:
    """DID 0xF18C: 16 bytes ASCII, NUL padded."""
    return ascii_pack("serial", serial, SERIAL_LEN)


def decode_serial(data: bytes) -> str:
    return _ascii_unpack("serial", _length("serial", data, SERIAL_LEN))


def encode_stream_rate(rate: int) -> bytes:
    """DID 0xF1C0 and the optional rate of a stream start: u16 Hz, 1 … 1000."""
    check_uint("rate", rate, 16)
    if not STREAM_RATE_MIN <= rate <= STREAM_RATE_MAX:
        raise MessageError(f"rate {rate} Hz outside {STREAM_RATE_MIN} … {STREAM_RATE_MAX}")
    return struct.pack("<H", rate)


def decode_stream_rate(data: bytes) -> int:
    """Inverse of :func:`encode_stream_rate`; an out-of-range rate is a MessageError
    (the board answers it with NRC 0x31)."""
    (rate,) = struct.unpack("<H", _length("stream rate", data, 2))
    if not STREAM_RATE_MIN <= rate <= STREAM_RATE_MAX:
        raise MessageError(f"rate {rate} Hz outside {STREAM_RATE_MIN} … {STREAM_RATE_MAX}")
    return int(rate)


_STATUS = struct.Struct("<BBBBIII")
assert _STATUS.size == NVM_STATUS_LEN
_NO_SLOT: Final = 0xFF


@dataclass(frozen=True)
class NvmStatus:
    """DID 0xF1A0, SPEC §5.5 (16 bytes). ``slot_seq`` is 0 for an invalid slot."""

    active_slot: int | None
    slot_valid: tuple[bool, bool]
    staged: bool
    slot_seq: tuple[int, int]
    write_count: int

    def encode(self) -> bytes:
        active = _NO_SLOT if self.active_slot is None else _slot("active_slot", self.active_slot)
        if len(self.slot_valid) != 2 or len(self.slot_seq) != 2:
            raise MessageError("slot_valid and slot_seq hold one entry per slot (A, B)")
        return _STATUS.pack(
            active,
            int(bool(self.slot_valid[0])),
            int(bool(self.slot_valid[1])),
            int(bool(self.staged)),
            check_uint("slot_a_seq", self.slot_seq[0], 32),
            check_uint("slot_b_seq", self.slot_seq[1], 32),
            check_uint("write_count", self.write_count, 32),
        )

    @classmethod
    def decode(cls, data: bytes) -> NvmStatus:
        active, va, vb, staged, sa, sb, count = _STATUS.unpack(
            _length("NVM status", data, NVM_STATUS_LEN)
        )
        if active not in (0, 1, _NO_SLOT):
            raise MessageError(f"active_slot {active:#04x} is not 0, 1 or 0xFF")
        return cls(
            active_slot=None if active == _NO_SLOT else active,
            slot_valid=(_flag("slot_a_valid", va), _flag("slot_b_valid", vb)),
            staged=_flag("staged", staged),
            slot_seq=(sa, sb),
            write_count=count,
        )


# -- RoutineControl status records (the bytes after ``71 <type> <routine id>``) --

_VERIFY = struct.Struct("<BBII")
_COMMIT = struct.Struct("<BI")
_STREAM = struct.Struct("<BHI")
_STAGE = struct.Struct("<I")


@dataclass(frozen=True)
class VerifyResult:
    """VERIFY (0x0202) result, SPEC §5.4 step 3: slot u8, valid u8, seq u32,
    crc32 u32 (10 bytes). ``crc32`` is over the first ``nvm.BODY_SIZE`` bytes."""

    slot: int
    valid: bool
    sequence: int
    crc32: int

    LENGTH: ClassVar[int] = _VERIFY.size

    def encode(self) -> bytes:
        return _VERIFY.pack(
            _slot("slot", self.slot),
            int(bool(self.valid)),
            check_uint("sequence", self.sequence, 32),
            check_uint("crc32", self.crc32, 32),
        )

    @classmethod
    def decode(cls, data: bytes) -> VerifyResult:
        slot, valid, seq, crc = _VERIFY.unpack(_length("verify result", data, _VERIFY.size))
        return cls(slot=_slot("slot", slot), valid=_flag("valid", valid), sequence=seq, crc32=crc)


@dataclass(frozen=True)
class CommitResult:
    """COMMIT (0x0201) result, SPEC §5.4 step 2: slot u8, seq u32 (5 bytes)."""

    slot: int
    sequence: int

    LENGTH: ClassVar[int] = _COMMIT.size

    def encode(self) -> bytes:
        return _COMMIT.pack(_slot("slot", self.slot), check_uint("sequence", self.sequence, 32))

    @classmethod
    def decode(cls, data: bytes) -> CommitResult:
        slot, seq = _COMMIT.unpack(_length("commit result", data, _COMMIT.size))
        return cls(slot=_slot("slot", slot), sequence=seq)


@dataclass(frozen=True)
class StageResult:
    """STAGE (0x0203) result, SPEC §5.10: the CRC-32/ISO-HDLC of the first
    ``nvm.BODY_SIZE`` bytes of the record just staged (u32, 4 bytes), the same
    number VERIFY reports for a slot, so the host proves "the board staged my bytes"."""

    crc32: int

    LENGTH: ClassVar[int] = _STAGE.size

    def encode(self) -> bytes:
        return _STAGE.pack(check_uint("crc32", self.crc32, 32))

    @classmethod
    def decode(cls, data: bytes) -> StageResult:
        (crc,) = _STAGE.unpack(_length("stage result", data, _STAGE.size))
        return cls(crc32=crc)


@dataclass(frozen=True)
class StreamResult:
    """STREAM (0x0200) results, SPEC §5.6: running u8, rate u16, sent u32 (7 bytes)."""

    running: bool
    rate: int
    sent: int

    LENGTH: ClassVar[int] = _STREAM.size

    def encode(self) -> bytes:
        return _STREAM.pack(
            int(bool(self.running)), check_uint("rate", self.rate, 16), check_uint("sent", self.sent, 32)
        )

    @classmethod
    def decode(cls, data: bytes) -> StreamResult:
        running, rate, sent = _STREAM.unpack(_length("stream result", data, _STREAM.size))
        return cls(running=_flag("running", running), rate=rate, sent=sent)


# -- security access, SPEC §6 -----------------------------------------------------


def compute_key(secret: bytes, uid: bytes, seed: bytes) -> bytes:
    """``HMAC-SHA256(secret, b"IMUCAL-SA1" || uid || seed)[:16]``."""
    if len(secret) < MIN_SECRET_LEN:
        raise MessageError(f"secret must be at least {MIN_SECRET_LEN} bytes")
    if len(uid) != UID_LEN:
        raise MessageError(f"uid must be {UID_LEN} bytes")
    if len(seed) != SEED_LEN:
        raise MessageError(f"seed must be {SEED_LEN} bytes")
    mac = hmac.new(bytes(secret), KEY_LABEL + bytes(uid) + bytes(seed), hashlib.sha256)
    return mac.digest()[:KEY_LEN]


def verify_key(secret: bytes, uid: bytes, seed: bytes, key: bytes) -> bool:
    """Constant-time comparison of ``key`` with the expected key (board side)."""
    return hmac.compare_digest(compute_key(secret, uid, seed), bytes(key))


# -- negative responses ----------------------------------------------------------


def negative_response(sid: int, nrc: NRC) -> bytes:
    """``7F <sid> <nrc>``."""
    check_uint("sid", sid, 8)
    check_uint("nrc", int(nrc), 8)
    return bytes([SID.NEGATIVE_RESPONSE, sid, int(nrc)])


def parse_negative(resp: bytes) -> tuple[int, NRC | int] | None:
    """``(request sid, nrc)`` for a negative response, None for anything else.
    An NRC this spec does not list is returned as a plain int (a refusal all the
    same, SPEC §5.8). A ``7F`` response of the wrong length is a MessageError."""
    if not resp or resp[0] != SID.NEGATIVE_RESPONSE:
        return None
    if len(resp) != 3:
        raise MessageError(f"negative response must be 3 bytes, got {len(resp)}")
    sid, code = resp[1], resp[2]
    try:
        return sid, NRC(code)
    except ValueError:
        return sid, code
