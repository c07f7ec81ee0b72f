"""A board retried from zero reaches the factory with both attempts' points (real PostgreSQL).

The station side is a schema-3 database (tests/station/test_records_retry.py) migrated on open,
whose board is then retried from zero: its outbox holds the first attempt's points as a
schema-3 station queued them (no attempt named) and the retry's as attempt 2.
"""

from __future__ import annotations

import dataclasses
import uuid
from pathlib import Path

import psycopg

from station.factory.sync import sync_once
from station.store import RecordStore
from station.store.central import CentralStore, ensure_schema
from station.store.outbox import Outbox
from station.store.query import RunQuery
from tests.station.test_records_retry import write_v3_database


def _attempts(url: str) -> dict[int, int]:
    with psycopg.connect(url) as conn:
        return {int(a): int(n) for a, n in conn.execute(
            "SELECT attempt, count(*) FROM points GROUP BY attempt ORDER BY attempt")}


def _primary_key(url: str) -> list[str]:
    with psycopg.connect(url) as conn:
        return [str(r[0]) for r in conn.execute(
            "SELECT a.attname FROM pg_index i JOIN pg_attribute a ON a.attrelid = i.indrelid"
            " AND a.attnum = ANY(i.indkey) WHERE i.indrelid = 'points'::regclass AND i.indisprimary"
            " ORDER BY array_position(i.indkey, a.attnum)")]


def test_a_retried_boards_attempts_both_reach_the_factory(tmp_path: Path, central_url: str) -> None:
    db = tmp_path / "v3.db"
    old = write_v3_database(db, "R3", 6)
    with RecordStore(db) as store:  # migrated to schema 4 here
        retried = [dataclasses.replace(p, attempt=2, gyro=(9.0, 9.0, 9.0)) for p in old[:2]]
        store.journal_points("R3", retried)
    with Outbox(db) as ob, CentralStore(central_url) as central:
        first = sync_once(ob, central)
        again = sync_once(ob, central)
        (theirs,) = central.find_runs(RunQuery(run_id="R3"))
    assert (first.sent, first.refused, first.error) == (3, (), "") and again.sent == 0
    assert _attempts(central_url) == {1: 6, 2: 2}
    assert _primary_key(central_url) == ["board_key", "attempt", "idx"]
    with RecordStore(db, readonly=True) as store:
        ours = store.load_run("R3", include_pending=True)
    # a pending board counts its latest attempt's points, in both stores
    assert theirs == ours and ours.boards[0].points == 2


def test_a_version_2_central_schema_keeps_its_points_as_attempt_1(central_url: str) -> None:
    bk, rk = uuid.uuid4(), uuid.uuid4()
    with psycopg.connect(central_url, autocommit=True) as conn:
        assert ensure_schema(conn, upto=2) == 2
        conn.execute(
            "INSERT INTO points (board_key, idx, run_key, board, t_us, temperature, gx, gy, gz, ax, ay, az,"
            " gyro_accepted, accel_accepted) VALUES (%s, 0, %s, 0, 0, 20, 0, 0, 0, 0, 0, 0, true, true)",
            (bk, rk))
    with CentralStore(central_url) as central:
        assert central.schema_version == 3
    assert _attempts(central_url) == {1: 1}
    assert _primary_key(central_url) == ["board_key", "attempt", "idx"]
    with psycopg.connect(central_url, autocommit=True) as conn:  # the retry's index 0 now fits
        conn.execute(
            "INSERT INTO points (board_key, attempt, idx, run_key, board, t_us, gyro_accepted,"
            " accel_accepted) VALUES (%s, 2, 0, %s, 0, 5, true, true)", (bk, rk))
    assert _attempts(central_url) == {1: 1, 2: 1}
