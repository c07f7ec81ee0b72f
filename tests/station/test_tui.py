"""The operator's TUI: Pilot tests, snapshot tests, and a look through tmux.

Most tests drive the real app and the real `Batch` around a FakeEngine whose
boards the test moves by hand, so what is on the screen is decided by the test
and not by a clock; the simulated tests at the end run the real engine against
the mock fleet, as an operator would.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import html
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from pathlib import Path
from typing import Any

import pytest
from textual.app import ScreenStackError
from textual.widgets import Input

from firmware_protocol.estimator import EstimatorBank, EstimatorConfig, SensorFit
from firmware_protocol.services import Identity
from station.batch import Batch, BatchOptions, Phase
from station.config import Config, load_config, with_overrides
from station.errors import ConfigError
from station.model import (
    BoardProgress,
    BoardResult,
    NvmOutcome,
    Outcome,
    Point,
    RunInfo,
    RunResult,
    Step,
    Target,
)
from station.outputs import OutputPaths
from station.run.engine import BoardView
from station.tui.app import StationApp
from station.tui.prefs import Prefs
from station.tui.screens import ConfirmDialog, DetailScreen, StartDialog, SummaryScreen
from station.tui.widgets import BoardTable, FitPlot, coverage_bar

SIZE = (80, 24)


def sync(fn: Callable[..., Coroutine[Any, Any, None]]) -> Callable[..., None]:
    """Run an async Pilot test without a pytest asyncio plugin (the project has none)."""

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> None:
        asyncio.run(fn(*args, **kwargs))

    return run
RUN_ID = "20250301-091500-c0ffee"


# -- a fake engine: the Engine's public surface, boards moved by the test -----------------


class FakeRunner:
    def __init__(self, index: int, target: Target) -> None:
        self.index = index
        self.target = target
        self.progress = BoardProgress(index, target.label, target.transport)
        self.identity: Identity | None = None
        self.as_found: dict[str, Any] = {}
        self.nvm_out = NvmOutcome()
        self.points: list[Point] = []


class FakeEngine:
    """Quacks like `engine.Engine` for the TUI; nothing runs unless the test says so."""

    instances: list[FakeEngine] = []

    def __init__(self, config: Config, targets: list[Target], *, operator: str = "",
                 lot: str = "", **_: Any) -> None:
        self.config = config
        self.targets = targets
        self.store: Any = None
        self.abort_event = threading.Event()
        self.started = False
        self.closed = False
        self.retried: list[int] = []
        self.info = RunInfo(run_id=RUN_ID, station_id="ST-01", operator=operator, lot=lot,
                            software_version="0.1.0", git_describe="test", config_hash="c",
                            limits_hash="l", started="2025-03-01T09:15:00+00:00")
        self.runners = [FakeRunner(i, t) for i, t in enumerate(targets)]
        self.bank = {s: EstimatorBank(len(targets), EstimatorConfig()) for s in ("gyro", "accel")}
        FakeEngine.instances.append(self)

    # the surface the TUI uses
    def start(self) -> None:
        self.started = True

    def snapshot(self) -> list[BoardProgress]:
        return [dataclasses.replace(r.progress, log=list(r.progress.log)) for r in self.runners]

    def wait(self, timeout: float | None = None) -> bool:
        return all(r.progress.outcome is not None for r in self.runners)

    def abort(self, reason: str = "aborted by operator") -> None:
        self.abort_event.set()
        for r in self.runners:
            if r.progress.outcome is None:
                self.finish(r.index, Outcome.ABORTED, reason)

    def abort_board(self, index: int) -> None:
        if self.runners[index].progress.outcome is None:
            self.finish(index, Outcome.ABORTED, "aborted by operator")

    def retry_board(self, index: int) -> bool:
        p = self.runners[index].progress
        if p.outcome is None:
            return False
        self.retried.append(index)
        self.runners[index].progress = BoardProgress(
            index, p.port, p.transport, step=Step.CONNECT, serial=p.serial, attempt=p.attempt + 1,
            log=["09:20:00 retry requested by operator"])
        return True

    def points_of(self, index: int) -> list[Point]:
        return list(self.runners[index].points)

    def board_view(self, index: int) -> BoardView | None:
        if not 0 <= index < len(self.runners):
            return None
        r = self.runners[index]
        return BoardView(progress=dataclasses.replace(r.progress, log=list(r.progress.log)),
                         identity=r.identity, as_found=dict(r.as_found), nvm=r.nvm_out,
                         points=tuple(r.points), fits=self.fits_of(index),
                         breakpoint_c=float(self.config.estimator.breakpoint_c))

    def fits_of(self, index: int) -> dict[str, SensorFit] | None:
        return {s: b.fit(index) for s, b in self.bank.items()}

    def close(self) -> None:
        self.closed = True

    def result(self) -> RunResult:
        boards = tuple(_board_result(r) for r in self.runners if r.progress.outcome is not None)
        return RunResult(info=self.info, boards=boards, aborted=self.abort_event.is_set())

    # what the test does to the boards
    def identify(self, index: int, serial: str) -> None:
        r = self.runners[index]
        r.identity = Identity(uid=bytes(range(index, index + 12)), serial=serial, hw_version=2,
                              fw_version=(1, 4, 0), protocol_version=0x0100, nvm_layout_version=1,
                              node_id=index, gyro_lsb=0.00875, accel_lsb=0.000061, temp_lsb=0.01,
                              max_rate=400, product_id=0x1A01, model="IMU6")
        r.as_found = {"active_slot": None, "slot_valid": [False, False], "slot_seq": [0, 0],
                      "write_count": 0}
        r.progress.serial = serial
        r.progress.step = Step.READ_AS_FOUND
        r.progress.log.append(f"09:15:0{index} identified {serial} uid {r.identity.uid.hex()} fw 1.4.0")

    def collect(self, index: int, n: int, t0: float = -20.0, dt: float = 3.0) -> None:
        """n deterministic points along the sweep, into a real estimator bank."""
        r = self.runners[index]
        r.progress.step = Step.COLLECT
        for k in range(n):
            t = t0 + dt * k
            wiggle = 0.002 * math.sin(k * 1.7 + index)
            g = (0.010 * t + 0.3 + wiggle, -0.006 * t + 0.1 - wiggle, 0.003 * (t - 25) ** 2 / 50)
            a = (0.0004 * t + 0.01, -0.0002 * t + wiggle / 10, 0.0003 * t - 0.02)
            p = Point(board=index, index=len(r.points), t_us=k * 10_000_000, temperature=t,
                      gyro=g, accel=a)
            r.points.append(p)
            self.bank["gyro"].add(index, t, g)
            self.bank["accel"].add(index, t, a)
        lo = [p.temperature for p in r.points if p.temperature < 25]
        hi = [p.temperature for p in r.points if p.temperature >= 25]
        pr = r.progress
        pr.temperature = r.points[-1].temperature if r.points else None
        pr.n_low, pr.n_high = len(lo), len(hi)
        pr.span_low = max(lo) - min(lo) if len(lo) > 1 else 0.0
        pr.span_high = max(hi) - min(hi) if len(hi) > 1 else 0.0
        pr.coverage = min(1.0, (len(lo) + len(hi)) / 30)
        pr.log.append(f"09:16:0{index} collecting: {len(r.points)} points")

    def finish(self, index: int, outcome: Outcome, reason: str = "", residual: float | None = None) -> None:
        r = self.runners[index]
        p = r.progress
        p.outcome, p.reason, p.step = outcome, reason, Step.DONE
        if residual is not None:
            p.residual = residual
        if outcome == Outcome.PASS:
            r.nvm_out = NvmOutcome(written=True, verified=True, slot=0, sequence=1, as_left={
                "active_slot": 0, "slot_valid": [True, False], "slot_seq": [1, 0], "write_count": 1,
                "active": {"sequence": 1, "cal_time": 0, "station_id": "ST-01", "crc32": 0x1234ABCD}})
        p.log.append(f"09:40:0{index} {outcome.value.upper()}" + (f": {reason}" if reason else ""))


def _board_result(r: FakeRunner) -> BoardResult:
    p = r.progress
    assert p.outcome is not None
    return BoardResult(
        board=r.index, port=p.port, transport=p.transport, uid=r.identity.uid.hex() if r.identity else None,
        serial=p.serial or None, firmware="1.4.0", outcome=p.outcome,
        reasons=(p.reason,) if p.reason else (), failed_step=None, marginal=False, sensors={},
        checks=(), nvm=r.nvm_out, points=len(r.points), rejected_windows=0, stats={})


class Clock:
    """The batch's elapsed time is whatever the test says (no clock in a snapshot)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def fixed_writer(run: RunResult, points_of: Any, paths: OutputPaths, config: Config) -> RunResult:
    """Fixed paths, so a snapshot does not show the test's temporary directory."""
    return dataclasses.replace(run, paths={
        "db": "station-output/station.db", "json": f"station-output/run-{RUN_ID}.json",
        "csv": f"station-output/run-{RUN_ID}.csv", "plots": f"station-output/plots-{RUN_ID}"})


def fake_targets(n: int) -> tuple[Target, ...]:
    return tuple(Target("serial", url=f"/dev/ttyUSB{i}") if i % 2 == 0 else
                 Target("can", interface="socketcan", channel="can0", node_id=i) for i in range(n))


class Rig:
    """A StationApp around real `Batch`es with FakeEngines, and handles on both."""

    def __init__(self, tmp_path: Path, n: int = 3, operator: str = "op7", lot: str = "LOT-42") -> None:
        self.clock = Clock()
        self.tmp_path = tmp_path
        cfg = with_overrides(load_config(None), station={"output_dir": str(tmp_path / "out")})
        self.options = BatchOptions(config=cfg, targets=fake_targets(n))
        self.batches: list[Batch] = []
        self.app = StationApp(self.options, operator=operator, lot=lot,
                              batch_factory=self.make_batch, prefs_path=tmp_path / "tui.json",
                              refresh_s=0.1, plot_refresh_s=0.1)

    def make_batch(self, operator: str, lot: str, number: int) -> Batch:
        b = Batch(self.options, operator, lot, number=number, engine_factory=FakeEngine,
                  writer=fixed_writer, clock=self.clock)
        self.batches.append(b)
        return b

    @property
    def engine(self) -> FakeEngine:
        engine = self.batches[-1].engine
        assert isinstance(engine, FakeEngine)
        return engine

    def populate(self) -> None:
        """A batch half way: one pass, one collecting, one error."""
        e = self.engine
        e.identify(0, "IMU-000101")
        e.collect(0, 36)
        e.finish(0, Outcome.PASS, residual=1.4e-3)
        e.identify(1, "IMU-000102")
        e.collect(1, 14)
        e.identify(2, "IMU-000103")
        e.collect(2, 30)
        e.finish(2, Outcome.ERROR, "commit: board NAK 0x72 (general programming failure)",
                 residual=2.1e-3)
        self.clock.now += 754


async def until(pilot: Any, cond: Callable[[], bool], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        await pilot.pause(0.05)


def screen_text(app: StationApp) -> str:
    """What the terminal shows, as plain text (what a person would read).

    Read from Textual's public screenshot (``App.export_screenshot``, the SVG its snapshot
    tests compare): each ``<text>`` element is a run of cells on one terminal line (its
    clip-path names the line), placed at ``x`` = column x the cell width.
    """
    try:
        svg = app.export_screenshot()
    except ScreenStackError:  # between two screens (a dialog closing): nothing is shown yet
        return ""
    width, height = app.size.width, app.size.height
    grid = [[" "] * width for _ in range(height)]
    runs = re.findall(r'<text [^>]*?x="([\d.]+)"[^>]*?textLength="([\d.]+)"'
                      r'[^>]*?clip-path="url\(#terminal-\d+-line-(\d+)\)">([^<]*)</text>', svg)
    cell = min((float(n) / len(html.unescape(t)) for _, n, _, t in runs if html.unescape(t).strip()),
               default=12.2)
    for x, _, line, text in runs:
        row, col = int(line), round(float(x) / cell)
        for k, ch in enumerate(html.unescape(text).replace("\xa0", " ").rstrip("\n")):
            if 0 <= row < height and 0 <= col + k < width:
                grid[row][col + k] = ch
    return "\n".join("".join(r).rstrip() for r in grid)


def plotted(app: StationApp) -> list[int]:
    """Points drawn on each plot of the detail screen ([] while it is still composing)."""
    plots = list(app.screen.query(FitPlot)) if isinstance(app.screen, DetailScreen) else []
    return [p._drawn[0] if p._drawn is not None else -1 for p in plots]


def cells(app: StationApp, row: int) -> list[str]:
    """One row of the main board table, as text."""
    table = app.main.query_one("#boards", BoardTable)
    if not table.is_valid_row_index(row):
        return [""] * len(BoardTable.COLUMNS)  # not there yet: the batch is still starting
    return [str(c).strip() for c in table.get_row_at(row)]


async def start_batch(rig: Rig, pilot: Any) -> None:
    await pilot.press("s")
    await until(pilot, lambda: isinstance(rig.app.screen, StartDialog))
    await pilot.press("enter")
    await until(pilot, lambda: bool(rig.batches) and rig.batches[-1].phase == Phase.RUNNING)


# -- unit checks of the pieces -------------------------------------------------------------


def test_prefs_round_trip_and_xdg(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    path = Prefs.default_path()
    assert path == tmp_path / "xdg" / "imucal-station" / "tui.json"
    assert Prefs.load(path) == Prefs()
    Prefs("op1", "L1", {"theme": "x"}).save(path)
    assert Prefs.load(path) == Prefs("op1", "L1", {"theme": "x"})
    path.write_text("{not json")
    assert Prefs.load(path) == Prefs()


def test_coverage_bar_is_fixed_width() -> None:
    for frac in (0.0, 0.01, 0.5, 0.99, 1.0, 2.0, -1.0):
        filled, empty = coverage_bar(frac, 8)
        assert len(filled) + len(empty) == 8
    assert coverage_bar(1.0, 8) == ("█" * 8, "")


def test_batch_finish_is_idempotent_and_releases(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    b = rig.make_batch("op", "lot", 1)
    b.start()
    assert b.phase == Phase.RUNNING and rig.engine.started and rig.engine.store is not None
    assert b.paths is not None and b.paths.db.parent == tmp_path / "out"
    run = b.finish(abort=True)
    assert run is not None and run.aborted and rig.engine.closed
    assert {x.outcome for x in run.boards} == {Outcome.ABORTED}
    assert b.finish() is run and b.store is None


# -- Pilot tests with the fake engine ------------------------------------------------------


@sync
async def test_start_dialog_prefilled_and_remembered(tmp_path: Path) -> None:
    rig = Rig(tmp_path, operator="op1", lot="L1")
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        assert (rig.batches[0].operator, rig.batches[0].lot) == ("op1", "L1")
        await until(pilot, lambda: (tmp_path / "tui.json").exists())
    assert Prefs.load(tmp_path / "tui.json") == Prefs("op1", "L1")
    # the next session remembers them without --operator/--lot
    rig2 = Rig(tmp_path, operator="", lot="")
    async with rig2.app.run_test(size=SIZE) as pilot:
        await pilot.press("s")
        await until(pilot, lambda: isinstance(rig2.app.screen, StartDialog))
        await until(pilot, lambda: "op1" in screen_text(rig2.app) and "L1" in screen_text(rig2.app))
        await pilot.press("enter")
        await until(pilot, lambda: bool(rig2.batches))
        assert rig2.batches[0].lot == "L1"


@sync
async def test_start_dialog_requires_operator(tmp_path: Path) -> None:
    rig = Rig(tmp_path, operator="", lot="")
    async with rig.app.run_test(size=SIZE) as pilot:
        await pilot.press("s")
        await until(pilot, lambda: isinstance(rig.app.screen, StartDialog))
        await pilot.press("enter")
        await pilot.pause()
        assert isinstance(rig.app.screen, StartDialog) and not rig.batches
        await pilot.press(*"op9", "tab", *"L9", "enter")
        await until(pilot, lambda: bool(rig.batches) and rig.batches[0].phase == Phase.RUNNING)
        assert (rig.batches[0].operator, rig.batches[0].lot) == ("op9", "L9")


@sync
async def test_rows_progress_live(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        await until(pilot, lambda: cells(rig.app, 0)[4] == "pending")
        rig.engine.identify(0, "IMU-000101")
        rig.engine.collect(0, 10)
        await until(pilot, lambda: cells(rig.app, 0)[4] == "collect")
        assert cells(rig.app, 0)[3] == "IMU-000101" and cells(rig.app, 0)[6] == "10/0"
        for i in range(3):
            rig.engine.finish(i, Outcome.PASS, residual=1e-3)
        await until(pilot, lambda: all("PASS" in cells(rig.app, i)[9] for i in range(3))
                    and isinstance(rig.app.screen, SummaryScreen)
                    and "pass 3" in screen_text(rig.app))
        # every board passed: the batch finished and wrote its outputs on its own
        assert rig.engine.closed and rig.app.last_run is not None
        assert "station-output/station.db" in screen_text(rig.app)
        assert rig.app.exit_code() == 0


@sync
async def test_detail_view(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        rig.populate()
        await pilot.pause(0.2)
        await pilot.press("enter")
        await until(pilot, lambda: isinstance(rig.app.screen, DetailScreen))
        screen = rig.app.screen
        await until(pilot, lambda: plotted(rig.app) == [36, 36])
        assert "board 0  IMU-000101" in screen_text(rig.app)
        assert "gyro offset (dps)" in screen_text(rig.app)
        await pilot.press("2")
        await pilot.pause(0.2)
        info = screen_text(rig.app)
        assert "uid        000102030405060708090a0b" in info and "NVM found" in info
        assert "hysteresis not yet (needs heating and cooling" in info
        assert "verified, slot A seq 1" in info
        await pilot.press("3")
        await pilot.pause(0.2)
        log_lines = "\n".join(screen.query_one("#board-log").lines)  # type: ignore[attr-defined]
        assert "identified IMU-000101" in log_lines and "PASS" in log_lines
        # the plot is live: new points are drawn on the next timer tick, not per sample
        await pilot.press("escape", "down", "enter")
        await until(pilot, lambda: isinstance(rig.app.screen, DetailScreen) and rig.app.screen.index == 1)
        rig.engine.collect(1, 5, t0=22.0)
        await until(pilot, lambda: plotted(rig.app) == [19, 19])


@sync
async def test_retry_failed_board_only(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        rig.populate()
        await until(pilot, lambda: "ERROR" in cells(rig.app, 2)[9])
        await pilot.press("down", "down", "r")
        await until(pilot, lambda: cells(rig.app, 2)[4].startswith("connec"))
        assert rig.engine.retried == [2]
        assert "PASS" in cells(rig.app, 0)[9] and cells(rig.app, 1)[4] == "collect"
        # r on a running board does nothing
        await pilot.press("up", "r")
        await pilot.pause(0.2)
        assert rig.engine.retried == [2]


@sync
async def test_all_done_with_a_failure_waits_for_retry_or_finish(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        rig.populate()
        rig.engine.finish(1, Outcome.PASS)
        await until(pilot, lambda: rig.batches[0].phase == Phase.WAITING)
        await pilot.pause(0.3)
        assert not rig.engine.closed  # it waits: the operator may retry board 2
        await pilot.press("down", "down", "r")
        await until(pilot, lambda: rig.batches[0].phase == Phase.RUNNING)
        rig.engine.finish(2, Outcome.ERROR, "commit: again")
        await until(pilot, lambda: rig.batches[0].phase == Phase.WAITING)
        await pilot.press("f")
        await until(pilot, lambda: isinstance(rig.app.screen, SummaryScreen))
        assert rig.engine.closed and rig.app.exit_code() == 3


@sync
async def test_skip_one_board(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        rig.populate()
        await pilot.pause(0.2)
        await pilot.press("down", "x")
        await until(pilot, lambda: isinstance(rig.app.screen, ConfirmDialog))
        await pilot.press("y")
        await until(pilot, lambda: "SKIP" in cells(rig.app, 1)[9])
        assert "PASS" in cells(rig.app, 0)[9] and not rig.engine.abort_event.is_set()


@sync
async def test_abort_all_needs_confirmation(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        rig.populate()
        await pilot.press("a")
        await until(pilot, lambda: isinstance(rig.app.screen, ConfirmDialog))
        await pilot.press("enter")  # No has the focus
        await pilot.pause(0.2)
        assert not rig.engine.abort_event.is_set()
        await pilot.press("ctrl+c")
        await until(pilot, lambda: isinstance(rig.app.screen, ConfirmDialog))
        await pilot.press("y")
        await until(pilot, lambda: isinstance(rig.app.screen, SummaryScreen))
        assert rig.engine.abort_event.is_set() and rig.engine.closed
        assert "SKIP" in cells(rig.app, 1)[9] and "PASS" in cells(rig.app, 0)[9]
        assert rig.app.exit_code() == 4


@sync
async def test_quit_while_running_confirms_aborts_and_flushes(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        rig.populate()
        await pilot.press("q")
        await until(pilot, lambda: isinstance(rig.app.screen, ConfirmDialog))
        await pilot.press("n")
        await pilot.pause(0.2)
        assert rig.app.is_running and not rig.engine.abort_event.is_set()
        await pilot.press("q")
        await until(pilot, lambda: isinstance(rig.app.screen, ConfirmDialog))
        await pilot.press("y")
        await until(pilot, lambda: not rig.app.is_running)
    assert rig.engine.abort_event.is_set() and rig.engine.closed
    assert rig.batches[0].phase == Phase.FINISHED and rig.batches[0].store is None
    assert rig.app.return_value == 4


@pytest.mark.parametrize("key", ["q", "ctrl+c"])
@sync
async def test_quit_when_idle_needs_no_confirmation(tmp_path: Path, key: str) -> None:
    rig = Rig(tmp_path)
    async with rig.app.run_test(size=SIZE) as pilot:
        await pilot.press(key)
        await until(pilot, lambda: not rig.app.is_running)
    assert rig.app.return_value == 0


@sync
async def test_next_batch_is_a_new_engine(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        first = rig.engine
        for i in range(3):
            first.finish(i, Outcome.PASS)
        await until(pilot, lambda: isinstance(rig.app.screen, SummaryScreen))
        await pilot.press("n")
        await until(pilot, lambda: isinstance(rig.app.screen, StartDialog))
        await pilot.press("enter")
        await until(pilot, lambda: len(rig.batches) == 2 and rig.batches[1].phase == Phase.RUNNING)
        assert rig.engine is not first and rig.batches[1].number == 2
        await until(pilot, lambda: cells(rig.app, 0)[9] == "")


@sync
async def test_64_boards_scroll(tmp_path: Path) -> None:
    rig = Rig(tmp_path, n=64)
    async with rig.app.run_test(size=SIZE) as pilot:
        await start_batch(rig, pilot)
        rig.engine.finish(63, Outcome.FAIL, "slope gyro.low.x = 0.2 dps/°C (limit <= 0.1)")
        await pilot.pause(0.2)
        table = rig.app.main.query_one(BoardTable)
        assert table.row_count == 64
        await pilot.press("ctrl+end")
        await pilot.pause(0.2)
        assert table.cursor_row == 63 and table.scroll_y > 0
        await until(pilot, lambda: "board 63 socketcan:can0:63: FAIL - slope gyro.low.x"
                    in screen_text(rig.app))


@sync
async def test_start_failure_is_shown_and_can_be_retried(tmp_path: Path) -> None:
    rig = Rig(tmp_path)

    def broken(*a: Any, **k: Any) -> Any:
        raise ConfigError("no such port /dev/ttyUSB9")

    def make(operator: str, lot: str, number: int) -> Batch:
        b = Batch(rig.options, operator, lot, number=number, engine_factory=broken, clock=rig.clock)
        rig.batches.append(b)
        return b

    rig.app._batch_factory = make
    async with rig.app.run_test(size=SIZE) as pilot:
        await pilot.press("s", "enter")
        await until(pilot, lambda: bool(rig.batches) and rig.batches[0].phase == Phase.FAILED)
        await until(pilot, lambda: "could not start: no such port /dev/ttyUSB9" in screen_text(rig.app))
        await pilot.press("s")
        await until(pilot, lambda: isinstance(rig.app.screen, StartDialog))


# -- snapshots (deterministic: fake engine, fixed clock, fixed paths) -----------------------


def _snap_app(tmp_path: Path, n: int = 3) -> tuple[Rig, Callable[[Any], Any]]:
    rig = Rig(tmp_path, n=n)

    async def started(pilot: Any) -> None:
        await start_batch(rig, pilot)
        rig.populate()
        await pilot.pause(0.3)

    return rig, started


def test_snapshot_board_table(tmp_path: Path, snap_compare: Any) -> None:
    rig, started = _snap_app(tmp_path)
    assert snap_compare(rig.app, terminal_size=SIZE, run_before=started)


def test_snapshot_start_dialog(tmp_path: Path, snap_compare: Any) -> None:
    rig = Rig(tmp_path)

    async def dialog(pilot: Any) -> None:
        await pilot.press("s")
        await until(pilot, lambda: isinstance(rig.app.screen, StartDialog))
        await until(pilot, lambda: len(rig.app.screen.query(Input)) == 2)
        for field in rig.app.screen.query(Input):
            field.cursor_blink = False  # a blinking cursor makes the snapshot flaky under load
        await pilot.pause(0.2)

    assert snap_compare(rig.app, terminal_size=SIZE, run_before=dialog)


def test_snapshot_detail_plots(tmp_path: Path, snap_compare: Any) -> None:
    rig, started = _snap_app(tmp_path)

    async def detail(pilot: Any) -> None:
        await started(pilot)
        await pilot.press("enter")
        await until(pilot, lambda: isinstance(rig.app.screen, DetailScreen))
        await pilot.pause(0.3)

    assert snap_compare(rig.app, terminal_size=SIZE, run_before=detail)


def test_snapshot_detail_board_info(tmp_path: Path, snap_compare: Any) -> None:
    rig, started = _snap_app(tmp_path)

    async def detail(pilot: Any) -> None:
        await started(pilot)
        await pilot.press("enter")
        await until(pilot, lambda: isinstance(rig.app.screen, DetailScreen))
        await pilot.press("2")
        await pilot.pause(0.3)

    assert snap_compare(rig.app, terminal_size=SIZE, run_before=detail)


def test_snapshot_summary(tmp_path: Path, snap_compare: Any) -> None:
    rig, started = _snap_app(tmp_path)

    async def summary(pilot: Any) -> None:
        await started(pilot)
        rig.engine.finish(1, Outcome.FAIL, "slope gyro.low.x = 0.21 dps/°C (limit <= 0.1)")
        await until(pilot, lambda: rig.batches[0].phase == Phase.WAITING)
        await pilot.press("f")
        await until(pilot, lambda: isinstance(rig.app.screen, SummaryScreen))
        await pilot.pause(0.3)

    assert snap_compare(rig.app, terminal_size=SIZE, run_before=summary)


def test_snapshot_quit_confirmation(tmp_path: Path, snap_compare: Any) -> None:
    rig, started = _snap_app(tmp_path)

    async def quitting(pilot: Any) -> None:
        await started(pilot)
        await pilot.press("q")
        await until(pilot, lambda: isinstance(rig.app.screen, ConfirmDialog))
        await pilot.pause(0.2)

    assert snap_compare(rig.app, terminal_size=SIZE, run_before=quitting)


# -- the real engine against the mock fleet -------------------------------------------------


def sim_app(tmp_path: Path, n: int, faults: str = "", plots: bool = False) -> StationApp:
    cfg = with_overrides(load_config(None), station={"output_dir": str(tmp_path / "out"), "plots": plots},
                         # a 921,600-baud pty carries simulate.rate_hz = 5 Hz at x700
                         simulate={"speed": 700.0})
    options = BatchOptions(config=cfg, simulate=n, faults=faults)
    return StationApp(options, operator="op1", lot="L1", prefs_path=tmp_path / "tui.json")


@contextlib.asynccontextmanager
async def sim_running(app: StationApp) -> AsyncIterator[Any]:
    """run_test, and whatever happens in the test, no fleet process is left behind."""
    try:
        async with app.run_test(size=SIZE) as pilot:
            yield pilot
    finally:
        app.abandon()


def outcome_of(app: StationApp, row: int) -> str:
    return cells(app, row)[9].split(" ")[0] if cells(app, row)[9] else ""


@sync
async def test_simulated_batch_pass_detail_retry_and_quit(tmp_path: Path) -> None:
    """Two simulated boards; board 1's flash refuses every commit, so it ends ERROR."""
    app = sim_app(tmp_path, 2, faults="1:flashfail=9")
    async with sim_running(app) as pilot:
        await pilot.press("s")
        await until(pilot, lambda: isinstance(app.screen, StartDialog))
        await pilot.press("enter")
        await until(pilot, lambda: app.batch is not None and app.batch.phase == Phase.RUNNING, 30)
        await until(pilot, lambda: cells(app, 0)[4] == "collect", 30)
        await until(pilot, lambda: app.batch is not None and app.batch.phase == Phase.WAITING, 60)
        assert outcome_of(app, 0) == "PASS" and outcome_of(app, 1) == "ERROR"
        assert cells(app, 0)[3].startswith("IMU-") and cells(app, 0)[8]  # serial, residual
        # the detail of the board that passed: real points and fits on the plots
        await pilot.press("enter")
        await until(pilot, lambda: isinstance(app.screen, DetailScreen))
        await until(pilot, lambda: len(plotted(app)) == 2 and min(plotted(app)) > 20)
        await pilot.press("2")
        await until(pilot, lambda: "NVM left" in screen_text(app) and "verified" in screen_text(app))
        await pilot.press("escape")
        # retry the failed board only; board 0 keeps its result
        await pilot.press("down", "r")
        await until(pilot, lambda: app.batch is not None and app.batch.phase == Phase.RUNNING)
        assert "#2" in cells(app, 1)[4] or outcome_of(app, 1) == ""
        assert outcome_of(app, 0) == "PASS"
        # quit while it runs: confirm, the run is aborted cleanly and the records written
        await pilot.press("q")
        await until(pilot, lambda: isinstance(app.screen, ConfirmDialog))
        await pilot.press("y")
        await until(pilot, lambda: not app.is_running, 60)
    run = app.last_run
    assert run is not None and run.aborted and app.return_value == 4
    assert {b.board: b.outcome for b in run.boards}[0] == Outcome.PASS
    assert run.boards[1].outcome in (Outcome.ABORTED, Outcome.ERROR, Outcome.FAIL)
    for key in ("db", "json", "csv"):
        assert Path(run.paths[key]).exists(), key
    batch = app.batch
    assert isinstance(batch, Batch) and batch.fleet is None and batch.store is None


@sync
async def test_simulated_abort_all(tmp_path: Path) -> None:
    app = sim_app(tmp_path, 2)
    async with sim_running(app) as pilot:
        await pilot.press("s")
        await until(pilot, lambda: isinstance(app.screen, StartDialog))
        await pilot.press("enter")
        await until(pilot, lambda: cells(app, 0)[4] == "collect", 30)
        await pilot.press("ctrl+c")
        await until(pilot, lambda: isinstance(app.screen, ConfirmDialog))
        await pilot.press("y")
        await until(pilot, lambda: isinstance(app.screen, SummaryScreen), 60)
        assert outcome_of(app, 0) == outcome_of(app, 1) == "SKIP"
        await until(pilot, lambda: "The batch was aborted" in screen_text(app))
        assert app.exit_code() == 4
        await pilot.press("q")
        await until(pilot, lambda: not app.is_running)


# -- as a person would: a real terminal (tmux), keys, and what is on the screen -------------


class Tmux:
    """One tmux server of our own (-L), so a test never touches the user's sessions."""

    def __init__(self, name: str) -> None:
        self.socket = name

    def run(self, *args: str) -> str:
        out = subprocess.run(["tmux", "-L", self.socket, *args], capture_output=True, text=True,
                             timeout=10)
        return out.stdout

    def capture(self) -> str:
        return self.run("capture-pane", "-p", "-t", "tui")

    def wait_for(self, cond: Callable[[str], bool], timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while True:
            screen = self.capture()
            if cond(screen):
                return screen
            if time.monotonic() > deadline:
                raise AssertionError("not on the screen in time:\n" + screen)
            time.sleep(0.25)

    def kill(self) -> None:
        subprocess.run(["tmux", "-L", self.socket, "kill-server"], capture_output=True, timeout=10)


def test_tmux_operator_sees_pass_rows(tmp_path: Path) -> None:
    assert shutil.which("tmux"), "tmux is needed (.ci/run installs it when missing)"
    station = shutil.which("station")
    exe = station if station else f"{sys.executable} -m station"
    # x700: the boards' 921,600-baud ptys carry the simulated runs' 5 Hz
    cmd = (f"cd {tmp_path} && XDG_CONFIG_HOME={tmp_path / 'xdg'} {exe} tui --simulate 4"
           f" --operator op1 --lot L1 --speed 700 --no-plots --output-dir {tmp_path / 'out'};"
           " echo EXIT=$?; sleep 60")
    tmux = Tmux(f"imucal-tui-test-{os.getpid()}")
    try:
        tmux.run("new-session", "-d", "-s", "tui", "-x", "80", "-y", "24", cmd)
        tmux.wait_for(lambda s: "press s to start" in s, 20)
        tmux.run("send-keys", "-t", "tui", "s")
        tmux.wait_for(lambda s: "Start a batch" in s and "op1" in s and "L1" in s, 10)
        tmux.run("send-keys", "-t", "tui", "Enter")
        tmux.wait_for(lambda s: "collect" in s or "PASS" in s, 30)
        screen = tmux.wait_for(lambda s: s.count(" PASS") >= 4 and "database" in s, 60)
        assert "pass 4" in screen and "database" in screen
        for serial in ("IMU-S0001", "IMU-S0002", "IMU-S0003", "IMU-S0004"):
            assert serial in screen
        tmux.run("send-keys", "-t", "tui", "q")
        tmux.wait_for(lambda s: "EXIT=0" in s, 20)
    finally:
        tmux.kill()
    assert (tmp_path / "xdg" / "imucal-station" / "tui.json").exists()
