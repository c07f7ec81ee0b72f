"""The vector files under firmware_protocol/vectors/ against the reference.

The C unit tests (firmware/tests) read these files; this test recomputes every
value in them with firmware_protocol (or hashlib for the SHA/HMAC standards),
so a file can never drift from the Python contract, and checks that every
hex string SPEC.md quotes for a vector is the one in the file.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import re
import struct
from pathlib import Path
from typing import Any

import pytest

from firmware_protocol.crc import crc16_ccitt_false, crc32_iso_hdlc
from firmware_protocol.estimator import EstimatorConfig, SensorEstimator
from firmware_protocol.framing import Frame, FrameDecoder, decode_frame, encode_frame
from firmware_protocol.messages import (
    RawSample,
    decode_sample,
    encode_can_sample,
    encode_sample,
    sample_payload,
)
from firmware_protocol.nvm import check_slot, decode_record, record_crc
from firmware_protocol.services import KEY_LABEL, compute_key

ROOT = Path(__file__).resolve().parents[2]
VECTORS = ROOT / "firmware_protocol" / "vectors"
SPEC = ROOT / "firmware_protocol" / "SPEC.md"
EXPECTED_FILES = {
    "crc.json",
    "frames.json",
    "samples.json",
    "receiver.json",
    "nvm_record.json",
    "security_key.json",
    "sha256.json",
    "hmac_sha256.json",
}


def load(name: str) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((VECTORS / name).read_text(encoding="utf-8"))
    return doc


def by_name(name: str) -> dict[str, dict[str, Any]]:
    return {v["name"]: v for v in load(name)["vectors"]}


def num(v: float | str) -> float:
    """A number of the format: JSON number, or the string "nan"."""
    if v == "nan":
        return math.nan
    assert isinstance(v, int | float) and not isinstance(v, bool)
    return float(v)


def same_f64(a: float, b: float) -> bool:
    return struct.pack("<d", a) == struct.pack("<d", b) or (math.isnan(a) and math.isnan(b))


def squash(text: str) -> str:
    return re.sub(r"\s+", "", text).lower()


def raw_sample(d: dict[str, Any]) -> RawSample:
    return RawSample(d["seq"], d["t_us"], d["temp"], tuple(d["gyro"]), tuple(d["accel"]),
                     d["status"])


@pytest.mark.parametrize("name", sorted(EXPECTED_FILES))
def test_every_file_has_the_agreed_shape(name: str) -> None:
    doc = load(name)
    assert set(doc) >= {"spec", "description", "vectors"}
    assert isinstance(doc["description"], str) and doc["description"]
    names = [v["name"] for v in doc["vectors"]]
    assert names and len(names) == len(set(names))
    hexes: list[str] = []

    def walk(x: Any) -> None:
        if isinstance(x, dict):
            for k, v in x.items():
                if k in {"data", "payload", "frame", "bytes", "stream", "record", "uid", "seed",
                         "secret", "message", "hmac", "key", "mac", "digest", "request",
                         "response", "repeat", "t_last_bytes"}:
                    hexes.append(v)
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)

    walk(doc["vectors"])
    for h in hexes:
        assert isinstance(h, str) and re.fullmatch(r"(?:[0-9a-f]{2})*", h), h


def test_readme_lists_every_file() -> None:
    readme = (VECTORS / "README.md").read_text(encoding="utf-8")
    on_disk = {p.name for p in VECTORS.glob("*.json")}
    assert on_disk >= EXPECTED_FILES
    assert [n for n in sorted(on_disk) if f"`{n}`" not in readme] == []


def test_crc_file() -> None:
    for v in load("crc.json")["vectors"]:
        data = bytes.fromhex(v["data"])
        fn = {"crc16_ccitt_false": crc16_ccitt_false, "crc32_iso_hdlc": crc32_iso_hdlc}
        assert fn[v["algorithm"]](data) == v["crc"], v["name"]
    vs = by_name("crc.json")
    assert vs["crc16_check"]["crc"] == 0x29B1 and vs["crc32_check"]["crc"] == 0xCBF43926
    assert vs["crc16_v1_payload"]["crc"] == 0xDD36
    assert vs["crc16_v3_payload"]["crc"] == 0x5DF1
    assert vs["crc16_v5_payload"]["crc"] == 0xE750


def test_frames_file() -> None:
    vs = load("frames.json")["vectors"]
    assert [v["name"] for v in vs] == ["V1", "V2", "V3", "V5"]
    for v in vs:
        payload, frame = bytes.fromhex(v["payload"]), bytes.fromhex(v["frame"])
        assert encode_frame(payload) == frame, v["name"]
        assert decode_frame(frame) == payload
        assert crc16_ccitt_false(payload) == v["crc16"]
    v5 = by_name("frames.json")["V5"]
    assert bytes.fromhex(v5["payload"]) == bytes([1]) + bytes((i % 255) + 1 for i in range(299))


def test_samples_file() -> None:
    vs = by_name("samples.json")
    v3 = vs["V3"]
    s = raw_sample(v3["sample"])
    assert encode_sample(s).hex() == v3["bytes"]
    assert decode_sample(bytes.fromhex(v3["bytes"])) == s
    assert sample_payload(s).hex() == v3["payload"]
    assert encode_frame(sample_payload(s)).hex() == v3["frame"]
    v4 = vs["V4"]
    frames = encode_can_sample(raw_sample(v4["sample"]), v4["node_id"])
    assert [{"id": i, "data": d.hex()} for i, d in frames] == v4["can_frames"]


def test_receiver_file() -> None:
    for v in load("receiver.json")["vectors"]:
        dec = FrameDecoder()
        got = [
            {"kind": "frame", "payload": e.payload.hex()} if isinstance(e, Frame)
            else {"kind": e.kind}
            for e in dec.feed(bytes.fromhex(v["stream"]))
        ]
        assert got == v["events"], v["name"]
        st = dec.stats
        assert v["counters"] == {"frames": st.frames, "oversize": st.oversize, "cobs": st.cobs,
                                 "short": st.short, "crc": st.crc}
    over = by_name("receiver.json")["V6_oversize"]
    assert bytes.fromhex(over["stream"])[:1033] == b"\x11" * 1032 + b"\x00"


def test_nvm_record_file() -> None:
    vs = by_name("nvm_record.json")
    v = vs["record_10x"]
    raw = bytes.fromhex(v["record"])
    uid = bytes.fromhex(v["uid"])
    rec = decode_record(raw, expected_uid=uid)
    h = v["header"]
    assert (rec.sequence, rec.model, rec.flags, rec.cal_time, rec.station_id) == (
        h["sequence"], h["model"], h["flags"], h["cal_time"], h["station_id"])
    for name in ("breakpoint", "t_ref", "min_dt", "n_cap", "decay", "t_min", "t_max",
                 "min_spread"):
        assert same_f64(getattr(rec, name), num(h[name])), name
    assert all(same_f64(a, num(b)) for a, b in zip(rec.gyro_state, v["gyro_state"], strict=True))
    assert all(same_f64(a, num(b)) for a, b in zip(rec.accel_state, v["accel_state"], strict=True))
    assert record_crc(raw) == v["crc32"] == v["verify"]["crc32"]
    check = check_slot(raw, uid)
    assert check.valid == bool(v["verify"]["valid"]) and check.sequence == v["verify"]["sequence"]
    # The states are what the §8 rules accumulate from the listed points.
    c = v["config"]
    cfg = EstimatorConfig(breakpoint=c["breakpoint"], t_ref=c["t_ref"], min_dt=c["min_dt"],
                          n_cap=c["n_cap"], decay=c["decay"], min_spread=c["min_spread"],
                          centred=c["centred"])
    for sensor, key in (("gyro", "gyro_state"), ("accel", "accel_state")):
        est = SensorEstimator(cfg)
        for p in v["points"]:
            assert est.add(num(p["t"]), [num(x) for x in p[sensor]])
        assert all(same_f64(a, num(b)) for a, b in zip(est.state, v[key], strict=True)), sensor
    empty = vs["empty_state"]
    state = [num(x) for x in empty["state"]]
    assert state[:34] == [0.0] * 34 and math.isnan(state[34])
    assert struct.pack("<d", math.nan).hex() == empty["t_last_bytes"] == "000000000000f87f"


def test_security_key_file() -> None:
    v = by_name("security_key.json")["key_10y"]
    secret, uid, seed = (bytes.fromhex(v[k]) for k in ("secret", "uid", "seed"))
    msg = KEY_LABEL + uid + seed
    assert msg.hex() == v["message"]
    assert hmac.new(secret, msg, hashlib.sha256).hexdigest() == v["hmac"]
    key = compute_key(secret, uid, seed)
    assert key.hex() == v["key"] == v["hmac"][:32]
    assert v["exchange"] == [
        {"request": "2701", "response": "6701" + seed.hex()},
        {"request": "2702" + key.hex(), "response": "6702"},
    ]


def test_sha256_file() -> None:
    vs = by_name("sha256.json")
    for v in vs.values():
        msg = bytes.fromhex(v["repeat"]) * v["count"] if "repeat" in v else bytes.fromhex(v["message"])
        assert hashlib.sha256(msg).hexdigest() == v["digest"], v["name"]
    # FIPS 180-4 appendix values, written out so a wrong message is caught too
    assert vs["abc"]["digest"].startswith("ba7816bf8f01cfea")
    assert vs["million_a"]["digest"].startswith("cdc76e5c9914fb92")


def test_hmac_file() -> None:
    vs = by_name("hmac_sha256.json")
    assert len(vs) == 7
    for v in vs.values():
        key, data = bytes.fromhex(v["key"]), bytes.fromhex(v["data"])
        full = hmac.new(key, data, hashlib.sha256).digest()
        assert full[: v["length"]].hex() == v["mac"], v["name"]
    assert vs["case_1"]["mac"].startswith("b0344c61d8db3853")  # RFC 4231 §4.2
    assert vs["case_5"]["length"] == 16


# -- SPEC.md quotes the same bytes ---------------------------------------------


def spec_text() -> str:
    return SPEC.read_text(encoding="utf-8")


def test_spec_quotes_the_wire_vectors() -> None:
    doc = squash(spec_text())
    frames = by_name("frames.json")
    for name in ("V1", "V2"):
        assert frames[name]["payload"] in doc and frames[name]["frame"] in doc, name
    assert frames["V5"]["frame"] in doc
    v3 = by_name("samples.json")["V3"]
    for k in ("bytes", "payload", "frame"):
        assert v3[k] in doc, k
    for f in by_name("samples.json")["V4"]["can_frames"]:
        assert f"`0x{f['id']:x}`" in doc and f["data"] in doc
    for name in ("V6",):
        assert by_name("receiver.json")[name]["stream"] in doc
    crcs = by_name("crc.json")
    assert f"0x{crcs['crc16_check']['crc']:04x}" in doc and f"0x{crcs['crc32_check']['crc']:08x}" in doc
    for name in ("crc16_v1_payload", "crc16_v3_payload", "crc16_v5_payload"):
        assert f"0x{crcs[name]['crc']:04x}" in doc, name


def test_spec_quotes_the_nvm_and_key_vectors() -> None:
    text = spec_text()
    block = text.split("NVM record vector", 1)[1].split("```text", 1)[1].split("```", 1)[0]
    dump = bytearray()
    for line in block.strip().splitlines():
        _, _, rest = line.partition(":")
        dump += bytes.fromhex(rest)
    v = by_name("nvm_record.json")["record_10x"]
    assert dump.hex() == v["record"]
    assert f"0x{v['crc32']:08X}" in text
    k = by_name("security_key.json")["key_10y"]
    for field in ("secret", "uid", "seed", "message", "hmac", "key"):
        assert k[field] in text, field
    doc = squash(text)
    for ex in k["exchange"]:
        assert ex["request"] in doc and ex["response"] in doc
