"""What a simulated board is made of, as types: the seam between the shell and its core.

A mock board is a shell (:class:`mocks.board.Board`: the two clocks, the board-level
faults, the stream's backlog, what its links call) holding a core that does what
firmware does. Cores are interchangeable because the shell and the links see them
only through the Protocols here:

- :class:`BoardCore`: the protocol side of one board (UDS, NVM, framing, the stream's
  samples). Implementations: the Python reference (:mod:`mocks.firmware`) and the C
  library (:mod:`mocks.cboard`).
- :class:`CanUds`: a core that brings its own ISO-TP server (the C one) gives the CAN
  link this (:meth:`BoardCore.attach_can`) instead of letting the link run can-isotp
  in front of ``handle_request``.
- :class:`LinkedBoard`: what a link (``serial_link``, ``can_link``) asks of the board
  it carries. A link imports this module only, never a concrete board or core.

:class:`BoardSpec` is everything a board is built from, once, for every core.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import KW_ONLY, dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from firmware_protocol.field import FieldPolicy
from firmware_protocol.framing import FrameDecoder
from firmware_protocol.messages import Scales
from firmware_protocol.nvm import LAYOUT_VERSION, NvmRecord
from firmware_protocol.services import (
    PROTOCOL_V1_1,
    STREAM_RATE_MAX,
    Identity,
    NvmStatus,
    Session,
)

from .faults import FaultConfig
from .flash import Flash

if TYPE_CHECKING:
    from .physics import BoardTruth, SampleSource

__all__ = [
    "BOOT_TIME_S",
    "BROWNOUT_OFF_S",
    "MAX_BACKLOG",
    "PENDING_INTERVAL_S",
    "STALL_WINDOW_S",
    "BlockPlan",
    "BoardCore",
    "BoardIdentity",
    "BoardSpec",
    "CanUds",
    "FirmwareCounters",
    "LinkedBoard",
    "ProtocolVersion",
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

#: The SPEC version a board speaks.
ProtocolVersion = Literal["1.0", "1.1"]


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

    def record(self, protocol_version: int = PROTOCOL_V1_1) -> Identity:
        return Identity(
            uid=self.uid,
            serial=self.serial,
            hw_version=self.hw_version,
            fw_version=self.fw_version,
            protocol_version=protocol_version,
            nvm_layout_version=LAYOUT_VERSION,
            node_id=self.node_id,
            gyro_lsb=self.scales.gyro_lsb,
            accel_lsb=self.scales.accel_lsb,
            temp_lsb=self.scales.temp_lsb,
            max_rate=self.max_rate,
            product_id=self.product_id,
            model=self.model,
        )


@dataclass(frozen=True)
class BoardSpec:
    """Everything one board is built from, whatever its core.

    ``rng`` and ``flash`` are shared by the shell and the core (the stall draw, the
    seeds, the brownout byte; the NVM); :meth:`resolved` makes the missing ones, once,
    so both hold the same objects. ``truth`` defaults to the source's own.
    """

    identity: BoardIdentity
    secret: bytes
    source: SampleSource
    faults: FaultConfig | None = None
    rng: np.random.Generator | None = None
    _: KW_ONLY
    flash: Flash | None = None
    truth: BoardTruth | None = None
    sim_t: float = 0.0
    """Simulated seconds at power-on."""
    now: float = 0.0
    """Real (monotonic) seconds at power-on."""
    max_backlog: int = MAX_BACKLOG
    stall_window_s: tuple[float, float] = STALL_WINDOW_S
    protocol: ProtocolVersion = "1.1"
    field_policy: FieldPolicy | None = None
    field_sample_hz: float | None = None

    def __post_init__(self) -> None:
        if len(self.identity.uid) != 12:
            raise ValueError("uid must be 12 bytes")
        if self.protocol not in ("1.0", "1.1"):
            raise ValueError(f"protocol must be one of ['1.0', '1.1'], got {self.protocol!r}")

    def resolved(self) -> BoardSpec:
        """This spec with its rng, flash and truth made concrete (idempotent)."""
        return replace(
            self,
            secret=bytes(self.secret),
            rng=self.rng if self.rng is not None else np.random.default_rng(),
            flash=self.flash if self.flash is not None else Flash(),
            truth=self.truth if self.truth is not None else getattr(self.source, "truth", None),
        )

    @property
    def board_rng(self) -> np.random.Generator:
        """The resolved rng (call :meth:`resolved` first)."""
        assert self.rng is not None, "BoardSpec.resolved() first"
        return self.rng

    @property
    def board_flash(self) -> Flash:
        """The resolved flash (call :meth:`resolved` first)."""
        assert self.flash is not None, "BoardSpec.resolved() first"
        return self.flash


@dataclass
class FirmwareCounters:
    """What the board did, for tests and the fleet's status; all monotonic.

    One object per board, shared by the shell (requests, answers, stalls, the stream's
    drops) and its core (boots, commits, flash faults)."""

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
    field_writes: int = 0  # NVM writes of the board's own field updates (SPEC §8.7)
    brownouts: int = 0
    flash_failures: int = 0
    boots: int = 0
    stalls: int = 0
    stall_swallowed: int = 0  # requests that arrived while stalled (no answer)
    naks: int = 0  # LINK_NAKs sent for frames the UART dropped (SPEC §1 rule 7)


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


@runtime_checkable
class BoardCore(Protocol):
    """The firmware of one board: what differs between a Python and a C board.

    The shell calls it with its clocks already advanced (``now`` real seconds, ``sim_t``
    simulated ones), after its own fault checks: a stalled board's core is not asked
    to answer. A core writes its own counters (boots, commits, brownouts, flash
    failures, field writes) into the shell's :class:`FirmwareCounters`.
    """

    @property
    def session(self) -> Session: ...
    @property
    def unlocked(self) -> bool: ...
    @property
    def streaming(self) -> bool: ...
    @property
    def active_slot(self) -> int | None: ...
    @property
    def active_record(self) -> NvmRecord | None: ...
    @property
    def staged(self) -> bytes | None: ...
    @property
    def max_rate(self) -> int:
        """The highest stream rate this board accepts (identity ``max_rate``, SPEC §5.3)."""
        ...

    def nvm_status(self) -> NvmStatus: ...

    def arm(self, faults: FaultConfig) -> None:
        """A new fault set: its counted faults (brownout, flashfail) apply from now on."""
        ...

    def dispatch(self, req: bytes, now: float, sim_t: float) -> list[bytes]:
        """The answers to one UDS request (none: suppressed or power lost)."""
        ...

    def reset(self, now: float, sim_t: float) -> None:
        """Power-cycle at once: RAM is lost, NVM kept."""
        ...

    def frame_decoder(self) -> FrameDecoder:
        """The SPEC §1 receiver a UART link feeds the host's bytes to."""
        ...

    def uds_frame(self, response: bytes) -> bytes:
        """One response as UART bytes (SPEC §1)."""
        ...

    def nak_frame(self, kind: str) -> bytes | None:
        """The LINK_NAK frame for a frame the UART dropped (``kind`` is the receiver's
        counter), or None for a board that has none (v1.0)."""
        ...

    def plan(self, sim_t: float, now: float | None, stalled: Callable[[], bool],
             max_backlog: int) -> BlockPlan | None:
        """What the stream owes up to ``sim_t``; None when nothing is due. A board that
        is ``stalled()`` (asked only when it matters: the call counts the stall) sends
        nothing; more than ``max_backlog`` due samples lose the oldest (OVERRUN)."""
        ...

    def form_block(self, plan: BlockPlan, temp: npt.NDArray[np.int64],
                   gyro: npt.NDArray[np.int64], accel: npt.NDArray[np.int64],
                   saturated: npt.NDArray[np.bool_],
                   status: npt.NDArray[np.int64]) -> npt.NDArray[np.void] | None:
        """Turn one planned block's raw readings (SPEC §3 LSBs) into samples (§8.6).

        Either in place (compensate ``gyro`` / ``accel``, set ``status`` bits, mark
        more ``saturated``) and return None, or return the block's own
        ``SAMPLE_DTYPE`` rows (a core that stamps its samples itself)."""
        ...

    def attach_can(self, tick: Callable[[float], float]) -> CanUds | None:
        """A CAN link takes this board: the core's own ISO-TP server, from now on the
        path of its UDS, or None (the link runs can-isotp in front of
        ``handle_request``). ``tick(now)`` advances the shell's clocks and returns its
        simulated time, for a server that is called without the shell."""
        ...


@runtime_checkable
class CanUds(Protocol):
    """A board-side ISO-TP server of a core's own (SPEC §4): frames in, frames out."""

    def frame(self, arb_id: int, data: bytes, now: float) -> None:
        """A frame from the bus on the board's request identifier."""
        ...

    def service(self, now: float) -> list[tuple[int, bytes]]:
        """Run the server's timers; the frames it sent since the last call."""
        ...

    def busy(self) -> bool:
        """A transfer is under way (its timers want a look soon)."""
        ...


@runtime_checkable
class LinkedBoard(Protocol):
    """What a link asks of the board it carries (:class:`mocks.board.Board` is one)."""

    def frame_decoder(self) -> FrameDecoder: ...

    def handle_request(self, req: bytes, now: float, *,
                       sim_t: float | None = None) -> list[tuple[float, bytes]]: ...

    def link_nak(self, kind: str) -> bytes | None: ...

    def uds_frame(self, response: bytes) -> bytes: ...

    def attach_can(self) -> CanUds | None: ...
