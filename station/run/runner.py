"""The state machine of one board: connect -> identify -> ... -> verify -> done.

Each board has its own runner thread that walks the steps of
:class:`~station.model.Step` with blocking service calls (every one with a
timeout), so a slow or vanished board only ever blocks its own thread. The
runner talks to its run only through a :class:`~station.run.context.BoardContext`
and to its samples only through its :class:`~station.run.collect.Collector`.
Which step may follow which is :mod:`station.run.steps`'s table (``step()`` checks
every move). The runner is the sequence and the life cycle; each concern it walks
through has its own module: the start-up exchanges (:mod:`station.run.startup`), a lost
link found again (:mod:`station.run.reconnect`), integrity before the limits
(:mod:`station.run.verdict`), the NVM transaction and its proof
(:mod:`station.run.transaction`), and what the operator sees
(:mod:`station.run.board_status`).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

from firmware_protocol import nvm
from firmware_protocol.estimator import SensorFit
from firmware_protocol.services import Identity
from station.errors import SecurityError, StationError, TransportError
from station.model import (
    BoardProgress,
    BoardResult,
    LimitCheck,
    NvmOutcome,
    Outcome,
    Point,
    ResumeEntry,
    SensorResult,
    Step,
    Target,
)
from station.run import nvm_txn, startup, steps, transaction
from station.run.board_status import BoardStatus
from station.run.collect import Mode
from station.run.context import BoardContext
from station.run.integrity import Integrity
from station.run.judge import sensor_result
from station.run.reconnect import reconnect
from station.run.result import board_result, truth_error
from station.run.stop import OPERATOR_ABORT
from station.run.transaction import wait_until
from station.run.verdict import data_integrity, verdict
from station.transport.base import BoardLink
from station.transport.client import BoardClient

__all__ = ["BoardRunner", "truth_error", "wait_until"]

log = logging.getLogger(__name__)


class _Abort(Exception):
    """Raised inside a runner when the operator (or a stop signal) aborted this board or the run."""


class BoardRunner:
    """One board's steps, in its own thread; the steps themselves are in
    :mod:`~station.run.startup`, :mod:`~station.run.reconnect`, :mod:`~station.run.verdict`
    and :mod:`~station.run.transaction`."""

    def __init__(self, ctx: BoardContext, target: Target, attempt: int = 1) -> None:
        self.ctx = ctx
        self.index = ctx.index
        self.target = target
        self.cfg = ctx.config
        self.collector = ctx.collector
        self.link: BoardLink = ctx.open_link(target)
        self.collector.attach(self.link)
        self.client: BoardClient | None = None
        self.identity: Identity | None = None
        self.abort_flag = threading.Event()
        self.attempt = attempt
        """1, or the number of this retry of the board (the operator's or the engine's)."""
        self.status = BoardStatus(target.label, attempt)
        self.lock = self.status.lock
        self.as_found: dict[str, Any] = {}
        self.slots: tuple[bytes, bytes] = (nvm.ERASED, nvm.ERASED)
        self.result: BoardResult | None = None
        self.thread: threading.Thread | None = None
        self.failed_step: str | None = None
        self.nvm_out = NvmOutcome()
        self.resumed: ResumeEntry | None = None
        self.fits: dict[str, SensorFit] = {}
        self.results: dict[str, SensorResult] = {}
        self.checks: tuple[LimitCheck, ...] = ()
        self.integrity: Integrity | None = None
        """The figures the data was checked against `[integrity]` before the verdict."""
        self.host_fault = False
        """The board ended ERROR because its data is not whole (the station's own trouble):
        the engine may retry it on its own (`integrity.retries`)."""
        self.lost_while_collecting = 0
        """Times the stream was lost (silence, a vanished link) during collection."""
        self.simulator_lag_s = 0.0
        """The worst simulator lag seen while this board collected (real s)."""

    # -- what the operator sees -------------------------------------------------------
    def progress(self) -> BoardProgress:
        """The runner's and the collector's halves, each copied under its own lock."""
        return self.status.progress(self.index, self.target.transport.value, self.collector.view())

    @property
    def step_now(self) -> Step:
        return self.status.step

    def points(self) -> list[Point]:
        return self.collector.points()

    # -- helpers ----------------------------------------------------------------------
    def say(self, message: str, level: int = logging.INFO) -> None:
        stamp = datetime.now(UTC).strftime("%H:%M:%S")
        self.status.log(f"{stamp} {message}")
        log.log(level, "board %d (%s): %s", self.index, self.target.label, message)
        self.ctx.event("info" if level <= logging.INFO else "warning", message)

    def step(self, step: Step) -> None:
        """Move to ``step`` (the table must allow it) and journal it.

        Inside the NVM transaction an abort waits for the proof (bounded by timeouts):
        a board is never left with an unproven write the operator was not told about.
        """
        if step not in steps.NVM_TRANSACTION:
            self.check_abort()
        self.show_step(step)
        self.ctx.step(step)

    def show_step(self, step: Step) -> None:
        """Move to a step the operator sees; alone: one that is not journaled (lost, back
        to collecting)."""
        self.status.move(step)

    def set_attempt(self, attempt: int) -> None:
        """Show which NVM transaction attempt runs."""
        self.status.set_attempt(attempt)

    def check_abort(self) -> None:
        if self.abort_flag.is_set() or self.ctx.run_aborted():
            raise _Abort()

    def _abort_reason(self) -> str:
        """This board skipped by the operator, or the run aborted (by whom it says)."""
        return OPERATOR_ABORT if self.abort_flag.is_set() else self.ctx.abort_reason()

    def connected_client(self) -> BoardClient:
        if self.client is None:
            raise TransportError("not connected")
        return self.client

    # -- life cycle -------------------------------------------------------------------
    def start(self) -> None:
        self.thread = threading.Thread(target=self.run, name=f"board {self.index}", daemon=True)
        self.thread.start()

    def alive(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    def run(self) -> None:
        try:
            self.result = self._run()
        except Exception as exc:  # noqa: BLE001 - the last line of defence of one board
            log.exception("board %d crashed", self.index)
            self.result = self._finish(Outcome.ERROR, [f"station error: {exc!r}"])
        finally:
            self.disconnect()
            if self.result is not None:
                self.ctx.finished(self.result)

    def disconnect(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        try:
            self.link.close()
        except Exception:  # noqa: BLE001 - closing a link that failed is best effort
            pass

    def connect(self, patient: bool = True) -> None:
        deadline = time.monotonic() + (self.cfg.timeouts.connect_s if patient else 0.0)
        while True:
            self.check_abort()
            try:
                self.link.open()
                break
            except TransportError as exc:
                if time.monotonic() > deadline:
                    raise
                self.say(f"waiting for port: {exc}", logging.DEBUG)
                time.sleep(0.5)
        t = self.cfg.timeouts
        self.client = BoardClient(
            self.link.connection(), request_timeout=t.request_s, retries=self.cfg.retries.service
        )

    def _run(self) -> BoardResult:
        try:
            self.step(Step.CONNECT)
            self.connect()
            self.step(Step.IDENTIFY)
            startup.identify(self)
            if self.resumed is not None and self.resumed.result is not None:
                self.say("already calibrated and verified in the interrupted run; not repeated")
                return self.resumed.result
            self.step(Step.READ_AS_FOUND)
            startup.read_as_found(self)
            self.step(Step.PREFLIGHT)
            startup.preflight(self)
            self._collect_or_resume()
            self.step(Step.FIT)
            self._fit()
            self.step(Step.JUDGE)
            return self._judge_and_write()
        except _Abort:
            self.say("aborted")
            return self._finish(Outcome.ABORTED, [self._abort_reason()])
        except SecurityError as exc:
            self.failed_step = self.step_now.value
            self.say(f"security: {exc}", logging.WARNING)
            return self._finish(Outcome.ERROR, [f"{self.failed_step}: {exc}"])
        except StationError as exc:
            self.failed_step = self.step_now.value
            self.say(f"error in {self.failed_step}: {exc}", logging.WARNING)
            return self._finish(Outcome.ERROR, [f"{self.failed_step}: {exc}"])

    def _judge_and_write(self) -> BoardResult:
        """Integrity first: data that is not whole is the station's ERROR (and may be
        retried), never a FAIL; then the limits, then the NVM transaction."""
        points = self.points()
        self.integrity = data_integrity(self.collector.window_stats, self.link.stats, points,
                                        self.lost_while_collecting, self.simulator_lag_s)
        v = verdict(self.cfg, self.integrity, self.results, points, self.lost_while_collecting)
        self.checks = v.checks
        if v.host_fault:
            self.failed_step = Step.JUDGE.value
            self.host_fault = True
            self.say(f"ERROR: {v.reasons[0]}", logging.WARNING)
            return self._finish(Outcome.ERROR, v.reasons)
        self.status.judged(v.marginal, self.results["gyro"].residual_rms)
        if v.reasons and not self.ctx.force:
            more = f" (+{len(v.reasons) - 1} more)" if len(v.reasons) > 1 else ""
            self.say(f"FAIL: {v.reasons[0]}{more}")
            return self._finish(Outcome.FAIL, v.reasons, marginal=v.marginal)
        if v.reasons:
            self.say("limits failed but --force given: writing anyway")
        transaction.run(self)
        return self._finish(Outcome.PASS if not v.reasons else Outcome.FAIL, v.reasons, v.marginal)

    # -- steps ------------------------------------------------------------------------
    def read_nvm(self) -> dict[str, Any]:
        c = self.connected_client()
        status = c.nvm_status()
        self.slots = (c.read_slot(0), c.read_slot(1))
        return nvm_txn.as_found(status, self.slots, self.identity.uid if self.identity else None)

    def start_stream(self) -> None:
        self.collector.restart_stream()
        self.connected_client().start_stream(self.ctx.stream_rate_hz)

    def stop_stream(self) -> None:
        try:
            self.connected_client().stop_stream()
        except (StationError, OSError) as exc:
            self.say(f"stop stream: {exc}", logging.DEBUG)

    def _collect_or_resume(self) -> None:
        """Collect, unless the interrupted run had finished collecting (the table's resume
        entry): its journaled points are then the calibration, possibly already written.
        Collecting more would change the states, so a landed write could not be
        recognised and would be repeated."""
        restored = self.ctx.restore_points()
        if restored:
            self.say(f"resumed with {len(restored)} journaled points")
        last = self.resumed.step if self.resumed is not None else None
        if steps.resume_entry(last, bool(restored)) == Step.FIT:
            self.say(f"collection had finished before the interruption (last step "
                     f"{last}): using the {len(restored)} journaled points")
            return
        self.step(Step.COLLECT)
        self._collect()

    def _note_lag(self) -> None:
        """The simulator's lag is known fleet-wide; this board's data is what the fleet made
        while this board collected (integrity.max_simulator_lag_s)."""
        self.simulator_lag_s = max(self.simulator_lag_s, self.ctx.simulator_lag_s())

    def _collect(self) -> None:
        self.start_stream()
        self.collector.set_mode(Mode.COLLECT)
        try:
            while not self.collector.done.wait(0.1):
                self.check_abort()
                self._note_lag()
                if self.link.lost.is_set() or self.collector.silence_s() > self.ctx.no_data_s():
                    self.collector.set_mode(Mode.IDLE)
                    self.lost_while_collecting += 1
                    reconnect(self)
                    self.start_stream()
                    self.collector.set_mode(Mode.COLLECT)
        finally:
            self.collector.set_mode(Mode.IDLE)
        self._note_lag()
        self.say(f"collection done: {self.collector.reason}")
        self.stop_stream()
        if self.collector.fault:  # a faulty chamber is the station's error, not the board's
            raise StationError(self.collector.fault)

    def _fit(self) -> None:
        bp = self.cfg.estimator.breakpoint_c
        points = self.points()
        for sensor, (fit, state) in self.ctx.fit().items():
            self.fits[sensor] = fit
            self.results[sensor] = sensor_result(sensor, fit, points, state, bp)

    # -- the result -------------------------------------------------------------------
    def _finish(self, outcome: Outcome, reasons: Sequence[str], marginal: bool = False) -> BoardResult:
        self.status.done(outcome, reasons[0] if reasons else "")
        failed = outcome == Outcome.ERROR or (outcome == Outcome.FAIL and self.failed_step)
        return board_result(
            self.index, self.target, self.identity, outcome, reasons,
            failed_step=self.failed_step if failed else None, marginal=marginal,
            results=self.results, checks=self.checks,
            nvm=dataclasses.replace(self.nvm_out, as_found=self.as_found),
            points=len(self.points()), window_stats=self.collector.window_stats,
            link_stats=self.link.stats.as_dict(),
            service_retries=self.client.retried if self.client else None,
            integrity=self.integrity, attempt=self.attempt,
        )
