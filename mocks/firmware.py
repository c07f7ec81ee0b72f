"""The board side of SPEC.md as pure logic: requests in, timed responses out.

:class:`BoardFirmware` is what a real board's main loop would run, minus the
hardware: the UDS server (sessions, security access, NVM staging and commit,
stream control), boot-slot selection and compensation of the sample stream.
It does no I/O and owns no thread. A link (``serial_link``, ``can_link``)
feeds it request bytes with :meth:`BoardFirmware.handle_request` and pulls due
samples with :meth:`BoardFirmware.stream` (a fleet forms the due samples of all its
boards at once: :meth:`BoardFirmware.plan_block`, then :func:`form_blocks`, the same
path); that split keeps every protocol
rule testable without a pty or a bus, and keeps the two transports honest
(they cannot differ in behaviour, because neither has any).

Two clocks, deliberately: ``now`` (real monotonic seconds, passed by the
caller) drives what a host measures in wall time (S3, the security lockout,
P2 / responsePending, reboot time); ``sim_t`` (simulated seconds from the
shared :class:`~mocks.chamber.SimClock`) drives what the board measures with
its own clock (sample times, ``t_us``). A station running a chamber sweep at
120x still sees a 5 s S3 and a 10 s lockout.

Choices the SPEC leaves open, made here and documented for the station:

- NRC order follows ISO 14229-1's general server behaviour: SID (0x11), a
  service that is session-bound as a whole (SecurityAccess: 0x7F), minimum
  length, sub-function (0x12), then per DID / routine: session, security,
  exact length, sequence, range. Where SPEC §5.4 fixes an order (NVM_STAGE:
  session, security, then length) that order wins; COMMIT uses the same.
- An empty request (no SID) answers ``7F 00 13``.
- The suppress-positive-response bit is honoured for TesterPresent only
  (SPEC §5.7); a sub-function with bit 7 set elsewhere is unknown (0x12).
- Entering a session (even the current one) re-locks and discards the staged
  record: the staging was authorised by an unlock that no longer exists.
- ``seq`` restarts at 0 and ``t_us`` at 0 on every boot; a stream restart
  keeps ``seq`` counting. ``sent`` (stream results) counts the samples of the
  current stream run.
- VERIFY reports the ``sequence`` field as stored, also for an invalid slot
  (like its crc32, it describes the bytes, not the verdict).
- A failed flash program (``flashfail``) leaves the target slot torn, as an
  interrupted erase/program would; the old slot is untouched.
- Saturation clamps to +-32767: -32768 is the "read failed" marker (SPEC §3).
- A record that passes every SPEC §7.3 check but carries parameters the
  estimator refuses (decay 0, an unknown ``model`` byte) boots as the active
  slot, but that sensor runs uncompensated (neither COMPENSATED nor NO_CAL).
- The board does not update its state in the field (SPEC §8.3): the mock's
  NVM changes only by COMMIT, so a test knows exactly what it holds.

Faults (``mocks.faults.FaultConfig``, docs/mocks.md): ``slow`` delays every
response; ``brownout`` / ``flashfail`` are counts of the next COMMITs that
lose power / fail with 0x72 (brownouts first), counted from the moment the
fault set was assigned; ``stall`` silences the board once, at a random point
of ``stall_window_s`` after it first runs.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from firmware_protocol.errors import EstimatorError, NvmError
from firmware_protocol.estimator import EstimatorConfig, Model, SensorEstimator, SensorFit
from firmware_protocol.messages import INVALID_RAW, SAMPLE_DTYPE, RawSample, Scales, Status
from firmware_protocol.nvm import (
    LAYOUT_VERSION,
    RECORD_SIZE,
    NvmRecord,
    check_slot,
    decode_record,
    next_sequence,
    record_crc,
    select_boot_slot,
)
from firmware_protocol.services import (
    DID,
    KEY_LEN,
    LOCKOUT_S,
    MAX_KEY_ATTEMPTS,
    NRC,
    P2_MS,
    PROTOCOL_VERSION,
    S3_MS,
    SEED_LEN,
    SESSION_TIMING,
    SID,
    STREAM_RATE_DEFAULT,
    STREAM_RATE_MAX,
    STREAM_RATE_MIN,
    CommitResult,
    Identity,
    NvmStatus,
    Routine,
    RoutineControlType,
    Session,
    StreamResult,
    VerifyResult,
    encode_serial,
    negative_response,
    verify_key,
)

from .faults import FaultConfig
from .flash import Flash
from .physics import SampleBlock, SampleSource

if TYPE_CHECKING:
    from .physics import BoardTruth

__all__ = [
    "BOOT_TIME_S",
    "BROWNOUT_OFF_S",
    "MAX_BACKLOG",
    "BlockPlan",
    "PENDING_INTERVAL_S",
    "STALL_WINDOW_S",
    "BoardFirmware",
    "BoardIdentity",
    "FirmwareCounters",
    "form_blocks",
    "raw_samples",
]

#: Real seconds from ECUReset to a board that answers again (SPEC §5.4: within 100 ms).
BOOT_TIME_S = 0.05
#: Real seconds a browned-out board stays dark before it boots.
BROWNOUT_OFF_S = 0.2
#: ResponsePending is repeated this often while a slow service runs (SPEC §5.4: at most 2 s).
PENDING_INTERVAL_S = 2.0
#: Real seconds after the fault is set within which a ``stall`` starts (uniformly drawn).
STALL_WINDOW_S = (0.5, 5.0)
#: Samples the board can hold when the link falls behind; older ones are dropped (OVERRUN).
MAX_BACKLOG = 2000

_I16_MAX = 32767  # -32768 is INVALID_RAW, so saturation stops one short of it
_U32 = 1 << 32
_U16 = 1 << 16
_P2_S = P2_MS / 1000.0
_S3_S = S3_MS / 1000.0
_RESPONSE_PENDING = NRC.REQUEST_CORRECTLY_RECEIVED_RESPONSE_PENDING


@dataclass(frozen=True)
class BoardIdentity:
    """What a board says about itself (DID 0xF180); ``uid`` is what NVM records bind to."""

    uid: bytes
    serial: str
    node_id: int = 0
    scales: Scales = Scales()
    hw_version: int = 0x0100
    fw_version: tuple[int, int, int] = (1, 0, 0)
    max_rate: int = STREAM_RATE_MAX
    product_id: int = 1
    model: str = "IMU-SIM-6"

    @classmethod
    def generate(
        cls, rng: np.random.Generator, serial: str, node_id: int = 0, **kw: Any
    ) -> BoardIdentity:
        """A board whose 96-bit UID comes from ``rng``, so a fleet seed names its boards."""
        return cls(uid=bytes(rng.bytes(12)), serial=serial, node_id=node_id, **kw)

    def record(self) -> Identity:
        return Identity(
            uid=self.uid,
            serial=self.serial,
            hw_version=self.hw_version,
            fw_version=self.fw_version,
            protocol_version=PROTOCOL_VERSION,
            nvm_layout_version=LAYOUT_VERSION,
            node_id=self.node_id,
            gyro_lsb=self.scales.gyro_lsb,
            accel_lsb=self.scales.accel_lsb,
            temp_lsb=self.scales.temp_lsb,
            max_rate=self.max_rate,
            product_id=self.product_id,
            model=self.model,
        )


@dataclass
class FirmwareCounters:
    """What the board did, for tests and the fleet's status; all monotonic."""

    requests: int = 0
    responses: int = 0
    nrc_sent: Counter[int] = field(default_factory=Counter)
    malformed: int = 0  # requests refused for their shape (0x13, empty)
    internal_errors: int = 0  # requests that hit the catch-all (answered 0x10)
    suppressed: int = 0  # 3E 80 and requests swallowed by a brownout
    samples: int = 0  # samples produced
    samples_dropped: int = 0  # samples lost to a full backlog or a stall (OVERRUN)
    backlog_dropped: int = 0  # of those, lost because the caller fell behind (simulator lag)
    commits: int = 0
    brownouts: int = 0
    flash_failures: int = 0
    boots: int = 0
    stalls: int = 0
    stall_swallowed: int = 0  # requests that arrived while stalled (no answer)


@dataclass
class _Compensation:
    """The active calibration, turned into what the sample loop needs per sample."""

    record: NvmRecord
    gyro: SensorFit | None
    accel: SensorFit | None

    @cached_property
    def lines(self) -> tuple[_Lines | None, _Lines | None]:
        """(gyro, accel) as the numbers :func:`form_blocks` gathers per sample."""
        return _Lines.of(self.gyro), _Lines.of(self.accel)


@dataclass(frozen=True)
class _Lines:
    """One sensor's two fitted lines (SPEC §8.5/§8.6) as plain numbers, for many boards at once.

    A piece that is not solvable, or has no line, has NaN slope and intercept and its
    flag off, which :func:`_offsets` then never uses.
    """

    breakpoint: float
    low_ok: bool
    high_ok: bool
    low_line: bool
    high_line: bool
    slope: npt.NDArray[np.float64]  # (2, 3): low, high
    intercept: npt.NDArray[np.float64]  # (2, 3)

    @classmethod
    def of(cls, fit: SensorFit | None) -> _Lines | None:
        if fit is None:
            return None
        nan3 = (math.nan,) * 3
        pieces = (fit.low, fit.high)
        has = [p.slope is not None and p.intercept is not None for p in pieces]
        return cls(
            breakpoint=float(fit.breakpoint), low_ok=bool(fit.low.solvable),
            high_ok=bool(fit.high.solvable), low_line=has[0], high_line=has[1],
            slope=np.array([p.slope if h else nan3 for p, h in zip(pieces, has, strict=True)],
                           dtype=np.float64),
            intercept=np.array([p.intercept if h else nan3
                                for p, h in zip(pieces, has, strict=True)], dtype=np.float64),
        )


class _Refuse(Exception):
    """Internal: abort a service with one NRC (keeps each handler a flat list of checks)."""

    def __init__(self, nrc: NRC) -> None:
        super().__init__(nrc.name)
        self.nrc = nrc


def _fit_of(state: tuple[float, ...], rec: NvmRecord) -> SensorFit | None:
    """The board's fit of one stored sensor state, None when it cannot compensate.

    A CRC-valid record can still carry parameters the estimator refuses
    (decay 0, an unknown model byte); the board then runs that sensor raw
    rather than crash at boot, which is what a field unit must do.
    """
    try:
        cfg = EstimatorConfig(
            breakpoint=rec.breakpoint,
            t_ref=rec.t_ref,
            min_dt=rec.min_dt,
            n_cap=rec.n_cap,
            decay=rec.decay,
            min_spread=rec.min_spread,
            centred=rec.centred,
        )
        return SensorEstimator.from_state(np.asarray(state), cfg).fit(Model(rec.model))
    except (EstimatorError, ValueError):
        return None


def _offsets(
    lines: Sequence[_Lines | None], which: npt.NDArray[np.int64], temp: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Vectorised :meth:`SensorFit.offset` (same routing and fallback, SPEC §8.2/§8.6).

    Sample i is corrected with ``lines[which[i]]``; None (no fit) gives offset 0, not ok.
    """
    n = temp.shape[0]
    out = np.zeros((n, 3))
    if all(ln is None for ln in lines):
        return out, np.zeros(n, dtype=bool)
    stub = _Lines(math.nan, False, False, False, False, np.full((2, 3), math.nan),
                  np.full((2, 3), math.nan))
    ls = [stub if ln is None else ln for ln in lines]
    bp = np.array([ln.breakpoint for ln in ls])[which]
    lo_ok = np.array([ln.low_ok for ln in ls])[which]
    hi_ok = np.array([ln.high_ok for ln in ls])[which]
    high_first = temp >= bp
    use_high = np.where(high_first, hi_ok, ~lo_ok & hi_ok)
    use_low = np.where(high_first, ~hi_ok & lo_ok, lo_ok)
    slope = np.stack([ln.slope for ln in ls])[which]
    icpt = np.stack([ln.intercept for ln in ls])[which]
    for k, (mask, has_line) in enumerate(((use_low, [ln.low_line for ln in ls]),
                                          (use_high, [ln.high_line for ln in ls]))):
        m = mask & np.array(has_line)[which]
        if m.any():
            out[m] = temp[m, None] * slope[m, k] + icpt[m, k]
    return out, use_high | use_low


def _quantise(
    values: npt.NDArray[np.float64], lsb: Any
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Physical values to i16 LSBs: (raw, saturated); NaN becomes INVALID_RAW."""
    with np.errstate(invalid="ignore"):
        scaled = np.rint(values / lsb)
    bad = ~np.isfinite(scaled)
    sat = ~bad & (np.abs(scaled) > _I16_MAX)
    raw = np.clip(np.where(bad, 0.0, scaled), -_I16_MAX, _I16_MAX).astype(np.int64)
    raw[bad] = INVALID_RAW
    return raw, sat


class BoardFirmware:
    """One board's firmware. Not thread-safe: one link thread drives it.

    ``faults`` carries the board-level faults (``stall``, ``slow``,
    ``brownout``, ``flashfail``); link-level ones belong to the link. It may be
    replaced at run time (``fw.faults = ...``), e.g. by a test that wants the
    next commit to brown out.
    """

    def __init__(
        self,
        identity: BoardIdentity,
        secret: bytes,
        source: SampleSource,
        faults: FaultConfig | None = None,
        rng: np.random.Generator | None = None,
        *,
        flash: Flash | None = None,
        truth: BoardTruth | None = None,
        sim_t: float = 0.0,
        now: float = 0.0,
        max_backlog: int = MAX_BACKLOG,
        stall_window_s: tuple[float, float] = STALL_WINDOW_S,
    ) -> None:
        if len(identity.uid) != 12:
            raise ValueError("uid must be 12 bytes")
        self.identity = identity
        self.secret = bytes(secret)
        self.source = source
        self.rng = rng if rng is not None else np.random.default_rng()
        self.stall_window_s = stall_window_s
        self._in_stall = False
        self._now: float | None = None
        self.faults = faults if faults is not None else FaultConfig()
        self.flash = flash if flash is not None else Flash()
        self.truth = truth if truth is not None else getattr(source, "truth", None)
        self.max_backlog = int(max_backlog)
        self.counters = FirmwareCounters()
        self._identity_bytes = identity.record().encode()
        self._max_rate = max(STREAM_RATE_MIN, min(STREAM_RATE_MAX, identity.max_rate))
        self._sim_t = float(sim_t)
        # security state that survives a session change (SPEC §6)
        self._attempts = 0
        self._lockout_until: float | None = None
        self._stream_rate = min(STREAM_RATE_DEFAULT, self._max_rate)
        self._boot(now)

    # -- boot ----------------------------------------------------------------

    def _boot(self, now: float) -> None:
        """What the board does after power-on or reset: SPEC §5.4 step 4 and §7.4."""
        self.counters.boots += 1
        self._session = Session.DEFAULT
        self._unlocked = False
        self._seed: bytes | None = None
        self._staged: bytes | None = None
        self._last_request = now
        self._busy_until: float | None = None
        self._streaming = False
        self._run_rate = self._stream_rate
        self._run_t0 = self._sim_t
        self._run_k = 0
        self._sent = 0
        self._seq = 0
        self._overrun = False
        self._boot_sim_t = self._sim_t
        if self._attempts >= MAX_KEY_ATTEMPTS:
            # A reset must not be a way around the lockout (SPEC §6).
            self._lockout_until = now + LOCKOUT_S
        else:
            self._attempts = 0
            self._lockout_until = None
        slot_a, slot_b = self.flash.slots
        self._active_slot = select_boot_slot(slot_a, slot_b, self.identity.uid)
        self._active_bytes: bytes | None = None
        self._comp: _Compensation | None = None
        if self._active_slot is not None:
            raw = self.flash.read(self._active_slot)
            try:
                rec = decode_record(raw, self.identity.uid)
            except NvmError:  # pragma: no cover - select_boot_slot already checked it
                self._active_slot = None
            else:
                self._active_bytes = raw
                self._comp = _Compensation(
                    rec, _fit_of(rec.gyro_state, rec), _fit_of(rec.accel_state, rec)
                )

    def reset(self, now: float = 0.0, *, sim_t: float | None = None) -> None:
        """Power-cycle the board at once (no reboot delay): what a fixture's power switch does."""
        self._tick(None, sim_t)
        self._boot(now)

    def _reboot(self, now: float, off_s: float) -> None:
        """Boot now, but refuse requests (0x10) for ``off_s``: the board is still starting."""
        self._boot(now)
        self._busy_until = now + off_s

    # -- introspection ---------------------------------------------------------

    @property
    def uid(self) -> bytes:
        return self.identity.uid

    @property
    def session(self) -> Session:
        return self._session

    @property
    def unlocked(self) -> bool:
        return self._unlocked

    @property
    def streaming(self) -> bool:
        return self._streaming

    @property
    def active_slot(self) -> int | None:
        return self._active_slot

    @property
    def active_record(self) -> NvmRecord | None:
        return None if self._comp is None else self._comp.record

    @property
    def staged(self) -> bytes | None:
        return self._staged

    @property
    def sim_t(self) -> float:
        return self._sim_t

    def nvm_status(self) -> NvmStatus:
        uid = self.identity.uid
        checks = [check_slot(self.flash.read(i), uid) for i in (0, 1)]
        return NvmStatus(
            active_slot=self._active_slot,
            slot_valid=(checks[0].valid, checks[1].valid),
            staged=self._staged is not None,
            slot_seq=(checks[0].sequence or 0, checks[1].sequence or 0),
            write_count=self.flash.write_count,
        )

    # -- requests --------------------------------------------------------------

    def handle_request(
        self, req: bytes, now: float, *, sim_t: float | None = None
    ) -> list[tuple[float, bytes]]:
        """Answer one UDS request: ``(delay_s, response)`` items, delays counted from ``now``.

        Usually one item at delay 0. With the ``slow`` fault every answer comes
        ``slow`` ms late, and when that is more than P2 it is preceded by
        ``7F <sid> 78`` items (at 0 s and then every :data:`PENDING_INTERVAL_S`).
        ``3E 80``, a stalled board and a commit that browns out give no item.
        Never raises: whatever the host sends, a board answers (a failure inside
        is ``7F <sid> 10``, counted in ``internal_errors``).
        """
        c = self.counters
        c.requests += 1
        data = bytes(req)
        sid = data[0] if data else 0
        try:
            self._tick(now, sim_t)
            if self._stalled(now):
                c.stall_swallowed += 1
                responses: list[bytes] = []
            else:
                responses = self._dispatch(data, now)
        except Exception:
            c.internal_errors += 1
            responses = [negative_response(sid, NRC.GENERAL_REJECT)]
        if not responses:
            c.suppressed += 1
            return []
        delay = self._slow_s()
        out = self._pending(sid, delay) + [(delay, r) for r in responses]
        for _, resp in out:
            c.responses += 1
            if len(resp) == 3 and resp[0] == SID.NEGATIVE_RESPONSE:
                c.nrc_sent[resp[2]] += 1
                if resp[2] == NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT:
                    c.malformed += 1
        return out

    def _dispatch(self, req: bytes, now: float) -> list[bytes]:
        if not req:
            return [negative_response(0, NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)]
        sid = req[0]
        self._expire(now)
        if self._busy_until is not None:
            if now < self._busy_until:
                return [negative_response(sid, NRC.GENERAL_REJECT)]
            self._busy_until = None
        self._last_request = now
        handler = self._handlers.get(sid)
        if handler is None:
            return [negative_response(sid, NRC.SERVICE_NOT_SUPPORTED)]
        try:
            result: list[bytes] = handler(self, req, now)
        except _Refuse as refuse:
            return [negative_response(sid, refuse.nrc)]
        return result

    def _expire(self, now: float) -> None:
        """Apply the timers that ran out since the last request (S3, lockout)."""
        if self._session is Session.EXTENDED and now - self._last_request > _S3_S:
            self._enter_session(Session.DEFAULT)
        if self._lockout_until is not None and now >= self._lockout_until:
            self._lockout_until = None
            self._attempts = 0

    def _enter_session(self, session: Session) -> None:
        self._session = session
        self._unlocked = False
        self._seed = None
        self._staged = None

    @staticmethod
    def _need_len(req: bytes, n: int) -> None:
        if len(req) != n:
            raise _Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)

    @staticmethod
    def _need_min(req: bytes, n: int) -> None:
        if len(req) < n:
            raise _Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)

    def _need_extended(self) -> None:
        if self._session is not Session.EXTENDED:
            raise _Refuse(NRC.SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION)

    def _need_unlocked(self) -> None:
        if not self._unlocked:
            raise _Refuse(NRC.SECURITY_ACCESS_DENIED)

    # 0x10
    def _session_control(self, req: bytes, now: float) -> list[bytes]:
        self._need_min(req, 2)
        sub = req[1]
        if sub not in (Session.DEFAULT, Session.EXTENDED):
            raise _Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
        self._need_len(req, 2)
        self._enter_session(Session(sub))
        return [bytes([0x50, sub]) + SESSION_TIMING]

    # 0x11
    def _ecu_reset(self, req: bytes, now: float) -> list[bytes]:
        self._need_min(req, 2)
        if req[1] != 0x01:
            raise _Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
        self._need_len(req, 2)
        self._reboot(now, BOOT_TIME_S)
        return [b"\x51\x01"]

    # 0x3E
    def _tester_present(self, req: bytes, now: float) -> list[bytes]:
        self._need_min(req, 2)
        if req[1] & 0x7F:
            raise _Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
        self._need_len(req, 2)
        if req[1] & 0x80:
            return []
        return [b"\x7e\x00"]

    # 0x27
    def _security_access(self, req: bytes, now: float) -> list[bytes]:
        self._need_extended()  # the whole service is extended-only: checked first (ISO)
        self._need_min(req, 2)
        sub = req[1]
        if sub not in (0x01, 0x02):
            raise _Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
        if sub == 0x01:
            self._need_len(req, 2)
            if self._lockout_until is not None:
                raise _Refuse(NRC.REQUIRED_TIME_DELAY_NOT_EXPIRED)
            if self._unlocked:
                return [b"\x67\x01" + bytes(SEED_LEN)]
            fresh = bytes(SEED_LEN)
            while not any(fresh):  # an all-zero seed means "already unlocked" to a client
                fresh = bytes(self.rng.bytes(SEED_LEN))
            self._seed = fresh
            return [b"\x67\x01" + fresh]
        self._need_len(req, 2 + KEY_LEN)
        seed, self._seed = self._seed, None
        if seed is None:
            raise _Refuse(NRC.REQUEST_SEQUENCE_ERROR)
        if verify_key(self.secret, self.identity.uid, seed, req[2:]):
            self._unlocked = True
            self._attempts = 0
            return [b"\x67\x02"]
        self._attempts += 1
        if self._attempts >= MAX_KEY_ATTEMPTS:
            self._lockout_until = now + LOCKOUT_S
            raise _Refuse(NRC.EXCEEDED_NUMBER_OF_ATTEMPTS)
        raise _Refuse(NRC.INVALID_KEY)

    # 0x22
    def _read_did(self, req: bytes, now: float) -> list[bytes]:
        self._need_min(req, 3)
        self._need_len(req, 3)  # one DID per request (SPEC §5.2)
        did = int.from_bytes(req[1:3], "big")
        if did == DID.IDENTITY:
            value = self._identity_bytes
        elif did == DID.SERIAL:
            value = encode_serial(self.identity.serial)
        elif did == DID.NVM_STATUS:
            value = self.nvm_status().encode()
        elif did == DID.NVM_SLOT_A:
            value = self.flash.read(0)
        elif did == DID.NVM_SLOT_B:
            value = self.flash.read(1)
        elif did == DID.NVM_ACTIVE:
            if self._active_bytes is None:
                raise _Refuse(NRC.CONDITIONS_NOT_CORRECT)
            value = self._active_bytes
        elif did == DID.STREAM_RATE:
            value = struct.pack("<H", self._stream_rate)
        else:  # NVM_STAGE is write-only; anything else is unknown
            raise _Refuse(NRC.REQUEST_OUT_OF_RANGE)
        return [b"\x62" + req[1:3] + value]

    # 0x2E
    def _write_did(self, req: bytes, now: float) -> list[bytes]:
        self._need_min(req, 3)
        did = int.from_bytes(req[1:3], "big")
        data = req[3:]
        if did == DID.NVM_STAGE:
            self._need_extended()
            self._need_unlocked()
            if len(data) != RECORD_SIZE:
                raise _Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)
            self._check_stage(data)
            self._staged = bytes(data)
        elif did == DID.STREAM_RATE:
            if len(data) != 2:
                raise _Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)
            rate = int.from_bytes(data, "little")
            if not STREAM_RATE_MIN <= rate <= self._max_rate:
                raise _Refuse(NRC.REQUEST_OUT_OF_RANGE)
            self._stream_rate = rate
        else:  # read-only or unknown DID
            raise _Refuse(NRC.REQUEST_OUT_OF_RANGE)
        return [b"\x6e" + req[1:3]]

    def _check_stage(self, data: bytes) -> None:
        """SPEC §5.4 step 1 record checks; each failure is 0x31."""
        uid = self.identity.uid
        check = check_slot(data, uid)
        if not check.valid or check.sequence is None:
            raise _Refuse(NRC.REQUEST_OUT_OF_RANGE)
        slot_a, slot_b = self.flash.slots
        if select_boot_slot(slot_a, slot_b, uid) is not None:
            if check.sequence != next_sequence(slot_a, slot_b, uid):
                raise _Refuse(NRC.REQUEST_OUT_OF_RANGE)

    # 0x31
    def _routine_control(self, req: bytes, now: float) -> list[bytes]:
        self._need_min(req, 2)
        rtype = req[1]
        if rtype not in (RoutineControlType.START, RoutineControlType.STOP,
                         RoutineControlType.RESULTS):
            raise _Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
        self._need_min(req, 4)
        rid = int.from_bytes(req[2:4], "big")
        head = req[:4]
        if rid == Routine.STREAM:
            return [self._stream_routine(req, rtype, head)]
        if rid == Routine.COMMIT:
            if rtype != RoutineControlType.START:
                raise _Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
            return self._commit(req, now)
        if rid == Routine.VERIFY:
            if rtype != RoutineControlType.START:
                raise _Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
            self._need_len(req, 5)
            slot = req[4]
            if slot not in (0, 1):
                raise _Refuse(NRC.REQUEST_OUT_OF_RANGE)
            raw = self.flash.read(slot)
            check = check_slot(raw, self.identity.uid)
            (stored_seq,) = struct.unpack_from("<I", raw, 8)
            result = VerifyResult(
                slot=slot,
                valid=check.valid,
                sequence=stored_seq,
                crc32=record_crc(raw),
            )
            return [b"\x71" + head[1:] + result.encode()]
        raise _Refuse(NRC.REQUEST_OUT_OF_RANGE)

    def _stream_routine(self, req: bytes, rtype: int, head: bytes) -> bytes:
        positive = b"\x71" + head[1:]
        if rtype == RoutineControlType.START:
            if len(req) not in (4, 6):
                raise _Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)
            rate = self._stream_rate
            if len(req) == 6:
                rate = int.from_bytes(req[4:6], "little")
                if not STREAM_RATE_MIN <= rate <= self._max_rate:
                    raise _Refuse(NRC.REQUEST_OUT_OF_RANGE)
            self._start_stream(rate)
            return positive
        self._need_len(req, 4)
        if rtype == RoutineControlType.STOP:
            self._streaming = False
            return positive
        result = StreamResult(running=self._streaming, rate=self._run_rate,
                              sent=self._sent % _U32)
        return positive + result.encode()

    def _commit(self, req: bytes, now: float) -> list[bytes]:
        """SPEC §5.4 step 2; the faults decide between success, 0x72 and a brownout."""
        self._need_extended()
        self._need_unlocked()
        self._need_len(req, 4)
        data, self._staged = self._staged, None
        if data is None:
            raise _Refuse(NRC.REQUEST_SEQUENCE_ERROR)
        self.counters.commits += 1
        target = self._commit_target()
        if self._use_fault("brownout"):
            self.counters.brownouts += 1
            self.flash.program(target, data, brownout_at=int(self.rng.integers(0, RECORD_SIZE)))
            # Power is gone: no answer to this request; the board comes back by itself.
            self._reboot(now, BROWNOUT_OFF_S)
            return []
        if self._use_fault("flashfail"):
            self.counters.flash_failures += 1
            self.flash.program(target, data, brownout_at=int(self.rng.integers(0, RECORD_SIZE)))
            raise _Refuse(NRC.GENERAL_PROGRAMMING_FAILURE)
        self.flash.program(target, data)
        (seq,) = struct.unpack_from("<I", data, 8)
        result = CommitResult(slot=target, sequence=seq)
        return [b"\x71" + req[1:4] + result.encode()]

    def _commit_target(self) -> int:
        """The slot not booted from (SPEC §5.4); without a boot slot, the one that is not
        the newest valid one, so a second commit before a reset never overwrites the first."""
        if self._active_slot is not None:
            return 1 - self._active_slot
        slot_a, slot_b = self.flash.slots
        newest = select_boot_slot(slot_a, slot_b, self.identity.uid)
        return 0 if newest is None else 1 - newest

    @staticmethod
    def _pending(sid: int, delay: float) -> list[tuple[float, bytes]]:
        if delay <= _P2_S:
            return []
        nrc = negative_response(sid, _RESPONSE_PENDING)
        n = max(1, math.ceil(delay / PENDING_INTERVAL_S))
        return [(i * PENDING_INTERVAL_S, nrc) for i in range(n)]

    # -- faults ------------------------------------------------------------------

    @property
    def faults(self) -> FaultConfig:
        return self._faults

    @faults.setter
    def faults(self, config: FaultConfig | None) -> None:
        """A new fault set starts afresh: its counts apply to the commits from now on,
        and its stall is scheduled anew."""
        self._faults = config if config is not None else FaultConfig()
        self._used: Counter[str] = Counter()
        self._stall_start: float | None = None
        self._stall_end: float | None = None

    def _use_fault(self, name: str) -> bool:
        """Consume one of the counted faults (brownout, flashfail) if any is left."""
        if self._used[name] < int(getattr(self._faults, name)):
            self._used[name] += 1
            return True
        return False

    def _slow_s(self) -> float:
        return max(0.0, float(self._faults.slow)) / 1000.0

    def _tick(self, now: float | None, sim_t: float | None) -> None:
        if sim_t is not None and sim_t > self._sim_t:
            self._sim_t = float(sim_t)
        if now is None:
            return
        self._now = now
        if self._faults.stall > 0 and self._stall_start is None:
            lo, hi = self.stall_window_s
            self._stall_start = now + float(self.rng.uniform(lo, hi))
            self._stall_end = self._stall_start + float(self._faults.stall)

    def _stalled(self, now: float | None) -> bool:
        """The board-level ``stall`` fault: once, for ``stall`` real seconds, the board
        neither answers nor streams (its main loop hangs)."""
        if self._stall_start is None or self._stall_end is None or now is None:
            return False
        if self._stall_start <= now < self._stall_end:
            if not self._in_stall:
                self._in_stall = True
                self.counters.stalls += 1
            return True
        self._in_stall = False
        return False

    # -- stream ------------------------------------------------------------------
    # A fleet forms every board's block of a tick in one numpy step: each board says what
    # it owes (plan_block), a PhysicsBank samples them all, form_blocks turns them into
    # SAMPLE_DTYPE rows. stream() is the same path for one board.

    def _start_stream(self, rate: int) -> None:
        self._streaming = True
        self._run_rate = rate
        self._run_t0 = self._sim_t
        self._run_k = 0
        self._sent = 0

    @property
    def max_rate(self) -> int:
        """The highest stream rate this board accepts (identity ``max_rate``, SPEC §5.3)."""
        return self._max_rate

    def plan_block(self, sim_t: float, now: float | None = None) -> BlockPlan | None:
        """What the stream owes up to simulated time ``sim_t``; None when nothing is due.

        Sample k of a stream run is taken at ``t0 + k / rate``. If the caller
        falls more than ``max_backlog`` samples behind, the oldest are dropped
        (seq still counts them) and the next sample carries OVERRUN, as a board
        with a full transmit FIFO does; a stalled board drops all of its due
        samples the same way. ``now`` (real seconds) is needed only for the
        stall fault; links always pass it. The board's state moves on as if the
        planned samples were sent: the caller must form them (:func:`form_blocks`).
        """
        self._tick(now, sim_t)
        if not self._streaming:
            return None
        rate = self._run_rate
        due = math.floor((self._sim_t - self._run_t0) * rate + 1e-9) + 1
        n = due - self._run_k
        if n <= 0:
            return None
        keep = 0 if self._stalled(now) else min(n, self.max_backlog)
        if keep < n:
            skip = n - keep
            self._run_k += skip
            self._seq = (self._seq + skip) % _U16
            self.counters.samples_dropped += skip
            if keep:
                self.counters.backlog_dropped += skip
            self._overrun = True
        if keep == 0:
            return None
        plan = BlockPlan(t0=self._run_t0 + self._run_k / rate, dt=1.0 / rate, n=keep,
                         seq=self._seq, overrun=self._overrun, boot_sim_t=self._boot_sim_t)
        self._run_k += keep
        self._sent += keep
        self._seq = (self._seq + keep) % _U16
        self._overrun = False
        return plan

    def stream(self, sim_t: float, now: float | None = None) -> list[RawSample]:
        """The samples due up to simulated time ``sim_t``, in order (:meth:`plan_block`)."""
        plan = self.plan_block(sim_t, now)
        if plan is None:
            return []
        block = self.source.samples(plan.t0, plan.dt, plan.n)
        return raw_samples(form_blocks([self], [plan], block))

    def _raw_block(self, plan: BlockPlan, temp: npt.NDArray[np.int64],
                   gyro: npt.NDArray[np.int64], accel: npt.NDArray[np.int64]) -> None:
        """The one per-board step every streamed block goes through.

        Called by :func:`form_blocks` with this board's readings as its sensors gave
        them (SPEC §3 LSBs, before compensation), whether the board streams alone or
        with a fleet: the place for anything the board does with its own raw data.
        """
        self.counters.samples += plan.n

    _handlers: dict[int, Any] = {
        SID.DIAGNOSTIC_SESSION_CONTROL: _session_control,
        SID.ECU_RESET: _ecu_reset,
        SID.READ_DID: _read_did,
        SID.SECURITY_ACCESS: _security_access,
        SID.WRITE_DID: _write_did,
        SID.ROUTINE_CONTROL: _routine_control,
        SID.TESTER_PRESENT: _tester_present,
    }




# -- the sample stream of many boards at once ---------------------------------------------


@dataclass(frozen=True)
class BlockPlan:
    """What one board's stream owes now: ``n`` samples from ``t0``, ``dt`` apart."""

    t0: float
    dt: float
    n: int
    seq: int
    """seq of the first sample."""
    overrun: bool
    """The first sample carries OVERRUN (samples were dropped before it)."""
    boot_sim_t: float
    """Simulated time of the board's boot: ``t_us`` counts from it."""


def _per_sample(values: Sequence[float], row: npt.NDArray[np.int64]) -> Any:
    """One value per board, as a scalar when all boards agree, else gathered per sample."""
    first = values[0]
    if all(v == first for v in values):
        return first
    return np.asarray(values, dtype=np.float64)[row]


def form_blocks(
    boards: Sequence[BoardFirmware],
    plans: Sequence[BlockPlan],
    block: SampleBlock,
    starts: npt.ArrayLike | None = None,
) -> npt.NDArray[np.void]:
    """Quantise, compensate and stamp the planned blocks of several boards (SPEC §3, §8.6).

    Board ``i``'s samples are rows ``starts[i]:starts[i + 1]`` of ``block`` (physical
    units) and of the result (``SAMPLE_DTYPE``); ``starts`` defaults to the plans'
    counts back to back. Each board's raw block passes through its
    :meth:`BoardFirmware._raw_block`.
    """
    counts = np.array([p.n for p in plans], dtype=np.int64)
    if starts is None:
        st = np.zeros(len(plans) + 1, dtype=np.int64)
        np.cumsum(counts, out=st[1:])
    else:
        st = np.asarray(starts, dtype=np.int64)
    total = int(st[-1])
    if block.t_s.shape[0] != total:
        raise ValueError(f"{block.t_s.shape[0]} samples for plans of {total}")
    row = np.repeat(np.arange(len(plans)), counts)
    scales = [fw.identity.scales for fw in boards]
    temp_lsb = _per_sample([sc.temp_lsb for sc in scales], row)
    gyro_lsb = _per_sample([sc.gyro_lsb for sc in scales], row)
    accel_lsb = _per_sample([sc.accel_lsb for sc in scales], row)
    g_lsb = gyro_lsb if np.ndim(gyro_lsb) == 0 else gyro_lsb[:, None]
    a_lsb = accel_lsb if np.ndim(accel_lsb) == 0 else accel_lsb[:, None]
    temp_raw, temp_sat = _quantise(np.asarray(block.temp_c, dtype=np.float64), temp_lsb)
    g_raw, g_sat = _quantise(np.asarray(block.gyro_dps, dtype=np.float64), g_lsb)
    a_raw, a_sat = _quantise(np.asarray(block.accel_g, dtype=np.float64), a_lsb)
    for i, fw in enumerate(boards):
        a, b = int(st[i]), int(st[i + 1])
        fw._raw_block(plans[i], temp_raw[a:b], g_raw[a:b], a_raw[a:b])
    status = np.zeros(total, dtype=np.int64)
    sat = temp_sat | g_sat.any(axis=1) | a_sat.any(axis=1)
    comps = [fw._comp for fw in boards]
    has = np.array([c is not None for c in comps], dtype=bool)
    status[~has[row]] |= int(Status.NO_CAL)
    if has.any():
        cal = [i for i, c in enumerate(comps) if c is not None]
        pos = np.full(len(plans), -1, dtype=np.int64)
        pos[cal] = np.arange(len(cal))
        sel = np.flatnonzero(has[row])
        which = pos[row[sel]]
        recs = [comps[i].record for i in cal]  # type: ignore[union-attr]
        lines = [comps[i].lines for i in cal]  # type: ignore[union-attr]
        t_raw = temp_raw[sel]
        temp_ok = t_raw != INVALID_RAW
        t_meas = t_raw.astype(np.float64) * (temp_lsb if np.ndim(temp_lsb) == 0
                                             else temp_lsb[sel])
        t_use = np.clip(t_meas, np.array([r.t_min for r in recs])[which],
                        np.array([r.t_max for r in recs])[which])
        status[sel[temp_ok & (t_use != t_meas)]] |= int(Status.OUT_OF_RANGE)
        g_off, g_ok = _offsets([ln[0] for ln in lines], which, t_use)
        a_off, a_ok = _offsets([ln[1] for ln in lines], which, t_use)
        g_ok &= temp_ok
        a_ok &= temp_ok
        g_sel, g_sat2 = _correct(g_raw[sel], g_off, g_ok,
                                 g_lsb if np.ndim(g_lsb) == 0 else g_lsb[sel])
        a_sel, a_sat2 = _correct(a_raw[sel], a_off, a_ok,
                                 a_lsb if np.ndim(a_lsb) == 0 else a_lsb[sel])
        g_raw, a_raw = g_raw.copy(), a_raw.copy()  # the raw blocks handed out stay raw
        g_raw[sel] = g_sel
        a_raw[sel] = a_sel
        sat[sel] |= g_sat2 | a_sat2
        status[sel[g_ok & a_ok]] |= int(Status.COMPENSATED)
    status[sat] |= int(Status.SATURATED)
    first = st[:-1][np.array([p.overrun for p in plans], dtype=bool) & (counts > 0)]
    status[first] |= int(Status.OVERRUN)
    boot = _per_sample([p.boot_sim_t for p in plans], row)
    rel_us = np.rint((np.asarray(block.t_s, dtype=np.float64) - boot) * 1e6)
    out = np.empty(total, dtype=SAMPLE_DTYPE)
    out["t_us"] = (np.maximum(rel_us, 0).astype(np.int64)) % _U32
    local = np.arange(total) - st[row]
    out["seq"] = (np.array([p.seq for p in plans], dtype=np.int64)[row] + local) % _U16
    out["temp"] = temp_raw
    out["gyro"] = g_raw
    out["accel"] = a_raw
    out["status"] = status
    return out


def _correct(
    raw: npt.NDArray[np.int64],
    offset: npt.NDArray[np.float64],
    ok: npt.NDArray[np.bool_],
    lsb: Any,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """measured - offset, requantised; read failures and uncompensated rows pass through."""
    valid = raw != INVALID_RAW
    corrected, sat = _quantise(raw * lsb - offset, lsb)
    use = ok[:, None] & valid
    return np.where(use, corrected, raw), (use & sat).any(axis=1)


def raw_samples(rows: npt.NDArray[np.void]) -> list[RawSample]:
    """``SAMPLE_DTYPE`` rows as :class:`RawSample` objects."""
    seq, t_us, temp, st = (rows["seq"].tolist(), rows["t_us"].tolist(), rows["temp"].tolist(),
                           rows["status"].tolist())
    gl, al = rows["gyro"].tolist(), rows["accel"].tolist()
    return [RawSample(seq[i], t_us[i], temp[i], (gl[i][0], gl[i][1], gl[i][2]),
                      (al[i][0], al[i][1], al[i][2]), st[i]) for i in range(len(seq))]
