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
from station.store import RecordStore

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


@pytest.mark.timeout(300)
def test_resume_alone_restarts_the_recorded_simulated_batch(tmp_path: Path) -> None:
    """`station calibrate --resume` with no target, no seed, no config: what the run recorded."""
    config = tmp_path / "short.toml"
    config.write_text(
        f'[station]\nplots = false\n[simulate]\nprofile = "{PROFILE}"\nspeed = 80.0\n'
        f"[completion]\nmin_span_high_c = 35.0\n[can]\nport = {free_udp_port()}\n",
        encoding="utf-8",
    )
    db = tmp_path / "station-output" / "station.db"
    first = [sys.executable, "-m", "station", "calibrate", "--config", str(config),
             "--simulate", "1", "--simulate-can", "1", "--seed", "33", "--lot", "L-RESUME"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("IMUCAL_SECRET")}
    proc = subprocess.Popen(first, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            counts = _points(db)
            if len(counts) == 2 and min(counts.values()) >= 12:
                break
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)  # a station crash: its fleet sees the pipe close and stops
        proc.wait(timeout=10)
    with RecordStore(db) as store:
        (run_id,) = store.unfinished_runs()
        before = store.load_run(run_id, include_pending=True)
        journal_before = {b.board: store.load_points(run_id, b.board) for b in before.boards}
    assert len(journal_before) == 2 and min(len(j) for j in journal_before.values()) >= 12

    done = subprocess.run([sys.executable, "-m", "station", "calibrate", "--resume"], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"run {run_id}" in done.stdout and "lot L-RESUME" in done.stdout
    with RecordStore(db) as store:
        assert store.unfinished_runs() == []
        after = store.load_run(run_id)
        # the same simulated boards came back (the recorded seed), matched by UID
        assert sorted(b.uid or "" for b in after.boards) == sorted(b.uid or "" for b in before.boards)
        for b in after.boards:
            assert b.outcome == Outcome.PASS and b.nvm.verified, b.reasons
            journal = store.load_points(run_id, b.board)
            old = next(j for i, j in journal_before.items()
                       if next(x for x in before.boards if x.board == i).uid == b.uid)
            assert journal[: len(old)] == [dataclasses.replace(p, board=b.board) for p in old]
            assert [p.index for p in journal] == list(range(len(journal)))
