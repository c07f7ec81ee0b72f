"""One batch of boards, from the simulated fleet to the files on disk: what every front end runs.

Why one object for the CLI, the Python API and the TUI: a batch is more than the
engine (the simulated fleet and the secret it is given, a resumed run's targets
and seed, the record store, the outputs), and three copies of that drifted
apart before (the TUI skipped a rate override and never resumed). `start()` and
`finish()` block; everything between them is quick reads of plain data, so the
TUI runs the two halves in thread workers and the CLI calls `run()`.

Everything that touches the outside world is a constructor argument, so tests
can run the real `Batch` around a fake engine, fleet and clock.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from firmware_protocol.demo import DEMO_SECRET
from firmware_protocol.fleet_contract import StatusLine
from station.batch_parts import BatchEngine, BatchFleet, BatchStore, SimSpec
from station.batch_sim import (
    STARTUP_LIMIT_S,
    STARTUP_SPEED,
    simulation_speed,
    simulator_record,
    startup_speed,
)
from station.batch_view import BatchOptions, BatchState, BatchView, Counts, Phase
from station.chamber.base import Chamber
from station.chamber.drive import ChamberDrive, DriveView
from station.chamber.session import attach_chamber, open_run_chamber
from station.config import Config
from station.errors import InputError, StationError
from station.factory.certificate import issue_certificates
from station.factory.sync import SyncWorker
from station.model import BoardProgress, Outcome, RunInfo, RunResult, Step, Target
from station.outputs import OutputPaths, output_paths, write_outputs
from station.run.budget import Plan, links_of, plan
from station.run.engine import BoardView, Engine
from station.run.resume import recorded_config, resume_entries
from station.run.steps import STARTUP
from station.run.stop import OPERATOR_ABORT, SafeStop, signal_reason, stop_message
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
FleetFactory = Callable[..., BatchFleet]
"""Called like `start_fleet(config, serial, can, seed=..., faults=..., replay=..., secret=..., rundir=...)`."""
StoreFactory = Callable[[Path], BatchStore]
Writer = Callable[[RunResult, Callable[[int], Any], OutputPaths, Config], RunResult]
SecretLoader = Callable[..., bytes]
"""Called like `load_secret(fallback=...)`."""
BoardDetail = BoardView
"""What the detail screen shows of one board."""


def _merged_args(*parts: dict[str, Any]) -> dict[str, Any]:
    """Fleet factory keyword arguments from several sources; their extra_args add up."""
    out: dict[str, Any] = {}
    for part in parts:
        for key, value in part.items():
            out[key] = (*out.get(key, ()), *value) if key == "extra_args" else value
    return out


def _new_run_id() -> str:
    return datetime.now(UTC).strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]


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
        self._fleet_factory = fleet_factory
        self._store_factory = store_factory
        self._writer = writer
        self._secret_loader = secret_loader
        self._clock = clock
        self.config = options.config
        self.engine: BatchEngine | None = None
        self.fleet: BatchFleet | None = None
        self.store: BatchStore | None = None
        self.paths: OutputPaths | None = None
        self.run: RunResult | None = None
        self.error = ""
        self.sync: SyncWorker | None = None
        self.plan: Plan | None = None
        self.notes: list[str] = []
        self.end_notes: list[str] = []
        """What the run learnt by its end (the simulator's lag), for the front end to show."""
        """What the operator should know about the batch: its link plan, a lowered speed."""
        self._simulated = options.simulated
        self.phase = Phase.NEW
        self._t0: float | None = None
        self._t1: float | None = None
        self._lock = threading.Lock()
        self.chamber_drive: ChamberDrive | None = None
        """The chamber plan in the loop (station/chamber/drive.py), when a chamber is driven."""
        self._chamber_opened: Chamber | None = None
        self.chamber_last: DriveView | None = None
        """The drive's last view once it stopped (its safe-state outcome)."""
        self.startup: dict[str, Any] | None = None
        """How the simulated start-up went: real seconds at STARTUP_SPEED, boards still
        starting when the sweep went to full speed (None: no slow start)."""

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
            except BaseException as exc:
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
        self.store = self._store_factory(db)
        targets = list(o.targets)
        sim: SimSpec | None = None
        if o.simulated:
            sim = SimSpec(serial=o.simulate, can=o.simulate_can, seed=o.seed + self.number - 1,
                          faults=o.faults, replay=o.replay, firmware=o.firmware,
                          qemu=o.simulate_qemu, qemu_machine=o.qemu_machine)
        entries, info = None, None
        if o.resume and self.number == 1:
            entries, info = resume_entries(self.store, None if o.resume is True else str(o.resume))
            self.operator, self.lot = info.operator, info.lot
            if o.config_file is None:
                config = recorded_config(info, config)
            recorded = info.batch or {}
            if not targets and not o.simulated:
                targets = [Target.from_record(t) for t in recorded.get("targets", [])]
                recorded_sim = recorded.get("simulate")
                sim = SimSpec.from_record(recorded_sim) if recorded_sim else None
            if not targets and not sim:
                raise InputError(f"--resume: run {info.run_id} recorded no targets; give them again")
        run_id = info.run_id if info is not None else _new_run_id()
        self._simulated = sim is not None
        real_targets = list(targets)
        secret: bytes | None = None
        sweep_end = None
        fleet_args: dict[str, Any] = {}
        if sim is not None:
            # the stream rate a simulated board can carry (its clock runs `speed` times fast)
            config = dataclasses.replace(
                config, stream=dataclasses.replace(config.stream, rate_hz=config.simulate.rate_hz)
            )
            secret = self._secret_loader(fallback=DEMO_SECRET)
            rundir = sim.rundir or str(Path(config.station.output_dir) / f"fleet-{run_id}")
            config, sim, note = simulation_speed(config, real_targets, sim, ui=o.ui)
            if note is not None:
                self.notes.append(note)
            sim = dataclasses.replace(
                sim, rundir=rundir, chamber=sim.chamber or self.options.simulate_chamber)
            fleet_args = _merged_args(*({"extra_args": a} for a in (sim.chamber_args(),
                                                                     sim.firmware_args()) if a))
            start_speed = self._startup_speed(config, sim)
            if start_speed is not None:
                fleet_args["start_speed"] = start_speed
            fleet = self.fleet = self._fleet_factory(
                config, sim.serial, sim.can, seed=sim.seed, faults=sim.faults, replay=sim.replay,
                secret=secret, rundir=rundir, can_buses=sim.can_buses, **fleet_args,
            )
            targets += fleet.targets
            sweep_end = fleet.sweep_end_s
        self.plan = self._plan(config, targets, len(real_targets), (sim.speed or 1.0) if sim else 1.0)
        self.config = config
        self._start_sync(db, config)  # the configuration in force: a resume's recorded one too
        given = secret

        def product_secret() -> bytes:
            # simulated boards were given this one; real boards need the configured one,
            # and a missing or unreadable secret fails each board's pre-flight, not the batch
            return given if given is not None else self._secret_loader()

        batch_record: dict[str, Any] = {"targets": [t.to_record() for t in real_targets],
                        "simulate": sim.to_record() if sim is not None else None,
                        "plan": self.plan.to_record()}
        chamber = self._chamber_opened = self._open_chamber(config, sim, info)
        if chamber is not None:
            batch_record["chamber"] = chamber.url
        engine = self._engine_factory(
            config, targets, operator=self.operator, lot=self.lot, force=o.force,
            secret=product_secret, sweep_end_s=sweep_end, run_id=run_id, resume=entries,
            resume_info=info, batch=batch_record, stream_rates=self.plan.rates(),
            lag_s=self._simulator_lag_s,
        )
        self.paths = output_paths(config, engine.info.run_id, o.db)
        engine.store = self.store
        self.engine = engine
        if chamber is not None:
            self._attach_chamber(engine, chamber, config, sim)
        engine.start()
        if self.chamber_drive is not None:
            self.chamber_drive.start()
        if "start_speed" in fleet_args:
            threading.Thread(target=self._full_speed_when_up,
                             args=(engine, float(config.simulate.speed)),
                             name="sim-startup", daemon=True).start()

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
                self._stop_chamber()
                engine.close()
                self._record_simulator(engine)
                run = engine.result()
                assert self.paths is not None
                self.run = self._writer(run, engine.points_of, self.paths, self.config)
                self.run = self._issue_certificates(self.run)
                self._remember_paths(self.run)
                return self.run
            finally:
                self._t1 = self._clock()
                self._finish_sync()
                self._release()
                self.phase = Phase.FINISHED

    def run_to_end(self, progress: Callable[[list[BoardProgress]], None] | None = None,
                   interval: float = 0.5,
                   engine_ready: Callable[[BatchEngine], None] | None = None,
                   say: Callable[[str], None] | None = None) -> RunResult:
        """Start, wait for every board (calling `progress` periodically), finish.

        SIGINT, SIGTERM and SIGHUP abort (station/run/stop.py): every board stops
        at its next step boundary, a board inside the NVM transaction finishes
        proving its write first (bounded by timeouts), and the run is recorded as
        aborted. `say` gets what the station tells the operator about it; a
        second signal is answered, not obeyed.
        """

        def on_stop(sig: int, count: int) -> None:
            self.abort(signal_reason(sig))
            message = stop_message(sig, count, self.snapshot())
            self.record_event("warning", message)
            if say is not None:
                say(message)

        with SafeStop(on_stop) as stop:
            self.start()
            engine = self.engine
            assert engine is not None  # a start that returns has made it
            if stop.requested.is_set() and stop.last is not None:
                engine.abort(signal_reason(stop.last))  # it came while the batch was starting
            if engine_ready is not None:
                engine_ready(engine)
            cfg = self.config
            try:
                while not engine.wait(interval):
                    if progress is not None:
                        progress(engine.snapshot())
            finally:
                if progress is not None:
                    progress(engine.snapshot())
            run = self.finish(timeout_s=cfg.timeouts.commit_s * cfg.retries.transaction + 30.0)
        assert run is not None
        return run

    # -- the link budget (station/run/budget.py) ---------------------------------------------
    def _plan(self, config: Config, targets: list[Target], n_real: int, speed: float) -> Plan:
        """Every board's stream rate; a batch its links cannot carry is refused here, before
        any board is touched (BudgetError names the link and how many would carry it)."""
        serial_baud: dict[int, int] = {}
        can_bitrate: dict[tuple[str, str, int], int] = {}
        if self.fleet is not None:
            for k, (t, b) in enumerate(zip(self.fleet.targets, self.fleet.boards, strict=False)):
                if b.baud:
                    serial_baud[n_real + k] = int(b.baud)
                if b.bitrate:
                    can_bitrate[t.bus] = int(b.bitrate)
        links = links_of(targets, config, serial_baud=serial_baud, can_bitrate=can_bitrate,
                         simulated=frozenset(range(n_real, len(targets))))
        p = plan(config, links, speed)
        self.notes += p.describe()
        return p

    def _fleet_status(self) -> StatusLine | None:
        """The latest status line of a fleet in its own process (None: no such fleet)."""
        status: StatusLine | None = getattr(self.fleet, "status", None)  # a test's fleet: none
        return status

    def _record_simulator(self, engine: BatchEngine) -> None:
        """The fleet's lag goes into the run record and the notes (batch_sim.py)."""
        status = self._fleet_status()
        if status is None:
            return
        summary, notes = simulator_record(status, self.startup)
        engine.note_batch("simulator", summary)
        self.end_notes += notes

    def _startup_speed(self, config: Config, sim: SimSpec) -> float | None:
        return startup_speed(config, sim)

    def _full_speed_when_up(self, engine: BatchEngine, speed: float) -> None:
        """Once no board is still in its start-up (or STARTUP_LIMIT_S has passed, or the run
        ended), the fleet's clock goes to the run's speed."""
        t0 = time.monotonic()
        while True:
            starting = sum(1 for b in engine.snapshot()
                           if b.outcome is None and b.step in STARTUP)
            if not starting or time.monotonic() - t0 >= STARTUP_LIMIT_S:
                break
            if engine.wait(0.1):
                return
        took = time.monotonic() - t0
        fleet = self.fleet
        if fleet is not None and fleet.set_speed(speed):
            self.startup = {"real_s": round(took, 2), "speed": STARTUP_SPEED,
                            "still_starting": starting}

    def _simulator_lag_s(self) -> float:
        status = self._fleet_status()
        return status.lag_s if status is not None else 0.0

    def _remember_paths(self, run: RunResult) -> None:
        if self.store is None:
            return
        try:
            self.store.set_paths(run.info.run_id, run.paths)
        except StationError:
            pass  # spooled by the store; the run's files are written either way

    # -- the factory: background sync and certificates (docs/factory.md) ---------------
    def _start_sync(self, db: Path, config: Config) -> None:
        """With `[records] central`, a worker keeps the factory's database in step with ours.

        It has its own connections and timeouts and never raises into the batch: a
        factory that is away costs the run nothing, the records wait in the outbox.
        """
        r = config.records
        if not r.central or self.sync is not None:
            return
        self.sync = SyncWorker(db, r.central, interval_s=r.sync_interval_s, retry_max_s=r.retry_max_s,
                               connect_timeout_s=r.connect_timeout_s)
        self.sync.start()

    def _finish_sync(self) -> None:
        """One last attempt, bounded by `records.finish_timeout_s`; what it cannot send waits."""
        worker, self.sync = self.sync, None
        if worker is not None:
            worker.stop(self.config.records.finish_timeout_s)

    def _issue_certificates(self, run: RunResult) -> RunResult:
        """A signed certificate for every board written and verified, stored so that it syncs."""
        r = self.config.records
        if not r.certificates:
            return run
        directory = output_paths(self.config, run.info.run_id).certificates
        if not issue_certificates(run, directory, simulated=self._simulated, store=self.store):
            return run
        return dataclasses.replace(run, paths={**run.paths, "certificates": str(directory)})

    def finishing(self) -> None:
        """Say FINISHING from the moment it is decided, not from when the worker thread runs."""
        if self.phase in (Phase.RUNNING, Phase.WAITING):
            self.phase = Phase.FINISHING

    def _release(self) -> None:
        self._stop_chamber()
        if self.sync is not None:  # a start that failed: no last attempt to wait for
            self.sync.stop(0.0)
            self.sync = None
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

    # -- the chamber in the loop (station/chamber/, docs/chamber.md) -----------------------
    def _open_chamber(self, config: Config, sim: SimSpec | None,
                      info: RunInfo | None) -> Chamber | None:
        """The chamber to drive: the simulated fleet's, --chamber, `[chamber] url`, or the one
        the resumed run recorded; None for a run without one. Connecting it is part of the
        start: a chamber that does not answer fails the batch before any board is touched."""
        url = ""
        kind = sim.chamber if sim is not None else ""
        if kind and self.fleet is not None:
            urls: dict[str, str] = getattr(self.fleet, "chamber_urls", {}) or {}  # a test's: none
            url = urls.get(kind, "")
            if not url:
                raise StationError(f"the simulated fleet serves no {kind} chamber")
        url = url or self.options.chamber or config.chamber.url
        if not url and info is not None:
            url = str((info.batch or {}).get("chamber") or "")
        if not url:
            return None
        return open_run_chamber(url, config, on_event=self._chamber_event)

    def _attach_chamber(self, engine: BatchEngine, chamber: Chamber, config: Config,
                        sim: SimSpec | None) -> None:
        scale = float(sim.speed or 1.0) if sim is not None and sim.chamber else 1.0
        self.chamber_drive = attach_chamber(engine, chamber, config, time_scale=scale,
                                            on_event=self._chamber_event)
        self.notes.append(f"chamber {chamber.url}: adaptive plan, "
                          f"{config.chamber.plan_rate_c_per_min or config.chamber.max_rate_c_per_min:g}"
                          " °C/min")

    def _chamber_event(self, level: str, message: str) -> None:
        engine = self.engine
        if engine is not None and getattr(engine, "recorder", None) is not None:
            engine.recorder.event(None, level, message)

    def _stop_chamber(self) -> None:
        """Every way out of a batch passes here: the chamber is left safe (once)."""
        drive, self.chamber_drive = self.chamber_drive, None
        opened, self._chamber_opened = self._chamber_opened, None
        if drive is None:
            if opened is not None:  # opened, but the batch failed before the plan began
                opened.close()
            return
        drive.stop()
        self.chamber_last = drive.view()

    def _chamber_air(self) -> float | None:
        drive = self.chamber_drive
        if drive is not None:
            air = drive.view().air_c
            if air is not None:
                return float(air)
        value = getattr(self.engine, "chamber_temperature", None)
        return float(value) if isinstance(value, int | float) else None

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
            plan=self.plan.summary() if self.plan is not None else "",
            chamber=self.chamber_drive.view() if self.chamber_drive is not None else None,
        )

    def chamber_c(self, boards: Sequence[BoardProgress]) -> float | None:
        """The chamber's own reading if the engine has one, else the boards' mean."""
        value = self._chamber_air()
        if value is not None:
            return value
        temps = [b.temperature for b in boards if b.temperature is not None and b.step != Step.DONE]
        if not temps:
            temps = [b.temperature for b in boards if b.temperature is not None]
        return sum(temps) / len(temps) if temps else None

    def detail(self, index: int) -> BoardDetail | None:
        if self.engine is None:
            return None
        view: BoardDetail | None = self.engine.board_view(index)
        return view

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
