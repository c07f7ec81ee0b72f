"""A batch's records at the factory: the background sync and the certificates.

Why apart from :class:`~station.batch.Batch`: ``[records] central`` and ``certificates``
(docs/factory.md) are the factory's concern, with their own connections, timeouts and
keys, and they must never fail a batch: a factory that is away costs the run nothing (the
records wait in the outbox). The batch starts them with its configuration, gives them
its result at the end and stops them on every way out.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from station.config import Config
from station.factory.certificate import issue_certificates
from station.factory.sync import SyncWorker
from station.model import RunResult
from station.outputs import output_paths
from station.store import RecordSink

__all__ = ["CentralRecords"]


class CentralRecords:
    """The sync worker of one batch (while it runs) and its certificates (at its end)."""

    def __init__(self) -> None:
        self.worker: SyncWorker | None = None

    def start(self, db: Path, config: Config) -> None:
        """With `[records] central`, a worker keeps the factory's database in step with ours.

        It has its own connections and timeouts and never raises into the batch.
        """
        r = config.records
        if not r.central or self.worker is not None:
            return
        self.worker = SyncWorker(db, r.central, interval_s=r.sync_interval_s,
                                 retry_max_s=r.retry_max_s, connect_timeout_s=r.connect_timeout_s)
        self.worker.start()

    def finish(self, timeout_s: float) -> None:
        """One last attempt, bounded by ``timeout_s``; what it cannot send waits."""
        worker, self.worker = self.worker, None
        if worker is not None:
            worker.stop(timeout_s)

    def drop(self) -> None:
        """A start that failed: no last attempt to wait for."""
        self.finish(0.0)

    @staticmethod
    def certify(run: RunResult, config: Config, *, simulated: bool,
                store: RecordSink | None) -> RunResult:
        """A signed certificate for every board written and verified, stored so that it syncs."""
        if not config.records.certificates:
            return run
        directory = output_paths(config, run.info.run_id).certificates
        if not issue_certificates(run, directory, simulated=simulated, store=store):
            return run
        return dataclasses.replace(run, paths={**run.paths, "certificates": str(directory)})
