"""The station's journal: every run, board, point, step and result, in SQLite.

Why SQLite with WAL and ``synchronous=FULL``, one transaction per call: the
station must survive being killed at any instant (power cut, OOM, an operator
closing the lid) and resume each board from its last step. A call that has
returned has been committed and fsync'd, so the engine may treat "the call
returned" as "this is on disk" and never needs a flush or a close to be safe.

Every write is one named operation on JSON-shaped arguments (``OPS``, station/store/ops.py), so a
normal call and a replay of the spool (station/store/spool.py) run the very
same code. The store is made of its concerns: opening the database and its schema
(station/store/connection.py), the write path with its outbox and spool
(station/store/writer.py), the reads (station/store/reads.py); this module holds the
record-shaped write API. The layout is in station/store/schema.py, the codecs in
station/store/codec.py.

Free-form dicts (``limits``, ``batch``, ``stats``, ``as_found``, ``as_left``,
``truth``, ``truth_error``, ``paths``) are stored as JSON, so they come back
JSON-shaped: they round-trip exactly when they hold lists (not tuples) and
string keys.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from station.errors import JournalConflict, RecordError
from station.model import (
    BoardResult,
    NvmOutcome,
    Point,
    RunInfo,
)
from station.store.codec import (
    board_to_record,
    info_to_record,
    nvm_to_record,
    point_to_record,
)
from station.store.connection import open_connection
from station.store.ops import now
from station.store.reads import StoreReads
from station.store.schema import SCHEMA_VERSION
from station.store.spool import Spool
from station.store.writer import JournalWriter

__all__ = ["SCHEMA_VERSION", "RecordStore"]


class RecordStore(JournalWriter, StoreReads):
    """One SQLite database of runs; safe to share between the engine's threads.

    Why one connection behind a lock rather than one per thread: SQLite allows a
    single writer anyway, and one connection means one place where a failure is
    turned into a spool line, so no thread can lose a record on its own.

    ``readonly=True`` (reports) opens without creating anything and refuses writes.
    ``spool`` names the fallback: a directory (the file inside is named after the
    database) or a ``.jsonl`` path; default ``<db>.spool.jsonl``. A store that can
    write replays a left-over spool when it opens (``replay=False`` to skip).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        spool: str | os.PathLike[str] | None = None,
        readonly: bool = False,
        replay: bool = True,
        timeout_s: float = 5.0,
    ) -> None:
        self._path = Path(path)
        self._readonly = readonly
        self._lock = threading.RLock()
        self._spool = Spool.beside(self._path, spool)
        self._conn = open_connection(self._path, readonly=readonly, timeout_s=timeout_s)
        if replay and not readonly and self._spool.exists():
            try:
                self.replay_spool()
            except RecordError:
                pass  # the lines stay in the spool; a later replay_spool() retries

    @property
    def path(self) -> Path:
        return self._path

    @property
    def spool_path(self) -> Path:
        return self._spool.path

    def __enter__(self) -> RecordStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection; nothing is lost by not calling it (every write is committed)."""
        with self._lock:
            self._conn.close()

    # ----------------------------------------------------------------- writes

    def start_run(self, info: RunInfo) -> None:
        """Register a run (an upsert: calling it again with the same id updates its identity)."""
        self._write("start_run", {"info": info_to_record(info)})

    def add_board(
        self,
        run_id: str,
        board: int,
        port: str,
        transport: str,
        uid: str | None = None,
        serial: str | None = None,
        firmware: str | None = None,
    ) -> None:
        """Record where a board sits and who it is; later calls fill in what identify learnt."""
        _, ns = now()
        self._write(
            "add_board",
            {
                "run_id": run_id,
                "board": board,
                "port": port,
                "transport": transport,
                "uid": uid,
                "serial": serial,
                "firmware": firmware,
                "at_ns": ns,
            },
        )

    def journal_points(self, run_id: str, points: Sequence[Point]) -> None:
        """Journal accepted points; the same point again is a no-op, so a resume cannot duplicate.

        A *different* point under an index already journaled raises JournalConflict
        (without spooling): it means two estimators disagree about history. The pump writes
        one round of every board at once, so one board's conflict must not take the others'
        points with it: the write is then made board by board, and only the boards in
        conflict are refused.
        """
        if not points:
            return
        try:
            self._write("journal_points", {"run_id": run_id,
                                           "points": [point_to_record(p) for p in points]})
        except JournalConflict:
            boards = sorted({p.board for p in points})
            if len(boards) == 1:
                raise
            refused: list[str] = []
            for board in boards:
                mine = [point_to_record(p) for p in points if p.board == board]
                try:
                    self._write("journal_points", {"run_id": run_id, "points": mine})
                except JournalConflict as exc:
                    refused.append(str(exc))
            raise JournalConflict("; ".join(refused)) from None

    def set_step(self, run_id: str, board: int, step: str, detail: str = "") -> None:
        """Record the board's current step (what a resume continues from) and log the change."""
        at, ns = now()
        self._write(
            "set_step",
            {
                "run_id": run_id,
                "board": board,
                "step": str(step),
                "detail": detail,
                "at": at,
                "at_ns": ns,
            },
        )

    def log_event(self, run_id: str, board: int | None, level: str, message: str) -> None:
        """Append a message to the run's log (board None: a run-level message)."""
        at, ns = now()
        self._write(
            "log_event",
            {
                "run_id": run_id,
                "board": board,
                "level": level,
                "message": message,
                "at": at,
                "at_ns": ns,
            },
        )

    def save_nvm(self, run_id: str, board: int, nvm: NvmOutcome) -> None:
        """Record the NVM transaction so far (as-found before writing, so a crash keeps it)."""
        _, ns = now()
        self._write(
            "save_nvm", {"run_id": run_id, "board": board, "nvm": nvm_to_record(nvm), "at_ns": ns}
        )

    def save_result(self, run_id: str, result: BoardResult) -> None:
        """Store the board's result; an earlier one moves to results_history, never deleted."""
        at, ns = now()
        self._write(
            "save_result",
            {"run_id": run_id, "result": board_to_record(result), "at": at, "at_ns": ns},
        )

    def end_run(self, run_id: str, ended_iso: str, aborted: bool = False) -> None:
        self._write("end_run", {"run_id": run_id, "ended": ended_iso, "aborted": bool(aborted)})

    def set_paths(self, run_id: str, paths: Mapping[str, str]) -> None:
        """Remember where the exports and plots of a run were written."""
        self._write("set_paths", {"run_id": run_id, "paths": dict(paths)})

    def save_certificate(self, run_id: str, board: int, certificate: Mapping[str, Any]) -> None:
        """Keep a signed certificate (station/factory/certificate.py); it syncs like any record."""
        self._write("save_certificate",
                    {"run_id": run_id, "board": board, "certificate": dict(certificate)})
