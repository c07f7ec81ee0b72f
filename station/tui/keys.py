"""Which of the operator's keys may act now: a pure rule of the batch's state.

Why apart from the app: the footer shows only the keys that can do something, and the same
rule guards every action, so it must be one table of the batch's phase, the selected
board's outcome and whether a dialog is open; as a function of plain values it is read
(and tested) without a running app. The app asks :func:`allowed` from Textual's
``check_action`` and refreshes the footer only when :class:`KeyState` changes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from textual.binding import Binding, BindingType

from station.batch_view import Phase
from station.model import BoardProgress, Outcome

__all__ = ["ACTIONS", "BINDINGS", "KeyBatch", "KeyState", "Selected", "allowed",
           "selected_board"]

BINDINGS: list[BindingType] = [
    Binding("s", "start", "Start"),
    Binding("n", "next_batch", "Next batch"),
    Binding("enter", "open_detail", "Detail", show=False),
    Binding("r", "retry", "Retry"),
    Binding("x", "skip", "Skip board"),
    Binding("f", "finish", "Finish"),
    Binding("a", "abort_all", "Abort all"),
    Binding("ctrl+c", "interrupt", "Abort all", show=False, priority=True),
    Binding("q", "quit_station", "Quit"),
]
ACTIONS = frozenset(b.action for b in BINDINGS if isinstance(b, Binding))
"""The actions the rule decides; any other action is always allowed."""

Selected = Callable[[], "tuple[bool, Outcome | None]"]
"""(a board is selected, its outcome), asked only for the keys that act on one board."""


class KeyBatch(Protocol):
    """What the rule reads of a batch; each read may be a round trip to the engine process,
    so the rule reads only what the action needs."""

    @property
    def phase(self) -> Phase: ...

    @property
    def aborting(self) -> bool: ...

    @property
    def engine(self) -> object | None: ...

    def snapshot(self) -> Sequence[BoardProgress]: ...


@dataclass(frozen=True)
class KeyState:
    """What the footer depends on; bindings are refreshed only when it changes (no flicker)."""

    phase: Phase | None
    aborting: bool
    selected_done: bool | None
    screen: str

    @classmethod
    def of(cls, batch: KeyBatch | None, selected: Selected, screen: object) -> KeyState:
        is_selected, outcome = selected()
        return cls(batch.phase if batch else None, batch.aborting if batch else False,
                   (outcome is not None) if is_selected else None, type(screen).__name__)


def selected_board(batch: KeyBatch | None, index: int | None) -> tuple[bool, Outcome | None]:
    """(board ``index`` is one of the batch's, its outcome); (False, None) for no board."""
    if index is None or batch is None:
        return False, None
    board = next((b for b in batch.snapshot() if b.board == index), None)
    return board is not None, board.outcome if board else None


def allowed(action: str, batch: KeyBatch | None, *, finishing: bool, modal: bool,
            selected: Selected) -> bool | None:
    """True: the key acts; False: hidden; None: shown but disabled (nothing selected that
    it could act on)."""
    if action not in ACTIONS:
        return True
    if modal:
        return False
    phase = batch.phase if batch is not None else None
    live = phase in (Phase.RUNNING, Phase.WAITING)
    if action == "start":
        return phase in (None, Phase.FAILED) and not finishing
    if action == "next_batch":
        return phase == Phase.FINISHED and not finishing
    if action == "open_detail":
        return batch is not None and batch.engine is not None
    if action in ("retry", "skip"):
        if not live:
            return False
        is_selected, outcome = selected()
        if not is_selected:
            return None
        if action == "retry":
            return outcome in (Outcome.FAIL, Outcome.ERROR, Outcome.ABORTED) or None
        return outcome is None and phase == Phase.RUNNING or None
    if action == "finish":
        return phase == Phase.WAITING and not finishing
    if action == "abort_all":
        return (phase == Phase.RUNNING and not batch.aborting) if batch is not None else False
    return True
