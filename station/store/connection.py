"""Opening a station's SQLite database: the connection, its pragmas, its schema, its transactions.

Why here and not in the store: what a database must be before the first record is
written (WAL, ``synchronous=FULL``, the schema of this station's version, created or
migrated one version at a time) is decided once, at open, and a failure there closes
the connection and says what the file is. The store (station/store/sqlite.py) then
only writes and reads.
"""

from __future__ import annotations

import sqlite3
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from station.errors import RecordError
from station.store.backfill import backfill
from station.store.schema import MIGRATIONS, SCHEMA_SQL, SCHEMA_VERSION

__all__ = ["ensure_schema", "open_connection", "transaction"]


def open_connection(path: Path, *, readonly: bool, timeout_s: float) -> sqlite3.Connection:
    """A connection in autocommit mode (transactions are explicit) with its schema up to date.

    ``readonly`` opens an existing file without creating or migrating anything (reports).
    Raises RecordError when the file cannot be opened or is not a usable station database.
    """
    try:
        if readonly:
            if not path.exists():
                raise RecordError(f"{path}: no such database")
            uri = path.resolve().as_uri() + "?mode=ro"
            conn = sqlite3.connect(
                uri, uri=True, timeout=timeout_s, isolation_level=None, check_same_thread=False
            )
        else:
            conn = sqlite3.connect(
                path, timeout=timeout_s, isolation_level=None, check_same_thread=False
            )
    except (sqlite3.Error, OSError) as exc:
        raise RecordError(f"{path}: cannot open database: {exc}") from exc
    try:
        conn.execute(f"PRAGMA busy_timeout = {int(timeout_s * 1000)}")
        if not readonly:
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise RecordError(f"{path}: cannot use WAL journal (got {mode})")
            conn.execute("PRAGMA synchronous = FULL")
        ensure_schema(conn, path, readonly=readonly)
    except sqlite3.DatabaseError as exc:
        conn.close()
        raise RecordError(f"{path}: not a usable station database: {exc}") from exc
    except RecordError:
        conn.close()
        raise
    return conn


@contextmanager
def transaction(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """``BEGIN IMMEDIATE`` ... ``COMMIT``; any failure (an interrupt too) rolls back and re-raises."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield conn
        conn.execute("COMMIT")
    except BaseException:  # any failure, an interrupt too: roll back, re-raise
        if conn.in_transaction:
            try:
                conn.execute("ROLLBACK")
            except sqlite3.Error:
                pass
        raise


def _new_identity(conn: sqlite3.Connection) -> None:
    """This database's own UUID: the root of the factory's keys for its runs, boards and points."""
    conn.execute("INSERT OR IGNORE INTO meta (key, value) VALUES ('db_uuid', ?)", (uuid.uuid4().hex,))


def ensure_schema(conn: sqlite3.Connection, path: Path, *, readonly: bool) -> None:
    """Create the schema in an empty file, or migrate an older one, each version in its own
    transaction; refuse a newer schema, a foreign file, and (read-only) anything to change."""
    version = conn.execute("PRAGMA user_version").fetchone()[0]
    if version == SCHEMA_VERSION:
        return
    if version > SCHEMA_VERSION:
        raise RecordError(
            f"{path}: schema version {version} is newer than this station's"
            f" ({SCHEMA_VERSION}); use a newer station to read it"
        )
    tables = conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
    if version == 0 and tables == 0:
        if readonly:
            raise RecordError(f"{path}: empty database (no station schema)")
        with transaction(conn):
            for statement in SCHEMA_SQL.split(";"):
                if statement.strip():
                    conn.execute(statement)
            _new_identity(conn)
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        return
    if version < 1 or any(v not in MIGRATIONS for v in range(version + 1, SCHEMA_VERSION + 1)):
        raise RecordError(
            f"{path}: not a station database (schema version {version}, {tables} objects)"
        )
    if readonly:
        raise RecordError(
            f"{path}: schema version {version} is older than this station's"
            f" ({SCHEMA_VERSION}); open it once read-write to migrate it"
        )
    for target in range(version + 1, SCHEMA_VERSION + 1):
        with transaction(conn):
            for statement in MIGRATIONS[target]:
                conn.execute(statement)
            if target == 3:
                _new_identity(conn)
                backfill(conn)
            conn.execute(f"PRAGMA user_version = {target}")
