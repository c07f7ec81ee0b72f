"""Sync against a real PostgreSQL: every record lands exactly once, whatever happens on the way.

Counts are taken in PostgreSQL; nothing here depends on how fast anything is.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from station.cli import main
from station.errors import RecordError
from station.factory.certificate import issue_certificates
from station.factory.sync import SyncWorker, sync_once
from station.model import RunResult
from station.store import RecordStore
from station.store.central import CentralStore
from station.store.outbox import Outbox, enqueue
from station.store.query import RunQuery
from tests.factory import lot
from tests.factory.pg_cluster import PgCluster

N_POINTS = 12


def _station(tmp_path: Path, name: str, n: int = 8, *, lot_id: str = "L1", station: str = "ST-01",
             uid_base: int = 0, run_id: str | None = None) -> tuple[Path, str]:
    db = tmp_path / f"{name}.db"
    run_id = run_id or f"R-{name}"
    with RecordStore(db) as store:
        lot.write_batch(store, run_id, lot_id, n, station=station, uid_base=uid_base, n_points=N_POINTS)
    return db, run_id


def _outbox_len(db: Path) -> int:
    with Outbox(db) as ob:
        return ob.last_seq()


def _expected(n_boards: int) -> dict[str, int]:
    """What one write_batch of n boards leaves in the central tables."""
    return {"boards": n_boards, "points": n_boards * N_POINTS, "results": n_boards, "steps": n_boards,
            "nvm": n_boards, "events": n_boards * (len(lot.STEPS) + 1), "coefficients": n_boards * 12,
            "sensors": n_boards * 2}


def _counts(url: str) -> dict[str, int]:
    with CentralStore(url) as c:
        return {t: c.count(t) for t in ("runs", "boards", "points", "results", "steps", "nvm", "events",
                                         "coefficients", "sensors", "applied_ops", "results_history")}


@pytest.fixture
def own_cluster(monkeypatch: pytest.MonkeyPatch) -> Iterator[PgCluster]:
    """A cluster this test may stop and start (the session's one stays up for the others)."""
    cluster = PgCluster()
    cluster.start()
    monkeypatch.delenv("PGPASSWORD", raising=False)
    monkeypatch.setenv("PGPASSFILE", str(cluster.pgpass))
    try:
        yield cluster
    finally:
        cluster.destroy()


def test_a_sync_lands_every_record_once_and_the_factory_reads_what_the_station_wrote(
        tmp_path: Path, central_url: str) -> None:
    db, run_id = _station(tmp_path, "a")
    total = _outbox_len(db)
    with Outbox(db) as ob, CentralStore(central_url) as central:
        first = sync_once(ob, central)
        again = sync_once(ob, central)
        (theirs,) = central.find_runs(RunQuery(run_id=run_id))
    assert (first.sent, first.left, first.refused, first.error) == (total, 0, (), "")
    assert (again.sent, again.already, again.left) == (0, 0, 0)
    counts = _counts(central_url)
    assert counts["applied_ops"] == total and counts["runs"] == 1
    assert {k: counts[k] for k in _expected(8)} == _expected(8)
    with RecordStore(db, readonly=True) as store:
        ours = store.load_run(run_id, include_pending=True)
    assert theirs == ours  # every field of every board, exactly


def test_server_stopped_mid_sync_and_restarted_later(tmp_path: Path, own_cluster: PgCluster) -> None:
    url = own_cluster.create_database("factory")
    db, _ = _station(tmp_path, "a", n=16)
    total = _outbox_len(db)
    committed: list[int] = []

    def pull_the_plug(seq: int, at: float) -> None:
        committed.append(seq)
        if len(committed) == 2:
            own_cluster.stop("immediate")  # as if the server lost power between two batches

    with Outbox(db) as ob:
        with CentralStore(url) as central:
            report = sync_once(ob, central, batch=50, on_batch=pull_the_plug)
        assert report.error and report.position == 100 == committed[-1]
        assert report.left == total - 100
        with pytest.raises(RecordError, match="cannot connect"):
            CentralStore(url, connect_timeout_s=2)
        own_cluster.start()
        with CentralStore(url) as central:
            rest = sync_once(ob, central, batch=50)
    assert (rest.sent, rest.already, rest.left, rest.error) == (total - 100, 0, 0, "")
    counts = _counts(url)
    assert counts["applied_ops"] == total
    assert {k: counts[k] for k in _expected(16)} == _expected(16)


def test_a_commit_the_station_never_heard_of_is_not_applied_twice(
        tmp_path: Path, central_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    db, _ = _station(tmp_path, "a")
    total = _outbox_len(db)
    real = Outbox.advance
    calls = {"n": 0}

    def crash_before_saving_position(self: Outbox, *a: object, **k: object) -> None:
        calls["n"] += 1
        if calls["n"] == 2:
            raise RecordError("station killed after the central commit")
        real(self, *a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(Outbox, "advance", crash_before_saving_position)
    with Outbox(db) as ob, CentralStore(central_url) as central:
        with pytest.raises(RecordError, match="killed"):
            sync_once(ob, central, batch=40)
        assert ob.position(central.central_id) == 40
        report = sync_once(ob, central, batch=40)
    assert report.already == 40 and report.sent == total - 80
    counts = _counts(central_url)
    assert counts["applied_ops"] == total
    assert {k: counts[k] for k in _expected(8)} == _expected(8)


def test_two_stations_sync_the_same_lot_at_the_same_time(tmp_path: Path, central_url: str) -> None:
    # both misconfigured with the same station id and run id: their keys still differ
    a, _ = _station(tmp_path, "a", n=24, station="ST-01", run_id="R-same")
    b, _ = _station(tmp_path, "b", n=24, station="ST-01", run_id="R-same", uid_base=1000)
    start = threading.Barrier(3)
    reports = {}

    def sync(name: str, db: Path) -> None:
        with Outbox(db) as ob, CentralStore(central_url) as central:
            start.wait(10)
            reports[name] = sync_once(ob, central, batch=30)

    threads = [threading.Thread(target=sync, args=(n, d)) for n, d in (("a", a), ("b", b))]
    threads += [threading.Thread(target=sync, args=("a2", a))]  # the same station synced twice at once
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert reports["a"].sent + reports["a2"].sent == _outbox_len(a)
    assert reports["b"].sent == _outbox_len(b)
    counts = _counts(central_url)
    assert counts["applied_ops"] == _outbox_len(a) + _outbox_len(b)
    assert counts["runs"] == 2
    assert {k: counts[k] for k in _expected(48)} == _expected(48)
    with CentralStore(central_url) as central:
        runs = central.find_runs(RunQuery(lot="L1"))
    assert sorted(len(r.boards) for r in runs) == [24, 24]


def test_a_station_that_ran_a_whole_batch_offline_syncs_it_when_the_server_is_back(
        tmp_path: Path, own_cluster: PgCluster) -> None:
    url = own_cluster.create_database("factory")
    own_cluster.stop()
    db = tmp_path / "s.db"
    RecordStore(db).close()
    worker = SyncWorker(db, url, interval_s=0.05, retry_max_s=0.2, connect_timeout_s=1)
    worker.start()
    try:
        with RecordStore(db) as store:
            lot.write_batch(store, "R1", "L1", 12, n_points=N_POINTS)  # the whole batch, offline
        total = _outbox_len(db)
        deadline = time.monotonic() + 30
        while not worker.last_error and time.monotonic() < deadline:
            time.sleep(0.05)
        assert worker.sent == 0 and "cannot connect" in worker.last_error
        own_cluster.start()
        deadline = time.monotonic() + 60
        while worker.sent < total and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        final = worker.stop(10)
    assert worker.sent == total
    assert final is not None and final.left == 0
    counts = _counts(url)
    assert counts["applied_ops"] == total
    assert {k: counts[k] for k in _expected(12)} == _expected(12)


def test_a_damaged_local_row_is_refused_by_name_and_the_rest_lands(
        tmp_path: Path, central_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    db, _ = _station(tmp_path, "a")
    total = _outbox_len(db)
    con = sqlite3.connect(db)
    (seq,) = con.execute("SELECT seq FROM outbox WHERE op='log_event' ORDER BY seq LIMIT 1").fetchone()
    con.execute("UPDATE outbox SET args = replace(args, 'verified', 'VERIFIED') WHERE seq=?", (seq,))
    con.commit()
    con.close()
    code = main(["sync", "--db", str(db), "--to", central_url])
    out = capsys.readouterr().out
    assert code == 1
    assert f"refused outbox row {seq} (op log_event" in out and "CRC-32" in out
    assert f"sent {total - 1:,} operation(s)" in out and "0 left" in out
    counts = _counts(central_url)
    assert counts["applied_ops"] == total - 1
    assert counts["events"] == _expected(8)["events"] - 1
    assert {k: counts[k] for k in ("boards", "points", "results")} == {
        k: _expected(8)[k] for k in ("boards", "points", "results")}
    assert main(["sync", "--db", str(db), "--to", central_url]) == 0
    assert "1 row(s) refused by earlier syncs" in capsys.readouterr().out
    with Outbox(db) as ob, CentralStore(central_url) as central:
        assert [s for s, _, _ in ob.refused(central.central_id)] == [seq]


def test_a_row_the_server_refuses_is_isolated_and_named(tmp_path: Path, central_url: str) -> None:
    db, _ = _station(tmp_path, "a", n=4)
    con = sqlite3.connect(db, isolation_level=None)
    con.execute("BEGIN")
    # a well-formed row (its CRC is right) that PostgreSQL refuses: a board index beyond integer
    enqueue(con, "f" * 32, "add_board", '{"run_id":"R-a","board":1099511627776,"port":"p","transport":"serial",'
            '"uid":null,"serial":null,"firmware":null,"at_ns":1}', 1)
    con.execute("COMMIT")
    con.close()
    with Outbox(db) as ob, CentralStore(central_url) as central:
        report = sync_once(ob, central, batch=1000)
    assert len(report.refused) == 1 and report.refused[0].op_id == "f" * 32
    assert "refused it" in report.refused[0].reason and "out of range" in report.refused[0].reason
    assert report.sent == _outbox_len(db) - 1
    assert _counts(central_url)["boards"] == 4


def test_certificates_and_an_upgraded_history_reach_the_factory(tmp_path: Path, central_url: str) -> None:
    db = tmp_path / "s.db"
    with RecordStore(db) as store:
        results = lot.write_batch(store, "R1", "L1", 3, n_points=4)
        run = RunResult(info=lot.info("R1", "L1"), boards=tuple(results))
        written = issue_certificates(run, tmp_path / "certs", simulated=True, store=store)
        stored = store.load_certificates("R1")
    assert len(written) == 3
    assert main(["sync", "--db", str(db), "--to", central_url]) == 0
    with CentralStore(central_url) as central:
        assert central.certificates() == stored
        assert central.certificates(serial="SN-000001") == [stored[1]]
