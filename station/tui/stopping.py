"""The TUI under the stop signals: SIGINT and SIGTERM as one safe abort, a closed terminal
(SIGHUP) handled without the UI, a second signal answered and not obeyed.

Why apart from the app: a signal arrives outside Textual's event loop (a hang-up even
while the loop is wedged on a dead terminal), so what it does is a small state machine of
its own (how many came, whether the session ends as aborted, whether a hang-up is already
being handled) with one thread for the hang-up's work. The app gives it the batch and the
way out; it gives the app the exit status's cause (station/run/stop.py has the rules).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import threading
from types import FrameType
from typing import Protocol

from station.model import ExitCode, RunResult
from station.run.stop import STOP_SIGNALS, detach_from_terminal, signal_reason, stop_message
from station.tui.engine_process import EngineProcess
from station.tui.messages import AnyBatch

__all__ = ["StopSignals", "StoppableApp"]

log = logging.getLogger(__name__)


class StoppableApp(Protocol):
    """What a stop signal needs of the app."""

    @property
    def batch(self) -> AnyBatch | None: ...

    def abandon(self) -> RunResult | None: ...

    def say_stop(self, message: str) -> None:
        """Show the operator what the signal does."""

    def quit_aborting(self) -> None:
        """Abort the batch, write its records, and exit (at once, or once it is written)."""


class StopSignals:
    """The stop signals of one TUI session (installed by :meth:`install` from on_mount)."""

    def __init__(self, app: StoppableApp, engine_process: EngineProcess | None) -> None:
        self._app = app
        self._engine_process = engine_process
        self.count = 0
        """Stop signals received so far (the first aborts, later ones are answered)."""
        self.signalled = False
        """A stop signal ended (or is ending) the session: the exit status is 4."""
        self.reason: str | None = None
        """The first signal's reason for the aborted boards' records (`aborted: SIGTERM
        received`); None: no signal came."""
        self._hanging_up = False

    def install(self) -> None:
        """SIGINT, SIGTERM and a closed terminal (SIGHUP) are one safe abort: the same path
        as "abort and quit", without the question. Call from the running event loop."""
        loop = asyncio.get_running_loop()
        for sig in STOP_SIGNALS:
            if sig != signal.SIGHUP:
                loop.add_signal_handler(sig, self.stop_signal, int(sig))
        # a hang-up is handled at once, not by the event loop: with the terminal gone,
        # Textual's writer dies on EIO and the loop blocks on its full queue, so a handler
        # queued on the loop would never run (the TUI that ignored SIGTERM, issue 19)
        signal.signal(signal.SIGHUP, self._hang_up)

    def stop_signal(self, sig: int) -> None:
        """A stop signal in the event loop: abort the batch, write its records, then exit
        with status 4. A second one is answered on screen and in the log: a board inside
        the NVM transaction is still waited for."""
        self.count += 1
        b = self._app.batch
        message = stop_message(sig, self.count, b.snapshot() if b is not None else [])
        log.warning("%s", message)
        self._app.say_stop(message)
        if b is not None:
            try:
                b.record_event("warning", message)
            except Exception:  # noqa: BLE001 - the engine process may be gone; the abort goes on
                log.exception("recording the stop signal")
        self.signalled = True
        self.reason = self.reason or signal_reason(sig)
        self._app.quit_aborting()

    def _hang_up(self, signum: int, frame: FrameType | None) -> None:
        """SIGHUP: the terminal is gone. Abort and save the batch without the UI, then exit 4.

        Runs in the main thread wherever it was blocked (it may be inside a call to the
        engine process, whose connection is the thread's own), so the work is done in a
        thread of its own, which the handler waits for. A signal that comes meanwhile
        re-enters here, is answered in the log and the record, and changes nothing.
        """
        self.count += 1
        self.signalled = True
        count = self.count
        first = not self._hanging_up
        self._hanging_up = True
        if first:
            detach_from_terminal()
        worker = threading.Thread(target=self._after_hang_up, args=(signum, count, first),
                                  name="hang-up", daemon=True)
        worker.start()
        worker.join()

    def _after_hang_up(self, signum: int, count: int, first: bool) -> None:
        b = self._app.batch
        try:
            message = stop_message(signum, count, b.snapshot() if b is not None else [])
            log.warning("%s", message)
            if b is not None:
                b.record_event("warning", message)
        except Exception:  # noqa: BLE001 - saying it must not stop the abort
            log.exception("recording the hang-up")
        if not first:
            return
        self.reason = self.reason or signal_reason(signum)
        try:
            if b is not None:
                b.abort(self.reason)  # the records name the hang-up, not the operator
            self._app.abandon()
        except Exception:  # noqa: BLE001 - the exit status still says aborted
            log.exception("saving the batch after the terminal hung up")
        finally:
            if self._engine_process is not None:
                with contextlib.suppress(Exception):
                    self._engine_process.stop()
            logging.shutdown()
            os._exit(int(ExitCode.ABORTED))  # the event loop is wedged on the dead terminal
