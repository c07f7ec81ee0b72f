"""The station end to end against simulated boards whose protocol side is the C core.

``--firmware c`` boards (mocks/cboard.py): physics, chamber and faults from mocks; framing,
UDS, NVM, compensation and field updates from the C host library the session built.

- a calibration of serial and CAN C boards ends PASS and verified (readback, reset, the
  compensated stream), within the truth tolerance of the Python boards' test; the CAN
  board's UDS goes through the C ISO-TP server (``CIsoTp``);
- a subset of the fault matrix on C boards: a brownout and a failing flash on the first
  COMMIT are retried to PASS; a brownout on every COMMIT of a calibrated board ends ERROR
  at 'commit' after the retry bound and the torn slot never boots: the old calibration
  stays in force;
- the CLI path: ``station calibrate --simulate 2 --firmware c`` ends 2/2 PASS.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mocks.cboard import CCore, CIsoTp
from mocks.cfirmware import CFrameDecoder, CLibrary
from mocks.fleet import Fleet, FleetConfig
from station.api import calibrate
from station.config import Config
from station.model import Outcome
from station.store import RecordStore
from tests.station.test_fault_matrix import (
    PROFILE,
    _check_no_point_lost,
    _check_not_bricked,
    _check_truth,
    _config,
    _events,
    _has,
    _probe_all,
    _targets,
)


@pytest.fixture
def c_env(monkeypatch: pytest.MonkeyPatch, host_lib: CLibrary) -> CLibrary:
    """The station and every fleet (in this process or its own) use the session's build."""
    monkeypatch.setenv("IMUCAL_HOST_LIB", str(host_lib.path))
    monkeypatch.setenv("IMUCAL_SECRET", "494d5543414c2064656d6f207365637265742c206e6f7420666f722070726f64")
    monkeypatch.delenv("IMUCAL_SECRET_FILE", raising=False)
    return host_lib


def _c_fleet(tmp_path: Path, cfg: Config, faults: str, n_serial: int = 2,
             n_can: int = 1) -> Fleet:
    return Fleet(FleetConfig(
        n_serial=n_serial, n_can=n_can, seed=23, faults=faults, profile=PROFILE,
        speed=cfg.simulate.speed, can_interface="udp_multicast", can_port=cfg.can.port,
        can_bitrate=cfg.simulate.can_bitrate, rundir=tmp_path / "fleet", firmware="c",
    )).start()


@pytest.mark.timeout(200)
def test_c_boards_calibrate_pass_and_verified_and_faults_are_survived(
    tmp_path: Path, c_env: CLibrary
) -> None:
    cfg = _config(tmp_path)
    fleet = _c_fleet(tmp_path, cfg, "0:brownout=1,1:flashfail=1", n_serial=3)
    try:
        assert all(isinstance(fleet.firmware(i).core, CCore) for i in range(4))
        targets = _targets(fleet)
        run = calibrate(cfg, targets)
        c_status = [fleet.firmware(i).core.c.status() for i in range(4)]  # type: ignore[attr-defined]
        decoder = fleet.link(2).decoder  # type: ignore[union-attr]
        can_link = fleet.link(3)
        rows = _probe_all(cfg, targets)
    finally:
        fleet.stop()
    summary = [(b.board, b.outcome.value, b.reasons[:1]) for b in run.boards]
    assert all(b.outcome == Outcome.PASS for b in run.boards), summary
    for b in run.boards:
        assert b.nvm.written and b.nvm.verified and b.nvm.sequence == 1, b.board
        _check_truth(b)
        _check_not_bricked(b, rows[b.board])
        assert rows[b.board]["protocol"] == "1.1"
    # the C core did the work: it answered the requests, made the samples, and took the
    # faults (a power loss, a failed program) in its own commit
    for st in c_status:
        assert st.uds_requests > 20 and st.samples > 100, st
    assert c_status[0].power_losses == 1 and c_status[1].flash_failures == 1, c_status[:2]
    # a serial board's host bytes went through the C receiver, and the CAN board's
    # requests through the C ISO-TP server (issue 21: no can-isotp on the board side)
    assert isinstance(decoder, CFrameDecoder) and decoder.stats.frames > 20
    assert isinstance(can_link.own_uds, CIsoTp) and can_link.stats.requests > 20  # type: ignore[union-attr]
    writes = [row["write_count"] for row in rows]
    assert writes == [2, 2, 1, 1], writes
    with RecordStore(run.paths["db"]) as store:
        _check_no_point_lost(store, run)
        assert _has(_events(store, run.info.run_id, 0), "attempt 1/3 failed in commit")
        assert _has(_events(store, run.info.run_id, 1), "attempt 1/3 failed in commit",
                    "general_programming_failure")


@pytest.mark.timeout(200)
def test_a_torn_slot_on_a_c_board_still_boots_the_old_calibration(
    tmp_path: Path, c_env: CLibrary
) -> None:
    cfg = _config(tmp_path)
    fleet = _c_fleet(tmp_path, cfg, "", n_serial=2, n_can=0)
    try:
        first = calibrate(cfg, _targets(fleet))
    finally:
        fleet.stop()
    assert [b.outcome for b in first.boards] == [Outcome.PASS] * 2, [b.reasons for b in first.boards]
    # the same boards (same seed and run directory: same UIDs and NVM), again: board 0 loses
    # power at a random byte of every COMMIT, board 1 is healthy
    fleet = _c_fleet(tmp_path, cfg, "0:brownout=5", n_serial=2, n_can=0)
    try:
        targets = _targets(fleet)
        run = calibrate(cfg, targets)
        st = fleet.firmware(0).core.c.status()  # type: ignore[attr-defined]
        rows = _probe_all(cfg, targets)
    finally:
        fleet.stop()
    attempts = cfg.retries.transaction
    torn, healthy = run.boards
    assert torn.outcome == Outcome.ERROR and torn.failed_step == "commit", torn.reasons
    assert st.power_losses == attempts and st.commits == attempts
    assert st.active_slot == 0  # booted from slot A after every power loss
    _check_not_bricked(torn, rows[0])
    assert rows[0]["slots"]["A"]["valid"] is True and rows[0]["slots"]["A"]["sequence"] == 1
    assert rows[0]["slots"]["B"]["valid"] is False, rows[0]  # torn
    assert rows[0]["write_count"] == 1 + attempts
    assert healthy.outcome == Outcome.PASS and healthy.nvm.slot == 1 and healthy.nvm.sequence == 2
    _check_truth(healthy)


@pytest.mark.timeout(200)
def test_station_calibrate_simulate_firmware_c(tmp_path: Path, c_env: CLibrary) -> None:
    out = tmp_path / "out"
    cfg = tmp_path / "station.toml"  # the short test sweep: the sweep is not under test here
    cfg.write_text(f'[simulate]\nprofile = "{PROFILE}"\n')
    cmd = [sys.executable, "-m", "station.cli", "calibrate", "--simulate", "2", "--firmware", "c",
           "--config", str(cfg), "--db", str(tmp_path / "s.db"), "--output-dir", str(out),
           "--no-plots", "--speed", "150"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=dict(os.environ))
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "pass: 2  fail: 0  error: 0" in done.stdout, done.stdout[-2000:]
