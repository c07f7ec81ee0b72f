"""The journal's write path: one named operation per committed transaction, queued, or spooled.

Why one path for every write: each operation (station/store/ops.py) is applied and queued
in the outbox (station/store/outbox.py) in the same transaction, so nothing is journaled
without being queued for the factory; when the database cannot take it, the operation is
appended to the spool (station/store/spool.py) before the caller hears of the failure, and
:meth:`JournalWriter.replay_spool` applies it later through the very same code, once.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from station.errors import RecordError
from station.store.codec import dumps
from station.store.connection import transaction
from station.store.ops import OPS, now
from station.store.outbox import enqueue
from station.store.spool import Spool

__all__ = ["JournalWriter", "apply_op"]


def apply_op(conn: sqlite3.Connection, op_id: str, op: str, args: Mapping[str, Any]) -> None:
    """Apply one operation and queue it for the factory, in the caller's transaction."""
    OPS[op](conn, args)
    enqueue(conn, op_id, op, dumps(args), time.time_ns())


class JournalWriter:
    """The write path of :class:`~station.store.sqlite.RecordStore`, which opens ``_conn``,
    owns ``_lock`` and names the spool."""

    _conn: sqlite3.Connection
    _lock: threading.RLock
    _path: Path
    _readonly: bool
    _spool: Spool

    def _write(self, op: str, args: dict[str, Any]) -> None:
        """Apply one operation in its own committed transaction, or spool it and raise."""
        with self._lock:
            if self._readonly:
                raise RecordError(f"{self._path}: opened read-only, cannot {op}")
            try:
                with transaction(self._conn) as conn:
                    apply_op(conn, uuid.uuid4().hex, op, args)
            except (sqlite3.Error, OSError) as exc:
                where = self._spool_write(op, args, exc)
                raise RecordError(
                    f"{self._path}: could not {op} ({exc}); the data was spooled to {where}"
                    " and will be replayed by replay_spool()"
                ) from exc

    def _spool_write(self, op: str, args: dict[str, Any], exc: BaseException) -> Path:
        at, ns = now()
        line = dumps(
            {
                "id": uuid.uuid4().hex,
                "op": op,
                "at": at,
                "at_ns": ns,
                "db": str(self._path),
                "error": str(exc),
                "args": args,
            }
        )
        try:
            self._spool.append(line)
        except OSError as spool_exc:
            raise RecordError(
                f"{self._path}: could not {op} ({exc}) and could not spool it to {self._spool.path}"
                f" ({spool_exc}): this record is lost"
            ) from exc
        return self._spool.path

    def spool_pending(self) -> int:
        """Lines waiting in the spool (0 when there is none)."""
        with self._lock:
            try:
                return self._spool.pending()
            except OSError:
                return 0

    def replay_spool(self) -> int:
        """Apply spooled writes in order, each exactly once; return how many were applied.

        Lines that cannot be parsed (a line torn by a crash) or that the database
        refuses on their merits stay in the spool file; if the database itself
        still fails, everything not yet applied stays and RecordError is raised.
        """
        with self._lock:
            if self._readonly:
                raise RecordError(f"{self._path}: opened read-only, cannot replay the spool")
            path = self._spool.path
            try:
                lines = self._spool.lines()
            except OSError as exc:
                raise RecordError(f"{path}: cannot read spool: {exc}") from exc
            if not lines:
                return 0
            kept: list[bytes] = []
            applied = 0
            failure: BaseException | None = None
            for i, line in enumerate(lines):
                try:
                    entry = json.loads(line)
                    op = str(entry["op"])
                    OPS[op]
                    line_id = str(entry["id"])
                except (ValueError, KeyError, TypeError):
                    kept.append(line)
                    continue
                try:
                    with transaction(self._conn) as conn:
                        done = conn.execute(
                            "SELECT 1 FROM spool_applied WHERE id=?", (line_id,)
                        ).fetchone()
                        if done is None:
                            # the spool line's id is the operation's id: queued once, like the write
                            apply_op(conn, line_id, op, entry["args"])
                            conn.execute(
                                "INSERT INTO spool_applied (id, applied_ns) VALUES (?,?)",
                                (line_id, time.time_ns()),
                            )
                            applied += 1
                except (sqlite3.Error, OSError) as exc:
                    failure = exc
                    kept.extend(lines[i:])
                    break
                except (RecordError, ValueError, KeyError, TypeError):
                    kept.append(line)
            try:
                self._spool.keep(kept)
            except OSError as exc:
                # Harmless: applied lines are recorded in spool_applied and are skipped next time.
                if failure is None:
                    failure = exc
            if failure is not None:
                raise RecordError(
                    f"{self._path}: spool replay stopped after {applied} line(s): {failure}"
                ) from failure
            return applied
