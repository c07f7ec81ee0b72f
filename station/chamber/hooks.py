"""The drive's calls out of the chamber loop: events for the record and the front end, and
the fault that ends the boards.

Why apart from the drive: both are someone else's code (the batch's recorder, the engine's
collectors, a front end) called from the drive's own thread, and a bug in one must never
keep the drive from stepping its plan or from leaving the chamber safe. One place logs
each event and shields the drive from what the hooks raise.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

__all__ = ["DriveHooks", "EventHook", "FaultHook"]

log = logging.getLogger(__name__)

EventHook = Callable[[str, str], None]
"""(level, message): ``info``, ``warning`` or ``error``."""
FaultHook = Callable[[str], None]
"""The reason the chamber cannot be trusted: every board ends ERROR with it."""


class DriveHooks:
    """``on_event`` and ``on_fault`` (either may be None), logged and never raising."""

    def __init__(self, on_event: EventHook | None = None,
                 on_fault: FaultHook | None = None) -> None:
        self._on_event = on_event
        self._on_fault = on_fault

    def event(self, level: str, message: str) -> None:
        """Log the event and tell the hook."""
        log.log(logging.WARNING if level != "info" else logging.INFO, "%s", message)
        if self._on_event is not None:
            try:
                self._on_event(level, message)
            except Exception:  # noqa: BLE001 - a front end's hook must not stop the chamber's drive
                log.exception("chamber drive event hook failed")

    def fault(self, reason: str) -> None:
        """Tell the run the chamber is faulty."""
        if self._on_fault is not None:
            try:
                self._on_fault(reason)
            except Exception:  # a hook's bug must not keep the chamber from being made safe
                log.exception("chamber drive fault hook failed")
