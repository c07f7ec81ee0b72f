"""Credentials: from libpq's own places only; never in argv, logs, records or exports."""

from __future__ import annotations

import logging
from pathlib import Path

import psycopg
import pytest

from station.central_url import check_central_url, mask_url, scrub
from station.cli import main
from station.errors import ConfigError, CredentialsError
from station.factory.sync import SyncWorker
from station.store import RecordStore
from tests.factory import lot
from tests.factory.pg_cluster import PgCluster, free_port


def _with_password(url: str, password: str) -> str:
    return url.replace("postgres@", f"postgres:{password}@", 1)


def test_mask_and_scrub(monkeypatch: pytest.MonkeyPatch) -> None:
    assert mask_url("postgresql://u:s3cret@h:5432/db?sslmode=require") == "postgresql://u:***@h:5432/db?sslmode=require"
    assert mask_url("postgresql://h/db?password=s3cret&x=1") == "postgresql://h/db?password=***&x=1"
    assert mask_url("postgresql://u@h/db") == "postgresql://u@h/db"
    monkeypatch.setenv("PGPASSWORD", "hunter2hunter2")
    text = scrub("failed: postgresql://u:zz@h/db password=abc and hunter2hunter2")
    assert "zz" not in text and "abc" not in text and "hunter2hunter2" not in text


@pytest.mark.parametrize("url", ["postgresql://u:pw@h/db", "postgres://u:@h/db", "postgresql://h/db?password=pw"])
def test_a_url_with_a_password_is_refused_saying_where_it_goes(url: str) -> None:
    with pytest.raises(CredentialsError, match="PGPASSWORD.*pgpass.*PGSERVICE") as info:
        check_central_url(url)
    assert "pw@" not in str(info.value) and "password=pw" not in str(info.value)


def test_config_and_command_line_refuse_a_password(tmp_path: Path, pg_auth: PgCluster,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    pw = pg_auth.password
    cfg = tmp_path / "station.toml"
    cfg.write_text(f'[station]\nid = "ST-9"\n\n[records]\ncentral = "{_with_password(pg_auth.url(), pw)}"\n')
    assert main(["config", "--check", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert f"{cfg}:5: records.central:" in err and "PGPASSFILE" in err and pw not in err
    db = tmp_path / "s.db"
    RecordStore(db).close()
    assert main(["sync", "--db", str(db), "--to", _with_password(pg_auth.url(), pw)]) == 2
    err = capsys.readouterr().err
    assert "contains a password" in err and "***" in err and pw not in err
    with pytest.raises(ConfigError):
        check_central_url("mysql://h/db")


def test_libpq_finds_the_password_in_pgpassword_a_pgpass_file_or_a_service(
        tmp_path: Path, pg_cluster: PgCluster, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("PGPASSFILE", str(pg_cluster.pgpass))
    url = pg_cluster.create_database("creds")
    db = tmp_path / "s.db"
    with RecordStore(db) as store:
        lot.write_batch(store, "R1", "L1", 1, n_points=4)
    # nowhere: refused by the server, said plainly, the records wait
    monkeypatch.setenv("PGPASSFILE", str(tmp_path / "none"))
    monkeypatch.delenv("PGPASSWORD", raising=False)
    assert main(["sync", "--db", str(db), "--to", url]) == 3
    err = capsys.readouterr().err
    assert "not reachable" in err and "password" in err and "wait in" in err
    # PGPASSWORD
    monkeypatch.setenv("PGPASSWORD", pg_cluster.password)
    assert main(["sync", "--db", str(db), "--to", url]) == 0
    monkeypatch.delenv("PGPASSWORD")
    # a service file + the pgpass file
    service = tmp_path / "pg_service.conf"
    service.write_text(f"[factory]\nhost=127.0.0.1\nport={pg_cluster.port}\nuser=postgres\ndbname=creds\n")
    monkeypatch.setenv("PGSERVICEFILE", str(service))
    monkeypatch.setenv("PGPASSFILE", str(pg_cluster.pgpass))
    assert main(["sync", "--db", str(db), "--to", "postgresql://?service=factory"]) == 0
    assert "0 left" in capsys.readouterr().out


def test_the_password_appears_in_no_log_record_or_export(tmp_path: Path, pg_cluster: PgCluster,
                                                         monkeypatch: pytest.MonkeyPatch,
                                                         caplog: pytest.LogCaptureFixture,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    pw = pg_cluster.password
    monkeypatch.setenv("PGPASSWORD", pw)
    monkeypatch.setenv("PGPASSFILE", str(tmp_path / "none"))
    url = pg_cluster.create_database("nolog")
    caplog.set_level(logging.DEBUG)
    db = tmp_path / "s.db"
    with RecordStore(db) as store:
        lot.write_batch(store, "R1", "L1", 3, n_points=4)
    # a worker that cannot reach the server logs the outage ...
    dead = f"postgresql://postgres@127.0.0.1:{free_port()}/nolog"
    worker = SyncWorker(db, dead, interval_s=0.05, retry_max_s=0.1, connect_timeout_s=1)
    worker.start()
    assert worker.stop(10) is None
    # ... a wrong password is refused by the server ...
    monkeypatch.setenv("PGPASSWORD", pw + "-wrong")
    assert main(["sync", "--db", str(db), "--to", url]) == 3
    monkeypatch.setenv("PGPASSWORD", pw)
    # ... then everything goes through, and is reported in every format
    assert main(["sync", "--db", str(db), "--to", url]) == 0
    for fmt in ("table", "json", "csv"):
        assert main(["report", "--db", url, "--lot", "L1", "--format", fmt]) == 0
    assert main(["report", "--db", url, "--lot", "L1", "--spc", "--plot", str(tmp_path / "spc.png")]) == 0
    out, err = capsys.readouterr()
    assert "SN-000001" in out and "cannot connect" in caplog.text
    for text, where in ((caplog.text, "logs"), (out, "stdout"), (err, "stderr")):
        assert pw not in text, where
    assert pw.encode() not in db.read_bytes()
    assert pw.encode() not in (tmp_path / "spc.png").read_bytes()
    with psycopg.connect(url) as conn:
        for table in ("runs", "events", "results", "boards", "applied_ops", "sources"):
            dump = str(conn.execute(f"SELECT * FROM {table}").fetchall())  # noqa: S608 - fixed names
            assert pw not in dump, table
