"""Exceptions of the station.

Callers (CLI, TUI, scripts) map these to exit codes and operator messages::

    StationError
     +-- ConfigError          bad config file or option: names the key (and line)   -> exit 2
     |    +-- CredentialsError    a credential where it must not be (a password in a URL)
     +-- InputError           a bad input file (CSV of points): names file, line, column -> exit 2
     +-- TransportError       a port or bus that cannot be opened or vanished     -> exit 3
     +-- DeviceError          a board that answered wrongly or not at all
     |    +-- ServiceError        a negative response or a timeout of one service
     |    |    +-- LinkNoiseError      a transfer's retry budget spent on a damaged link
     |    |    +-- ResponseTimeoutError  no answer at all within the service's attempts
     |    +-- SecurityError       unlock refused, lockout, or no product secret
     |    +-- VerificationError   the NVM write could not be proven
     +-- RecordError          the result database or an export could not be written

Standard co-bases (python-can's ``CanTimeoutError(..., TimeoutError)`` style), so
code that knows only the standard library still catches them sensibly:
``ConfigError`` is also :class:`firmware_protocol.errors.ConfigError` (the one
base of every configuration error, the mocks' included), ``TransportError`` is
also a :class:`ConnectionError`, ``ResponseTimeoutError`` also a :class:`TimeoutError`.
"""

from __future__ import annotations

from firmware_protocol.errors import ConfigError as BaseConfigError

__all__ = [
    "BaseConfigError",
    "ConfigError",
    "CredentialsError",
    "DeviceError",
    "InputError",
    "LinkNoiseError",
    "RecordError",
    "ResponseTimeoutError",
    "SecurityError",
    "ServiceError",
    "StationError",
    "TransportError",
    "VerificationError",
]


class StationError(Exception):
    """Base of every error the station raises on purpose."""


class ConfigError(StationError, BaseConfigError):
    """A configuration value is unknown, missing or out of range."""


class CredentialsError(ConfigError):
    """A credential was given where it must not be (a URL, the command line): it says where it goes."""


class InputError(StationError):
    """An input file cannot be used; the message names file, line and column."""


class TransportError(StationError, ConnectionError):
    """A serial port or CAN bus could not be opened or stopped working."""


class DeviceError(StationError):
    """A board did not behave as SPEC.md requires."""


class ServiceError(DeviceError):
    """One UDS service was refused (negative response) or timed out."""

    def __init__(self, message: str, nrc: int | None = None) -> None:
        super().__init__(message)
        self.nrc = nrc


class LinkNoiseError(ServiceError):
    """A request or segmented transfer used up its retry budget on a link that damages
    frames; the message carries the measured rate ("link too noisy: 23 % of frames
    failed CRC ..."). Nothing was written wrong: a segment is only ever accepted whole
    and checked, and a record is staged only after the board's own checks."""

    def __init__(self, message: str, rate: float, nrc: int | None = None, attempts: int = 1) -> None:
        super().__init__(message, nrc)
        self.rate = rate
        self.attempts = attempts
        """Requests it measured the rate over: 1 for a request that may not be repeated
        (a key, a commit), which measures one answer, not the link."""


class ResponseTimeoutError(ServiceError, TimeoutError):
    """A service got no answer at all, attempt after attempt (silence, not damage)."""


class SecurityError(DeviceError):
    """SecurityAccess failed, the board is locked out, or no secret is configured."""


class VerificationError(DeviceError):
    """A step of the NVM proof (readback, CRC, sequence, post-reset) failed."""


class RecordError(StationError):
    """The result record could not be stored or exported."""


class JournalConflict(RecordError):
    """A point differs from the one already journaled under its key: two estimators disagree
    about history. Refused on its merits (not spooled); the other boards' points of the same
    write are journaled all the same."""
