"""One safe abort for every way an operator, a terminal or a service manager stops the station.

SIGINT (Ctrl-C), SIGTERM (systemd, CI runners, `kill`) and SIGHUP (the terminal
was closed) all mean the same thing: abort the batch. Boards stop at their next
step boundary; a board inside the NVM transaction finishes proving its write
(bounded by its own timeouts); the chamber is left safe, the records flushed,
the run marked aborted, the simulated fleet stopped, and the exit status is 4.

A second signal does not cut that short: an NVM write left unproven is the one
thing worse than a slow stop. It is answered with what the station still waits
for. The handlers never raise into the interrupted code, so a signal that lands
in the middle of a record write cannot tear it; they only set a flag, call the
abort and report.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterable, Sequence
from types import FrameType
from typing import Any

from station.model import BoardProgress
from station.run.steps import NVM_TRANSACTION

__all__ = ["OPERATOR_ABORT", "STOP_SIGNALS", "SafeStop", "detach_from_terminal", "in_nvm",
           "signal_reason", "stop_message"]

#: the reason an aborted board's record gives when the operator asked for the abort
OPERATOR_ABORT = "aborted by operator"

#: the signals that abort a run (SIGHUP only where the platform has it)
STOP_SIGNALS: tuple[signal.Signals, ...] = tuple(
    s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP")) if s is not None
)


def in_nvm(boards: Iterable[BoardProgress]) -> list[int]:
    """The boards still inside the NVM transaction (a write that must be proven)."""
    return [b.board for b in boards if b.outcome is None and b.step in NVM_TRANSACTION]


def _name(sig: int) -> str:
    try:
        return signal.Signals(sig).name
    except ValueError:
        return f"signal {sig}"


def signal_reason(sig: int) -> str:
    """The reason an aborted board's record gives when a signal stopped the run: a record
    that says "by operator" after systemd or a closed terminal stopped it is false."""
    return f"aborted: {_name(sig)} received"


def stop_message(sig: int, count: int, boards: Sequence[BoardProgress]) -> str:
    """What the station says when it gets a stop signal; the same words in CLI and TUI."""
    name = _name(sig)
    nvm = in_nvm(boards)
    waiting = (f"waiting for the NVM transaction of board{'s' if len(nvm) > 1 else ''} "
               f"{', '.join(map(str, nvm))} to finish its proof" if nvm else
               "no NVM transaction is under way")
    if count == 1:
        return (f"{name}: aborting the batch: boards stop at their next step, "
                f"the records are kept; {waiting}")
    return f"{name} again: still stopping safely; {waiting} (the station does not cut it short)"


class SafeStop:
    """Installs the stop handlers for the life of a batch and remembers what arrived.

    ``on_stop(signum, count)`` is called in the main thread for every signal; it
    must not block. Use as a context manager: the previous handlers come back on
    exit. Signals can only be handled in the main thread; elsewhere (a test's
    worker thread) nothing is installed and `requested` stays clear.
    """

    def __init__(self, on_stop: Callable[[int, int], None],
                 signals: Sequence[signal.Signals] = STOP_SIGNALS) -> None:
        self.on_stop = on_stop
        self.signals = tuple(signals)
        self.requested = threading.Event()
        self.count = 0
        self.last: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> SafeStop:
        if threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for s, previous in self._previous.items():
            signal.signal(s, previous)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.count += 1
        self.last = signum
        self.requested.set()
        self.on_stop(signum, self.count)


def detach_from_terminal() -> None:
    """After a hang-up: stdin, stdout and stderr point at /dev/null, so nothing that still
    writes (a last flush, a UI's writer) blocks or fails on a terminal that is gone, and an
    aborted run's exit status stays 4 (a failed flush at exit would make it 120)."""
    devnull = os.open(os.devnull, os.O_RDWR)
    try:
        for fd in (0, 1, 2):
            os.dup2(devnull, fd)
    finally:
        os.close(devnull)
