"""A batch's plain data: what it is asked to calibrate and what a front end reads of it.

Frozen dataclasses only (no live object), so the TUI's engine process can send them
whole in one round trip (station/tui/engine_process.py) and tests can compare them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

from station.chamber.drive import DriveView
from station.config import Config
from station.model import BoardProgress, Outcome, RunResult, Target

__all__ = ["BatchOptions", "BatchState", "BatchView", "Counts", "Phase"]


@dataclass(frozen=True)
class BatchOptions:
    """What a batch is asked to calibrate; the same for every batch of a TUI session."""

    config: Config
    targets: tuple[Target, ...] = ()
    simulate: int = 0
    simulate_can: int = 0
    seed: int = 1
    faults: str = ""
    replay: str = ""
    force: bool = False
    db: str | None = None
    resume: str | bool | None = None
    """Continue an interrupted run: its id, or True for the latest unfinished one."""
    config_file: str | None = None
    """The configuration file `config` came from; None: the defaults (a resume then uses the
    configuration the interrupted run recorded)."""
    chamber: str = ""
    """The chamber the station drives (a URL, docs/chamber.md); empty: `[chamber] url`."""
    simulate_chamber: str = ""
    """`modbus` or `text`: the simulated fleet serves a chamber and the station drives it
    through that protocol (the boards then follow its air, not the fixed profile)."""
    firmware: str = "python"
    """Simulated boards: "python" (the reference) or "c" (the C firmware core)."""
    simulate_qemu: int = 0
    """Emulated Cortex-M4 boards (the C firmware image in QEMU), on their own."""
    qemu_machine: str = "mps2-an386"
    """The QEMU machine of those boards: mps2-an386 or netduinoplus2 (the STM32F405 port)."""
    ui: bool = False
    """A TUI shows the batch: the host budget counts its cost per board (station/run/budget.py)."""

    @property
    def simulated(self) -> bool:
        return bool(self.simulate or self.simulate_can or self.simulate_qemu)


class Phase(StrEnum):
    """Where a batch is; a front end decides what its keys do from this."""

    NEW = "new"
    STARTING = "starting"
    RUNNING = "running"
    WAITING = "waiting"
    """Every board is done and at least one did not pass: retry or finish."""
    FINISHING = "finishing"
    FINISHED = "finished"
    FAILED = "failed"
    """The batch could not start (fleet, ports, database, secret)."""


@dataclass(frozen=True)
class Counts:
    passed: int = 0
    failed: int = 0
    error: int = 0
    aborted: int = 0
    running: int = 0

    @classmethod
    def of(cls, boards: Sequence[BoardProgress]) -> Counts:
        def n(o: Outcome) -> int:
            return sum(1 for b in boards if b.outcome == o)

        return cls(n(Outcome.PASS), n(Outcome.FAIL), n(Outcome.ERROR), n(Outcome.ABORTED),
                   sum(1 for b in boards if b.outcome is None))


@dataclass(frozen=True)
class BatchView:
    """What the main screen shows, copied out in one go so a frame is consistent."""

    phase: Phase
    number: int
    run_id: str
    operator: str
    lot: str
    elapsed_s: float
    chamber_c: float | None
    boards: tuple[BoardProgress, ...]
    counts: Counts
    aborting: bool = False
    error: str = ""
    plan: str = ""
    """The link plan in one line (station/run/budget.py Plan.summary)."""
    chamber: DriveView | None = None
    """The chamber line: URL, setpoint, air, phase, time left and why the station waits."""


@dataclass(frozen=True)
class BatchState:
    """The plain facts of a batch a front end reads between its calls, in one copy (what a
    client in another process asks for in one round trip, station/tui/engine_process.py)."""

    phase: Phase
    error: str
    has_engine: bool
    aborting: bool
    notes: tuple[str, ...]
    end_notes: tuple[str, ...]
    run: RunResult | None
