"""Queue what a version-2 database already holds, so an upgraded station's history reaches the factory.

Why at migration time, in the migration's transaction: from version 3 on every
write is queued as it is applied; the runs journaled before the upgrade would
otherwise never leave the station. Each journal row is turned back into the
operation that wrote it (a step row into a ``set_step`` that logs no second
event, since the events are queued themselves). A row that cannot be read (a
damaged JSON record, say) is refused by name into ``outbox_rejected`` and
logged; every other row is queued, so one bad row loses nothing else.
"""

from __future__ import annotations

import json
import logging
import math
import sqlite3
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

from station.store.codec import board_from_record, dumps, info_from_record, nvm_from_record
from station.store.outbox import enqueue

__all__ = ["backfill"]

log = logging.getLogger(__name__)

POINTS_PER_OP = 200


def _nan(v: Any) -> float:
    return math.nan if v is None else float(v)


def backfill(conn: sqlite3.Connection) -> tuple[int, int]:
    """Queue every journaled record in the order a run writes them; (queued, rejected)."""
    queued = rejected = 0

    def put(op: str, args: dict[str, Any]) -> None:
        nonlocal queued
        enqueue(conn, uuid.uuid4().hex, op, dumps(args), time.time_ns())
        queued += 1

    def each(source: Callable[[Any], str], rows: list[Any], make: Callable[[Any], Iterator[tuple[str, dict[str, Any]]]]) -> None:
        nonlocal rejected
        for row in rows:
            try:
                ops = list(make(row))
            except (ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
                reason = f"cannot be read: {type(exc).__name__}: {exc}"
                conn.execute("INSERT INTO outbox_rejected (source, reason, at_ns) VALUES (?,?,?)",
                             (source(row), reason, time.time_ns()))
                log.error("migration to schema 3: journal row %s %s; not queued for the factory",
                          source(row), reason)
                rejected += 1
                continue
            for op, args in ops:
                put(op, args)

    runs = conn.execute(
        "SELECT run_id, station_id, operator, lot, software_version, git_describe, config_hash,"
        " limits_hash, started, ended, config_toml, limits, batch, aborted, paths FROM runs"
        " ORDER BY rowid").fetchall()

    def run_ops(r: Any) -> Iterator[tuple[str, dict[str, Any]]]:
        info = {"run_id": r[0], "station_id": r[1], "operator": r[2], "lot": r[3],
                "software_version": r[4], "git_describe": r[5], "config_hash": r[6],
                "limits_hash": r[7], "started": r[8], "ended": None, "config_toml": r[10],
                "limits": json.loads(r[11]), "batch": json.loads(r[12])}
        info_from_record(info)
        yield "start_run", {"info": info}

    def one_run(run: Any) -> None:
        run_id = run[0]
        each(lambda r: f"runs[run_id={r[0]}]", [run], run_ops)
        each(lambda r: f"boards[run_id={run_id}, board={r[0]}]", conn.execute(
            "SELECT board, port, transport, uid, serial, firmware, updated_ns FROM boards"
            " WHERE run_id=? ORDER BY board", (run_id,)).fetchall(),
            lambda r: iter([("add_board", {"run_id": run_id, "board": int(r[0]), "port": str(r[1]),
                                           "transport": str(r[2]), "uid": r[3], "serial": r[4],
                                           "firmware": r[5], "at_ns": int(r[6])})]))
        each(lambda r: f"events[id={r[0]}]", conn.execute(
            "SELECT id, board, at, at_ns, level, message FROM events WHERE run_id=? ORDER BY id",
            (run_id,)).fetchall(),
            lambda r: iter([("log_event", {"run_id": run_id, "board": r[1], "level": str(r[4]),
                                           "message": str(r[5]), "at": str(r[2]), "at_ns": int(r[3])})]))
        each(lambda r: f"steps[run_id={run_id}, board={r[0]}]", conn.execute(
            "SELECT board, step, detail, updated, updated_ns FROM steps WHERE run_id=? ORDER BY board",
            (run_id,)).fetchall(),
            lambda r: iter([("set_step", {"run_id": run_id, "board": int(r[0]), "step": str(r[1]),
                                          "detail": str(r[2]), "at": str(r[3]), "at_ns": int(r[4]),
                                          "log": False})]))
        boards = [int(b) for (b,) in conn.execute(
            "SELECT DISTINCT board FROM points WHERE run_id=? ORDER BY board", (run_id,))]
        for board in boards:
            pts = conn.execute(
                "SELECT idx, t_us, temperature, gx, gy, gz, ax, ay, az, gyro_accepted, accel_accepted"
                " FROM points WHERE run_id=? AND board=? ORDER BY idx", (run_id, board)).fetchall()
            chunks = [pts[i:i + POINTS_PER_OP] for i in range(0, len(pts), POINTS_PER_OP)]

            def point_ops(chunk: Any, board: int = board) -> Iterator[tuple[str, dict[str, Any]]]:
                yield "journal_points", {"run_id": run_id, "points": [
                    {"board": board, "index": int(p[0]), "t_us": int(p[1]), "temperature": _nan(p[2]),
                     "gyro": [_nan(p[3]), _nan(p[4]), _nan(p[5])],
                     "accel": [_nan(p[6]), _nan(p[7]), _nan(p[8])],
                     "gyro_accepted": bool(p[9]), "accel_accepted": bool(p[10])} for p in chunk]}

            def where(c: Any, board: int = board) -> str:
                return f"points[run_id={run_id}, board={board}, idx={c[0][0]}..]"

            each(where, chunks, point_ops)

        def nvm_ops(r: Any) -> Iterator[tuple[str, dict[str, Any]]]:
            d = {"written": bool(r[1]), "verified": bool(r[2]), "sequence": r[3], "slot": r[4],
                 "as_found": json.loads(r[5]), "as_left": json.loads(r[6]), "record_hex": r[7],
                 "post_write_residual": None if r[8] is None else json.loads(r[8])}
            nvm_from_record(d)
            yield "save_nvm", {"run_id": run_id, "board": int(r[0]), "nvm": d, "at_ns": int(r[9])}

        each(lambda r: f"nvm[run_id={run_id}, board={r[0]}]", conn.execute(
            "SELECT board, written, verified, sequence, slot, as_found, as_left, record_hex,"
            " post_write_residual, updated_ns FROM nvm WHERE run_id=? ORDER BY board",
            (run_id,)).fetchall(), nvm_ops)

        def result_ops(r: Any) -> Iterator[tuple[str, dict[str, Any]]]:
            record = json.loads(r[1])
            board_from_record(record)
            yield "save_result", {"run_id": run_id, "result": record, "at": str(r[2]), "at_ns": int(r[3])}

        for table, key in (("results_history", "id"), ("results", "board")):
            def named(r: Any, table: str = table, key: str = key) -> str:
                return f"{table}[run_id={run_id}, {key}={r[0]}]"

            each(named, conn.execute(f"SELECT {key}, record, saved, saved_ns FROM {table} WHERE run_id=?"
                              " ORDER BY saved_ns", (run_id,)).fetchall(), result_ops)
        if run[9] is not None:
            put("end_run", {"run_id": run_id, "ended": run[9], "aborted": bool(run[13])})
        try:
            paths = json.loads(run[14])
        except ValueError:
            paths = None
        if paths:
            put("set_paths", {"run_id": run_id, "paths": paths})

    for run in runs:
        one_run(run)
    if queued or rejected:
        log.info("migration to schema 3: %d journaled record(s) queued for the factory, %d refused",
                 queued, rejected)
    return queued, rejected
