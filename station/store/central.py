"""The factory's central store: every station's records in one PostgreSQL database.

Why it applies the stations' own operations rather than copying tables: each
station's outbox (station/store/outbox.py) holds the very operations its SQLite
journal applied, in order, each with a stable UUID. Applying them here with the
same rules (an older step or result never overwrites a newer one, a replaced
result moves to history) gives the same records, and the ``applied_ops`` table
keyed by operation UUID makes every operation land once, however often a sync
is interrupted and repeated. Keys are UUIDs derived from the station database's
own identity (``meta.db_uuid``), so two stations -- even two misconfigured with
the same station id -- never collide.

Why one transaction per batch, under an advisory lock per source: a batch is
either applied with its ``applied_ops`` rows or not at all, the station advances
its position only after the commit, and two syncs of the same station (the
background worker and a hand-run ``station sync``) cannot interleave. Statements
go through libpq's pipeline, so a batch costs a few round trips, not one per row.

Versioned schema: numbered SQL files in ``central_migrations/``, recorded in
``schema_version``; applied in order under a transaction-level advisory lock, so
stations starting together migrate once; a schema newer than this station's is
refused (it may hold what this software cannot keep consistent).
"""

from __future__ import annotations

import json
import logging
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from importlib import resources
from typing import Any

from station import __version__
from station.central_url import check_central_url, mask_url, scrub
from station.model import AXES, BoardResult, RunInfo, RunResult
from station.store.codec import (
    board_from_record,
    dumps,
    info_from_record,
    nvm_from_record,
    pending_board,
    point_from_record,
)
from station.store.errors import CentralError, CentralSchemaError, CentralUnavailableError
from station.store.outbox import CorruptRow, OutboxRow
from station.store.query import RunQuery, started_at

__all__ = [
    "CENTRAL_SCHEMA_VERSION",
    "ApplyReport",
    "CentralStore",
    "board_key",
    "migrations",
    "run_key",
]

log = logging.getLogger(__name__)

NAMESPACE = uuid.UUID("5f0c4a52-9d1e-4c1b-8f3a-2b6e7d9c1a40")
"""The UUID namespace of the factory's keys (uuid5 over the station database's identity)."""

MIGRATION_LOCK = 0x494D5543_414C3031  # "IMUCAL01": pg_advisory_xact_lock key of migrations


def migrations() -> dict[int, tuple[str, str]]:
    """{version: (file name, SQL)} from central_migrations/NNNN_name.sql."""
    out: dict[int, tuple[str, str]] = {}
    folder = resources.files("station.store") / "central_migrations"
    for entry in folder.iterdir():
        name = entry.name
        if name.endswith(".sql") and name[:4].isdigit():
            out[int(name[:4])] = (name, entry.read_text(encoding="utf-8"))
    return dict(sorted(out.items()))


CENTRAL_SCHEMA_VERSION = max(migrations())


def run_key(source: str, run_id: str) -> uuid.UUID:
    return uuid.uuid5(NAMESPACE, f"{source}/run/{run_id}")


def board_key(source: str, run_id: str, board: int) -> uuid.UUID:
    return uuid.uuid5(NAMESPACE, f"{source}/run/{run_id}/board/{int(board)}")


def _lock_id(source: uuid.UUID) -> int:
    return int.from_bytes(source.bytes[:8], "big", signed=True)


@dataclass(frozen=True)
class ApplyReport:
    """What one batch did: operations applied now, already there before, refused."""

    applied: int = 0
    duplicates: int = 0
    refused: tuple[CorruptRow, ...] = field(default_factory=tuple)


# --------------------------------------------------------------------------- operations
# Each operation is prepared first (pure: every argument read and converted), then its
# statements are sent. A row whose arguments do not fit is refused before anything of it
# reaches the server, so no operation is ever half-sent.

Stmt = tuple[str, Any, bool]
"""(SQL, parameters, executemany?)"""


@dataclass(frozen=True)
class _Ctx:
    source: str

    def rk(self, run_id: str) -> uuid.UUID:
        return run_key(self.source, run_id)

    def bk(self, run_id: str, board: int) -> uuid.UUID:
        return board_key(self.source, run_id, board)


def _c_start_run(c: _Ctx, a: Mapping[str, Any], op_id: uuid.UUID) -> list[Stmt]:
    i = info_from_record(a["info"])
    at = started_at(i)
    return [(
        "INSERT INTO runs (run_key, source_uuid, run_id, station_id, operator, lot, software_version,"
        " git_describe, config_hash, limits_hash, started, started_at, ended, config_toml, limits, batch)"
        " VALUES (%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s)"
        " ON CONFLICT (run_key) DO UPDATE SET station_id=excluded.station_id,"
        " operator=excluded.operator, lot=excluded.lot, software_version=excluded.software_version,"
        " git_describe=excluded.git_describe, config_hash=excluded.config_hash,"
        " limits_hash=excluded.limits_hash, started=excluded.started, started_at=excluded.started_at,"
        " ended=COALESCE(excluded.ended, runs.ended), config_toml=excluded.config_toml,"
        " limits=excluded.limits, batch=excluded.batch",
        (c.rk(i.run_id), uuid.UUID(c.source), i.run_id, i.station_id, i.operator, i.lot,
         i.software_version, i.git_describe, i.config_hash, i.limits_hash, i.started, at, i.ended,
         i.config_toml, dumps(i.limits), dumps(i.batch)), False),
        ("UPDATE sources SET station_id=%s WHERE source_uuid=%s", (i.station_id, uuid.UUID(c.source)), False),
    ]


def _board_stmt(c: _Ctx, run_id: str, d: Mapping[str, Any], ns: int) -> Stmt:
    return (
        "INSERT INTO boards (board_key, run_key, board, port, transport, uid, serial, firmware, updated_ns)"
        " VALUES (%s,%s,%s,%s,%s,%s,%s,%s,%s) ON CONFLICT (board_key) DO UPDATE SET port=excluded.port,"
        " transport=excluded.transport, uid=COALESCE(excluded.uid, boards.uid),"
        " serial=COALESCE(excluded.serial, boards.serial),"
        " firmware=COALESCE(excluded.firmware, boards.firmware), updated_ns=excluded.updated_ns"
        " WHERE excluded.updated_ns >= boards.updated_ns",
        (c.bk(run_id, d["board"]), c.rk(run_id), int(d["board"]), str(d["port"]), str(d["transport"]),
         d["uid"], d["serial"], d["firmware"], int(ns)), False)


def _c_add_board(c: _Ctx, a: Mapping[str, Any], op_id: uuid.UUID) -> list[Stmt]:
    return [_board_stmt(c, a["run_id"], a, a["at_ns"])]


def _c_journal_points(c: _Ctx, a: Mapping[str, Any], op_id: uuid.UUID) -> list[Stmt]:
    run_id = a["run_id"]
    rows = []
    for d in a["points"]:
        p = point_from_record(d)
        rows.append((c.bk(run_id, p.board), p.attempt, p.index, c.rk(run_id), p.board, p.t_us,
                     p.temperature, *p.gyro, *p.accel, p.gyro_accepted, p.accel_accepted))
    if not rows:
        return []
    return [(
        "INSERT INTO points (board_key, attempt, idx, run_key, board, t_us, temperature, gx, gy, gz,"
        " ax, ay, az, gyro_accepted, accel_accepted)"
        " VALUES (%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s)"
        " ON CONFLICT (board_key, attempt, idx) DO NOTHING", rows, True)]


def _event_stmt(c: _Ctx, op_id: uuid.UUID, run_id: str, board: Any, at: str, at_ns: int,
                level: str, message: str) -> Stmt:
    return ("INSERT INTO events (op_id, run_key, board, at, at_ns, level, message)"
            " VALUES (%s,%s,%s,%s,%s,%s,%s) ON CONFLICT (op_id) DO NOTHING",
            (op_id, c.rk(run_id), None if board is None else int(board), str(at), int(at_ns),
             str(level), str(message)), False)


def _c_set_step(c: _Ctx, a: Mapping[str, Any], op_id: uuid.UUID) -> list[Stmt]:
    run_id, board = a["run_id"], int(a["board"])
    out: list[Stmt] = [(
        "INSERT INTO steps (board_key, run_key, board, step, detail, updated, updated_ns)"
        " VALUES (%s,%s,%s,%s,%s,%s,%s) ON CONFLICT (board_key) DO UPDATE SET step=excluded.step,"
        " detail=excluded.detail, updated=excluded.updated, updated_ns=excluded.updated_ns"
        " WHERE excluded.updated_ns >= steps.updated_ns",
        (c.bk(run_id, board), c.rk(run_id), board, str(a["step"]), str(a["detail"]), str(a["at"]),
         int(a["at_ns"])), False)]
    if a.get("log", True):
        message = a["step"] if not a["detail"] else f"{a['step']}: {a['detail']}"
        out.append(_event_stmt(c, op_id, run_id, board, a["at"], a["at_ns"], "step", message))
    return out


def _c_log_event(c: _Ctx, a: Mapping[str, Any], op_id: uuid.UUID) -> list[Stmt]:
    return [_event_stmt(c, op_id, a["run_id"], a["board"], a["at"], a["at_ns"], a["level"], a["message"])]


def _nvm_stmt(c: _Ctx, run_id: str, board: int, d: Mapping[str, Any], ns: int) -> Stmt:
    n = nvm_from_record(d)
    return (
        "INSERT INTO nvm (board_key, run_key, board, written, verified, sequence, slot, as_found, as_left,"
        " record_hex, post_write_residual, updated_ns) VALUES (%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s)"
        " ON CONFLICT (board_key) DO UPDATE SET written=excluded.written, verified=excluded.verified,"
        " sequence=excluded.sequence, slot=excluded.slot, as_found=excluded.as_found,"
        " as_left=excluded.as_left, record_hex=excluded.record_hex,"
        " post_write_residual=excluded.post_write_residual, updated_ns=excluded.updated_ns"
        " WHERE excluded.updated_ns >= nvm.updated_ns",
        (c.bk(run_id, board), c.rk(run_id), int(board), n.written, n.verified, n.sequence, n.slot,
         dumps(n.as_found), dumps(n.as_left), n.record_hex,
         None if n.post_write_residual is None else dumps(n.post_write_residual), int(ns)), False)


def _c_save_nvm(c: _Ctx, a: Mapping[str, Any], op_id: uuid.UUID) -> list[Stmt]:
    return [_nvm_stmt(c, a["run_id"], a["board"], a["nvm"], a["at_ns"])]


def _c_save_result(c: _Ctx, a: Mapping[str, Any], op_id: uuid.UUID) -> list[Stmt]:
    run_id, record = a["run_id"], a["result"]
    r = board_from_record(record)
    bk, rk, ns = c.bk(run_id, r.board), c.rk(run_id), int(a["at_ns"])
    saved = str(a["at"])
    history_cols = "op_id, board_key, run_key, board, outcome, record, saved, saved_ns, superseded_ns"
    out: list[Stmt] = [
        # the result in force moves to history when this one is as new or newer ...
        (f"INSERT INTO results_history ({history_cols}) SELECT op_id, board_key, run_key, board,"
         " outcome, record, saved, saved_ns, %s FROM results WHERE board_key=%s AND saved_ns <= %s"
         " ON CONFLICT (op_id) DO NOTHING", (ns, bk, ns), False),
        ("INSERT INTO results (board_key, run_key, board, op_id, outcome, reasons, failed_step, marginal,"
         " points, rejected_windows, record, saved, saved_ns) VALUES (%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s)"
         " ON CONFLICT (board_key) DO UPDATE SET op_id=excluded.op_id, outcome=excluded.outcome,"
         " reasons=excluded.reasons, failed_step=excluded.failed_step, marginal=excluded.marginal,"
         " points=excluded.points, rejected_windows=excluded.rejected_windows, record=excluded.record,"
         " saved=excluded.saved, saved_ns=excluded.saved_ns WHERE results.saved_ns <= excluded.saved_ns",
         (bk, rk, r.board, op_id, r.outcome.value, dumps(list(r.reasons)), r.failed_step, r.marginal,
          r.points, r.rejected_windows, dumps(record), saved, ns), False),
        # ... and a late replay of an older result is kept as history only
        (f"INSERT INTO results_history ({history_cols}) SELECT %s, %s, %s, %s, %s, %s, %s, %s, saved_ns"
         " FROM results WHERE board_key=%s AND saved_ns > %s ON CONFLICT (op_id) DO NOTHING",
         (op_id, bk, rk, r.board, r.outcome.value, dumps(record), saved, ns, bk, ns), False),
        _board_stmt(c, run_id, record, ns),
    ]
    coeffs, sensors = [], []
    for name, s in r.sensors.items():
        jump = s.jump or (None, None, None)
        sensors.append((bk, name, rk, s.unit, s.residual_rms, s.residual_max, *jump, ns))
        for piece_name, piece in (("low", s.low), ("high", s.high)):
            for i, axis in enumerate(AXES):
                coeffs.append((bk, name, piece_name, axis, rk, s.unit, piece.n, piece.solvable,
                               piece.spread_c, None if piece.slope is None else piece.slope[i],
                               None if piece.intercept is None else piece.intercept[i], ns))
    if sensors:
        out.append((
            "INSERT INTO sensors (board_key, sensor, run_key, unit, residual_rms, residual_max, jump_x,"
            " jump_y, jump_z, saved_ns) VALUES (%s,%s,%s,%s,%s,%s,%s,%s,%s,%s)"
            " ON CONFLICT (board_key, sensor) DO UPDATE SET unit=excluded.unit,"
            " residual_rms=excluded.residual_rms, residual_max=excluded.residual_max,"
            " jump_x=excluded.jump_x, jump_y=excluded.jump_y, jump_z=excluded.jump_z,"
            " saved_ns=excluded.saved_ns WHERE sensors.saved_ns <= excluded.saved_ns", sensors, True))
    if coeffs:
        out.append((
            "INSERT INTO coefficients (board_key, sensor, piece, axis, run_key, unit, n, solvable, spread_c,"
            " slope, intercept, saved_ns) VALUES (%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s)"
            " ON CONFLICT (board_key, sensor, piece, axis) DO UPDATE SET unit=excluded.unit, n=excluded.n,"
            " solvable=excluded.solvable, spread_c=excluded.spread_c, slope=excluded.slope,"
            " intercept=excluded.intercept, saved_ns=excluded.saved_ns"
            " WHERE coefficients.saved_ns <= excluded.saved_ns", coeffs, True))
    out.append(_nvm_stmt(c, run_id, r.board, record["nvm"], ns))
    return out


def _c_end_run(c: _Ctx, a: Mapping[str, Any], op_id: uuid.UUID) -> list[Stmt]:
    return [("UPDATE runs SET ended=%s, aborted=%s WHERE run_key=%s",
             (str(a["ended"]), bool(a["aborted"]), c.rk(a["run_id"])), False)]


def _c_set_paths(c: _Ctx, a: Mapping[str, Any], op_id: uuid.UUID) -> list[Stmt]:
    return [("UPDATE runs SET paths=%s WHERE run_key=%s", (dumps(dict(a["paths"])), c.rk(a["run_id"])),
             False)]


def _c_save_certificate(c: _Ctx, a: Mapping[str, Any], op_id: uuid.UUID) -> list[Stmt]:
    d = a["certificate"]
    run_id, board = a["run_id"], int(a["board"])
    return [(
        "INSERT INTO certificates (cert_id, board_key, run_key, uid, serial, lot, station_id, issued,"
        " key_id, demo, document) VALUES (%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s)"
        " ON CONFLICT (cert_id) DO NOTHING",
        (uuid.UUID(str(d["cert_id"])), c.bk(run_id, board), c.rk(run_id), d.get("uid"), d.get("serial"),
         str(d.get("lot", "")), str(d.get("station_id", "")), str(d["issued"]),
         str(d["key_id"]), bool(d.get("demo")), dumps(d)), False)]


_CENTRAL_OPS: dict[str, Callable[[_Ctx, Mapping[str, Any], uuid.UUID], list[Stmt]]] = {
    "start_run": _c_start_run,
    "add_board": _c_add_board,
    "journal_points": _c_journal_points,
    "set_step": _c_set_step,
    "log_event": _c_log_event,
    "save_nvm": _c_save_nvm,
    "save_result": _c_save_result,
    "end_run": _c_end_run,
    "set_paths": _c_set_paths,
    "save_certificate": _c_save_certificate,
}


# --------------------------------------------------------------------------- the store


class CentralStore:
    """A connection to the factory's database: apply a station's operations, read reports.

    ``migrate=True`` (a syncing station) brings an older central schema up to date;
    ``migrate=False`` (a report) only checks it. Both refuse a newer schema.
    """

    def __init__(self, url: str, *, connect_timeout_s: float = 5.0, statement_timeout_s: float = 30.0,
                 migrate: bool = True, application: str = "imucal-station") -> None:
        import psycopg

        check_central_url(url)
        self._psycopg = psycopg
        self.url = mask_url(url)
        try:
            self._conn = psycopg.connect(
                url, autocommit=True, connect_timeout=max(1, int(round(connect_timeout_s))),
                application_name=application[:63],
                # synchronous_commit=on for our session whatever the server's default: the station
                # advances its position on the commit's acknowledgement, which must then survive
                # a server crash (found by the test that stops the server mid-sync)
                options=f"-c statement_timeout={int(statement_timeout_s * 1000)} -c synchronous_commit=on",
            )
        except psycopg.Error as exc:
            raise CentralUnavailableError(f"{self.url}: cannot connect: {_message(exc)}") from None
        try:
            with self._errors("check the schema"):
                self.schema_version = ensure_schema(self._conn, migrate=migrate, where=self.url)
                row = self._conn.execute("SELECT value FROM central_meta WHERE key='central_id'").fetchone()
            if row is None:
                raise CentralSchemaError(f"{self.url}: central_meta has no central_id")
            self.central_id = str(row[0])
        except BaseException:  # any failure, an interrupt too: close the half-open connection, re-raise
            self._conn.close()
            raise

    def close(self) -> None:
        try:
            self._conn.close()
        except self._psycopg.Error:
            pass

    def __enter__(self) -> CentralStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _errors(self, what: str) -> Iterator[None]:
        psycopg = self._psycopg
        try:
            yield
        except psycopg.OperationalError as exc:
            raise CentralUnavailableError(f"{self.url}: {what}: {_message(exc)}") from None
        except psycopg.Error as exc:
            raise CentralError(f"{self.url}: {what}: {_message(exc)}") from None

    # ----------------------------------------------------------------- writes

    def apply(self, source: str, station_id: str, rows: Sequence[OutboxRow]) -> ApplyReport:
        """Apply one batch of a station's operations in order, in one transaction, each once.

        Raises CentralUnavailableError when the server goes away (nothing of the
        batch is kept; send it again). A row the server refuses on its merits is
        found by applying the batch again one operation at a time, and refused by
        name; the rest is applied.
        """
        ctx = _Ctx(str(uuid.UUID(source)))
        prepared: list[tuple[OutboxRow, uuid.UUID, list[Stmt]]] = []
        refused: list[CorruptRow] = []
        for r in rows:
            op_id = uuid.UUID(r.op_id)
            try:
                prepared.append((r, op_id, _CENTRAL_OPS[r.op](ctx, r.args, op_id)))
            except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
                refused.append(CorruptRow(r.seq, r.op_id, r.op,
                                          f"arguments do not fit the operation ({type(exc).__name__}: {exc})"))
        try:
            with self._errors("apply"):
                applied, dups, more = self._apply(ctx, station_id, prepared, isolate=False)
        except CentralUnavailableError:
            raise
        except CentralError as exc:
            log.warning("%s; applying the batch one operation at a time to find the refused one", exc)
            with self._errors("apply"):
                applied, dups, more = self._apply(ctx, station_id, prepared, isolate=True)
        return ApplyReport(applied, dups, tuple(sorted(refused + more, key=lambda x: x.seq)))

    def _apply(self, ctx: _Ctx, station_id: str, prepared: Sequence[tuple[OutboxRow, uuid.UUID, list[Stmt]]],
               isolate: bool) -> tuple[int, int, list[CorruptRow]]:
        psycopg = self._psycopg
        conn = self._conn
        src = uuid.UUID(ctx.source)
        refused: list[CorruptRow] = []
        with conn.transaction():
            cur = conn.cursor()
            cur.execute("SELECT pg_advisory_xact_lock(%s)", (_lock_id(src),))
            cur.execute("INSERT INTO sources (source_uuid, station_id) VALUES (%s, %s)"
                        " ON CONFLICT (source_uuid) DO UPDATE SET last_seen=now()", (src, station_id))
            ids = [op_id for _, op_id, _ in prepared]
            done = {row[0] for row in cur.execute(
                "SELECT op_id FROM applied_ops WHERE op_id = ANY(%s)", (ids,)).fetchall()} if ids else set()
            todo = [p for p in prepared if p[1] not in done]
            applied: list[tuple[OutboxRow, uuid.UUID]] = []
            if isolate:
                for r, op_id, stmts in todo:
                    try:
                        with conn.transaction():
                            _send(cur, stmts)
                        applied.append((r, op_id))
                    except psycopg.OperationalError:
                        raise
                    except psycopg.Error as exc:
                        refused.append(CorruptRow(r.seq, r.op_id, r.op,
                                                  f"the central database refused it: {_message(exc)}"))
            else:
                with conn.pipeline():
                    for _, _, stmts in todo:
                        _send(cur, stmts)
                applied = [(r, op_id) for r, op_id, _ in todo]
            if applied:
                cur.executemany("INSERT INTO applied_ops (op_id, source_uuid, seq, op) VALUES (%s,%s,%s,%s)",
                                [(op_id, src, r.seq, r.op) for r, op_id in applied])
            if prepared:
                cur.execute("UPDATE sources SET last_seq = GREATEST(last_seq, %s) WHERE source_uuid=%s",
                            (max(r.seq for r, _, _ in prepared), src))
        return len(applied), len(prepared) - len(todo), refused

    # ----------------------------------------------------------------- reads

    def count(self, table: str, where: str = "", params: Sequence[Any] = ()) -> int:
        """Rows of one table (tests and the bench count what landed)."""
        if not table.isidentifier():
            raise CentralError(f"not a table name: {table!r}")
        with self._errors(f"count {table}"):
            row = self._conn.execute(f"SELECT count(*) FROM {table} {where}", tuple(params)).fetchone()
        return int(row[0]) if row else 0

    def find_runs(self, query: RunQuery) -> list[RunResult]:
        """The runs a report asks for, across every station, oldest first (as RecordStore.find_runs)."""
        board = "EXISTS (SELECT 1 FROM boards b WHERE b.run_key = r.run_key AND {})"
        conditions = (
            ("r.run_id = %s", query.run_id), ("r.lot = %s", query.lot), ("r.station_id = %s", query.station),
            ("r.operator = %s", query.operator), ("r.started_at >= %s", query.since),
            ("r.started_at <= %s", query.until), (board.format("b.serial = %s"), query.serial),
            (board.format("lower(b.uid) = lower(%s)"), query.uid),
        )
        where = [cond for cond, value in conditions if value is not None]
        params: list[Any] = [value for _, value in conditions if value is not None]
        sql = ("SELECT run_key, run_id, station_id, operator, lot, software_version, git_describe, config_hash,"
               " limits_hash, started, ended, config_toml, limits, batch, aborted, paths FROM runs r"
               + (" WHERE " + " AND ".join(where) if where else "")
               + " ORDER BY r.started_at NULLS FIRST, r.run_id")
        with self._errors("read runs"):
            runs = self._conn.execute(sql, tuple(params)).fetchall()
            keys = [r[0] for r in runs]
            per: dict[Any, dict[str, list[Any]]] = {k: {} for k in keys}
            if keys:
                for name, q in (
                    ("results", "SELECT run_key, board, record FROM results WHERE run_key = ANY(%s)"),
                    ("nvm", "SELECT run_key, board, written, verified, sequence, slot, as_found, as_left,"
                            " record_hex, post_write_residual FROM nvm WHERE run_key = ANY(%s)"),
                    ("boards", "SELECT run_key, board, port, transport, uid, serial, firmware FROM boards"
                               " WHERE run_key = ANY(%s)"),
                    ("steps", "SELECT run_key, board, step FROM steps WHERE run_key = ANY(%s)"),
                    # each board's latest attempt (as RecordStore counts a pending board's points)
                    ("points", "SELECT DISTINCT ON (run_key, board) run_key, board, count(*) FROM points"
                               " WHERE run_key = ANY(%s) GROUP BY run_key, board, attempt"
                               " ORDER BY run_key, board, attempt DESC"),
                ):
                    for row in self._conn.execute(q, (keys,)).fetchall():
                        per[row[0]].setdefault(name, []).append(row[1:])
        out = []
        for r in runs:
            run = _run_from_rows(r, per[r[0]])
            boards = tuple(b for b in run.boards if query.matches_board(b))
            if query.filters_boards and not boards:
                continue
            out.append(replace(run, boards=boards))
        return out

    def certificates(self, serial: str | None = None) -> list[dict[str, Any]]:
        sql = "SELECT document FROM certificates" + (" WHERE serial = %s" if serial else "") + " ORDER BY issued"
        with self._errors("read certificates"):
            rows = self._conn.execute(sql, (serial,) if serial else ()).fetchall()
        return [json.loads(r[0]) for r in rows]


def _send(cur: Any, stmts: Sequence[Stmt]) -> None:
    for sql, params, many in stmts:
        if many:
            cur.executemany(sql, params)
        else:
            cur.execute(sql, params)


def _run_from_rows(r: Sequence[Any], parts: Mapping[str, list[Any]]) -> RunResult:
    info = RunInfo(run_id=r[1], station_id=r[2], operator=r[3], lot=r[4], software_version=r[5],
                   git_describe=r[6], config_hash=r[7], limits_hash=r[8], started=r[9], ended=r[10],
                   config_toml=r[11], limits=json.loads(r[12]), batch=json.loads(r[13]))
    nvms = {int(b): nvm_from_record({
        "written": w, "verified": v, "sequence": seq, "slot": slot, "as_found": json.loads(found),
        "as_left": json.loads(left), "record_hex": hexrec,
        "post_write_residual": None if pwr is None else json.loads(pwr)})
        for b, w, v, seq, slot, found, left, hexrec, pwr in parts.get("nvm", [])}
    boards: dict[int, BoardResult] = {}
    for b, record in parts.get("results", []):
        res = board_from_record(json.loads(record))
        nvm = nvms.get(int(b))
        boards[int(b)] = res if nvm is None or nvm == res.nvm else replace(res, nvm=nvm)
    steps = {int(b): str(s) for b, s in parts.get("steps", [])}
    counts = {int(b): int(n) for b, n in parts.get("points", [])}
    known = {int(b): rest for b, *rest in parts.get("boards", [])}
    for b in set(steps) | set(counts):
        known.setdefault(b, ["", "", None, None, None])
    for b, (port, transport, uid, serial, firmware) in known.items():
        if b not in boards:
            boards[b] = pending_board(b, port, transport, uid, serial, firmware, steps.get(b),
                                      nvms.get(b), counts.get(b, 0))
    return RunResult(info=info, boards=tuple(boards[b] for b in sorted(boards)), aborted=bool(r[14]),
                     paths=dict(json.loads(r[15])))


def ensure_schema(conn: Any, *, migrate: bool = True, upto: int | None = None, where: str = "central") -> int:
    """Bring the central schema to this station's version (or `upto`); return the version in force.

    Under a transaction-level advisory lock, so two stations starting together
    migrate once: the second waits, then finds the work done.
    """
    target = CENTRAL_SCHEMA_VERSION if upto is None else upto
    files = migrations()
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (MIGRATION_LOCK,))
        exists = conn.execute("SELECT to_regclass('schema_version') IS NOT NULL").fetchone()[0]
        current = 0
        if exists:
            current = int(conn.execute("SELECT COALESCE(MAX(version), 0) FROM schema_version").fetchone()[0])
        if current > CENTRAL_SCHEMA_VERSION:
            raise CentralSchemaError(
                f"{where}: the central schema is version {current}, newer than this station's"
                f" ({CENTRAL_SCHEMA_VERSION}, imu-cal-station {__version__}); update the station software"
                " before syncing or reporting. Nothing was sent; the records stay queued locally."
            )
        if current >= target:
            return current
        if not migrate:
            raise CentralSchemaError(
                f"{where}: the central schema is version {current}, older than this station's"
                f" ({CENTRAL_SCHEMA_VERSION}); a station syncing to it (station sync) upgrades it"
            )
        if not exists:
            conn.execute("CREATE TABLE schema_version (version integer PRIMARY KEY, name text NOT NULL,"
                         " applied_at timestamptz NOT NULL DEFAULT now(), software text NOT NULL)")
        for version in range(current + 1, target + 1):
            if version not in files:
                raise CentralSchemaError(f"{where}: no migration file for central schema version {version}")
            name, sql = files[version]
            conn.execute(sql)
            conn.execute("INSERT INTO schema_version (version, name, software) VALUES (%s, %s, %s)",
                         (version, name, f"imu-cal-station {__version__}"))
            log.info("%s: central schema migrated to version %d (%s)", where, version, name)
        return target


def _message(exc: BaseException) -> str:
    """A driver error as one safe line (no password can survive, whatever the driver said)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return scrub(text)
