"""The simulated board's field updates (SPEC §8.7): its own still windows, the §8.3 gate, and
the NVM write-back policy, run while no host is attached.

The rules are :mod:`firmware_protocol.field`'s; this class only drives them with
the board's sensor samples. A board in the field samples whether or not it
streams, so while it is idle the updater draws the samples the board would have
taken (the same source, the same quantisation) for the board time that passed.
While a host is attached it takes none: the windows restart when the host
leaves, so no window ever spans a host's visit. Streaming implies attached
(until the next reset), which is why the stream's own samples are never needed
here and the board's sample path is left alone.

The updater holds the live RAM state; :class:`~mocks.firmware.PythonCore`
holds the flash and the active record, and hands the updater a ``writer`` that
programs a record the way a field write must (the slot the board does not run,
CRC last) and makes it the active record.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from firmware_protocol.compensation import quantise
from firmware_protocol.errors import EstimatorError
from firmware_protocol.estimator import EstimatorConfig, SensorEstimator, empty_state
from firmware_protocol.field import (
    FLAG_FIELD,
    FieldFlags,
    FieldPolicy,
    FieldState,
    saturating_u32,
    widen_range,
    window_point,
    write_due,
)
from firmware_protocol.messages import INVALID_RAW, Scales
from firmware_protocol.nvm import NvmRecord, encode_record

from .physics import SampleSource

__all__ = ["FieldUpdater"]

#: Samples drawn per call of the source at most (bounds memory over a long idle stretch).
_CHUNK = 4096


class FieldUpdater:
    """One board's field-update loop. Not thread-safe: the board's thread drives it."""

    def __init__(
        self,
        writer: Callable[[bytes], int | None],
        policy: FieldPolicy | None = None,
        *,
        enabled: bool = True,
        sample_hz: float | None = None,
    ) -> None:
        """``writer(record) -> slot`` programs a field record (None: it did not take);
        ``enabled`` False (a v1.0 board) never updates; ``sample_hz`` overrides the board's
        sample rate (tests)."""
        self._writer = writer
        self.policy = policy if policy is not None else FieldPolicy()
        self.allowed = enabled
        self.sample_hz = sample_hz
        self._record: NvmRecord | None = None
        self._slot: int | None = None
        self._gyro: SensorEstimator | None = None
        self._accel_state: tuple[float, ...] = tuple(float(v) for v in empty_state())
        self._scales = Scales()
        self._rate = 100.0
        self._boot_t = 0.0
        self._next_t = 0.0
        self._k = 0  # samples drawn since _next_t was anchored
        self._win: int | None = None
        self._buf: list[tuple[np.ndarray, ...]] = []
        self.windows = 0
        self.points = 0
        self.unsaved = 0
        self.writes = 0
        self._last_write_t = 0.0
        self._suspended = False

    # -- lifecycle -------------------------------------------------------------

    def boot(self, record: NvmRecord | None, slot: int | None, sim_t: float, scales: Scales,
             rate_hz: float) -> None:
        """Power-on or reset: the RAM state is the active record's, counters start at 0."""
        self._scales = scales
        self._rate = float(rate_hz)
        self._boot_t = self._next_t = self._last_write_t = float(sim_t)
        self._k = 0
        self._win = None
        self._buf = []
        self.windows = self.points = self.unsaved = self.writes = 0
        self._adopt(record, slot)

    def _adopt(self, record: NvmRecord | None, slot: int | None) -> None:
        self._record, self._slot = record, slot
        self._gyro = None
        if record is None:
            self._accel_state = tuple(float(v) for v in empty_state())
            return
        self._accel_state = tuple(record.accel_state)
        try:
            self._gyro = SensorEstimator.from_state(np.asarray(record.gyro_state), _config(record))
        except EstimatorError:  # parameters the estimator refuses: the board cannot update
            self._gyro = None

    @property
    def enabled(self) -> bool:
        """Field updates run on this board (SPEC §8.7 rule 1)."""
        return (self.allowed and self._record is not None and self._gyro is not None
                and bool(self._record.flags & FLAG_FIELD))

    # -- the board's idle loop ----------------------------------------------------

    def run(self, source: SampleSource, sim_t: float, suspended: bool) -> None:
        """Take the samples of the board time up to ``sim_t`` (the hook of the idle board)."""
        self._suspended = suspended
        if not self.enabled or sim_t <= self._next_t:
            return
        if suspended:
            # the host's visit is skipped: no sample of it, no window across it
            self._next_t, self._k, self._win, self._buf = float(sim_t), 0, None, []
            return
        rate = float(self.sample_hz or self._rate)
        while True:
            due = math.floor((sim_t - self._next_t) * rate + 1e-9) + 1 - self._k
            if due <= 0:
                return
            n = min(due, _CHUNK)
            t0 = self._next_t + self._k / rate
            block = source.samples(t0, 1.0 / rate, n)
            self._k += n
            self._take(block.t_s, block.temp_c, block.gyro_dps, block.accel_g, rate)

    def _take(self, t_s: np.ndarray, temp_c: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
              rate: float) -> None:
        """Quantise as the board does, then tile board time into windows."""
        sc = self._scales
        t_raw, t_sat = quantise(temp_c, sc.temp_lsb)
        g_raw, g_sat = quantise(gyro, sc.gyro_lsb)
        a_raw, a_sat = quantise(accel, sc.accel_lsb)
        valid = (t_raw != INVALID_RAW) & np.all(g_raw != INVALID_RAW, axis=1) & np.all(
            a_raw != INVALID_RAW, axis=1)
        sat = t_sat | g_sat.any(axis=1) | a_sat.any(axis=1)
        cols = (t_s, t_raw, g_raw, a_raw, sat, valid)
        idx = np.floor((t_s - self._boot_t) / self.policy.window_s + 1e-9).astype(np.int64)
        cuts = np.flatnonzero(np.diff(idx)) + 1
        for a, b in zip(np.concatenate(([0], cuts)), np.concatenate((cuts, [idx.size])), strict=True):
            w = int(idx[a])
            if self._win is not None and w != self._win:
                self._close(rate)
            self._win = w
            self._buf.append(tuple(c[a:b] for c in cols))

    def _close(self, rate: float) -> None:
        parts, self._buf = self._buf, []
        if not parts or self._gyro is None:
            return
        t, temp, g, acc, sat, valid = (np.concatenate([p[i] for p in parts]) for i in range(6))
        # the sensor quantises with its own LSBs, the board computes with IDENTITY's (§8.6)
        point = window_point(temp, g, acc, sat, valid, self._scales.as_computed(), rate,
                             self.policy)
        if isinstance(point, str):
            return
        self.windows += 1
        temp_c, offset = point
        if self._gyro.add(temp_c, offset):
            self.points += 1
            self.unsaved += 1
        since = float(t[-1]) - self._last_write_t
        if write_due(self.unsaved, since, self.policy):
            self._write(float(t[-1]))

    def _write(self, sim_t: float) -> None:
        rec, gyro = self._record, self._gyro
        assert rec is not None and gyro is not None
        state = tuple(float(v) for v in gyro.state)
        t_min, t_max = widen_range(rec.t_min, rec.t_max, state[34])  # to t_last, outward
        new = dataclasses.replace(
            rec, sequence=(rec.sequence + 1) % (1 << 32), gyro_state=state,
            t_min=t_min, t_max=t_max)
        slot = self._writer(encode_record(new))
        if slot is None:  # the write did not take: the points wait for the next one
            return
        self.writes += 1
        self.unsaved = 0
        self._last_write_t = sim_t
        self._record, self._slot = new, slot

    # -- FIELD_STATE ---------------------------------------------------------------

    def state(self, suspended: bool) -> FieldState:
        """The FIELD_STATE record; ``suspended`` as the board sees it now."""
        flags = FieldFlags(0)
        if self.enabled:
            flags |= FieldFlags.ENABLED
        if suspended:
            flags |= FieldFlags.SUSPENDED
        if self.unsaved:
            flags |= FieldFlags.DIRTY
        gyro = (tuple(float(v) for v in self._gyro.state) if self._gyro is not None
                else tuple(self._record.gyro_state) if self._record is not None
                else tuple(float(v) for v in empty_state()))
        return FieldState(
            flags=flags,
            source_slot=self._slot,
            base_sequence=self._record.sequence if self._record is not None else 0,
            windows=self.windows,
            points=self.points,
            unsaved=self.unsaved,
            writes=self.writes,
            last_write_s=saturating_u32(self._last_write_t - self._boot_t) if self.writes else 0,
            gyro_state=gyro,
            accel_state=self._accel_state,
        )


def _config(rec: NvmRecord) -> EstimatorConfig:
    return EstimatorConfig(breakpoint=rec.breakpoint, t_ref=rec.t_ref, min_dt=rec.min_dt,
                           n_cap=rec.n_cap, decay=rec.decay, min_spread=rec.min_spread,
                           centred=rec.centred)
