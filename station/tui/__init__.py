"""The operator's terminal UI (`station tui`): a Textual app over the run engine.

Layout: `session` (one batch as blocking start/finish steps, no UI), `widgets`
(render plain data), `screens` (table, detail, summary, dialogs), `app` (keys,
timers, workers), `app.tcss` (every colour and size).
"""

from __future__ import annotations

from station.batch import Batch, BatchOptions, Prefs
from station.tui.app import StationApp, run_tui

__all__ = ["Batch", "BatchOptions", "Prefs", "StationApp", "run_tui"]
