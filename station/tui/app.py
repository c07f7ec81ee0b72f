"""`station tui`: the operator's view of a batch, on top of the same engine as `calibrate`.

The app is a thin loop around a `station.batch.Batch`: a 0.5 s timer copies the
engine's snapshot into the table, keys become requests to the batch, and
everything that may block (starting the fleet, creating the engine, waiting for
boards to stop, writing outputs) runs in thread workers that report back with
messages, so the event loop never waits on a device, a process or a disk.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import ClassVar

from textual import work
from textual.app import App
from textual.binding import Binding, BindingType
from textual.message import Message
from textual.screen import ModalScreen, Screen

from station.batch import Batch, BatchOptions, Phase
from station.model import ExitCode, Outcome, RunResult, Transport, exit_code
from station.run.stop import (
    STOP_SIGNALS,
    SafeStop,
    detach_from_terminal,
    signal_reason,
    stop_message,
)
from station.tui.engine_process import EngineProcess, RemoteBatch
from station.tui.logfile import log_to_file
from station.tui.prefs import Prefs
from station.tui.screens import ConfirmDialog, DetailScreen, MainScreen, StartDialog, SummaryScreen

log = logging.getLogger(__name__)

AnyBatch = Batch | RemoteBatch
"""A batch in this process, or one in the engine process (station/tui/engine_process.py)."""
BatchFactory = Callable[[str, str, int], AnyBatch]
"""(operator, lot, batch number) -> a new, not yet started batch."""


class BatchStarted(Message):
    """Posted from the start worker's thread: the engine runs, the table can fill."""

    def __init__(self, batch: AnyBatch) -> None:
        super().__init__()
        self.batch = batch


class BatchStartFailed(Message):
    """Posted from the start worker's thread: nothing runs; the operator may try again."""

    def __init__(self, batch: AnyBatch, error: str) -> None:
        super().__init__()
        self.batch = batch
        self.error = error


class BatchFinished(Message):
    """Posted from the finish worker's thread: records and outputs are written (or failed)."""

    def __init__(self, batch: AnyBatch, run: RunResult | None, error: str) -> None:
        super().__init__()
        self.batch = batch
        self.run = run
        self.error = error


@dataclass(frozen=True)
class _BindingState:
    """What the footer depends on; bindings are refreshed only when it changes (no flicker)."""

    phase: Phase | None
    aborting: bool
    selected_done: bool | None
    screen: str


class StationApp(App[int]):
    """The calibration station's terminal UI; returns the `calibrate` exit code of the last batch."""

    CSS_PATH = "app.tcss"
    TITLE = "IMU calibration station"
    ENABLE_COMMAND_PALETTE = False
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("s", "start", "Start"),
        Binding("n", "next_batch", "Next batch"),
        Binding("enter", "open_detail", "Detail", show=False),
        Binding("r", "retry", "Retry"),
        Binding("x", "skip", "Skip board"),
        Binding("f", "finish", "Finish"),
        Binding("a", "abort_all", "Abort all"),
        Binding("ctrl+c", "interrupt", "Abort all", show=False, priority=True),
        Binding("q", "quit_station", "Quit"),
    ]

    def __init__(
        self,
        options: BatchOptions | None = None,
        *,
        operator: str = "",
        lot: str = "",
        batch_factory: BatchFactory | None = None,
        prefs_path: Path | None = None,
        describe: str | None = None,
        refresh_s: float = 0.5,
        plot_refresh_s: float = 1.0,
        handle_signals: bool = False,
        engine_process: EngineProcess | None = None,
    ) -> None:
        """`engine_process`: run each batch there, the app its client (what `station tui`
        does); None: in this process (tests with fake engines)."""
        super().__init__()
        if batch_factory is None:
            if options is None:
                raise ValueError("give options or a batch_factory")
            opts = options

            def batch_factory(operator: str, lot: str, number: int) -> AnyBatch:
                if engine_process is not None:
                    return engine_process.batch(opts, operator, lot, number)
                return Batch(opts, operator, lot, number=number)

        self._batch_factory = batch_factory
        self.prefs_path = prefs_path or Prefs.default_path()
        remembered = Prefs.load(self.prefs_path)
        self.prefs = Prefs(operator or remembered.operator, lot or remembered.lot, remembered.extra)
        self.describe = describe if describe is not None else _describe(options)
        self.batch: AnyBatch | None = None
        self.batches = 0
        self.last_run: RunResult | None = None
        self._refresh_s = refresh_s
        self._plot_refresh_s = plot_refresh_s
        self._finishing = False
        self._quit_requested = False
        self._binding_state: _BindingState | None = None
        self._handle_signals = handle_signals
        self._signals = 0
        self._hanging_up = False
        self._engine_process = engine_process
        self._signalled = False
        """A stop signal ended (or is ending) the session: the exit status is 4."""
        self._stop_reason: str | None = None
        """The first stop signal's reason for the boards' records (station/run/stop.py)."""

    # -- life cycle -----------------------------------------------------------
    def get_default_screen(self) -> Screen[None]:
        return MainScreen()

    def on_mount(self) -> None:
        if self._handle_signals:
            # SIGINT, SIGTERM and a closed terminal (SIGHUP) are one safe abort
            # (station/run/stop.py): the same path as "abort and quit", without the question
            loop = asyncio.get_running_loop()
            for sig in STOP_SIGNALS:
                if sig != signal.SIGHUP:
                    loop.add_signal_handler(sig, self.stop_signal, int(sig))
            # a hang-up is handled at once, not by the event loop: with the terminal gone,
            # Textual's writer dies on EIO and the loop blocks on its full queue, so a handler
            # queued on the loop would never run (the TUI that ignored SIGTERM, issue 19)
            signal.signal(signal.SIGHUP, self._hang_up)

    def _hang_up(self, signum: int, frame: FrameType | None) -> None:
        """SIGHUP: the terminal is gone. Abort and save the batch without the UI, then exit 4.

        Runs in the main thread wherever it was blocked (it may be inside a call to the
        engine process, whose connection is the thread's own), so the work is done in a
        thread of its own, which the handler waits for. A signal that comes meanwhile
        re-enters here, is answered in the log and the record, and changes nothing.
        """
        self._signals += 1
        self._signalled = True
        count = self._signals
        first = not self._hanging_up
        self._hanging_up = True
        if first:
            detach_from_terminal()
        worker = threading.Thread(target=self._after_hang_up, args=(signum, count, first),
                                  name="hang-up", daemon=True)
        worker.start()
        worker.join()

    def _after_hang_up(self, signum: int, count: int, first: bool) -> None:
        b = self.batch
        try:
            message = stop_message(signum, count, b.snapshot() if b is not None else [])
            log.warning("%s", message)
            if b is not None:
                b.record_event("warning", message)
        except Exception:  # noqa: BLE001 - saying it must not stop the abort
            log.exception("recording the hang-up")
        if not first:
            return
        try:
            if b is not None:
                b.abort(signal_reason(signum))  # the records name the hang-up, not the operator
            self.abandon()
        except Exception:  # noqa: BLE001 - the exit status still says aborted
            log.exception("saving the batch after the terminal hung up")
        finally:
            if self._engine_process is not None:
                with contextlib.suppress(Exception):
                    self._engine_process.stop()
            logging.shutdown()
            os._exit(int(ExitCode.ABORTED))  # the event loop is wedged on the dead terminal

    def stop_signal(self, sig: int) -> None:
        """A stop signal: abort the batch, write its records, then exit with status 4.

        A second one is answered on screen and in the log: a board inside the NVM
        transaction is still waited for.
        """
        self._signals += 1
        b = self.batch
        message = stop_message(sig, self._signals, b.snapshot() if b is not None else [])
        log.warning("%s", message)
        self.notify(message, severity="warning", timeout=60)
        if b is not None:
            try:
                b.record_event("warning", message)
            except Exception:  # noqa: BLE001 - the engine process may be gone; the abort goes on
                log.exception("recording the stop signal")
        self._quit_requested = True
        self._signalled = True
        phase = b.phase if b is not None else None
        self._stop_reason = self._stop_reason or signal_reason(sig)
        if b is not None:
            b.abort(self._stop_reason)
        if phase in (Phase.RUNNING, Phase.WAITING):
            self._begin_finish(abort=True)
        elif phase in (None, Phase.FINISHED, Phase.FAILED) and not self._finishing:
            self.exit(self.exit_code())
        # STARTING: on_batch_started finishes it; FINISHING: on_batch_finished exits

    def on_ready(self) -> None:
        self.tick()
        self.set_interval(self._refresh_s, self.tick)

    @property
    def main(self) -> MainScreen:
        screen = self._main_screen()
        assert screen is not None, "the main screen is gone"
        return screen

    def _main_screen(self) -> MainScreen | None:
        # None once the app is shutting down: Textual empties the screen stack before it
        # stops the interval timers, so a last tick can still arrive
        stack = self.screen_stack
        return stack[0] if stack and isinstance(stack[0], MainScreen) else None

    def abandon(self) -> RunResult | None:
        """After the app has exited by any path: abort and finish a batch left running.

        Blocking, and meant for when the event loop is gone: a batch that is
        never finished leaves its fleet process and an open run behind.
        """
        b = self.batch
        if b is None or b.phase in (Phase.FINISHED, Phase.FAILED):
            return None
        run = b.finish(abort=True)
        if run is not None:
            self.last_run = run
        return run

    def exit_code(self) -> int:
        if self._signalled:
            return int(ExitCode.ABORTED)
        return int(exit_code(self.last_run)) if self.last_run is not None else 0

    def tick(self) -> None:
        """The one periodic refresh: snapshot -> table, and finish the batch when it is over."""
        main = self._main_screen()
        if main is None:
            return
        b = self.batch
        if b is None:
            main.show(None, f"press s to start a batch of {self.describe}")
        else:
            b.settle()
            if not self._finishing and b.should_finish():
                self._begin_finish(abort=False)
            view = b.view()
            hint = f"could not start: {view.error}; press s to try again" if view.error else ""
            main.show(view, hint)
        self._refresh_bindings_if_changed()

    # -- workers --------------------------------------------------------------
    @work(thread=True, group="batch", exit_on_error=False)
    def _start_worker(self, batch: AnyBatch, prefs: Prefs) -> None:
        try:
            prefs.save(self.prefs_path)
        except OSError as exc:
            log.warning("cannot remember operator and lot in %s: %s", self.prefs_path, exc)
        try:
            batch.start()
        except Exception as exc:  # noqa: BLE001 - shown to the operator, who can try again
            log.exception("batch %d did not start", batch.number)
            self.post_message(BatchStartFailed(batch, str(exc) or type(exc).__name__))
            return
        self.post_message(BatchStarted(batch))

    @work(thread=True, group="batch", exit_on_error=False)
    def _finish_worker(self, batch: AnyBatch, abort: bool) -> None:
        error = ""
        run: RunResult | None = None
        try:
            run = batch.finish(abort=abort)
        except Exception as exc:  # noqa: BLE001 - the database has the results; say what failed
            log.exception("finishing batch %d", batch.number)
            error = str(exc) or type(exc).__name__
            run = batch.run
        self.post_message(BatchFinished(batch, run, error))

    def _begin_finish(self, abort: bool) -> None:
        if self.batch is None or self._finishing:
            return
        self._finishing = True
        self.batch.finishing()
        self._finish_worker(self.batch, abort)

    def on_batch_started(self, message: BatchStarted) -> None:
        if message.batch is not self.batch:
            return
        main = self._main_screen()
        if main is not None:  # None: the app is already shutting down
            main.query_one("#boards").focus()
        if self._quit_requested:
            if self._stop_reason is not None:  # a signal came while the batch was starting
                message.batch.abort(self._stop_reason)
            self._begin_finish(abort=True)
        self.tick()

    def on_batch_start_failed(self, message: BatchStartFailed) -> None:
        self.notify(f"the batch could not start: {message.error}", severity="error", timeout=15)
        if self._quit_requested:
            self.exit(self.exit_code())
        self.tick()

    def on_batch_finished(self, message: BatchFinished) -> None:
        self._finishing = False
        if message.run is not None:
            self.last_run = message.run
        if message.error:
            self.notify(f"finishing the batch: {message.error}", severity="error", timeout=15)
        for note in message.batch.end_notes:
            self.notify(note, timeout=15)
        if self._quit_requested:
            self.exit(self.exit_code())
            return
        while len(self.screen_stack) > 1 and not isinstance(self.screen, ModalScreen):
            self.pop_screen()
        self.tick()
        self.push_screen(SummaryScreen(message.run, message.batch.view(), message.error))

    # -- what the keys may do now ---------------------------------------------
    def _selected(self) -> int | None:
        index = getattr(self.screen, "board_index", None)
        return index if isinstance(index, int) else None

    def _selected_outcome(self) -> tuple[bool, Outcome | None]:
        """(a board is selected, its outcome)."""
        i = self._selected()
        if i is None or self.batch is None:
            return False, None
        board = next((b for b in self.batch.snapshot() if b.board == i), None)
        return board is not None, board.outcome if board else None

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        if action not in {b.action for b in self.BINDINGS if isinstance(b, Binding)}:
            return True
        if isinstance(self.screen, ModalScreen):
            return False
        phase = self.batch.phase if self.batch is not None else None
        live = phase in (Phase.RUNNING, Phase.WAITING)
        if action == "start":
            return phase in (None, Phase.FAILED) and not self._finishing
        if action == "next_batch":
            return phase == Phase.FINISHED and not self._finishing
        if action == "open_detail":
            return self.batch is not None and self.batch.engine is not None
        if action in ("retry", "skip"):
            if not live:
                return False
            selected, outcome = self._selected_outcome()
            if not selected:
                return None
            if action == "retry":
                return outcome in (Outcome.FAIL, Outcome.ERROR, Outcome.ABORTED) or None
            return outcome is None and phase == Phase.RUNNING or None
        if action == "finish":
            return phase == Phase.WAITING and not self._finishing
        if action == "abort_all":
            return (phase == Phase.RUNNING and not self.batch.aborting) if self.batch else False
        return True

    def _refresh_bindings_if_changed(self) -> None:
        b = self.batch
        selected, outcome = self._selected_outcome()
        state = _BindingState(
            b.phase if b else None, b.aborting if b else False,
            (outcome is not None) if selected else None, type(self.screen).__name__,
        )
        if state != self._binding_state:
            self._binding_state = state
            self.refresh_bindings()

    # -- actions --------------------------------------------------------------
    def action_next_batch(self) -> None:
        self.action_start()

    def action_start(self) -> None:
        phase = self.batch.phase if self.batch is not None else None
        if phase not in (None, Phase.FINISHED, Phase.FAILED) or self._finishing:
            return
        self.push_screen(StartDialog(self.prefs.operator, self.prefs.lot, self.describe),
                         self._start_answered)

    def _start_answered(self, answer: tuple[str, str] | None) -> None:
        if answer is None:
            return
        operator, lot = answer
        self.prefs = Prefs(operator, lot, self.prefs.extra)
        while len(self.screen_stack) > 1:
            self.pop_screen()
        self.batches += 1
        self.batch = self._batch_factory(operator, lot, self.batches)
        self._start_worker(self.batch, self.prefs)
        self.tick()

    def action_open_detail(self) -> None:
        i = self._selected()
        if i is None or self.batch is None or self.batch.engine is None:
            return
        if isinstance(self.screen, DetailScreen):
            return
        self.push_screen(DetailScreen(i, self.batch.detail, self._plot_refresh_s))

    def on_data_table_row_selected(self) -> None:
        self.action_open_detail()

    def on_data_table_row_highlighted(self) -> None:
        self._refresh_bindings_if_changed()

    def action_retry(self) -> None:
        i = self._selected()
        if i is None or self.batch is None:
            return
        if self.batch.retry(i):
            self.notify(f"board {i}: retrying from the start")
        else:
            self.notify(f"board {i} cannot be retried now (still running?)", severity="warning")
        self.tick()

    def action_skip(self) -> None:
        i = self._selected()
        if i is None or self.batch is None:
            return
        batch = self.batch

        def answered(yes: bool | None) -> None:
            if yes:
                batch.abort_board(i)
                self.notify(f"board {i}: skipping (stops at its next step)")

        self.push_screen(ConfirmDialog(f"Skip board {i}? It stops now and is recorded as aborted;"
                                       " the other boards go on.", "Skip"), answered)

    def action_finish(self) -> None:
        if self.batch is not None and self.batch.phase == Phase.WAITING:
            self._begin_finish(abort=False)

    def action_abort_all(self) -> None:
        b = self.batch
        if b is None or b.phase != Phase.RUNNING or b.aborting or isinstance(self.screen, ModalScreen):
            return

        def answered(yes: bool | None) -> None:
            if yes:
                b.abort()
                self.notify("aborting every board; the records are kept", severity="warning")
                self.tick()

        self.push_screen(ConfirmDialog("Abort ALL boards of this batch?", "Abort all"), answered)

    def action_interrupt(self) -> None:
        """Ctrl+C: abort all while boards run (asking first); with nothing running, quit."""
        if self.batch is not None and self.batch.phase == Phase.RUNNING:
            self.action_abort_all()
        else:
            self.action_quit_station()

    def action_quit_station(self) -> None:
        b = self.batch
        phase = b.phase if b is not None else None
        if phase in (None, Phase.FINISHED, Phase.FAILED) and not self._finishing:
            self.exit(self.exit_code())
            return
        if self._quit_requested:
            return  # already on the way out
        if self._finishing or phase == Phase.FINISHING:
            self._quit_requested = True
            self.notify("quitting once the records and outputs are written…")
            return
        if phase == Phase.WAITING:
            # every board is done: nothing to abort, only the outputs to write
            self._quit_requested = True
            self._begin_finish(abort=False)
            return

        def answered(yes: bool | None) -> None:
            if not yes:
                return
            self._quit_requested = True
            self.notify("aborting the batch and writing the records…", timeout=30)
            now = self.batch.phase if self.batch is not None else None
            if now in (Phase.RUNNING, Phase.WAITING):
                self._begin_finish(abort=True)
            elif now in (None, Phase.FINISHED, Phase.FAILED) and not self._finishing:
                self.exit(self.exit_code())  # it ended while the question was open
            # STARTING: on_batch_started finishes it; FINISHING: on_batch_finished exits

        self.push_screen(ConfirmDialog("Boards are still running. Abort them and quit?",
                                       "Abort and quit"), answered)


def _describe(options: BatchOptions | None) -> str:
    if options is None:
        return ""
    parts = []
    if options.simulate:
        parts.append(f"{options.simulate} simulated serial")
    if options.simulate_can:
        parts.append(f"{options.simulate_can} simulated CAN")
    serial = sum(1 for t in options.targets if t.transport == Transport.SERIAL)
    can = len(options.targets) - serial
    if serial:
        parts.append(f"{serial} serial")
    if can:
        parts.append(f"{can} CAN")
    if options.resume and not parts:
        return "the interrupted run's boards (resume)"
    total = options.simulate + options.simulate_can + len(options.targets)
    resume = ", resuming" if options.resume else ""
    return f"{total} board{'s' if total != 1 else ''} ({', '.join(parts)}{resume})"


def run_tui(options: BatchOptions, operator: str = "", lot: str = "") -> int:
    """Entry point of `station tui`; after the app, a batch left running is aborted and saved."""
    log_path = Path(options.config.station.output_dir) / "tui.log"
    log_to_file(log_path)
    engine = EngineProcess(log_path).start()
    app = StationApp(options, operator=operator, lot=lot, handle_signals=True, engine_process=engine)

    def after_the_app(sig: int, count: int) -> None:
        # the event loop is gone (asyncio put the default handlers back): a signal while a
        # batch left running is aborted and saved is answered in the log, never obeyed
        b = app.batch
        log.warning("%s", stop_message(sig, count + app._signals, b.snapshot() if b else []))

    try:
        code = app.run()
    finally:
        with SafeStop(after_the_app):
            try:
                app.abandon()
            finally:
                engine.stop()
    return app.exit_code() if app._signalled or code is None else code
