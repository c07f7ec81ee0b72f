"""`station tui`: the operator's view of a batch, on top of the same engine as `calibrate`.

The app is a thin loop around a `station.batch.Batch`: a 0.5 s timer copies the
engine's snapshot into the table, keys become requests to the batch, and
everything that may block (starting the fleet, creating the engine, waiting for
boards to stop, writing outputs) runs in thread workers that report back with
messages (station/tui/messages.py), so the event loop never waits on a device, a
process or a disk. Which keys act now is station/tui/keys.py; the stop signals are
station/tui/stopping.py.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import ClassVar

from textual.app import App
from textual.binding import BindingType
from textual.screen import ModalScreen, Screen

from station.batch import Batch, BatchOptions, Phase
from station.model import ExitCode, Outcome, RunResult, Transport, exit_code
from station.run.stop import OPERATOR_ABORT, SafeStop, stop_message
from station.tui.engine_process import EngineProcess
from station.tui.keys import BINDINGS, KeyState, allowed, selected_board
from station.tui.logfile import log_to_file
from station.tui.messages import (
    AnyBatch,
    BatchFinished,
    BatchStarted,
    BatchStartFailed,
    finish_batch,
    start_batch,
)
from station.tui.prefs import Prefs
from station.tui.screens import ConfirmDialog, DetailScreen, MainScreen, StartDialog, SummaryScreen
from station.tui.stopping import StopSignals

__all__ = ["AnyBatch", "BatchFactory", "BatchFinished", "BatchStartFailed", "BatchStarted",
           "StationApp", "run_tui"]

log = logging.getLogger(__name__)

BatchFactory = Callable[[str, str, int], AnyBatch]
"""(operator, lot, batch number) -> a new, not yet started batch."""


def _factory(options: BatchOptions, engine_process: EngineProcess | None) -> BatchFactory:
    """Each batch in the engine process (what `station tui` does), or in this one (tests
    with fake engines)."""

    def batch_factory(operator: str, lot: str, number: int) -> AnyBatch:
        if engine_process is not None:
            return engine_process.batch(options, operator, lot, number)
        return Batch(options, operator, lot, number=number)

    return batch_factory


class StationApp(App[int]):
    """The calibration station's terminal UI; returns the `calibrate` exit code of the last batch."""

    CSS_PATH = "app.tcss"
    TITLE = "IMU calibration station"
    ENABLE_COMMAND_PALETTE = False
    BINDINGS: ClassVar[list[BindingType]] = BINDINGS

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
            batch_factory = _factory(options, engine_process)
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
        self._binding_state: KeyState | None = None
        self._handle_signals = handle_signals
        self.stops = StopSignals(self, engine_process)

    # -- life cycle -----------------------------------------------------------
    def get_default_screen(self) -> Screen[None]:
        return MainScreen()

    def on_mount(self) -> None:
        if self._handle_signals:
            self.stops.install()

    def say_stop(self, message: str) -> None:
        """What a stop signal does, on screen (station/tui/stopping.py)."""
        self.notify(message, severity="warning", timeout=60)

    def quit_aborting(self) -> None:
        """A stop signal: abort the batch, write its records, then exit (status 4)."""
        self._quit_requested = True
        b = self.batch
        phase = b.phase if b is not None else None
        if b is not None:
            b.abort(self.stops.reason or OPERATOR_ABORT)  # the records name the signal
        self._leave(phase)

    def _leave(self, phase: Phase | None) -> None:
        """On the way out after an abort: finish a live batch, or exit if none is left."""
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
        if self.stops.signalled:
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

    # -- the thread workers' reports (station/tui/messages.py) -------------------------
    def _begin_finish(self, abort: bool) -> None:
        if self.batch is None or self._finishing:
            return
        self._finishing = True
        self.batch.finishing()
        self.run_worker(partial(finish_batch, self.batch, abort, self.post_message),
                        thread=True, group="batch", exit_on_error=False)

    def on_batch_started(self, message: BatchStarted) -> None:
        if message.batch is not self.batch:
            return
        main = self._main_screen()
        if main is not None:  # None: the app is already shutting down
            main.query_one("#boards").focus()
        if self._quit_requested:
            if self.stops.reason is not None:  # a signal came while the batch was starting
                message.batch.abort(self.stops.reason)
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
        return selected_board(self.batch, self._selected())

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        return allowed(action, self.batch, finishing=self._finishing,
                       modal=isinstance(self.screen, ModalScreen), selected=self._selected_outcome)

    def _refresh_bindings_if_changed(self) -> None:
        state = KeyState.of(self.batch, self._selected_outcome, self.screen)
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
        self.run_worker(partial(start_batch, self.batch, self.prefs, self.prefs_path,
                                self.post_message), thread=True, group="batch", exit_on_error=False)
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
            self._leave(self.batch.phase if self.batch is not None else None)  # it may have ended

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
        log.warning("%s", stop_message(sig, count + app.stops.count, b.snapshot() if b else []))

    try:
        code = app.run()
    finally:
        with SafeStop(after_the_app):
            try:
                app.abandon()
            finally:
                engine.stop()
    return app.exit_code() if app.stops.signalled or code is None else code
