"""The run engine: one explicit state machine per board, all boards in one process.

Threads, and why: each board has a runner thread that walks the steps of
`model.Step` with blocking service calls (every one with a timeout), so a slow
or vanished board only ever blocks its own thread. One pump thread drains the
samples of every board, builds windows, and feeds all accepted points of all
boards into the estimator bank in one vectorised call; it journals each
accepted point before anything else uses it. Front ends (CLI, TUI) read
`snapshot()` and call `abort()`, `abort_board()`, `retry_board()`; they hold no
calibration logic.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from firmware_protocol import nvm
from firmware_protocol.errors import EstimatorError, NvmError
from firmware_protocol.estimator import (
    EstimatorBank,
    EstimatorConfig,
    Model,
    SensorEstimator,
    SensorFit,
)
from firmware_protocol.messages import Scales
from firmware_protocol.services import DID, PROTOCOL_VERSION, Identity, Session

from . import __version__
from .binning import Candidate, GateBinner
from .client import BoardClient
from .config import Config
from .errors import (
    DeviceError,
    LinkNoiseError,
    RecordError,
    SecurityError,
    ServiceError,
    StationError,
    TransportError,
)
from .judge import judge, limits_as_data, sensor_result
from .links import BoardLink, CanBusHub, CanLink, SerialLink, wait_until
from .model import (
    BoardResult,
    NvmOutcome,
    Outcome,
    Point,
    RunInfo,
    RunResult,
    SensorResult,
    Step,
)
from .windows import Window, WindowBuilder

log = logging.getLogger(__name__)
MODELS = {"weighted": Model.WEIGHTED, "ols": Model.OLS, "hinge": Model.HINGE}
NVM_STEPS = {s.value for s in (Step.UNLOCK, Step.WRITE, Step.COMMIT, Step.READBACK, Step.RESET,
                              Step.READBACK_AFTER_RESET, Step.VERIFY)}
SENSORS = ("gyro", "accel")


@dataclass(frozen=True)
class Target:
    """Where a board is: a serial URL, or a node on a CAN bus."""

    transport: str
    url: str = ""
    interface: str = ""
    channel: str = ""
    node_id: int = 0
    port: int = 0
    truth: dict[str, Any] | None = None
    """Simulated boards: the mock's truth, reported next to the estimate."""

    @property
    def label(self) -> str:
        if self.transport == "serial":
            return self.url
        return f"{self.interface}:{self.channel}:{self.node_id}"


@dataclass
class BoardProgress:
    """What the operator sees of one board (copied out by `snapshot()`)."""

    board: int
    port: str
    transport: str
    step: Step = Step.PENDING
    serial: str = ""
    uid: str = ""
    temperature: float | None = None
    n_low: int = 0
    n_high: int = 0
    span_low: float = 0.0
    span_high: float = 0.0
    coverage: float = 0.0
    rejected: int = 0
    residual: float | None = None
    outcome: Outcome | None = None
    reason: str = ""
    marginal: bool = False
    attempt: int = 1
    log: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class ResumeEntry:
    """What an interrupted run left of one board."""

    board: int
    points: tuple[Point, ...]
    step: str | None
    result: BoardResult | None
    """Set only when the board had finished PASS with a verified write."""
    as_found: dict[str, Any]


_AFTER_COLLECT = frozenset(s.value for s in (
    Step.FIT, Step.JUDGE, Step.UNLOCK, Step.WRITE, Step.COMMIT, Step.READBACK, Step.RESET,
    Step.READBACK_AFTER_RESET, Step.VERIFY,
))
"""Steps of an interrupted run after which a resumed board does not collect again."""


class _Abort(Exception):
    """Raised inside a runner when the operator aborted this board or the run."""


class _Lost(Exception):
    """The link vanished during a step that can be continued after reconnecting."""


class BoardRunner:
    """The state machine of one board."""

    def __init__(self, engine: Engine, index: int, target: Target) -> None:
        self.engine = engine
        self.index = index
        self.target = target
        self.cfg = engine.config
        self.link: BoardLink = engine._make_link(target)
        self.client: BoardClient | None = None
        self.identity: Identity | None = None
        self.progress = BoardProgress(index, target.label, target.transport)
        self.windows: WindowBuilder | None = None
        self.points: list[Point] = []
        self.collecting = False
        self.verifying = False
        self.verify_windows: deque[Window] = deque(maxlen=64)
        est = self.cfg.estimator
        self.binner = GateBinner(est.min_dt_c, est.breakpoint_c, self.cfg.window.merge_until_gate)
        self.done_collecting = threading.Event()
        self.abort_flag = threading.Event()
        self.collect_reason = ""
        self.as_found: dict[str, Any] = {}
        self.slots: tuple[bytes, bytes] = (nvm.ERASED, nvm.ERASED)
        self.result: BoardResult | None = None
        self.last_sample_real = time.monotonic()
        self.stall_anchor: tuple[float, int] | None = None
        self.board_t0: int | None = None
        self.thread: threading.Thread | None = None
        self.failed_step: str | None = None
        self.nvm_out = NvmOutcome()
        self.lock = threading.Lock()
        self.in_transaction = False
        """Once the write starts, an abort waits for the proof (bounded by timeouts):
        a board is never left with an unproven write the operator was not told about."""
        self.resumed: ResumeEntry | None = None
        self.board_comp: _BoardCompensation | None = None
        """The calibration the board boots from: it compensates the stream with it."""

    # -- helpers ----------------------------------------------------------
    def say(self, message: str, level: int = logging.INFO) -> None:
        stamp = datetime.now(UTC).strftime("%H:%M:%S")
        with self.lock:
            self.progress.log.append(f"{stamp} {message}")
            del self.progress.log[:-200]
        log.log(level, "board %d (%s): %s", self.index, self.target.label, message)
        self.engine._event(self.index, "info" if level <= logging.INFO else "warning", message)

    def step(self, step: Step) -> None:
        if not self.in_transaction:
            self.check_abort()
        with self.lock:
            self.progress.step = step
        self.engine._set_step(self.index, step)

    def check_abort(self) -> None:
        if self.abort_flag.is_set() or self.engine.abort_event.is_set():
            raise _Abort()

    def _client(self) -> BoardClient:
        if self.client is None:
            raise TransportError("not connected")
        return self.client

    # -- life cycle -------------------------------------------------------
    def start(self) -> None:
        self.thread = threading.Thread(target=self.run, name=f"board {self.index}", daemon=True)
        self.thread.start()

    def run(self) -> None:
        try:
            self.result = self._run()
        except Exception as exc:  # noqa: BLE001 - the last line of defence of one board
            log.exception("board %d crashed", self.index)
            self.result = self._finish(Outcome.ERROR, [f"station error: {exc!r}"])
        finally:
            self._disconnect()
            self.engine._board_finished(self)

    def _disconnect(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        try:
            self.link.close()
        except Exception:  # noqa: BLE001
            pass

    def _connect(self, patient: bool = True) -> None:
        deadline = time.monotonic() + (self.cfg.timeouts.connect_s if patient else 0.0)
        while True:
            self.check_abort()
            try:
                self.link.open()
                break
            except TransportError as exc:
                if time.monotonic() > deadline:
                    raise
                self.say(f"waiting for port: {exc}", logging.DEBUG)
                time.sleep(0.5)
        t = self.cfg.timeouts
        self.client = BoardClient(
            self.link.connection(), request_timeout=t.request_s, retries=self.cfg.retries.service
        )

    def _run(self) -> BoardResult:
        try:
            self.step(Step.CONNECT)
            self._connect()
            self.step(Step.IDENTIFY)
            self._identify()
            if self.resumed is not None and self.resumed.result is not None:
                self.say("already calibrated and verified in the interrupted run; not repeated")
                return self.resumed.result
            self.step(Step.READ_AS_FOUND)
            self._read_as_found()
            self.step(Step.COLLECT)
            self._collect()
            self.step(Step.FIT)
            results = self._fit()
            self.step(Step.JUDGE)
            checks, reasons, marginal = judge(self.cfg, results, self.points)
            self._checks = checks
            self._results = results
            with self.lock:
                self.progress.marginal = marginal
                gr = results["gyro"].residual_rms
                self.progress.residual = gr
            if reasons and not self.engine.force:
                self.say(f"FAIL: {reasons[0]}" + (f" (+{len(reasons) - 1} more)" if len(reasons) > 1 else ""))
                return self._finish(Outcome.FAIL, reasons, marginal=marginal)
            if reasons:
                self.say("limits failed but --force given: writing anyway")
            self._transaction(results)
            return self._finish(Outcome.PASS if not reasons else Outcome.FAIL, reasons, marginal)
        except _Abort:
            self.say("aborted")
            return self._finish(Outcome.ABORTED, ["aborted by operator"])
        except SecurityError as exc:
            self.failed_step = self.progress.step.value
            self.say(f"security: {exc}", logging.WARNING)
            return self._finish(Outcome.ERROR, [f"{self.progress.step.value}: {exc}"])
        except (StationError, _Lost) as exc:
            self.failed_step = self.progress.step.value
            self.say(f"error in {self.progress.step.value}: {exc}", logging.WARNING)
            return self._finish(Outcome.ERROR, [f"{self.progress.step.value}: {exc}"])

    # -- steps ----------------------------------------------------------
    def _identify(self) -> None:
        ident = self._client().identity()
        if ident.protocol_version >> 8 > PROTOCOL_VERSION >> 8:
            raise DeviceError(f"board speaks protocol {ident.protocol_version:#06x}, newer than ours")
        if ident.nvm_layout_version > nvm.LAYOUT_VERSION:
            raise DeviceError(f"board NVM layout {ident.nvm_layout_version} is newer than ours")
        if self.identity is not None and ident.uid != self.identity.uid:
            raise DeviceError(
                f"a different board answered on this port (UID {ident.uid.hex()}, expected {self.identity.uid.hex()})"
            )
        self.engine._claim_uid(self.index, ident.uid)
        first = self.identity is None
        self.identity = ident
        if first:
            self.resumed = self.engine._resume_entry(self, ident.uid.hex())
        with self.lock:
            self.progress.serial = ident.serial
            self.progress.uid = ident.uid.hex()
        self.engine._board_identified(self)
        self.windows = WindowBuilder(
            self.cfg, Scales(ident.gyro_lsb, ident.accel_lsb, ident.temp_lsb),
            can=self.target.transport == "can",
        )
        fw = ".".join(str(v) for v in ident.fw_version)
        self.say(f"identified {ident.serial} uid {ident.uid.hex()} fw {fw}")

    def _read_nvm(self) -> dict[str, Any]:
        c = self._client()
        status = c.nvm_status()
        self.slots = (c.read_slot(0), c.read_slot(1))
        out: dict[str, Any] = {
            "active_slot": status.active_slot,
            "slot_valid": list(status.slot_valid),
            "slot_seq": list(status.slot_seq),
            "write_count": status.write_count,
        }
        if status.active_slot is not None:
            try:
                rec = nvm.decode_record(self.slots[status.active_slot], self.identity.uid if self.identity else None)
                out["active"] = {
                    "sequence": rec.sequence,
                    "cal_time": rec.cal_time,
                    "station_id": rec.station_id,
                    "crc32": nvm.record_crc(self.slots[status.active_slot]),
                }
            except nvm.NvmError as exc:  # type: ignore[attr-defined]
                out["active_error"] = str(exc)
        return out

    def _read_as_found(self) -> None:
        self.as_found = self._read_nvm()
        # A board that already holds a calibration streams compensated samples (SPEC
        # §8.6); the estimator needs raw offsets, so the pump adds that compensation back.
        self.board_comp = _BoardCompensation.of(
            self.slots, self.as_found["active_slot"], self.identity.uid if self.identity else b""
        )
        if self.board_comp is not None:
            self.say("board streams with its active calibration; the station measures through it")
        if self.resumed is not None and self.resumed.as_found:
            # the NVM as found is what the board held before the interrupted run
            self.as_found = dict(self.resumed.as_found)
        self.engine._save_nvm(self)
        self.say(
            f"NVM as found: active slot {self.as_found['active_slot']}, seq {self.as_found['slot_seq']}"
        )

    def _start_stream(self) -> None:
        assert self.windows is not None
        self.link.discard_samples()
        self.windows.restart()
        self.last_sample_real = time.monotonic()
        if isinstance(self.link, CanLink):
            self.link.reset_stream()
        self._client().start_stream(self.cfg.stream.rate_hz)

    def _stop_stream(self) -> None:
        try:
            self._client().stop_stream()
        except (StationError, OSError) as exc:
            self.say(f"stop stream: {exc}", logging.DEBUG)

    def _collect(self) -> None:
        self.engine._restore_points(self)
        if self.resumed is not None and self.resumed.step in _AFTER_COLLECT and self.points:
            # The interrupted run had finished collecting: its journaled points are the
            # calibration, possibly already written. Collecting more would change the
            # states, so a landed write could not be recognised and would be repeated.
            self.say(f"collection had finished before the interruption (last step "
                     f"{self.resumed.step}): using the {len(self.points)} journaled points")
            return
        self._start_stream()
        self.collecting = True
        try:
            while not self.done_collecting.wait(0.1):
                self.check_abort()
                if self.link.lost.is_set() or (
                    time.monotonic() - self.last_sample_real > self.cfg.timeouts.no_data_s
                ):
                    self.collecting = False
                    self._reconnect()
                    self._start_stream()
                    self.collecting = True
        finally:
            self.collecting = False
        self.say(f"collection done: {self.collect_reason}")
        self._stop_stream()

    def _reconnect(self) -> None:
        """The link vanished: try its port, then other ports, for the same UID.

        A USB adapter that is plugged back into another socket comes back
        under another name; the board is the same if its UID is, and
        collection continues with every point kept.
        """
        with self.lock:
            self.progress.step = Step.LOST
        self.say("link lost; trying to reconnect", logging.WARNING)
        self._disconnect()
        deadline = time.monotonic() + self.cfg.timeouts.reconnect_s
        while time.monotonic() < deadline:
            self.check_abort()
            if self._try_target(self.target, patient=True):
                self.say("reconnected")
                return
            for url in self.engine.spare_ports(self):
                if self._try_target(dataclasses.replace(self.target, url=url), patient=False):
                    self.say(f"found on another port: {url}")
                    return
            time.sleep(1.0)
        raise _Lost(f"board did not come back within {self.cfg.timeouts.reconnect_s:g} s")

    def _try_target(self, target: Target, patient: bool) -> bool:
        old_link, old_target = self.link, self.target
        if target != old_target:
            self.link = self.engine._make_link(target)
            self.target = target
        try:
            self._connect(patient=patient)
            # a port where nobody (or somebody else) answers must not eat the sweep
            self._client().set_timing(0.5, 1, 1.0)
            self._identify()  # refuses another board's UID
            t = self.cfg.timeouts
            self._client().set_timing(t.request_s, self.cfg.retries.service)
        except (StationError, OSError) as exc:
            self.say(f"reconnect via {target.label}: {exc}", logging.DEBUG)
            self._disconnect()
            self.link, self.target = old_link, old_target
            return False
        with self.lock:
            self.progress.step = Step.COLLECT
            self.progress.port = target.label
        return True

    def _fit(self) -> dict[str, SensorResult]:
        bp = self.cfg.estimator.breakpoint_c
        model = MODELS[self.cfg.estimator.model]
        out = {}
        self._fits = {}
        for sensor in SENSORS:
            bank = self.engine.banks[sensor]
            with self.engine.bank_lock:
                fit: SensorFit = bank.fit(self.index, model)
                state = bank.get_state(self.index).copy()
            self._fits[sensor] = fit
            out[sensor] = sensor_result(sensor, fit, self.points, state, bp)
        return out

    def _build_record(self, results: dict[str, SensorResult], sequence: int) -> bytes:
        assert self.identity is not None
        e = self.cfg.estimator
        temps = [p.temperature for p in self.points]
        rec = nvm.NvmRecord(
            sequence=sequence,
            uid=self.identity.uid,
            model=int(MODELS[e.model]),
            flags=nvm.NvmRecord.FLAG_CENTRED,
            breakpoint=e.breakpoint_c,
            t_ref=e.breakpoint_c,
            min_dt=e.min_dt_c,
            n_cap=e.n_cap,
            decay=e.decay,
            t_min=min(temps),
            t_max=max(temps),
            min_spread=e.min_spread_c,
            cal_time=int(time.time()),
            station_id=self.cfg.station.id,
            gyro_state=results["gyro"].state,
            accel_state=results["accel"].state,
        )
        return nvm.encode_record(rec)

    def _transaction(self, results: dict[str, SensorResult]) -> None:
        assert self.identity is not None
        uid = self.identity.uid
        sequence = nvm.next_sequence(self.slots[0], self.slots[1], uid)
        record = self._build_record(results, sequence)
        if nvm.decode_record(record, uid).uid != uid:  # never write a record bound to another board
            raise DeviceError("record is not bound to this board")
        # the board commits into the slot it did not boot from (SPEC §5.4)
        target_slot = 1 if nvm.select_boot_slot(self.slots[0], self.slots[1], uid) == 0 else 0
        landed = self._landed_record(results)
        if landed is not None:
            target_slot, record = landed
            sequence = nvm.decode_record(record, uid).sequence
            self.say(f"slot {'AB'[target_slot]} already holds this calibration (seq {sequence}); proving it instead of rewriting")
        attempts = self.cfg.retries.transaction
        self.in_transaction = True
        try:
            self._transaction_attempts(record, target_slot, sequence, attempts, landed is not None)
        finally:
            self.in_transaction = False

    def _transaction_attempts(self, record: bytes, target_slot: int, sequence: int,
                              attempts: int, landed: bool) -> None:
        assert self.identity is not None
        uid = self.identity.uid
        secret = self.engine.secret()
        last: Exception | None = None
        for attempt in range(1, attempts + 1):
            with self.lock:
                self.progress.attempt = attempt
            try:
                if landed or (attempt > 1 and self._already_written(record, target_slot)):
                    self.say("the slot holds the record; continuing with the proof")
                    self.nvm_out = dataclasses.replace(self.nvm_out, written=True, record_hex=record.hex())
                else:
                    self.step(Step.UNLOCK)
                    self._client().unlock(secret, uid)
                    self.step(Step.WRITE)
                    self._client().stage(record)
                    self.step(Step.COMMIT)
                    self.nvm_out = dataclasses.replace(self.nvm_out, record_hex=record.hex())
                    res = self._client().commit()
                    if res.slot != target_slot or res.sequence != sequence:
                        raise DeviceError(f"board committed slot {res.slot} seq {res.sequence}, expected {target_slot}/{sequence}")
                    self.nvm_out = dataclasses.replace(self.nvm_out, written=True)
                self._prove(record, target_slot, sequence)
                return
            except (ServiceError, DeviceError, TransportError) as exc:
                if isinstance(exc, SecurityError | LinkNoiseError):
                    raise  # a refused key, or a link measured too noisy for any budget
                last = exc
                self.failed_step = self.progress.step.value
                self.say(f"NVM transaction attempt {attempt}/{attempts} failed in {self.failed_step}: {exc}", logging.WARNING)
                self._recover_after_failure()
        raise DeviceError(f"NVM transaction failed {attempts} times (last in {self.failed_step}): {last}")

    def _landed_record(self, results: dict[str, SensorResult]) -> tuple[int, bytes] | None:
        """A valid slot bound to this board that already carries exactly these states.

        After a station crash (resume) or a lost commit response, the write may
        have landed: it is checked and proven, never blindly repeated.
        """
        assert self.identity is not None
        for slot in (0, 1):
            data = self.slots[slot]
            if not nvm.check_slot(data, self.identity.uid).valid:
                continue
            rec = nvm.decode_record(data, self.identity.uid)
            if (tuple(rec.gyro_state) == tuple(results["gyro"].state)
                    and tuple(rec.accel_state) == tuple(results["accel"].state)):
                return slot, data
        return None

    def _recover_after_failure(self) -> None:
        """After a failed step the board may have rebooted (brownout): reconnect and re-read."""
        time.sleep(min(self.cfg.timeouts.reset_s, 1.0))
        if self.link.lost.is_set():
            self._disconnect()
            self._connect()
            # the port came back: it must be the same board before anything is written
            try:
                ident = self._client().identity()
            except StationError as exc:  # still booting: the next attempt's unlock decides
                self.say(f"identify after reconnecting: {exc}", logging.DEBUG)
            else:
                if self.identity is not None and ident.uid != self.identity.uid:
                    raise DeviceError(
                        f"a different board answered on this port (UID {ident.uid.hex()},"
                        f" expected {self.identity.uid.hex()}): the write is not continued"
                    )
        try:
            self._client().session(Session.DEFAULT)
        except StationError:
            pass
        try:
            self.slots = (self._client().read_slot(0), self._client().read_slot(1))
        except StationError as exc:
            self.say(f"re-reading NVM failed: {exc}", logging.DEBUG)

    def _already_written(self, record: bytes, slot: int) -> bool:
        try:
            return self._client().read_slot(slot) == record
        except StationError:
            return False

    def _prove(self, record: bytes, slot: int, sequence: int) -> None:
        c = self._client()
        self.step(Step.READBACK)
        back = c.read_slot(slot)
        if back != record:
            diff = next(i for i, (a, b) in enumerate(zip(back, record, strict=False)) if a != b) if len(back) == len(record) else -1
            raise DeviceError(f"readback differs from the record written (first byte {diff})")
        v = c.verify(slot)
        crc = nvm.record_crc(record)
        if not v.valid or v.crc32 != crc or v.sequence != sequence:
            raise DeviceError(f"board VERIFY: valid={v.valid} crc={v.crc32:#010x} (expected {crc:#010x}) seq={v.sequence}")
        self.step(Step.RESET)
        c.reset()
        time.sleep(0.2)
        wait_until(lambda: self._ping(), self.cfg.timeouts.reset_s, 0.1)
        self.step(Step.READBACK_AFTER_RESET)
        status = c.nvm_status()
        if status.active_slot != slot or status.slot_seq[slot] != sequence:
            raise DeviceError(f"after reset the board runs slot {status.active_slot} seq {status.slot_seq}, expected slot {slot} seq {sequence}")
        active = c.read(DID.NVM_ACTIVE)
        if active != record:
            raise DeviceError("after reset the active record differs from the one written")
        self.nvm_out = dataclasses.replace(self.nvm_out, slot=slot, sequence=sequence)
        self.step(Step.VERIFY)
        residual = self._verify_stream()
        self.nvm_out = dataclasses.replace(
            self.nvm_out, verified=True, post_write_residual=residual, as_left=self._read_nvm()
        )
        self.say(f"NVM written to slot {'AB'[slot]} seq {sequence}, verified after reset")

    def _ping(self) -> bool:
        try:
            self._client().tester_present()
            return True
        except (StationError, OSError):
            return False

    def _verify_stream(self) -> tuple[float, ...]:
        """Stream after reset: the board's own compensated output must be near zero offset."""
        need = 2
        self.verify_windows.clear()
        self._start_stream()
        self.verifying = True
        try:
            ok = wait_until(
                lambda: sum(1 for w in list(self.verify_windows) if w.still) >= need,
                self.cfg.timeouts.no_data_s * 2,
                0.05,
            )
        finally:
            self.verifying = False
            self._stop_stream()
        if not ok:
            raise DeviceError("no still window to verify the compensated output")
        wins = [w for w in self.verify_windows if w.still][-need:]
        if not all(w.compensated for w in wins):
            raise DeviceError("board does not flag COMPENSATED after reset")
        g = np.mean([w.gyro_mean for w in wins], axis=0)
        a = np.mean([w.accel_mean for w in wins], axis=0) - np.asarray(self.cfg.fixture.gravity_g)
        # Outside the calibrated range the board clamps T (SPEC §8.6), so what it
        # leaves is our line's own extrapolation beyond the clamp: predict that.
        temp = float(np.mean([w.temperature for w in wins]))
        temps = [p.temperature for p in self.points]
        clamped = min(max(temp, min(temps)), max(temps))
        fits = getattr(self, "_fits", {})
        expect = {}
        for sensor in SENSORS:
            f = fits.get(sensor)
            at_t = f.offset(temp) if f is not None else None
            at_c = f.offset(clamped) if f is not None else None
            expect[sensor] = (np.asarray(at_t) - np.asarray(at_c)) if at_t is not None and at_c is not None else np.zeros(3)
        g = g - expect["gyro"]
        a = a - expect["accel"]
        lim_g = self.cfg.limits.gyro.residual_max
        lim_a = self.cfg.limits.accel.residual_max
        if np.any(np.abs(g) > lim_g) or np.any(np.abs(a) > lim_a):
            raise DeviceError(
                f"compensated output at {temp:.1f} °C off: gyro {np.round(g, 4).tolist()} dps (limit {lim_g}),"
                f" accel {np.round(a, 5).tolist()} g (limit {lim_a})"
            )
        return tuple(float(v) for v in (*g, *a))

    def _finish(self, outcome: Outcome, reasons: Sequence[str], marginal: bool = False) -> BoardResult:
        with self.lock:
            self.progress.outcome = outcome
            self.progress.reason = reasons[0] if reasons else ""
            self.progress.step = Step.DONE
        ident = self.identity
        results: dict[str, SensorResult] = getattr(self, "_results", {})
        truth = self.target.truth
        result = BoardResult(
            board=self.index,
            port=self.target.label,
            transport=self.target.transport,
            uid=ident.uid.hex() if ident else None,
            serial=ident.serial if ident else None,
            firmware=".".join(str(v) for v in ident.fw_version) if ident else None,
            outcome=outcome,
            reasons=tuple(reasons),
            failed_step=self.failed_step if outcome == Outcome.ERROR or (outcome == Outcome.FAIL and self.failed_step) else None,
            marginal=marginal,
            sensors=results,
            checks=tuple(getattr(self, "_checks", ())),
            nvm=dataclasses.replace(self.nvm_out, as_found=self.as_found),
            points=len(self.points),
            rejected_windows=self.windows.stats.rejected if self.windows else 0,
            stats={
                **self.link.stats.as_dict(),
                **({f"window_{k}": v for k, v in vars(self.windows.stats).items()} if self.windows else {}),
                **({"service_retries": self.client.retried} if self.client else {}),
            },
            truth=truth,
            truth_error=truth_error(results, truth) if truth and results else None,
        )
        return result


@dataclass(frozen=True)
class _BoardCompensation:
    """What a calibrated board subtracts from its samples (SPEC §8.6), to add it back.

    The board clamps T to [t_min, t_max] and subtracts its line per sample; a still
    window lies within one piece, so the mean of the subtracted offsets is the offset
    at the window's mean temperature.
    """

    fits: dict[str, SensorFit]
    t_min: float
    t_max: float

    @classmethod
    def of(cls, slots: tuple[bytes, bytes], active: int | None, uid: bytes) -> _BoardCompensation | None:
        if active is None:
            return None
        try:
            rec = nvm.decode_record(slots[active], uid)
            cfg = EstimatorConfig(breakpoint=rec.breakpoint, t_ref=rec.t_ref, min_dt=rec.min_dt,
                                  n_cap=rec.n_cap, decay=rec.decay, min_spread=rec.min_spread,
                                  centred=rec.centred)
        except (NvmError, EstimatorError, ValueError):
            return None
        fits = {}
        for sensor, state in (("gyro", rec.gyro_state), ("accel", rec.accel_state)):
            try:
                fits[sensor] = SensorEstimator.from_state(np.asarray(state), cfg).fit(Model(rec.model))
            except (EstimatorError, ValueError):
                continue  # the board runs this sensor raw as well
        return cls(fits, rec.t_min, rec.t_max) if fits else None

    def offset(self, sensor: str, temperature: float) -> np.ndarray:
        fit = self.fits.get(sensor)
        if fit is None:
            return np.zeros(3)
        off = fit.offset(min(max(temperature, self.t_min), self.t_max))
        return np.zeros(3) if off is None else np.asarray(off, dtype=np.float64)


def truth_error(results: dict[str, SensorResult], truth: dict[str, Any]) -> dict[str, Any]:
    """Estimate minus truth, per sensor, piece and axis (simulated boards)."""
    out: dict[str, Any] = {}
    for sensor, res in results.items():
        t = truth.get(sensor)
        if not t:
            continue
        out[sensor] = {}
        for piece_name in ("low", "high"):
            piece = getattr(res, piece_name)
            tp = t.get(piece_name, {})
            if piece.slope is None or piece.intercept is None or not tp:
                continue
            out[sensor][piece_name] = {
                "slope": [float(a - b) for a, b in zip(piece.slope, tp["slope"], strict=True)],
                "intercept": [float(a - b) for a, b in zip(piece.intercept, tp["intercept"], strict=True)],
            }
    return out


class Engine:
    """A batch of boards calibrated together."""

    def __init__(
        self,
        config: Config,
        targets: Sequence[Target],
        *,
        store: Any = None,
        operator: str = "",
        lot: str = "",
        force: bool = False,
        secret: Callable[[], bytes] | None = None,
        sweep_end_s: float | None = None,
        run_id: str | None = None,
        on_event: Callable[[int, str, str], None] | None = None,
        resume: dict[str, ResumeEntry] | None = None,
        resume_info: RunInfo | None = None,
    ) -> None:
        if not targets:
            raise StationError("no boards to calibrate (give --port, --can or --simulate)")
        self.config = config
        self.targets = list(targets)
        self.store = store
        self.force = force
        self._secret = secret
        self.sweep_end_s = sweep_end_s
        self.on_event = on_event
        self.abort_event = threading.Event()
        self.hub = CanBusHub()
        e = config.estimator
        self.est_config = EstimatorConfig(
            breakpoint=e.breakpoint_c, t_ref=e.breakpoint_c, min_dt=e.min_dt_c,
            n_cap=e.n_cap, decay=e.decay, min_spread=e.min_spread_c,
        )
        n = len(self.targets)
        self.banks = {s: EstimatorBank(n, self.est_config) for s in SENSORS}
        self.bank_lock = threading.Lock()
        self.gravity = np.asarray(config.fixture.gravity_g, dtype=np.float64)
        self.runners = [BoardRunner(self, i, t) for i, t in enumerate(self.targets)]
        self._uids: dict[bytes, int] = {}
        self._uid_lock = threading.Lock()
        self._finished = threading.Event()
        self._pump_stop = threading.Event()
        self._pump: threading.Thread | None = None
        self.started = time.monotonic()
        self.store_errors: list[str] = []
        cfg_text = repr(dataclasses.asdict(config))
        limits = limits_as_data(config)
        self.info = resume_info or RunInfo(
            run_id=run_id or datetime.now(UTC).strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6],
            station_id=config.station.id,
            operator=operator,
            lot=lot,
            software_version=__version__,
            git_describe=_git_describe(),
            config_hash=hashlib.sha256(cfg_text.encode()).hexdigest()[:16],
            limits_hash=hashlib.sha256(repr(limits).encode()).hexdigest()[:16],
            started=datetime.now(UTC).isoformat(timespec="seconds"),
            config_toml=cfg_text,
            limits=limits,
        )
        self._restored: dict[int, list[Point]] = {}
        self.resume: dict[str, ResumeEntry] = dict(resume or {})

    # -- links ----------------------------------------------------------
    def _make_link(self, t: Target) -> BoardLink:
        if t.transport == "serial":
            return SerialLink(t.url)
        kwargs: dict[str, Any] = {}
        if t.interface not in ("virtual", "udp_multicast") and self.config.can.bitrate > 0:
            kwargs["bitrate"] = self.config.can.bitrate
        return CanLink(self.hub, t.interface, t.channel, t.node_id, port=t.port, bus_kwargs=kwargs)

    def secret(self) -> bytes:
        if self._secret is None:
            from .secret import load_secret

            return load_secret()
        return self._secret()

    # -- records --------------------------------------------------------
    def _store(self, what: str, fn: Callable[[], None]) -> None:
        if self.store is None:
            return
        try:
            fn()
        except RecordError as exc:
            # the store spooled it; keep going and tell the operator
            self.store_errors.append(f"{what}: {exc}")
            log.error("record store: %s: %s", what, exc)

    def _event(self, board: int, level: str, message: str) -> None:
        self._store("event", lambda: self.store.log_event(self.info.run_id, board, level, message))
        if self.on_event is not None:
            self.on_event(board, level, message)

    def _set_step(self, board: int, step: Step) -> None:
        self._store("step", lambda: self.store.set_step(self.info.run_id, board, step.value))

    def _board_identified(self, r: BoardRunner) -> None:
        ident = r.identity
        assert ident is not None
        self._store(
            "board",
            lambda: self.store.add_board(
                self.info.run_id, r.index, r.target.label, r.target.transport, ident.uid.hex(),
                ident.serial, ".".join(str(v) for v in ident.fw_version),
            ),
        )

    def _resume_entry(self, r: BoardRunner, uid_hex: str) -> ResumeEntry | None:
        """Resume: the interrupted run's record of this board (matched by UID, not port)."""
        entry = self.resume.pop(uid_hex, None)
        if entry is None:
            return None
        if entry.result is None and entry.points:
            pts = [dataclasses.replace(p, board=r.index) for p in entry.points]
            self._restored[r.index] = pts
            if entry.board != r.index:
                # the board moved to another port: its journal follows it
                self._store("points", lambda: self.store.journal_points(self.info.run_id, pts))
        r.say(f"resuming: {len(entry.points)} journaled points, last step {entry.step or '-'}")
        return entry

    def spare_ports(self, r: BoardRunner) -> list[str]:
        """Serial ports matching `station.search_ports` that no board of this run holds."""
        if r.target.transport != "serial" or not self.config.station.search_ports:
            return []
        import glob
        import os

        def real(url: str) -> str:
            return os.path.realpath(url) if url.startswith("/") else url

        taken = {real(x.target.url) for x in self.runners if x is not r and x.target.transport == "serial"}
        taken.add(real(r.target.url))
        out: list[str] = []
        for pattern in self.config.station.search_ports:
            for url in sorted(glob.glob(pattern)):
                if real(url) not in taken and url not in out:
                    out.append(url)
        return out

    def _save_nvm(self, r: BoardRunner) -> None:
        out = dataclasses.replace(r.nvm_out, as_found=r.as_found)
        self._store("nvm", lambda: self.store.save_nvm(self.info.run_id, r.index, out))

    def _claim_uid(self, index: int, uid: bytes) -> None:
        with self._uid_lock:
            other = self._uids.get(uid)
            if other is not None and other != index:
                raise DeviceError(f"UID {uid.hex()} is already claimed by board {other}: duplicate or spoofed board")
            self._uids[uid] = index

    def _restore_points(self, r: BoardRunner) -> None:
        """Resume: points journaled by an earlier session of this run go back into the bank."""
        pts = self._restored.pop(r.index, None)
        if not pts:
            return
        with self.bank_lock:
            for s in SENSORS:
                self.banks[s].reset(r.index)
            for p in pts:
                self.banks["gyro"].add(r.index, p.temperature, p.gyro)
                self.banks["accel"].add(r.index, p.temperature, p.accel)
        r.points = list(pts)
        r.say(f"resumed with {len(pts)} journaled points")
        self._update_coverage(r)

    # -- pump -------------------------------------------------------------
    def _pump_loop(self) -> None:
        while not self._pump_stop.wait(0.05):
            try:
                self.pump_once()
            except Exception:  # noqa: BLE001 - the pump must survive any one bad board
                log.exception("pump")

    def pump_once(self) -> None:
        cand: list[tuple[BoardRunner, Window]] = []
        now = time.monotonic()
        for r in self.runners:
            block = r.link.drain()
            if block.size:
                r.last_sample_real = now
            if r.windows is None or not (r.collecting or r.verifying):
                continue
            if not block.size:
                continue
            for w in r.windows.feed(block):
                if r.verifying:
                    r.verify_windows.append(w)
                    continue
                self._track_stall(r, w)
                with r.lock:
                    r.progress.temperature = w.temperature
                    r.progress.rejected = r.windows.stats.rejected
                if w.still:
                    cand.append((r, w))
            if r.collecting and r.windows.last_temp is not None:
                with r.lock:
                    r.progress.temperature = r.windows.last_temp
        if cand:
            self._accept(cand)
        for r in self.runners:
            if r.collecting and not r.done_collecting.is_set():
                self._check_complete(r)

    def _accept(self, cand: list[tuple[BoardRunner, Window]]) -> None:
        offered: list[tuple[BoardRunner, Candidate]] = []
        # a board can close several windows in one pump: its later candidates must be gated
        # against its earlier ones, which reach r.points only after the bank update below
        offered_t: dict[int, float] = {}
        for r, w in cand:
            gyro = np.asarray(w.gyro_mean)
            accel = np.asarray(w.accel_mean) - self.gravity
            if w.compensated and r.board_comp is not None:
                gyro = gyro + r.board_comp.offset("gyro", w.temperature)
                accel = accel + r.board_comp.offset("accel", w.temperature)
            t_last = offered_t.get(r.index, r.points[-1].temperature if r.points else None)
            c = r.binner.add(w.t_end_us, w.n, w.temperature, gyro, accel, t_last)
            if c is not None:
                offered.append((r, c))
                offered_t[r.index] = c.temperature
        if not offered:
            return
        boards = np.array([r.index for r, _ in offered], dtype=np.intp)
        temps = np.array([c.temperature for _, c in offered])
        gyro_k = np.array([c.gyro for _, c in offered])
        accel_k = np.array([c.accel for _, c in offered])
        with self.bank_lock:
            ok_g = self.banks["gyro"].update(boards, temps, gyro_k)
            ok_a = self.banks["accel"].update(boards, temps, accel_k)
        new: list[Point] = []
        for k, (r, c) in enumerate(offered):
            if not (ok_g[k] or ok_a[k]):
                continue
            p = Point(
                board=r.index, index=len(r.points), t_us=c.t_end_us, temperature=c.temperature,
                gyro=c.gyro, accel=c.accel,
                gyro_accepted=bool(ok_g[k]), accel_accepted=bool(ok_a[k]),
            )
            r.points.append(p)
            new.append(p)
            self._update_coverage(r)
        if new:
            self._store("points", lambda: self.store.journal_points(self.info.run_id, new))

    def _update_coverage(self, r: BoardRunner) -> None:
        bp = self.config.estimator.breakpoint_c
        c = self.config.completion
        lo = [p.temperature for p in r.points if p.temperature < bp]
        hi = [p.temperature for p in r.points if p.temperature >= bp]
        span_lo = (max(lo) - min(lo)) if len(lo) > 1 else 0.0
        span_hi = (max(hi) - min(hi)) if len(hi) > 1 else 0.0
        frac = [
            min(1.0, len(lo) / max(1, c.min_points_per_piece)),
            min(1.0, span_lo / c.min_span_low_c) if c.min_span_low_c > 0 else 1.0,
            min(1.0, len(hi) / max(1, c.min_points_per_piece)),
            min(1.0, span_hi / c.min_span_high_c) if c.min_span_high_c > 0 else 1.0,
        ]
        with r.lock:
            r.progress.n_low, r.progress.n_high = len(lo), len(hi)
            r.progress.span_low, r.progress.span_high = span_lo, span_hi
            r.progress.coverage = float(np.mean(frac))

    def _track_stall(self, r: BoardRunner, w: Window) -> None:
        if r.board_t0 is None:
            r.board_t0 = w.t_end_us
        if r.stall_anchor is None or abs(w.temperature - r.stall_anchor[0]) >= self.config.completion.stall_dt_c:
            r.stall_anchor = (w.temperature, w.t_end_us)

    def _check_complete(self, r: BoardRunner) -> None:
        c = self.config.completion
        p = r.progress
        reason = ""
        if p.coverage >= 1.0:
            reason = "coverage reached"
        elif r.stall_anchor is not None and r.windows is not None and r.windows.last_t_us is not None:
            t = r.windows.last_t_us
            if (t - r.stall_anchor[1]) / 1e6 >= c.stall_timeout_s:
                reason = f"stall timeout: temperature did not move {c.stall_dt_c:g} °C in {c.stall_timeout_s:g} s"
            elif c.max_collect_s > 0 and r.board_t0 is not None and (t - r.board_t0) / 1e6 >= c.max_collect_s:
                reason = "collection time limit"
            elif self.sweep_end_s is not None and t / 1e6 >= self.sweep_end_s:
                reason = "end of the chamber sweep"
        if reason:
            r.collect_reason = reason
            r.done_collecting.set()

    # -- control ---------------------------------------------------------
    def start(self) -> None:
        self._store("run", lambda: self.store.start_run(self.info))
        self._pump = threading.Thread(target=self._pump_loop, name="pump", daemon=True)
        self._pump.start()
        for r in self.runners:
            r.start()

    def _board_finished(self, r: BoardRunner) -> None:
        if r.result is not None:
            res = r.result
            self._store("result", lambda: self.store.save_result(self.info.run_id, res))
        if all(x.result is not None for x in self.runners):
            self._finished.set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._finished.wait(timeout)

    def abort(self) -> None:
        self.abort_event.set()

    def abort_board(self, index: int) -> None:
        self.runners[index].abort_flag.set()

    def retry_board(self, index: int, keep_points: bool | None = None) -> bool:
        """Run one finished board again; the others are untouched.

        The points are kept (collection ends at once) when the board failed in
        the NVM transaction, or when asked: after the chamber has swept, a
        retry from zero could never collect them again.
        """
        old = self.runners[index]
        if old.result is None or (old.thread is not None and old.thread.is_alive()):
            return False
        if keep_points is None:
            keep_points = old.failed_step in NVM_STEPS and bool(old.points)
        with self._uid_lock:
            for uid, i in list(self._uids.items()):
                if i == index:
                    del self._uids[uid]
        with self.bank_lock:
            for s in SENSORS:
                self.banks[s].reset(index)
        if keep_points:
            self._restored[index] = list(old.points)
        self._finished.clear()
        new = BoardRunner(self, index, old.target)
        new.progress.attempt = old.progress.attempt + 1
        self.runners[index] = new
        new.say("retry requested by operator")
        new.start()
        return True

    def snapshot(self) -> list[BoardProgress]:
        out = []
        for r in self.runners:
            with r.lock:
                out.append(dataclasses.replace(r.progress, log=list(r.progress.log[-50:])))
        return out

    def points_of(self, index: int) -> list[Point]:
        return list(self.runners[index].points)

    def fits_of(self, index: int) -> dict[str, SensorFit] | None:
        with self.bank_lock:
            model = MODELS[self.config.estimator.model]
            return {s: self.banks[s].fit(index, model) for s in SENSORS}

    def close(self) -> None:
        self._pump_stop.set()
        if self._pump is not None:
            self._pump.join(timeout=2.0)
        for r in self.runners:
            if r.thread is not None:
                r.thread.join(timeout=5.0)
        self.hub.shutdown()

    def result(self) -> RunResult:
        ended = datetime.now(UTC).isoformat(timespec="seconds")
        aborted = self.abort_event.is_set()
        self.info = dataclasses.replace(self.info, ended=ended)
        self._store("end", lambda: self.store.end_run(self.info.run_id, ended, aborted))
        boards = tuple(r.result for r in self.runners if r.result is not None)
        return RunResult(info=self.info, boards=boards, aborted=aborted)

    def run(self, progress: Callable[[list[BoardProgress]], None] | None = None,
            interval: float = 0.5) -> RunResult:
        """Start, wait for every board (calling `progress` periodically), and close."""
        self.start()
        try:
            while not self.wait(interval):
                if progress is not None:
                    progress(self.snapshot())
        except KeyboardInterrupt:
            # Ctrl-C: every board stops at its next step boundary; a board inside
            # the NVM transaction finishes proving it first.
            self.abort()
            self.wait(self.config.timeouts.commit_s * self.config.retries.transaction + 30.0)
        finally:
            if progress is not None:
                progress(self.snapshot())
            self.close()
        return self.result()


def _git_describe() -> str:
    import subprocess
    from pathlib import Path

    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"],
            cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=5,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
