"""End to end: the station against the mock fleet over real ptys and a udp_multicast CAN bus.

The fleet runs in its own process (as `--simulate` starts it); the station reaches
serial boards through pty paths with pyserial and CAN boards through python-can
+ can-isotp on a bus whose port each test picks itself.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import threading
from pathlib import Path

import pytest

from mocks.fleet import DEMO_SECRET
from station.api import calibrate, exit_code
from station.cli import main
from station.config import Config, SensorLimits, load_config
from station.inspect import probe
from station.model import Outcome
from station.simulate import free_udp_port, start_fleet
from station.store import RecordStore
from station.transport.can import CanBusHub

PROFILE = str(Path(__file__).resolve().parents[1] / "data" / "short_profile.toml")


def _config(tmp_path: Path, **limits: SensorLimits) -> Config:
    cfg = load_config(None)
    cfg = dataclasses.replace(
        cfg,
        station=dataclasses.replace(cfg.station, output_dir=str(tmp_path / "out")),
        simulate=dataclasses.replace(cfg.simulate, profile=PROFILE, speed=150.0),
        can=dataclasses.replace(cfg.can, port=free_udp_port()),
        completion=dataclasses.replace(cfg.completion, min_span_high_c=35.0),
    )
    if limits:
        cfg = dataclasses.replace(cfg, limits=dataclasses.replace(cfg.limits, **limits))
    return cfg


@pytest.mark.timeout(240)
def test_batch_of_serial_and_can_boards_passes(tmp_path: Path) -> None:
    cfg = _config(tmp_path)
    run = calibrate(cfg, simulate=2, simulate_can=2, seed=5, operator="op", lot="L1")
    assert [b.transport for b in run.boards] == ["serial", "serial", "can", "can"]
    assert [b.outcome for b in run.boards] == [Outcome.PASS] * 4, [b.reasons for b in run.boards]
    assert exit_code(run) == 0
    for b in run.boards:
        # the write was proven: readback, board CRC, reset, sequence, compensated stream
        assert b.nvm.written and b.nvm.verified and b.nvm.sequence == 1
        assert b.nvm.as_found["active_slot"] is None and b.nvm.as_left["active_slot"] == b.nvm.slot
        assert b.truth_error is not None
        for sensor, tol_slope, tol_icpt in (("gyro", 2e-3, 0.05), ("accel", 1e-4, 3e-3)):
            for piece in ("low", "high"):
                err = b.truth_error[sensor][piece]
                assert max(abs(v) for v in err["slope"]) < tol_slope, (sensor, piece, err)
                assert max(abs(v) for v in err["intercept"]) < tol_icpt, (sensor, piece, err)
        assert b.points >= 40
    # records and exports agree
    paths = run.paths
    doc = json.loads(Path(paths["json"]).read_text())
    assert doc["run_id"] == run.info.run_id and doc["operator"] == "op"
    assert [d["outcome"] for d in doc["devices"]] == ["pass"] * 4
    assert all(d["nvm"]["verified"] and d["nvm"]["sequence"] == 1 for d in doc["devices"])
    with RecordStore(paths["db"]) as store:
        loaded = store.load_run(run.info.run_id)
        assert [b.outcome for b in loaded.boards] == [Outcome.PASS] * 4
        for b in run.boards:
            journal = store.load_points(run.info.run_id, b.board)
            assert len(journal) == b.points  # every accepted point is in the journal
    rows = list(csv.DictReader(Path(paths["csv"]).open()))
    assert {r["serial"] for r in rows} == {b.serial for b in run.boards}
    plots = Path(paths["plots"])
    assert (plots / "batch.png").stat().st_size > 1000
    assert len(list(plots.glob("IMU-*.png"))) == 4


@pytest.mark.timeout(240)
def test_out_of_limit_board_fails_and_its_nvm_is_untouched(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # real targets: the pre-flight proves the key before the sweep, so the secret is needed
    # even by boards that will fail their limits and never be written
    monkeypatch.setenv("IMUCAL_SECRET", DEMO_SECRET.hex())
    tight = SensorLimits(slope_min=(-0.004,) * 3, slope_max=(0.004,) * 3)
    cfg = _config(tmp_path, gyro=tight)
    fleet = start_fleet(cfg, serial=1, can=1, seed=9)
    try:
        run = calibrate(cfg, fleet.targets)
        assert [b.outcome for b in run.boards] == [Outcome.FAIL, Outcome.FAIL]
        assert exit_code(run) == 1
        for b in run.boards:
            assert any(r.startswith("slope gyro.") for r in b.reasons), b.reasons
            assert not b.nvm.written
            assert any(not c.passed and c.name == "slope" for c in b.checks)
        hub = CanBusHub()
        try:
            for t in fleet.targets:
                row = probe(t, cfg, hub)
                assert row["slots"]["A"]["valid"] is False and row["slots"]["B"]["valid"] is False
                assert row["write_count"] == 0
        finally:
            hub.shutdown()
    finally:
        fleet.stop()


def test_cli_without_boards_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate"]) == 2
    assert "no boards" in capsys.readouterr().err


@pytest.mark.timeout(240)
def test_boards_in_processes_of_their_own_calibrate_and_one_crash_spares_the_rest(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """simulate.process_per_board: each serial board a process; one killed mid-run ends ERROR."""
    monkeypatch.setenv("IMUCAL_SECRET", DEMO_SECRET.hex())  # real targets: no demo fallback
    cfg = _config(tmp_path)
    cfg = dataclasses.replace(cfg, simulate=dataclasses.replace(cfg.simulate, process_per_board=True),
                              timeouts=dataclasses.replace(cfg.timeouts, reconnect_s=5.0))
    fleet = start_fleet(cfg, serial=3, can=1, seed=21)
    try:
        board_pids = [int(p) for p in
                      Path(f"/proc/{fleet.process.pid}/task/{fleet.process.pid}/children").read_text().split()]
        assert len(board_pids) == 3  # one process per serial board; the CAN board is the supervisor's
        killer = threading.Timer(4.0, os.kill, (board_pids[1], signal.SIGKILL))
        killer.start()
        try:
            run = calibrate(cfg, fleet.targets)
        finally:
            killer.cancel()
        outcomes = [b.outcome for b in run.boards]
        assert outcomes[1] == Outcome.ERROR, [b.reasons for b in run.boards]
        assert outcomes[0] == outcomes[2] == outcomes[3] == Outcome.PASS, [b.reasons for b in run.boards]
        assert all(run.boards[i].nvm.verified for i in (0, 2, 3))
    finally:
        fleet.stop()
