"""Certificates: canonical bytes, every field bound, a wrong key refused, the key kept private."""

from __future__ import annotations

import argparse
import copy
import json
import random
from pathlib import Path
from typing import Any

import pytest

from station.cli import cert as cert_cmd
from station.errors import SecurityError
from station.factory.certificate import (
    FORMAT,
    build_certificate,
    canonical_json,
    eligible,
    issue_certificates,
    leaves,
    verify_certificate,
)
from station.factory.errors import CertificateError, TamperedError, WrongKeyError
from station.factory.signing import (
    ENV_KEY,
    ENV_KEY_FILE,
    _from_seed,
    demo_key,
    generate_key_file,
    load_signing_key,
    public_pem,
)
from station.model import Outcome, RunResult
from station.store import RecordStore
from tests.factory import lot

SEED_HEX = "11" * 32


@pytest.fixture
def key(monkeypatch: pytest.MonkeyPatch) -> Any:
    monkeypatch.setenv(ENV_KEY, SEED_HEX)
    monkeypatch.delenv(ENV_KEY_FILE, raising=False)
    k = load_signing_key()
    assert k is not None and not k.demo
    return k


def _cert(key: Any) -> dict[str, Any]:
    b = lot.board_result(0, "ab" * 12, "SN-000042", random.Random(3))
    return build_certificate(lot.info("R-1", "LOT-9", station="ST-07", operator="op17"), b, key,
                             issued="2026-12-13T10:00:00+00:00")


def _tamper(value: Any) -> Any:
    if isinstance(value, bool):
        return not value
    if isinstance(value, int | float):
        return value + 1 if isinstance(value, int) else value * 1.000001 + 1e-12
    if isinstance(value, str):
        return value + "x"
    if isinstance(value, list):
        return [_tamper(value[0]), *value[1:]] if value else [0]
    if value is None:
        return 0
    raise AssertionError(f"cannot tamper {value!r}")


def _set(doc: dict[str, Any], path: str, value: Any) -> None:
    parts = path.split(".")
    for p in parts[:-1]:
        doc = doc[p]
    doc[parts[-1]] = value


def _get(doc: dict[str, Any], path: str) -> Any:
    for p in path.split("."):
        doc = doc[p]
    return doc


# Every leaf of a real certificate, so a field added later is covered without editing this list.
_FIELDS = [p for p, _ in leaves(build_certificate(
    lot.info("R-1", "LOT-9"), lot.board_result(0, "ab" * 12, "SN-1", random.Random(3)),
    _from_seed(bytes.fromhex(SEED_HEX), False, "test")))]


def test_the_certificate_binds_what_the_issue_asks_for(key: Any) -> None:
    doc = _cert(key)
    verify_certificate(doc, key.public_bytes)
    assert doc["format"] == FORMAT and doc["demo"] is False
    assert doc["uid"] == "ab" * 12 and doc["serial"] == "SN-000042"
    assert len(doc["nvm"]["crc32"]) == 8 and doc["nvm"]["sequence"] == 1
    assert set(doc["fit"]) == {"gyro", "accel"} and len(doc["fit"]["gyro"]["low"]["slope"]) == 3
    assert doc["limits"] == lot.LIMITS and doc["limits_hash"]
    assert (doc["station_id"], doc["operator"], doc["lot"]) == ("ST-07", "op17", "LOT-9")
    assert doc["software"] == {"version": "0.1.0", "git_describe": "v0.1.0"}
    assert doc["issued"] == "2026-12-13T10:00:00+00:00" and doc["key_id"] == key.key_id
    assert {"fit.gyro.low.slope", "nvm.crc32", "uid", "limits_hash"} <= set(doc["digests"])


@pytest.mark.parametrize("path", _FIELDS)
def test_tampering_with_any_field_is_detected_and_named(key: Any, path: str) -> None:
    doc = _cert(key)
    bad = copy.deepcopy(doc)
    _set(bad, path, _tamper(_get(bad, path)))
    with pytest.raises(TamperedError) as info:
        verify_certificate(bad, key.public_bytes)
    assert path in info.value.fields, str(info.value)
    assert path in str(info.value)


def test_added_removed_and_signature_fields(key: Any) -> None:
    doc = _cert(key)
    added = copy.deepcopy(doc)
    added["nvm"]["slot_b"] = 1
    with pytest.raises(TamperedError, match=r"nvm.slot_b \(added\)"):
        verify_certificate(added, key.public_bytes)
    removed = copy.deepcopy(doc)
    del removed["operator"]
    with pytest.raises(TamperedError, match=r"operator \(missing\)"):
        verify_certificate(removed, key.public_bytes)
    sig = copy.deepcopy(doc)
    raw = bytearray(__import__("base64").b64decode(sig["signature"]["value"]))
    raw[0] ^= 1
    sig["signature"]["value"] = __import__("base64").b64encode(bytes(raw)).decode()
    with pytest.raises(TamperedError, match="signature"):
        verify_certificate(sig, key.public_bytes)
    digest = copy.deepcopy(doc)
    digest["digests"]["uid"] = "0" * 16
    with pytest.raises(TamperedError, match="uid"):
        verify_certificate(digest, key.public_bytes)
    with pytest.raises(CertificateError, match="not an imucal certificate"):
        verify_certificate({"format": "x"}, key.public_bytes)


def test_a_wrong_key_is_refused(key: Any) -> None:
    doc = _cert(key)
    other = demo_key()
    with pytest.raises(WrongKeyError, match=f"signed by key {key.key_id}"):
        verify_certificate(doc, other.public_bytes)


def test_a_demo_key_signature_must_say_demo() -> None:
    k = demo_key()
    doc = _cert(k)
    assert doc["demo"] is True and "DEMO" in doc["notice"]
    verify_certificate(doc, k.public_bytes)
    # someone re-signs a copy with the (public) demo key and drops the label
    from station.factory.certificate import _digest, signed_bytes

    forged = copy.deepcopy(doc)
    forged["demo"] = False
    del forged["notice"]
    forged["digests"] = {p: _digest(v) for p, v in leaves(forged)}
    forged["signature"]["value"] = __import__("base64").b64encode(k.sign(signed_bytes(forged))).decode()
    with pytest.raises(TamperedError, match="demo"):
        verify_certificate(forged, k.public_bytes)


@pytest.mark.parametrize(("value", "text"), [
    (1e-7, "1e-7"), (0.000001, "0.000001"), (1e21, "1e+21"), (1e20, "100000000000000000000"),
    (333333333.33333329, "333333333.3333333"), (-0.0, "0"), (5e-324, "5e-324"), (100.0, "100"),
    (4.5, "4.5"), (2 ** 53, "9007199254740992"),
])
def test_canonical_numbers_are_ecmascripts(value: float, text: str) -> None:
    """RFC 8785 §3.2.2.3 (the ECMAScript number serialisation), including its own examples."""
    assert canonical_json(value) == text.encode()


def test_canonical_objects_are_sorted_and_compact() -> None:
    assert canonical_json({"b": [1, True, None], "a": "é\n", "A": {}}) == '{"A":{},"a":"é\\n","b":[1,true,null]}'.encode()
    # members sort by UTF-16 code units (RFC 8785 §3.2.3): U+1F600 (a surrogate pair) before U+FB01
    assert canonical_json({"\ufb01": 1, "\U0001f600": 2}).decode().index("\U0001f600") == 2
    with pytest.raises(CertificateError):
        canonical_json(float("nan"))


def test_key_file_readable_by_others_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ENV_KEY, raising=False)
    path = tmp_path / "sign.pem"
    made = generate_key_file(path)
    assert (path.stat().st_mode & 0o777) == 0o600
    monkeypatch.setenv(ENV_KEY_FILE, str(path))
    loaded = load_signing_key()
    assert loaded is not None and loaded.key_id == made.key_id
    path.chmod(0o644)
    with pytest.raises(SecurityError, match="readable by group or others .*chmod 600"):
        load_signing_key()
    with pytest.raises(SecurityError, match="already exists"):
        generate_key_file(path)


def _verify_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    parser = argparse.ArgumentParser(prog="station")
    sub = parser.add_subparsers(dest="command", required=True)
    cert_cmd.register(sub)
    args = parser.parse_args(["cert", *argv])
    code = args.func(args)
    return code, capsys.readouterr().out


def test_cert_verify_command(tmp_path: Path, key: Any, capsys: pytest.CaptureFixture[str]) -> None:
    doc = _cert(key)
    good = tmp_path / "good.cert.json"
    good.write_text(json.dumps(doc))
    pub = tmp_path / "station.pub"
    pub.write_text(public_pem(key.public_bytes))
    code, out = _verify_cli(["verify", str(good), "--pubkey", str(pub)], capsys)
    assert code == 0 and "valid certificate" in out and "SN-000042" in out
    bad_doc = copy.deepcopy(doc)
    bad_doc["nvm"]["sequence"] = 9
    bad = tmp_path / "bad.cert.json"
    bad.write_text(json.dumps(bad_doc))
    code, out = _verify_cli(["verify", str(bad), "--pubkey", str(pub)], capsys)
    assert code == 1 and "INVALID" in out and "nvm.sequence" in out
    other = tmp_path / "other.pub"
    other.write_text(demo_key().public_bytes.hex())
    code, out = _verify_cli(["verify", str(good), "--pubkey", str(other)], capsys)
    assert code == 3 and "REFUSED" in out and "not by the key given" in out


def test_issue_certificates_only_for_proven_writes_and_stores_them(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                   caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.delenv(ENV_KEY, raising=False)
    monkeypatch.delenv(ENV_KEY_FILE, raising=False)
    with RecordStore(tmp_path / "s.db") as store:
        results = lot.write_batch(store, "R1", "L1", 3, n_points=4)
        failed = lot.board_result(3, "cd" * 12, "SN-FAIL", random.Random(1), outcome=Outcome.FAIL)
        run = RunResult(info=lot.info("R1", "L1"), boards=(*results, failed))
        assert [eligible(b) for b in run.boards] == [True, True, True, False]
        # a real run without a key: none, said once
        assert issue_certificates(run, tmp_path / "certs", simulated=False, store=store) == []
        assert issue_certificates(run, tmp_path / "certs", simulated=False, store=store) == []
        assert sum("no signing key" in r.getMessage() for r in caplog.records) <= 1
        assert not (tmp_path / "certs").exists()
        written = issue_certificates(run, tmp_path / "certs", simulated=True, store=store)
        assert [p.name for p in written] == ["SN-000000.cert.json", "SN-000001.cert.json", "SN-000002.cert.json"]
        stored = store.load_certificates("R1")
    assert [d["serial"] for d in stored] == ["SN-000000", "SN-000001", "SN-000002"]
    for path, d in zip(written, stored, strict=True):
        on_disk = json.loads(path.read_text())
        assert on_disk == d and d["demo"] is True
        verify_certificate(on_disk, demo_key().public_bytes)
