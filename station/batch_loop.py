"""A batch run from start to end in one blocking call, under the stop signals: what the CLI
and the Python API do (the TUI drives the two halves itself, in workers).

Why apart from :class:`~station.batch.Batch`: the batch is the same for every front end;
waiting in the calling thread, reporting progress and turning SIGINT, SIGTERM and SIGHUP
into one safe abort (station/run/stop.py) belong to a front end that blocks. It reaches
the batch only through what :class:`LoopBatch` names.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from station.batch_parts import BatchEngine
from station.config import Config
from station.model import BoardProgress, RunResult
from station.run.stop import SafeStop, signal_reason, stop_message

__all__ = ["LoopBatch", "run_to_end"]


class LoopBatch(Protocol):
    """What the loop uses of a batch."""

    @property
    def engine(self) -> BatchEngine | None: ...

    @property
    def config(self) -> Config: ...

    def start(self) -> None: ...

    def finish(self, abort: bool = False, timeout_s: float = 60.0) -> RunResult | None: ...

    def abort(self, reason: str = ...) -> None: ...

    def snapshot(self) -> list[BoardProgress]: ...

    def record_event(self, level: str, message: str) -> None: ...


def run_to_end(batch: LoopBatch, progress: Callable[[list[BoardProgress]], None] | None = None,
               interval: float = 0.5,
               engine_ready: Callable[[BatchEngine], None] | None = None,
               say: Callable[[str], None] | None = None) -> RunResult:
    """Start, wait for every board (calling `progress` every `interval` s), finish.

    SIGINT, SIGTERM and SIGHUP abort: every board stops at its next step boundary, a board
    inside the NVM transaction finishes proving its write first (bounded by timeouts), and
    the run is recorded as aborted. `say` gets what the station tells the operator about
    it; a second signal is answered, not obeyed.
    """

    def on_stop(sig: int, count: int) -> None:
        batch.abort(signal_reason(sig))  # the boards' records name the signal
        message = stop_message(sig, count, batch.snapshot())
        batch.record_event("warning", message)
        if say is not None:
            say(message)

    with SafeStop(on_stop) as stop:
        batch.start()
        engine = batch.engine
        assert engine is not None  # a start that returns has made it
        if stop.requested.is_set() and stop.last is not None:
            engine.abort(signal_reason(stop.last))  # it came while the batch was starting
        if engine_ready is not None:
            engine_ready(engine)
        cfg = batch.config
        try:
            while not engine.wait(interval):
                if progress is not None:
                    progress(engine.snapshot())
        finally:
            if progress is not None:
                progress(engine.snapshot())
        run = batch.finish(timeout_s=cfg.timeouts.commit_s * cfg.retries.transaction + 30.0)
    assert run is not None
    return run
