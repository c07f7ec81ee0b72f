"""Records: the station's own journal (SQLite) behind the interface the run writes through.

The run depends only on :class:`RecordSink` (what it writes) and resume on
:class:`RecordSource` (what it reads back), so a test can hand the engine an
in-memory recorder, and the factory's central store can be fed from the same
operations without the engine knowing it exists.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol

from station.model import BoardResult, NvmOutcome, Point, RunInfo, RunResult
from station.store.sqlite import SCHEMA_VERSION, RecordStore

__all__ = ["SCHEMA_VERSION", "RecordSink", "RecordSource", "RecordStore"]


class RecordSink(Protocol):
    """What a run writes, each call durable when it returns (or spooled and RecordError)."""

    def start_run(self, info: RunInfo) -> None: ...

    def add_board(self, run_id: str, board: int, port: str, transport: str,
                  uid: str | None = None, serial: str | None = None,
                  firmware: str | None = None) -> None: ...

    def journal_points(self, run_id: str, points: Sequence[Point]) -> None: ...

    def set_step(self, run_id: str, board: int, step: str, detail: str = "") -> None: ...

    def log_event(self, run_id: str, board: int | None, level: str, message: str) -> None: ...

    def save_nvm(self, run_id: str, board: int, nvm: NvmOutcome) -> None: ...

    def save_result(self, run_id: str, result: BoardResult) -> None: ...

    def end_run(self, run_id: str, ended_iso: str, aborted: bool = False) -> None: ...

    def set_paths(self, run_id: str, paths: Mapping[str, str]) -> None: ...


class RecordSource(Protocol):
    """What resume and reports read back."""

    def unfinished_runs(self) -> list[str]: ...

    def runs(self) -> list[RunInfo]: ...

    def load_run(self, run_id: str, include_pending: bool = False) -> RunResult: ...

    def load_points(self, run_id: str, board: int, attempt: int | None = None) -> list[Point]:
        """The board's latest attempt (what a resume continues), or the attempt named."""

    def load_steps(self, run_id: str) -> dict[int, str]: ...

    def load_nvm(self, run_id: str, board: int) -> NvmOutcome | None: ...
