"""A full chamber out of the box: 64 simulated boards through the CLI and the TUI, and the
budget's refusal of a batch the buses cannot carry.

"Default settings" here means the shipped configuration, the full 87.5-minute sweep
included, except where the files go: the fleet layout, the link budget, the speed the
station picks for this machine and every limit are the defaults. (With the 25-minute test
sweep, ~27 s at x55, a CAN board whose start-up exchanges were slow on a busy bus could
miss the whole low piece: 2 of 4 fresh-clone runs saw one.) Marked `scale` (pytest -m
scale runs just these).
"""

from __future__ import annotations

import asyncio
import dataclasses
import re
import time
from pathlib import Path
from typing import Any

import pytest

from station.batch import BatchOptions, Phase
from station.cli import main
from station.config import load_config
from station.model import Outcome
from station.simulate import free_udp_port
from station.store import RecordStore
from station.tui.app import StationApp
from station.tui.screens import ConfirmDialog, StartDialog

pytestmark = pytest.mark.scale

def _config_file(tmp_path: Path, extra: str = "") -> Path:
    f = tmp_path / "station.toml"
    f.write_text(f"[station]\nplots = false\n[can]\nport = {free_udp_port()}\n{extra}",
                 encoding="utf-8")
    return f


@pytest.mark.timeout(600)
def test_a_full_chamber_of_64_boards_passes_at_the_default_settings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _config_file(tmp_path)
    rc = main(["calibrate", "--config", str(cfg), "--simulate", "32", "--simulate-can", "32",
               "--output-dir", str(tmp_path / "out")])
    out, err = capsys.readouterr()
    assert rc == 0, out[-3000:] + err[-3000:]
    assert "pass: 64  fail: 0  error: 0  aborted: 0" in out
    # the plan was shown before the boards started: 4 buses of 8, each within its share
    plans = re.findall(r"bus udp_multicast:\S+: 8 boards at (\d+) Hz = (\d+)% of 1,000 kbit/s", err)
    assert len(plans) == 4 and all(int(pct) <= 70 for _, pct in plans), err[:2000]
    with RecordStore(tmp_path / "out" / "station.db") as store:
        (info,) = store.runs()
        run = store.load_run(info.run_id)
    assert len(run.boards) == 64
    for b in run.boards:
        assert b.outcome == Outcome.PASS and b.nvm.verified, (b.board, b.reasons)
        assert b.stats.get("disconnects", 0) == 0, (b.board, b.stats)  # never lost to the simulator
    plan = info.batch["plan"]
    assert plan["speed"] <= 120 and sum(link["boards"] for link in plan["links"]) == 64
    # what the simulator did is recorded with the run and told at the end
    sim = info.batch["simulator"]
    assert sim["samples"] > 0 and sim["skipped_samples"] >= 0 and sim["max_lag_s"] >= 0
    assert re.search(r"simulator: max lag [\d.]+ s, [\d,]+ of [\d,]+ samples late", err), err[-2000:]


@pytest.mark.timeout(600)
def test_the_tui_drives_a_full_chamber_without_an_error(tmp_path: Path) -> None:
    cfg = load_config(_config_file(tmp_path))
    cfg = dataclasses.replace(cfg, station=dataclasses.replace(cfg.station, output_dir=str(tmp_path / "out")))
    options = BatchOptions(config=cfg, simulate=32, simulate_can=32)
    seen: dict[str, Any] = {}

    async def drive() -> None:
        app = StationApp(options, operator="op1", lot="L64", prefs_path=tmp_path / "tui.json")
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.press("s")
            deadline = time.monotonic() + 30
            while not isinstance(app.screen, StartDialog) and time.monotonic() < deadline:
                await pilot.pause(0.05)
            await pilot.press("enter")
            while (app.batch is None or app.batch.phase != Phase.RUNNING) and time.monotonic() < deadline + 60:
                await pilot.pause(0.1)
            batch = app.batch
            assert batch is not None and batch.phase == Phase.RUNNING, getattr(batch, "error", "")
            # a while of collecting: every board identified, pre-flighted and collecting points
            end = time.monotonic() + 150
            while time.monotonic() < end:
                boards = batch.snapshot()
                errors = [(b.board, b.reason) for b in boards if b.outcome == Outcome.ERROR]
                assert not errors, errors
                if sum(1 for b in boards if b.n_low + b.n_high >= 10) == 64:
                    break
                await pilot.pause(0.5)
            seen["boards"] = batch.snapshot()
            seen["header"] = batch.view().plan
            batch.settle()
            if batch.phase == Phase.RUNNING:  # (the short sweep may have let every board end)
                await pilot.press("a")
                while not isinstance(app.screen, ConfirmDialog) and time.monotonic() < end + 10:
                    await pilot.pause(0.05)
                await pilot.press("enter")
                while batch.phase != Phase.FINISHED and time.monotonic() < end + 120:
                    await pilot.pause(0.2)
            seen["phase"] = batch.settle()
            seen["final"] = batch.snapshot()

    asyncio.run(drive())
    boards = seen["boards"]
    assert len(boards) == 64 and all(b.n_low + b.n_high >= 10 for b in boards), \
        [(b.board, b.step, b.n_low, b.n_high) for b in boards if b.n_low + b.n_high < 10]
    assert "4 CAN buses: 8 boards at" in seen["header"] and "32 serial ports" in seen["header"]
    # aborted and finished, or every board ended on its own (WAITING: one did not pass)
    assert seen["phase"] in (Phase.FINISHED, Phase.WAITING), seen["phase"]
    errors = [(b.board, b.reason) for b in seen["final"] if b.outcome == Outcome.ERROR]
    assert not errors, errors


def test_a_batch_its_buses_cannot_carry_is_refused_before_any_board_is_touched(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _config_file(tmp_path, "bitrate = 50000\n")
    db = tmp_path / "out" / "station.db"
    rc = main(["calibrate", "--config", str(cfg), "--can", "udp_multicast:239.74.163.2:1-63",
               "--db", str(db), "--output-dir", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "63 boards x 3 Hz x 405 bit" in err and "spread them over 3 buses" in err
    with RecordStore(db) as store:
        assert store.runs() == []  # refused before a run was started or a link opened
