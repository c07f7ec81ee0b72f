"""A board retried from zero journals its new points beside the old ones, and a resume
continues the latest attempt.

The engine runs in-process with the mock firmware behind a fake link (tests/station/test_run.py),
and writes to a real SQLite store: the board FAILs its limits, the operator retries it (a
retry from zero, since it did not fail inside its NVM transaction), and the retried attempt's
points, which start again at index 0, must reach the journal.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import pytest

from firmware_protocol.demo import DEMO_SECRET
from station.config import Config
from station.errors import RecordError
from station.model import Outcome, Point, Step, Target, Transport
from station.run.engine import Engine
from station.run.resume import resume_entries
from station.store import RecordStore
from tests.station.test_run import FakeBoard, FakeLink, RampSource, fast_config

URL = "fake://board0"
UID = bytes(range(12))


def _failing_config() -> Config:
    """A gyro slope limit the mock board cannot meet: it FAILs at judge, outside the NVM
    transaction, so a retry starts from zero."""
    cfg = fast_config()
    return dataclasses.replace(cfg, limits=dataclasses.replace(
        cfg.limits, gyro=dataclasses.replace(cfg.limits.gyro, slope_max=(0.005, 0.1, 0.1))))


def _engine(cfg: Config, boards: dict[str, FakeBoard], store: RecordStore, **kw: object) -> Engine:
    eng = Engine(cfg, [Target(Transport.SERIAL, url=URL)], secret=lambda: DEMO_SECRET, store=store,
                 link_factory=lambda t: FakeLink(boards[t.url]), **kw)  # type: ignore[arg-type]
    eng.pump.interval_s = 0.001
    return eng


def _wait_for_points(eng: Engine, n: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while len(eng.points_of(0)) < n and time.monotonic() < deadline:
        time.sleep(0.002)
    assert len(eng.points_of(0)) >= n


def test_a_board_retried_from_zero_journals_its_new_attempt_and_resumes_from_it(tmp_path: Path) -> None:
    cfg = _failing_config()
    # the retried board is the same board (same UID) whose noise differs this time
    boards = {URL: FakeBoard(uid=UID)}
    store = RecordStore(tmp_path / "s.db")
    eng = _engine(cfg, boards, store)
    run_id = eng.info.run_id
    try:
        eng.start()
        assert eng.wait(60)
        first = eng.runners[0].result
        assert first is not None and first.outcome == Outcome.FAIL and first.failed_step is None
        attempt1 = eng.points_of(0)
        assert len(attempt1) >= 10 and store.load_points(run_id, 0) == attempt1
        boards[URL] = FakeBoard(uid=UID, source=RampSource(seed=4))
        assert eng.retry_board(0)  # failed outside the NVM transaction: from zero
        # stop the retried attempt partway through its collection, as a crash would
        _wait_for_points(eng, 5)
        eng.abort()
        assert eng.wait(30)
    finally:
        eng.close()
    eng.result()
    retried = eng.points_of(0)
    assert retried and retried[0].index == 0 and retried[0] != attempt1[0]
    # nothing the station accepted was refused by its journal ...
    assert eng.store_errors == []
    # ... the latest attempt is what the journal gives back, the earlier one is kept beside it
    assert store.load_points(run_id, 0) == retried
    assert {p.attempt for p in retried} == {2}
    assert store.load_points(run_id, 0, attempt=1) == attempt1
    assert store.point_attempts(run_id, 0) == {1: len(attempt1), 2: len(retried)}
    pending = store.load_run(run_id, include_pending=True).boards[0]
    assert pending.outcome == Outcome.ABORTED and pending.points == len(retried)

    # the resume restores the retried attempt's points and continues that attempt
    entries, info = resume_entries(store, run_id)
    entry = entries[UID.hex()]
    assert list(entry.points) == retried and entry.step == Step.COLLECT.value
    boards[URL] = FakeBoard(uid=UID, source=RampSource(seed=5))
    resumed = _engine(cfg, boards, store, resume=entries, resume_info=info)
    try:
        resumed.start()
        assert resumed.wait(60)
    finally:
        resumed.close()
    resumed.result()
    assert resumed.store_errors == []
    final = resumed.points_of(0)
    assert final[: len(retried)] == retried and len(final) > len(retried)
    assert [p.index for p in final] == list(range(len(final)))
    assert {p.attempt for p in final} == {2}
    assert store.load_points(run_id, 0) == final
    assert store.load_points(run_id, 0, attempt=1) == attempt1
    store.close()


def test_the_points_journal_keys_points_by_attempt(tmp_path: Path) -> None:
    """At the store's own interface: the same index in another attempt is a new point, the
    same point again is a no-op, a different point under a taken key is refused."""
    def pt(attempt: int, i: int, g: float) -> Point:
        return Point(0, i, i * 1000, 20.0 + i, (g, 0.0, 0.0), (0.0, 0.0, g), attempt=attempt)

    with RecordStore(tmp_path / "s.db") as s:
        a1 = [pt(1, i, 0.1) for i in range(4)]
        a2 = [pt(2, i, 0.2) for i in range(2)]
        s.journal_points("R", a1)
        s.journal_points("R", a2 + [Point(1, 0, 0, 21.0, (0.0,) * 3, (0.0,) * 3)])
        s.journal_points("R", a2)  # a resume journaling the same points again
        assert s.load_points("R", 0) == a2
        assert s.load_points("R", 0, attempt=1) == a1
        assert s.load_points("R", 0, attempt=3) == []
        assert s.load_points("R", 1) == [Point(1, 0, 0, 21.0, (0.0,) * 3, (0.0,) * 3)]
        assert s.point_attempts("R", 0) == {1: 4, 2: 2}
        with pytest.raises(RecordError, match="attempt 2 point 1 is already journaled with different"):
            s.journal_points("R", [pt(2, 1, 0.3)])
        assert s.load_points("R", 0) == a2
