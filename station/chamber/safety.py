"""The chamber's safety around a run: its safe state reached once, and whether a chamber
that faulted is healthy again.

Why apart from the drive: both are rules about the chamber, not about the plan. Every way
out of a run (its end, an abort, the drive's own crash) asks for the safe state, and the
chamber must be told once, with the outcome kept for the operator; a board retried after a
chamber fault may go on only when the chamber answers and shows no alarm.
"""

from __future__ import annotations

import threading

from station.errors_chamber import ChamberLinkError, ChamberProtocolError

from .base import Chamber, SafeOutcome
from .hooks import EventHook

__all__ = ["SafeOnce", "still_faulty"]


class SafeOnce:
    """:meth:`Chamber.safe` at most once until :meth:`reset`; the outcome is kept."""

    def __init__(self, chamber: Chamber, event: EventHook) -> None:
        self._chamber = chamber
        self._event = event
        self._lock = threading.Lock()
        self._done = False
        self._outcome: SafeOutcome | None = None

    @property
    def outcome(self) -> SafeOutcome | None:
        """What the safe state came to (None: not asked yet)."""
        return self._outcome

    def make_safe(self) -> SafeOutcome | None:
        """Put the chamber in its safe state; None if that was done already."""
        with self._lock:
            if self._done:
                return None
            self._done = True
        outcome = self._chamber.safe()
        with self._lock:
            self._outcome = outcome
        self._event("info" if outcome.ok else "error",
                    f"chamber safe state: {outcome.detail}" if outcome.ok else
                    f"chamber safe state NOT reached ({outcome.detail}): set it by hand")
        return outcome

    def reset(self) -> None:
        """A new plan begins: its end makes the chamber safe again."""
        with self._lock:
            self._done = False
            self._outcome = None


def still_faulty(chamber: Chamber) -> str:
    """Why a chamber that faulted cannot be trusted yet ('' = it answers and shows no alarm).

    A stall cannot be seen standing still: the guard's stall rule judges it afresh."""
    try:
        if not chamber.available and not chamber.reconnect():
            return f"the chamber does not answer ({chamber.last_error})"
        alarms = chamber.status().alarms
        if alarms:
            return "still in alarm: " + "; ".join(f"{a.source}: {a.text}" for a in alarms)
    except (ChamberLinkError, ChamberProtocolError) as exc:
        return f"the chamber does not answer ({exc})"
    return ""
