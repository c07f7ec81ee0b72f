"""The SPEC §10 NVM and security-access vectors, byte for byte.

The expected bytes are literals here (not recomputed), so a change to the
layout, the byte order, the CRC or the key derivation fails these tests. The
same bytes are published in firmware_protocol/spec_vectors_nvm.md (and SPEC
§10 once pasted); the last tests check the published text against them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import math
import re
import struct
import zlib
from pathlib import Path

from firmware_protocol.nvm import (
    RECORD_SIZE,
    NvmRecord,
    check_slot,
    decode_record,
    encode_record,
    record_crc,
)
from firmware_protocol.services import VerifyResult, compute_key

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "firmware_protocol" / "SPEC.md"]

UID = bytes.fromhex("1f003a000551343833383120")

RECORD_HEX = (
    "494d554301008802070000001f003a000551343833383120000100000000c841"
    "0000c8410000803f00803b456666663f0000a8410000e8410000004000b95569"
    "0000000053542d30310000000000000000000000000000000000004000000000"
    "000018c0000000000000344000000000000052c0000000000000714000000000"
    "0000f23f000000000000e0bf000000000000c03f0000000000000ac000000000"
    "0000f83f000000000000e0bf000000000000254000000000000014c000000000"
    "0000004000000000008042c0000000000000324000000000000020c000000000"
    "0000004000000000000018400000000000003440000000000000524000000000"
    "000071400000000000000240000000000000c0bf000000000000e8bf00000000"
    "00001c40000000000000d0bf00000000000004c0000000000000384000000000"
    "0000e0bf00000000000022c00000000000005640000000000000f0bf00000000"
    "000041c00000000000003d40000000000000004000000000000018c000000000"
    "0000344000000000000052c00000000000007140000000000000913f00000000"
    "000080bf000000000000683f000000000000a9bf000000000000983f00000000"
    "000084bf000000000080c43f000000000000b4bf000000000000a23f00000000"
    "0040e2bf000000000000d23f000000000000c1bf000000000000004000000000"
    "0000184000000000000034400000000000005240000000000000714000000000"
    "0000963f00000000000074bf00000000000050bf000000000000b13f00000000"
    "00008cbf00000000000070bf000000000000cd3f000000000000a6bf00000000"
    "000090bf000000000080ea3f000000000000c3bf000000000000b0bf00000000"
    "00003d407121edd7"
)
RECORD = bytes.fromhex("".join(RECORD_HEX))
CRC = 0xD7ED2171

TEMPS = (21.0, 23.0, 27.0, 29.0)
GYRO_Y = ((0.5, -0.25, 0.125), (0.625, -0.25, 0.0), (1.0, -0.125, -0.25), (1.25, 0.0, -0.5))
ACCEL_Y = (
    (0.0078125, -0.00390625, 0.001953125),
    (0.0087890625, -0.00390625, 0.0009765625),
    (0.009765625, -0.0029296875, 0.0),
    (0.01171875, -0.001953125, -0.0009765625),
)

GYRO_STATE = (
    2.0, -6.0, 20.0, -72.0, 272.0, 1.125, -0.5, 0.125, -3.25, 1.5, -0.5, 10.5, -5.0, 2.0,
    -37.0, 18.0, -8.0,
    2.0, 6.0, 20.0, 72.0, 272.0, 2.25, -0.125, -0.75, 7.0, -0.25, -2.5, 24.0, -0.5, -9.0,
    88.0, -1.0, -34.0,
    29.0,
)  # fmt: skip
ACCEL_STATE = (
    2.0, -6.0, 20.0, -72.0, 272.0, 0.0166015625, -0.0078125, 0.0029296875, -0.048828125,
    0.0234375, -0.009765625, 0.16015625, -0.078125, 0.03515625, -0.5703125, 0.28125,
    -0.1328125,
    2.0, 6.0, 20.0, 72.0, 272.0, 0.021484375, -0.0048828125, -0.0009765625, 0.06640625,
    -0.013671875, -0.00390625, 0.2265625, -0.04296875, -0.015625, 0.828125, -0.1484375,
    -0.0625,
    29.0,
)  # fmt: skip

VECTOR = NvmRecord(
    sequence=7,
    uid=UID,
    model=0,
    flags=NvmRecord.FLAG_CENTRED,
    breakpoint=25.0,
    t_ref=25.0,
    min_dt=1.0,
    n_cap=3000.0,
    decay=0.9,
    t_min=21.0,
    t_max=29.0,
    min_spread=2.0,
    cal_time=1767225600,
    station_id="ST-01",
    gyro_state=GYRO_STATE,
    accel_state=ACCEL_STATE,
)

SECRET = bytes(range(0x20))
SEED = bytes.fromhex("a5a5a5a5000102030405060708090a0b")
KEY = bytes.fromhex("76b14792e5339382a72255493d12d4ef")
HMAC_FULL = "76b14792e5339382a72255493d12d4efece4d89eccd4074efbd5ad60fbe1bc0d"


def _accumulate(ys: tuple[tuple[float, float, float], ...]) -> tuple[float, ...]:
    """SPEC §8.3 by hand, breakpoint = t_ref = 25, no gating or decay needed here."""
    s = [0.0] * 35
    for t, y in zip(TEMPS, ys, strict=True):
        base = 0 if t < 25.0 else 17
        x = t - 25.0
        s[base] += 1.0
        for k in range(1, 5):
            s[base + k] += x**k
        for axis in range(3):
            s[base + 5 + axis] += y[axis]
            s[base + 8 + axis] += x * y[axis]
            s[base + 11 + axis] += x * x * y[axis]
            s[base + 14 + axis] += x**3 * y[axis]
    s[34] = TEMPS[-1]
    return tuple(s)


def test_states_are_the_sums_of_the_listed_points() -> None:
    assert _accumulate(GYRO_Y) == GYRO_STATE
    assert _accumulate(ACCEL_Y) == ACCEL_STATE


def test_encode_gives_the_vector_bytes() -> None:
    assert len(RECORD) == RECORD_SIZE
    assert encode_record(VECTOR) == RECORD


def test_vector_crc() -> None:
    assert zlib.crc32(RECORD[:-4]) == CRC
    assert record_crc(RECORD) == CRC
    assert RECORD[-4:] == bytes.fromhex("7121edd7")
    verify = VerifyResult(slot=1, valid=True, sequence=7, crc32=CRC)
    assert verify.encode() == bytes.fromhex("01 01 07000000 7121edd7")


def test_vector_field_bytes() -> None:
    assert RECORD[0:4] == b"IMUC"
    assert RECORD[4:8] == bytes.fromhex("0100 8802")
    assert RECORD[8:12] == bytes.fromhex("07000000")
    assert RECORD[12:24] == UID
    assert RECORD[24:28] == bytes.fromhex("00 01 0000")
    assert RECORD[28:60] == bytes.fromhex(
        "0000c841 0000c841 0000803f 00803b45 6666663f 0000a841 0000e841 00000040"
    )
    assert RECORD[60:68] == bytes.fromhex("00b9556900000000")
    assert RECORD[68:84] == b"ST-01" + bytes(11)
    assert RECORD[84:92] == bytes.fromhex("0000000000000040")  # gyro low N = 2.0
    assert RECORD[356:364] == bytes.fromhex("0000000000003d40")  # gyro t_last = 29.0
    assert RECORD[636:644] == bytes.fromhex("0000000000003d40")  # accel t_last = 29.0


def test_decode_vector() -> None:
    rec = decode_record(RECORD, expected_uid=UID)
    assert rec.gyro_state == GYRO_STATE
    assert rec.accel_state == ACCEL_STATE
    assert rec.decay == struct.unpack("<f", bytes.fromhex("6666663f"))[0]
    assert rec.station_id == "ST-01"
    assert rec.centred
    assert check_slot(RECORD, UID).sequence == 7


def test_nan_t_last_encoding() -> None:
    empty = (0.0,) * 34 + (math.nan,)
    data = encode_record(dataclasses.replace(VECTOR, accel_state=empty))
    assert data[636:644] == bytes.fromhex("000000000000f87f")


def test_key_vector() -> None:
    message = b"IMUCAL-SA1" + UID + SEED
    assert hmac.new(SECRET, message, hashlib.sha256).hexdigest() == HMAC_FULL
    assert compute_key(SECRET, UID, SEED) == KEY


def _published() -> str:
    for doc in DOCS:
        if doc.exists():
            text = doc.read_text(encoding="utf-8")
            if "NVM record vector" in text:
                return text
    raise AssertionError(f"no document with the NVM record vector among {DOCS}")


def test_published_hex_dump_matches() -> None:
    text = _published()
    block = text.split("NVM record vector", 1)[1].split("```text", 1)[1].split("```", 1)[0]
    lines = [ln for ln in block.strip().splitlines() if ln.strip()]
    data = bytearray()
    for ln in lines:
        off, _, rest = ln.partition(":")
        assert int(off, 16) == len(data)
        data += bytes.fromhex(rest)
    assert bytes(data) == RECORD


def test_published_key_matches() -> None:
    text = _published()
    assert re.search(rf"key = first 16 bytes \| `{KEY.hex()}`", text)
    assert SEED.hex() in text and SECRET.hex() in text and HMAC_FULL in text
    assert f"0x{CRC:08X}" in text
