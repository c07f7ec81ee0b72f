"""Errors of the factory features (sync, screening, certificates), under the station's tree::

    StationError (station/errors.py)
     +-- CertificateError        a certificate that cannot be read, issued or trusted
          +-- TamperedError        the signature does not match: names the field(s) that changed
          +-- WrongKeyError        signed by another key than the one given
    SecurityError (station/errors.py)
     +-- SigningKeyError         no usable signing key (missing, unreadable, readable by others)

The central store's own errors (unavailable, newer schema) are in station/store/errors.py.
"""

from __future__ import annotations

from station.errors import SecurityError, StationError

__all__ = ["CertificateError", "SigningKeyError", "TamperedError", "WrongKeyError"]


class CertificateError(StationError):
    """A certificate file that is not one, or cannot be verified at all."""


class TamperedError(CertificateError):
    """The signature does not match the document; ``fields`` are the ones found changed."""

    def __init__(self, message: str, fields: tuple[str, ...]) -> None:
        super().__init__(message)
        self.fields = fields


class WrongKeyError(CertificateError):
    """The certificate was signed by another key than the one it is checked against."""


class SigningKeyError(SecurityError):
    """The signing key is missing, malformed, or in a file others can read."""
