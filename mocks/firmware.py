"""The board side of SPEC.md as pure logic: the Python reference core.

:class:`PythonCore` is what a real board's main loop would run, minus the
hardware: the UDS server (sessions, security access, NVM staging and commit,
stream control), boot-slot selection and compensation of the sample stream.
It does no I/O and owns no thread. :func:`python_board` puts it in the shell
(:class:`mocks.board.Board`: clocks, board-level faults, backlog) that a link
(``serial_link``, ``can_link``) feeds request bytes with
:meth:`~mocks.board.Board.handle_request` and pulls due samples from with
:meth:`~mocks.board.Board.stream` (a fleet forms the due samples of all its boards
at once: :meth:`~mocks.board.Board.plan_block`, then :func:`~mocks.board.form_blocks`,
the same path); that split keeps every protocol rule testable without a pty or a
bus, and keeps the two transports honest (they cannot differ in behaviour, because
neither has any).

The core is its parts, one concern each: :mod:`mocks.uds` (the services),
:mod:`mocks.session` (session and security state), :mod:`mocks.memory_services`
(the SPEC §5.10 transfers), :mod:`mocks.stream` (the stream, its backlog and
compensation), :mod:`mocks.nvm_state` (identity and NVM) and
:mod:`mocks.field` (field updates).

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
  slot, but that sensor runs uncompensated (neither COMPENSATED nor NO_CAL,
  and no OUT_OF_RANGE: that flag says a clamped temperature was *used*).
- Field updates (SPEC §8.7) run in :mod:`mocks.field` on a board whose active
  record sets flag bit1; records written by today's station do not, so a
  station's boards change NVM only by COMMIT unless a test asks otherwise.
- ``protocol="1.0"`` makes a v1.0 board: identity 0x0100, no memory services
  (0x23 / 0x3D answer 0x11), no STAGE / CHECK_MEMORY (0x31), no FIELD_STATE
  (0x31), no field updates. Compensation follows v1.1's rounding either way
  (v1.0 did not define it).

Faults (``mocks.faults.FaultConfig``, docs/mocks.md): ``slow`` delays every
response; ``brownout`` / ``flashfail`` are counts of the next COMMITs that
lose power / fail with 0x72 (brownouts first), counted from the moment the
fault set was assigned; ``stall`` silences the board once, at a random point
of ``stall_window_s`` after it first runs.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from firmware_protocol.framing import FrameDecoder, encode_frame
from firmware_protocol.messages import NakReason, Status, link_nak_payload, uds_payload
from firmware_protocol.nvm import NvmRecord
from firmware_protocol.services import STREAM_RATE_MAX, STREAM_RATE_MIN, NvmStatus, Session

from .board import Board, form_blocks, raw_samples
from .core import (  # BROWNOUT_OFF_S, MAX_BACKLOG, BoardIdentity re-exported: tests take them here
    BROWNOUT_OFF_S,
    MAX_BACKLOG,
    BlockPlan,
    BoardIdentity,
    BoardSpec,
    CanUds,
    FirmwareCounters,
    ProtocolVersion,
)
from .faults import FaultConfig
from .field import FieldUpdater
from .memory_services import MemoryServices
from .nvm_state import NvmState
from .session import SessionState
from .stream import StreamState
from .uds import UdsServer

__all__ = ["BROWNOUT_OFF_S", "MAX_BACKLOG", "BoardIdentity", "BoardSpec",
           "Protocol", "PythonCore", "form_blocks", "python_board", "raw_samples"]

#: The SPEC version a board speaks (:data:`mocks.core.ProtocolVersion`).
Protocol = ProtocolVersion
_NAK = {"crc": NakReason.CRC, "cobs": NakReason.COBS, "short": NakReason.SHORT,
        "oversize": NakReason.OVERSIZE}


class PythonCore:
    """The Python reference firmware of one board (a :class:`~mocks.core.BoardCore`)."""

    def __init__(self, spec: BoardSpec, counters: FirmwareCounters) -> None:
        """``spec`` resolved (:meth:`BoardSpec.resolved`); ``counters`` the shell's."""
        self.protocol: ProtocolVersion = spec.protocol
        self._v11 = spec.protocol == "1.1"
        self.identity = spec.identity
        self.source = spec.source
        self._counters = counters
        self.sim_t = float(spec.sim_t)
        self._max_rate = max(STREAM_RATE_MIN, min(STREAM_RATE_MAX, spec.identity.max_rate))
        self.security = SessionState()
        self.nvm = NvmState(spec.identity, spec.protocol, spec.board_flash, spec.board_rng,
                            counters)
        self.stream = StreamState(self._max_rate, counters)
        self.field = FieldUpdater(self.nvm.field_write, spec.field_policy, enabled=self._v11,
                                  sample_hz=spec.field_sample_hz)
        """The field-update loop (SPEC §8.7), for tests and the fleet's status."""
        self.memory = MemoryServices(self.security, self.nvm, self._field_state_bytes)
        self.uds = UdsServer(secret=spec.secret, rng=spec.board_rng, v11=self._v11,
                             session=self.security, nvm=self.nvm, stream=self.stream,
                             memory=self.memory, reboot=self._reboot, enter=self._enter,
                             field_state=self._field_state_bytes)
        self._boot(spec.now)

    # -- boot ----------------------------------------------------------------

    def _boot(self, now: float) -> None:
        """What the board does after power-on or reset: SPEC §5.4 step 4 and §7.4."""
        self._counters.boots += 1
        self.security.boot(now)
        self.memory.clear()  # the v1.1 staging buffer (SPEC §5.10)
        self.stream.boot(self.sim_t)
        self.nvm.boot()
        self.field.boot(self.nvm.active_record, self.nvm.active_slot, self.sim_t,
                        self.identity.scales, self.stream.rate)

    def _reboot(self, now: float, off_s: float) -> None:
        """Boot now, but refuse requests (0x10) for ``off_s``: the board is still starting."""
        self._boot(now)
        self.security.busy_until = now + off_s

    def _enter(self, session: Session) -> None:
        self.security.enter(session)
        self.memory.clear()  # it lives as long as the unlock that wrote it

    def reset(self, now: float, sim_t: float) -> None:
        self.sim_t = sim_t
        self._boot(now)

    def arm(self, faults: FaultConfig) -> None:
        self.nvm.arm(faults)

    # -- state -----------------------------------------------------------------

    @property
    def session(self) -> Session:
        return self.security.session

    @property
    def unlocked(self) -> bool:
        return self.security.unlocked

    @property
    def streaming(self) -> bool:
        return self.stream.streaming

    @property
    def active_slot(self) -> int | None:
        return self.nvm.active_slot

    @property
    def active_record(self) -> NvmRecord | None:
        return self.nvm.active_record

    @property
    def staged(self) -> bytes | None:
        return self.security.staged

    @property
    def max_rate(self) -> int:
        return self._max_rate

    def nvm_status(self) -> NvmStatus:
        return self.nvm.status(self.security.staged is not None)

    def field_suspended(self, t: float | None) -> bool:
        """SPEC §8.7 rule 3: a host is attached, so the board does not update in the field."""
        s = self.security
        if (s.session is not Session.DEFAULT and not s.s3_over(t)) or self.stream.streamed:
            return True
        if s.host_seen is None or t is None:
            return False
        return t - s.host_seen < self.field.policy.host_quiet_s

    def _field_state_bytes(self, now: float) -> bytes:
        return self.field.state(self.field_suspended(now)).encode()

    # -- requests and frames -----------------------------------------------------

    def dispatch(self, req: bytes, now: float, sim_t: float) -> list[bytes]:
        self.sim_t = sim_t
        return self.uds.dispatch(req, now, sim_t)

    def frame_decoder(self) -> FrameDecoder:
        return FrameDecoder()

    def uds_frame(self, response: bytes) -> bytes:
        """A v1.1 board ends a frame with a second 0x00, so a damaged delimiter still ends
        it (the host drops it at once, and the next frame does not merge with it)."""
        frame = encode_frame(uds_payload(response))
        return frame + b"\x00" if self._v11 else frame

    def nak_frame(self, kind: str) -> bytes | None:
        if not self._v11:
            return None
        return encode_frame(link_nak_payload(_NAK.get(kind, NakReason.PAYLOAD))) + b"\x00"

    def attach_can(self, tick: Callable[[float], float]) -> CanUds | None:
        return None  # the CAN link's can-isotp carries this core's requests

    # -- stream ------------------------------------------------------------------

    def start_stream(self, rate: int) -> None:
        """Start a stream run at ``rate`` now, as the stream routine does (for tests)."""
        self.stream.start(rate, self.sim_t)

    def plan(self, sim_t: float, now: float | None, stalled: Callable[[], bool],
             max_backlog: int) -> BlockPlan | None:
        self.sim_t = sim_t
        if not self.stream.streaming:
            self.field.run(self.source, sim_t, self.field_suspended(now))
            return None
        return self.stream.plan(sim_t, stalled, max_backlog)

    def form_block(self, plan: BlockPlan, temp: npt.NDArray[np.int64],
                   gyro: npt.NDArray[np.int64], accel: npt.NDArray[np.int64],
                   saturated: npt.NDArray[np.bool_],
                   status: npt.NDArray[np.int64]) -> npt.NDArray[np.void] | None:
        comp = self.nvm.comp
        if comp is None:
            status |= int(Status.NO_CAL)
            return None
        status[:], g_sat, a_sat = self.stream.compensate(comp, self.identity.scales, temp,
                                                         gyro, accel)
        saturated |= g_sat | a_sat
        return None


def python_board(spec: BoardSpec) -> Board[PythonCore]:
    """A board with the Python reference core inside."""
    return Board(spec, PythonCore)
