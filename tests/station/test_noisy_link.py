"""Issue 11 end to end: the station calibrates boards over a noisy UART with SPEC v1.1.

- 4 serial boards with ``--faults "corrupt=0.01,drop=0.002"`` (before v1.1: 4/4 ERROR in
  read_as_found within seconds) end 4/4 PASS, written and verified, and the journal holds
  every accepted point.
- At ``corrupt=0.03`` a board ends PASS or ERROR with the measured diagnosis ("link too
  noisy: N % of frames failed CRC ..."), never anything else, and never with a wrong
  record in its flash: read from the board's own persisted flash afterwards, every valid
  slot holds either what it held before or exactly the record the station wrote.
- A fleet made to speak v1.0 is still calibrated by this station (the v1.0 transfers).

The fleet is a separate process, as ``--simulate`` starts it, with a run directory of its
own so that its flash can be read after it stopped.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import pytest

from firmware_protocol import nvm
from station.api import DEMO_SECRET_HEX, calibrate
from station.config import Config
from station.model import Outcome, RunResult
from station.simulate import start_fleet
from station.store import RecordStore
from tests.station.sweep_config import short_sweep_config


@pytest.fixture(autouse=True)
def _secret(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("IMUCAL_SECRET", DEMO_SECRET_HEX)
    monkeypatch.delenv("IMUCAL_SECRET_FILE", raising=False)


def _config(tmp_path: Path) -> Config:
    # 10 Hz: a 4 s window keeps enough of its samples when a quarter of the frames are lost
    return short_sweep_config(tmp_path, rate_hz=10)


def _flash(rundir: Path) -> dict[str, list[bytes]]:
    """uid hex -> the two slots as the board's flash holds them (its persisted image; a
    board whose flash was never programmed has no image: both slots erased)."""
    out: dict[str, list[bytes]] = defaultdict(lambda: [nvm.ERASED, nvm.ERASED])
    for f in (rundir / "nvm").glob("*.json"):
        out[f.stem] = [bytes.fromhex(s) for s in json.loads(f.read_text())["slots"]]
    return out


def _run(tmp_path: Path, n: int, faults: str, protocol: str = "1.1") -> tuple[RunResult, Path]:
    cfg = _config(tmp_path)
    rundir = tmp_path / "fleet"
    fleet = start_fleet(cfg, n, 0, seed=5, faults=faults,
                        extra_args=["--rundir", str(rundir), "--protocol", protocol])
    try:
        run = calibrate(cfg, fleet.targets)
    finally:
        fleet.stop()
    return run, rundir


def _journal_is_complete(run: RunResult) -> None:
    with RecordStore(run.paths["db"]) as store:
        for b in run.boards:
            journal = store.load_points(run.info.run_id, b.board)
            assert len(journal) == b.points, (b.board, len(journal), b.points)
            assert [p.index for p in journal] == list(range(b.points))


def _valid_slots(slots: list[bytes], uid: bytes) -> list[bytes]:
    return [s for s in slots if nvm.check_slot(s, uid).valid]


@pytest.mark.timeout(240)
def test_one_percent_corrupt_bytes_four_serial_boards_pass(tmp_path: Path) -> None:
    run, rundir = _run(tmp_path, 4, "corrupt=0.01,drop=0.002")
    reasons = {b.board: (b.outcome.value, b.reasons[:1], b.stats.get("crc")) for b in run.boards}
    assert [b.outcome for b in run.boards] == [Outcome.PASS] * 4, reasons
    _journal_is_complete(run)
    flash = _flash(rundir)
    for b in run.boards:
        assert b.nvm.written and b.nvm.verified and b.nvm.sequence == 1, b.board
        assert b.stats["crc"] > 0 and b.stats["naks"] > 0, b.stats  # the line really was noisy
        assert b.uid is not None and b.nvm.record_hex is not None and b.nvm.slot is not None
        # what the board holds is, byte for byte, what the station wrote
        assert flash[b.uid][b.nvm.slot] == bytes.fromhex(b.nvm.record_hex)


@pytest.mark.timeout(300)
def test_three_percent_is_pass_or_a_diagnosis_and_never_a_wrong_record(tmp_path: Path) -> None:
    run, rundir = _run(tmp_path, 3, "corrupt=0.03")
    flash = _flash(rundir)
    for b in run.boards:
        assert b.outcome in (Outcome.PASS, Outcome.ERROR), (b.board, b.outcome, b.reasons)
        if b.outcome == Outcome.ERROR:
            assert "link too noisy: " in b.reasons[0], b.reasons
            assert "% of frames failed CRC" in b.reasons[0], b.reasons
        if b.uid is None:
            continue  # never identified: nothing can have been written
        uid = bytes.fromhex(b.uid)
        wrote = bytes.fromhex(b.nvm.record_hex) if b.nvm.record_hex else None
        for slot in _valid_slots(flash[b.uid], uid):
            # a fresh fleet's boards hold nothing before the run: every valid slot is ours
            assert slot == wrote, (b.board, b.outcome, b.reasons)
        if b.outcome == Outcome.PASS:
            assert b.nvm.verified and wrote in flash[b.uid]
    _journal_is_complete(run)


@pytest.mark.timeout(240)
def test_a_v1_0_fleet_is_still_calibrated(tmp_path: Path) -> None:
    run, rundir = _run(tmp_path, 2, "", protocol="1.0")
    assert [b.outcome for b in run.boards] == [Outcome.PASS] * 2, [b.reasons for b in run.boards]
    flash = _flash(rundir)
    for b in run.boards:
        assert b.nvm.verified and b.uid is not None and b.nvm.record_hex is not None
        assert bytes.fromhex(b.nvm.record_hex) in flash[b.uid]
        assert b.stats["naks"] == 0  # a v1.0 board never NAKs
