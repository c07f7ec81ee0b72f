"""Exceptions of the chamber drivers (station/chamber/) and of their settings.

Why here, in the errors layer beside station/errors.py: the ``[chamber]`` settings
(station/config_chamber.py) raise them too, and the configuration must not import upward from
the drivers; station.chamber re-exports the tree for the drivers' callers.

The station reacts to a chamber problem by category, so the tree is small::

    ChamberError                 (a StationError)
     +-- ChamberConfigError      a bad URL or setting; names the key (also a station ConfigError)
     +-- ChamberLinkError        the chamber cannot be reached; ``available`` is False
     |    +-- ChamberTimeout         no (complete) answer within the timeout
     +-- ChamberProtocolError    an answer that makes no sense (garbage, NaN, wrong units)
     +-- ChamberRefused          the chamber answered "no" (a Modbus exception, a write not taken)
     +-- ChamberLimitError       the station's own guard band refused (range, rate)
     +-- ChamberUnsupported      this chamber cannot do that (no ramp rate, no run/stop)
     +-- OperatorError           manual mode: the front end's callback failed

Standard co-bases, as in station/errors.py (python-can's ``CanTimeoutError(..., TimeoutError)``):
``ChamberLinkError`` is also a :class:`ConnectionError` and ``ChamberTimeout`` also a
:class:`TimeoutError`, so code that knows only the standard library catches them sensibly.

A link error or a timeout means "pause the plan and call ``reconnect()``"; a protocol
error also marks the chamber unavailable (a chamber that answers nonsense cannot be
commanded); a refusal or a limit error is an answer about one command, and the chamber
stays available. Every message names what was asked and what came back.
"""

from __future__ import annotations

from station.errors import ConfigError, StationError


class ChamberError(StationError):
    """Base of every error the chamber drivers raise on purpose."""


class ChamberConfigError(ChamberError, ConfigError):
    """A chamber URL or setting cannot be used; ``key`` names it (``chamber.url``, ``unit``)."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


class ChamberLinkError(ChamberError, ConnectionError):
    """The chamber could not be reached or the connection was lost (after bounded retries)."""


class ChamberTimeout(ChamberLinkError, TimeoutError):
    """No complete answer within ``timeout_s``; the connection is dropped so a late answer
    cannot be taken for the answer to the next request."""

    def __init__(self, message: str, timeout_s: float) -> None:
        super().__init__(message)
        self.timeout_s = timeout_s


class ChamberProtocolError(ChamberError):
    """An answer that does not parse or is outside any chamber's domain; ``answer`` is its repr."""

    def __init__(self, message: str, answer: str | None = None) -> None:
        super().__init__(message)
        self.answer = answer


class ChamberRefused(ChamberError):
    """The chamber refused a request; ``code`` is its code (a Modbus exception code) if any."""

    def __init__(self, message: str, code: int | None = None) -> None:
        super().__init__(message)
        self.code = code


class ChamberLimitError(ChamberError):
    """The station refused to command what its configured guard band forbids."""


class ChamberUnsupported(ChamberError):
    """The driver or the configured map has no way to do this (e.g. no ramp-rate register)."""


class OperatorError(ChamberError):
    """Manual mode: the operator prompt or the air-temperature callback failed."""
