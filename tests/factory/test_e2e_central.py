"""End to end: `station calibrate --simulate` with `[records] central` lands its run in PostgreSQL."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from station.cli import main
from station.simulate import free_udp_port
from station.store import RecordStore
from station.store.outbox import Outbox
from tests.factory.pg_cluster import scalar

PROFILE = str(Path(__file__).resolve().parents[1] / "data" / "short_profile.toml")


@pytest.mark.timeout(300)
def test_a_simulated_batch_syncs_its_run_and_certificates(tmp_path: Path, central_url: str,
                                                          monkeypatch: pytest.MonkeyPatch,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    for var in ("IMUCAL_SECRET", "IMUCAL_SECRET_FILE", "IMUCAL_SIGNING_KEY", "IMUCAL_SIGNING_KEY_FILE"):
        monkeypatch.delenv(var, raising=False)
    out = tmp_path / "out"
    cfg = tmp_path / "station.toml"
    cfg.write_text(
        f'[simulate]\nprofile = "{PROFILE}"\nspeed = 150.0\n\n[can]\nport = {free_udp_port()}\n\n'
        "[completion]\nmin_span_high_c = 35.0\n\n"
        f'[records]\ncentral = "{central_url}"\nsync_interval_s = 0.2\nfinish_timeout_s = 30.0\n')
    code = main(["calibrate", "--simulate", "2", "--seed", "7", "--config", str(cfg), "--output-dir", str(out),
                 "--no-plots", "--station", "ST-E2E", "--operator", "op7", "--lot", "LOT-E2E"])
    assert code == 0, capsys.readouterr()
    db = out / "station.db"
    with RecordStore(db, readonly=True) as store:
        (info,) = store.runs()
        certs = store.load_certificates(info.run_id)
    assert info.station_id == "ST-E2E" and len(certs) == 2
    with Outbox(db) as ob:
        queued = ob.last_seq()
    # the last attempt at finish sent everything, certificates and exported paths included
    assert scalar(central_url, "SELECT count(*) FROM applied_ops") == queued
    assert scalar(central_url, "SELECT station_id || '/' || operator || '/' || lot FROM runs") == "ST-E2E/op7/LOT-E2E"
    assert scalar(central_url, "SELECT count(*) FROM results WHERE outcome = 'pass'") == 2
    assert scalar(central_url, "SELECT count(*) FROM certificates WHERE demo AND station_id = 'ST-E2E'") == 2
    assert scalar(central_url, "SELECT count(*) FROM points") == scalar(central_url, "SELECT sum(points) FROM results")
    assert scalar(central_url, "SELECT ended IS NOT NULL FROM runs") is True
    cert_dir = out / f"certificates-{info.run_id}"
    files = sorted(cert_dir.glob("*.cert.json"))
    assert len(files) == 2 and json.loads(files[0].read_text()) in certs
    capsys.readouterr()
    assert main(["cert", "verify", str(files[0])]) == 0
    assert "valid DEMO certificate" in capsys.readouterr().out
    assert main(["report", "--db", central_url, "--station", "ST-E2E"]) == 0
    assert "2 board(s) in 1 run(s) from 1 station(s)" in capsys.readouterr().out
