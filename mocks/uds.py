"""The Python core's UDS server: one handler per service, over the core's parts.

:meth:`UdsServer.dispatch` applies the timers that ran out (S3, the lockout, the
busy window after a boot), finds the service and runs it; a handler is a flat list
of checks that raise :class:`~mocks.session.Refuse`. The NRC order is the one
:mod:`mocks.firmware` documents (ISO 14229-1's, and SPEC §5.4 where it fixes one).
The state is not here: session and security are :class:`~mocks.session.SessionState`,
the slots :class:`~mocks.nvm_state.NvmState`, the stream
:class:`~mocks.stream.StreamState`, the memory transfers
:class:`~mocks.memory_services.MemoryServices`.
"""

from __future__ import annotations

import struct
from collections.abc import Callable

import numpy as np

from firmware_protocol.nvm import RECORD_SIZE, check_slot, record_crc
from firmware_protocol.services import (
    DID,
    KEY_LEN,
    NRC,
    SEED_LEN,
    SESSION_TIMING,
    SID,
    STREAM_RATE_MIN,
    Routine,
    RoutineControlType,
    Session,
    StreamResult,
    VerifyResult,
    encode_serial,
    negative_response,
    verify_key,
)

from .core import BOOT_TIME_S, BROWNOUT_OFF_S
from .memory_services import MemoryServices
from .nvm_state import NvmState, ProgramFailed
from .session import Refuse, SessionState, need_len, need_min
from .stream import StreamState

__all__ = ["UdsServer"]

_U32 = 1 << 32
#: Services a v1.0 board does not have (it answers them 0x11 serviceNotSupported).
_V11_SIDS = frozenset({SID.READ_MEMORY_BY_ADDRESS, SID.WRITE_MEMORY_BY_ADDRESS})


class UdsServer:
    """Requests in, answers out; what a service changes lives in the parts it is given."""

    def __init__(
        self,
        *,
        secret: bytes,
        rng: np.random.Generator,
        v11: bool,
        session: SessionState,
        nvm: NvmState,
        stream: StreamState,
        memory: MemoryServices,
        reboot: Callable[[float, float], None],
        enter: Callable[[Session], None],
        field_state: Callable[[float], bytes],
    ) -> None:
        """``reboot(now, off_s)`` boots the core and refuses requests for ``off_s``;
        ``enter(session)`` changes the session (and erases the staging buffer);
        ``field_state(now)`` is the FIELD_STATE DID's bytes."""
        self._secret = secret
        self._rng = rng
        self._v11 = v11
        self._session = session
        self._nvm = nvm
        self._stream = stream
        self._memory = memory
        self._reboot = reboot
        self._enter = enter
        self._field_state = field_state
        self._sim_t = 0.0
        self._handlers: dict[int, Callable[[bytes, float], list[bytes]]] = {
            SID.DIAGNOSTIC_SESSION_CONTROL: self._session_control,
            SID.ECU_RESET: self._ecu_reset,
            SID.READ_DID: self._read_did,
            SID.READ_MEMORY_BY_ADDRESS: memory.read_memory,
            SID.SECURITY_ACCESS: self._security_access,
            SID.WRITE_DID: self._write_did,
            SID.ROUTINE_CONTROL: self._routine_control,
            SID.WRITE_MEMORY_BY_ADDRESS: memory.write_memory,
            SID.TESTER_PRESENT: self._tester_present,
        }

    def dispatch(self, req: bytes, now: float, sim_t: float) -> list[bytes]:
        if not req:
            return [negative_response(0, NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)]
        sid = req[0]
        self._sim_t = sim_t
        s = self._session
        if s.expired(now):
            self._enter(Session.DEFAULT)
        s.host_seen = now
        if s.busy_until is not None:
            if now < s.busy_until:
                return [negative_response(sid, NRC.GENERAL_REJECT)]
            s.busy_until = None
        s.last_request = now
        handler = self._handlers.get(sid)
        if handler is None or (sid in _V11_SIDS and not self._v11):
            return [negative_response(sid, NRC.SERVICE_NOT_SUPPORTED)]
        try:
            return handler(req, now)
        except Refuse as refuse:
            return [negative_response(sid, refuse.nrc)]

    # 0x10
    def _session_control(self, req: bytes, now: float) -> list[bytes]:
        need_min(req, 2)
        sub = req[1]
        if sub not in (Session.DEFAULT, Session.EXTENDED):
            raise Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
        need_len(req, 2)
        self._enter(Session(sub))
        return [bytes([0x50, sub]) + SESSION_TIMING]

    # 0x11
    def _ecu_reset(self, req: bytes, now: float) -> list[bytes]:
        need_min(req, 2)
        if req[1] != 0x01:
            raise Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
        need_len(req, 2)
        self._reboot(now, BOOT_TIME_S)
        return [b"\x51\x01"]

    # 0x3E
    def _tester_present(self, req: bytes, now: float) -> list[bytes]:
        need_min(req, 2)
        if req[1] & 0x7F:
            raise Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
        need_len(req, 2)
        if req[1] & 0x80:
            return []
        return [b"\x7e\x00"]

    # 0x27
    def _security_access(self, req: bytes, now: float) -> list[bytes]:
        s = self._session
        s.need_extended()  # the whole service is extended-only: checked first (ISO)
        need_min(req, 2)
        sub = req[1]
        if sub not in (0x01, 0x02):
            raise Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
        if sub == 0x01:
            need_len(req, 2)
            if s.lockout_until is not None:
                raise Refuse(NRC.REQUIRED_TIME_DELAY_NOT_EXPIRED)
            if s.unlocked:
                return [b"\x67\x01" + bytes(SEED_LEN)]
            fresh = bytes(SEED_LEN)
            while not any(fresh):  # an all-zero seed means "already unlocked" to a client
                fresh = bytes(self._rng.bytes(SEED_LEN))
            s.seed = fresh
            return [b"\x67\x01" + fresh]
        need_len(req, 2 + KEY_LEN)
        seed, s.seed = s.seed, None
        if seed is None:
            raise Refuse(NRC.REQUEST_SEQUENCE_ERROR)
        if verify_key(self._secret, self._nvm.identity.uid, seed, req[2:]):
            s.unlocked = True
            s.attempts = 0
            return [b"\x67\x02"]
        raise Refuse(s.key_failed(now))

    # 0x22
    def _read_did(self, req: bytes, now: float) -> list[bytes]:
        need_min(req, 3)
        need_len(req, 3)  # one DID per request (SPEC §5.2)
        did = int.from_bytes(req[1:3], "big")
        nvm = self._nvm
        if did == DID.IDENTITY:
            value = nvm.identity_bytes
        elif did == DID.SERIAL:
            value = encode_serial(nvm.identity.serial)
        elif did == DID.NVM_STATUS:
            value = nvm.status(self._session.staged is not None).encode()
        elif did == DID.NVM_SLOT_A:
            value = nvm.flash.read(0)
        elif did == DID.NVM_SLOT_B:
            value = nvm.flash.read(1)
        elif did == DID.NVM_ACTIVE:
            if nvm.active_bytes is None:
                raise Refuse(NRC.CONDITIONS_NOT_CORRECT)
            value = nvm.active_bytes
        elif did == DID.STREAM_RATE:
            value = struct.pack("<H", self._stream.rate)
        elif did == DID.FIELD_STATE and self._v11:
            value = self._field_state(now)
        elif did == DID.ACTIVE_SESSION and self._v11:
            value = bytes([self._session.session])
        else:  # NVM_STAGE is write-only; anything else is unknown
            raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
        return [b"\x62" + req[1:3] + value]

    # 0x2E
    def _write_did(self, req: bytes, now: float) -> list[bytes]:
        need_min(req, 3)
        did = int.from_bytes(req[1:3], "big")
        data = req[3:]
        if did == DID.NVM_STAGE:
            self._session.need_extended()
            self._session.need_unlocked()
            if len(data) != RECORD_SIZE:
                raise Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)
            self._nvm.check_stage(data)
            self._session.staged = bytes(data)
        elif did == DID.STREAM_RATE:
            if len(data) != 2:
                raise Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)
            rate = int.from_bytes(data, "little")
            if not STREAM_RATE_MIN <= rate <= self._stream.max_rate:
                raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
            self._stream.rate = rate
        else:  # read-only or unknown DID
            raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
        return [b"\x6e" + req[1:3]]

    # 0x31
    def _routine_control(self, req: bytes, now: float) -> list[bytes]:
        need_min(req, 2)
        rtype = req[1]
        if rtype not in (RoutineControlType.START, RoutineControlType.STOP,
                         RoutineControlType.RESULTS):
            raise Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
        need_min(req, 4)
        rid = int.from_bytes(req[2:4], "big")
        head = req[:4]
        if rid == Routine.STREAM:
            return [self._stream_routine(req, rtype, head)]
        if rid in (Routine.COMMIT, Routine.VERIFY) or (
                rid in (Routine.STAGE, Routine.CHECK_MEMORY) and self._v11):
            if rtype != RoutineControlType.START:
                raise Refuse(NRC.SUB_FUNCTION_NOT_SUPPORTED)
            if rid == Routine.COMMIT:
                return self._commit(req, now)
            if rid == Routine.STAGE:
                return [self._memory.stage(req, head)]
            if rid == Routine.CHECK_MEMORY:
                return [self._memory.check_memory(req, head, now)]
            return [self._verify(req, head)]
        raise Refuse(NRC.REQUEST_OUT_OF_RANGE)

    def _verify(self, req: bytes, head: bytes) -> bytes:
        need_len(req, 5)
        slot = req[4]
        if slot not in (0, 1):
            raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
        raw = self._nvm.flash.read(slot)
        check = check_slot(raw, self._nvm.identity.uid)
        (stored_seq,) = struct.unpack_from("<I", raw, 8)
        result = VerifyResult(slot=slot, valid=check.valid, sequence=stored_seq,
                              crc32=record_crc(raw))
        return b"\x71" + head[1:] + result.encode()

    def _stream_routine(self, req: bytes, rtype: int, head: bytes) -> bytes:
        positive = b"\x71" + head[1:]
        st = self._stream
        if rtype == RoutineControlType.START:
            if len(req) not in (4, 6):
                raise Refuse(NRC.INCORRECT_MESSAGE_LENGTH_OR_INVALID_FORMAT)
            rate = st.rate
            if len(req) == 6:
                rate = int.from_bytes(req[4:6], "little")
                if not STREAM_RATE_MIN <= rate <= st.max_rate:
                    raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
            st.start(rate, self._sim_t)
            return positive
        need_len(req, 4)
        if rtype == RoutineControlType.STOP:
            st.streaming = False
            return positive
        result = StreamResult(running=st.streaming, rate=st.run_rate, sent=st.sent % _U32)
        return positive + result.encode()

    def _commit(self, req: bytes, now: float) -> list[bytes]:
        """SPEC §5.4 step 2; the faults decide between success, 0x72 and a brownout."""
        s = self._session
        s.need_extended()
        s.need_unlocked()
        need_len(req, 4)
        data, s.staged = s.staged, None
        if data is None:
            raise Refuse(NRC.REQUEST_SEQUENCE_ERROR)
        try:
            result = self._nvm.commit(data)
        except ProgramFailed:
            raise Refuse(NRC.GENERAL_PROGRAMMING_FAILURE) from None
        if result is None:
            # Power is gone: no answer to this request; the board comes back by itself.
            self._reboot(now, BROWNOUT_OFF_S)
            return []
        return [b"\x71" + req[1:4] + result.encode()]
