"""The central schema: numbered migrations, applied in order and once; a newer one refused."""

from __future__ import annotations

import threading
from pathlib import Path

import psycopg
import pytest

from station.cli import main
from station.store.central import CENTRAL_SCHEMA_VERSION, CentralStore, ensure_schema, migrations
from station.store.errors import CentralSchemaError
from tests.factory import lot


def _versions(url: str) -> list[int]:
    with psycopg.connect(url) as conn:
        return [int(v) for (v,) in conn.execute("SELECT version FROM schema_version ORDER BY version")]


def test_migrations_are_numbered_files_from_one(central_url: str) -> None:
    files = migrations()
    assert list(files) == list(range(1, CENTRAL_SCHEMA_VERSION + 1)) and CENTRAL_SCHEMA_VERSION >= 2
    assert all(name.startswith(f"{v:04d}_") and name.endswith(".sql") for v, (name, _) in files.items())
    with CentralStore(central_url) as c:
        assert c.schema_version == CENTRAL_SCHEMA_VERSION
    assert _versions(central_url) == list(files)


def test_an_older_central_schema_is_upgraded_in_order(tmp_path: Path, central_url: str,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    with psycopg.connect(central_url, autocommit=True) as conn:
        assert ensure_schema(conn, upto=1) == 1
        assert conn.execute("SELECT to_regclass('certificates')").fetchone()[0] is None
    # a report does not migrate: it says who will
    with pytest.raises(CentralSchemaError, match="older than this station's"):
        CentralStore(central_url, migrate=False)
    db = tmp_path / "s.db"
    from station.store import RecordStore

    with RecordStore(db) as store:
        lot.write_batch(store, "R1", "L1", 2, n_points=4)
    assert main(["sync", "--db", str(db), "--to", central_url]) == 0
    assert _versions(central_url) == list(range(1, CENTRAL_SCHEMA_VERSION + 1))
    with psycopg.connect(central_url) as conn:
        assert conn.execute("SELECT to_regclass('certificates')").fetchone()[0] == "certificates"


def test_a_newer_central_schema_is_refused_and_nothing_is_sent(tmp_path: Path, central_url: str,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    CentralStore(central_url).close()
    with psycopg.connect(central_url, autocommit=True) as conn:
        conn.execute("INSERT INTO schema_version (version, name, software) VALUES (99, '0099_future.sql', 'x')")
    with pytest.raises(CentralSchemaError, match=r"version 99, newer than this station's \(3"):
        CentralStore(central_url)
    from station.store import RecordStore

    db = tmp_path / "s.db"
    with RecordStore(db) as store:
        lot.write_batch(store, "R1", "L1", 2, n_points=4)
    assert main(["sync", "--db", str(db), "--to", central_url]) == 3
    err = capsys.readouterr().err
    assert "newer than this station's" in err and "update the station software" in err
    assert main(["report", "--db", central_url, "--lot", "L1"]) == 3
    with psycopg.connect(central_url) as conn:
        assert conn.execute("SELECT count(*) FROM applied_ops").fetchone()[0] == 0


def test_stations_starting_together_migrate_once(central_url: str) -> None:
    start = threading.Barrier(4)
    ids: list[str] = []
    errors: list[BaseException] = []

    def open_store() -> None:
        try:
            start.wait(10)
            with CentralStore(central_url) as c:
                ids.append(c.central_id)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=open_store) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors
    assert len(ids) == 4 and len(set(ids)) == 1
    assert _versions(central_url) == list(range(1, CENTRAL_SCHEMA_VERSION + 1))
