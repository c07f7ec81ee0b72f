"""The run engine: a batch of boards calibrated together, in one process.

Threads, and why: each board has a runner thread (station/run/runner.py) that
walks its steps with blocking service calls, every one with a timeout, so a
slow or vanished board only ever blocks its own thread. One pump thread
(station/run/pump.py) drains the samples of every board and feeds all accepted
points of all boards into the estimator bank in one vectorised call,
journaling each accepted point before anything else uses it. Runners reach the
run only through their :class:`~station.run.context.BoardContext`, which the
engine implements here; front ends (CLI, TUI) read `snapshot()` and
`board_view()` and call `abort()`, `abort_board()`, `retry_board()`; they hold
no calibration logic.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np

from firmware_protocol.estimator import SensorFit
from firmware_protocol.services import Identity
from station import __version__
from station.config import Config, dump_toml
from station.errors import DeviceError, StationError
from station.model import (
    BoardProgress,
    BoardResult,
    NvmOutcome,
    Point,
    ResumeEntry,
    RunInfo,
    RunResult,
    Step,
    Target,
)
from station.run import steps
from station.run.collect import Collector
from station.run.judge import limits_as_data
from station.run.pump import Pump
from station.run.recorder import EventHook, Recorder
from station.run.retry import AutoRetry
from station.run.runner import BoardRunner
from station.run.stop import OPERATOR_ABORT
from station.store import RecordSink
from station.transport import open_link, transport_capabilities
from station.transport.base import BoardLink
from station.transport.can import CanBusHub

__all__ = ["BoardView", "Engine"]

log = logging.getLogger(__name__)

LinkFactory = Callable[[Target], BoardLink]
"""Makes the (unopened) link to a target; tests give fake links."""


@dataclass(frozen=True)
class BoardView:
    """One board as a detail screen shows it, copied out in one go."""

    progress: BoardProgress
    identity: Identity | None
    as_found: dict[str, Any]
    nvm: NvmOutcome
    points: tuple[Point, ...]
    fits: dict[str, SensorFit] | None
    breakpoint_c: float


class _Board:
    """The engine as one board's runner sees it (station.run.context.BoardContext)."""

    def __init__(self, engine: Engine, index: int) -> None:
        self._engine = engine
        self.index = index

    @property
    def config(self) -> Config:
        return self._engine.config

    @property
    def force(self) -> bool:
        return self._engine.force

    @property
    def collector(self) -> Collector:
        return self._engine.collectors[self.index]

    @property
    def stream_rate_hz(self) -> int:
        return self._engine.stream_rates.get(self.index, self._engine.config.stream.rate_hz)

    def no_data_s(self) -> float:
        return self._engine.config.timeouts.no_data_s + self.simulator_lag_s()

    def run_aborted(self) -> bool:
        return self._engine.abort_event.is_set()

    def abort_reason(self) -> str:
        return self._engine.abort_reason

    def simulator_lag_s(self) -> float:
        return max(0.0, self._engine.lag_s()) if self._engine.lag_s is not None else 0.0

    def secret(self) -> bytes:
        return self._engine.secret()

    def open_link(self, target: Target) -> BoardLink:
        return self._engine.make_link(target)

    def spare_ports(self, target: Target) -> list[str]:
        return self._engine.spare_ports(self.index, target)

    def claim_uid(self, uid: bytes) -> None:
        self._engine.claim_uid(self.index, uid)

    def resume_entry(self, uid_hex: str) -> ResumeEntry | None:
        return self._engine.take_resume_entry(self.index, uid_hex)

    def restore_points(self) -> list[Point]:
        return self._engine.restore_points(self.index)

    def fit(self) -> dict[str, tuple[SensorFit, np.ndarray]]:
        return self._engine.pump.fit(self.index)

    def event(self, level: str, message: str) -> None:
        self._engine.recorder.event(self.index, level, message)

    def step(self, step: Step) -> None:
        self._engine.recorder.step(self.index, step)

    def identified(self, target: Target, identity: Identity) -> None:
        self._engine.recorder.board(self.index, target, identity)

    def nvm(self, outcome: NvmOutcome) -> None:
        self._engine.recorder.nvm(self.index, outcome)

    def finished(self, result: BoardResult) -> None:
        self._engine.board_finished(self.index, result)


class Engine:
    """A batch of boards calibrated together."""

    def __init__(
        self,
        config: Config,
        targets: Sequence[Target],
        *,
        store: RecordSink | None = None,
        operator: str = "",
        lot: str = "",
        force: bool = False,
        secret: Callable[[], bytes] | None = None,
        sweep_end_s: float | None = None,
        run_id: str | None = None,
        on_event: EventHook | None = None,
        resume: dict[str, ResumeEntry] | None = None,
        resume_info: RunInfo | None = None,
        batch: dict[str, Any] | None = None,
        link_factory: LinkFactory | None = None,
        stream_rates: dict[int, int] | None = None,
        lag_s: Callable[[], float] | None = None,
    ) -> None:
        if not targets:
            raise StationError("no boards to calibrate (give --port, --can or --simulate)")
        self.config = config
        self.targets = list(targets)
        self.force = force
        self._secret = secret
        self.abort_event = threading.Event()
        self.abort_reason = OPERATOR_ABORT
        """Why the run was aborted (the first reason given): the aborted boards' reason."""
        self._abort_lock = threading.Lock()
        self.hub = CanBusHub()
        self._link_factory = link_factory
        self.stream_rates: dict[int, int] = dict(stream_rates or {})
        """Each board's share of its link (station/run/budget.py); absent: stream.rate_hz."""
        self.lag_s = lag_s
        """How far behind its schedule a simulated fleet runs (real s): added to no_data_s."""
        cfg_text = dump_toml(config)
        limits = limits_as_data(config)
        self.info = resume_info or RunInfo(
            run_id=run_id or datetime.now(UTC).strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6],
            station_id=config.station.id,
            operator=operator,
            lot=lot,
            software_version=__version__,
            git_describe=_git_describe(),
            config_hash=hashlib.sha256(cfg_text.encode()).hexdigest()[:16],
            limits_hash=hashlib.sha256(repr(limits).encode()).hexdigest()[:16],
            started=datetime.now(UTC).isoformat(timespec="seconds"),
            config_toml=cfg_text,
            limits=limits,
            batch=dict(batch or {}),
        )
        self.recorder = Recorder(store, self.info.run_id, on_event)
        self.collectors: list[Collector] = [Collector(i, config) for i in range(len(self.targets))]
        self.pump = Pump(config, self.collectors, self.recorder.points, sweep_end_s)
        self._uids: dict[bytes, int] = {}
        self._uid_lock = threading.Lock()
        self._finished = threading.Event()
        self._restored: dict[int, list[Point]] = {}
        self.resume: dict[str, ResumeEntry] = dict(resume or {})
        self.runners: list[BoardRunner] = [
            BoardRunner(_Board(self, i), t) for i, t in enumerate(self.targets)
        ]
        self.retries = AutoRetry(self)
        self.on_retry: Callable[[int, Collector], str] | None = None
        """Set by a chamber drive (station/chamber/session.py): readies a retried board's new
        collector, or says why the retry is refused (a chamber still faulted)."""
        self.started = time.monotonic()

    # -- what runners ask of the run -------------------------------------------------------
    @property
    def store(self) -> RecordSink | None:
        return self.recorder.sink

    @store.setter
    def store(self, sink: RecordSink | None) -> None:
        self.recorder.sink = sink

    @property
    def store_errors(self) -> list[str]:
        return self.recorder.errors

    @property
    def sweep_end_s(self) -> float | None:
        return self.pump.sweep_end_s

    @property
    def chamber_driven(self) -> bool:
        """A chamber drive is attached (it readies or refuses every retry, `on_retry`)."""
        return self.on_retry is not None

    def make_link(self, target: Target) -> BoardLink:
        if self._link_factory is not None:
            return self._link_factory(target)
        return open_link(target, self.config, self.hub)

    def secret(self) -> bytes:
        if self._secret is None:
            from station.secret import load_secret

            return load_secret()
        return self._secret()

    def claim_uid(self, index: int, uid: bytes) -> None:
        with self._uid_lock:
            other = self._uids.get(uid)
            if other is not None and other != index:
                raise DeviceError(f"UID {uid.hex()} is already claimed by board {other}: duplicate or spoofed board")
            self._uids[uid] = index

    def take_resume_entry(self, index: int, uid_hex: str) -> ResumeEntry | None:
        """Resume: the interrupted run's record of this board (matched by UID, not port)."""
        entry = self.resume.pop(uid_hex, None)
        if entry is None:
            return None
        if entry.points:  # the journal's latest attempt goes on (a retry then starts the next)
            self.collectors[index].attempt = entry.points[-1].attempt
        if entry.result is None and entry.points:
            pts = [dataclasses.replace(p, board=index) for p in entry.points]
            self._restored[index] = pts
            if entry.board != index:
                # the board moved to another port: its journal follows it
                self.recorder.points(pts)
        return entry

    def restore_points(self, index: int) -> list[Point]:
        pts = self._restored.pop(index, None)
        if not pts:
            return []
        self.pump.restore(index, pts)
        return pts

    def spare_ports(self, index: int, target: Target) -> list[str]:
        """Serial ports matching `station.search_ports` that no board of this run holds."""
        if not _reenumerates(target) or not self.config.station.search_ports:
            return []

        def real(url: str) -> str:
            return os.path.realpath(url) if url.startswith("/") else url

        taken = {real(x.target.url) for i, x in enumerate(self.runners)
                 if i != index and _reenumerates(x.target)}
        taken.add(real(target.url))
        out: list[str] = []
        for pattern in self.config.station.search_ports:
            for url in sorted(glob.glob(pattern)):
                if real(url) not in taken and url not in out:
                    out.append(url)
        return out

    def board_finished(self, index: int, result: BoardResult) -> None:
        self.recorder.result(result)
        if self.retries.finished(index, result):
            return  # retried on its own: the batch is not done with this board
        self.check_finished()

    def check_finished(self) -> None:
        """Done when every board has its result and no automatic retry is about to start."""
        if all(r.result is not None for r in self.runners) and not self.retries.pending:
            self._finished.set()

    # -- control -----------------------------------------------------------------------
    def start(self) -> None:
        self.recorder.start(self.info)
        self.pump.start()
        for r in self.runners:
            r.start()

    def wait(self, timeout: float | None = None) -> bool:
        return self._finished.wait(timeout)

    def abort(self, reason: str = OPERATOR_ABORT) -> None:
        """Abort every board; the first reason given is the one the records keep (a stop
        signal's abort is not turned into the operator's by the finish that follows it)."""
        with self._abort_lock:
            if not self.abort_event.is_set():
                self.abort_reason = reason
                self.abort_event.set()

    def abort_board(self, index: int) -> None:
        self.runners[index].abort_flag.set()

    def retry_board(self, index: int, keep_points: bool | None = None,
                    why: str = "retry requested by operator") -> bool:
        """Run one finished board again; the others are untouched.

        The points are kept (collection ends at once) when the board failed in
        the NVM transaction, or when asked: after the chamber has swept, a
        retry from zero could never collect them again. `why` goes into the board's log.
        """
        old = self.runners[index]
        if old.result is None or old.alive():
            return False
        collector = Collector(index, self.config)
        refused = self.on_retry(index, collector) if self.on_retry is not None else ""
        if refused:
            self.recorder.event(index, "warning", f"retry refused: {refused}")
            return False
        points = old.points()
        if keep_points is None:
            keep_points = steps.retry_keeps_points(old.failed_step) and bool(points)
        with self._uid_lock:
            for uid, i in list(self._uids.items()):
                if i == index:
                    del self._uids[uid]
        self.pump.reset(index)
        if keep_points:
            self._restored[index] = points
        self._finished.clear()
        collector.attempt = self.collectors[index].attempt + (0 if keep_points else 1)
        self.collectors[index] = collector
        new = BoardRunner(_Board(self, index), old.target, attempt=old.progress().attempt + 1)
        self.runners[index] = new
        new.say(f"{why} (points attempt {collector.attempt}"
                f"{', points kept' if keep_points else ', from zero'})")
        new.start()
        return True

    def snapshot(self) -> list[BoardProgress]:
        return [r.progress() for r in self.runners]

    def points_of(self, index: int) -> list[Point]:
        return self.runners[index].points()

    def fits_of(self, index: int) -> dict[str, SensorFit] | None:
        return self.pump.fits(index)

    def board_view(self, index: int) -> BoardView | None:
        if not 0 <= index < len(self.runners):
            return None
        r = self.runners[index]
        with r.lock:
            identity, as_found, nvm_out = r.identity, dict(r.as_found), r.nvm_out
        return BoardView(
            progress=r.progress(), identity=identity, as_found=as_found, nvm=nvm_out,
            points=tuple(r.points()), fits=self.fits_of(index),
            breakpoint_c=float(self.config.estimator.breakpoint_c),
        )

    def close(self) -> None:
        self.pump.stop()
        for r in self.runners:
            if r.thread is not None:
                r.thread.join(timeout=5.0)
        self.hub.shutdown()

    def note_batch(self, key: str, value: Any) -> None:
        """Add a fact learnt during the run (the simulator's lag) to the run's batch record,
        so the record says under what conditions its boards were calibrated."""
        self.info = dataclasses.replace(self.info, batch={**self.info.batch, key: value})
        self.recorder.start(self.info)

    def result(self) -> RunResult:
        ended = datetime.now(UTC).isoformat(timespec="seconds")
        aborted = self.abort_event.is_set()
        self.info = dataclasses.replace(self.info, ended=ended)
        self.recorder.end(ended, aborted)
        boards = tuple(r.result for r in self.runners if r.result is not None)
        return RunResult(info=self.info, boards=boards, aborted=aborted)


def _reenumerates(target: Target) -> bool:
    """A board of this transport may come back at another port (a USB serial adapter)."""
    return transport_capabilities(target.transport).can_reenumerate


def _git_describe() -> str:
    import subprocess
    from pathlib import Path

    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"],
            cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=5,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
