"""What the TUI's thread workers report back to the event loop, and the blocking work itself.

Why apart from the app: starting a batch (the fleet, the engine) and finishing it (waiting
for boards, writing outputs) block, so they run in thread workers, and Textual's rule is
that a thread talks to the app only by posting messages (attributes down, messages up).
These functions are that work and these messages are all it says; the app decides what
each message means for the screen and the keys.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from textual.message import Message

from station.batch import Batch
from station.model import RunResult
from station.tui.engine_process import RemoteBatch
from station.tui.prefs import Prefs

__all__ = ["AnyBatch", "BatchFinished", "BatchStartFailed", "BatchStarted", "finish_batch",
           "start_batch"]

log = logging.getLogger(__name__)

AnyBatch = Batch | RemoteBatch
"""A batch in this process, or one in the engine process (station/tui/engine_process.py)."""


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


def start_batch(batch: AnyBatch, prefs: Prefs, prefs_path: Path,
                post: Callable[[Message], object]) -> None:
    """Remember the operator and lot, start the batch; say how it went (a worker's body)."""
    try:
        prefs.save(prefs_path)
    except OSError as exc:
        log.warning("cannot remember operator and lot in %s: %s", prefs_path, exc)
    try:
        batch.start()
    except Exception as exc:  # noqa: BLE001 - shown to the operator, who can try again
        log.exception("batch %d did not start", batch.number)
        post(BatchStartFailed(batch, str(exc) or type(exc).__name__))
        return
    post(BatchStarted(batch))


def finish_batch(batch: AnyBatch, abort: bool, post: Callable[[Message], object]) -> None:
    """Finish the batch (aborting it if asked); say what came of it (a worker's body)."""
    error = ""
    run: RunResult | None = None
    try:
        run = batch.finish(abort=abort)
    except Exception as exc:  # noqa: BLE001 - the database has the results; say what failed
        log.exception("finishing batch %d", batch.number)
        error = str(exc) or type(exc).__name__
        run = batch.run
    post(BatchFinished(batch, run, error))
