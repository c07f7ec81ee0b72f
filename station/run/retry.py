"""A board that ended ERROR for the station's own trouble is run again, on its own, once.

Why: a board whose data the station could not prove whole (`[integrity]`: samples its
sockets lost, windows a starved reader cut short, a simulator that fell behind) has
told nothing about its sensor, so it is neither scrapped nor left for an operator
who may not be watching: it is retried, up to `integrity.retries` times, while a retry
can still collect. That is a driven chamber that accepts the retry (its plan sweeps
again for the board, or it refuses with its reason), or a programmed sweep with at
least as much left as the first attempt collected over. Anything else (a chamber the
station does not drive, whose program it cannot see) is left to the operator, with the
reason in the log. Every attempt's result is kept: the record's history holds the
first, its results the last, and the log says why the retry ran.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Protocol

from station.config import Config
from station.model import BoardResult, Outcome
from station.run.recorder import Recorder
from station.run.runner import BoardRunner

__all__ = ["AutoRetry", "RetryHost", "sweep_left"]

#: real seconds to wait for a finished board's thread to end before its retry starts
JOIN_S = 10.0


class RetryHost(Protocol):
    """The engine as its automatic retries use it (station/run/engine.py)."""

    config: Config
    runners: list[BoardRunner]
    abort_event: threading.Event
    recorder: Recorder

    @property
    def sweep_end_s(self) -> float | None: ...

    @property
    def chamber_driven(self) -> bool: ...

    def retry_board(self, index: int, keep_points: bool | None = None,
                    why: str = "retry requested by operator") -> bool: ...

    def check_finished(self) -> None: ...


def sweep_left(runner: BoardRunner, sweep_end_s: float) -> str:
    """'' when a programmed sweep has at least as much left (board time) as this board's
    first attempt collected its points over; else why a retry could not collect again."""
    pts = sorted(runner.points(), key=lambda p: p.t_us)
    latest = runner.collector.latest()
    now_s = latest[0] if latest is not None else (pts[-1].t_us / 1e6 if pts else 0.0)
    used_s = (pts[-1].t_us - pts[0].t_us) / 1e6 if len(pts) > 1 else 0.0
    left_s = sweep_end_s - now_s
    if left_s < max(used_s, 1.0):
        return (f"the chamber sweep has {max(0.0, left_s):.0f} s left (board time), the first"
                f" attempt collected over {used_s:.0f} s")
    return ""


class AutoRetry:
    """The engine's automatic retries: which board is owed one, and which are under way."""

    def __init__(self, engine: RetryHost) -> None:
        self._engine = engine
        self._lock = threading.Lock()
        self._used: dict[int, int] = {}
        self._pending: set[int] = set()

    @property
    def pending(self) -> Sequence[int]:
        """Boards whose retry is decided but not started yet (the batch is not done)."""
        with self._lock:
            return sorted(self._pending)

    def used(self, index: int) -> int:
        with self._lock:
            return self._used.get(index, 0)

    def finished(self, index: int, result: BoardResult) -> bool:
        """A board ended: True when it is retried on its own (called in its runner thread)."""
        e = self._engine
        runner = e.runners[index]
        if result.outcome != Outcome.ERROR or not runner.host_fault or e.abort_event.is_set():
            return False
        limit = e.config.integrity.retries
        used = self.used(index)
        if used >= limit:
            if limit:
                e.recorder.event(index, "warning", f"no automatic retry left: {used} of"
                                 f" integrity.retries = {limit} used; retry by hand")
            return False
        refused = self._cannot_collect(runner)
        if refused:
            e.recorder.event(index, "warning", f"no automatic retry: {refused}; retry by hand")
            return False
        with self._lock:
            self._used[index] = used + 1
            self._pending.add(index)
        why = (f"automatic retry {used + 1} of {limit} (integrity.retries): the station's data"
               f" was not whole: {result.reasons[0] if result.reasons else 'ERROR'}")
        threading.Thread(target=self._retry, args=(index, runner, why),
                         name=f"retry {index}", daemon=True).start()
        return True

    def _cannot_collect(self, runner: BoardRunner) -> str:
        e = self._engine
        if e.chamber_driven:
            return ""  # the drive accepts it (its plan sweeps for the board) or says why not
        if e.sweep_end_s is None:
            return "no programmed sweep and no driven chamber: whether the chamber sweeps again is unknown"
        return sweep_left(runner, e.sweep_end_s)

    def _retry(self, index: int, old: BoardRunner, why: str) -> None:
        e = self._engine
        started = False
        try:
            if old.thread is not None and old.thread is not threading.current_thread():
                old.thread.join(JOIN_S)
            # a retry from zero: the points of data that was not whole are not kept
            started = not e.abort_event.is_set() and e.retry_board(index, keep_points=False, why=why)
        finally:
            with self._lock:
                self._pending.discard(index)
            if not started:
                e.check_finished()
