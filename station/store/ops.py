"""The journal's writes: each named operation on JSON-shaped arguments, as SQL on its tables.

One table of operations (``OPS``) serves a normal call of the store (station/store/writer.py)
and a replay of its spool alike, so both run the very same code; ``point_rows`` reads points
back the way ``journal_points`` compares them (one attempt of a board: the latest unless
named), ``point_attempts`` counts each attempt's points.
"""

from __future__ import annotations

import math
import sqlite3
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict
from datetime import UTC, datetime
from typing import Any

from station.errors import JournalConflict
from station.model import AXES, Point
from station.store.codec import (
    board_from_record,
    dumps,
    info_from_record,
    nvm_from_record,
    point_from_record,
)
from station.store.schema import RESULT_COLUMNS

__all__ = ["OPS", "Apply", "now", "point_attempts", "point_rows"]


def real(value: float | None) -> float:
    """SQLite stores NaN as NULL; turn it back so points keep their shape."""
    return math.nan if value is None else float(value)


def now() -> tuple[str, int]:
    ns = time.time_ns()
    iso = datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="microseconds")
    return iso, ns


def same_value(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


# --------------------------------------------------------------------------- operations
# Each write is an operation on JSON-shaped arguments, so a normal call and a spool
# replay run the very same code.

Apply = Callable[[sqlite3.Connection, Mapping[str, Any]], None]


def _op_start_run(conn: sqlite3.Connection, a: Mapping[str, Any]) -> None:
    info = info_from_record(a["info"])
    conn.execute(
        "INSERT INTO runs (run_id, station_id, operator, lot, software_version, git_describe,"
        " config_hash, limits_hash, started, ended, config_toml, limits, batch)"
        " VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)"
        " ON CONFLICT (run_id) DO UPDATE SET station_id=excluded.station_id,"
        " operator=excluded.operator, lot=excluded.lot,"
        " software_version=excluded.software_version, git_describe=excluded.git_describe,"
        " config_hash=excluded.config_hash, limits_hash=excluded.limits_hash,"
        " started=excluded.started, ended=COALESCE(excluded.ended, runs.ended),"
        " config_toml=excluded.config_toml, limits=excluded.limits, batch=excluded.batch",
        (
            info.run_id,
            info.station_id,
            info.operator,
            info.lot,
            info.software_version,
            info.git_describe,
            info.config_hash,
            info.limits_hash,
            info.started,
            info.ended,
            info.config_toml,
            dumps(info.limits),
            dumps(info.batch),
        ),
    )


def _upsert_board(conn: sqlite3.Connection, run_id: str, d: Mapping[str, Any], ns: int) -> None:
    conn.execute(
        "INSERT INTO boards (run_id, board, port, transport, uid, serial, firmware, updated_ns)"
        " VALUES (?,?,?,?,?,?,?,?)"
        " ON CONFLICT (run_id, board) DO UPDATE SET port=excluded.port,"
        " transport=excluded.transport, uid=COALESCE(excluded.uid, boards.uid),"
        " serial=COALESCE(excluded.serial, boards.serial),"
        " firmware=COALESCE(excluded.firmware, boards.firmware), updated_ns=excluded.updated_ns"
        " WHERE excluded.updated_ns >= boards.updated_ns",
        (run_id, d["board"], d["port"], d["transport"], d["uid"], d["serial"], d["firmware"], ns),
    )


def _op_add_board(conn: sqlite3.Connection, a: Mapping[str, Any]) -> None:
    _upsert_board(conn, a["run_id"], a, a["at_ns"])


def _op_journal_points(conn: sqlite3.Connection, a: Mapping[str, Any]) -> None:
    run_id = a["run_id"]
    for d in a["points"]:
        p = point_from_record(d)
        row = (
            run_id,
            p.board,
            p.attempt,
            p.index,
            p.t_us,
            p.temperature,
            *p.gyro,
            *p.accel,
            int(p.gyro_accepted),
            int(p.accel_accepted),
        )
        cur = conn.execute(
            "INSERT INTO points (run_id, board, attempt, idx, t_us, temperature, gx, gy, gz,"
            " ax, ay, az, gyro_accepted, accel_accepted) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?)"
            " ON CONFLICT (run_id, board, attempt, idx) DO NOTHING",
            row,
        )
        if cur.rowcount == 0:
            old = point_rows(conn, run_id, p.board, attempt=p.attempt, index=p.index)
            if not old or not same_value(asdict(old[0]), asdict(p)):
                raise JournalConflict(
                    f"run {run_id} board {p.board}: attempt {p.attempt} point {p.index} is already"
                    f" journaled with different values ({old[0] if old else None} != {p})"
                )


def _op_set_step(conn: sqlite3.Connection, a: Mapping[str, Any]) -> None:
    conn.execute(
        "INSERT INTO steps (run_id, board, step, detail, updated, updated_ns)"
        " VALUES (?,?,?,?,?,?)"
        " ON CONFLICT (run_id, board) DO UPDATE SET step=excluded.step, detail=excluded.detail,"
        " updated=excluded.updated, updated_ns=excluded.updated_ns"
        " WHERE excluded.updated_ns >= steps.updated_ns",
        (a["run_id"], a["board"], a["step"], a["detail"], a["at"], a["at_ns"]),
    )
    if a.get("log", True):  # False: a step queued from an older journal, whose event is queued too
        message = a["step"] if not a["detail"] else f"{a['step']}: {a['detail']}"
        _insert_event(conn, a["run_id"], a["board"], a["at"], a["at_ns"], "step", message)


def _insert_event(
    conn: sqlite3.Connection,
    run_id: str,
    board: int | None,
    at: str,
    at_ns: int,
    level: str,
    message: str,
) -> None:
    conn.execute(
        "INSERT INTO events (run_id, board, at, at_ns, level, message) VALUES (?,?,?,?,?,?)",
        (run_id, board, at, at_ns, level, message),
    )


def _op_log_event(conn: sqlite3.Connection, a: Mapping[str, Any]) -> None:
    _insert_event(conn, a["run_id"], a["board"], a["at"], a["at_ns"], a["level"], a["message"])


def _op_save_nvm(conn: sqlite3.Connection, a: Mapping[str, Any]) -> None:
    n = nvm_from_record(a["nvm"])
    conn.execute(
        "INSERT INTO nvm (run_id, board, written, verified, sequence, slot, as_found, as_left,"
        " record_hex, post_write_residual, updated_ns) VALUES (?,?,?,?,?,?,?,?,?,?,?)"
        " ON CONFLICT (run_id, board) DO UPDATE SET written=excluded.written,"
        " verified=excluded.verified, sequence=excluded.sequence, slot=excluded.slot,"
        " as_found=excluded.as_found, as_left=excluded.as_left,"
        " record_hex=excluded.record_hex, post_write_residual=excluded.post_write_residual,"
        " updated_ns=excluded.updated_ns WHERE excluded.updated_ns >= nvm.updated_ns",
        (
            a["run_id"],
            a["board"],
            int(n.written),
            int(n.verified),
            n.sequence,
            n.slot,
            dumps(n.as_found),
            dumps(n.as_left),
            n.record_hex,
            None if n.post_write_residual is None else dumps(n.post_write_residual),
            a["at_ns"],
        ),
    )


def _op_save_result(conn: sqlite3.Connection, a: Mapping[str, Any]) -> None:
    run_id: str = a["run_id"]
    record: Mapping[str, Any] = a["result"]
    r = board_from_record(record)
    saved, ns = a["at"], a["at_ns"]
    row = (
        run_id,
        r.board,
        r.outcome.value,
        dumps(list(r.reasons)),
        r.failed_step,
        int(r.marginal),
        r.points,
        r.rejected_windows,
        dumps(record),
        saved,
        ns,
    )
    current = conn.execute(
        "SELECT saved_ns FROM results WHERE run_id=? AND board=?", (run_id, r.board)
    ).fetchone()
    if current is not None and current[0] > ns:
        # A replay of an older result than the one in force: keep it as history only.
        conn.execute(
            f"INSERT INTO results_history ({RESULT_COLUMNS}, superseded_ns)"
            " VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
            (*row, current[0]),
        )
        return
    if current is not None:
        conn.execute(
            f"INSERT INTO results_history ({RESULT_COLUMNS}, superseded_ns)"
            f" SELECT {RESULT_COLUMNS}, ? FROM results WHERE run_id=? AND board=?",
            (ns, run_id, r.board),
        )
    conn.execute(
        f"INSERT OR REPLACE INTO results ({RESULT_COLUMNS}) VALUES (?,?,?,?,?,?,?,?,?,?,?)", row
    )
    _upsert_board(conn, run_id, record, ns)
    for table in ("coefficients", "sensors", "checks"):
        conn.execute(f"DELETE FROM {table} WHERE run_id=? AND board=?", (run_id, r.board))
    for name, s in r.sensors.items():
        jump = s.jump or (None, None, None)
        conn.execute(
            "INSERT INTO sensors VALUES (?,?,?,?,?,?,?,?,?)",
            (run_id, r.board, name, s.unit, s.residual_rms, s.residual_max, *jump),
        )
        for piece_name, piece in (("low", s.low), ("high", s.high)):
            for i, axis in enumerate(AXES):
                conn.execute(
                    "INSERT INTO coefficients VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                    (
                        run_id,
                        r.board,
                        name,
                        piece_name,
                        axis,
                        s.unit,
                        piece.n,
                        int(piece.solvable),
                        piece.spread_c,
                        None if piece.slope is None else piece.slope[i],
                        None if piece.intercept is None else piece.intercept[i],
                    ),
                )
    for seq, c in enumerate(r.checks):
        conn.execute(
            "INSERT INTO checks VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (
                run_id,
                r.board,
                seq,
                c.name,
                c.sensor,
                c.piece,
                c.axis,
                c.value,
                c.low,
                c.high,
                c.unit,
                int(c.passed),
                int(c.marginal),
            ),
        )
    _op_save_nvm(conn, {"run_id": run_id, "board": r.board, "nvm": record["nvm"], "at_ns": ns})


def _op_end_run(conn: sqlite3.Connection, a: Mapping[str, Any]) -> None:
    conn.execute(
        "UPDATE runs SET ended=?, aborted=? WHERE run_id=?",
        (a["ended"], int(a["aborted"]), a["run_id"]),
    )


def _op_set_paths(conn: sqlite3.Connection, a: Mapping[str, Any]) -> None:
    conn.execute("UPDATE runs SET paths=? WHERE run_id=?", (dumps(a["paths"]), a["run_id"]))


def _op_save_certificate(conn: sqlite3.Connection, a: Mapping[str, Any]) -> None:
    c = a["certificate"]
    conn.execute(
        "INSERT INTO certificates (cert_id, run_id, board, uid, serial, issued, key_id, demo, document)"
        " VALUES (?,?,?,?,?,?,?,?,?) ON CONFLICT (cert_id) DO NOTHING",
        (c["cert_id"], a["run_id"], a["board"], c.get("uid"), c.get("serial"), c["issued"],
         c["key_id"], int(bool(c.get("demo"))), dumps(c)),
    )


OPS: dict[str, Apply] = {
    "start_run": _op_start_run,
    "add_board": _op_add_board,
    "journal_points": _op_journal_points,
    "set_step": _op_set_step,
    "log_event": _op_log_event,
    "save_nvm": _op_save_nvm,
    "save_result": _op_save_result,
    "end_run": _op_end_run,
    "set_paths": _op_set_paths,
    "save_certificate": _op_save_certificate,
}


def point_rows(
    conn: sqlite3.Connection,
    run_id: str,
    board: int,
    attempt: int | None = None,
    index: int | None = None,
) -> list[Point]:
    """One attempt's points of a board in index order; ``attempt`` None: its latest attempt
    (the one a resume continues and a report counts)."""
    sql = (
        "SELECT board, idx, t_us, temperature, gx, gy, gz, ax, ay, az, gyro_accepted,"
        " accel_accepted, attempt FROM points WHERE run_id=? AND board=? AND attempt ="
        " COALESCE(?, (SELECT MAX(attempt) FROM points WHERE run_id=? AND board=?))"
    )
    params: tuple[Any, ...] = (run_id, board, attempt, run_id, board)
    if index is not None:
        sql += " AND idx=?"
        params += (index,)
    sql += " ORDER BY idx"
    out = []
    for row in conn.execute(sql, params):
        out.append(
            Point(
                board=row[0],
                index=row[1],
                t_us=row[2],
                temperature=real(row[3]),
                gyro=(real(row[4]), real(row[5]), real(row[6])),
                accel=(real(row[7]), real(row[8]), real(row[9])),
                gyro_accepted=bool(row[10]),
                accel_accepted=bool(row[11]),
                attempt=row[12],
            )
        )
    return out


def point_attempts(conn: sqlite3.Connection, run_id: str, board: int) -> dict[int, int]:
    """{attempt: points journaled} of one board, oldest attempt first."""
    return {
        int(a): int(n)
        for a, n in conn.execute(
            "SELECT attempt, count(*) FROM points WHERE run_id=? AND board=?"
            " GROUP BY attempt ORDER BY attempt",
            (run_id, board),
        )
    }
