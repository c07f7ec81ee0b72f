"""The outbox: every operation the station journaled, in order, waiting for the factory.

Why rows of the station's own SQLite database: the store's write path
(station/store/writer.py) inserts the operation's row here in the same transaction that applies it (and a spool
replay does the same with the spool line's id), so a record can never be
journaled without being queued, and a crash can neither lose nor duplicate a
queued operation. Each row carries a stable UUID (the factory's idempotency
key), the operation's name, its JSON arguments exactly as they were applied,
and a CRC-32 of the three: a row damaged on disk is recognised and refused by
name instead of being sent.

The sync (station/factory/sync.py) reads the rows after the position a central
database last acknowledged, applies them there, and only then advances that
position here, so it can be interrupted anywhere and resumed.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from station.errors import RecordError
from station.store.schema import SCHEMA_VERSION

__all__ = [
    "KNOWN_OPS",
    "CorruptRow",
    "Outbox",
    "OutboxRow",
    "enqueue",
    "row_crc",
]

KNOWN_OPS = frozenset({
    "start_run", "add_board", "journal_points", "set_step", "log_event", "save_nvm",
    "save_result", "end_run", "set_paths", "save_certificate",
})
"""Every operation a station writes (station/store/ops.py `OPS`) and the factory applies."""


def row_crc(op_id: str, op: str, args: str) -> int:
    """CRC-32 of one outbox row: catches a row damaged on disk or edited by hand."""
    return zlib.crc32(f"{op_id}\n{op}\n{args}".encode())


def enqueue(conn: sqlite3.Connection, op_id: str, op: str, args: str, at_ns: int) -> None:
    """Queue one operation; call inside the transaction that applies it."""
    conn.execute(
        "INSERT INTO outbox (op_id, op, args, at_ns, crc) VALUES (?,?,?,?,?)",
        (op_id, op, args, at_ns, row_crc(op_id, op, args)),
    )


@dataclass(frozen=True)
class OutboxRow:
    """One queued operation, checked: what a central store applies."""

    seq: int
    op_id: str
    op: str
    args: Mapping[str, Any]
    at_ns: int


@dataclass(frozen=True)
class CorruptRow:
    """A queued row that failed its checks: refused by name, never sent."""

    seq: int
    op_id: str
    op: str
    reason: str

    def describe(self) -> str:
        return f"outbox row {self.seq} (op {self.op or '?'}, id {self.op_id or '?'}): {self.reason}"


def _check(seq: int, op_id: Any, op: Any, args: Any, crc: Any) -> OutboxRow | CorruptRow:
    sid, sop = str(op_id or ""), str(op or "")
    if not isinstance(args, str) or not isinstance(op_id, str) or not isinstance(op, str):
        return CorruptRow(seq, sid, sop, "a column holds the wrong type")
    actual = row_crc(op_id, op, args)
    if crc != actual:
        return CorruptRow(seq, sid, sop, f"CRC-32 is {actual:08x}, the row says {int(crc or 0):08x}:"
                          " the row was damaged or edited")
    if len(op_id) != 32 or any(c not in "0123456789abcdef" for c in op_id):
        return CorruptRow(seq, sid, sop, "the operation id is not a UUID")
    if op not in KNOWN_OPS:
        return CorruptRow(seq, sid, sop, f"unknown operation {op!r}")
    try:
        parsed = json.loads(args)
    except ValueError as exc:
        return CorruptRow(seq, sid, sop, f"arguments are not JSON ({exc})")
    if not isinstance(parsed, dict):
        return CorruptRow(seq, sid, sop, "arguments are not a JSON object")
    return OutboxRow(seq, op_id, op, parsed, 0)


class Outbox:
    """A station database's outbox and sync positions, through a connection of its own.

    Why its own connection: the sync worker reads while the run writes, and SQLite in
    WAL mode lets one reader and one writer proceed at once; the run never waits for
    a sync (the position update is one tiny transaction).
    """

    def __init__(self, path: str | os.PathLike[str], *, timeout_s: float = 5.0) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordError(f"{self.path}: no such database")
        try:
            self._conn = sqlite3.connect(self.path, timeout=timeout_s, isolation_level=None,
                                         check_same_thread=False)
            self._conn.execute(f"PRAGMA busy_timeout = {int(timeout_s * 1000)}")
            version = self._conn.execute("PRAGMA user_version").fetchone()[0]
        except sqlite3.Error as exc:
            raise RecordError(f"{self.path}: cannot open database: {exc}") from exc
        if version != SCHEMA_VERSION:
            self._conn.close()
            raise RecordError(
                f"{self.path}: schema version {version}, this station's is {SCHEMA_VERSION};"
                " open it once with the station (RecordStore) to migrate it"
            )
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self) -> Outbox:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _q(self, sql: str, params: Iterable[Any] = ()) -> list[Any]:
        with self._lock:
            try:
                return self._conn.execute(sql, tuple(params)).fetchall()
            except sqlite3.Error as exc:
                raise RecordError(f"{self.path}: outbox read failed: {exc}") from exc

    def db_uuid(self) -> str:
        rows = self._q("SELECT value FROM meta WHERE key='db_uuid'")
        if not rows:
            raise RecordError(f"{self.path}: no db_uuid in meta: not a station database")
        return str(rows[0][0])

    def station_id(self) -> str:
        """The station id of the latest run (what the factory shows this source as)."""
        rows = self._q("SELECT station_id FROM runs ORDER BY rowid DESC LIMIT 1")
        return str(rows[0][0]) if rows else ""

    def last_seq(self) -> int:
        return int(self._q("SELECT COALESCE(MAX(seq), 0) FROM outbox")[0][0])

    def position(self, central: str) -> int:
        rows = self._q("SELECT seq FROM sync_position WHERE central=?", (central,))
        return int(rows[0][0]) if rows else 0

    def position_for_url(self, url: str) -> int:
        """The position last acknowledged by a central database reached at this (masked) URL; 0: never."""
        rows = self._q("SELECT MAX(seq) FROM sync_position WHERE url=?", (url,))
        return int(rows[0][0] or 0)

    def pending_after(self, seq: int) -> int:
        return int(self._q("SELECT count(*) FROM outbox WHERE seq > ?", (seq,))[0][0])

    def pending(self, central: str) -> int:
        return self.pending_after(self.position(central))

    def read_after(self, seq: int, limit: int) -> list[OutboxRow | CorruptRow]:
        """The next rows after `seq`, in order, each checked (a damaged row comes back as CorruptRow)."""
        rows = self._q(
            "SELECT seq, op_id, op, args, crc, at_ns FROM outbox WHERE seq > ? ORDER BY seq LIMIT ?",
            (seq, limit),
        )
        out: list[OutboxRow | CorruptRow] = []
        for s, op_id, op, args, crc, at_ns in rows:
            checked = _check(int(s), op_id, op, args, crc)
            if isinstance(checked, OutboxRow):
                checked = OutboxRow(checked.seq, checked.op_id, checked.op, checked.args,
                                    int(at_ns) if isinstance(at_ns, int) else 0)
            out.append(checked)
        return out

    def advance(self, central: str, url: str, seq: int, refused: Iterable[CorruptRow] = ()) -> None:
        """Record that `central` holds everything up to `seq` (never moves back), and why rows were refused."""
        now = time.time_ns()
        with self._lock:
            try:
                self._conn.execute("BEGIN IMMEDIATE")
                try:
                    for r in refused:
                        self._conn.execute(
                            "INSERT OR REPLACE INTO sync_refused (central, seq, op_id, reason, at_ns)"
                            " VALUES (?,?,?,?,?)", (central, r.seq, r.op_id, r.reason, now))
                    self._conn.execute(
                        "INSERT INTO sync_position (central, url, seq, updated_ns) VALUES (?,?,?,?)"
                        " ON CONFLICT (central) DO UPDATE SET url=excluded.url,"
                        " seq=MAX(sync_position.seq, excluded.seq), updated_ns=excluded.updated_ns",
                        (central, url, seq, now))
                    self._conn.execute("COMMIT")
                except BaseException:  # any failure, an interrupt too: roll back, re-raise
                    if self._conn.in_transaction:
                        self._conn.execute("ROLLBACK")
                    raise
            except sqlite3.Error as exc:
                raise RecordError(f"{self.path}: cannot record the sync position: {exc}") from exc

    def refused(self, central: str) -> list[tuple[int, str, str]]:
        """(seq, op_id, reason) of every row a sync to `central` refused."""
        return [(int(s), str(i), str(r)) for s, i, r in self._q(
            "SELECT seq, op_id, reason FROM sync_refused WHERE central=? ORDER BY seq", (central,))]

    def rejected_at_migration(self) -> list[tuple[str, str]]:
        """(journal row, reason) the version-3 migration could not queue."""
        return [(str(s), str(r)) for s, r in self._q(
            "SELECT source, reason FROM outbox_rejected ORDER BY id")]
