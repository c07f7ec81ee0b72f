"""`station tui`: the options of `calibrate`, in the operator's terminal UI."""

from __future__ import annotations

import argparse
from typing import Any

from station.cli.options import add_run_options, batch_options

__all__ = ["register"]


def _cmd(args: argparse.Namespace) -> int:
    from station.tui import run_tui  # textual is imported only when the TUI runs

    # the host budget counts the UI's cost (station/run/budget.py)
    return run_tui(batch_options(args, ui=True), operator=args.operator, lot=args.lot)


def register(sub: Any) -> None:
    p = sub.add_parser("tui", help="calibrate a batch of boards with the operator's terminal UI")
    add_run_options(p)
    p.set_defaults(func=_cmd)
