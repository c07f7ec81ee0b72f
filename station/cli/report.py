"""``station report``: show a recorded run as a table, JSON or CSV, from the database alone.

Why from the database and read-only: a report is what an engineer runs days
later, or while a run is still going, to answer "what happened to serial X";
it must work without the station's config or the exports, and it must never
change (or create) the record it reads. Boards that have no result yet (a run
in progress or one that crashed) are listed as aborted with their last step, so
every board that sat in the fixture appears.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from station.errors import InputError, RecordError
from station.model import BoardResult, RunResult
from station.outputs.exports import csv_text, json_text
from station.store import RecordStore

__all__ = ["register", "format_table", "cmd_report"]


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("report", help="show a recorded run (table, JSON or CSV)")
    p.add_argument("--db", required=True, metavar="PATH", help="the station's SQLite database")
    p.add_argument("--run", metavar="ID", default=None, help="run id (default: the latest run)")
    p.add_argument("--serial", metavar="SN", default=None, help="only the board with this serial")
    p.add_argument(
        "--format",
        choices=("table", "json", "csv"),
        default="table",
        help="table (default): one line per board; json/csv: the export documents",
    )
    p.set_defaults(func=cmd_report)


def _rms(b: BoardResult, sensor: str) -> str:
    s = b.sensors.get(sensor)
    if s is None or s.residual_rms is None:
        return "-"
    return f"{s.residual_rms:.3g}"


def _nvm(b: BoardResult) -> str:
    if not b.nvm.written:
        return "not written"
    seq = "-" if b.nvm.sequence is None else str(b.nvm.sequence)
    return f"{'verified' if b.nvm.verified else 'UNVERIFIED'} seq {seq}"


def format_table(run: RunResult) -> str:
    """A header line for the run and one aligned line per board."""
    i = run.info
    state = "aborted" if run.aborted else ("ended " + i.ended if i.ended else "not ended")
    head = (
        f"run {i.run_id}  station {i.station_id}  lot {i.lot or '-'}  operator {i.operator or '-'}"
        f"  started {i.started}  {state}  software {i.software_version} ({i.git_describe})"
    )
    cols = (
        "board",
        "serial",
        "uid",
        "transport",
        "outcome",
        "gyro rms",
        "accel rms",
        "nvm",
        "reason",
    )
    rows = [
        (
            str(b.board),
            b.serial or "-",
            b.uid or "-",
            b.transport,
            b.outcome.value + ("*" if b.marginal else ""),
            _rms(b, "gyro"),
            _rms(b, "accel"),
            _nvm(b),
            b.reasons[0] if b.reasons else "",
        )
        for b in run.boards
    ]
    widths = [
        max(len(c), *(len(r[k]) for r in rows)) if rows else len(c) for k, c in enumerate(cols)
    ]
    lines = [head, "  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)).rstrip()]
    for r in rows:
        lines.append("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip())
    if any(b.marginal for b in run.boards):
        lines.append("* marginal: passed, but a metric is close to its limit")
    return "\n".join(lines) + "\n"


def load_report(db: str, run_id: str | None, serial: str | None) -> RunResult:
    """The run to report, filtered; every "not found" is an InputError naming what exists."""
    path = Path(db)
    if not path.is_file():
        raise InputError(f"{db}: no such database")
    try:
        store = RecordStore(path, readonly=True)
    except RecordError as exc:
        raise InputError(f"{db}: cannot read as a station database: {exc}") from None
    try:
        infos = store.runs()
        if not infos:
            raise InputError(f"{db}: no runs recorded")
        if run_id is None:
            run_id = infos[-1].run_id
        try:
            run = store.load_run(run_id, include_pending=True)
        except KeyError:
            known = ", ".join(i.run_id for i in infos[-10:])
            raise InputError(f"{db}: no run '{run_id}' (latest runs: {known})") from None
    except RecordError as exc:
        raise InputError(f"{db}: cannot read run: {exc}") from None
    finally:
        store.close()
    if serial is not None:
        boards = tuple(b for b in run.boards if b.serial == serial)
        if not boards:
            known = ", ".join(b.serial or f"#{b.board}" for b in run.boards) or "none"
            raise InputError(
                f"run {run.info.run_id}: no board with serial '{serial}' (boards: {known})"
            )
        run = replace(run, boards=boards)
    return run


def cmd_report(args: argparse.Namespace) -> int:
    run = load_report(args.db, args.run, args.serial)
    if args.format == "json":
        sys.stdout.write(json_text(run))
    elif args.format == "csv":
        sys.stdout.write(csv_text(run))
    else:
        sys.stdout.write(format_table(run))
    return 0
