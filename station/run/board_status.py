"""The runner's half of what the operator sees of one board, behind its own lock.

Why apart from the runner: the runner thread writes it at every step while front ends
(the CLI's progress line, the TUI's table, a detail screen) read it from other threads
several times a second. One small object that owns the lock, the step (checked against
:mod:`station.run.steps`'s table on every move) and the board's log keeps those reads
consistent and the runner free of locking detail. The collector holds the other half
(temperature, coverage); :meth:`BoardStatus.progress` joins the two.
"""

from __future__ import annotations

import dataclasses
import threading

from station.model import BoardProgress, Outcome, Step
from station.run import steps
from station.run.collect import CollectView

__all__ = ["BoardStatus"]

#: log lines a board keeps; the operator's view shows the last LOG_SHOWN of them
LOG_KEPT = 200
LOG_SHOWN = 50


@dataclasses.dataclass
class _Status:
    port: str
    step: Step = Step.PENDING
    serial: str = ""
    uid: str = ""
    residual: float | None = None
    outcome: Outcome | None = None
    reason: str = ""
    marginal: bool = False
    attempt: int = 1
    log: list[str] = dataclasses.field(default_factory=list)


class BoardStatus:
    """One board's step, identity, verdict and log as the operator sees them."""

    def __init__(self, port: str, attempt: int = 1) -> None:
        self.lock = threading.Lock()
        """Held for every read and write; the engine also copies a board's identity and NVM
        outcome under it, so a detail screen never sees half of a step's update."""
        self._s = _Status(port=port, attempt=attempt)

    @property
    def step(self) -> Step:
        with self.lock:
            return self._s.step

    @property
    def attempt(self) -> int:
        with self.lock:
            return self._s.attempt

    def move(self, step: Step) -> None:
        """Move to `step`; raises StepError when the table does not allow it."""
        with self.lock:
            steps.check_transition(self._s.step, step)
            self._s.step = step

    def log(self, line: str) -> None:
        with self.lock:
            self._s.log.append(line)
            del self._s.log[:-LOG_KEPT]

    def set_attempt(self, attempt: int) -> None:
        with self.lock:
            self._s.attempt = attempt

    def identified(self, serial: str, uid_hex: str) -> None:
        with self.lock:
            self._s.serial, self._s.uid = serial, uid_hex

    def moved_to(self, port: str) -> None:
        with self.lock:
            self._s.port = port

    def judged(self, marginal: bool, residual: float | None) -> None:
        with self.lock:
            self._s.marginal, self._s.residual = marginal, residual

    def done(self, outcome: Outcome, reason: str) -> None:
        with self.lock:
            self._s.outcome, self._s.reason, self._s.step = outcome, reason, Step.DONE

    def progress(self, board: int, transport: str, v: CollectView) -> BoardProgress:
        """This half copied under the lock, joined to the collector's view `v`."""
        with self.lock:
            s = dataclasses.replace(self._s, log=list(self._s.log[-LOG_SHOWN:]))
        return BoardProgress(
            board=board, port=s.port, transport=transport, step=s.step,
            serial=s.serial, uid=s.uid, temperature=v.temperature, n_low=v.n_low,
            n_high=v.n_high, span_low=v.span_low, span_high=v.span_high, coverage=v.coverage,
            rejected=v.rejected, residual=s.residual, outcome=s.outcome, reason=s.reason,
            marginal=s.marginal, attempt=s.attempt, log=s.log,
        )
