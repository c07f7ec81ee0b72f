"""RecordStore: round trips, journal idempotence, crash survival, spool and replay.

The sample builders at the top are also used by test_exports, test_plots and
test_report_cmd (loaded by path), so every test speaks about the same two boards.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from station.errors import RecordError
from station.model import (
    NvmOutcome,
    Outcome,
    Point,
    Step,
)
from station.store import SCHEMA_VERSION, RecordStore
from tests.station.samples import (  # noqa: F401
    BREAKPOINT,
    REPO,
    TRUE_LINES,
    _checks,
    _sensor,
    sample_boards,
    sample_info,
    sample_points,
    sample_run,
    store_sample_run,
    true_offset,
    truth_dict,
)

# --------------------------------------------------------------------------- tests


@pytest.fixture
def store(tmp_path: Path) -> Any:
    s = RecordStore(tmp_path / "station.db")
    yield s
    s.close()


def test_round_trip_equal(store: RecordStore) -> None:
    run = sample_run()
    store_sample_run(store, run)
    loaded = store.load_run(run.info.run_id)
    assert loaded == run
    assert loaded.boards[0].truth == truth_dict()
    assert isinstance(loaded.boards[0].outcome, Outcome)
    assert store.runs() == [run.info]
    assert store.unfinished_runs() == []
    assert store.load_steps(run.info.run_id) == {0: "done", 1: "done"}


def test_round_trip_after_reopen(tmp_path: Path) -> None:
    run = sample_run()
    with RecordStore(tmp_path / "a.db") as s:
        store_sample_run(s, run)
    with RecordStore(tmp_path / "a.db", readonly=True) as s:
        assert s.load_run(run.info.run_id) == run
        with pytest.raises(RecordError, match="read-only"):
            s.log_event(run.info.run_id, 0, "info", "nope")
    assert not (tmp_path / "a.db.spool.jsonl").exists()


def test_schema_and_pragmas(store: RecordStore, tmp_path: Path) -> None:
    conn = sqlite3.connect(tmp_path / "station.db")
    try:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    finally:
        conn.close()
    for t in ("runs", "boards", "results", "results_history", "points", "steps", "nvm", "events"):
        assert t in tables
    assert store._conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL


def test_refuses_newer_schema_and_foreign_db(tmp_path: Path) -> None:
    newer = tmp_path / "newer.db"
    conn = sqlite3.connect(newer)
    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    conn.close()
    with pytest.raises(RecordError, match="newer"):
        RecordStore(newer)
    foreign = tmp_path / "foreign.db"
    conn = sqlite3.connect(foreign)
    conn.execute("CREATE TABLE t (x)")
    conn.close()
    with pytest.raises(RecordError, match="not a station database"):
        RecordStore(foreign)
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(RecordError):
        RecordStore(junk)


def test_journal_idempotent(store: RecordStore) -> None:
    pts = sample_points(0)
    store.journal_points("r", pts[:10])
    store.journal_points("r", pts[:10])  # a resume re-journals what it rebuilt from
    store.journal_points("r", pts[5:])  # overlapping batch
    store.journal_points("r", [])
    assert store.load_points("r", 0) == pts
    assert store.load_points("r", 1) == []
    with pytest.raises(RecordError, match="different values"):
        store.journal_points("r", [dataclasses.replace(pts[3], temperature=99.0)])
    assert store.load_points("r", 0) == pts
    assert not store.spool_path.exists()  # a conflict is not a storage failure


def test_points_ordered_by_index(store: RecordStore) -> None:
    pts = sample_points(2)
    store.journal_points("r", list(reversed(pts)))
    assert [p.index for p in store.load_points("r", 2)] == list(range(len(pts)))


def test_points_survive_without_close(tmp_path: Path) -> None:
    path = tmp_path / "crash.db"
    first = RecordStore(path)
    first.start_run(sample_info())
    first.journal_points("r", sample_points(0))
    first.set_step("r", 0, Step.COLLECT.value, "12 points")
    # no close(): a second process (or a restarted station) opens the same file
    second = RecordStore(path)
    assert second.load_points("r", 0) == sample_points(0)
    assert second.load_steps("r") == {0: "collect"}
    assert second.unfinished_runs() == [sample_info().run_id]
    second.close()
    first.close()


def test_points_survive_sigkill(tmp_path: Path) -> None:
    """A real crash: the writer process is killed right after journal_points returns."""
    path = tmp_path / "killed.db"
    script = f"""
import os, signal, sys
sys.path.insert(0, {str(REPO)!r})
sys.path.insert(0, {str(Path(__file__).parent)!r})
from station.store import RecordStore
from station.model import Point
s = RecordStore({str(path)!r})
s.journal_points("r", [Point(0, i, i, 20.0 + i, (0.1, 0.2, 0.3), (0.0, 0.0, 0.01)) for i in range(7)])
s.set_step("r", 0, "collect")
os.kill(os.getpid(), signal.SIGKILL)
"""
    proc = subprocess.run([sys.executable, "-c", script], timeout=30, capture_output=True)
    assert proc.returncode == -9, proc.stderr.decode()
    with RecordStore(path) as s:
        assert [p.index for p in s.load_points("r", 0)] == list(range(7))
        assert s.load_steps("r") == {0: "collect"}


def test_save_result_replaces_and_keeps_history(store: RecordStore) -> None:
    ok, bad = sample_boards()
    store.start_run(sample_info())
    rid = sample_info().run_id
    first = dataclasses.replace(ok, outcome=Outcome.ERROR, reasons=("link lost",))
    store.save_result(rid, first)
    store.save_result(rid, ok)  # the operator retried the board
    assert store.load_run(rid).boards == (ok,)
    assert store.load_result_history(rid, 0) == [first]


def test_nvm_as_found_kept_before_result(store: RecordStore) -> None:
    rid = sample_info().run_id
    store.start_run(sample_info())
    store.add_board(rid, 3, "socket://x", "serial")
    store.add_board(rid, 3, "socket://x", "serial", uid="u3", serial="SN-3", firmware="1.0")
    store.save_nvm(rid, 3, NvmOutcome(as_found={"status": "ok", "sequence": 7}))
    store.set_step(rid, 3, Step.WRITE.value)
    # the station dies here: no result; a report still shows the board and its as-found
    assert store.load_run(rid).boards == ()
    run = store.load_run(rid, include_pending=True)
    (b,) = run.boards
    assert (b.serial, b.uid, b.outcome, b.failed_step) == ("SN-3", "u3", Outcome.ABORTED, "write")
    assert b.nvm.as_found == {"status": "ok", "sequence": 7}
    # a board lost before identify has a step but no boards row: still listed
    store.set_step(rid, 4, Step.CONNECT.value)
    store.journal_points(rid, sample_points(5)[:2])
    listed = store.load_run(rid, include_pending=True).boards
    assert [(x.board, x.failed_step, x.points) for x in listed] == [
        (3, "write", 0),
        (4, "connect", 0),
        (5, None, 2),
    ]


def test_odd_values_are_stored_not_refused(store: RecordStore) -> None:
    import numpy as np

    ok, _ = sample_boards()
    odd = dataclasses.replace(
        ok,
        nvm=dataclasses.replace(ok.nvm, as_found={"raw": b"\x01\xff", "n": np.int64(3)}),
        stats={"frames": np.int64(5)},  # type: ignore[dict-item]
    )
    store.start_run(sample_info("r"))
    store.save_result("r", odd)
    (back,) = store.load_run("r").boards
    assert back.stats == {"frames": 5}
    conn = sqlite3.connect(store.path)
    (found,) = conn.execute("SELECT as_found FROM nvm").fetchone()
    conn.close()
    assert json.loads(found) == {"raw": "01ff", "n": 3}


def test_events_logged(store: RecordStore) -> None:
    store.set_step("r", 0, Step.CONNECT.value)
    store.log_event("r", 0, "warning", "crc error burst")
    store.log_event("r", None, "info", "chamber at -20 °C")
    events = store.load_events("r", 0)
    assert [(lv, m) for _, lv, m in events] == [("step", "connect"), ("warning", "crc error burst")]
    assert len(store.load_events("r")) == 3


def test_unknown_run_is_keyerror(store: RecordStore) -> None:
    with pytest.raises(KeyError):
        store.load_run("nope")


def test_unfinished_runs(store: RecordStore) -> None:
    store.start_run(sample_info("a"))
    store.start_run(sample_info("b"))
    store.end_run("a", "2025-01-01T03:00:00+00:00", aborted=True)
    assert store.unfinished_runs() == ["b"]
    assert [r.run_id for r in store.runs()] == ["a", "b"]
    assert store.load_run("a").aborted is True


def test_thread_safe_writes(store: RecordStore) -> None:
    def worker(board: int) -> None:
        for p in sample_points(board):
            store.journal_points("r", [p])
            store.log_event("r", board, "info", f"point {p.index}")

    threads = [threading.Thread(target=worker, args=(b,)) for b in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for b in range(6):
        assert store.load_points("r", b) == sample_points(b)
    assert len(store.load_events("r")) == 6 * 24


# --------------------------------------------------------------------------- failure


def _break(store: RecordStore) -> None:
    """Make every write fail the way a read-only or full disk does."""
    store._conn.execute("PRAGMA query_only = ON")


def _mend(store: RecordStore) -> None:
    store._conn.execute("PRAGMA query_only = OFF")


def test_spool_on_failure_and_replay(store: RecordStore) -> None:
    ok, bad = sample_boards()
    info = sample_info()
    rid = info.run_id
    store.start_run(info)
    _break(store)
    with pytest.raises(RecordError, match="spooled"):
        store.journal_points(rid, sample_points(0))
    with pytest.raises(RecordError):
        store.save_result(rid, ok)
    with pytest.raises(RecordError):
        store.set_step(rid, 0, "done")
    with pytest.raises(RecordError):
        store.end_run(rid, "2025-01-01T02:00:00+00:00", False)
    assert store.spool_pending() == 4
    lines = [json.loads(x) for x in store.spool_path.read_text().splitlines()]
    assert [x["op"] for x in lines] == ["journal_points", "save_result", "set_step", "end_run"]
    assert store.load_points(rid, 0) == []
    with pytest.raises(RecordError, match="replay stopped"):
        store.replay_spool()  # still broken: nothing lost, nothing applied
    assert store.spool_pending() == 4
    _mend(store)
    assert store.replay_spool() == 4
    assert not store.spool_path.exists()
    assert store.load_points(rid, 0) == sample_points(0)
    assert store.load_run(rid).boards == (ok,)
    assert store.load_steps(rid) == {0: "done"}
    assert store.unfinished_runs() == []
    assert store.replay_spool() == 0


def test_replay_is_exactly_once_and_never_rolls_back(tmp_path: Path) -> None:
    ok, _ = sample_boards()
    rid = "r"
    s = RecordStore(tmp_path / "db.sqlite")
    s.start_run(sample_info(rid))
    _break(s)
    with pytest.raises(RecordError):
        s.log_event(rid, 0, "info", "once")
    with pytest.raises(RecordError):
        s.save_result(rid, dataclasses.replace(ok, outcome=Outcome.ERROR))
    _mend(s)
    s.save_result(rid, ok)  # a newer result, written while the old one sat in the spool
    spooled = s.spool_path.read_bytes()
    assert s.replay_spool() == 2
    s.spool_path.write_bytes(spooled)  # e.g. the unlink was lost in a crash: replay again
    assert s.replay_spool() == 0
    assert len(s.load_events(rid)) == 1
    assert s.load_run(rid, include_pending=True).boards[0].outcome == Outcome.PASS
    assert [r.outcome for r in s.load_result_history(rid, 0)] == [Outcome.ERROR]
    s.close()


def test_spool_to_directory_and_torn_line(tmp_path: Path) -> None:
    spool_dir = tmp_path / "other-disk"
    s = RecordStore(tmp_path / "s.db", spool=spool_dir)
    assert s.spool_path == spool_dir / "s.db.spool.jsonl"
    spool_dir.mkdir()
    s.spool_path.write_bytes(b'{"id": "torn", "op": "log_ev')  # a crash mid-append
    _break(s)
    with pytest.raises(RecordError):
        s.journal_points("r", sample_points(0)[:3])
    _mend(s)
    assert s.replay_spool() == 1
    assert s.load_points("r", 0) == sample_points(0)[:3]
    # the torn line is kept for a human, not silently dropped
    assert s.spool_path.read_bytes().startswith(b'{"id": "torn"')
    s.close()


def test_spool_replayed_on_open(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    s = RecordStore(path)
    _break(s)
    with pytest.raises(RecordError):
        s.journal_points("r", sample_points(1))
    s.close()
    with RecordStore(path) as again:
        assert again.load_points("r", 1) == sample_points(1)
        assert again.spool_pending() == 0


class _FailingConnection:
    """A connection whose writes fail like a vanished disk (reads still work)."""

    def __init__(self, real: sqlite3.Connection) -> None:
        self.real = real

    def __getattr__(self, name: str) -> Any:
        return getattr(self.real, name)

    def execute(self, sql: str, params: Any = ()) -> Any:
        if sql.startswith("INSERT") or sql.startswith("UPDATE"):
            raise sqlite3.OperationalError("disk I/O error")
        return self.real.execute(sql, params)


def test_spool_with_failing_connection(store: RecordStore, monkeypatch: pytest.MonkeyPatch) -> None:
    ok, _ = sample_boards()
    store.start_run(sample_info("r"))
    real = store._conn
    monkeypatch.setattr(store, "_conn", _FailingConnection(real))
    with pytest.raises(RecordError, match="disk I/O error"):
        store.save_result("r", ok)
    assert not real.in_transaction  # rolled back, connection still usable
    monkeypatch.setattr(store, "_conn", real)
    assert store.replay_spool() == 1
    assert store.load_run("r").boards == (ok,)
    conn = sqlite3.connect(store.path)
    assert conn.execute("SELECT outcome FROM results").fetchall() == [("pass",)]
    conn.close()


def test_lost_only_when_spool_fails_too(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    s = RecordStore(tmp_path / "s.db", spool=blocker / "spool.jsonl")
    _break(s)
    with pytest.raises(RecordError, match="lost"):
        s.log_event("r", 0, "info", "x")
    s.close()


def test_read_only_file(tmp_path: Path) -> None:
    """A database on a read-only mount: open works for reading, writes spool."""
    path = tmp_path / "ro.db"
    with RecordStore(path) as s:
        s.start_run(sample_info())
    uri = path.resolve().as_uri() + "?mode=ro"
    s = RecordStore(path)
    s._conn.close()
    s._conn = sqlite3.connect(uri, uri=True, isolation_level=None, check_same_thread=False)
    with pytest.raises(RecordError, match="spooled"):
        s.set_step(sample_info().run_id, 0, "collect")
    assert s.spool_pending() == 1
    s.close()
    with RecordStore(path) as fixed:  # the disk is writable again: replayed on open
        assert fixed.load_steps(sample_info().run_id) == {0: "collect"}


# --------------------------------------------------------------------------- properties

_floats = st.floats(allow_nan=False, allow_infinity=True, width=64)


def test_points_round_trip_any_float(tmp_path: Path) -> None:
    """Any finite or infinite double comes back bit-equal (NaN is covered by exports)."""
    counter = itertools.count()
    with RecordStore(tmp_path / "p.db") as s:

        @settings(max_examples=40, deadline=None)
        @given(
            st.lists(
                st.tuples(_floats, _floats, _floats, st.booleans(), st.integers(0, 2**62)),
                min_size=1,
                max_size=8,
            )
        )
        def check(rows: list[tuple[float, float, float, bool, int]]) -> None:
            run_id = f"r{next(counter)}"
            pts = [
                Point(0, i, t_us, t, (g, -g, 0.0), (a, a, -a), gyro_accepted=flag)
                for i, (t, g, a, flag, t_us) in enumerate(rows)
            ]
            s.journal_points(run_id, pts)
            assert s.load_points(run_id, 0) == pts

        check()


def test_a_version_1_database_is_migrated_in_place_and_keeps_its_runs(tmp_path: Path) -> None:
    """A station updated on the line opens the database its previous version wrote."""
    import sqlite3

    from station.store.schema import SCHEMA_SQL, V3_SQL

    v1 = SCHEMA_SQL.replace(V3_SQL, "").replace(",\n    batch TEXT NOT NULL DEFAULT '{}'\n", "\n")
    assert v1 != SCHEMA_SQL
    db = tmp_path / "old.db"
    con = sqlite3.connect(db)
    con.executescript(v1)
    con.execute(
        "INSERT INTO runs (run_id, station_id, operator, lot, software_version, git_describe,"
        " config_hash, limits_hash, started) VALUES ('R0','S','op','L','0.0.9','g','c','l','2026-01-01')"
    )
    con.execute("PRAGMA user_version = 1")
    con.commit()
    con.close()
    with RecordStore(db) as store:
        (info,) = store.runs()
        assert info.run_id == "R0" and info.batch == {}
        store.start_run(dataclasses.replace(info, run_id="R1", batch={"targets": [], "simulate": None}))
        assert store.load_run("R1").info.batch == {"targets": [], "simulate": None}
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 4
    con.close()
    # and read-only (a report) refuses to migrate, saying why
    con = sqlite3.connect(tmp_path / "old2.db")
    con.executescript(v1)
    con.execute("PRAGMA user_version = 1")
    con.commit()
    con.close()
    with pytest.raises(RecordError, match="older than this station's .* open it once read-write"):
        RecordStore(tmp_path / "old2.db", readonly=True)
