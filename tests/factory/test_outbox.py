"""The outbox: every operation queued in the same transaction as its write, checked on the way out.

No server here: these are the station's side of the promise (nothing journaled
without being queued, no queued row lost or doubled, a damaged row named).
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from station.errors import RecordError
from station.model import Step
from station.store import RecordStore
from station.store import writer as store_writer
from station.store.outbox import CorruptRow, Outbox, OutboxRow, row_crc
from station.store.query import RunQuery
from station.store.schema import SCHEMA_VERSION, V3_SQL
from tests.factory import lot


def _journal_counts(db: Path) -> tuple[int, int, int]:
    con = sqlite3.connect(db)
    try:
        return tuple(con.execute(f"SELECT count(*) FROM {t}").fetchone()[0]  # type: ignore[return-value]
                     for t in ("points", "steps", "outbox"))
    finally:
        con.close()


def test_every_write_is_queued_once_in_order(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    with RecordStore(db) as store:
        lot.write_batch(store, "R1", "L1", 3, n_points=8)
        n = store.outbox_last_seq()
        assert len(store.db_uuid) == 32
    with Outbox(db) as ob:
        rows = ob.read_after(0, 10_000)
    assert all(isinstance(r, OutboxRow) for r in rows)
    assert [r.seq for r in rows] == list(range(1, n + 1))
    ops = [r.op for r in rows]
    assert ops[0] == "start_run" and ops[-1] == "end_run"
    assert ops.count("save_result") == 3 and ops.count("set_step") == 3 * len(lot.STEPS)
    assert len({r.op_id for r in rows}) == n
    # the queued arguments are the ones applied: the points journaled are the points queued
    queued_points = sum(len(r.args["points"]) for r in rows if r.op == "journal_points")
    assert queued_points == _journal_counts(db)[0] == 3 * 8


def test_a_write_that_cannot_be_queued_is_not_journaled_either(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """One transaction: when the outbox insert fails, the step is not applied (it is spooled)."""
    db = tmp_path / "s.db"
    store = RecordStore(db)
    store.start_run(lot.info("R1", "L1"))
    before = _journal_counts(db)

    def broken(*a: object, **k: object) -> None:
        raise sqlite3.OperationalError("disk I/O error")

    monkeypatch.setattr(store_writer, "enqueue", broken)
    with pytest.raises(RecordError, match="spooled"):
        store.set_step("R1", 0, Step.COLLECT.value)
    assert _journal_counts(db) == before  # neither the step nor its queue row
    monkeypatch.undo()
    assert store.replay_spool() == 1
    points, steps, outbox = _journal_counts(db)
    assert (steps, outbox) == (before[1] + 1, before[2] + 1)
    store.close()
    # the replayed operation is queued under the spool line's id: a second replay adds nothing
    with Outbox(db) as ob:
        last = ob.read_after(0, 100)[-1]
    assert isinstance(last, OutboxRow) and last.op == "set_step"
    assert _journal_counts(db)[2] == before[2] + 1


def test_a_damaged_outbox_row_is_named_not_sent(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    with RecordStore(db) as store:
        lot.write_batch(store, "R1", "L1", 2, n_points=4)
    con = sqlite3.connect(db)
    con.execute("UPDATE outbox SET args = substr(args, 1, 10) || 'X' || substr(args, 12) WHERE seq = 5")
    con.execute("UPDATE outbox SET args = '{not json' , crc = ? WHERE seq = 6",
                (row_crc(con.execute("SELECT op_id FROM outbox WHERE seq=6").fetchone()[0],
                         con.execute("SELECT op FROM outbox WHERE seq=6").fetchone()[0], "{not json"),))
    con.commit()
    con.close()
    with Outbox(db) as ob:
        rows = ob.read_after(0, 1000)
    bad = {r.seq: r for r in rows if isinstance(r, CorruptRow)}
    assert set(bad) == {5, 6}
    assert "CRC-32" in bad[5].reason and "outbox row 5" in bad[5].describe()
    assert "not JSON" in bad[6].reason
    assert sum(isinstance(r, OutboxRow) for r in rows) == len(rows) - 2


def _downgrade_to_v2(db: Path) -> None:
    con = sqlite3.connect(db)
    for statement in V3_SQL.split(";"):
        if "CREATE TABLE" in statement:
            con.execute(f"DROP TABLE {statement.split('CREATE TABLE')[1].split('(')[0].strip()}")
    con.execute("PRAGMA user_version = 2")
    con.commit()
    con.close()


def test_an_upgraded_database_queues_its_history_and_names_a_row_it_cannot_read(tmp_path: Path) -> None:
    db = tmp_path / "old.db"
    with RecordStore(db) as store:
        lot.write_batch(store, "R1", "L1", 4, n_points=8)
        lot.write_batch(store, "R2", "L1", 2, n_points=8, uid_base=100)
        before = store.find_runs(RunQuery())
    _downgrade_to_v2(db)
    con = sqlite3.connect(db)
    con.execute("UPDATE results SET record = '{\"torn' WHERE run_id='R1' AND board=2")
    con.commit()
    con.close()
    with RecordStore(db) as store:  # the migration to 3 runs here
        assert store.outbox_last_seq() > 0
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    con.close()
    with Outbox(db) as ob:
        rejected = ob.rejected_at_migration()
        rows = ob.read_after(0, 100_000)
    assert len(rejected) == 1
    assert rejected[0][0] == "results[run_id=R1, board=2]" and "cannot be read" in rejected[0][1]
    ops = [r for r in rows if isinstance(r, OutboxRow)]
    assert len(ops) == len(rows)
    results = [r for r in ops if r.op == "save_result"]
    assert sorted((r.args["run_id"], r.args["result"]["board"]) for r in results) == [
        ("R1", 0), ("R1", 1), ("R1", 3), ("R2", 0), ("R2", 1)]
    points = sum(len(r.args["points"]) for r in ops if r.op == "journal_points")
    assert points == 6 * 8
    starts = [r.args["info"]["run_id"] for r in ops if r.op == "start_run"]
    assert starts == ["R1", "R2"]
    # step rows do not log a second event: the events are queued themselves
    steps = [r for r in ops if r.op == "set_step"]
    assert steps and all(r.args["log"] is False for r in steps)
    events = [r for r in ops if r.op == "log_event"]
    assert len(events) == sum(len(run.boards) for run in before) * (len(lot.STEPS) + 1)


def test_outbox_refuses_a_database_of_another_version(tmp_path: Path) -> None:
    db = tmp_path / "old.db"
    RecordStore(db).close()
    _downgrade_to_v2(db)
    with pytest.raises(RecordError, match="schema version 2"):
        Outbox(db)


def test_positions_never_move_back(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    with RecordStore(db) as store:
        lot.write_batch(store, "R1", "L1", 1, n_points=4)
    with Outbox(db) as ob:
        ob.advance("c1", "postgresql://x@h/db", 10)
        ob.advance("c1", "postgresql://x@h/db", 4)
        assert ob.position("c1") == 10
        assert ob.position("c2") == 0
        assert ob.position_for_url("postgresql://x@h/db") == 10
        assert ob.pending("c1") == ob.last_seq() - 10
