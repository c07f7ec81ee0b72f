"""A board retried from zero journals its new points beside the old ones, and a resume
continues the latest attempt.

The engine runs in-process with the mock firmware behind a fake link (tests/station/test_run.py),
and writes to a real SQLite store: the board FAILs its limits, the operator retries it (a
retry from zero, since it did not fail inside its NVM transaction), and the retried attempt's
points, which start again at index 0, must reach the journal.
"""

from __future__ import annotations

import dataclasses
import sqlite3
import time
from pathlib import Path

import pytest

from firmware_protocol.demo import DEMO_SECRET
from station.config import Config
from station.errors import JournalConflict, RecordError
from station.model import Outcome, Point, ResumeEntry, RunInfo, Step, Target, Transport
from station.run.engine import Engine
from station.run.resume import resume_entries
from station.store import SCHEMA_VERSION, RecordStore
from tests.station.test_run import FakeBoard, FakeLink, RampSource, fast_config

URL = "fake://board0"
UID = bytes(range(12))


def _failing_config() -> Config:
    """A gyro slope limit the mock board cannot meet: it FAILs at judge, outside the NVM
    transaction, so a retry starts from zero."""
    cfg = fast_config()
    return dataclasses.replace(cfg, limits=dataclasses.replace(
        cfg.limits, gyro=dataclasses.replace(cfg.limits.gyro, slope_max=(0.005, 0.1, 0.1))))


def _engine(cfg: Config, boards: dict[str, FakeBoard], store: RecordStore,
            resume: dict[str, ResumeEntry] | None = None, resume_info: RunInfo | None = None) -> Engine:
    eng = Engine(cfg, [Target(Transport.SERIAL, url=URL)], secret=lambda: DEMO_SECRET, store=store,
                 link_factory=lambda t: FakeLink(boards[t.url]), resume=resume,
                 resume_info=resume_info)
    eng.pump.interval_s = 0.001
    return eng


def _wait_for_points(eng: Engine, n: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while len(eng.points_of(0)) < n and time.monotonic() < deadline:
        time.sleep(0.002)
    assert len(eng.points_of(0)) >= n


def test_a_board_retried_from_zero_journals_its_new_attempt_and_resumes_from_it(tmp_path: Path) -> None:
    cfg = _failing_config()
    # the retried board is the same board (same UID) whose noise differs this time
    boards = {URL: FakeBoard(uid=UID)}
    store = RecordStore(tmp_path / "s.db")
    eng = _engine(cfg, boards, store)
    run_id = eng.info.run_id
    try:
        eng.start()
        assert eng.wait(60)
        first = eng.runners[0].result
        assert first is not None and first.outcome == Outcome.FAIL and first.failed_step is None
        attempt1 = eng.points_of(0)
        assert len(attempt1) >= 10 and store.load_points(run_id, 0) == attempt1
        boards[URL] = FakeBoard(uid=UID, source=RampSource(seed=4))
        assert eng.retry_board(0)  # failed outside the NVM transaction: from zero
        # stop the retried attempt partway through its collection, as a crash would
        _wait_for_points(eng, 5)
        boards[URL].frozen = True  # no more board time: the retry cannot finish collecting
        eng.abort()
        assert eng.wait(30)
    finally:
        eng.close()
    eng.result()
    retried = eng.points_of(0)
    assert retried and retried[0].index == 0 and retried[0] != attempt1[0]
    # nothing the station accepted was refused by its journal ...
    assert eng.store_errors == []
    # ... the latest attempt is what the journal gives back, the earlier one is kept beside it
    assert store.load_points(run_id, 0) == retried
    assert {p.attempt for p in retried} == {2}
    assert store.load_points(run_id, 0, attempt=1) == attempt1
    assert store.point_attempts(run_id, 0) == {1: len(attempt1), 2: len(retried)}
    # the run's log says when the second attempt began (results_history has the first's result)
    assert any(m == "retry requested by operator (points attempt 2, from zero)"
               for _, _, m in store.load_events(run_id, 0))
    assert [r.outcome for r in store.load_result_history(run_id, 0)] == [Outcome.FAIL]
    pending = store.load_run(run_id, include_pending=True).boards[0]
    assert pending.outcome == Outcome.ABORTED and pending.points == len(retried)

    # the resume restores the retried attempt's points and continues that attempt
    entries, info = resume_entries(store, run_id)
    entry = entries[UID.hex()]
    assert list(entry.points) == retried and entry.step == Step.COLLECT.value
    boards[URL] = FakeBoard(uid=UID, source=RampSource(seed=5))
    resumed = _engine(cfg, boards, store, resume=entries, resume_info=info)
    try:
        resumed.start()
        assert resumed.wait(60)
    finally:
        resumed.close()
    resumed.result()
    assert resumed.store_errors == []
    final = resumed.points_of(0)
    assert final[: len(retried)] == retried and len(final) > len(retried)
    assert [p.index for p in final] == list(range(len(final)))
    assert {p.attempt for p in final} == {2}
    assert store.load_points(run_id, 0) == final
    assert store.load_points(run_id, 0, attempt=1) == attempt1
    store.close()


def test_the_points_journal_keys_points_by_attempt(tmp_path: Path) -> None:
    """At the store's own interface: the same index in another attempt is a new point, the
    same point again is a no-op, a different point under a taken key is refused."""
    def pt(attempt: int, i: int, g: float) -> Point:
        return Point(0, i, i * 1000, 20.0 + i, (g, 0.0, 0.0), (0.0, 0.0, g), attempt=attempt)

    with RecordStore(tmp_path / "s.db") as s:
        a1 = [pt(1, i, 0.1) for i in range(4)]
        a2 = [pt(2, i, 0.2) for i in range(2)]
        s.journal_points("R", a1)
        s.journal_points("R", a2 + [Point(1, 0, 0, 21.0, (0.0,) * 3, (0.0,) * 3)])
        s.journal_points("R", a2)  # a resume journaling the same points again
        assert s.load_points("R", 0) == a2
        assert s.load_points("R", 0, attempt=1) == a1
        assert s.load_points("R", 0, attempt=3) == []
        assert s.load_points("R", 1) == [Point(1, 0, 0, 21.0, (0.0,) * 3, (0.0,) * 3)]
        assert s.point_attempts("R", 0) == {1: 4, 2: 2}
        with pytest.raises(RecordError, match="attempt 2 point 1 is already journaled with different"):
            s.journal_points("R", [pt(2, 1, 0.3)])
        assert s.load_points("R", 0) == a2


def test_one_boards_conflict_does_not_take_the_other_boards_points_of_the_round(
        tmp_path: Path) -> None:
    """The pump journals one round of every board in one write. A board whose point differs
    from the one under its key (a resume that swapped two boards' ports) is refused; the
    other boards' points of that round are journaled all the same (before: all lost)."""
    def pt(board: int, i: int, g: float) -> Point:
        return Point(board, i, i * 1000, 20.0 + i, (g, 0.0, 0.0), (0.0, 0.0, g))

    with RecordStore(tmp_path / "s.db") as s:
        s.journal_points("R", [pt(0, 0, 0.1)])
        round_ = [pt(0, 0, 0.9), pt(0, 1, 0.9), pt(1, 0, 0.2), pt(2, 0, 0.3), pt(2, 1, 0.3)]
        with pytest.raises(JournalConflict, match="board 0: attempt 1 point 0") as err:
            s.journal_points("R", round_)
        assert "board 1" not in str(err.value) and "board 2" not in str(err.value)
        assert isinstance(err.value, RecordError)
        assert s.load_points("R", 0) == [pt(0, 0, 0.1)]  # the conflicting board: as it was
        assert s.load_points("R", 1) == [pt(1, 0, 0.2)]
        assert s.load_points("R", 2) == [pt(2, 0, 0.3), pt(2, 1, 0.3)]
        assert s.spool_pending() == 0  # refused on its merits, not spooled


# -- a database of the previous schema (3): points keyed by (run_id, board, idx) -------------

def _v3_points_sql() -> str:
    """The points table as schema 3 made it: no attempt, keyed by (run_id, board, idx)."""
    from station.store.schema import POINTS_SQL

    new = POINTS_SQL.format(table="points")
    old = new.replace("    attempt INTEGER NOT NULL DEFAULT 1,\n", "").replace("board, attempt, idx", "board, idx")
    assert "attempt" not in old
    return old



def v3_points(run_id: str, n: int) -> list[Point]:
    return [Point(0, i, i * 1_000_000, -20.0 + 3 * i, (0.1 * i, 0.0, -0.1), (0.0, 0.001 * i, 0.0))
            for i in range(n)]


def write_v3_database(db: Path, run_id: str, n: int) -> list[Point]:
    """A schema-3 station database with one run whose board 0 journaled `n` points, queued in
    its outbox the way a schema-3 station queued them (point records with no attempt)."""
    from station.store.codec import dumps, info_to_record
    from station.store.outbox import enqueue
    from station.store.schema import POINTS_SQL, SCHEMA_SQL
    from tests.station.samples import sample_info

    v3 = SCHEMA_SQL.replace(POINTS_SQL.format(table="points"), _v3_points_sql())
    assert v3 != SCHEMA_SQL and "attempt" not in v3
    pts = v3_points(run_id, n)
    con = sqlite3.connect(db)
    con.executescript(v3)
    con.execute("INSERT INTO meta (key, value) VALUES ('db_uuid', ?)", ("3" * 32,))
    info = sample_info(run_id)
    con.execute(
        "INSERT INTO runs (run_id, station_id, operator, lot, software_version, git_describe,"
        " config_hash, limits_hash, started, config_toml, limits) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
        (run_id, info.station_id, info.operator, info.lot, info.software_version, info.git_describe,
         info.config_hash, info.limits_hash, info.started, info.config_toml, dumps(info.limits)))
    enqueue(con, "a" * 32, "start_run", dumps({"info": info_to_record(info)}), 1)
    con.executemany(
        "INSERT INTO points VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
        [(run_id, p.board, p.index, p.t_us, p.temperature, *p.gyro, *p.accel, 1, 1) for p in pts])
    records = [{k: v for k, v in dataclasses.asdict(p).items() if k != "attempt"} for p in pts]
    enqueue(con, "b" * 32, "journal_points", dumps({"run_id": run_id, "points": records}), 2)
    con.execute("PRAGMA user_version = 3")
    con.commit()
    con.close()
    return pts


def test_a_version_3_database_is_migrated_and_its_points_become_attempt_1(tmp_path: Path) -> None:
    db = tmp_path / "v3.db"
    old = write_v3_database(db, "R3", 6)
    copy = tmp_path / "v3-copy.db"
    copy.write_bytes(db.read_bytes())
    # a report (read-only) does not migrate: it says who will
    with pytest.raises(RecordError, match="schema version 3 is older .* open it once read-write"):
        RecordStore(copy, readonly=True)
    with RecordStore(db) as s:
        assert s.load_points("R3", 0) == old and {p.attempt for p in old} == {1}
        assert s.point_attempts("R3", 0) == {1: 6}
        assert s.outbox_last_seq() == 2  # nothing queued twice: the points were queued at 3
        retried = [dataclasses.replace(p, attempt=2, gyro=(9.0, 9.0, 9.0)) for p in old[:2]]
        s.journal_points("R3", retried)  # the collision schema 3 refused
        assert s.load_points("R3", 0) == retried and s.load_points("R3", 0, attempt=1) == old
    con = sqlite3.connect(db)
    try:
        assert con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 4
        pk = [r[1] for r in sorted(con.execute("PRAGMA table_info(points)"), key=lambda r: r[5]) if r[5]]
        assert pk == ["run_id", "board", "attempt", "idx"]
        assert con.execute("SELECT count(*) FROM sqlite_master WHERE name='points_v4'").fetchone()[0] == 0
    finally:
        con.close()
