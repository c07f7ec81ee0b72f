"""The TUI's batches run in a process of their own; the app is their client over local IPC.

Why: the engine's receive threads (CAN notifiers, the serial reader pool, the pump) and
the TUI's rendering share one interpreter lock when they share a process. Measured with
py-spy at 64 boards (issue 19): the Textual main thread held the GIL ~30 % of the run,
half of it in DataTable line rendering, and every CAN frame's receive had to win the GIL
back from it; with CPU load beside it the CAN boards' streams stalled past `no_data_s`
and the boards were lost. In its own process the engine runs exactly as under
`station calibrate`, and the UI's cost cannot starve it whatever it draws.

The channel is `multiprocessing.managers` (a Unix socket, pickled calls): the app calls
the same `Batch` methods as before (`start`, `finish`, `view`, `detail`, `retry`, ...)
through a proxy, and :class:`RemoteBatch` gives the app the attributes it reads. The
engine process

- runs in a session of its own, so a Ctrl-C or a closed terminal reaches only the app,
  which aborts the batch through the channel (station/run/stop.py);
- watches its parent: if the app dies without finishing (SIGKILL, a crash), every batch
  left running is aborted and finished there - records written, a board inside its NVM
  transaction proven, the fleet stopped - and then the process exits.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from multiprocessing import get_context
from multiprocessing.managers import BaseManager
from pathlib import Path
from typing import Any

from station.batch import Batch, BatchOptions, BatchState, BatchView, BoardDetail, Phase
from station.model import BoardProgress, RunResult
from station.run.stop import OPERATOR_ABORT

__all__ = ["EngineProcess", "RemoteBatch"]

log = logging.getLogger(__name__)

#: how often the engine process looks whether the app is still there
PARENT_POLL_S = 0.5
#: what the boards' records say when the app died and the engine process saved its batches
TUI_GONE = "aborted: the TUI went away without finishing the batch"

_batches: list[Batch] = []
"""The engine process's batches (only ever filled there)."""


def _new_batch(options: BatchOptions, operator: str, lot: str, number: int) -> Batch:
    batch = Batch(options, operator, lot, number=number)
    _batches.append(batch)
    return batch


class _Manager(BaseManager):
    """The engine process's server: one registered type, the batch."""


_Manager.register("Batch", callable=_new_batch)


def _engine_main(parent: int, log_path: str | None) -> None:
    """Initializer of the engine process: its own session, no terminal signals, a log
    file, and the watch on the app."""
    os.setsid()  # a signal sent to the terminal's process group no longer reaches us
    for sig in (signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    if log_path:
        from station.tui.logfile import log_to_file

        log_to_file(Path(log_path))
        # nothing of ours may write on the operator's screen: stray output goes to the log
        try:
            fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except OSError:
            fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
    threading.Thread(target=_watch_parent, args=(parent,), name="watch-app", daemon=True).start()


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    log.warning("the TUI went away without finishing: aborting and saving its batches")
    for batch in list(_batches):
        if batch.phase not in (Phase.FINISHED, Phase.FAILED):
            try:
                batch.abort(TUI_GONE)
                batch.finish(abort=True)
            except Exception:  # noqa: BLE001 - the next batch must still be saved
                log.exception("finishing batch %d after the TUI went away", batch.number)
    os._exit(4)


class EngineProcess:
    """The engine's process for one TUI session: start it once, make batches in it."""

    def __init__(self, log_path: Path | None = None) -> None:
        self._manager = _Manager(ctx=get_context("spawn"))
        self._log_path = str(log_path) if log_path is not None else None
        self._started = False

    def start(self) -> EngineProcess:
        self._manager.start(_engine_main, (os.getpid(), self._log_path))
        self._started = True
        return self

    def batch(self, options: BatchOptions, operator: str, lot: str, number: int) -> RemoteBatch:
        if not self._started:
            self.start()
        proxy = self._manager.Batch(options, operator, lot, number)  # type: ignore[attr-defined]
        return RemoteBatch(proxy, number)

    def stop(self) -> None:
        if self._started:
            self._started = False
            self._manager.shutdown()


class RemoteBatch:
    """A batch in the engine process, as the app uses a `Batch`: the same calls, and the
    attributes it reads (phase, error, run, notes, ...) from one `state()` round trip."""

    def __init__(self, proxy: Any, number: int) -> None:
        self._proxy = proxy
        self.number = number
        self._state = BatchState(Phase.NEW, "", False, False, (), (), None)

    def _refresh(self) -> BatchState:
        state: BatchState = self._proxy.state()
        self._state = state
        return state

    # -- what the app reads ------------------------------------------------------------
    @property
    def phase(self) -> Phase:
        return self._refresh().phase

    @property
    def error(self) -> str:
        return self._refresh().error

    @property
    def engine(self) -> object | None:
        """Truthy once the engine runs (the app only asks whether there is one)."""
        return True if self._refresh().has_engine else None

    @property
    def aborting(self) -> bool:
        return self._refresh().aborting

    @property
    def notes(self) -> list[str]:
        return list(self._refresh().notes)

    @property
    def end_notes(self) -> list[str]:
        return list(self._refresh().end_notes)

    @property
    def run(self) -> RunResult | None:
        return self._refresh().run

    # -- what the app calls --------------------------------------------------------------
    def start(self) -> None:
        self._proxy.start()

    def finish(self, abort: bool = False, timeout_s: float = 60.0) -> RunResult | None:
        run: RunResult | None = self._proxy.finish(abort, timeout_s)
        return run

    def finishing(self) -> None:
        self._proxy.finishing()

    def settle(self) -> Phase:
        phase: Phase = self._proxy.settle()
        return phase

    def should_finish(self) -> bool:
        return bool(self._proxy.should_finish())

    def view(self) -> BatchView:
        view: BatchView = self._proxy.view()
        return view

    def snapshot(self) -> list[BoardProgress]:
        boards: list[BoardProgress] = self._proxy.snapshot()
        return boards

    def detail(self, index: int) -> BoardDetail | None:
        detail: BoardDetail | None = self._proxy.detail(index)
        return detail

    def retry(self, index: int) -> bool:
        return bool(self._proxy.retry(index))

    def abort_board(self, index: int) -> None:
        self._proxy.abort_board(index)

    def abort(self, reason: str = OPERATOR_ABORT) -> None:
        self._proxy.abort(reason)

    def record_event(self, level: str, message: str) -> None:
        self._proxy.record_event(level, message)
