"""The factory database's URL: checked for credentials, and masked in every message.

At the bottom of the layers (config validates `[records] central` with it, the
central store connects with it), so it imports nothing of the station but errors.

Why a password in a URL is refused rather than masked: a URL lives in the
station's TOML (copied between stations, recorded in every run's configuration
and so in the database and its exports) and on command lines (shell history,
``ps``). libpq already reads the password from where it belongs -- PGPASSWORD,
a PGPASSFILE or ~/.pgpass line, a service file named by PGSERVICE -- so the
station never needs to see it, and never prints it.
"""

from __future__ import annotations

import os
import re
from urllib.parse import parse_qsl, urlsplit, urlunsplit

from station.errors import ConfigError, CredentialsError

__all__ = ["WHERE_PASSWORDS_GO", "check_central_url", "is_central_url", "mask_url", "scrub"]

SCHEMES = ("postgresql", "postgres")

WHERE_PASSWORDS_GO = (
    "put the password in PGPASSWORD, in a PGPASSFILE or ~/.pgpass line"
    " (host:port:database:user:password, chmod 600), or in a service file (PGSERVICE,"
    " ~/.pg_service.conf)"
)


def is_central_url(text: str) -> bool:
    """A PostgreSQL URL (``postgresql://`` or ``postgres://``) rather than a file path."""
    return text.split("://", 1)[0].lower() in SCHEMES and "://" in text


def mask_url(url: str) -> str:
    """The URL with any password replaced by ``***`` (in the authority and in the query)."""
    try:
        parts = urlsplit(url)
    except ValueError:
        return "<unparseable URL>"
    netloc = parts.netloc
    if "@" in netloc:
        userinfo, host = netloc.rsplit("@", 1)
        if ":" in userinfo:
            userinfo = userinfo.split(":", 1)[0] + ":***"
        netloc = f"{userinfo}@{host}"
    query = re.sub(r"(?i)(^|&)(password)=[^&]*", r"\1\2=***", parts.query)
    return urlunsplit((parts.scheme, netloc, parts.path, query, parts.fragment))


def check_central_url(url: str, where: str = "central URL") -> str:
    """The URL, if it is a PostgreSQL URL without a password; else a clear refusal.

    Raises CredentialsError (a ConfigError) for a password, ConfigError for anything else.
    """
    if not is_central_url(url):
        raise ConfigError(f"{where}: expected postgresql://[user@]host[:port]/database, got {mask_url(url)!r}")
    try:
        parts = urlsplit(url)
        query = parse_qsl(parts.query, keep_blank_values=True)
        has_password = parts.password is not None or any(k.lower() == "password" for k, _ in query)
    except ValueError as exc:
        raise ConfigError(f"{where}: not a valid URL ({exc})") from None
    if has_password:
        raise CredentialsError(
            f"{where} {mask_url(url)} contains a password; remove it and {WHERE_PASSWORDS_GO}:"
            " a URL is copied into configurations, records and shell history"
        )
    try:
        from psycopg.conninfo import conninfo_to_dict

        conninfo_to_dict(url)
    except Exception as exc:  # noqa: BLE001 - psycopg's ProgrammingError, named below
        raise ConfigError(f"{where}: libpq cannot parse {mask_url(url)}: {scrub(str(exc))}") from None
    return url


def scrub(text: str) -> str:
    """A message made safe to log: URL passwords masked, the PGPASSWORD value removed."""
    out = re.sub(r"(?i)(postgres(?:ql)?://[^\s:@/]*):[^@\s/]*@", r"\1:***@", text)
    out = re.sub(r"(?i)(password\s*=\s*)('[^']*'|\S+)", r"\1***", out)
    secret = os.environ.get("PGPASSWORD")
    if secret:
        out = out.replace(secret, "***")
    return out
