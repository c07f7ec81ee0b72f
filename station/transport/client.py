"""The station's service client: udsoncan on either transport, SPEC §5 services.

Why udsoncan and not hand-rolled requests: it is the UDS client test engineers
already use with their own tools, so a board that works with this station works
with theirs, and the response parsing (positive/negative, response-pending,
P2/P2* timing) is not ours to get wrong. What is ours: the DID codecs, the
bounded retries, and turning every refusal into a typed error with the NRC.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any, TypeVar

import udsoncan
from udsoncan.client import Client
from udsoncan.exceptions import (
    InvalidResponseException,
    NegativeResponseException,
    TimeoutException,
    UnexpectedResponseException,
)

from firmware_protocol import nvm
from firmware_protocol.errors import MessageError
from firmware_protocol.services import (
    DID,
    NRC,
    CommitResult,
    Identity,
    NvmStatus,
    Routine,
    Session,
    StreamResult,
    VerifyResult,
    compute_key,
)
from station.errors import SecurityError, ServiceError, TransportError

log = logging.getLogger(__name__)
T = TypeVar("T")

#: silence that counts as "no answer of an earlier request is still on its way" (4 x P2)
_QUIET_S = 0.2
#: seed requests the unlock makes at most (a noisy link may spoil some)
_SEED_ROUNDS = 4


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


DID_CODECS = {
    DID.IDENTITY: _Raw(72),
    DID.SERIAL: _Raw(16),
    DID.NVM_STATUS: _Raw(16),
    DID.NVM_SLOT_A: _Raw(nvm.RECORD_SIZE),
    DID.NVM_SLOT_B: _Raw(nvm.RECORD_SIZE),
    DID.NVM_ACTIVE: _Raw(nvm.RECORD_SIZE),
    DID.NVM_STAGE: _Raw(nvm.RECORD_SIZE),
    DID.STREAM_RATE: _Raw(2),
}

NRC_NAMES = {int(n): n.name.lower() for n in NRC}


def nrc_name(code: int) -> str:
    return NRC_NAMES.get(code, f"0x{code:02X}")


class BoardClient:
    """SPEC §5 services of one board, with bounded retries on timeouts.

    A negative response is never retried here: it is the board's answer, and
    the caller decides (e.g. a lockout must not be hammered).
    """

    def __init__(
        self,
        connection: udsoncan.connections.BaseConnection,
        request_timeout: float = 1.0,
        retries: int = 3,
        p2_star: float = 5.0,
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
            }
        )
        self.retries = max(1, retries)
        self.p2_star = p2_star
        self.client = Client(connection, config=config, request_timeout=request_timeout + p2_star)  # type: ignore[arg-type]
        self.client.open()
        self.timeouts = 0
        self.retried = 0
        self._secret_source: Callable[[int], bytes] | None = None
        self._uid = b""

    def set_timing(self, request_timeout: float, retries: int, p2_star: float = 5.0) -> None:
        """Change timeouts in place (a quick probe first, normal patience after)."""
        self.retries = max(1, retries)
        self.p2_star = p2_star
        cfg = self.client.config
        cfg["request_timeout"] = request_timeout + p2_star
        cfg["p2_timeout"] = request_timeout
        cfg["p2_star_timeout"] = p2_star
        self.client.set_configs(cfg)

    def close(self) -> None:
        try:
            self.client.close()
        except Exception:  # noqa: BLE001
            pass

    def _call(self, what: str, fn: Callable[[], T], retry: bool = True) -> T:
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

    # reads -------------------------------------------------------------
    def _read_once(self, did: DID) -> bytes:
        return bytes(self.client.read_data_by_identifier_first(int(did)))

    def read(self, did: DID) -> bytes:
        return self._call(f"read {did.name}", lambda: self._read_once(did))

    def identity(self) -> Identity:
        ident = self._call("read IDENTITY", lambda: Identity.decode(self._read_once(DID.IDENTITY)))
        self._uid = ident.uid
        return ident

    def nvm_status(self) -> NvmStatus:
        return self._call("read NVM_STATUS", lambda: NvmStatus.decode(self._read_once(DID.NVM_STATUS)))

    def read_slot(self, slot: int) -> bytes:
        return self.read(DID.NVM_SLOT_A if slot == 0 else DID.NVM_SLOT_B)

    # sessions and security -------------------------------------------
    def session(self, session: Session) -> None:
        self._call(f"session {session.name}", lambda: self.client.change_session(int(session)))

    def tester_present(self) -> None:
        self._call("tester present", lambda: self.client.tester_present(), retry=False)

    def unlock(self, secret: bytes, uid: bytes) -> None:
        """Extended session + seed/key (SPEC §6). A refused key is never sent again.

        The board checks a key against the *last* seed it sent. So the seed is asked
        on a quiet link (answers to earlier, retried requests drained first), and a
        seed whose request needed a retry is not used (a straggler could be the answer
        to the other request, and the key would be wrong through no fault of the
        secret): the seed is asked again. The key is sent once: a refusal is final
        (the board counts it towards its lockout); an answer that never came is
        settled by asking for a seed again, which is all zeros when the key was
        accepted (ISO 14229), and only then is one more key sent, for a fresh seed.
        """
        self.session(Session.EXTENDED)
        keys = 0
        for _ in range(_SEED_ROUNDS):
            self._quiet()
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
                if exc.nrc in (NRC.INVALID_KEY, NRC.EXCEEDED_NUMBER_OF_ATTEMPTS):
                    raise SecurityError(
                        f"board refused the key (NRC {nrc_name(exc.nrc or 0)}): wrong product secret?"
                    ) from None
                if exc.nrc is not None or keys == 2:
                    raise
        raise ServiceError(f"security access: no clean seed after {_SEED_ROUNDS} requests")

    def _quiet(self) -> None:
        """Drain answers to earlier requests until the link has been silent for a while.

        Bounded by P2*: a board that keeps answering (responsePending) has that long.
        """
        conn = self.client.conn
        deadline = time.monotonic() + self.p2_star
        while time.monotonic() < deadline:
            if conn.wait_frame(timeout=_QUIET_S, exception=False) is None:
                return

    def _send_key(self, key: bytes) -> None:
        self._call("security access", lambda: self.client.send_key(1, key), retry=False)

    def _seed(self) -> bytes:
        try:
            resp = self._call("security access seed", lambda: self.client.request_seed(1))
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
        self._call(
            "stage record",
            lambda: self.client.write_data_by_identifier(int(DID.NVM_STAGE), record),
        )

    def _routine(self, routine: Routine, control: int, data: bytes | None, what: str,
                 retry: bool = True, decode: Callable[[bytes], T] | None = None) -> Any:
        def go() -> Any:
            resp = self.client.routine_control(int(routine), control, data)
            record = bytes(resp.service_data.routine_status_record or b"")
            return decode(record) if decode is not None else record

        return self._call(what, go, retry=retry)

    def commit(self) -> CommitResult:
        result: CommitResult = self._routine(Routine.COMMIT, 1, None, "commit", retry=False,
                                             decode=CommitResult.decode)
        return result

    def verify(self, slot: int) -> VerifyResult:
        result: VerifyResult = self._routine(Routine.VERIFY, 1, bytes([slot]), "verify",
                                             decode=VerifyResult.decode)
        return result

    def reset(self) -> None:
        self._call("reset", lambda: self.client.ecu_reset(1), retry=False)

    # stream ------------------------------------------------------------
    def start_stream(self, rate_hz: int) -> None:
        self._routine(Routine.STREAM, 1, int(rate_hz).to_bytes(2, "little"), "start stream")

    def stop_stream(self) -> None:
        self._routine(Routine.STREAM, 2, None, "stop stream")

    def stream_status(self) -> StreamResult:
        result: StreamResult = self._routine(Routine.STREAM, 3, None, "stream status",
                                             decode=StreamResult.decode)
        return result
