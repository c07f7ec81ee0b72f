"""Errors of the factory's central store (PostgreSQL), under the station's own tree::

    RecordError (station/errors.py)
     +-- CentralError               the central database refused or failed an operation
          +-- CentralUnavailableError   the server is away (network, restart): retry later
          +-- CentralSchemaError        its schema is newer than this station's: update the station
    CredentialsError (station/errors.py, a ConfigError): a central URL carries a password

Why the split: a sync worker retries an unavailable server with backoff for as
long as it takes, but a newer schema or a refused credential will not get better
by waiting, so those stop the worker and say what to do.
"""

from __future__ import annotations

from station.errors import CredentialsError, RecordError

__all__ = ["CentralError", "CentralSchemaError", "CentralUnavailableError", "CredentialsError"]


class CentralError(RecordError):
    """The central database refused or failed an operation."""


class CentralUnavailableError(CentralError):
    """The central server cannot be reached or went away mid-transaction; nothing was half-applied."""


class CentralSchemaError(CentralError):
    """The central schema is newer than this station's (or cannot be migrated)."""
