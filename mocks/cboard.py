"""A simulated board whose protocol side is the C firmware core (``--firmware c``).

:class:`CCore` is a :class:`~mocks.core.BoardCore`; :func:`c_board` puts it in the
same shell as the Python core (:class:`mocks.board.Board`), so the fleet and its
links drive it through the same methods. Physics, the chamber, the link faults and
the board-level ``stall`` / ``slow`` faults stay in Python (they are the simulated
world around the board: the shell's); everything the firmware itself does comes
from the C library (``mocks.cfirmware``, the same core as the Cortex-M4 image):

- **framing**: the host's bytes go through the C receiver (:meth:`frame_decoder`),
  answers and LINK_NAKs are framed by the C frame writer;
- **UDS**: every request is answered by the C server (sessions, S3, security
  access and lockout, the v1.1 memory services, COMMIT's responsePending); on a
  CAN link, the C ISO-TP server carries them (:class:`CIsoTp`, the core's
  :meth:`~mocks.core.BoardCore.attach_can`), not can-isotp;
- **NVM**: the C A/B codec, commit and boot rule on the C port's flash, mirrored
  into the board's :class:`~mocks.flash.Flash` after every write (so the fleet's
  NVM persistence and every reader of ``fw.flash`` see the C board's bytes);
  ``brownout`` / ``flashfail`` are armed as C flash faults (a power loss or a
  failed program after a random byte of the next commits);
- **estimator and compensation**: the C board compensates its samples (§8.6) and
  runs the field updates (§8.7) from the raw readings the physics gives it.

The fleet frames all boards' samples in one numpy step; for a C board those rows
are the C board's own samples, and the sample framing is the same bytes the C
writer makes (tests/firmware/test_diff_uart.py, §10.1 V3).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from firmware_protocol.compensation import quantise
from firmware_protocol.errors import NvmError
from firmware_protocol.framing import FrameDecoder
from firmware_protocol.messages import SAMPLE_DTYPE, NakReason, link_nak_payload, uds_payload
from firmware_protocol.nvm import NvmRecord, check_slot, decode_record
from firmware_protocol.services import STREAM_RATE_MAX, STREAM_RATE_MIN, NvmStatus, Session

from .board import Board
from .cfirmware import READING_DTYPE, CBoard, CFrameDecoder, CFrameReceiver, CLibrary, load
from .core import BlockPlan, BoardSpec, FirmwareCounters
from .errors import ConfigError
from .faults import FaultConfig

__all__ = ["CCore", "CIsoTp", "c_board"]

#: Readings handed to the C reading queue per call (it holds 8192).
_CHUNK = 4096
_NAK = {"crc": NakReason.CRC, "cobs": NakReason.COBS, "short": NakReason.SHORT,
        "oversize": NakReason.OVERSIZE}


def _us(seconds: float) -> int:
    return max(0, round(seconds * 1e6))


class CCore:
    """The C core of one board (a :class:`~mocks.core.BoardCore`). Not thread-safe."""

    def __init__(self, spec: BoardSpec, counters: FirmwareCounters,
                 lib: CLibrary | None = None) -> None:
        """``spec`` resolved (:meth:`BoardSpec.resolved`); ``counters`` the shell's."""
        if spec.protocol != "1.1":
            raise ConfigError(f"the C firmware speaks protocol 1.1 only, not {spec.protocol!r}")
        self.identity = spec.identity
        self.source = spec.source
        self.flash = spec.board_flash
        self._rng = spec.board_rng
        self.counters = counters
        self._max_rate = max(STREAM_RATE_MIN, min(STREAM_RATE_MAX, spec.identity.max_rate))
        self._lib = lib if lib is not None else load()
        self._writer = CFrameReceiver(self._lib)
        slots = self.flash.slots
        rng = self._rng
        self.c = CBoard(spec.identity, spec.secret, lib=self._lib, slots=(slots[0], slots[1]),
                        write_count=self.flash.write_count,
                        random=lambda n: bytes(rng.bytes(n)), now_us=_us(spec.now),
                        sample_us=_us(spec.sim_t), max_backlog=spec.max_backlog, link="raw",
                        field_policy=spec.field_policy, field_sample_hz=spec.field_sample_hz)
        """The C board (for tests)."""
        self._poll_at = (0, 0)
        self.mirror()

    # -- faults ------------------------------------------------------------------

    def arm(self, faults: FaultConfig) -> None:
        """brownout / flashfail: the next commits of the C board stop at a random byte."""
        if int(faults.brownout) > 0:
            self.c.arm_fault("power", int(self._rng.integers(0, 648)), int(faults.brownout))
        elif int(faults.flashfail) > 0:
            self.c.arm_fault("fail", int(self._rng.integers(0, 648)), int(faults.flashfail))

    # -- the link's side ---------------------------------------------------------

    def frame_decoder(self) -> FrameDecoder:
        return CFrameDecoder(self._lib)

    def uds_frame(self, response: bytes) -> bytes:
        return self._writer.encode(uds_payload(response)) + b"\x00"

    def nak_frame(self, kind: str) -> bytes | None:
        return self._writer.encode(link_nak_payload(_NAK.get(kind, NakReason.PAYLOAD))) + b"\x00"

    def dispatch(self, req: bytes, now: float, sim_t: float) -> list[bytes]:
        out = self.c.request(req, _us(now), _us(sim_t))
        self.mirror()
        return out

    def attach_can(self, tick: Callable[[float], float]) -> CIsoTp:
        """A CAN link takes this board: its UDS goes through the C ISO-TP server."""
        self.c.use_can_uds()
        return CIsoTp(self, tick)

    def reset(self, now: float, sim_t: float) -> None:
        """Power-cycle the board at once: RAM is lost, NVM kept."""
        self.c.power_cycle(_us(now), _us(sim_t))
        self.mirror()

    def mirror(self) -> None:
        """Mirror what the C board did to its flash and its counters."""
        c = self.c
        st = c.status()
        if c.write_count != self.flash.write_count:
            self.flash.mirror(c.slots, c.write_count)
        counters = self.counters
        counters.boots = st.boots
        counters.brownouts = st.power_losses
        counters.field_writes = st.field_writes
        counters.commits = st.commits
        counters.flash_failures = st.flash_failures

    # -- state ---------------------------------------------------------------------

    @property
    def session(self) -> Session:
        return Session(self.c.status().session)

    @property
    def unlocked(self) -> bool:
        return self.c.status().unlocked

    @property
    def streaming(self) -> bool:
        return self.c.status().streaming

    @property
    def active_slot(self) -> int | None:
        return self.c.status().active_slot

    @property
    def active_record(self) -> NvmRecord | None:
        slot = self.active_slot
        if slot is None:
            return None
        try:
            return decode_record(self.c.read_slot(slot), self.identity.uid)
        except NvmError:  # pragma: no cover - the C boot rule only runs valid slots
            return None

    @property
    def staged(self) -> bytes | None:
        return b"" if self.c.status().staged else None

    @property
    def max_rate(self) -> int:
        return self._max_rate

    def nvm_status(self) -> NvmStatus:
        st = self.c.status()
        checks = [check_slot(s, self.identity.uid) for s in self.c.slots]
        return NvmStatus(active_slot=st.active_slot,
                         slot_valid=(checks[0].valid, checks[1].valid), staged=st.staged,
                         slot_seq=(checks[0].sequence or 0, checks[1].sequence or 0),
                         write_count=self.c.write_count)

    # -- the stream and the idle loop ------------------------------------------------

    def plan(self, sim_t: float, now: float | None, stalled: Callable[[], bool],
             max_backlog: int) -> BlockPlan | None:
        now_us = _us(now if now is not None else 0.0)
        sample_us = _us(sim_t)
        c = self.c
        if not c.status().streaming:
            self._idle(now_us, sample_us)
            return None
        if stalled():
            return None  # the C board's backlog fills; it drops the oldest (OVERRUN)
        n, _, rate = c.due(sample_us)
        if n <= 0:
            return None
        keep = min(n, max_backlog)
        k0 = c.run_k + (n - keep)
        self._poll_at = (now_us, sample_us)
        return BlockPlan(t0=c.sample_time(k0) / 1e6, dt=1.0 / rate, n=keep, seq=0,
                         overrun=False, boot_sim_t=0.0)

    def form_block(self, plan: BlockPlan, temp: npt.NDArray[np.int64],
                   gyro: npt.NDArray[np.int64], accel: npt.NDArray[np.int64],
                   saturated: npt.NDArray[np.bool_],
                   status: npt.NDArray[np.int64]) -> npt.NDArray[np.void]:
        """Feed the planned block's raw readings to the C board; its samples are the rows."""
        c = self.c
        r = np.zeros(plan.n, dtype=READING_DTYPE)
        r["temp"], r["gyro"], r["accel"] = temp, gyro, accel
        r["flags"] = saturated.astype(np.uint8)
        c.push_readings(r)
        c.poll(*self._poll_at)
        _, samples = c.take_raw()
        rows = np.frombuffer(b"".join(samples), dtype=SAMPLE_DTYPE)
        if rows.shape[0] != plan.n:
            raise ConfigError(f"the C board made {rows.shape[0]} samples of {plan.n} planned")
        return rows

    def _idle(self, now_us: int, sample_us: int) -> None:
        """The board's own readings while it does not stream (field updates, SPEC §8.7)."""
        c = self.c
        sc = self.identity.scales
        c.field_run(now_us, sample_us, 0)  # a host's visit restarts the windows
        while True:
            n, first_us, rate = c.field_due(now_us, sample_us)
            if n == 0 or not math.isfinite(rate) or rate <= 0:
                break
            n = min(n, _CHUNK)
            block = self.source.samples(first_us / 1e6, 1.0 / rate, n)
            t_raw, t_sat = quantise(block.temp_c, sc.temp_lsb)
            g_raw, g_sat = quantise(block.gyro_dps, sc.gyro_lsb)
            a_raw, a_sat = quantise(block.accel_g, sc.accel_lsb)
            r = np.zeros(n, dtype=READING_DTYPE)
            r["temp"], r["gyro"], r["accel"] = t_raw, g_raw, a_raw
            r["flags"] = (t_sat | g_sat.any(axis=1) | a_sat.any(axis=1)).astype(np.uint8)
            c.push_readings(r)
            if c.field_run(now_us, sample_us, n) < n:
                break
        self.mirror()


class CIsoTp:
    """The C board's own ISO-TP server on a CAN link (SPEC §4 in C, a
    :class:`~mocks.core.CanUds`).

    The station's frames go to ``firmware/src/isotp.c`` and the frames it sends (flow
    control, single, first and consecutive frames) are handed to the link as they
    come, instead of going through can-isotp and ``handle_request``. The samples stay
    the fleet's numpy frames of the C board's own samples (the same bytes as the C
    splitter: test_diff_can.py). The board-level ``slow`` and ``stall`` faults, which
    act in ``handle_request``, do not apply on this path.
    """

    def __init__(self, core: CCore, tick: Callable[[float], float]) -> None:
        """``tick(now)`` advances the shell's clocks and returns its simulated time."""
        self._core = core
        self._tick = tick

    def frame(self, arb_id: int, data: bytes, now: float) -> None:
        sim_t = self._tick(now)
        core = self._core
        core.counters.requests += 1 if data[:1] and data[0] >> 4 in (0, 1) else 0
        core.c.can_rx(arb_id, data, _us(now), _us(sim_t))
        core.mirror()

    def service(self, now: float) -> list[tuple[int, bytes]]:
        c = self._core.c
        c.can_poll(_us(now))
        return c.take_can()

    def busy(self) -> bool:
        return self._core.c.can_busy()


def c_board(spec: BoardSpec, lib: CLibrary | None = None) -> Board[CCore]:
    """A board with the C core inside (``lib``: the host library; None loads it)."""
    return Board(spec, lambda s, counters: CCore(s, counters, lib))
