"""One batch for the CLI, the API and the TUI: what it hands the engine, in every case.

The fleet, the engine, the store and the secret are all constructor arguments of
`Batch`, so these tests watch exactly what a batch asks of them, with no board at all.
"""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path
from typing import Any

import pytest

from firmware_protocol.demo import DEMO_SECRET
from firmware_protocol.fleet_contract import BoardLine
from station.batch import STARTUP_SPEED, Batch, BatchOptions, Phase
from station.batch_fleet import merged_args as _merged_args
from station.batch_parts import SimSpec
from station.config import Config, dump_toml
from station.errors import InputError, SecurityError
from station.model import BoardProgress, RunInfo, RunResult, Step, Target, Transport
from station.store import RecordStore


class FakeFleet:
    def __init__(self, config: Config, serial: int, can: int, **kw: Any) -> None:
        self.config, self.serial, self.can, self.kw = config, serial, can, kw
        self.targets = [Target(Transport.SERIAL, url=f"/tmp/sim/serial{i}") for i in range(serial)]
        self.boards = [BoardLine(index=i, name=f"serial{i}", transport="serial", url=t.url, uid="",
                                 serial="", baud=921_600) for i, t in enumerate(self.targets)]
        self.sweep_end_s = 123.0
        self.stopped = False
        self.speeds: list[float] = []

    def set_speed(self, speed: float) -> bool:
        self.speeds.append(speed)
        return True

    def stop(self) -> None:
        self.stopped = True


class FakeEngine:
    def __init__(self, config: Config, targets: list[Target], **kw: Any) -> None:
        self.config, self.targets, self.kw = config, targets, kw
        info = kw.get("resume_info")
        self.info = info or RunInfo(run_id=kw["run_id"], station_id="S", operator=kw["operator"],
                                    lot=kw["lot"], software_version="0", git_describe="t",
                                    config_hash="c", limits_hash="l", started="2026-01-01",
                                    batch=kw["batch"], config_toml=dump_toml(config))
        self.store: Any = None
        self.started = False

    def start(self) -> None:
        self.started = True

    def wait(self, timeout: float | None = None) -> bool:
        return True

    def close(self) -> None:
        pass

    def result(self) -> RunResult:
        return RunResult(info=self.info, boards=())

    def points_of(self, index: int) -> list[Any]:
        return []

    def snapshot(self) -> list[Any]:
        return []


def _batch(tmp_path: Path, options: BatchOptions, **kw: Any) -> tuple[Batch, list[FakeFleet]]:
    fleets: list[FakeFleet] = []

    def fleet(*a: Any, **k: Any) -> FakeFleet:
        fleets.append(FakeFleet(*a, **k))
        return fleets[-1]

    b = Batch(options, "op", "L1", engine_factory=FakeEngine, fleet_factory=fleet,
              writer=lambda run, points_of, paths, config: run, **kw)
    return b, fleets


def _config(tmp_path: Path) -> Config:
    cfg = Config()
    return dataclasses.replace(cfg, station=dataclasses.replace(cfg.station, output_dir=str(tmp_path)))


def test_a_simulated_batch_asks_the_simulated_stream_rate(tmp_path: Path) -> None:
    """The TUI's copy of calibrate() once skipped this: boards streamed at the real-board rate."""
    cfg = _config(tmp_path)
    cfg = dataclasses.replace(cfg, stream=dataclasses.replace(cfg.stream, rate_hz=50),
                              simulate=dataclasses.replace(cfg.simulate, rate_hz=3))
    b, fleets = _batch(tmp_path, BatchOptions(cfg, simulate=2, seed=7))
    b.start()
    assert b.engine.config.stream.rate_hz == 3
    assert fleets[0].config.stream.rate_hz == 3 and fleets[0].serial == 2
    assert fleets[0].kw["seed"] == 7 and fleets[0].kw["secret"] == DEMO_SECRET
    assert Path(fleets[0].kw["rundir"]) == tmp_path / f"fleet-{b.run_id}"
    assert b.engine.kw["sweep_end_s"] == 123.0 and b.engine.kw["secret"]() == DEMO_SECRET
    assert b.engine.kw["batch"]["simulate"]["serial"] == 2
    b.finish()
    assert fleets[0].stopped and b.phase == Phase.FINISHED


def test_real_targets_get_the_configured_secret_and_never_the_demo_one(tmp_path: Path) -> None:
    def no_secret(fallback: bytes | None = None) -> bytes:
        if fallback is not None:
            return fallback
        raise SecurityError("no product secret")

    t = Target(Transport.SERIAL, url="/dev/ttyUSB0")
    b, _ = _batch(tmp_path, BatchOptions(_config(tmp_path), targets=(t,)), secret_loader=no_secret)
    b.start()
    # the batch starts; each board's pre-flight meets the missing secret, within seconds
    with pytest.raises(SecurityError):
        b.engine.kw["secret"]()
    assert b.engine.kw["batch"]["targets"] == [t.to_record()]
    b.finish()


def test_the_next_tui_batch_is_new_boards_not_the_same_uids_again(tmp_path: Path) -> None:
    b, fleets = _batch(tmp_path, BatchOptions(_config(tmp_path), simulate=1, seed=5))
    b.number = 3
    b.start()
    assert fleets[0].kw["seed"] == 7
    b.finish()


def _interrupted_run(tmp_path: Path, batch: dict[str, Any], config: Config) -> str:
    with RecordStore(tmp_path / "station.db") as store:
        info = RunInfo(run_id="R-1", station_id="S", operator="op9", lot="L9", software_version="0",
                       git_describe="t", config_hash="c", limits_hash="l", started="2026-01-01",
                       batch=batch, config_toml=dump_toml(config))
        store.start_run(info)
    return "R-1"


def test_resume_alone_restarts_the_recorded_simulated_fleet_with_its_seed(tmp_path: Path) -> None:
    recorded = dataclasses.replace(_config(tmp_path), simulate=dataclasses.replace(
        Config().simulate, speed=33.0, rate_hz=2))
    sim = {"serial": 2, "can": 1, "seed": 41, "faults": "0:corrupt=0.001", "replay": "",
           "rundir": str(tmp_path / "fleet-R-1")}
    _interrupted_run(tmp_path, {"targets": [], "simulate": sim}, recorded)
    b, fleets = _batch(tmp_path, BatchOptions(_config(tmp_path), resume=True))
    b.start()
    f = fleets[0]
    assert (f.serial, f.can, f.kw["seed"], f.kw["faults"]) == (2, 1, 41, "0:corrupt=0.001")
    assert f.kw["rundir"] == sim["rundir"]  # the same boards, with what their NVM held
    assert f.config.simulate.speed == 33.0  # the interrupted run's configuration
    assert b.engine.info.run_id == "R-1" and (b.operator, b.lot) == ("op9", "L9")
    assert b.engine.kw["resume"] == {} and b.engine.kw["resume_info"].run_id == "R-1"
    b.finish()


def test_resume_alone_reopens_the_recorded_real_targets(tmp_path: Path) -> None:
    targets = [Target(Transport.SERIAL, url="/dev/serial/by-id/usb-A"),
               Target(Transport.CAN, interface="pcan", channel="PCAN_USBBUS1", node_id=4)]
    _interrupted_run(tmp_path, {"targets": [t.to_record() for t in targets], "simulate": None},
                     _config(tmp_path))
    b, fleets = _batch(tmp_path, BatchOptions(_config(tmp_path), resume="R-1"))
    b.start()
    assert fleets == [] and b.engine.targets == targets
    b.finish()


def test_resume_of_a_run_that_recorded_no_targets_says_so(tmp_path: Path) -> None:
    _interrupted_run(tmp_path, {}, _config(tmp_path))
    b, _ = _batch(tmp_path, BatchOptions(_config(tmp_path), resume=True))
    with pytest.raises(InputError, match="recorded no targets; give them again"):
        b.start()
    assert b.phase == Phase.FAILED


def test_resume_with_nothing_to_resume_is_a_clear_error(tmp_path: Path) -> None:
    b, _ = _batch(tmp_path, BatchOptions(_config(tmp_path), resume=True))
    with pytest.raises(InputError, match="no interrupted run"):
        b.start()


class _StartingFleet(FakeFleet):
    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.sped_up = threading.Event()

    def set_speed(self, speed: float) -> bool:
        self.sped_up.set()
        return super().set_speed(speed)


class _StartingEngine(FakeEngine):
    """Boards in their pre-flight until the test lets them collect."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.up = threading.Event()
        self.done = threading.Event()

    def wait(self, timeout: float | None = None) -> bool:
        return self.done.wait(timeout)

    def snapshot(self) -> list[Any]:
        step = Step.COLLECT if self.up.is_set() else Step.PREFLIGHT
        return [BoardProgress(board=i, port="p", transport="serial", step=step) for i in range(2)]


def test_a_simulated_sweep_runs_at_full_speed_only_once_every_board_is_up(tmp_path: Path) -> None:
    """The fleet starts at STARTUP_SPEED (real time) and is told the run's speed when no board
    is left in identify / NVM as found / pre-flight: at x55 a slow start-up would cost a late
    board a quarter of the sweep (fresh-clone CI, 64 boards: a CAN board without low points)."""
    cfg = _config(tmp_path)
    cfg = dataclasses.replace(cfg, simulate=dataclasses.replace(cfg.simulate, speed=40.0))
    fleets: list[_StartingFleet] = []

    def fleet(*a: Any, **k: Any) -> _StartingFleet:
        fleets.append(_StartingFleet(*a, **k))
        return fleets[-1]

    b = Batch(BatchOptions(cfg, simulate=2), "op", "L1", engine_factory=_StartingEngine,
              fleet_factory=fleet, writer=lambda run, points_of, paths, config: run)
    b.start()
    f = fleets[0]
    assert f.kw["start_speed"] == STARTUP_SPEED
    assert not f.sped_up.wait(0.5)  # still in pre-flight: the chamber waits
    b.engine.up.set()
    assert f.sped_up.wait(10)
    speed = b.config.simulate.speed
    assert f.speeds == [speed] and speed > STARTUP_SPEED
    assert b.startup is not None and b.startup["still_starting"] == 0
    b.engine.done.set()
    b.finish()


def test_no_slow_start_where_the_station_does_not_own_one_clock(tmp_path: Path) -> None:
    cfg = _config(tmp_path)
    b, _ = _batch(tmp_path, BatchOptions(cfg, simulate=1))
    assert b._startup_speed(cfg, SimSpec(serial=1, can=0)) == STARTUP_SPEED
    assert b._startup_speed(cfg, SimSpec(chamber="modbus")) is None  # the drive waits for coverage
    assert b._startup_speed(cfg, SimSpec(qemu=2)) is None
    per_board = dataclasses.replace(cfg, simulate=dataclasses.replace(cfg.simulate, process_per_board=True))
    assert b._startup_speed(per_board, SimSpec()) is None
    slow = dataclasses.replace(cfg, simulate=dataclasses.replace(cfg.simulate, speed=1.0))
    assert b._startup_speed(slow, SimSpec()) is None


def test_fleet_arguments_from_the_chamber_and_the_firmware_add_up() -> None:
    """`--simulate-chamber` and `--firmware c` together once passed extra_args twice (TypeError)."""
    merged = _merged_args({"extra_args": ["--chamber-modbus", "127.0.0.1:0"]},
                          {"extra_args": ("--firmware", "c")}, {"start_speed": 1.0})
    assert merged == {"extra_args": ("--chamber-modbus", "127.0.0.1:0", "--firmware", "c"),
                      "start_speed": 1.0}
