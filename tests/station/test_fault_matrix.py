"""The fault matrix: the whole station against simulated boards with every fault of the mocks.

Nothing lost, nothing bricked: for every board the outcome is the expected one,
every accepted point is in the journal, the board ends with a valid calibration
(the new one, or the one it had before), the coefficients are within tolerance of
the simulated truth where the run passed, and each injected fault is proven to
have happened by what the station itself saw (link counters, its event log, the
responses on the wire), not just configured.

- `test_every_fault_on_its_own_board`: one batch of 6 serial + 3 CAN boards, one
  fault each (corrupt, brownout, flashfail, unplug, drop, slow on serial; garbage,
  stall, unplug on CAN), the fleet in its own process as `--simulate` runs it.
- `test_nvm_failures_beyond_the_retry_bound_keep_the_old_calibration`: boards that
  were calibrated once, then brown out / fail flash on every COMMIT: ERROR at step
  'commit' after exactly `retries.transaction` attempts, the torn slot is never
  booted, the previous calibration stays active; a healthy board next to them is
  recalibrated through the compensation it streams with, within truth tolerance.
- `test_crash_during_the_nvm_write_resumes_without_rewriting`: the station is
  killed (SIGKILL) while proving a write it had committed; the resumed run proves
  the landed record instead of writing again, and loses no point.

README.md ("What happens when things go wrong") describes each fault, what the station does and what the operator sees.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from mocks.fleet import Fleet, FleetConfig
from station.api import DEMO_SECRET_HEX, calibrate
from station.config import Config, load_config
from station.inspect import probe
from station.model import BoardResult, Outcome, RunResult, Target
from station.simulate import free_udp_port, start_fleet
from station.store import RecordStore
from station.transport.can import CanBusHub

PROFILE = str(Path(__file__).resolve().parents[1] / "data" / "short_profile.toml")
#: Estimate minus truth (per axis) allowed for a board that passed: as in test_e2e.
TOLERANCE = {"gyro": (2e-3, 0.05), "accel": (1e-4, 3e-3)}

# The fleet process draws its unplug / stall moments uniformly in 2-60 s and 0.5-5 s
# after it starts (mocks.serial_link.FAULT_WINDOW_S, mocks.firmware.STALL_WINDOW_S);
# a short test batch is over in ~20 s, so most unplugs would fall after the boards had
# finished and nothing would be tested. This sitecustomize, put on the fleet process's
# PYTHONPATH only, narrows both windows to the middle of the collection.
_SITECUSTOMIZE = textwrap.dedent('''
    """Test hook of tests/station/test_fault_matrix.py: narrow the mock fleet's fault windows."""
    import os

    _spec = os.environ.get("IMUCAL_TEST_FAULT_WINDOWS")
    if _spec:
        import dataclasses

        import mocks.fleet as _fleet

        _u0, _u1, _s0, _s1 = (float(x) for x in _spec.split(","))
        _init = _fleet.Fleet.__init__

        def _narrowed(self, config):
            _init(self, dataclasses.replace(config, fault_window_s=(_u0, _u1),
                                            stall_window_s=(_s0, _s1)))

        _fleet.Fleet.__init__ = _narrowed
''')


# The matrix batch runs at 100x, not 150x, with three CAN boards: at 5 Hz that is
# 5 x 100 x 3 x 3 = 4500 frames/s on the simulated bus. Four boards at 150x (9000/s)
# exceed a real 1 Mbit/s bus (~8000/s), and python-can's udp_multicast bus, which
# every process on it must read in full, then drops frames of healthy boards. Its
# profile holds the cold soak for 15 simulated minutes (2.7 to 11.7 real s after the
# fleet starts): the faults that cost real time (unplug, stall) fall into it once the die
# has settled (6.5-7.5 s), so the boards that suffer them still see the whole warm-up
# ramp and can pass. The points of a gap are never measured (the chamber does not
# wait); every point before it must be kept.
MATRIX_PROFILE = """\
start_c = 25
[[segment]]
ramp = -20
rate = 10
[[segment]]
soak = 900
[[segment]]
ramp = 85
rate = 10
[[segment]]
soak = 300
"""


def _config(tmp_path: Path, profile: str = PROFILE, speed: float = 150.0,
            **timeouts: float) -> Config:
    cfg = load_config(None)
    return dataclasses.replace(
        cfg,
        station=dataclasses.replace(cfg.station, output_dir=str(tmp_path / "out"), plots=False),
        simulate=dataclasses.replace(cfg.simulate, profile=profile, speed=speed),
        can=dataclasses.replace(cfg.can, port=free_udp_port()),
        stream=dataclasses.replace(cfg.stream, rate_hz=5),
        completion=dataclasses.replace(cfg.completion, min_span_high_c=35.0),
        timeouts=dataclasses.replace(cfg.timeouts, **timeouts),
    )


def _fault_env(tmp_path: Path, windows: str) -> dict[str, str]:
    site = tmp_path / "site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(_SITECUSTOMIZE, encoding="utf-8")
    path = os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH", "")) if p)
    return {"PYTHONPATH": path, "IMUCAL_TEST_FAULT_WINDOWS": windows}


@pytest.fixture
def secret(monkeypatch: pytest.MonkeyPatch) -> str:
    """The station and the fleet agree on the product secret through the environment."""
    monkeypatch.setenv("IMUCAL_SECRET", DEMO_SECRET_HEX)
    monkeypatch.delenv("IMUCAL_SECRET_FILE", raising=False)
    return DEMO_SECRET_HEX


class PendingCounter(logging.Handler):
    """Counts responsePending (7F xx 78) answers a board sent on one udsoncan connection."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.pending = 0
        self.received = 0

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if msg.startswith("Received"):
            self.received += 1
            payload = msg.rpartition("[")[2].rstrip("]")
            if len(payload) == 6 and payload.startswith("7f") and payload.endswith("78"):
                self.pending += 1


@pytest.fixture
def pending_on() -> Iterator[Any]:
    attached: list[tuple[logging.Logger, PendingCounter, int]] = []

    def attach(connection_name: str) -> PendingCounter:
        logger = logging.getLogger(f"Connection[{connection_name}]")
        handler = PendingCounter()
        attached.append((logger, handler, logger.level))
        logger.addHandler(handler)
        logger.setLevel(logging.DEBUG)
        return handler

    yield attach
    for logger, handler, level in attached:
        logger.removeHandler(handler)
        logger.setLevel(level)


def _events(store: RecordStore, run_id: str, board: int) -> list[str]:
    return [msg for _, _, msg in store.load_events(run_id, board)]


def _has(events: list[str], *needles: str) -> bool:
    return any(all(n in e for n in needles) for e in events)


def _check_no_point_lost(store: RecordStore, run: RunResult) -> None:
    """Every accepted point is journaled, once, in order: journal == BoardResult.points."""
    for b in run.boards:
        journal = store.load_points(run.info.run_id, b.board)
        assert len(journal) == b.points, (b.board, len(journal), b.points)
        assert [p.index for p in journal] == list(range(b.points)), b.board


def _check_truth(b: BoardResult) -> None:
    assert b.truth_error is not None, b.board
    for sensor, (tol_slope, tol_icpt) in TOLERANCE.items():
        for piece in ("low", "high"):
            err = b.truth_error[sensor][piece]
            assert max(abs(v) for v in err["slope"]) < tol_slope, (b.board, sensor, piece, err)
            assert max(abs(v) for v in err["intercept"]) < tol_icpt, (b.board, sensor, piece, err)


def _probe_all(cfg: Config, targets: list[Target]) -> list[dict[str, Any]]:
    hub = CanBusHub()
    try:
        return [probe(t, cfg, hub) for t in targets]
    finally:
        hub.shutdown()


def _check_not_bricked(b: BoardResult, row: dict[str, Any]) -> None:
    """The board boots a valid calibration: the new one after a PASS, else the one it had."""
    assert "error" not in row, (b.board, row)
    active = row["active_slot"]
    if b.outcome == Outcome.PASS:
        assert active == "AB"[b.nvm.slot or 0], (b.board, row)
        assert row["slots"][active]["valid"] and row["slots"][active]["sequence"] == b.nvm.sequence
    else:
        before = b.nvm.as_found.get("active_slot")
        assert active == (None if before is None else "AB"[before]), (b.board, row, b.nvm.as_found)
        if active is not None:
            assert row["slots"][active]["valid"], (b.board, row)
            assert row["slots"][active]["sequence"] == b.nvm.as_found["slot_seq"][before]


# -- 1. every fault on its own board ---------------------------------------------------------

MATRIX = {
    0: ("serial", "corrupt=0.0005"),
    1: ("serial", "brownout=1"),
    2: ("serial", "flashfail=1"),
    3: ("serial", "unplug=1"),
    4: ("serial", "drop=0.0003"),
    5: ("serial", "slow=120"),
    6: ("can", "garbage=0.01"),
    7: ("can", "stall=3"),
    8: ("can", "unplug=1"),
}


@pytest.mark.timeout(180)
def test_every_fault_on_its_own_board(tmp_path: Path, secret: str, pending_on: Any) -> None:
    # no_data_s 2.5 s (< the 3 s of the stall and the unplug): a CAN board that goes
    # silent is declared lost and searched for, exactly like a serial port that reports EIO
    profile = tmp_path / "matrix_profile.toml"
    profile.write_text(MATRIX_PROFILE, encoding="utf-8")
    cfg = _config(tmp_path, str(profile), speed=100.0, no_data_s=2.5, reconnect_s=30.0)
    faults = ",".join(f"{i}:{f}" for i, (_, f) in MATRIX.items())
    # unplugs and the stall start 6.5-7.5 real s after the fleet: in the cold soak
    fleet = start_fleet(cfg, 6, 3, seed=11, faults=faults,
                        extra_env=_fault_env(tmp_path, "6.5,7.5,6.5,7.5"))
    try:
        assert [t.transport for t in fleet.targets] == [t for t, _ in MATRIX.values()]
        slow_wire = pending_on(fleet.targets[5].url)
        run = calibrate(cfg, fleet.targets)
        rows = _probe_all(cfg, fleet.targets)
    finally:
        fleet.stop()

    boards = {b.board: b for b in run.boards}
    with RecordStore(run.paths["db"]) as store:
        ev = {i: _events(store, run.info.run_id, i) for i in boards}
        summary = {i: (MATRIX[i], b.outcome.value, b.reasons[:1], ev[i][-12:])
                   for i, b in boards.items() if b.outcome != Outcome.PASS}
        assert all(b.outcome == Outcome.PASS for b in run.boards), summary
        _check_no_point_lost(store, run)
    # the probe reads both slots with SPEC v1.1's segmented transfers (64-byte segments, each
    # checked and retried on its own): a 648-byte frame per slot, as before, failed on the
    # corrupt board's link about one probe in twelve
    assert all(rows[b.board]["protocol"] == "1.1" for b in run.boards), rows
    for b in run.boards:
        assert b.nvm.written and b.nvm.verified and b.nvm.sequence == 1, b.board
        _check_truth(b)
        _check_not_bricked(b, rows[b.board])
    s = {i: b.stats for i, b in boards.items()}
    # each fault happened, as the station saw it
    assert s[0]["crc"] > 0, s[0]  # corrupt: frames with a bad CRC-16 dropped and counted
    assert _has(ev[1], "attempt 1/3 failed in commit"), ev[1]  # brownout: COMMIT unanswered
    assert _has(ev[2], "attempt 1/3 failed in commit", "general_programming_failure"), ev[2]
    for i in (3, 8):  # unplug: the link is lost and found again by its name
        assert _has(ev[i], "link lost"), (i, ev[i])
        assert _has(ev[i], "reconnected"), (i, ev[i])
    assert s[3]["disconnects"] >= 1, s[3]  # serial: the reader saw the pty die (EIO)
    assert s[4]["frame_errors"] > 0, s[4]  # drop: frames broken by lost bytes
    assert s[6]["bad_length"] > 0, s[6]  # garbage: random frames on the node's sample ids
    assert _has(ev[7], "link lost") and _has(ev[7], "reconnected"), ev[7]  # stall: silence
    assert slow_wire.pending > 0, (slow_wire.pending, slow_wire.received)  # slow: 7F xx 78 first
    # boards without a fault on their NVM wrote once; the retried ones at most twice
    writes = {b.board: rows[b.board]["write_count"] for b in run.boards}
    assert writes[1] == 2 and writes[2] == 2, writes
    assert all(writes[i] == 1 for i in (0, 3, 4, 5, 6, 7, 8)), writes


# -- 2. NVM failures beyond the retry bound ------------------------------------------------------


def _in_process_fleet(tmp_path: Path, cfg: Config, faults: str) -> Fleet:
    return Fleet(FleetConfig(
        n_serial=2, n_can=1, seed=23, faults=faults, profile=PROFILE, speed=cfg.simulate.speed,
        can_interface="udp_multicast", can_port=cfg.can.port,
        can_bitrate=cfg.simulate.can_bitrate,
        rundir=tmp_path / "fleet",
    )).start()


def _targets(fleet: Fleet) -> list[Target]:
    out = []
    for b in fleet.boards:
        truth = b.truth.to_dict() if b.truth is not None else None
        if b.transport == "serial":
            out.append(Target("serial", url=b.url, truth=truth))
        else:
            out.append(Target("can", interface=str(b.interface), channel=str(b.channel),
                              node_id=int(b.node_id or 0), port=int(b.port or 0), truth=truth))
    return out


@pytest.mark.timeout(150)
def test_nvm_failures_beyond_the_retry_bound_keep_the_old_calibration(
    tmp_path: Path, secret: str
) -> None:
    cfg = _config(tmp_path)
    # a first, healthy calibration: slot A, sequence 1, on every board
    fleet = _in_process_fleet(tmp_path, cfg, "")
    try:
        first = calibrate(cfg, _targets(fleet))
    finally:
        fleet.stop()
    assert [b.outcome for b in first.boards] == [Outcome.PASS] * 3, [b.reasons for b in first.boards]
    assert [b.nvm.slot for b in first.boards] == [0, 0, 0]

    # the same boards (same seed and run directory: same UIDs and flash), calibrated
    # again: board 0 loses power at a random byte of every COMMIT, board 1's flash
    # fails every COMMIT, board 2 is healthy (a recalibration through its old one)
    fleet = _in_process_fleet(tmp_path, cfg, "0:brownout=5,1:flashfail=5")
    try:
        targets = _targets(fleet)
        run = calibrate(cfg, targets)
        counters = [fleet.firmware(i).counters for i in range(3)]
        booted = [fleet.firmware(i).active_slot for i in range(3)]
        rows = _probe_all(cfg, targets)
    finally:
        fleet.stop()
    attempts = cfg.retries.transaction
    failed, healthy = run.boards[:2], run.boards[2]
    for b in failed:
        assert b.outcome == Outcome.ERROR, (b.board, b.outcome, b.reasons)
        assert b.failed_step == "commit", (b.board, b.failed_step, b.reasons)
        assert f"failed {attempts} times (last in commit)" in b.reasons[0], b.reasons
        assert not b.nvm.written and not b.nvm.verified
    for b in run.boards:
        assert b.nvm.as_found["active_slot"] == 0 and b.nvm.as_found["slot_seq"] == [1, 0]
    assert "general_programming_failure" in failed[1].reasons[0]
    # bounded: exactly `retries.transaction` commits were tried, no more
    assert counters[0].brownouts == attempts and counters[0].commits == attempts
    assert counters[1].flash_failures == attempts and counters[1].commits == attempts
    # not bricked: the board boots the previous calibration, the torn slot is not used
    assert booted == [0, 0, 1]
    for b, row in zip(failed, rows, strict=False):
        _check_not_bricked(b, row)
        assert row["slots"]["A"]["valid"] is True and row["slots"]["A"]["sequence"] == 1
        assert row["slots"]["B"]["valid"] is False, row  # torn by the failed programming
        assert row["write_count"] == 1 + attempts
    # the healthy board was recalibrated through the compensation it streamed with:
    # the new calibration (slot B, sequence 2) is as close to the truth as the first
    assert healthy.outcome == Outcome.PASS, healthy.reasons
    assert healthy.nvm.slot == 1 and healthy.nvm.sequence == 2
    _check_not_bricked(healthy, rows[2])
    _check_truth(healthy)
    with RecordStore(run.paths["db"]) as store:
        _check_no_point_lost(store, run)
        for b in failed:
            ev = _events(store, run.info.run_id, b.board)
            for k in range(1, attempts + 1):
                assert _has(ev, f"attempt {k}/{attempts} failed in commit"), ev


# -- 3. a station crash during the NVM write ------------------------------------------------------

_PROOF_STEPS = ("readback", "reset", "readback_after_reset", "verify")
_BEFORE_FIT = ("connect", "identify", "read_as_found", "preflight", "collect")


def _db_rows(db: Path, sql: str) -> list[Any]:
    if not db.exists():
        return []
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1)
        try:
            return con.execute(sql).fetchall()
        finally:
            con.close()
    except sqlite3.Error:
        return []


@pytest.mark.timeout(180)
def test_crash_during_the_nvm_write_resumes_without_rewriting(tmp_path: Path, secret: str) -> None:
    cfg = _config(tmp_path)
    db = tmp_path / "out" / "station.db"
    # slow: every answer 60 ms late (past P2: responsePending first), so the proof of a write
    # (v1.1: a slot readback is 11 segment reads on UART) takes about a second: time to crash;
    # and not slower, or at x150 the reads before collection would eat the short sweep
    fleet = start_fleet(cfg, 1, 1, seed=31, faults="slow=60")
    try:
        serial_url = fleet.targets[0].url
        can = fleet.targets[1]
        cmd = [sys.executable, "-m", "station.cli", "calibrate", "--port", serial_url,
               "--can", f"{can.interface}:{can.channel}:{can.node_id}@{can.port}",
               "--db", str(db), "--output-dir", str(tmp_path / "out"), "--no-plots"]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=dict(os.environ, IMUCAL_SECRET=secret))
        killed_at: list[Any] = []
        deadline = time.monotonic() + 120
        try:
            while time.monotonic() < deadline and proc.poll() is None:
                steps = _db_rows(db, "SELECT board, step FROM steps")
                # a board in the proof of its write, and no board still collecting (killed
                # then, that board's sweep would go on without it: its resume could lack points)
                if (len({b for b, _ in steps}) == 2
                        and any(step in _PROOF_STEPS for _, step in steps)
                        and not any(step in _BEFORE_FIT for _, step in steps)):
                    proc.send_signal(signal.SIGKILL)  # no cleanup at all
                    killed_at = steps
                    break
                time.sleep(0.02)
        finally:
            if proc.poll() is None and not killed_at:
                proc.kill()
            proc.wait(timeout=10)
        assert killed_at, "the station never reached the proof of its write"
        with RecordStore(db) as store:
            (run_id,) = store.unfinished_runs()
            journal_before = {b: store.load_points(run_id, b) for b in (0, 1)}
        committed = {b for b, step in killed_at if step in _PROOF_STEPS}

        run = calibrate(cfg, fleet.targets, resume=True)
        rows = _probe_all(cfg, fleet.targets)
    finally:
        fleet.stop()
    assert run.info.run_id == run_id
    assert [b.outcome for b in run.boards] == [Outcome.PASS] * 2, [b.reasons for b in run.boards]
    with RecordStore(db) as store:
        _check_no_point_lost(store, run)
        for b in run.boards:
            journal = store.load_points(run_id, b.board)
            assert journal[: len(journal_before[b.board])] == journal_before[b.board]
            ev = _events(store, run_id, b.board)
            if b.board in committed:
                # the write had landed: proven, not repeated, not collected again
                assert _has(ev, "already holds this calibration"), ev
                assert journal == journal_before[b.board]
    for b, row in zip(run.boards, rows, strict=True):
        assert b.nvm.verified and b.nvm.sequence == 1
        assert row["write_count"] == 1, (b.board, row)  # one write per board, crash or not
        _check_not_bricked(b, row)
        _check_truth(b)
