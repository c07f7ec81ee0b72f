"""The station's service client: udsoncan on either transport, SPEC §5 services.

Why udsoncan and not hand-rolled requests: it is the UDS client test engineers
already use with their own tools, so a board that works with this station works
with theirs, and the response parsing (positive/negative, response-pending,
P2/P2* timing) is not ours to get wrong. What is ours: the DID codecs, the
bounded retries, and turning every refusal into a typed error with the NRC.

Two ways of talking, chosen by the board's identity (SPEC §9):

- **v1.0 boards**: as the station always did. One 648-byte frame per slot,
  ``timeouts.request_s`` per attempt, ``retries.service`` attempts.
- **v1.1 boards** (and the identity read itself, before the version is known):
  slots, the active record, the staging buffer and the field state move in
  segments of ReadMemoryByAddress / WriteMemoryByAddress (SPEC §5.10). Every
  segment is checked on its own against the board's CRC-32 of it
  (CHECK_MEMORY) and retried on its own; each attempt waits only what SPEC
  §5.11 allows (P2 + wire time + an allowance) and ends at once when the link
  reports a damaged frame; responsePending is honoured as always. Budgets are
  bounded per request and per transfer; a budget spent on a damaged link ends in
  :class:`~station.errors.LinkNoiseError` with the measured frame-error rate.
  COMMIT and ECUReset, which must not simply be repeated, are recovered by asking
  the board what happened (NVM_STATUS / VERIFY, ACTIVE_SESSION).

Nothing here can write a wrong record: segments are only accepted when their
CRC-32 matches the board's, and the board stages the buffer only after its own
§7.3 checks and answers the CRC of what it staged, which must be the record's.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import udsoncan
from udsoncan.client import Client
from udsoncan.common.MemoryLocation import MemoryLocation
from udsoncan.exceptions import (
    InvalidResponseException,
    NegativeResponseException,
    TimeoutException,
    UnexpectedResponseException,
)

from firmware_protocol import memory, nvm
from firmware_protocol.crc import crc32_iso_hdlc
from firmware_protocol.errors import MessageError, NvmError
from firmware_protocol.field import FieldState
from firmware_protocol.services import (
    DID,
    DID_LENGTHS,
    NRC,
    CommitResult,
    Identity,
    NvmStatus,
    Routine,
    Session,
    StageResult,
    StreamResult,
    VerifyResult,
    compute_key,
)
from firmware_protocol.transfer import CAN_SEGMENT, UART_SEGMENT, attempt_timeout_s
from station.errors import LinkNoiseError, SecurityError, ServiceError, TransportError

log = logging.getLogger(__name__)
T = TypeVar("T")


class _Raw(udsoncan.DidCodec):
    """Fixed-length raw bytes: the codecs of SPEC §5.2 are ours, not udsoncan's."""

    def __init__(self, length: int) -> None:
        self.length = length

    def encode(self, value: Any) -> bytes:
        data = bytes(value)
        if len(data) != self.length:
            raise ValueError(f"expected {self.length} bytes, got {len(data)}")
        return data

    def decode(self, payload: bytes) -> bytes:
        return bytes(payload)

    def __len__(self) -> int:
        return self.length


DID_CODECS = {did: _Raw(length) for did, length in DID_LENGTHS.items()}

NRC_NAMES = {int(n): n.name.lower() for n in NRC}

#: The memory region behind each large DID (SPEC §5.10).
_REGION_OF = {
    DID.NVM_SLOT_A: memory.MemoryRegion.SLOT_A,
    DID.NVM_SLOT_B: memory.MemoryRegion.SLOT_B,
    DID.NVM_ACTIVE: memory.MemoryRegion.ACTIVE,
    DID.FIELD_STATE: memory.MemoryRegion.FIELD_STATE,
}
_REGION_NAMES = {
    memory.MemoryRegion.SLOT_A: "NVM slot A",
    memory.MemoryRegion.SLOT_B: "NVM slot B",
    memory.MemoryRegion.ACTIVE: "the active record",
    memory.MemoryRegion.STAGING: "the staging buffer",
    memory.MemoryRegion.FIELD_STATE: "the field state",
}

#: Attempts of one request or segment at most, whatever the link (SPEC §5.11).
ATTEMPTS_PER_REQUEST = 24
#: Failed attempts a whole transfer may spend: this plus 8 per segment (a single request:
#: ATTEMPTS_PER_REQUEST). At 1 % damaged bytes a 64-byte segment fails about 1.3 times.
TRANSFER_FAILURES_BASE = 16
TRANSFER_FAILURES_PER_SEGMENT = 8
#: A silent attempt waits this much longer than the one before (capped at request_s).
SILENT_GROWTH = 3.0
#: How often a waiting serial exchange looks at the link's frame-error counter.
WATCH_SLICE_S = 0.002
#: Real seconds to wait before asking again when the board answers 0x10 (rebooting).
BUSY_DELAY_S = 0.05
#: After a silent attempt, how long the link must stay quiet before the next one: an answer
#: a little later than the wait is discarded instead of answering the retry.
LATE_ANSWER_S = 0.05
#: silence before a seed is asked: no answer to an earlier request is still on its way (4 x P2)
QUIET_S = 0.2
#: seed requests one unlock makes at most (a noisy link may spoil some). A seed costs no
#: attempt towards the lockout, only a request: at 1 % damaged bytes about 40 % of seed
#: exchanges need a retry (and their seed is not used), so 4 rounds failed 1 unlock in ~40
#: (BENCHMARKS §5b, 2026-12-16: 19/20); 8 make it ~1 in 1,500
SEED_ROUNDS = 8
#: keys one unlock sends at most, each for a fresh seed, when answers come back damaged
#: (2 failed 1 single-attempt transaction in 20 at 1 % damaged bytes, BENCHMARKS §5b)
KEY_ROUNDS = 3
#: How long an unlock waits for the answers still owed to its earlier security-access
#: requests before it asks a seed: a request whose answer has not come by then (N_Bs plus
#: P2, twice over) was lost, not late. A seed that answered an older request would give a
#: key the board refuses and counts towards its lockout (SPEC §6).
SETTLE_S = 2.5
#: SID of SecurityAccess (seeds and keys: the answers an unlock must not mix up)
SECURITY_ACCESS = 0x27
#: After a stray responsePending, the board's next one comes within 2 s (SPEC §5.4).
PENDING_QUIET_S = 2.1
#: SPEC §4: how long an ISO-TP sender waits for a flow control (N_Bs). A board whose first
#: frame the host could not read waits this long for a flow control that never comes, and
#: answers nothing meanwhile; the next attempt waits it out instead of asking again and again.
ISOTP_N_BS_S = 1.0
#: Once the link damaged a frame, silence is read as damage too for this long (real s):
#: a request the board dropped leaves no trace on the host's side of the link.
NOISY_MEMORY_S = 60.0


def nrc_name(code: int) -> str:
    return NRC_NAMES.get(code, f"0x{code:02X}")


class _Damaged(TimeoutException):
    """The link dropped a damaged frame while this attempt waited: its answer is lost."""


class _Watched(udsoncan.connections.BaseConnection):
    """The link's udsoncan connection, watched for damaged frames while it waits.

    On a serial link every frame that fails its CRC is counted by the reader, and
    a v1.1 board answers a request it could not read with LINK_NAK (SPEC §1 rule
    7); either count moving while an answer is awaited and no sample arrived means
    this exchange was damaged, so the attempt ends at once instead of at its
    timeout. With samples flowing the watch stays off (their damage says nothing
    about our answer). CAN links are passed through: their losses are silent.
    """

    def __init__(self, inner: Any, link: Any) -> None:
        super().__init__(None)
        self.inner = inner
        self.name = inner.name  # the same logger: tests and tools listen on it
        self.logger = inner.logger
        self.link = link if getattr(link, "transport", "") == "serial" else None
        self.armed = False
        self.damaged = False
        """Set when the last wait ended on a damaged frame (udsoncan re-raises it as a plain
        timeout, so the client asks here)."""
        self.dropped = False
        """Set when that damage was only the board's LINK_NAK: it dropped our request unread
        (SPEC §1 rule 7), so even a request that is never repeated may be sent again."""
        self._mark: tuple[int, int] | None = None
        self._naks = 0
        self.asked: Counter[int] = Counter()
        """Requests sent, by SID."""
        self.answered: Counter[int] = Counter()
        """Answers seen (read, drained or discarded), by the SID they answer; a request the
        board dropped unread (LINK_NAK) or whose answer came damaged counts as answered."""
        self._last_sid = -1

    def owed(self, sid: int) -> int:
        """Answers to ``sid`` requests that have not come yet: late ones, or lost."""
        return max(0, self.asked[sid] - self.answered[sid])

    def forgive(self, sid: int) -> None:
        """Give the owed answers up as lost."""
        self.answered[sid] = self.asked[sid]

    def note(self, frame: bytes | None) -> None:
        """Count one response (a responsePending announces one, it is not one)."""
        if not frame:
            return
        if frame[0] == 0x7F:
            if len(frame) >= 3 and frame[2] != 0x78:
                self.answered[frame[1]] += 1
        elif frame[0] >= 0x40:
            self.answered[frame[0] - 0x40] += 1

    def wait_any(self, timeout: float | None) -> bytes | None:
        """Whatever arrives next, counted (the drains read through here)."""
        frame: bytes | None = self.inner.specific_wait_frame(timeout)
        self.note(frame)
        return frame

    def _counts(self) -> tuple[int, int]:
        """(frames dropped here + frames the board says it dropped, samples received)."""
        st = getattr(self.link, "stats", None)
        if st is None:
            return 0, 0
        return int(st.frame_errors) + int(getattr(st, "naks", 0)), int(st.samples)

    def open(self) -> _Watched:
        self.inner.open()
        return self

    def close(self) -> None:
        self.inner.close()

    def is_open(self) -> bool:
        return bool(self.inner.is_open())

    def empty_rxqueue(self) -> None:
        # answers already waiting are stale (udsoncan empties the queue before every
        # request): read them out first, so that they are counted, then let them go
        for _ in range(64):
            try:
                self.wait_any(0)
            except Exception:  # noqa: BLE001 - nothing waiting (or a closed link)
                break
        self.inner.empty_rxqueue()

    def _nak_count(self) -> int:
        return int(getattr(getattr(self.link, "stats", None), "naks", 0))

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        self.damaged = self.dropped = False
        self._mark = self._counts() if (self.armed and self.link is not None) else None
        self._naks = self._nak_count()
        if payload:
            self._last_sid = payload[0]
            self.asked[payload[0]] += 1
        self.inner.specific_send(payload, timeout)

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        if self._mark is None or timeout is None:
            return self.wait_any(timeout)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutException(f"no response within {timeout:.3f} s")
            try:
                return self.wait_any(min(left, WATCH_SLICE_S))
            except TimeoutException:
                errors, samples = self._counts()
                if samples == self._mark[1] and errors > self._mark[0]:
                    naks = self._nak_count() - self._naks
                    self.dropped = naks > 0 and naks == errors - self._mark[0]
                    self._mark = (errors, samples)
                    self.damaged = True
                    self.answered[self._last_sid] += 1  # the answer came damaged, or never will
                    raise _Damaged("the answer arrived damaged (frame failed its CRC)") from None


@dataclass
class _Budget:
    """What one request or segmented transfer may spend, and what it saw (the diagnosis)."""

    what: str
    max_failures: int
    link: Any
    attempts: int = 0
    failures: int = 0
    damaged: int = 0
    """Answers the link damaged: a frame that failed its CRC, a LINK_NAK, a segment that
    failed its CRC-32. This is what makes a link *noisy*."""
    malformed: int = 0
    """Answers that arrived whole but made no sense (wrong length, SID, record)."""
    silent: int = 0
    busy: int = 0
    resend_dropped: bool = False
    """A request that is never repeated is still sent again when the board NAKed it unread."""
    start: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.start = self._snapshot()

    def _snapshot(self) -> dict[str, int]:
        st = getattr(self.link, "stats", None)
        if st is None:
            return {}
        return {k: int(getattr(st, k, 0)) for k in ("frames", "frame_errors", "isotp_errors")}

    def delta(self) -> dict[str, int]:
        now = self._snapshot()
        return {k: now[k] - self.start.get(k, 0) for k in now}

    @property
    def noisy(self) -> bool:
        """Damage was seen: silence is then a damaged request too, not a missing board."""
        d = self.delta()
        return self.damaged > 0 or d.get("frame_errors", 0) > 0 or d.get("isotp_errors", 0) > 0

    def diagnosis(self, last: Exception | None) -> ServiceError:
        """The error that ends a spent budget: the link's measured damage, or plain silence."""
        d = self.delta()
        serial = getattr(self.link, "transport", "") == "serial"
        if serial and d.get("frame_errors", 0) > 0:
            bad, good = d["frame_errors"], d.get("frames", 0)
            rate = bad / max(1, bad + good)
            msg = (f"link too noisy: {rate * 100:.0f} % of frames failed CRC ({bad} of "
                   f"{bad + good} frames received during {self.what}; {self.silent} of "
                   f"{self.attempts} requests unanswered)")
            return LinkNoiseError(msg, rate, attempts=self.attempts)
        if self.noisy:
            rate = self.failures / max(1, self.attempts)
            isotp = d.get("isotp_errors", 0)
            extra = f", {isotp} ISO-TP errors" if isotp else ""
            msg = (f"link too noisy: {rate * 100:.0f} % of answers damaged or lost during "
                   f"{self.what} ({self.damaged + self.malformed} damaged, {self.silent} lost "
                   f"of {self.attempts} requests{extra})")
            return LinkNoiseError(msg, rate, attempts=self.attempts)
        return ServiceError(f"{self.what}: no valid response after {self.attempts} attempt(s): {last}")


class BoardClient:
    """SPEC §5 services of one board, with bounded retries on timeouts.

    A negative response is never retried here: it is the board's answer, and
    the caller decides (e.g. a lockout must not be hammered). The one exception
    is 0x10 from a v1.1 board, which SPEC §5.8 says means "rebooting, ask again".
    """

    def __init__(
        self,
        connection: udsoncan.connections.BaseConnection,
        request_timeout: float = 1.0,
        retries: int = 3,
        p2_star: float = 5.0,
        *,
        segment: int | None = None,
    ) -> None:
        config = dict(udsoncan.configs.default_client_config)
        config.update(
            {
                "data_identifiers": dict(DID_CODECS),
                "request_timeout": request_timeout + p2_star,
                "p2_timeout": request_timeout,
                "p2_star_timeout": p2_star,
                "exception_on_negative_response": True,
                "exception_on_invalid_response": True,
                "exception_on_unexpected_response": True,
                "use_server_timing": False,
                "server_address_format": 16,
                "server_memorysize_format": 16,
            }
        )
        self.retries = max(1, retries)
        self.request_timeout = request_timeout
        self.p2_star = p2_star
        self.link: Any = getattr(connection, "board_link", None)
        self.conn = _Watched(connection, self.link)
        self.client = Client(self.conn, config=config, request_timeout=request_timeout + p2_star)  # type: ignore[arg-type]
        self.client.open()
        self.timeouts = 0
        self.retried = 0
        self._secret_source: Callable[[int], bytes] | None = None
        self._uid = b""
        self.protocol: int | None = None
        """The board's protocol version, once its identity was read."""
        self.v11 = False
        """The board speaks SPEC v1.1: segmented transfers and the v1.1 retry policy."""
        transport = getattr(self.link, "transport", "")
        self.segment = segment or (CAN_SEGMENT if transport == "can" else UART_SEGMENT)
        self._staged: tuple[int, int] | None = None  # (crc32, sequence) of the record staged
        self._noisy_until = 0.0

    def set_timing(self, request_timeout: float, retries: int, p2_star: float = 5.0) -> None:
        """Change timeouts in place (a quick probe first, normal patience after)."""
        self.retries = max(1, retries)
        self.request_timeout = request_timeout
        self.p2_star = p2_star
        self._timing(request_timeout)

    def _timing(self, p2: float) -> None:
        cfg = self.client.config
        cfg["request_timeout"] = p2 + self.p2_star
        cfg["p2_timeout"] = p2
        cfg["p2_star_timeout"] = self.p2_star

    def close(self) -> None:
        try:
            self.client.close()
        except Exception:  # noqa: BLE001
            pass

    # -- the v1.0 way ------------------------------------------------------------

    def _call(self, what: str, fn: Callable[[], T], retry: bool = True) -> T:
        self._timing(self.request_timeout)  # the v1.1 policy may have shortened it
        attempts = self.retries if retry else 1
        last: Exception | None = None
        for attempt in range(attempts):
            try:
                return fn()
            except NegativeResponseException as exc:
                code = int(exc.response.code or 0)
                raise ServiceError(f"{what}: refused, NRC {nrc_name(code)}", nrc=code) from None
            except (TimeoutException, InvalidResponseException, UnexpectedResponseException,
                    MessageError) as exc:
                # MessageError: a positive response whose record does not decode (wrong
                # length, bad flag byte, non-ASCII serial, a seed of the wrong size): a
                # malformed answer like any other, never an exception the engine cannot type
                last = exc
                self.timeouts += isinstance(exc, TimeoutException)
                if attempt + 1 < attempts:
                    self.retried += 1
                    try:
                        self.client.conn.empty_rxqueue()
                    except Exception:  # noqa: BLE001
                        pass
                continue
            except TransportError:
                raise
            except OSError as exc:
                raise TransportError(f"{what}: {exc}") from None
        raise ServiceError(f"{what}: no valid response after {attempts} attempt(s): {last}")

    # -- the v1.1 way: one exchange under a budget ----------------------------------

    def _rate(self) -> tuple[str, float, float]:
        """(transport, rate, allowance) for SPEC §5.11's per-attempt wait."""
        link = self.link
        transport = getattr(link, "transport", "serial") or "serial"
        if transport == "can":
            bitrate = getattr(link, "bus_kwargs", {}).get("bitrate") or 500_000
            return "can", float(bitrate), 0.030
        url = str(getattr(link, "url", "")).lower()
        allowance = 0.100 if url.startswith(("socket://", "rfc2217://")) else 0.025
        return "serial", float(getattr(link, "baudrate", 115_200) or 115_200), allowance

    def _wait_s(self, request_len: int, response_len: int) -> float:
        transport, rate, allowance = self._rate()
        w = attempt_timeout_s(transport, request_len, response_len, rate, allowance)  # type: ignore[arg-type]
        if transport == "can" and max(request_len, response_len) > 7:
            # a multi-frame ISO-TP message whose first or flow-control frame was lost leaves
            # its sender waiting N_Bs before it sends anything else: asking again sooner only
            # queues answers behind it (SPEC §5.11); a quick probe (a request timeout below
            # N_Bs) keeps its own patience
            return w + ISOTP_N_BS_S if self.request_timeout >= ISOTP_N_BS_S else max(
                w, self.request_timeout)
        return min(w, self.request_timeout) if self.request_timeout > 0 else w

    def _budget(self, what: str, segments: int = 0) -> _Budget:
        if segments == 0:
            return _Budget(what, ATTEMPTS_PER_REQUEST, self.link)
        extra = TRANSFER_FAILURES_PER_SEGMENT * segments
        return _Budget(what, TRANSFER_FAILURES_BASE + extra, self.link)

    def _exchange(self, budget: _Budget, fn: Callable[[], T], request_len: int,
                  response_len: int) -> T:
        """One request until it is answered, under ``budget`` (SPEC §5.11)."""
        base = wait = self._wait_s(request_len, response_len)
        can = getattr(self.link, "transport", "") == "can"
        tries = quiet_run = 0
        last: Exception | None = None
        drain = 0.0
        while True:
            tries += 1
            budget.attempts += 1
            self._timing(wait)
            self.conn.armed = True
            isotp0 = budget.delta().get("isotp_errors", 0)
            try:
                return fn()
            except NegativeResponseException as exc:
                code = int(exc.response.code or 0)
                last = exc
                if code == NRC.GENERAL_REJECT:
                    budget.busy += 1  # rebooting (SPEC §5.8): like silence, after a delay
                    time.sleep(BUSY_DELAY_S)
                elif code == NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT:
                    # Our requests have the right length by construction: the board got a
                    # damaged one (SPEC §5.11: a lost delimiter read as 0x01 adds one byte
                    # that the CRC-16 cannot see). The board did nothing; send it again.
                    budget.damaged += 1
                else:
                    raise ServiceError(f"{budget.what}: refused, NRC {nrc_name(code)}",
                                       nrc=code) from None
            except (InvalidResponseException, UnexpectedResponseException, MessageError) as exc:
                last = exc
                if can:  # the mocks' CAN faults pass damaged data on (see _request)
                    budget.damaged += 1
                else:  # whole and CRC-checked, yet wrong: the board's bug, `retries` as in v1.0
                    budget.malformed += 1
                    quiet_run += 1
                drain = base  # most likely a late answer to an earlier request: more may follow
            except TimeoutException as exc:
                last = exc
                if self.conn.damaged:  # the answer came, damaged: retry at once
                    budget.damaged += 1
                    if self.conn.dropped and budget.resend_dropped:
                        # a request never repeated (the key, COMMIT) that the board NAKed
                        # was never read: sending it again is safe (SPEC §1 rule 7)
                        budget.max_failures += 1
                else:
                    budget.silent += 1
                    self.timeouts += 1
                    quiet_run += 1
                    drain = LATE_ANSWER_S  # it may still come, and must not answer the retry
                    if can and budget.delta().get("isotp_errors", 0) > isotp0:
                        wait = max(wait, base + ISOTP_N_BS_S)  # the board may wait out N_Bs
                    elif not self._noisy(budget):  # a slow board or host, not a lost request
                        wait = min(wait * SILENT_GROWTH, max(self.request_timeout, wait))
            except TransportError:
                raise
            except OSError as exc:
                raise TransportError(f"{budget.what}: {exc}") from None
            finally:
                self.conn.armed = False
            budget.failures += 1
            quiet_limit = not self._noisy(budget) and quiet_run >= self.retries
            if (tries >= ATTEMPTS_PER_REQUEST or budget.failures > budget.max_failures
                    or quiet_limit or budget.busy > ATTEMPTS_PER_REQUEST):
                raise budget.diagnosis(last)
            self.retried += 1
            self._drain(drain)
            drain = 0.0

    def _drain(self, quiet_s: float) -> None:
        """Discard what arrives until the link has been quiet for ``quiet_s`` (at most P2*).

        An answer that comes after its request timed out would otherwise be taken for the
        answer to the next request: harmless for a resent read of the same bytes, caught by
        the CRCs for another segment, but a seed from an earlier requestSeed would give a
        wrong key. A late responsePending announces more: the drain then waits for it.
        """
        try:
            self.conn.empty_rxqueue()
        except Exception:  # noqa: BLE001
            return
        if quiet_s <= 0:
            return
        deadline = time.monotonic() + self.p2_star
        window = quiet_s
        while time.monotonic() < deadline:
            try:
                frame = self.conn.wait_any(window)
            except TimeoutException:
                return
            except Exception:  # noqa: BLE001 - a closed link: nothing more will come
                return
            pending = frame is not None and len(frame) == 3 and frame[0] == 0x7F and frame[2] == 0x78
            window = PENDING_QUIET_S if pending else quiet_s

    def _noisy(self, budget: _Budget) -> bool:
        """Has this link damaged frames lately? Then silence is a damaged request too."""
        now = time.monotonic()
        if budget.noisy:
            self._noisy_until = now + NOISY_MEMORY_S
        return now < self._noisy_until

    def _request(self, what: str, fn: Callable[[], T], request_len: int, response_len: int,
                 retry: bool = True, confirm: bool = False, resend_dropped: bool = False) -> T:
        """A single service: the v1.1 policy on a v1.1 board (or before the version is
        known), the v1.0 one otherwise.

        ``confirm`` (idempotent reads): on a CAN link that has shown damage, or always for
        the identity, the answer counts once two in a row agree. A CAN frame is protected by
        the bus's CRC on a real bus, but the mocks' faults (a model of a bad gateway or
        adapter) pass damaged data on, and a small record has no CRC of its own.
        """
        if self.v11 or self.protocol is None:
            budget = self._budget(what)
            if not retry:
                budget.max_failures = 0
                budget.resend_dropped = resend_dropped
            value = self._exchange(budget, fn, request_len, response_len)
            if not (confirm and getattr(self.link, "transport", "") == "can"):
                return value
            if self.protocol is not None and not self._noisy(budget):
                return value
            for _ in range(ATTEMPTS_PER_REQUEST):
                again = self._exchange(budget, fn, request_len, response_len)
                if again == value:
                    return value
                budget.damaged += 1
                value = again
            raise budget.diagnosis(MessageError(f"{what}: no two answers agreed"))
        return self._call(what, fn, retry)

    # reads -------------------------------------------------------------
    def _read_once(self, did: DID) -> bytes:
        return bytes(self.client.read_data_by_identifier_first(int(did)))

    def _read_did(self, did: DID, what: str) -> bytes:
        return self._request(what, lambda: self._read_once(did), 3, 3 + DID_LENGTHS[did],
                             confirm=True)

    def read(self, did: DID) -> bytes:
        if self.v11 and did in _REGION_OF:
            return self.read_region(_REGION_OF[did])
        return self._read_did(did, f"read {did.name}")

    def identity(self) -> Identity:
        ident = self._request(
            "read IDENTITY", lambda: Identity.decode(self._read_once(DID.IDENTITY)), 3,
            3 + DID_LENGTHS[DID.IDENTITY], confirm=True)
        self._uid = ident.uid
        self.protocol = ident.protocol_version
        self.v11 = ident.speaks_v1_1()
        return ident

    def nvm_status(self) -> NvmStatus:
        return self._request(
            "read NVM_STATUS", lambda: NvmStatus.decode(self._read_once(DID.NVM_STATUS)), 3,
            3 + DID_LENGTHS[DID.NVM_STATUS], confirm=True)

    def read_slot(self, slot: int) -> bytes:
        return self.read(DID.NVM_SLOT_A if slot == 0 else DID.NVM_SLOT_B)

    def field_state(self) -> FieldState:
        """The board's live field state (SPEC §8.7; v1.1 boards only)."""
        return FieldState.decode(self.read(DID.FIELD_STATE))

    # segmented transfers (v1.1) ----------------------------------------------
    def _read_memory_once(self, address: int, size: int) -> bytes:
        resp = self.client.read_memory_by_address(MemoryLocation(address, size, 16, 16))
        assert resp is not None
        return bytes(resp.service_data.memory_block)

    def _crc_list(self, budget: _Budget, address: int, size: int) -> tuple[int, ...]:
        """The board's CRC-32 of every segment of a range (CHECK_MEMORY). At most one CRC per
        4 bytes of a segment in one answer, so the list is no easier to damage than a segment."""
        per_request = max(1, min(memory.CHECK_MEMORY_MAX_SEGMENTS, self.segment // 4))
        span = self.segment * per_request
        out: list[int] = []
        for off, n in memory.segments(size, span):
            count = memory.check_memory_count(n, self.segment)
            option = memory.check_memory_option(address + off, n, self.segment)

            def go(option: bytes = option, count: int = count) -> tuple[int, ...]:
                resp = self.client.routine_control(int(Routine.CHECK_MEMORY), 1, option)
                record = bytes(resp.service_data.routine_status_record or b"")
                return memory.decode_crc_list(record, count)

            out += self._exchange(budget, go, 11, 4 + 4 * count)
        return tuple(out)

    def read_region(self, region: memory.MemoryRegion) -> bytes:
        """A whole region in segments, each checked against the board's CRC-32 (SPEC §5.10)."""
        info = memory.region_info(region)
        plan = memory.segments(info.length, self.segment)
        budget = self._budget(f"reading {_REGION_NAMES[region]}", len(plan))
        crcs = self._crc_list(budget, info.base, info.length)
        parts: list[bytes] = []
        for k, (off, n) in enumerate(plan):
            previous: bytes | None = None

            def read(address: int = info.base + off, n: int = n) -> bytes:
                return self._read_memory_once(address, n)

            while True:
                chunk = self._exchange(budget, read, 6, 1 + n)
                if len(chunk) == n and crc32_iso_hdlc(chunk) == crcs[k]:
                    parts.append(chunk)
                    break
                # a damaged answer, or a late one meant for another segment; the same bytes
                # twice mean our CRC list is the damaged one (or the region moved): ask again
                budget.damaged += 1
                budget.failures += 1
                if budget.failures > budget.max_failures:
                    raise budget.diagnosis(MessageError(f"segment {k} failed its CRC-32"))
                self._drain(self._wait_s(6, 1 + n))  # a late answer must not answer the retry
                if chunk == previous:
                    crcs = self._crc_list(budget, info.base, info.length)
                previous = chunk
        return b"".join(parts)

    def _write_segments(self, budget: _Budget, base: int, data: bytes,
                        which: list[int] | None = None) -> None:
        plan = memory.segments(len(data), self.segment)
        for k, (off, n) in enumerate(plan):
            if which is not None and k not in which:
                continue
            chunk = data[off:off + n]

            def write(address: int = base + off, chunk: bytes = chunk) -> Any:
                return self.client.write_memory_by_address(
                    MemoryLocation(address, len(chunk), 16, 16), chunk)

            self._exchange(budget, write, 6 + n, 6)

    def _stage_segmented(self, record: bytes) -> None:
        info = memory.region_info(memory.MemoryRegion.STAGING)
        plan = memory.segments(len(record), self.segment)
        budget = self._budget("staging the record", len(plan))
        want = nvm.record_crc(record)
        self._write_segments(budget, info.base, record)
        for _ in range(4):
            try:
                res = self._exchange(budget, self._stage_once, 4, 8)
            except ServiceError as exc:
                if exc.nrc != NRC.REQUEST_OUT_OF_RANGE:
                    raise
                res = None
            if res is not None and res.crc32 == want:
                return
            # refused, or an answer that is not our record's CRC: compare the buffer
            crcs = self._crc_list(budget, info.base, len(record))
            bad = [k for k, c in enumerate(memory.segment_crcs(record, self.segment)) if crcs[k] != c]
            if not bad and res is None:
                # the buffer holds exactly our record and the board refuses it: its answer
                raise ServiceError("stage record: refused, NRC request_out_of_range",
                                   nrc=NRC.REQUEST_OUT_OF_RANGE)
            if bad:
                budget.damaged += len(bad)
                self._write_segments(budget, info.base, record, bad)
            else:  # the buffer is right, so the answer was damaged: STAGE again (idempotent)
                budget.damaged += 1
        raise budget.diagnosis(MessageError("the staging buffer never matched the record"))

    def _stage_once(self) -> StageResult:
        resp = self.client.routine_control(int(Routine.STAGE), 1, None)
        return StageResult.decode(bytes(resp.service_data.routine_status_record or b""))

    # sessions and security -------------------------------------------
    def session(self, session: Session) -> None:
        self._request(f"session {session.name}", lambda: self.client.change_session(int(session)),
                      2, 6)

    def tester_present(self) -> None:
        self._request("tester present", lambda: self.client.tester_present(), 2, 2, retry=False)

    def unlock(self, secret: bytes, uid: bytes) -> None:
        """Extended session + seed/key (SPEC §6). A refused key is never sent again.

        The board checks a key against the *last* seed it sent. So the seed is asked
        on a quiet link (late answers to earlier requests drained first), and a seed
        whose request needed a retry is not used: a straggler could be the answer to
        the other request, and the key would be wrong through no fault of the secret;
        the seed is asked again. The key is sent once: a refusal is final (the board
        counts it towards its lockout); an answer that never came is settled by asking
        for a seed again, which is all zeros when the key was accepted (ISO 14229),
        and only then is one more key sent, for a fresh seed (at most KEY_ROUNDS keys: each
        is the proven key for its own seed, and a damaged request is dropped by the board,
        not counted towards its lockout).
        """
        self.session(Session.EXTENDED)
        keys = 0
        doubtful_refusals = 0
        for _ in range(SEED_ROUNDS):
            self._drain(QUIET_S)
            doubtful = not self._settle(SECURITY_ACCESS)
            retried = self.retried
            seed = self._seed()
            if seed and seed == bytes(len(seed)):
                return  # unlocked (the previous key's answer was lost)
            if self.retried != retried:
                continue  # which request did that seed answer? ask again on a quiet link
            keys += 1
            try:
                self._send_key(compute_key(secret, uid, seed))
                return
            except ServiceError as exc:
                if (exc.nrc == NRC.INVALID_KEY and doubtful and not doubtful_refusals
                        and keys < KEY_ROUNDS):
                    # the seed may have answered an older request whose answer was given up
                    # as lost: one more key, for a seed asked on a settled link (the board's
                    # lockout comes at the third refusal in a row)
                    doubtful_refusals += 1
                    continue
                if exc.nrc in (NRC.INVALID_KEY, NRC.EXCEEDED_NUMBER_OF_ATTEMPTS):
                    raise SecurityError(
                        f"board refused the key (NRC {nrc_name(exc.nrc or 0)}): wrong product secret?"
                    ) from None
                if exc.nrc == NRC.REQUEST_SEQUENCE_ERROR and keys < KEY_ROUNDS:
                    continue  # a repeat of a key the board had taken: the next seed tells
                if exc.nrc is not None or keys == KEY_ROUNDS:
                    raise
        raise ServiceError(f"security access: no clean seed after {SEED_ROUNDS} requests")

    def _settle(self, sid: int) -> bool:
        """Wait (at most SETTLE_S) for the answers still owed to earlier ``sid`` requests.

        A host that stalls (a busy machine: the GIL, the ISO-TP threads) can take an answer
        later than any drain's quiet window; the next request would then get it. True when
        nothing was owed by the end; False when answers were given up as lost, so that a
        refusal of the key that follows may be the stale seed's and not the secret's.
        """
        deadline = time.monotonic() + SETTLE_S
        while self.conn.owed(sid):
            left = deadline - time.monotonic()
            if left <= 0:
                self.conn.forgive(sid)
                return False
            try:
                self.conn.wait_any(min(left, LATE_ANSWER_S))
            except TimeoutException:
                continue
            except Exception:  # noqa: BLE001 - a closed link: nothing more will come
                self.conn.forgive(sid)
                return False
        return True

    def _send_key(self, key: bytes) -> None:
        # a key the board NAKed unread is sent again (SPEC §1 rule 7); should the NAK have
        # been for noise before it, the board answers the repeat requestSequenceError,
        # which unlock() settles with a seed
        self._request("security access", lambda: self.client.send_key(1, key), 18, 2, retry=False,
                      resend_dropped=True)

    def _seed(self) -> bytes:
        try:
            resp = self._request("security access seed", lambda: self.client.request_seed(1), 2, 18)
        except ServiceError as exc:
            if exc.nrc == NRC.REQUIRED_TIME_DELAY_NOT_EXPIRED:
                raise SecurityError("board is locked out after wrong keys; retry later") from None
            raise
        return bytes(resp.service_data.seed)

    # NVM ---------------------------------------------------------------
    def stage(self, record: bytes) -> None:
        # Retried like a read: staging only holds the record in RAM (SPEC §5.4), and
        # staging the same bytes again leaves the same record staged, so a request or
        # answer lost on a noisy link costs one resend, not a whole NVM transaction.
        try:
            seq = nvm.decode_record(record).sequence
        except NvmError:
            seq = -1
        self._staged = (nvm.record_crc(record), seq)
        if self.v11:
            self._stage_segmented(record)
            return
        self._call(
            "stage record",
            lambda: self.client.write_data_by_identifier(int(DID.NVM_STAGE), record),
        )

    def _routine(self, routine: Routine, control: int, data: bytes | None, what: str,
                 retry: bool = True, decode: Callable[[bytes], T] | None = None,
                 response_len: int = 8, confirm: bool = False) -> Any:
        def go() -> Any:
            resp = self.client.routine_control(int(routine), control, data)
            record = bytes(resp.service_data.routine_status_record or b"")
            return decode(record) if decode is not None else record

        return self._request(what, go, 4 + len(data or b""), response_len, retry=retry,
                             confirm=confirm)

    def commit(self) -> CommitResult:
        if not self.v11:
            result: CommitResult = self._routine(Routine.COMMIT, 1, None, "commit", retry=False,
                                                 decode=CommitResult.decode)
            return result
        return self._commit_recovering()

    def _commit_recovering(self) -> CommitResult:
        """COMMIT on a v1.1 board: a lost answer is settled by asking the board.

        NVM_STATUS still ``staged``: the request never arrived, send it again. Not
        staged: the commit ran; the slot that VERIFYs with the staged record's CRC and
        sequence is its result. Neither: it did not land (torn by a power loss), which is
        the caller's to retry, as in v1.0.
        """
        budget = self._budget("commit")
        for _ in range(ATTEMPTS_PER_REQUEST):
            try:
                budget.max_failures = 0
                result: CommitResult = self._exchange(budget, self._commit_once, 4, 9)
                return result
            except LinkNoiseError:
                pass
            except ServiceError as exc:
                if exc.nrc is not None:
                    raise
            status = self.nvm_status()
            if status.staged:
                continue
            landed = self._find_staged_slot()
            if landed is not None:
                return landed
            raise ServiceError("commit: no valid response, and no slot holds the staged record "
                               "(the board may have lost power while programming)")
        raise budget.diagnosis(None)

    def _commit_once(self) -> CommitResult:
        resp = self.client.routine_control(int(Routine.COMMIT), 1, None)
        return CommitResult.decode(bytes(resp.service_data.routine_status_record or b""))

    def _find_staged_slot(self) -> CommitResult | None:
        if self._staged is None:
            return None
        crc, seq = self._staged
        for slot in (0, 1):
            v = self.verify(slot)
            if v.valid and v.crc32 == crc and v.sequence == seq:
                return CommitResult(slot=slot, sequence=seq)
        return None

    def verify(self, slot: int) -> VerifyResult:
        result: VerifyResult = self._routine(Routine.VERIFY, 1, bytes([slot]), "verify",
                                             decode=VerifyResult.decode, response_len=14,
                                             confirm=True)
        return result

    def active_session(self) -> Session:
        """ACTIVE_SESSION (0xF186, v1.1): the session the board is in."""
        raw = self._read_did(DID.ACTIVE_SESSION, "read ACTIVE_SESSION")
        try:
            return Session(raw[0])
        except ValueError:
            raise ServiceError(f"read ACTIVE_SESSION: unknown session {raw.hex()}") from None

    def reset(self) -> None:
        if not self.v11:
            self._call("reset", lambda: self.client.ecu_reset(1), retry=False)
            return
        self._reset_recovering()

    def _reset_recovering(self) -> None:
        """ECUReset on a v1.1 board. A reboot ends in the default session (SPEC §5.4), so a
        lost answer is settled by ACTIVE_SESSION: default means it reset, extended (entered
        before the reset for this purpose) means the request was lost."""
        if self.active_session() is not Session.EXTENDED:
            self.session(Session.EXTENDED)
        budget = self._budget("reset")
        for _ in range(ATTEMPTS_PER_REQUEST):
            try:
                budget.max_failures = 0
                self._exchange(budget, lambda: self.client.ecu_reset(1), 2, 2)
                return
            except LinkNoiseError:
                pass
            except ServiceError as exc:
                if exc.nrc is not None:
                    raise
            time.sleep(BUSY_DELAY_S)
            if self.active_session() is not Session.EXTENDED:
                return
        raise budget.diagnosis(None)

    # stream ------------------------------------------------------------
    def start_stream(self, rate_hz: int) -> None:
        self._routine(Routine.STREAM, 1, int(rate_hz).to_bytes(2, "little"), "start stream",
                      response_len=4)

    def stop_stream(self) -> None:
        self._routine(Routine.STREAM, 2, None, "stop stream", response_len=4)

    def stream_status(self) -> StreamResult:
        result: StreamResult = self._routine(Routine.STREAM, 3, None, "stream status",
                                             decode=StreamResult.decode, response_len=11,
                                             confirm=True)
        return result
