"""The run layer without I/O: a runner, its collector and the pump, driven through a fake run.

No pty, no bus, no subprocess: the board is the mock firmware (mocks.firmware.python_board)
called in-process through a fake link, its clock advanced by the pump's own drains, so a
whole calibration (every step, the NVM transaction, the reset and the compensated stream)
runs in a fraction of a second. The runner sees only its BoardContext; the fake run here
records what the runner asked of it.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from udsoncan.exceptions import TimeoutException

from firmware_protocol import nvm
from firmware_protocol.demo import DEMO_SECRET
from firmware_protocol.estimator import SensorFit
from firmware_protocol.messages import SAMPLE_DTYPE, Scales
from firmware_protocol.services import Identity, NvmStatus, VerifyResult
from mocks.faults import FaultConfig
from mocks.firmware import BoardIdentity, BoardSpec, python_board
from mocks.physics import SampleBlock
from station.config import Config
from station.errors import LinkNoiseError, SecurityError, TransportError
from station.model import (
    BoardResult,
    NvmOutcome,
    Outcome,
    Point,
    ResumeEntry,
    Step,
    Target,
    Transport,
)
from station.run import nvm_txn
from station.run.collect import Collector, Mode
from station.run.engine import Engine
from station.run.pump import Pump
from station.run.runner import BoardRunner
from station.run.steps import AFTER_COLLECT
from station.transport.base import BoardLink, QueueConnection

TARGET = Target(Transport.SERIAL, url="fake://board0")
WHOLE_RUN = [Step.CONNECT, Step.IDENTIFY, Step.READ_AS_FOUND, Step.PREFLIGHT, Step.COLLECT,
             Step.FIT, Step.JUDGE, Step.UNLOCK, Step.WRITE, Step.COMMIT, Step.READBACK,
             Step.RESET, Step.READBACK_AFTER_RESET, Step.VERIFY]


def fast_config(**completion: Any) -> Config:
    """The defaults, with the real-time waits of a run shrunk for an in-process board."""
    cfg = Config()
    return dataclasses.replace(
        cfg,
        timeouts=dataclasses.replace(cfg.timeouts, reset_s=0.3, no_data_s=2.0, reconnect_s=3.0,
                                     request_s=0.5, connect_s=0.5),
        completion=dataclasses.replace(cfg.completion, **completion),
    )


# -- the board: the mock firmware on a ramping chamber, reached in-process ---------------------


class RampSource:
    """A still board whose temperature ramps at `rate` °C/s of board time, offsets linear in T."""

    def __init__(self, t_start: float = -20.0, t_end: float = 85.0, rate: float = 1 / 30,
                 seed: int = 3) -> None:
        self.t_start, self.t_end, self.rate = t_start, t_end, rate
        self.rng = np.random.default_rng(seed)
        self.gyro_slope = np.array([0.010, -0.020, 0.005])
        self.gyro_at_25 = np.array([0.30, -0.10, 0.05])
        self.accel_slope = np.array([0.0004, -0.0002, 0.0003])
        self.accel_at_25 = np.array([0.010, -0.005, 0.008])

    def temperature(self, t: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return np.minimum(self.t_start + self.rate * t, self.t_end)

    def samples(self, t0_s: float, dt_s: float, n: int) -> SampleBlock:
        t = t0_s + dt_s * np.arange(n)
        temp = self.temperature(t)
        x = (temp - 25.0)[:, None]
        gyro = self.gyro_at_25 + self.gyro_slope * x + self.rng.normal(0, 0.002, (n, 3))
        accel = (np.array([0.0, 0.0, 1.0]) + self.accel_at_25 + self.accel_slope * x
                 + self.rng.normal(0, 0.0002, (n, 3)))
        return SampleBlock(t_s=t, temp_c=temp, gyro_dps=gyro, accel_g=accel)


class FakeBoard:
    """One mock board and its clock; each drain of its link while it streams moves board time
    by `step_s` (the chamber waits while the board does not stream: no real time in the test)."""

    def __init__(self, uid: bytes = bytes(range(12)), secret: bytes = DEMO_SECRET,
                 step_s: float = 20.0, faults: FaultConfig | None = None,
                 source: RampSource | None = None) -> None:
        self.source = source or RampSource()
        self.fw = python_board(BoardSpec(BoardIdentity(uid=uid, serial="IMU-T0001"), secret, self.source,
                                faults, rng=np.random.default_rng(1)))
        self.sim_t = 0.0
        self.step_s = step_s
        self.plugged = True
        self.frozen = False
        """No board time passes (a test holds the chamber while the station reconnects)."""
        self.lock = threading.Lock()
        self.requests: list[bytes] = []

    def answer(self, req: bytes) -> list[bytes]:
        with self.lock:
            self.requests.append(bytes(req))
            return [r for _, r in self.fw.handle_request(req, time.monotonic(), sim_t=self.sim_t)]

    def advance(self) -> npt.NDArray[Any]:
        with self.lock:
            if self.fw.streaming and not self.frozen:
                self.sim_t += self.step_s
            rows = self.fw.stream(self.sim_t, time.monotonic())
        return np.array([(s.seq, s.t_us, s.temp, s.gyro, s.accel, s.status) for s in rows],
                        dtype=SAMPLE_DTYPE)

    def stream_starts(self) -> int:
        return sum(1 for r in self.requests if r[:4] == bytes([0x31, 0x01, 0x02, 0x00]))


class FakeLink(BoardLink):
    """A BoardLink whose other end is a FakeBoard in this process."""

    transport = Transport.SERIAL

    def __init__(self, board: FakeBoard) -> None:
        super().__init__()
        self.board = board
        self.name = "fake"
        self._conn = QueueConnection("fake", self._send)

    def open(self) -> None:
        if not self.board.plugged:
            raise TransportError("fake: unplugged")
        self.lost.clear()
        self._conn.open()

    def close(self) -> None:
        self._conn.close()

    def connection(self) -> QueueConnection:
        return self._conn

    def _send(self, req: bytes) -> None:
        if not self.board.plugged:
            self.lost.set()
            raise TransportError("fake: unplugged")
        for resp in self.board.answer(req):
            self._conn.put(resp)

    def drain(self) -> npt.NDArray[Any]:
        if self.board.plugged:
            self._push_samples(self.board.advance())
        return super().drain()


class FakeRun:
    """The run as one board sees it (station.run.context.BoardContext), recording every call."""

    def __init__(self, config: Config, board: FakeBoard, *, secret: bytes | None = DEMO_SECRET,
                 resume: ResumeEntry | None = None, force: bool = False) -> None:
        self.index = 0
        self.config = config
        self.force = force
        self.board = board
        self._secret = secret
        self.collector = Collector(0, config)
        self.journal: list[Point] = []
        self.pump = Pump(config, [self.collector], self.journal.extend, sweep_end_s=None,
                         interval_s=0.001)
        self.steps: list[Step] = []
        self.events: list[str] = []
        self.nvm_records: list[NvmOutcome] = []
        self.results: list[BoardResult] = []
        self.aborted = threading.Event()
        self.resume = resume
        self.links: list[FakeLink] = []
        self.abort_at: Step | None = None
        self.abort_why = "aborted by operator"
        self.lag_s = 0.0

    @property
    def stream_rate_hz(self) -> int:
        return self.config.stream.rate_hz

    def no_data_s(self) -> float:
        return self.config.timeouts.no_data_s

    def run_aborted(self) -> bool:
        return self.aborted.is_set()

    def abort_reason(self) -> str:
        return self.abort_why

    def simulator_lag_s(self) -> float:
        return self.lag_s

    def secret(self) -> bytes:
        if self._secret is None:
            raise SecurityError("no product secret: set IMUCAL_SECRET (hex) or IMUCAL_SECRET_FILE")
        return self._secret

    def open_link(self, target: Target) -> BoardLink:
        link = FakeLink(self.board)
        self.links.append(link)
        return link

    def spare_ports(self, target: Target) -> list[str]:
        return []

    def claim_uid(self, uid: bytes) -> None:
        pass

    def resume_entry(self, uid_hex: str) -> ResumeEntry | None:
        entry, self.resume = self.resume, None
        return entry

    def restore_points(self) -> list[Point]:
        # what the engine does: an unfinished board's journal goes back into the bank
        if not hasattr(self, "_entry_points"):
            return []
        pts: list[Point] = self._entry_points
        del self._entry_points
        self.pump.restore(0, pts)
        return pts

    def fit(self) -> dict[str, tuple[SensorFit, np.ndarray]]:
        return self.pump.fit(0)

    def event(self, level: str, message: str) -> None:
        self.events.append(message)

    def step(self, step: Step) -> None:
        self.steps.append(step)
        if step == self.abort_at:
            self.aborted.set()

    def identified(self, target: Target, identity: Identity) -> None:
        pass

    def nvm(self, outcome: NvmOutcome) -> None:
        self.nvm_records.append(outcome)

    def finished(self, result: BoardResult) -> None:
        self.results.append(result)


def run_board(ctx: FakeRun, target: Target = TARGET) -> BoardResult:
    """One runner, its pump thread beside it, to the end (in the test's thread)."""
    runner = BoardRunner(ctx, target)
    ctx.pump.start()
    try:
        runner.run()
    finally:
        ctx.pump.stop()
    assert runner.result is not None and ctx.results == [runner.result]
    return runner.result


# -- the whole state machine ------------------------------------------------------------------


def test_a_board_walks_every_step_to_a_proven_write() -> None:
    board = FakeBoard()
    ctx = FakeRun(fast_config(), board)
    res = run_board(ctx)
    assert res.outcome == Outcome.PASS, res.reasons
    assert ctx.steps == WHOLE_RUN
    # the write is proven: the board boots the new slot with exactly these states
    assert res.nvm.written and res.nvm.verified and res.nvm.slot == 0 and res.nvm.sequence == 1
    rec = nvm.decode_record(board.fw.flash.read(0), board.fw.identity.uid)
    assert tuple(rec.gyro_state) == res.sensors["gyro"].state
    assert board.fw.active_slot == 0 and board.fw.flash.write_count == 1
    # every accepted point was journaled once, in order, and is what the board was written from
    assert ctx.journal == [dataclasses.replace(p) for p in ctx.collector.points()]
    assert [p.index for p in ctx.journal] == list(range(len(ctx.journal))) and res.points == len(ctx.journal)
    # the line came out of the ramp's truth
    assert res.sensors["gyro"].high.slope == pytest.approx((0.010, -0.020, 0.005), abs=5e-4)
    # the post-write check streamed the board's compensated output near zero
    assert res.nvm.post_write_residual is not None
    assert np.max(np.abs(res.nvm.post_write_residual[:3])) < 0.02


def test_a_wrong_secret_ends_the_board_at_the_preflight_before_the_sweep() -> None:
    board = FakeBoard(secret=b"another product's secret, 32 by!")
    ctx = FakeRun(fast_config(), board)
    res = run_board(ctx)
    assert res.outcome == Outcome.ERROR and res.failed_step == "preflight"
    assert "refused the key" in res.reasons[0]
    assert ctx.steps[-1] == Step.PREFLIGHT and board.stream_starts() == 0 and res.points == 0
    # one key was sent, and no other: a lockout is never risked
    assert sum(1 for r in board.requests if r[:2] == b"\x27\x02") == 1
    assert board.fw.flash.write_count == 0


def test_a_key_whose_answer_was_damaged_is_settled_by_the_transaction(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A damaged answer to SEND_KEY (each key is sent once, never repeated) measures one
    answer, not the link. KEY_ROUNDS times in one unlock (the keys before lost, the last taken
    but its answer damaged) ends that unlock; the transaction's next attempt unlocks and
    writes."""
    from station.transport.client import KEY_ROUNDS, BoardClient

    board = FakeBoard()
    ctx = FakeRun(fast_config(), board)
    real = BoardClient._send_key
    damaged: list[int] = []

    def send_key(self: BoardClient, key: bytes) -> None:
        if Step.UNLOCK in ctx.steps and len(damaged) < KEY_ROUNDS:
            damaged.append(1)
            if len(damaged) == KEY_ROUNDS:
                real(self, key)  # the last key reaches the board; the ones before did not
            raise LinkNoiseError("link too noisy: 100 % of answers damaged or lost during "
                                 "security access (1 damaged, 0 lost of 1 requests)", 1.0)
        real(self, key)

    monkeypatch.setattr(BoardClient, "_send_key", send_key)
    res = run_board(ctx)
    assert len(damaged) == KEY_ROUNDS and res.outcome == Outcome.PASS, res.reasons
    assert res.nvm.verified and board.fw.flash.write_count == 1
    assert any("attempt 1/" in e and "unlock" in e for e in ctx.events), ctx.events
    # every key that reached the board was right (the retry reconnects, so the board
    # relocked and took one fresh key): nothing counted towards its lockout
    assert sum(1 for r in board.requests if r[:2] == b"\x27\x02") == 3
    assert board.fw.core.security.attempts == 0 and board.fw.core.security.lockout_until is None


def test_no_secret_at_all_is_an_error_at_the_preflight() -> None:
    ctx = FakeRun(fast_config(), FakeBoard(), secret=None)
    res = run_board(ctx)
    assert res.outcome == Outcome.ERROR and res.failed_step == "preflight"
    assert "no product secret" in res.reasons[0]


def test_a_fit_outside_the_limits_fails_and_leaves_the_nvm_untouched() -> None:
    cfg = fast_config()
    cfg = dataclasses.replace(cfg, limits=dataclasses.replace(
        cfg.limits, gyro=dataclasses.replace(cfg.limits.gyro, slope_max=(0.005, 0.1, 0.1))))
    board = FakeBoard()
    ctx = FakeRun(cfg, board)
    res = run_board(ctx)
    assert res.outcome == Outcome.FAIL and any("slope gyro" in r for r in res.reasons)
    assert ctx.steps[-1] == Step.JUDGE and board.fw.flash.write_count == 0
    assert res.failed_step is None and not res.nvm.written


@pytest.mark.parametrize("at", [Step.PREFLIGHT, Step.COLLECT, Step.FIT])
def test_an_abort_stops_the_board_at_its_next_step(at: Step) -> None:
    board = FakeBoard()
    ctx = FakeRun(fast_config(), board)
    ctx.abort_at = at
    res = run_board(ctx)
    assert res.outcome == Outcome.ABORTED and res.reasons == ("aborted by operator",)
    assert board.fw.flash.write_count == 0
    assert ctx.steps[-1] == (at if at == Step.COLLECT else WHOLE_RUN[WHOLE_RUN.index(at)])


def test_an_abort_inside_the_nvm_transaction_waits_for_the_proof() -> None:
    board = FakeBoard()
    ctx = FakeRun(fast_config(), board)
    ctx.abort_at = Step.COMMIT
    res = run_board(ctx)
    # the write was proven before the board stopped: never an unproven write the operator missed
    assert res.nvm.written and res.nvm.verified
    assert ctx.steps[-1] == Step.VERIFY


def test_a_link_lost_while_collecting_is_reconnected_and_keeps_its_points() -> None:
    board = FakeBoard()
    ctx = FakeRun(fast_config(), board)
    runner = BoardRunner(ctx, TARGET)
    ctx.pump.start()
    thread = threading.Thread(target=runner.run)
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while len(ctx.collector.points()) < 15 and time.monotonic() < deadline:
            time.sleep(0.002)
        kept = ctx.collector.points()
        board.frozen, board.plugged = True, False
        runner.link.lost.set()
        while runner.progress().step != Step.LOST and time.monotonic() < deadline:
            time.sleep(0.002)
        assert runner.progress().step == Step.LOST
        board.plugged = True
        while runner.progress().step != Step.COLLECT and time.monotonic() < deadline:
            time.sleep(0.002)
        board.frozen = False
        thread.join(30)
    finally:
        ctx.pump.stop()
    res = runner.result
    assert res is not None and res.outcome == Outcome.PASS, res.reasons if res else None
    assert "link lost; trying to reconnect" in ctx.events and "reconnected" in ctx.events
    assert ctx.collector.points()[: len(kept)] == kept and board.stream_starts() >= 3


# -- the resume entry points ------------------------------------------------------------------


def _finished_points(n: int = 40) -> list[Point]:
    """A journal like the one a full sweep leaves: points 2.5 °C apart over both pieces."""
    out = []
    for i in range(n):
        t = -20.0 + 2.5 * i
        x = t - 25.0
        out.append(Point(board=0, index=i, t_us=i * 10_000_000, temperature=t,
                         gyro=(0.3 + 0.01 * x, -0.1 - 0.02 * x, 0.05 + 0.005 * x),
                         accel=(0.01 + 0.0004 * x, -0.005 - 0.0002 * x, 0.008 + 0.0003 * x)))
    return out


def test_a_board_that_passed_before_the_crash_is_not_touched_again() -> None:
    board = FakeBoard()
    done = BoardResult(board=0, port="fake://board0", transport="serial", uid=bytes(range(12)).hex(),
                       serial="IMU-T0001", firmware="1.0.0", outcome=Outcome.PASS, reasons=(),
                       failed_step=None, marginal=False, sensors={}, checks=(),
                       nvm=NvmOutcome(written=True, verified=True, sequence=1, slot=0), points=40,
                       rejected_windows=0, stats={})
    ctx = FakeRun(fast_config(), board, resume=ResumeEntry(0, (), "done", done, {}))
    res = run_board(ctx)
    assert res is done and ctx.steps == [Step.CONNECT, Step.IDENTIFY]
    assert board.stream_starts() == 0 and board.fw.flash.write_count == 0


@pytest.mark.parametrize("step", sorted(AFTER_COLLECT))
def test_a_board_resumed_after_collecting_uses_its_journal_and_does_not_stream_for_points(step: str) -> None:
    board = FakeBoard()
    pts = _finished_points()
    found = {"active_slot": None, "slot_valid": [False, False], "slot_seq": [0, 0], "write_count": 0}
    ctx = FakeRun(fast_config(), board, resume=ResumeEntry(0, tuple(pts), step, None, found))
    ctx._entry_points = pts  # type: ignore[attr-defined]  # what the engine hands back from the journal
    res = run_board(ctx)
    assert res.outcome == Outcome.PASS, res.reasons
    assert res.points == len(pts) and ctx.journal == []  # nothing new was collected or journaled
    assert board.stream_starts() == 1  # only the post-write verification streams
    assert res.nvm.as_found == found  # the as-found of the interrupted run


def test_a_write_that_landed_before_the_crash_is_proven_not_repeated() -> None:
    board = FakeBoard()
    pts = _finished_points()
    # the interrupted run had committed exactly the record these points give
    first = FakeRun(fast_config(), board, resume=ResumeEntry(0, tuple(pts), "commit", None, {}))
    first._entry_points = list(pts)  # type: ignore[attr-defined]
    assert run_board(first).outcome == Outcome.PASS
    assert board.fw.flash.write_count == 1
    board.fw.reset(time.monotonic())
    again = FakeRun(fast_config(), board, resume=ResumeEntry(0, tuple(pts), "readback", None, {}))
    again._entry_points = list(pts)  # type: ignore[attr-defined]
    res = run_board(again)
    assert res.outcome == Outcome.PASS and res.nvm.verified
    assert board.fw.flash.write_count == 1  # proven, not written again
    assert Step.COMMIT not in again.steps
    assert any("already holds this calibration" in e for e in again.events)


# -- the engine around runners: fake links, the real pump thread ------------------------------


def test_the_engine_runs_boards_independently_through_its_link_factory() -> None:
    good, locked = FakeBoard(uid=b"G" * 12), FakeBoard(uid=b"W" * 12, secret=b"W" * 32)
    boards = {"fake://good": good, "fake://other": locked}
    targets = [Target(Transport.SERIAL, url=u) for u in boards]
    journal: list[Point] = []

    class Sink:
        def __getattr__(self, name: str) -> Any:
            if name == "journal_points":
                return lambda run_id, pts: journal.extend(pts)
            return lambda *a, **k: None

    eng = Engine(fast_config(), targets, secret=lambda: DEMO_SECRET, store=Sink(),
                 link_factory=lambda t: FakeLink(boards[t.url]))
    eng.pump.interval_s = 0.001
    eng.start()
    try:
        assert eng.wait(60)
    finally:
        eng.close()
    run = eng.result()
    by_url = {b.port: b for b in run.boards}
    assert by_url["fake://good"].outcome == Outcome.PASS
    assert by_url["fake://other"].outcome == Outcome.ERROR
    assert by_url["fake://other"].failed_step == "preflight"
    # the journal holds the passing board's points, once each
    assert journal == eng.points_of(0) and len(journal) == by_url["fake://good"].points
    view = eng.board_view(0)
    assert view is not None and view.identity is not None and view.identity.uid == b"G" * 12
    assert eng.snapshot()[1].outcome == Outcome.ERROR


# -- the collector and the pump on their own ------------------------------------------------------


def _block(t0_s: float, n: int, rate: float, temp: float, gyro: float = 0.0,
           seq0: int = 0) -> npt.NDArray[Any]:
    arr = np.zeros(n, dtype=SAMPLE_DTYPE)
    arr["seq"] = (seq0 + np.arange(n)) % 65536
    arr["t_us"] = ((t0_s + np.arange(n) / rate) * 1e6).astype(np.uint32)
    arr["temp"] = int(round(temp * 100))
    arr["gyro"] = [int(round(gyro * 131)), 0, 0]
    arr["accel"] = [0, 0, 16384]
    return arr


class BlockLink(BoardLink):
    """A link that hands out the blocks a test queued."""

    def __init__(self) -> None:
        super().__init__()
        self.blocks: list[npt.NDArray[Any]] = []

    def open(self) -> None:  # never opened: the test only drains it
        raise NotImplementedError

    def close(self) -> None:
        pass

    def connection(self) -> Any:
        raise NotImplementedError

    def drain(self) -> npt.NDArray[Any]:
        for b in self.blocks:
            self._push_samples(b)
        self.blocks = []
        return super().drain()


def test_the_collector_turns_samples_into_points_only_while_collecting() -> None:
    cfg = Config()
    c = Collector(0, cfg)
    link = BlockLink()
    c.attach(link)
    c.configure(Scales())
    journal: list[Point] = []
    pump = Pump(cfg, [c], journal.extend)
    link.blocks.append(_block(0, 40, 10.0, 20.0))
    pump.pump_once()
    assert c.points() == [] and journal == []  # idle: drained and dropped
    c.set_mode(Mode.COLLECT)
    seq = 40
    for k, temp in enumerate((20.0, 21.5, 23.0)):
        link.blocks.append(_block(4.0 * (k + 1), 40, 10.0, temp, gyro=0.5, seq0=seq))
        seq += 40
        pump.pump_once()
    link.blocks.append(_block(16.0, 40, 10.0, 23.0, seq0=seq))
    pump.pump_once()
    assert [p.temperature for p in c.points()] == pytest.approx([20.0, 21.5, 23.0], abs=0.01)
    assert journal == c.points()
    assert c.view().n_low == 3 and c.view().temperature == pytest.approx(23.0)


def _stall_rig() -> tuple[Collector, BlockLink, Pump]:
    """A collecting board whose stall timeout is 60 s of board time (0.5 °C)."""
    cfg = dataclasses.replace(Config(), completion=dataclasses.replace(
        Config().completion, stall_timeout_s=60.0, stall_dt_c=0.5))
    c = Collector(0, cfg)
    link = BlockLink()
    c.attach(link)
    c.configure(Scales())
    c.set_mode(Mode.COLLECT)
    return c, link, Pump(cfg, [c], lambda pts: None)


def test_completion_is_judged_on_the_board_clock() -> None:
    c, link, pump = _stall_rig()
    # 50 s of board time at one temperature: not yet a stall, however long the test waits
    for k in range(12):
        link.blocks.append(_block(4.0 * k, 40, 10.0, 30.0, seq0=40 * k))
        pump.pump_once()
    assert not c.done.is_set()
    for k in range(12, 20):
        link.blocks.append(_block(4.0 * k, 40, 10.0, 30.0, seq0=40 * k))
        pump.pump_once()
    assert c.done.is_set() and c.reason.startswith("stall timeout")


def test_a_gap_in_the_data_is_not_a_stall() -> None:
    """A link lost for 20 real s at x55 is 1,100 s of board time without a sample: the
    first samples after it must not end collection as a stall (issue 19: 18 CAN boards
    FAILed coverage that way), while the same board time with data at one temperature does."""
    c, link, pump = _stall_rig()
    for k in range(5):
        link.blocks.append(_block(4.0 * k, 40, 10.0, 30.0, seq0=40 * k))
        pump.pump_once()
    # 1,100 s later: a part of a window (nothing closed yet), then whole windows at the same
    # temperature (a soak): the gap does not count, the 40 s of data after it do not reach 60 s
    t0, seq = 1116.0, 200
    link.blocks.append(_block(t0, 10, 10.0, 30.0, seq0=seq))
    pump.pump_once()
    assert not c.done.is_set(), c.reason
    for k in range(1, 10):
        link.blocks.append(_block(t0 + 4.0 * k, 40, 10.0, 30.0, seq0=seq + 40 * k))
        pump.pump_once()
    assert not c.done.is_set(), c.reason
    for k in range(10, 20):
        link.blocks.append(_block(t0 + 4.0 * k, 40, 10.0, 30.0, seq0=seq + 40 * k))
        pump.pump_once()
    assert c.done.is_set() and c.reason.startswith("stall timeout")


def test_the_sweep_end_completes_collection() -> None:
    cfg = Config()
    c = Collector(0, cfg)
    link = BlockLink()
    c.attach(link)
    c.configure(Scales())
    c.set_mode(Mode.COLLECT)
    pump = Pump(cfg, [c], lambda pts: None, sweep_end_s=10.0)
    for k in range(4):
        link.blocks.append(_block(4.0 * k, 40, 10.0, 20.0 + k, seq0=40 * k))
        pump.pump_once()
    assert c.done.is_set() and c.reason == "end of the chamber sweep"


def test_verification_windows_are_kept_apart_from_the_calibration() -> None:
    cfg = Config()
    c = Collector(0, cfg)
    link = BlockLink()
    c.attach(link)
    c.configure(Scales())
    c.set_mode(Mode.VERIFY)
    journal: list[Point] = []
    pump = Pump(cfg, [c], journal.extend)
    for k in range(4):
        link.blocks.append(_block(4.0 * k, 40, 10.0, 30.0 + 2 * k, seq0=40 * k))
        pump.pump_once()
    assert len(c.still_verify_windows()) == 3 and journal == [] and c.points() == []


# -- the NVM transaction's rules ------------------------------------------------------------------


UID = bytes(range(12))


def _record(seq: int, uid: bytes = UID) -> bytes:
    states = {s: tuple([0.0] * 34 + [float("nan")]) for s in ("gyro", "accel")}
    pts = _finished_points(4)
    return nvm_txn.build_record(Config(), uid, pts, states, seq, cal_time=0)


def test_the_commit_goes_to_the_slot_the_board_did_not_boot_from() -> None:
    assert nvm_txn.commit_slot((nvm.ERASED, nvm.ERASED), UID) == 0
    assert nvm_txn.commit_slot((_record(1), nvm.ERASED), UID) == 1
    assert nvm_txn.commit_slot((_record(1), _record(2)), UID) == 0
    assert nvm_txn.commit_slot((_record(3), _record(2)), UID) == 1


def test_a_record_is_bound_to_its_board() -> None:
    rec = _record(1)
    assert nvm.decode_record(rec, UID).uid == UID
    with pytest.raises(nvm.NvmBindingError):
        nvm.decode_record(rec, b"X" * 12)


def test_a_landed_record_is_recognised_by_its_states() -> None:
    rec = _record(1)
    states = {s: tuple([0.0] * 34 + [float("nan")]) for s in ("gyro", "accel")}
    assert nvm_txn.landed_record((nvm.ERASED, rec), UID, states) == (1, rec)
    other = {s: tuple([1.0] * 34 + [float("nan")]) for s in ("gyro", "accel")}
    assert nvm_txn.landed_record((nvm.ERASED, rec), UID, other) is None
    assert nvm_txn.landed_record((nvm.ERASED, rec), b"X" * 12, states) is None


def test_readback_verify_and_after_reset_rules() -> None:
    rec = _record(1)
    assert nvm_txn.readback_error(rec, rec) is None
    torn = rec[:100] + bytes([rec[100] ^ 1]) + rec[101:]
    assert nvm_txn.readback_error(torn, rec) == "readback differs from the record written (first byte 100)"
    crc = nvm.record_crc(rec)
    assert nvm_txn.verify_error(VerifyResult(0, True, 1, crc), rec, 1) is None
    assert "valid=False" in (nvm_txn.verify_error(VerifyResult(0, False, 1, crc), rec, 1) or "")
    assert nvm_txn.verify_error(VerifyResult(0, True, 2, crc), rec, 1) is not None
    ok = NvmStatus(active_slot=0, slot_valid=(True, False), staged=False, slot_seq=(1, 0), write_count=1)
    assert nvm_txn.after_reset_error(ok, rec, 0, 1, rec) is None
    old = dataclasses.replace(ok, active_slot=1)
    assert "after reset the board runs slot 1" in (nvm_txn.after_reset_error(old, rec, 0, 1, rec) or "")
    assert nvm_txn.after_reset_error(ok, torn, 0, 1, rec) == "after reset the active record differs from the one written"


def test_the_compensated_output_beyond_the_calibrated_range_is_our_lines_extrapolation() -> None:
    from firmware_protocol.estimator import EstimatorBank
    from station.run.pump import estimator_config

    pts = _finished_points()
    bank = EstimatorBank(1, estimator_config(Config()))
    for p in pts:
        bank.add(0, p.temperature, p.gyro)
    fit = bank.fit(0)
    inside = nvm_txn.expected_compensated_offset({"gyro": fit, "accel": None}, pts, 30.0)
    assert np.all(inside["gyro"] == 0) and np.all(inside["accel"] == 0)
    t_max = max(p.temperature for p in pts)
    beyond = nvm_txn.expected_compensated_offset({"gyro": fit, "accel": None}, pts, t_max + 5.0)
    assert beyond["gyro"] == pytest.approx(np.asarray(fit.offset(t_max + 5)) - np.asarray(fit.offset(t_max)))


def test_a_timeout_is_what_a_busy_can_bus_looks_like_to_the_client() -> None:
    """The gate's bus-busy is udsoncan's TimeoutException, so the client retries and counts it."""
    from station.transport.base import LinkStats
    from station.transport.can import GatedConnection

    gate = threading.BoundedSemaphore(1)
    stats = LinkStats()

    class Inner:
        def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
            pass

        def empty_rxqueue(self) -> None:
            pass

    holder = GatedConnection(Inner(), gate, "a", stats, gate_timeout_s=0.01)
    waiter = GatedConnection(Inner(), gate, "b", stats, gate_timeout_s=0.01)
    holder.specific_send(b"\x22\xf1\x80")
    assert holder.held
    with pytest.raises(TimeoutException, match="bus busy"):
        waiter.specific_send(b"\x22\xf1\x80")
    assert not waiter.held and stats.bus_busy == 1
    waiter.empty_rxqueue()  # releases nothing it does not hold: the semaphore is not over-released
    holder.empty_rxqueue()
    assert gate.acquire(timeout=0) and not gate.acquire(timeout=0)


def test_a_straggling_answer_never_makes_the_key_wrong() -> None:
    """A retried request answered twice must not turn into a wrong key (a lockout step).

    The board checks a key against the last seed it sent. Here the answer to the first seed
    request comes late, behind a stale answer of an earlier request, so the client retries and
    then reads the *first* seed as the answer to the second: a key for that seed would be
    refused. The client must notice the retry and ask for a seed again on a quiet link.
    """
    from station.transport.client import BoardClient

    board = FakeBoard()
    held: list[bytes] = []

    class Straggling(FakeLink):
        stage = 0

        def _send(self, req: bytes) -> None:
            answers = self.board.answer(req)
            if self.stage == 0 and req == b"\x10\x03":
                self.stage = 1
                held.append(answers[0])  # the same answer again, late (a retried request's)
            elif self.stage == 1 and req == b"\x27\x01":
                self.stage = 2
                self._conn.put(held.pop())  # the straggler arrives during the seed request ...
                held.append(answers[0])  # ... and this seed only after the next request
                return
            elif self.stage == 2:
                self.stage = 3
                self._conn.put(held.pop())
            for a in answers:
                self._conn.put(a)

    link = Straggling(board)
    link.open()
    client = BoardClient(link.connection(), request_timeout=0.3, retries=3, p2_star=1.0)
    client.unlock(DEMO_SECRET, board.fw.identity.uid)
    assert board.fw.unlocked
    keys = [r for r in board.requests if r[:2] == b"\x27\x02"]
    assert len(keys) == 1 and board.fw.counters.nrc_sent[0x35] == 0


def test_a_seed_late_beyond_every_quiet_window_is_waited_for_not_keyed() -> None:
    """A stalled host (the GIL, the ISO-TP threads of a full chamber) gets answers in order
    but late, later than any quiet window. Here the first seed request times out, its retry
    gets the first seed (so that round is not keyed), and the retry's own seed is still on
    its way when the next seed is asked: it would answer the new request, and the key for it
    would be refused (fresh-clone CI, 64 boards: "board refused the key"). The client waits
    for the answer it is owed, then keys a clean seed, once."""
    from station.model import Transport
    from station.transport.client import BoardClient

    board = FakeBoard()
    pipe: list[tuple[float, bytes]] = []  # (due, answer): the stalled host's receive path
    cv = threading.Condition()
    seeds = 0

    class Stalled(FakeLink):
        transport = Transport.CAN  # an 18-byte seed is multi-frame: each attempt waits N_Bs

        def _send(self, req: bytes) -> None:
            nonlocal seeds
            answers = self.board.answer(req)
            seeds += req[:2] == b"\x27\x01"
            delay = 1.5 if req[:2] == b"\x27\x01" and seeds <= 2 else 0.0
            with cv:
                due = pipe[-1][0] if pipe else 0.0
                for a in answers:  # in order: no answer overtakes an earlier one
                    due = max(due, time.monotonic() + delay)
                    pipe.append((due, a))
                cv.notify()

    link = Stalled(board)
    link.open()
    link._conn.board_link = link  # type: ignore[attr-defined]  # the client reads the transport
    stop = threading.Event()

    def deliver() -> None:
        while not stop.is_set():
            with cv:
                if not pipe or pipe[0][0] > time.monotonic():
                    cv.wait(0.005)
                    continue
                _, answer = pipe.pop(0)
            link._conn.put(answer)

    t = threading.Thread(target=deliver, daemon=True)
    t.start()
    try:
        client = BoardClient(link.connection(), request_timeout=1.0, retries=3, p2_star=1.0)
        client.unlock(DEMO_SECRET, board.fw.identity.uid)
    finally:
        stop.set()
        t.join(1)
    assert board.fw.unlocked and seeds == 3
    keys = [r for r in board.requests if r[:2] == b"\x27\x02"]
    assert len(keys) == 1 and board.fw.counters.nrc_sent[0x35] == 0
