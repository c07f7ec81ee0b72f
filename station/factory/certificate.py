"""Signed calibration certificates: one JSON file per board written and verified, Ed25519-signed.

What it binds: the board (UID, serial, firmware), the NVM record as proven on
the board (its CRC-32, sequence and slot), the fit (every slope, intercept,
residual and jump with its unit), the limits it was judged against and their
hash, the station, operator, lot and run, the software version and the time.

What is signed, exactly: the certificate object without its ``signature``
member, serialised with the JSON Canonicalization Scheme (RFC 8785): object
members sorted by the UTF-16 code units of their names, no whitespace, strings
as JSON.stringify writes them (UTF-8, only ``"``, ``\\`` and control characters
escaped, ``\\u00xx`` in lower case), numbers as ECMAScript's Number.toString
(shortest round-trip digits; ``1e-7``, ``0.000001``, ``1e+21``; integers without
a fraction), ``true``/``false``/``null``. Any language with a JCS library can
check a certificate; :func:`canonical_json` is this station's implementation.

Why per-field digests as well: a signature only says *that* something changed.
``digests`` (signed with the rest) holds the first 16 hex digits of SHA-256 over
the canonical form of every leaf (a dotted path such as ``nvm.crc32``; a list is
one leaf), so a verifier that finds the signature broken names the field that no
longer matches.
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import math
import uuid
from collections.abc import Iterator, Mapping
from datetime import UTC, datetime
from decimal import Decimal
from pathlib import Path
from typing import Any

from firmware_protocol.nvm import record_crc
from station.factory.errors import CertificateError, SigningKeyError, TamperedError, WrongKeyError
from station.factory.signing import SigningKey, demo_key, key_id, load_signing_key
from station.model import BoardResult, Outcome, RunInfo, RunResult
from station.store.codec import strict

__all__ = [
    "FORMAT",
    "build_certificate",
    "canonical_json",
    "eligible",
    "issue_certificates",
    "leaves",
    "verify_certificate",
]

log = logging.getLogger(__name__)

FORMAT = "imucal-certificate/1"
CERT_NAMESPACE = uuid.UUID("8d3b2f0e-6a54-4c3e-9b7d-1f2a3c4d5e6f")
DEMO_NOTICE = ("DEMO certificate: signed with the published demo key of simulated runs;"
               " it proves nothing about a real board")
_UNSIGNED = ("signature",)
_NOT_DIGESTED = ("signature", "digests")

_warned_no_key = False


# --------------------------------------------------------------------------- canonical JSON


def _number(x: float) -> str:
    """ECMAScript Number::toString of a finite double (RFC 8785 §3.2.2.3)."""
    if not math.isfinite(x):
        raise CertificateError(f"a certificate holds no NaN or infinity (got {x!r})")
    if x == 0:
        return "0"
    if x < 0:
        return "-" + _number(-x)
    d = Decimal(repr(x)).normalize()
    _, digits, exponent = d.as_tuple()
    s = "".join(str(g) for g in digits)
    k = len(s)
    n = int(exponent) + k
    if k <= n <= 21:
        return s + "0" * (n - k)
    if 0 < n <= 21:
        return s[:n] + "." + s[n:]
    if -6 < n <= 0:
        return "0." + "0" * (-n) + s
    e = n - 1
    mantissa = s if k == 1 else s[0] + "." + s[1:]
    return f"{mantissa}e{'+' if e >= 0 else '-'}{abs(e)}"


def _write(value: Any, out: list[str]) -> None:
    if value is None:
        out.append("null")
    elif value is True:
        out.append("true")
    elif value is False:
        out.append("false")
    elif isinstance(value, int):
        out.append(str(value))
    elif isinstance(value, float):
        out.append(_number(value))
    elif isinstance(value, str):
        out.append(json.dumps(value, ensure_ascii=False))
    elif isinstance(value, list | tuple):
        out.append("[")
        for i, v in enumerate(value):
            if i:
                out.append(",")
            _write(v, out)
        out.append("]")
    elif isinstance(value, Mapping):
        out.append("{")
        for i, k in enumerate(sorted(value, key=lambda k: str(k).encode("utf-16-be"))):
            if not isinstance(k, str):
                raise CertificateError(f"object member names must be strings (got {k!r})")
            if i:
                out.append(",")
            out.append(json.dumps(k, ensure_ascii=False))
            out.append(":")
            _write(value[k], out)
        out.append("}")
    else:
        raise CertificateError(f"not a JSON value: {type(value).__name__}")


def canonical_json(value: Any) -> bytes:
    """RFC 8785 (JCS) serialisation, UTF-8: the bytes a certificate's signature covers."""
    out: list[str] = []
    _write(value, out)
    return "".join(out).encode("utf-8")


def leaves(doc: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted path, value) of every leaf of a certificate, the signature and digests left out."""
    for k in sorted(doc):
        if not prefix and k in _NOT_DIGESTED:
            continue
        v = doc[k]
        path = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            yield from leaves(v, path + ".")
        else:
            yield path, v


def _digest(value: Any) -> str:
    try:
        return hashlib.sha256(canonical_json(value)).hexdigest()[:16]
    except CertificateError:
        return "not-json"


def signed_bytes(doc: Mapping[str, Any]) -> bytes:
    return canonical_json({k: v for k, v in doc.items() if k not in _UNSIGNED})


# --------------------------------------------------------------------------- issuing


def eligible(b: BoardResult) -> bool:
    """A certificate is issued for a board that passed and whose write was proven."""
    return (b.outcome == Outcome.PASS and b.nvm.written and b.nvm.verified and bool(b.nvm.record_hex)
            and b.nvm.sequence is not None and bool(b.uid))


def _fit(b: BoardResult) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, s in sorted(b.sensors.items()):
        out[name] = strict({
            "unit": s.unit,
            "low": {"slope": list(s.low.slope or ()), "intercept": list(s.low.intercept or ()), "n": s.low.n},
            "high": {"slope": list(s.high.slope or ()), "intercept": list(s.high.intercept or ()),
                     "n": s.high.n},
            "residual_rms": s.residual_rms,
            "residual_max": s.residual_max,
            "jump": list(s.jump or ()),
        })
    return out


def build_certificate(info: RunInfo, b: BoardResult, key: SigningKey, *, issued: str | None = None) -> dict[str, Any]:
    """The signed certificate of one board (raises CertificateError for a board not eligible)."""
    if not eligible(b):
        raise CertificateError(f"board {b.board}: no certificate: not a PASS with a proven NVM write")
    assert b.nvm.record_hex is not None and b.nvm.sequence is not None
    crc = record_crc(bytes.fromhex(b.nvm.record_hex))
    issued = issued or datetime.now(UTC).isoformat(timespec="seconds")
    doc: dict[str, Any] = {
        "format": FORMAT,
        "cert_id": str(uuid.uuid5(CERT_NAMESPACE, f"{b.uid}/{crc:08x}/{b.nvm.sequence}/{info.run_id}/{b.board}")),
        "demo": key.demo,
        "issued": issued,
        "key_id": key.key_id,
        "uid": b.uid,
        "serial": b.serial,
        "firmware": b.firmware,
        "board": b.board,
        "nvm": {"crc32": f"{crc:08x}", "sequence": int(b.nvm.sequence), "slot": b.nvm.slot},
        "fit": _fit(b),
        "limits": strict(info.limits),
        "limits_hash": info.limits_hash,
        "station_id": info.station_id,
        "operator": info.operator,
        "lot": info.lot,
        "run_id": info.run_id,
        "software": {"version": info.software_version, "git_describe": info.git_describe},
    }
    if key.demo:
        doc["notice"] = DEMO_NOTICE
    doc["digests"] = {path: _digest(v) for path, v in leaves(doc)}
    doc["signature"] = {"algorithm": "Ed25519",
                        "value": base64.b64encode(key.sign(signed_bytes(doc))).decode("ascii")}
    return doc


def cert_filename(b: BoardResult) -> str:
    name = (b.serial or b.uid or f"board{b.board}").replace("/", "_")
    return f"{name}.cert.json"


def issue_certificates(run: RunResult, directory: Path, *, simulated: bool, store: Any = None) -> list[Path]:
    """One file per eligible board (atomic write), kept in the store too (so it syncs).

    No key configured: none, said once in the log. Never raises into the batch.
    """
    global _warned_no_key
    boards = [b for b in run.boards if eligible(b)]
    if not boards:
        return []
    try:
        key = load_signing_key(demo_fallback=simulated)
    except SigningKeyError as exc:
        log.error("certificates: %s; no certificates issued", exc)
        return []
    if key is None:
        if not _warned_no_key:
            log.warning("certificates: no signing key (set IMUCAL_SIGNING_KEY or IMUCAL_SIGNING_KEY_FILE,"
                        " a file readable only by you; `station cert keygen FILE` makes one);"
                        " no certificates are issued")
            _warned_no_key = True
        return []
    from station.outputs.exports import atomic_write_text

    written: list[Path] = []
    for b in boards:
        try:
            doc = build_certificate(run.info, b, key)
            path = atomic_write_text(directory / cert_filename(b), json.dumps(doc, indent=1, ensure_ascii=False) + "\n")
            written.append(path)
        except (CertificateError, OSError, ValueError) as exc:
            log.error("certificate for board %d: %s", b.board, exc)
            continue
        except Exception as exc:  # noqa: BLE001 - a certificate never fails the run
            log.error("certificate for board %d: %s: %s", b.board, type(exc).__name__, exc)
            continue
        if store is not None:
            try:
                store.save_certificate(run.info.run_id, b.board, doc)
            except Exception as exc:  # noqa: BLE001 - spooled by the store; the file exists
                log.error("certificate for board %d not stored: %s", b.board, exc)
    if written:
        log.info("certificates: %d issued in %s%s", len(written), directory,
                 " (DEMO key: simulated run)" if key.demo else f" (key {key.key_id})")
    return written


# --------------------------------------------------------------------------- verifying


def changed_fields(doc: Mapping[str, Any]) -> tuple[str, ...]:
    """Leaves that no longer match their signed digests, and leaves missing or added."""
    digests = doc.get("digests")
    if not isinstance(digests, Mapping):
        return ("digests",)
    present = dict(leaves(doc))
    out = [p for p, v in present.items() if p in digests and digests[p] != _digest(v)]
    out += [f"{p} (added)" for p in present if p not in digests]
    out += [f"{p} (missing)" for p in digests if p not in present]
    return tuple(out)


def verify_certificate(doc: Any, public_raw: bytes) -> None:
    """Return for a certificate signed by `public_raw`; raise naming what is wrong otherwise.

    TamperedError names the field(s); WrongKeyError says the key differs; a
    certificate signed with the demo key must say ``"demo": true``.
    """
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    if isinstance(doc, Mapping) and doc.get("format") != FORMAT and "digests" in doc and "signature" in doc:
        raise TamperedError(f"field 'format' is {doc.get('format')!r}, expected {FORMAT!r}", ("format",))
    if not isinstance(doc, Mapping) or doc.get("format") != FORMAT:
        raise CertificateError(f"not an imucal certificate (format {doc.get('format') if isinstance(doc, Mapping) else None!r},"
                               f" expected {FORMAT!r})")
    sig = doc.get("signature")
    if not isinstance(sig, Mapping) or sig.get("algorithm") != "Ed25519" or not isinstance(sig.get("value"), str):
        raise TamperedError("field 'signature' is missing or not an Ed25519 signature", ("signature",))
    try:
        raw_sig = base64.b64decode(sig["value"], validate=True)
    except ValueError:
        raise TamperedError("field 'signature' is not base64", ("signature",)) from None
    given = key_id(public_raw)
    try:
        Ed25519PublicKey.from_public_bytes(public_raw).verify(raw_sig, signed_bytes(doc))
        valid = True
    except (InvalidSignature, CertificateError, ValueError):
        valid = False
    if valid:
        if doc.get("key_id") != given:
            raise TamperedError(f"field 'key_id' is {doc.get('key_id')!r}, the signing key is {given}", ("key_id",))
        if public_raw == demo_key().public_bytes and doc.get("demo") is not True:
            raise TamperedError("signed with the published demo key but not labelled demo", ("demo",))
        return
    changed = changed_fields(doc)
    if changed:
        raise TamperedError("the signature does not match: field(s) that differ from what was signed: "
                            + ", ".join(changed), changed)
    if doc.get("key_id") != given:
        raise WrongKeyError(f"signed by key {doc.get('key_id')}, not by the key given ({given})")
    raise TamperedError("the signature does not match the certificate (field 'signature' or 'digests' altered)",
                        ("signature",))
