"""The journal's reads: runs, boards, points, steps, events and NVM outcomes back as records.

A base of :class:`~station.store.sqlite.RecordStore` holding only what reads need (the
connection, its lock, the path), so the write path and its spool stay in writer.py; also
the database's identity, its outbox position and its certificates.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from station.errors import RecordError
from station.model import BoardResult, NvmOutcome, Point, RunInfo, RunResult
from station.store.codec import (
    board_from_record,
    nvm_from_record,
    pending_board,
)
from station.store.ops import point_attempts, point_rows
from station.store.query import RunQuery

__all__ = ["StoreReads"]


class StoreReads:
    """Every read of the journal; the subclass opens ``_conn`` and owns ``_lock``."""

    _conn: sqlite3.Connection
    _lock: threading.RLock
    _path: Path

    def _read(self, sql: str, params: Sequence[Any] = ()) -> list[Any]:
        with self._lock:
            try:
                return self._conn.execute(sql, params).fetchall()
            except sqlite3.Error as exc:
                raise RecordError(f"{self._path}: read failed: {exc}") from exc

    def load_points(self, run_id: str, board: int, attempt: int | None = None) -> list[Point]:
        """One board's journal in acceptance order: its latest attempt (what a resume feeds
        the estimator), or the attempt named (an earlier one, retried from zero)."""
        with self._lock:
            try:
                return point_rows(self._conn, run_id, board, attempt=attempt)
            except sqlite3.Error as exc:
                raise RecordError(f"{self._path}: read failed: {exc}") from exc

    def point_attempts(self, run_id: str, board: int) -> dict[int, int]:
        """{attempt: points journaled} of one board, oldest first ({} before its first point)."""
        with self._lock:
            try:
                return point_attempts(self._conn, run_id, board)
            except sqlite3.Error as exc:
                raise RecordError(f"{self._path}: read failed: {exc}") from exc

    def load_steps(self, run_id: str) -> dict[int, str]:
        return {
            int(b): str(s)
            for b, s in self._read(
                "SELECT board, step FROM steps WHERE run_id=? ORDER BY board", (run_id,)
            )
        }

    def load_events(self, run_id: str, board: int | None = None) -> list[tuple[str, str, str]]:
        """(time, level, message) in order; board None gives every event of the run."""
        if board is None:
            rows = self._read(
                "SELECT at, level, message FROM events WHERE run_id=? ORDER BY id", (run_id,)
            )
        else:
            rows = self._read(
                "SELECT at, level, message FROM events WHERE run_id=? AND board=? ORDER BY id",
                (run_id, board),
            )
        return [(str(a), str(lv), str(m)) for a, lv, m in rows]

    def load_result_history(self, run_id: str, board: int) -> list[BoardResult]:
        """Earlier results of one board, oldest first."""
        rows = self._read(
            "SELECT record FROM results_history WHERE run_id=? AND board=? ORDER BY saved_ns, id",
            (run_id, board),
        )
        return [board_from_record(json.loads(r[0])) for r in rows]

    def load_nvm(self, run_id: str, board: int) -> NvmOutcome | None:
        rows = self._read(
            "SELECT written, verified, sequence, slot, as_found, as_left, record_hex,"
            " post_write_residual FROM nvm WHERE run_id=? AND board=?",
            (run_id, board),
        )
        if not rows:
            return None
        w, v, seq, slot, found, left, hexrec, pwr = rows[0]
        return nvm_from_record(
            {
                "written": w,
                "verified": v,
                "sequence": seq,
                "slot": slot,
                "as_found": json.loads(found),
                "as_left": json.loads(left),
                "record_hex": hexrec,
                "post_write_residual": None if pwr is None else json.loads(pwr),
            }
        )

    @property
    def db_uuid(self) -> str:
        """This database's identity (meta.db_uuid), the root of its records' keys in the factory."""
        return str(self._read("SELECT value FROM meta WHERE key='db_uuid'")[0][0])

    def outbox_last_seq(self) -> int:
        """The seq of the newest queued operation (0: none)."""
        return int(self._read("SELECT COALESCE(MAX(seq), 0) FROM outbox")[0][0])

    def load_certificates(self, run_id: str) -> list[dict[str, Any]]:
        """The certificates issued for a run, oldest first."""
        return [json.loads(r[0]) for r in self._read(
            "SELECT document FROM certificates WHERE run_id=? ORDER BY rowid", (run_id,))]

    def _info_rows(
        self, where: str = "", params: Sequence[Any] = ()
    ) -> list[tuple[RunInfo, bool, dict[str, str]]]:
        rows = self._read(
            "SELECT run_id, station_id, operator, lot, software_version, git_describe,"
            " config_hash, limits_hash, started, ended, config_toml, limits, aborted, paths, batch"
            f" FROM runs {where} ORDER BY rowid",
            params,
        )
        out = []
        for r in rows:
            info = RunInfo(
                run_id=r[0],
                station_id=r[1],
                operator=r[2],
                lot=r[3],
                software_version=r[4],
                git_describe=r[5],
                config_hash=r[6],
                limits_hash=r[7],
                started=r[8],
                ended=r[9],
                config_toml=r[10],
                limits=json.loads(r[11]),
                batch=json.loads(r[14]),
            )
            out.append((info, bool(r[12]), dict(json.loads(r[13]))))
        return out

    def runs(self) -> list[RunInfo]:
        """Every run, oldest first (the last is the latest)."""
        return [info for info, _, _ in self._info_rows()]

    def unfinished_runs(self) -> list[str]:
        """Runs never ended: the candidates for a resume after a crash."""
        return [info.run_id for info, _, _ in self._info_rows("WHERE ended IS NULL")]

    def find_runs(self, query: RunQuery) -> list[RunResult]:
        """The runs a report asks for (oldest first), each with only its matching boards;
        with a board filter, runs without a matching board are left out."""
        out = []
        for info in self.runs():
            if not query.matches_info(info):
                continue
            run = self.load_run(info.run_id, include_pending=True)
            boards = tuple(b for b in run.boards if query.matches_board(b))
            if query.filters_boards and not boards:
                continue
            out.append(replace(run, boards=boards))
        return out

    def load_run(self, run_id: str, include_pending: bool = False) -> RunResult:
        """The run as saved; ``load_run(x) == RunResult(...)`` that was written.

        ``include_pending`` adds boards that have no result yet (a crashed or
        running run) as ABORTED with the last step as the reason, so a report
        shows every board that was in the fixture. Raises KeyError for an unknown id.
        """
        found = self._info_rows("WHERE run_id=?", (run_id,))
        if not found:
            raise KeyError(run_id)
        info, aborted, paths = found[0]
        results = {
            int(b): board_from_record(json.loads(rec))
            for b, rec in self._read("SELECT board, record FROM results WHERE run_id=?", (run_id,))
        }
        boards: dict[int, BoardResult] = {}
        for b, r in results.items():
            nvm = self.load_nvm(run_id, b)
            boards[b] = r if nvm is None or nvm == r.nvm else _replace_nvm(r, nvm)
        if include_pending:
            steps = self.load_steps(run_id)
            known: dict[int, tuple[Any, ...]] = {
                int(row[0]): row[1:]
                for row in self._read(
                    "SELECT board, port, transport, uid, serial, firmware FROM boards"
                    " WHERE run_id=?",
                    (run_id,),
                )
            }
            # A board lost before identify has steps (or points) but no boards row yet.
            others = self._read(
                "SELECT board FROM steps WHERE run_id=? UNION SELECT DISTINCT board FROM points"
                " WHERE run_id=?",
                (run_id, run_id),
            )
            for (b,) in others:
                known.setdefault(int(b), ("", "", None, None, None))
            for b, (port, transport, uid, serial, firmware) in known.items():
                if b in boards:
                    continue
                step = steps.get(b)
                attempts = self.point_attempts(run_id, b)
                n_points = attempts[max(attempts)] if attempts else 0  # the latest attempt's
                boards[b] = pending_board(b, port, transport, uid, serial, firmware, step,
                                          self.load_nvm(run_id, b), n_points)
        ordered = tuple(boards[b] for b in sorted(boards))
        return RunResult(info=info, boards=ordered, aborted=aborted, paths=paths)


def _replace_nvm(result: BoardResult, nvm: NvmOutcome) -> BoardResult:
    return replace(result, nvm=nvm)
