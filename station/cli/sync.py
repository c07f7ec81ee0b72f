"""`station sync --db LOCAL --to postgresql://...`: send a station's records to the factory by hand.

Why a command as well as the background worker: a station that ran offline, a
database carried on a USB stick, a quality engineer who wants the records now.
It is the same sync (resumable, each record once), and it says in plain words
how many operations it sent and how many are left.

Exit codes: 0 everything sent · 1 sent, but some local rows were refused as
damaged (each named; everything else is central) · 2 usage: no such database,
a password in the URL · 3 the factory is away or refused (a newer schema): the
records stay queued locally; run it again later.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from station.central_url import check_central_url, mask_url
from station.cli.options import add_config_option
from station.config import load_config
from station.errors import ConfigError, InputError
from station.factory.sync import SyncReport, sync_once
from station.model import ExitCode
from station.store import RecordStore
from station.store.central import CentralStore
from station.store.errors import CentralUnavailableError
from station.store.outbox import Outbox

__all__ = ["register"]


def _summary(report: SyncReport) -> str:
    lines = [f"sent {report.sent:,} operation(s) to {report.url}"
             + (f" ({report.already:,} were already there)" if report.already else "")
             + f"; {report.left:,} left"]
    for r in report.refused:
        lines.append(f"refused {r.describe()}")
    if report.refused:
        lines.append(f"{len(report.refused)} damaged row(s) were not sent and stay in the local database"
                     " (table sync_refused); everything else was sent")
    elif report.refused_before:
        lines.append(f"({report.refused_before} row(s) refused by earlier syncs: table sync_refused)")
    return "\n".join(lines)


def _cmd(args: argparse.Namespace) -> int:
    url = args.to or (load_config(args.config).records.central if args.config else "")
    if not url:
        raise ConfigError("sync: give --to postgresql://[user@]host[:port]/database"
                          " (or --config with [records] central)")
    check_central_url(url, "--to")
    db = Path(args.db)
    if not db.is_file():
        raise InputError(f"{db}: no such database")
    RecordStore(db).close()  # brings an older station database to the current schema (queues its history)
    with Outbox(db) as outbox:
        try:
            central = CentralStore(url, connect_timeout_s=args.timeout)
        except CentralUnavailableError as exc:
            waiting = outbox.pending_after(outbox.position_for_url(mask_url(url)))
            sys.stderr.write(f"station sync: the factory database is not reachable: {exc}\n"
                             f"{waiting:,} operation(s) wait in {db}; nothing is lost: run station sync"
                             " again when the server is back\n")
            return int(ExitCode.STATION)
        with central:
            report = sync_once(outbox, central, batch=args.batch)
    sys.stdout.write(_summary(report) + "\n")
    if report.error:
        sys.stderr.write(f"station sync: stopped: {report.error}\n{report.left:,} operation(s) wait in {db};"
                         " run station sync again when the server is back\n")
        return int(ExitCode.STATION)
    return int(ExitCode.FAIL) if report.refused else int(ExitCode.OK)


def register(sub: Any) -> None:
    p = sub.add_parser("sync", help="send a station database's records to the factory's PostgreSQL")
    p.add_argument("--db", required=True, metavar="LOCAL", help="the station's SQLite database")
    p.add_argument("--to", default=None, metavar="URL",
                   help="postgresql://[user@]host[:port]/database, no password (PGPASSWORD,"
                        " ~/.pgpass or PGSERVICE hold it); default: [records] central of --config")
    add_config_option(p)
    p.add_argument("--batch", type=int, default=500, help="operations per central transaction")
    p.add_argument("--timeout", type=float, default=5.0, help="connection timeout, seconds")
    p.set_defaults(func=_cmd)
