"""`station cert verify|pubkey|keygen`: check a calibration certificate, publish or make the key.

Exit codes of `verify`: 0 a good certificate · 1 altered (names the field) ·
2 usage: unreadable file, not a certificate, no key to check against ·
3 signed by another key than the one given.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from station.errors import InputError
from station.factory.certificate import verify_certificate
from station.factory.errors import CertificateError, SigningKeyError, TamperedError, WrongKeyError
from station.factory.signing import (
    demo_key,
    generate_key_file,
    key_id,
    load_public_key,
    load_signing_key,
    public_pem,
)
from station.model import ExitCode

__all__ = ["register"]


def _verify(args: argparse.Namespace) -> int:
    try:
        with open(args.file, encoding="utf-8") as f:
            doc = json.load(f)
    except OSError as exc:
        raise InputError(f"{args.file}: {exc.strerror}") from None
    except ValueError as exc:
        raise InputError(f"{args.file}: not JSON ({exc})") from None
    demo = isinstance(doc, dict) and doc.get("demo") is True
    if args.pubkey:
        try:
            public, source = load_public_key(args.pubkey), args.pubkey
        except SigningKeyError as exc:
            raise InputError(str(exc)) from None
    else:
        key = load_signing_key()
        if key is not None:
            public, source = key.public_bytes, key.source
        elif demo:
            public, source = demo_key().public_bytes, "the published demo key"
        else:
            raise InputError("no key to check against: give --pubkey FILE (the station's public key,"
                             " from `station cert pubkey`)")
    try:
        verify_certificate(doc, public)
    except TamperedError as exc:
        sys.stdout.write(f"{args.file}: INVALID: {exc}\n")
        return int(ExitCode.FAIL)
    except WrongKeyError as exc:
        sys.stdout.write(f"{args.file}: REFUSED: {exc} ({source})\n")
        return int(ExitCode.STATION)
    except CertificateError as exc:
        raise InputError(f"{args.file}: {exc}") from None
    nvm = doc["nvm"]
    sys.stdout.write(
        f"{args.file}: valid{' DEMO' if demo else ''} certificate {doc['cert_id']}: serial {doc['serial']}"
        f" uid {doc['uid']}, NVM seq {nvm['sequence']} crc32 {nvm['crc32']}, lot {doc['lot'] or '-'},"
        f" station {doc['station_id']}, issued {doc['issued']}, signed by key {key_id(public)}\n")
    if demo:
        sys.stdout.write("note: signed with the published demo key of simulated runs: it proves nothing\n")
    return int(ExitCode.OK)


def _pubkey(args: argparse.Namespace) -> int:
    key = demo_key() if args.demo else load_signing_key()
    if key is None:
        raise InputError("no signing key: set IMUCAL_SIGNING_KEY or IMUCAL_SIGNING_KEY_FILE")
    sys.stdout.write(public_pem(key.public_bytes))
    sys.stderr.write(f"key id {key.key_id}\n")
    return 0


def _keygen(args: argparse.Namespace) -> int:
    key = generate_key_file(args.file)
    sys.stdout.write(public_pem(key.public_bytes))
    sys.stderr.write(f"wrote {args.file} (mode 600), key id {key.key_id}; the public key is above:"
                     f" set IMUCAL_SIGNING_KEY_FILE={args.file} on the station\n")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("cert", help="verify a calibration certificate; show or make the signing key")
    cs = p.add_subparsers(dest="cert_command", required=True)
    v = cs.add_parser("verify", help="check a certificate's signature and name any altered field")
    v.add_argument("file", help="a .cert.json file")
    v.add_argument("--pubkey", metavar="F", help="the signer's public key (PEM or hex); default:"
                   " the configured signing key's, or the demo key for a demo certificate")
    v.set_defaults(func=_verify)
    k = cs.add_parser("pubkey", help="print the configured signing key's public key (PEM)")
    k.add_argument("--demo", action="store_true", help="the published demo key's instead")
    k.set_defaults(func=_pubkey)
    g = cs.add_parser("keygen", help="write a new signing key file (mode 600) and print its public key")
    g.add_argument("file")
    g.set_defaults(func=_keygen)
