"""The batch's factory hooks: a background sync that never holds the run, certificates at finish."""

from __future__ import annotations

import dataclasses
import random
from pathlib import Path

import pytest

from station.batch import Batch, BatchOptions, Phase
from station.config import Config
from station.model import RunResult
from station.store.outbox import Outbox
from tests.factory import lot
from tests.factory.pg_cluster import free_port, scalar
from tests.station.test_batch import FakeEngine, FakeFleet


class RecordingEngine(FakeEngine):
    """Writes a small batch's records through the store the batch gave it, like the real engine."""

    def start(self) -> None:
        super().start()
        rng = random.Random(1)
        self.boards = tuple(lot.board_result(i, f"{i + 1:024x}", f"SN-{i}", rng) for i in range(3))
        self.store.start_run(self.info)
        for b in self.boards:
            self.store.add_board(self.info.run_id, b.board, b.port, b.transport, b.uid, b.serial, b.firmware)
            self.store.save_result(self.info.run_id, b)

    def result(self) -> RunResult:
        self.store.end_run(self.info.run_id, "2026-12-13T09:00:00+00:00")
        return RunResult(info=self.info, boards=self.boards)


def _batch(tmp_path: Path, central: str) -> Batch:
    cfg = Config()
    cfg = dataclasses.replace(
        cfg, station=dataclasses.replace(cfg.station, output_dir=str(tmp_path)),
        records=dataclasses.replace(cfg.records, central=central, sync_interval_s=0.05, retry_max_s=0.2,
                                    connect_timeout_s=1.0, finish_timeout_s=20.0))
    return Batch(BatchOptions(cfg, simulate=1), "op", "L1", engine_factory=RecordingEngine,
                 fleet_factory=FakeFleet, writer=lambda run, points_of, paths, config: run)


def test_a_batch_finishes_while_the_factory_is_away_and_keeps_everything(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("IMUCAL_SIGNING_KEY", raising=False)
    monkeypatch.delenv("IMUCAL_SIGNING_KEY_FILE", raising=False)
    b = _batch(tmp_path, f"postgresql://postgres@127.0.0.1:{free_port()}/factory")
    b.start()
    worker = b.sync
    assert worker is not None
    run = b.finish()
    assert run is not None and b.phase == Phase.FINISHED
    assert worker.sent == 0 and "cannot connect" in worker.last_error
    cert_dir = Path(run.paths["certificates"])
    assert len(list(cert_dir.glob("*.cert.json"))) == 3
    with Outbox(tmp_path / "station.db") as ob:
        ops = [r.op for r in ob.read_after(0, 1000)]
    assert ops.count("save_result") == 3 and ops.count("save_certificate") == 3 and "set_paths" in ops


def test_a_batch_syncs_its_records_and_certificates_by_the_end(
        tmp_path: Path, central_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("IMUCAL_SIGNING_KEY", raising=False)
    monkeypatch.delenv("IMUCAL_SIGNING_KEY_FILE", raising=False)
    b = _batch(tmp_path, central_url)
    b.start()
    run = b.finish()
    assert run is not None
    with Outbox(tmp_path / "station.db") as ob:
        queued = ob.last_seq()
    assert scalar(central_url, "SELECT count(*) FROM applied_ops") == queued
    assert scalar(central_url, "SELECT count(*) FROM certificates") == 3
    assert '"certificates":' in str(scalar(central_url, "SELECT paths FROM runs"))
