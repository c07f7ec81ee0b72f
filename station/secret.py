"""The product secret for SecurityAccess: from the environment or a private file.

Never from the command line (it would sit in shell history and `ps`), never
logged, never in a record or export. A file must not be readable by group or
others, like an ssh key.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from station.errors import SecurityError

ENV_HEX = "IMUCAL_SECRET"
ENV_FILE = "IMUCAL_SECRET_FILE"


def _parse_hex(text: str, where: str) -> bytes:
    try:
        secret = bytes.fromhex(text.strip())
    except ValueError:
        raise SecurityError(f"{where}: the product secret must be hex") from None
    if len(secret) < 16:
        raise SecurityError(f"{where}: the product secret must be at least 16 bytes")
    return secret


def read_private_file(env_name: str, path: str) -> str:
    """The text of a key file named by `env_name`, refused when group or others may read it.

    Shared by every secret the station reads from a file (the product secret, the
    certificate signing key), so each refuses the same way with the same advice.
    """
    p = Path(path)
    try:
        mode = p.stat().st_mode
    except OSError as exc:
        raise SecurityError(f"{env_name}={path}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SecurityError(
            f"{env_name}={path}: readable by group or others (mode {stat.S_IMODE(mode):o});"
            " run chmod 600"
        )
    try:
        return p.read_text(encoding="ascii", errors="replace")
    except OSError as exc:
        raise SecurityError(f"{env_name}={path}: {exc.strerror}") from None


def load_secret(fallback: bytes | None = None) -> bytes:
    """IMUCAL_SECRET (hex), else IMUCAL_SECRET_FILE (hex, mode 0600 or stricter), else fallback."""
    value = os.environ.get(ENV_HEX)
    if value:
        return _parse_hex(value, ENV_HEX)
    path = os.environ.get(ENV_FILE)
    if path:
        return _parse_hex(read_private_file(ENV_FILE, path), path)
    if fallback is not None:
        return fallback
    raise SecurityError(
        f"no product secret: set {ENV_HEX} (hex) or {ENV_FILE} (a file readable only by you)"
    )
