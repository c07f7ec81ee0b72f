"""One simulated board: a shell (clocks, board-level faults, counters, the stream's
backlog, what its links call) holding a core that does what firmware does.

The shell is the simulated world around the firmware, the same for every core: it
keeps the two clocks (``now`` real monotonic seconds, passed by the caller, for what
a host measures in wall time; ``sim_t`` simulated seconds of the shared
:class:`~mocks.chamber.SimClock`, for what the board measures with its own clock),
carries out the ``stall`` and ``slow`` faults (the board's main loop hangs; every
answer is late, with responsePending beyond P2), counts requests and answers, and
hands the core the due samples' raw readings. Everything the firmware decides is the
core's (:class:`~mocks.core.BoardCore`): the Python reference
(:func:`mocks.firmware.python_board`) or the C library (:func:`mocks.cboard.c_board`).

A fleet forms the due samples of all its boards at once: each board says what it
owes (:meth:`Board.plan_block`), a PhysicsBank samples them all, :func:`form_blocks`
turns them into ``SAMPLE_DTYPE`` rows; :meth:`Board.stream` is the same path for one
board.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import numpy as np
import numpy.typing as npt

from firmware_protocol.compensation import quantise
from firmware_protocol.framing import FrameDecoder
from firmware_protocol.messages import SAMPLE_DTYPE, RawSample, Status
from firmware_protocol.nvm import NvmRecord
from firmware_protocol.services import (
    NRC,
    P2_MS,
    SID,
    NvmStatus,
    Session,
    negative_response,
)

from .core import PENDING_INTERVAL_S, BlockPlan, BoardCore, BoardSpec, CanUds, FirmwareCounters
from .faults import FaultConfig
from .physics import SampleBlock

if TYPE_CHECKING:
    from .flash import Flash

__all__ = ["Board", "form_blocks", "raw_samples"]

_U32 = 1 << 32
_U16 = 1 << 16
_P2_S = P2_MS / 1000.0
_RESPONSE_PENDING = NRC.REQUEST_CORRECTLY_RECEIVED_RESPONSE_PENDING

CoreT = TypeVar("CoreT", bound=BoardCore)


class Board(Generic[CoreT]):
    """One board. Not thread-safe: one link thread drives it.

    ``faults`` carries the board-level faults (``stall``, ``slow``, ``brownout``,
    ``flashfail``); link-level ones belong to the link. It may be replaced at run time
    (``board.faults = ...``), e.g. by a test that wants the next commit to brown out.
    """

    def __init__(self, spec: BoardSpec,
                 make_core: Callable[[BoardSpec, FirmwareCounters], CoreT]) -> None:
        """``make_core(spec, counters)`` builds the core from the resolved spec."""
        spec = spec.resolved()
        self.spec = spec
        self.identity = spec.identity
        self.secret = spec.secret
        self.source = spec.source
        self.truth = spec.truth
        self.rng = spec.board_rng
        self.flash: Flash = spec.board_flash
        self.max_backlog = int(spec.max_backlog)
        self.stall_window_s = spec.stall_window_s
        self.counters = FirmwareCounters()
        self._sim_t = float(spec.sim_t)
        self._now: float | None = None
        self._in_stall = False
        self.core: CoreT = make_core(spec, self.counters)
        self.faults = spec.faults

    # -- introspection ---------------------------------------------------------------

    @property
    def uid(self) -> bytes:
        return self.identity.uid

    @property
    def sim_t(self) -> float:
        return self._sim_t

    @property
    def session(self) -> Session:
        return self.core.session

    @property
    def unlocked(self) -> bool:
        return self.core.unlocked

    @property
    def streaming(self) -> bool:
        return self.core.streaming

    @property
    def active_slot(self) -> int | None:
        return self.core.active_slot

    @property
    def active_record(self) -> NvmRecord | None:
        return self.core.active_record

    @property
    def staged(self) -> bytes | None:
        return self.core.staged

    @property
    def max_rate(self) -> int:
        """The highest stream rate this board accepts (identity ``max_rate``, SPEC §5.3)."""
        return self.core.max_rate

    def nvm_status(self) -> NvmStatus:
        return self.core.nvm_status()

    # -- the links' side -----------------------------------------------------------------

    def frame_decoder(self) -> FrameDecoder:
        """The SPEC §1 receiver a UART link feeds the host's bytes to (this board's own)."""
        return self.core.frame_decoder()

    def uds_frame(self, response: bytes) -> bytes:
        """One response as UART bytes (SPEC §1)."""
        return self.core.uds_frame(response)

    def attach_can(self) -> CanUds | None:
        """A CAN link takes this board: the core's own ISO-TP server, or None (the link
        runs can-isotp in front of :meth:`handle_request`)."""
        return self.core.attach_can(self._can_tick)

    def _can_tick(self, now: float) -> float:
        self._tick(now, None)
        return self._sim_t

    def link_nak(self, kind: str) -> bytes | None:
        """The LINK_NAK frame for a frame the UART dropped (SPEC §1 rule 7), or None.

        ``kind`` is the receiver's counter (``crc``, ``cobs``, ``short``, ``oversize``,
        or ``payload`` for a frame whose payload was unusable). A v1.0 board, and a
        board that is stalled or rebooting, stays silent.
        """
        frame = self.core.nak_frame(kind)
        if frame is None or self._stalled(self._now) or self._in_stall:
            return None
        self.counters.naks += 1
        return frame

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
                responses = self.core.dispatch(data, now, self._sim_t)
        except Exception:  # noqa: BLE001 - a board answers whatever happens inside (0x10)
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

    @staticmethod
    def _pending(sid: int, delay: float) -> list[tuple[float, bytes]]:
        if delay <= _P2_S:
            return []
        nrc = negative_response(sid, _RESPONSE_PENDING)
        n = max(1, math.ceil(delay / PENDING_INTERVAL_S))
        return [(i * PENDING_INTERVAL_S, nrc) for i in range(n)]

    def reset(self, now: float = 0.0, *, sim_t: float | None = None) -> None:
        """Power-cycle the board at once (no reboot delay): what a fixture's power switch does."""
        self._tick(None, sim_t)
        self.core.reset(now, self._sim_t)

    # -- faults ------------------------------------------------------------------------

    @property
    def faults(self) -> FaultConfig:
        return self._faults

    @faults.setter
    def faults(self, config: FaultConfig | None) -> None:
        """A new fault set starts afresh: its counts apply to the commits from now on,
        and its stall is scheduled anew."""
        self._faults = config if config is not None else FaultConfig()
        self._stall_start: float | None = None
        self._stall_end: float | None = None
        self.core.arm(self._faults)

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

    # -- stream ----------------------------------------------------------------------

    def plan_block(self, sim_t: float, now: float | None = None) -> BlockPlan | None:
        """What the stream owes up to simulated time ``sim_t``; None when nothing is due.

        If the caller falls more than ``max_backlog`` samples behind, the oldest are
        dropped and the next sample carries OVERRUN, as a board with a full transmit
        FIFO does; a stalled board sends none of its due samples. ``now`` (real
        seconds) is needed only for the stall fault; links always pass it. The board's
        state moves on as if the planned samples were sent: the caller must form them
        (:func:`form_blocks`).
        """
        self._tick(now, sim_t)
        t = now if now is not None else self._now
        return self.core.plan(self._sim_t, t, lambda: self._stalled(now), self.max_backlog)

    def stream(self, sim_t: float, now: float | None = None) -> list[RawSample]:
        """The samples due up to simulated time ``sim_t``, in order (:meth:`plan_block`)."""
        plan = self.plan_block(sim_t, now)
        if plan is None:
            return []
        block = self.source.samples(plan.t0, plan.dt, plan.n)
        return raw_samples(form_blocks([self], [plan], block))


# -- the sample stream of many boards at once ---------------------------------------------


def _per_sample(values: Sequence[float], row: npt.NDArray[np.int64]) -> Any:
    """One value per board, as a scalar when all boards agree, else gathered per sample."""
    first = values[0]
    if all(v == first for v in values):
        return first
    return np.asarray(values, dtype=np.float64)[row]


def form_blocks(
    boards: Sequence[Board[Any]],
    plans: Sequence[BlockPlan],
    block: SampleBlock,
    starts: npt.ArrayLike | None = None,
) -> npt.NDArray[np.void]:
    """Quantise, compensate and stamp the planned blocks of several boards (SPEC §3, §8.6).

    Board ``i``'s samples are rows ``starts[i]:starts[i + 1]`` of ``block`` (physical
    units) and of the result (``SAMPLE_DTYPE``); ``starts`` defaults to the plans'
    counts back to back. Each board's core turns its raw block into samples
    (:meth:`~mocks.core.BoardCore.form_block`).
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
    temp_raw, temp_sat = quantise(np.asarray(block.temp_c, dtype=np.float64), temp_lsb)
    g_raw, g_sat = quantise(np.asarray(block.gyro_dps, dtype=np.float64), g_lsb)
    a_raw, a_sat = quantise(np.asarray(block.accel_g, dtype=np.float64), a_lsb)
    sat = temp_sat | g_sat.any(axis=1) | a_sat.any(axis=1)
    status = np.zeros(total, dtype=np.int64)
    own: dict[int, npt.NDArray[np.void]] = {}  # boards that stamp their own rows (C core)
    for i, fw in enumerate(boards):
        a, b = int(st[i]), int(st[i + 1])
        fw.counters.samples += plans[i].n
        if a == b:
            continue
        # each board compensates its own block: the correction's LSB fraction is carried
        # from sample to sample (firmware_protocol.compensation, SPEC §8.6 v1.1)
        rows = fw.core.form_block(plans[i], temp_raw[a:b], g_raw[a:b], a_raw[a:b], sat[a:b],
                                  status[a:b])
        if rows is not None:
            own[i] = rows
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
    for i, rows in own.items():
        out[int(st[i]):int(st[i + 1])] = rows
    return out


def raw_samples(rows: npt.NDArray[np.void]) -> list[RawSample]:
    """``SAMPLE_DTYPE`` rows as :class:`RawSample` objects."""
    seq, t_us, temp, st = (rows["seq"].tolist(), rows["t_us"].tolist(), rows["temp"].tolist(),
                           rows["status"].tolist())
    gl, al = rows["gyro"].tolist(), rows["accel"].tolist()
    return [RawSample(seq[i], t_us[i], temp[i], (gl[i][0], gl[i][1], gl[i][2]),
                      (al[i][0], al[i][1], al[i][2]), st[i]) for i in range(len(seq))]
