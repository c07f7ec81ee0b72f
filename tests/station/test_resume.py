"""Crash and resume: a station killed mid-run continues from the journal, losing nothing."""

from __future__ import annotations

import dataclasses
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_protocol import nvm
from firmware_protocol.estimator import EstimatorBank, EstimatorConfig
from station.api import DEMO_SECRET_HEX, calibrate
from station.config import load_config
from station.model import Outcome
from station.simulate import free_udp_port, start_fleet
from station.store.sqlite import RecordStore

PROFILE = str(Path(__file__).resolve().parents[1] / "data" / "short_profile.toml")


def _points(db: Path) -> dict[int, int]:
    if not db.exists():
        return {}
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1)
        rows = con.execute("SELECT board, COUNT(*) FROM points GROUP BY board").fetchall()
        con.close()
    except sqlite3.Error:
        return {}
    return {int(b): int(n) for b, n in rows}


@pytest.mark.timeout(300)
def test_killed_station_resumes_from_the_journal(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = load_config(None)
    cfg = dataclasses.replace(
        cfg,
        station=dataclasses.replace(cfg.station, output_dir=str(tmp_path / "out"), plots=False),
        simulate=dataclasses.replace(cfg.simulate, profile=PROFILE, speed=80.0),
        can=dataclasses.replace(cfg.can, port=free_udp_port()),
        stream=dataclasses.replace(cfg.stream, rate_hz=5),
        completion=dataclasses.replace(cfg.completion, min_span_high_c=35.0),
    )
    monkeypatch.setenv("IMUCAL_SECRET", DEMO_SECRET_HEX)
    db = tmp_path / "out" / "station.db"
    fleet = start_fleet(cfg, serial=1, can=1, seed=21)
    try:
        serial_url = fleet.targets[0].url
        can = fleet.targets[1]
        can_arg = f"{can.interface}:{can.channel}:{can.node_id}@{can.port}"
        cmd = [sys.executable, "-m", "station.cli", "calibrate", "--port", serial_url, "--can", can_arg,
               "--db", str(db), "--output-dir", str(tmp_path / "out"), "--no-plots"]
        env = dict(os.environ, IMUCAL_SECRET=DEMO_SECRET_HEX)
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            counts = _points(db)
            if len(counts) == 2 and min(counts.values()) >= 12:
                break
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)  # a station crash: no cleanup at all
        proc.wait(timeout=10)
        before = _points(db)
        assert len(before) == 2 and min(before.values()) >= 12, before
        with RecordStore(db) as store:
            (run_id,) = store.unfinished_runs()
            journal_before = {b: store.load_points(run_id, b) for b in (0, 1)}

        run = calibrate(cfg, fleet.targets, resume=True)
        assert run.info.run_id == run_id
        assert [b.outcome for b in run.boards] == [Outcome.PASS, Outcome.PASS], [b.reasons for b in run.boards]
        with RecordStore(db) as store:
            assert store.unfinished_runs() == []
            for b in run.boards:
                journal = store.load_points(run_id, b.board)
                # nothing accepted before the crash was lost, and nothing duplicated
                assert journal[: len(journal_before[b.board])] == journal_before[b.board]
                assert [p.index for p in journal] == list(range(len(journal)))
                assert b.points == len(journal)
                # the state written equals an uninterrupted estimator fed the same points
                est = EstimatorConfig()
                banks = {s: EstimatorBank(1, est) for s in ("gyro", "accel")}
                for p in journal:
                    banks["gyro"].add(0, p.temperature, p.gyro)
                    banks["accel"].add(0, p.temperature, p.accel)
                rec = nvm.decode_record(bytes.fromhex(b.nvm.record_hex or ""))
                assert np.array_equal(np.asarray(rec.gyro_state), banks["gyro"].get_state(0))
                assert np.array_equal(np.asarray(rec.accel_state), banks["accel"].get_state(0))
                assert b.nvm.verified
    finally:
        fleet.stop()
