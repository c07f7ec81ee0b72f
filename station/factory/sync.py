"""Sync: a station's outbox to the factory's PostgreSQL, resumable anywhere, each record once.

Why this order -- read after the acknowledged position, apply and commit
centrally, then advance the local position: a sync interrupted at any instant
(the server stops, the network drops, the station is killed) either never
committed the batch (it is sent again) or committed it without the station
hearing (it is sent again, and the central ``applied_ops`` table, keyed by each
operation's UUID, makes the second application a no-op). Nothing is lost and
nothing lands twice, and the operations of one station land in their order.

The position is kept per central database *identity* (``central_meta.central_id``),
not per URL: two spellings of one server share it, and a new server gets
everything again.

:class:`SyncWorker` runs this in a daemon thread beside a batch: it retries with
exponential backoff while the server is away, logs the outage once (not every
retry), never blocks the run (its own SQLite connection in WAL mode, its own
timeouts), and makes one last bounded attempt when the batch finishes.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from station.central_url import mask_url, scrub
from station.errors import ConfigError, RecordError
from station.store.central import CentralStore
from station.store.errors import CentralSchemaError, CentralUnavailableError
from station.store.outbox import CorruptRow, Outbox, OutboxRow

__all__ = ["BATCH_OPS", "SyncReport", "SyncWorker", "sync_once"]

log = logging.getLogger(__name__)

BATCH_OPS = 500
"""Operations per central transaction: large enough to amortise the round trips, small
enough that an interrupted batch costs little to send again."""

BatchHook = Callable[[int, float], None]
"""Called after each committed batch with (last outbox seq now central, time.time())."""


@dataclass(frozen=True)
class SyncReport:
    """What one sync did, in the words `station sync` prints."""

    url: str
    sent: int = 0
    """Operations applied centrally by this sync."""
    already: int = 0
    """Operations the central database already had (a repeated batch)."""
    refused: tuple[CorruptRow, ...] = field(default_factory=tuple)
    """Rows refused by this sync, each named, never sent; the rest went on."""
    left: int = 0
    """Operations still waiting after the position (0: all sent)."""
    position: int = 0
    refused_before: int = 0
    """Rows earlier syncs to this central database refused (kept in sync_refused)."""
    error: str = ""
    """Why the sync stopped early (the server went away); what was acknowledged stays so."""


def sync_once(outbox: Outbox, central: CentralStore, *, batch: int = BATCH_OPS,
              stop: threading.Event | None = None, on_batch: BatchHook | None = None,
              max_batches: int | None = None) -> SyncReport:
    """Send everything after the acknowledged position, batch by batch, until none is left.

    When the server goes away mid-way the report says so in `error`: what was
    committed before stays acknowledged, so the next call continues from there.
    """
    cid = central.central_id
    source = outbox.db_uuid()
    station = outbox.station_id()
    before = len(outbox.refused(cid))
    pos = outbox.position(cid)
    sent = already = 0
    refused: list[CorruptRow] = []
    batches = 0
    while (stop is None or not stop.is_set()) and (max_batches is None or batches < max_batches):
        rows = outbox.read_after(pos, batch)
        if not rows:
            break
        good = [r for r in rows if isinstance(r, OutboxRow)]
        bad = [r for r in rows if isinstance(r, CorruptRow)]
        try:
            report = central.apply(source, station, good)
        except CentralUnavailableError as exc:
            return SyncReport(url=central.url, sent=sent, already=already, refused=tuple(refused),
                              left=outbox.pending(cid), position=pos, refused_before=before,
                              error=str(exc))
        bad += list(report.refused)
        for r in bad:
            log.error("sync to %s: refused %s; it stays in the local database (table sync_refused),"
                      " the other records go on", central.url, r.describe())
        outbox.advance(cid, central.url, rows[-1].seq, bad)
        pos = rows[-1].seq
        sent += report.applied
        already += report.duplicates
        refused += bad
        batches += 1
        if on_batch is not None:
            on_batch(pos, time.time())
    left = outbox.pending(cid)
    return SyncReport(url=central.url, sent=sent, already=already, refused=tuple(refused), left=left,
                      position=pos, refused_before=before)


class SyncWorker:
    """Keeps one station database in sync with one central database, in the background.

    `start()` returns at once; `stop(final_timeout_s)` makes a last attempt (bounded
    by its timeouts) and returns the report of it, or None when the factory was away.
    Nothing here raises into the batch.
    """

    def __init__(self, db: str | Path, url: str, *, interval_s: float = 1.0, retry_max_s: float = 30.0,
                 connect_timeout_s: float = 5.0, batch: int = BATCH_OPS,
                 on_batch: BatchHook | None = None) -> None:
        self.db = Path(db)
        self._url = url
        self.url = mask_url(url)
        self.interval_s = interval_s
        self.retry_max_s = max(interval_s, retry_max_s)
        self.connect_timeout_s = connect_timeout_s
        self.batch = batch
        self.on_batch = on_batch
        self.sent = 0
        self.last_error = ""
        self.last_report: SyncReport | None = None
        self.stopped_for_good = False
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._final = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._central: CentralStore | None = None
        self._outbox: Outbox | None = None
        self._failures = 0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="factory-sync", daemon=True)
        self._thread.start()

    def wake(self) -> None:
        self._wake.set()

    def stop(self, final_timeout_s: float = 10.0) -> SyncReport | None:
        """Last attempt, then stop; returns that attempt's report (None if it failed or timed out)."""
        thread = self._thread
        if thread is None:
            return None
        self._final.set()
        self._wake.set()
        thread.join(max(0.0, final_timeout_s))
        if thread.is_alive():
            self._stop.set()  # the attempt overran: let it end on its own, never hold the batch
            log.warning("factory sync to %s: the last attempt did not finish within %.0f s;"
                        " the records stay queued locally and go with the next sync", self.url,
                        final_timeout_s)
            return None
        return self.last_report if self._done.is_set() else None

    # -- the thread ---------------------------------------------------------------------
    def _attempt(self) -> SyncReport:
        if self._outbox is None:
            self._outbox = Outbox(self.db)
        if self._central is None:
            self._central = CentralStore(self._url, connect_timeout_s=self.connect_timeout_s)
        return sync_once(self._outbox, self._central, batch=self.batch, stop=self._stop,
                         on_batch=self.on_batch)

    def _drop_central(self) -> None:
        if self._central is not None:
            self._central.close()
            self._central = None

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                final = self._final.is_set()
                delay = self.interval_s
                try:
                    report = self._attempt()
                    self.last_report = report
                    self.sent += report.sent
                    if report.error:
                        raise CentralUnavailableError(report.error)
                    if self._failures:
                        log.info("factory sync to %s: back after %d failed attempt(s); %d sent, %d left",
                                 self.url, self._failures, report.sent, report.left)
                    self._failures = 0
                    self.last_error = ""
                    if final:
                        self._done.set()
                except CentralUnavailableError as exc:
                    self._drop_central()
                    self._failures += 1
                    delay = min(self.retry_max_s, self.interval_s * 2 ** min(self._failures, 16))
                    delay *= random.uniform(0.8, 1.2)
                    self._note(str(exc), f"retrying in {delay:.0f} s; the records wait in {self.db}")
                except (CentralSchemaError, ConfigError) as exc:
                    self.stopped_for_good = True
                    self._note(str(exc), "sync stopped until this is fixed; the records wait locally",
                               level=logging.ERROR)
                    return
                except RecordError as exc:
                    self._drop_central()
                    self._failures += 1
                    delay = self.retry_max_s
                    self._note(str(exc), f"retrying in {delay:.0f} s")
                except Exception as exc:  # noqa: BLE001 - the worker must never die silently
                    self._drop_central()
                    self._failures += 1
                    delay = self.retry_max_s
                    self._note(f"{type(exc).__name__}: {exc}", f"retrying in {delay:.0f} s",
                               level=logging.ERROR)
                if final:
                    return
                self._wake.wait(delay)
                self._wake.clear()
        finally:
            self._drop_central()
            if self._outbox is not None:
                self._outbox.close()

    def _note(self, error: str, then: str, level: int = logging.WARNING) -> None:
        """Log an outage once and again only when its cause changes (not every retry)."""
        error = scrub(error)
        if error != self.last_error:
            log.log(level, "factory sync: %s; %s", error, then)
        self.last_error = error
