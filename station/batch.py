"""One batch of the TUI, as blocking steps that the app runs in thread workers.

Why a separate object and not the app: the TUI holds no calibration logic. A
`Batch` does what `api.calibrate` does (start the fleet if simulated, create the
engine, open the record store, write the outputs), with the same api functions,
but split into `start()` and `finish()` so that the event loop never waits for a
subprocess, a database or a file system. Between the two, the app only reads
plain data (`view()`, `detail()`) and forwards the operator's requests.

Everything that touches the outside world is a constructor argument, so tests
can run the real `Batch` around a fake engine and a fixed clock.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from firmware_protocol.estimator import SensorFit
from firmware_protocol.services import Identity
from station import api
from station.config import Config
from station.errors import ConfigError, StationError
from station.model import NvmOutcome, Outcome, Point, RunResult, Step
from station.run.engine import BoardProgress, Engine, Target
from station.simulate import start_fleet
from station.store.sqlite import RecordStore

EngineFactory = Callable[..., Any]
"""Called like `engine.Engine(config, targets, operator=..., lot=..., ...)`."""
FleetFactory = Callable[..., Any]
"""Called like `simulate.start_fleet(config, serial, can, seed=..., faults=..., replay=...)`."""
StoreFactory = Callable[[Path], Any]
Writer = Callable[[Any, RunResult, api.OutputPaths, bool], RunResult]


@dataclass(frozen=True)
class BatchOptions:
    """What `station tui` was asked to run; the same for every batch of a session."""

    config: Config
    targets: tuple[Target, ...] = ()
    simulate: int = 0
    simulate_can: int = 0
    seed: int = 1
    faults: str = ""
    replay: str = ""
    force: bool = False
    db: str | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> BatchOptions:
        """The `calibrate` options, parsed by the same functions `calibrate` uses."""
        from station.cli.commands import config_from_args

        cfg = config_from_args(args)
        targets = api.targets_from(cfg.ports, cfg.buses)
        if not targets and not (args.simulate or args.simulate_can):
            raise ConfigError("no boards: give --port URL, --can IF:CH:NODES or --simulate N")
        return cls(
            config=cfg, targets=tuple(targets), simulate=args.simulate,
            simulate_can=args.simulate_can, seed=args.seed, faults=args.faults,
            replay=args.replay, force=args.force, db=args.db,
        )

    @property
    def simulated(self) -> bool:
        return bool(self.simulate or self.simulate_can)


class Phase(StrEnum):
    """Where a batch is; the app decides what the keys do from this."""

    NEW = "new"
    STARTING = "starting"
    RUNNING = "running"
    WAITING = "waiting"
    """Every board is done and at least one did not pass: retry or finish."""
    FINISHING = "finishing"
    FINISHED = "finished"
    FAILED = "failed"
    """The batch could not start (fleet, ports, database)."""


@dataclass(frozen=True)
class Counts:
    passed: int = 0
    failed: int = 0
    error: int = 0
    aborted: int = 0
    running: int = 0

    @classmethod
    def of(cls, boards: Sequence[BoardProgress]) -> Counts:
        def n(o: Outcome) -> int:
            return sum(1 for b in boards if b.outcome == o)

        return cls(n(Outcome.PASS), n(Outcome.FAIL), n(Outcome.ERROR), n(Outcome.ABORTED),
                   sum(1 for b in boards if b.outcome is None))


@dataclass(frozen=True)
class BatchView:
    """What the main screen shows, copied out in one go so a frame is consistent."""

    phase: Phase
    number: int
    run_id: str
    operator: str
    lot: str
    elapsed_s: float
    chamber_c: float | None
    boards: tuple[BoardProgress, ...]
    counts: Counts
    aborting: bool = False
    error: str = ""


@dataclass(frozen=True)
class BoardDetail:
    """What the detail screen shows of one board."""

    progress: BoardProgress
    identity: Identity | None
    as_found: dict[str, Any]
    nvm: NvmOutcome
    points: tuple[Point, ...]
    fits: dict[str, SensorFit] | None
    breakpoint_c: float


class Batch:
    """One batch of boards: `start()` and `finish()` block, everything else is quick."""

    def __init__(
        self,
        options: BatchOptions,
        operator: str,
        lot: str,
        *,
        number: int = 1,
        engine_factory: EngineFactory = Engine,
        fleet_factory: FleetFactory = start_fleet,
        store_factory: StoreFactory = RecordStore,
        writer: Writer = api.write_outputs,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.options = options
        self.operator = operator
        self.lot = lot
        self.number = number
        self._engine_factory = engine_factory
        self._fleet_factory = fleet_factory
        self._store_factory = store_factory
        self._writer = writer
        self._clock = clock
        self.engine: Any = None
        self.fleet: Any = None
        self.store: Any = None
        self.paths: api.OutputPaths | None = None
        self.run: RunResult | None = None
        self.error = ""
        self.phase = Phase.NEW
        self._t0: float | None = None
        self._t1: float | None = None
        self._lock = threading.Lock()

    # -- blocking steps (thread workers only) ------------------------------
    def start(self) -> None:
        """Fleet, engine, store, go: the first half of `api.calibrate`.

        Holds the batch's lock throughout, so a `finish()` that comes early (the
        operator quit during the start) waits for it instead of leaving a fleet
        process behind; a start after a finish refuses.
        """
        with self._lock:
            if self.phase != Phase.NEW:
                raise StationError(f"batch {self.number} is {self.phase.value}; it cannot start again")
            self.phase = Phase.STARTING
            self._start()

    def _start(self) -> None:
        o = self.options
        targets = list(o.targets)
        sweep_end = None
        secret = None
        try:
            if o.simulated:
                from station.secret import load_secret

                # a new batch is a new set of boards, not the same UIDs again
                self.fleet = self._fleet_factory(o.config, o.simulate, o.simulate_can,
                                                 seed=o.seed + self.number - 1, faults=o.faults,
                                                 replay=o.replay)
                targets += self.fleet.targets
                sweep_end = self.fleet.sweep_end_s
                demo = bytes.fromhex(api.DEMO_SECRET_HEX)
                secret = lambda: load_secret(fallback=demo)  # noqa: E731
            engine = self._engine_factory(o.config, targets, operator=self.operator, lot=self.lot,
                                          force=o.force, secret=secret, sweep_end_s=sweep_end)
            self.paths = api.output_paths(o.config, engine.info.run_id, o.db)
            self.paths.db.parent.mkdir(parents=True, exist_ok=True)
            self.store = self._store_factory(self.paths.db)
            engine.store = self.store
            self.engine = engine
            engine.start()
            self._t0 = self._clock()
            self.phase = Phase.RUNNING
        except BaseException as exc:
            self.error = str(exc) or type(exc).__name__
            self.phase = Phase.FAILED
            self._release()
            raise

    def finish(self, abort: bool = False, timeout_s: float = 60.0) -> RunResult | None:
        """Stop (aborting if asked), close, write the outputs: the second half of `api.calibrate`.

        Safe to call twice, before a start and after a failed one; the second call
        returns the first call's result.
        """
        with self._lock:
            if self.phase in (Phase.FINISHED, Phase.FAILED):
                return self.run
            self.phase = Phase.FINISHING
            engine = self.engine
            try:
                if engine is None:
                    return None
                if abort:
                    engine.abort()
                if not engine.wait(timeout_s):
                    # a board did not stop in time: abort it rather than hang the operator
                    engine.abort()
                    engine.wait(timeout_s)
                engine.close()
                run = engine.result()
                assert self.paths is not None
                self.run = self._writer(engine, run, self.paths, self.options.config.station.plots)
                return self.run
            finally:
                self._t1 = self._clock()
                self._release()
                self.phase = Phase.FINISHED

    def finishing(self) -> None:
        """Say FINISHING from the moment it is decided, not from when the worker thread runs."""
        if self.phase in (Phase.RUNNING, Phase.WAITING):
            self.phase = Phase.FINISHING

    def _release(self) -> None:
        if self.store is not None:
            try:
                self.store.close()
            finally:
                self.store = None
        if self.fleet is not None:
            try:
                self.fleet.stop()
            finally:
                self.fleet = None

    # -- quick reads and requests (event loop) --------------------------
    @property
    def run_id(self) -> str:
        return str(self.engine.info.run_id) if self.engine is not None else ""

    @property
    def aborting(self) -> bool:
        return self.engine is not None and self.engine.abort_event.is_set()

    def elapsed_s(self) -> float:
        if self._t0 is None:
            return 0.0
        end = self._t1 if self._t1 is not None else self._clock()
        return max(0.0, end - self._t0)

    def snapshot(self) -> list[BoardProgress]:
        if self.engine is None:
            return []
        return list(self.engine.snapshot())

    def all_done(self) -> bool:
        return self.engine is not None and bool(self.engine.wait(0))

    def settle(self) -> Phase:
        """RUNNING <-> WAITING as boards finish or are retried; called by the app's timer."""
        if self.phase in (Phase.RUNNING, Phase.WAITING):
            self.phase = Phase.WAITING if self.all_done() else Phase.RUNNING
        return self.phase

    def should_finish(self) -> bool:
        """Finish on our own only when nothing is left to retry: all passed, or aborted."""
        if self.phase not in (Phase.RUNNING, Phase.WAITING) or not self.all_done():
            return False
        boards = self.snapshot()
        return self.aborting or all(b.outcome == Outcome.PASS for b in boards)

    def view(self) -> BatchView:
        boards = tuple(self.snapshot())
        return BatchView(
            phase=self.phase, number=self.number, run_id=self.run_id, operator=self.operator,
            lot=self.lot, elapsed_s=self.elapsed_s(), chamber_c=self.chamber_c(boards),
            boards=boards, counts=Counts.of(boards), aborting=self.aborting, error=self.error,
        )

    def chamber_c(self, boards: Sequence[BoardProgress]) -> float | None:
        """The chamber's own reading if the engine has one, else the boards' mean."""
        value = getattr(self.engine, "chamber_temperature", None)
        if isinstance(value, int | float):
            return float(value)
        temps = [b.temperature for b in boards if b.temperature is not None and b.step != Step.DONE]
        if not temps:
            temps = [b.temperature for b in boards if b.temperature is not None]
        return sum(temps) / len(temps) if temps else None

    def detail(self, index: int) -> BoardDetail | None:
        e = self.engine
        if e is None or not 0 <= index < len(e.runners):
            return None
        runner = e.runners[index]
        progress = next((b for b in e.snapshot() if b.board == index), runner.progress)
        return BoardDetail(
            progress=progress, identity=runner.identity, as_found=dict(runner.as_found),
            nvm=runner.nvm_out, points=tuple(e.points_of(index)), fits=e.fits_of(index),
            breakpoint_c=float(e.config.estimator.breakpoint_c),
        )

    def retry(self, index: int) -> bool:
        if self.engine is None or self.phase not in (Phase.RUNNING, Phase.WAITING):
            return False
        ok = bool(self.engine.retry_board(index))
        if ok:
            self.phase = Phase.RUNNING
        return ok

    def abort_board(self, index: int) -> None:
        if self.engine is not None and self.phase == Phase.RUNNING:
            self.engine.abort_board(index)

    def abort(self) -> None:
        if self.engine is not None:
            self.engine.abort()


# -- the operator's remembered answers ----------------------------------------


@dataclass(frozen=True)
class Prefs:
    """The start dialog's last answers, so the next batch only needs Enter."""

    operator: str = ""
    lot: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def default_path() -> Path:
        base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
        return Path(base) / "imucal-station" / "tui.json"

    @classmethod
    def load(cls, path: Path) -> Prefs:
        """A missing or broken file is no reason to refuse to start: use empty answers."""
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return cls()
        if not isinstance(data, dict):
            return cls()
        extra = {k: v for k, v in data.items() if k not in ("operator", "lot")}
        return cls(str(data.get("operator", "")), str(data.get("lot", "")), extra)

    def save(self, path: Path) -> None:
        """Atomic, so a crash mid-write leaves the previous answers."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps({**self.extra, "operator": self.operator, "lot": self.lot},
                                  indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, path)
