"""One batch of boards, from the simulated fleet to the files on disk: what every front end runs.

Why one object for the CLI, the Python API and the TUI: a batch is more than the
engine (the simulated fleet and the secret it is given, a resumed run's targets
and seed, the record store, the outputs), and three copies of that drifted
apart before (the TUI skipped a rate override and never resumed). `start()` and
`finish()` block; everything between them is quick reads of plain data, so the
TUI runs the two halves in thread workers and the CLI calls `run()`.

Everything that touches the outside world is a constructor argument, so tests
can run the real `Batch` around a fake engine, fleet and clock. The batch holds its parts
and calls them at the points of its life: the simulated fleet (station/batch_fleet.py), the
chamber in the loop (station/batch_chamber.py) and the factory's records
(station/batch_central.py); what it keeps itself is the order of the start and the finish
and the quick reads the front ends make.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from station.batch_central import CentralRecords
from station.batch_chamber import BatchChamber
from station.batch_fleet import BatchSimulation, FleetFactory, SecretLoader
from station.batch_loop import run_to_end
from station.batch_parts import BatchEngine, BatchFleet, BatchStore, SimSpec
from station.batch_sim import STARTUP_LIMIT_S, STARTUP_SPEED, link_plan, startup_speed
from station.batch_view import BatchOptions, BatchState, BatchView, Counts, Phase
from station.chamber.drive import ChamberDrive, DriveView
from station.config import Config
from station.errors import InputError, StationError
from station.factory.sync import SyncWorker
from station.model import BoardProgress, Outcome, RunInfo, RunResult, Target
from station.outputs import OutputPaths, output_paths, write_outputs
from station.run.budget import Plan
from station.run.engine import BoardView, Engine
from station.run.resume import ResumeEntry, recorded_config, resume_entries
from station.run.stop import OPERATOR_ABORT
from station.secret import load_secret
from station.simulate import start_fleet
from station.store import RecordStore

__all__ = [
    "STARTUP_LIMIT_S",
    "STARTUP_SPEED",
    "Batch",
    "BatchOptions",
    "BatchState",
    "BatchView",
    "BoardDetail",
    "Counts",
    "Phase",
]

EngineFactory = Callable[..., BatchEngine]
"""Called like `Engine(config, targets, operator=..., lot=..., ...)`."""
StoreFactory = Callable[[Path], BatchStore]
Writer = Callable[[RunResult, Callable[[int], Any], OutputPaths, Config], RunResult]
BoardDetail = BoardView
"""What the detail screen shows of one board."""


def _new_run_id() -> str:
    return datetime.now(UTC).strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]


def _sim_spec(o: BatchOptions, number: int) -> SimSpec | None:
    """What the options ask of a simulated fleet (None: no simulation); batch N of a session
    gets its own seed, so its boards are new boards."""
    if not o.simulated:
        return None
    return SimSpec(serial=o.simulate, can=o.simulate_can, seed=o.seed + number - 1,
                   faults=o.faults, replay=o.replay, firmware=o.firmware,
                   qemu=o.simulate_qemu, qemu_machine=o.qemu_machine)


def _resumed(store: BatchStore, options: BatchOptions, config: Config, targets: list[Target],
             sim: SimSpec | None) -> tuple[Config, list[Target], SimSpec | None,
                                           dict[str, ResumeEntry], RunInfo]:
    """--resume: the interrupted run's entries and record; its configuration unless a file
    is given, and its boards (targets or simulation) unless new ones are."""
    entries, info = resume_entries(store, None if options.resume is True else str(options.resume))
    if options.config_file is None:
        config = recorded_config(info, config)
    recorded = info.batch or {}
    if not targets and not options.simulated:
        targets = [Target.from_record(t) for t in recorded.get("targets", [])]
        recorded_sim = recorded.get("simulate")
        sim = SimSpec.from_record(recorded_sim) if recorded_sim else None
    if not targets and not sim:
        raise InputError(f"--resume: run {info.run_id} recorded no targets; give them again")
    return config, targets, sim, entries, info


def _remember_paths(store: BatchStore | None, run: RunResult) -> None:
    """The run's output files in its record."""
    if store is None:
        return
    try:
        store.set_paths(run.info.run_id, run.paths)
    except StationError:
        pass  # spooled by the store; the run's files are written either way


class Batch:
    """One batch of boards: `start()` and `finish()` block, everything else is quick."""

    def __init__(
        self,
        options: BatchOptions,
        operator: str = "",
        lot: str = "",
        *,
        number: int = 1,
        engine_factory: EngineFactory = Engine,
        fleet_factory: FleetFactory = start_fleet,
        store_factory: StoreFactory = RecordStore,
        writer: Writer = write_outputs,
        secret_loader: SecretLoader = load_secret,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.options = options
        self.operator = operator
        self.lot = lot
        self.number = number
        self._engine_factory = engine_factory
        self._store_factory = store_factory
        self._writer = writer
        self._secret_loader = secret_loader
        self._clock = clock
        self.config = options.config
        self.engine: BatchEngine | None = None
        self.store: BatchStore | None = None
        self.paths: OutputPaths | None = None
        self.run: RunResult | None = None
        self.error = ""
        self.plan: Plan | None = None
        self.notes: list[str] = []
        """What the operator should know about the batch: its link plan, a lowered speed."""
        self.end_notes: list[str] = []
        """What the run learnt by its end (the simulator's lag), for the front end to show."""
        self._simulated = options.simulated
        self.phase = Phase.NEW
        self._t0: float | None = None
        self._t1: float | None = None
        self._lock = threading.Lock()
        self._sim = BatchSimulation(fleet_factory, secret_loader)
        self._chamber = BatchChamber(options.chamber, self.record_event)
        self._central = CentralRecords()

    # -- the parts' state, as the front ends and tests read it ---------------------------
    @property
    def fleet(self) -> BatchFleet | None:
        """The simulated fleet while the batch runs (None: real boards only, or stopped)."""
        return self._sim.fleet

    @property
    def startup(self) -> dict[str, Any] | None:
        """How the simulated start-up went (station/batch_fleet.py), None: no slow start."""
        return self._sim.startup

    @property
    def sync(self) -> SyncWorker | None:
        """The factory sync worker while the batch runs (station/batch_central.py)."""
        return self._central.worker

    @property
    def chamber_drive(self) -> ChamberDrive | None:
        """The chamber plan in the loop (station/chamber/drive.py), when a chamber is driven."""
        return self._chamber.drive

    @chamber_drive.setter
    def chamber_drive(self, drive: ChamberDrive | None) -> None:
        self._chamber.drive = drive

    @property
    def chamber_last(self) -> DriveView | None:
        """The drive's last view once it stopped (its safe-state outcome)."""
        return self._chamber.last

    # -- blocking steps ----------------------------------------------------------------
    def start(self) -> None:
        """Store, resume, fleet, engine, go.

        Holds the batch's lock throughout, so a `finish()` that comes early (the
        operator quit during the start) waits for it instead of leaving a fleet
        process behind; a start after a finish refuses.
        """
        with self._lock:
            if self.phase != Phase.NEW:
                raise StationError(f"batch {self.number} is {self.phase.value}; it cannot start again")
            self.phase = Phase.STARTING
            try:
                self._start()
            except BaseException as exc:  # any failure (a signal too) releases what _start took
                self.error = str(exc) or type(exc).__name__
                self.phase = Phase.FAILED
                self._release()
                raise
            self._t0 = self._clock()
            self.phase = Phase.RUNNING

    def _start(self) -> None:
        o = self.options
        config = o.config
        db = output_paths(config, "x", o.db).db
        db.parent.mkdir(parents=True, exist_ok=True)
        store = self.store = self._store_factory(db)
        targets = list(o.targets)
        sim = _sim_spec(o, self.number)
        entries, info = None, None
        if o.resume and self.number == 1:
            config, targets, sim, entries, info = _resumed(store, o, config, targets, sim)
            self.operator, self.lot = info.operator, info.lot
        run_id = info.run_id if info is not None else _new_run_id()
        self._simulated = sim is not None
        real_targets = list(targets)
        secret: bytes | None = None
        sweep_end = None
        if sim is not None:
            config, sim, secret, fleet = self._sim.launch(config, real_targets, sim, run_id,
                                                          o.simulate_chamber, self.notes, ui=o.ui)
            targets += fleet.targets
            sweep_end = fleet.sweep_end_s
        self.plan = link_plan(config, targets, len(real_targets),
                              (sim.speed or 1.0) if sim else 1.0, self.fleet)
        self.notes += self.plan.describe()
        self.config = config
        self._central.start(db, config)  # the configuration in force: a resume's recorded one too
        given = secret

        def product_secret() -> bytes:
            # simulated boards were given this one; real boards need the configured one,
            # and a missing or unreadable secret fails each board's pre-flight, not the batch
            return given if given is not None else self._secret_loader()

        batch_record: dict[str, Any] = {"targets": [t.to_record() for t in real_targets],
                        "simulate": sim.to_record() if sim is not None else None,
                        "plan": self.plan.to_record()}
        chamber = self._chamber.open(config, sim, info, self.fleet)
        if chamber is not None:
            batch_record["chamber"] = chamber.url
        engine = self._engine_factory(
            config, targets, operator=self.operator, lot=self.lot, force=o.force,
            secret=product_secret, sweep_end_s=sweep_end, run_id=run_id, resume=entries,
            resume_info=info, batch=batch_record, stream_rates=self.plan.rates(),
            lag_s=self._sim.lag_s,
        )
        self.paths = output_paths(config, engine.info.run_id, o.db)
        engine.store = self.store
        self.engine = engine
        if chamber is not None:
            self.notes.append(self._chamber.attach(engine, config, sim))
        engine.start()
        self._chamber.start()
        self._sim.watch_startup(engine, float(config.simulate.speed))

    def finish(self, abort: bool = False, timeout_s: float = 60.0) -> RunResult | None:
        """Stop (aborting if asked), close, write the outputs.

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
                self._chamber.stop()
                engine.close()
                self.end_notes += self._sim.record(engine)
                run = engine.result()
                assert self.paths is not None
                self.run = self._writer(run, engine.points_of, self.paths, self.config)
                self.run = self._central.certify(self.run, self.config,
                                                 simulated=self._simulated, store=self.store)
                _remember_paths(self.store, self.run)
                return self.run
            finally:
                self._t1 = self._clock()
                self._central.finish(self.config.records.finish_timeout_s)
                self._release()
                self.phase = Phase.FINISHED

    def run_to_end(self, progress: Callable[[list[BoardProgress]], None] | None = None,
                   interval: float = 0.5,
                   engine_ready: Callable[[BatchEngine], None] | None = None,
                   say: Callable[[str], None] | None = None) -> RunResult:
        """Start, wait for every board, finish; the stop signals abort safely
        (station/batch_loop.py)."""
        return run_to_end(self, progress, interval, engine_ready, say)

    _startup_speed = staticmethod(startup_speed)  # what a slow start the fleet gets (batch_sim.py)

    def finishing(self) -> None:
        """Say FINISHING from the moment it is decided, not from when the worker thread runs."""
        if self.phase in (Phase.RUNNING, Phase.WAITING):
            self.phase = Phase.FINISHING

    def _release(self) -> None:
        """Every way out of a start or a finish: chamber safe, sync dropped, store and fleet
        closed (each once)."""
        self._chamber.stop()
        self._central.drop()
        if self.store is not None:
            try:
                self.store.close()
            finally:
                self.store = None
        self._sim.stop()

    # -- quick reads and requests ------------------------------------------------------
    @property
    def run_id(self) -> str:
        return str(self.engine.info.run_id) if self.engine is not None else ""

    @property
    def aborting(self) -> bool:
        return self.engine is not None and self.engine.abort_event.is_set()

    def record_event(self, level: str, message: str) -> None:
        """A run-level event in the record (a stop signal and what the station waits for)."""
        engine = self.engine
        if engine is not None and getattr(engine, "recorder", None) is not None:
            engine.recorder.event(None, level, message)

    def state(self) -> BatchState:
        return BatchState(self.phase, self.error, self.engine is not None, self.aborting,
                          tuple(self.notes), tuple(self.end_notes), self.run)

    def elapsed_s(self) -> float:
        if self._t0 is None:
            return 0.0
        end = self._t1 if self._t1 is not None else self._clock()
        return max(0.0, end - self._t0)

    def snapshot(self) -> list[BoardProgress]:
        return list(self.engine.snapshot()) if self.engine is not None else []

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
            plan=self.plan.summary() if self.plan is not None else "",
            chamber=self._chamber.view(),
        )

    def chamber_c(self, boards: Sequence[BoardProgress]) -> float | None:
        """The chamber's own reading if there is one, else the boards' mean."""
        return self._chamber.reading(self.engine, boards)

    def detail(self, index: int) -> BoardDetail | None:
        return self.engine.board_view(index) if self.engine is not None else None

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

    def abort(self, reason: str = OPERATOR_ABORT) -> None:
        """Abort every board; `reason` is what their records say (the operator, a signal)."""
        if self.engine is not None:
            self.engine.abort(reason)
