"""A run's writes to its record sink, made safe for the board threads that call them.

Why a layer between the engine and the store: a board thread must never die
because the database could not be written. The store has already spooled the
write when it raises RecordError (nothing is lost), or, for a JournalConflict,
refused only the points that contradict the journal (the other boards' points of
that write are kept), so here the failure is counted, logged and shown to the
operator, and the run goes on.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence

from firmware_protocol.services import Identity
from station.errors import RecordError
from station.model import BoardResult, NvmOutcome, Point, RunInfo, Step, Target
from station.store import RecordSink

__all__ = ["Recorder"]

log = logging.getLogger(__name__)

EventHook = Callable[[int | None, str, str], None]
"""(board or None, level, message): a front end's view of the run's log."""


class Recorder:
    """Every write of one run; `errors` lists the ones the sink refused (and spooled)."""

    def __init__(self, sink: RecordSink | None, run_id: str, on_event: EventHook | None = None) -> None:
        self.sink = sink
        self.run_id = run_id
        self.on_event = on_event
        self.errors: list[str] = []
        self._lock = threading.Lock()

    def _safe(self, what: str, fn: Callable[[RecordSink], None]) -> None:
        sink = self.sink
        if sink is None:
            return
        try:
            fn(sink)
        except RecordError as exc:
            # the store spooled it; keep going and tell the operator
            with self._lock:
                self.errors.append(f"{what}: {exc}")
            log.error("record store: %s: %s", what, exc)

    def start(self, info: RunInfo) -> None:
        self._safe("run", lambda s: s.start_run(info))

    def event(self, board: int | None, level: str, message: str) -> None:
        self._safe("event", lambda s: s.log_event(self.run_id, board, level, message))
        if self.on_event is not None:
            self.on_event(board, level, message)

    def step(self, board: int, step: Step) -> None:
        self._safe("step", lambda s: s.set_step(self.run_id, board, step.value))

    def board(self, board: int, target: Target, identity: Identity) -> None:
        self._safe("board", lambda s: s.add_board(
            self.run_id, board, target.label, target.transport.value, identity.uid.hex(),
            identity.serial, ".".join(str(v) for v in identity.fw_version),
        ))

    def points(self, points: Sequence[Point]) -> None:
        if points:
            pts = list(points)
            self._safe("points", lambda s: s.journal_points(self.run_id, pts))

    def nvm(self, board: int, outcome: NvmOutcome) -> None:
        self._safe("nvm", lambda s: s.save_nvm(self.run_id, board, outcome))

    def result(self, result: BoardResult) -> None:
        self._safe("result", lambda s: s.save_result(self.run_id, result))

    def end(self, ended_iso: str, aborted: bool) -> None:
        self._safe("end", lambda s: s.end_run(self.run_id, ended_iso, aborted))
