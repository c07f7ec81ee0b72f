"""The operator's terminal UI (`station tui`): a Textual app over the batch the CLI runs too.

Layout: `widgets` (render plain data), `screens` (table, detail, summary, dialogs),
`app` (timers, actions, what each message means), `keys` (which key may act now),
`messages` (the thread workers' blocking work and what they post), `stopping` (the stop
signals and the hang-up), `prefs` (the start dialog's remembered answers), `app.tcss`
(every colour and size). A batch itself is station.batch.Batch.
"""

from __future__ import annotations

from station.tui.app import StationApp, run_tui
from station.tui.prefs import Prefs

__all__ = ["Prefs", "StationApp", "run_tui"]
