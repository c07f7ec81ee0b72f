"""UDS constants and payload codecs (SPEC §5, §6)."""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import struct
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_protocol.errors import MessageError
from firmware_protocol.nvm import RECORD_SIZE
from firmware_protocol.services import (
    DID,
    DID_LENGTHS,
    KEY_LEN,
    LOCKOUT_S,
    MAX_KEY_ATTEMPTS,
    NRC,
    P2_MS,
    P2_STAR_MS,
    PROTOCOL_VERSION,
    S3_MS,
    SEED_LEN,
    SESSION_TIMING,
    SID,
    CommitResult,
    Identity,
    NvmStatus,
    Routine,
    RoutineControlType,
    Session,
    StreamResult,
    VerifyResult,
    compute_key,
    decode_serial,
    decode_stream_rate,
    encode_serial,
    encode_stream_rate,
    negative_response,
    parse_negative,
    verify_key,
)

UID = bytes.fromhex("0102030405060708090a0b0c")

# -- identifiers -------------------------------------------------------------------


def test_identifier_values() -> None:
    assert {s.name: s.value for s in SID} == {
        "DIAGNOSTIC_SESSION_CONTROL": 0x10,
        "ECU_RESET": 0x11,
        "READ_DID": 0x22,
        "READ_MEMORY_BY_ADDRESS": 0x23,  # v1.1
        "SECURITY_ACCESS": 0x27,
        "WRITE_DID": 0x2E,
        "ROUTINE_CONTROL": 0x31,
        "WRITE_MEMORY_BY_ADDRESS": 0x3D,  # v1.1
        "TESTER_PRESENT": 0x3E,
        "NEGATIVE_RESPONSE": 0x7F,
    }
    assert (Session.DEFAULT, Session.EXTENDED) == (1, 3)
    assert [d.value for d in DID] == [
        0xF180, 0xF186, 0xF18C, 0xF1A0, 0xF1A1, 0xF1A2, 0xF1A3, 0xF1A4, 0xF1B0, 0xF1C0,
    ]  # fmt: skip  (v1.1 adds ACTIVE_SESSION 0xF186 and FIELD_STATE 0xF1A4)
    assert (Routine.STREAM, Routine.COMMIT, Routine.VERIFY) == (0x0200, 0x0201, 0x0202)
    assert (Routine.STAGE, Routine.CHECK_MEMORY) == (0x0203, 0x0204)  # v1.1
    assert [t.value for t in RoutineControlType] == [1, 2, 3]


def test_nrc_table_of_spec_5_8() -> None:
    assert sorted({n.value for n in NRC}) == [
        0x10, 0x11, 0x12, 0x13, 0x22, 0x24, 0x31, 0x33, 0x35, 0x36, 0x37, 0x72, 0x78, 0x7E, 0x7F,
    ]  # fmt: skip
    assert NRC["RESPONSE_PENDING"] is NRC.REQUEST_CORRECTLY_RECEIVED_RESPONSE_PENDING
    assert NRC["SECURITY_ACCESS_DENIED"].value == 0x33 and NRC["INVALID_KEY"].value == 0x35
    assert NRC["SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION"].value == 0x7F


def test_constants() -> None:
    assert PROTOCOL_VERSION == 0x0101  # SPEC v1.1
    assert (P2_MS, P2_STAR_MS, S3_MS) == (50, 5000, 5000)
    assert (MAX_KEY_ATTEMPTS, LOCKOUT_S, SEED_LEN, KEY_LEN) == (3, 10.0, 16, 16)
    assert SESSION_TIMING == bytes.fromhex("003201f4")  # "50 <sub> 00 32 01 F4"


def test_did_lengths() -> None:
    assert DID_LENGTHS == {
        DID.IDENTITY: 72,
        DID.ACTIVE_SESSION: 1,
        DID.FIELD_STATE: 588,
        DID.SERIAL: 16,
        DID.NVM_STATUS: 16,
        DID.NVM_SLOT_A: RECORD_SIZE,
        DID.NVM_SLOT_B: RECORD_SIZE,
        DID.NVM_ACTIVE: RECORD_SIZE,
        DID.NVM_STAGE: RECORD_SIZE,
        DID.STREAM_RATE: 2,
    }


# -- identity --------------------------------------------------------------------------

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u8, u16 = st.integers(0, 0xFF), st.integers(0, 0xFFFF)
ascii16 = st.text(st.characters(min_codepoint=1, max_codepoint=127), max_size=16)

identities = st.builds(
    Identity,
    uid=st.binary(min_size=12, max_size=12),
    serial=ascii16,
    hw_version=u16,
    fw_version=st.tuples(u8, u8, u8),
    protocol_version=u16,
    nvm_layout_version=u16,
    node_id=u16,
    gyro_lsb=f32,
    accel_lsb=f32,
    temp_lsb=f32,
    max_rate=u16,
    product_id=u16,
    model=ascii16,
)


def sample_identity() -> Identity:
    return Identity(
        uid=UID,
        serial="SN000123",
        hw_version=0x0203,
        fw_version=(1, 4, 7),
        protocol_version=0x0100,
        nvm_layout_version=1,
        node_id=17,
        gyro_lsb=0.0078125,
        accel_lsb=2.0**-14,
        temp_lsb=0.5,
        max_rate=1000,
        product_id=0x0A0B,
        model="IMU-6X",
    )


@given(identities)
def test_identity_round_trip(ident: Identity) -> None:
    data = ident.encode()
    assert len(data) == 72
    assert Identity.decode(data) == ident


def test_identity_offsets() -> None:
    data = sample_identity().encode()
    assert data[0:12] == UID
    assert data[12:28] == b"SN000123" + bytes(8)
    assert data[28:34] == bytes([0x03, 0x02, 1, 4, 7, 0])
    assert struct.unpack_from("<HHH", data, 34) == (0x0100, 1, 17)
    assert struct.unpack_from("<fff", data, 40) == (0.0078125, 2.0**-14, 0.5)
    assert struct.unpack_from("<HH", data, 52) == (1000, 0x0A0B)
    assert data[56:72] == b"IMU-6X" + bytes(10)


@pytest.mark.parametrize("size", [0, 71, 73])
def test_identity_bad_length(size: int) -> None:
    with pytest.raises(MessageError):
        Identity.decode(bytes(size))


def test_identity_bad_text() -> None:
    data = bytearray(sample_identity().encode())
    data[12] = 0xC3
    with pytest.raises(MessageError):
        Identity.decode(bytes(data))


@pytest.mark.parametrize(
    "field, value",
    [
        ("uid", bytes(11)),
        ("serial", "S" * 17),
        ("model", "modèle"),
        ("fw_version", (1, 256, 0)),
        ("hw_version", 0x10000),
        ("node_id", -1),
        ("gyro_lsb", float("nan")),
        ("accel_lsb", 1e40),
    ],
)
def test_identity_encode_rejects(field: str, value: object) -> None:
    bad = dataclasses.replace(sample_identity(), **{field: value})  # type: ignore[arg-type]
    with pytest.raises(MessageError):
        bad.encode()


def test_identity_version_gate() -> None:
    ident = sample_identity()
    assert ident.host_can_write()
    assert dataclasses.replace(ident, protocol_version=0x01FF).host_can_write()  # minor newer
    assert not dataclasses.replace(ident, protocol_version=0x0200).host_can_write()
    assert not dataclasses.replace(ident, nvm_layout_version=2).host_can_write()


def test_serial_and_rate_dids() -> None:
    assert encode_serial("AB12") == b"AB12" + bytes(12)
    assert decode_serial(encode_serial("AB12")) == "AB12"
    assert encode_stream_rate(100) == bytes.fromhex("6400")
    assert decode_stream_rate(bytes.fromhex("e803")) == 1000
    for bad in (0, 1001):
        with pytest.raises(MessageError):
            encode_stream_rate(bad)
        with pytest.raises(MessageError):
            decode_stream_rate(struct.pack("<H", bad))
    with pytest.raises(MessageError):
        decode_stream_rate(b"\x01")


# -- NVM status, routine results -------------------------------------------------------


@given(
    st.one_of(st.none(), st.integers(0, 1)),
    st.tuples(st.booleans(), st.booleans()),
    st.booleans(),
    st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)),
    st.integers(0, 2**32 - 1),
)
def test_nvm_status_round_trip(
    active: int | None,
    valid: tuple[bool, bool],
    staged: bool,
    seqs: tuple[int, int],
    count: int,
) -> None:
    status = NvmStatus(active, valid, staged, seqs, count)
    data = status.encode()
    assert len(data) == 16
    assert NvmStatus.decode(data) == status


def test_nvm_status_bytes() -> None:
    none = NvmStatus(None, (False, False), False, (0, 0), 0)
    assert none.encode() == bytes([0xFF]) + bytes(15)
    status = NvmStatus(1, (True, True), True, (6, 7), 0x01020304)
    assert status.encode() == bytes.fromhex("01010101 06000000 07000000 04030201")


@pytest.mark.parametrize(
    "data",
    [
        bytes.fromhex("02000000") + bytes(12),  # active slot 2
        bytes.fromhex("00020000") + bytes(12),  # valid flag 2
        bytes.fromhex("00000002") + bytes(12),  # staged 2
        bytes(15),
        bytes(17),
    ],
)
def test_nvm_status_decode_rejects(data: bytes) -> None:
    with pytest.raises(MessageError):
        NvmStatus.decode(data)


def test_nvm_status_encode_rejects_bad_slot() -> None:
    with pytest.raises(MessageError):
        NvmStatus(2, (False, False), False, (0, 0), 0).encode()
    with pytest.raises(MessageError):
        NvmStatus(0, (True, False), False, (2**32, 0), 0).encode()


@given(st.integers(0, 1), st.booleans(), st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1))
def test_verify_round_trip(slot: int, valid: bool, seq: int, crc: int) -> None:
    result = VerifyResult(slot, valid, seq, crc)
    data = result.encode()
    assert len(data) == VerifyResult.LENGTH == 10
    assert VerifyResult.decode(data) == result


def test_routine_result_bytes() -> None:
    assert VerifyResult(1, True, 7, 0xD7ED2171).encode() == bytes.fromhex("0101070000007121edd7")
    assert CommitResult(0, 0x01020304).encode() == bytes.fromhex("0004030201")
    assert StreamResult(True, 100, 5).encode() == bytes.fromhex("01640005000000")
    assert CommitResult.decode(bytes.fromhex("0104030201")) == CommitResult(1, 0x01020304)
    assert StreamResult.decode(bytes.fromhex("00e80300000000")) == StreamResult(False, 1000, 0)
    assert (CommitResult.LENGTH, StreamResult.LENGTH) == (5, 7)


@given(st.integers(0, 1), st.integers(0, 2**32 - 1))
def test_commit_round_trip(slot: int, seq: int) -> None:
    assert CommitResult.decode(CommitResult(slot, seq).encode()) == CommitResult(slot, seq)


@given(st.booleans(), st.integers(0, 0xFFFF), st.integers(0, 2**32 - 1))
def test_stream_round_trip(running: bool, rate: int, sent: int) -> None:
    result = StreamResult(running, rate, sent)
    assert StreamResult.decode(result.encode()) == result


@pytest.mark.parametrize(
    ("cls", "data"),
    [
        (VerifyResult, bytes(9)),
        (VerifyResult, bytes.fromhex("02010000000000000000")),  # slot 2
        (VerifyResult, bytes.fromhex("00020000000000000000")),  # valid 2
        (CommitResult, bytes(6)),
        (CommitResult, bytes.fromhex("0200000000")),
        (StreamResult, bytes(6)),
        (StreamResult, bytes.fromhex("02000000000000")),
    ],
)
def test_routine_results_reject(cls: Any, data: bytes) -> None:
    with pytest.raises(MessageError):
        cls.decode(data)


# -- security access ---------------------------------------------------------------


SECRET = bytes.fromhex("00112233445566778899aabbccddeeff")
SEED = bytes(range(0xF0, 0x100))
# HMAC-SHA256(SECRET, b"IMUCAL-SA1" + UID + SEED)[:16], computed once with hmac and
# cross-checked with `openssl dgst -sha256 -mac HMAC`.
FIXED_KEY = bytes.fromhex("70062815ab6b9b65214ee1be5d362f48")


def test_compute_key_fixed_vector() -> None:
    direct = hmac.new(SECRET, b"IMUCAL-SA1" + UID + SEED, hashlib.sha256).digest()[:16]
    assert direct == FIXED_KEY
    assert compute_key(SECRET, UID, SEED) == FIXED_KEY


@given(st.binary(min_size=16, max_size=64), st.binary(min_size=12, max_size=12),
       st.binary(min_size=16, max_size=16))  # fmt: skip
def test_compute_key_is_the_spec_formula(secret: bytes, uid: bytes, seed: bytes) -> None:
    key = compute_key(secret, uid, seed)
    assert len(key) == KEY_LEN
    assert key == hmac.new(secret, b"IMUCAL-SA1" + uid + seed, hashlib.sha256).digest()[:16]


def test_key_depends_on_every_input() -> None:
    key = compute_key(SECRET, UID, SEED)
    assert compute_key(SECRET[:-1] + b"\x00", UID, SEED) != key
    assert compute_key(SECRET, UID[:-1] + b"\x00", SEED) != key
    assert compute_key(SECRET, UID, SEED[:-1] + b"\x00") != key


def test_verify_key() -> None:
    key = compute_key(SECRET, UID, SEED)
    assert verify_key(SECRET, UID, SEED, key)
    assert not verify_key(SECRET, UID, SEED, bytes(16))
    assert not verify_key(SECRET, UID, SEED, key[:15])


@pytest.mark.parametrize(
    ("secret", "uid", "seed"),
    [(bytes(15), UID, SEED), (SECRET, bytes(11), SEED), (SECRET, UID, bytes(15))],
)
def test_compute_key_rejects_bad_lengths(secret: bytes, uid: bytes, seed: bytes) -> None:
    with pytest.raises(MessageError):
        compute_key(secret, uid, seed)


# -- negative responses ------------------------------------------------------------


def test_negative_response_bytes() -> None:
    assert negative_response(SID.WRITE_DID, NRC.SECURITY_ACCESS_DENIED) == b"\x7f\x2e\x33"
    assert negative_response(0x31, NRC.RESPONSE_PENDING) == bytes.fromhex("7f3178")


@pytest.mark.parametrize("nrc", list(NRC))
def test_negative_round_trip(nrc: NRC) -> None:
    parsed = parse_negative(negative_response(SID.ROUTINE_CONTROL, nrc))
    assert parsed == (0x31, nrc)
    assert parsed is not None and isinstance(parsed[1], NRC)


def test_parse_negative_other_cases() -> None:
    assert parse_negative(bytes.fromhex("6ef1b0")) is None
    assert parse_negative(b"") is None
    unknown = parse_negative(bytes.fromhex("7f2299"))
    assert unknown == (0x22, 0x99) and unknown is not None and not isinstance(unknown[1], NRC)
    with pytest.raises(MessageError):
        parse_negative(b"\x7f\x22")
    with pytest.raises(MessageError):
        parse_negative(b"\x7f\x22\x31\x00")
    with pytest.raises(MessageError):
        negative_response(0x100, NRC.GENERAL_REJECT)
