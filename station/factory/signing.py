"""The certificate signing key (Ed25519): from the environment or a private file, like the product secret.

``IMUCAL_SIGNING_KEY`` holds the 32-byte private key as hex; ``IMUCAL_SIGNING_KEY_FILE``
names a file holding it as hex or as a PKCS#8 PEM (``station cert keygen`` writes one,
mode 0600). The file is refused when group or others can read it, exactly as the
product secret's (station/secret.py). Never from the command line, never logged.

Simulated runs without a configured key sign with the published demo key below,
and the certificate says ``"demo": true``; verification of a certificate that
does not say so is refused for that key, so a demo certificate can never pass
for a real one.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

from station.factory.errors import SigningKeyError
from station.secret import read_private_file

__all__ = [
    "DEMO_SIGNING_SEED",
    "ENV_KEY",
    "ENV_KEY_FILE",
    "SigningKey",
    "demo_key",
    "generate_key_file",
    "key_id",
    "load_public_key",
    "load_signing_key",
    "public_pem",
]

ENV_KEY = "IMUCAL_SIGNING_KEY"
ENV_KEY_FILE = "IMUCAL_SIGNING_KEY_FILE"

DEMO_SIGNING_SEED = hashlib.sha256(b"IMUCAL demo certificate signing key, not for production").digest()
"""The published demo key's private seed: anyone can sign with it, so it proves nothing."""


@dataclass(frozen=True)
class SigningKey:
    private: object
    """An Ed25519PrivateKey (typed loosely so this module imports cryptography lazily)."""
    demo: bool
    source: str
    """Where it came from, for messages (never the key itself)."""

    @property
    def public_bytes(self) -> bytes:
        from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

        return self.private.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)  # type: ignore[attr-defined, no-any-return]

    @property
    def key_id(self) -> str:
        return key_id(self.public_bytes)

    def sign(self, data: bytes) -> bytes:
        return self.private.sign(data)  # type: ignore[attr-defined, no-any-return]


def key_id(public_raw: bytes) -> str:
    """The first 16 hex digits of SHA-256 over the raw 32-byte public key."""
    return hashlib.sha256(public_raw).hexdigest()[:16]


def _from_seed(seed: bytes, demo: bool, source: str) -> SigningKey:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    return SigningKey(Ed25519PrivateKey.from_private_bytes(seed), demo, source)


def demo_key() -> SigningKey:
    return _from_seed(DEMO_SIGNING_SEED, True, "the published demo signing key")


def _parse(text: str, where: str) -> SigningKey:
    text = text.strip()
    if text.startswith("-----BEGIN"):
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
        from cryptography.hazmat.primitives.serialization import load_pem_private_key

        try:
            key = load_pem_private_key(text.encode(), password=None)
        except (ValueError, TypeError) as exc:
            raise SigningKeyError(f"{where}: not a usable PEM private key ({exc})") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise SigningKeyError(f"{where}: the PEM key is not an Ed25519 key")
        return SigningKey(key, False, where)
    return _from_seed(_hex32(text, where, "private"), False, where)


def _hex32(text: str, where: str, kind: str) -> bytes:
    """An Ed25519 key given as 64 hex digits (private seed or raw public key)."""
    try:
        raw = bytes.fromhex(text)
    except ValueError:
        raise SigningKeyError(f"{where}: an Ed25519 {kind} key is a PEM file or 64 hex digits") from None
    if len(raw) != 32:
        raise SigningKeyError(f"{where}: an Ed25519 {kind} key is 32 bytes (64 hex digits), got {len(raw)}")
    return raw


def load_signing_key(*, demo_fallback: bool = False) -> SigningKey | None:
    """IMUCAL_SIGNING_KEY, else IMUCAL_SIGNING_KEY_FILE, else the demo key (if allowed), else None.

    Raises SigningKeyError for a key that is configured but unusable (a file others can read).
    """
    value = os.environ.get(ENV_KEY)
    if value:
        return _parse(value, ENV_KEY)
    path = os.environ.get(ENV_KEY_FILE)
    if path:
        try:
            text = read_private_file(ENV_KEY_FILE, path)
        except SigningKeyError:
            raise
        except Exception as exc:  # SecurityError from the shared reader: same words, our type
            raise SigningKeyError(str(exc)) from None
        return _parse(text, f"{ENV_KEY_FILE}={path}")
    return demo_key() if demo_fallback else None


def load_public_key(path: str | os.PathLike[str]) -> bytes:
    """A public key file (PEM SubjectPublicKeyInfo, or 64 hex digits) as its raw 32 bytes."""
    p = Path(path)
    try:
        text = p.read_text(encoding="ascii", errors="replace").strip()
    except OSError as exc:
        raise SigningKeyError(f"{p}: cannot read public key: {exc.strerror}") from None
    if text.startswith("-----BEGIN"):
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
        from cryptography.hazmat.primitives.serialization import (
            Encoding,
            PublicFormat,
            load_pem_public_key,
        )

        try:
            key = load_pem_public_key(text.encode())
        except ValueError as exc:
            raise SigningKeyError(f"{p}: not a PEM public key ({exc})") from None
        if not isinstance(key, Ed25519PublicKey):
            raise SigningKeyError(f"{p}: the public key is not an Ed25519 key")
        return key.public_bytes(Encoding.Raw, PublicFormat.Raw)
    return _hex32(text, str(p), "public")


def public_pem(public_raw: bytes) -> str:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
    from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

    key = Ed25519PublicKey.from_public_bytes(public_raw)
    return key.public_bytes(Encoding.PEM, PublicFormat.SubjectPublicKeyInfo).decode("ascii")


def generate_key_file(path: str | os.PathLike[str]) -> SigningKey:
    """A new private key in a new file (PKCS#8 PEM, created 0600; an existing file is refused)."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from cryptography.hazmat.primitives.serialization import Encoding, NoEncryption, PrivateFormat

    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(Encoding.PEM, PrivateFormat.PKCS8, NoEncryption())
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise SigningKeyError(f"{path}: already exists; not overwriting a key") from None
    except OSError as exc:
        raise SigningKeyError(f"{path}: {exc.strerror}") from None
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    return SigningKey(key, False, str(path))
