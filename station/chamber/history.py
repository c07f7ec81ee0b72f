"""What the drive knows of each board: its latest readings, kept across the plan's steps.

Why apart from the drive: the soak test judges a board on a history of its windows (board
time, temperature), and the run hands the drive only the latest window each step. Keeping
that history, and starting it afresh when a board's clock goes backwards (it rebooted), is a
concern of its own that the drive's thread and its re-arm both use.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from .plan import PlanBoard

__all__ = ["READINGS", "BoardHistory", "BoardReading", "board_air"]

#: Readings kept per board for the soak test (more than a soak window at any rate).
READINGS = 600


@dataclass(frozen=True)
class BoardReading:
    """What the run tells the drive of one board on each step."""

    index: int
    collecting: bool
    temps: tuple[float, ...]
    """Its accepted points' temperatures, in order."""
    latest: tuple[float, float] | None
    """(board time s, temperature) of its latest window, None before the first."""


class BoardHistory:
    """Every board's recent windows, turned with each step's readings into plan boards."""

    def __init__(self, keep: int = READINGS) -> None:
        self._keep = keep
        self._readings: dict[int, deque[tuple[float, float]]] = {}

    def clear(self) -> None:
        """Forget every board (a re-armed plan begins anew)."""
        self._readings.clear()

    def step(self, readings: Iterable[BoardReading]) -> list[PlanBoard]:
        """Add each board's latest window (once) and give the planner's view of the boards."""
        out: list[PlanBoard] = []
        for r in readings:
            hist = self._readings.setdefault(r.index, deque(maxlen=self._keep))
            if r.latest is not None and (not hist or r.latest[0] > hist[-1][0]):
                hist.append(r.latest)
            elif r.latest is not None and hist and r.latest[0] < hist[-1][0]:
                hist.clear()  # the board restarted its clock (a reboot): a new history
                hist.append(r.latest)
            out.append(PlanBoard(r.index, r.collecting, r.temps, tuple(hist)))
        return out


def board_air(boards: Sequence[PlanBoard]) -> float | None:
    """Manual mode before the operator's air is known: the boards' own mean temperature."""
    temps = [b.readings[-1][1] for b in boards if b.readings]
    return sum(temps) / len(temps) if temps else None
