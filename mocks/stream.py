"""The Python core's sample stream: the run's schedule, its backlog, and compensation.

Sample k of a stream run is taken at ``t0 + k / rate`` of simulated time. The stream
routine (SPEC §5.3) starts and stops runs; :meth:`StreamState.plan` says what is due,
dropping the oldest samples beyond the backlog (seq still counts them; the next one
carries OVERRUN), and :meth:`StreamState.compensate` applies SPEC §8.6 to one block,
carrying each sensor's rounding residue from sample to sample.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from firmware_protocol.compensation import compensate, corrections
from firmware_protocol.messages import INVALID_RAW, Scales, Status
from firmware_protocol.services import STREAM_RATE_DEFAULT

from .core import BlockPlan, FirmwareCounters
from .nvm_state import Compensation

__all__ = ["StreamState"]

_U16 = 1 << 16


def _zeros() -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    return np.zeros(3, dtype=np.int64), np.zeros(3, dtype=np.int64)


class StreamState:
    """One board's stream: the configured rate, the current run, seq and OVERRUN."""

    def __init__(self, max_rate: int, counters: FirmwareCounters) -> None:
        self.max_rate = max_rate
        self.rate = min(STREAM_RATE_DEFAULT, max_rate)  # DID STREAM_RATE; survives a reset
        self._counters = counters
        self.boot(0.0)

    def boot(self, sim_t: float) -> None:
        """``seq`` and ``t_us`` restart at 0 on every boot; no stream runs."""
        self.streaming = False
        self.streamed = False  # a stream started since boot: field updates stay off
        self._residual = _zeros()
        self.run_rate = self.rate
        self._run_t0 = sim_t
        self._run_k = 0
        self.sent = 0
        self._seq = 0
        self._overrun = False
        self.boot_sim_t = sim_t

    def start(self, rate: int, sim_t: float) -> None:
        """A new run at ``rate`` from ``sim_t``; ``seq`` keeps counting."""
        self.streaming = True
        self.streamed = True
        self._residual = _zeros()
        self.run_rate = rate
        self._run_t0 = sim_t
        self._run_k = 0
        self.sent = 0

    def plan(self, sim_t: float, stalled: Callable[[], bool],
             max_backlog: int) -> BlockPlan | None:
        """What the run owes up to ``sim_t`` (the state moves on as if it were sent)."""
        rate = self.run_rate
        due = math.floor((sim_t - self._run_t0) * rate + 1e-9) + 1
        n = due - self._run_k
        if n <= 0:
            return None
        keep = 0 if stalled() else min(n, max_backlog)
        if keep < n:
            skip = n - keep
            self._run_k += skip
            self._seq = (self._seq + skip) % _U16
            self._counters.samples_dropped += skip
            if keep:
                self._counters.backlog_dropped += skip
            self._overrun = True
        if keep == 0:
            return None
        plan = BlockPlan(t0=self._run_t0 + self._run_k / rate, dt=1.0 / rate, n=keep,
                         seq=self._seq, overrun=self._overrun, boot_sim_t=self.boot_sim_t)
        self._run_k += keep
        self.sent += keep
        self._seq = (self._seq + keep) % _U16
        self._overrun = False
        return plan

    def compensate(
        self, comp: Compensation, scales: Scales, temp_raw: npt.NDArray[np.int64],
        g_raw: npt.NDArray[np.int64], a_raw: npt.NDArray[np.int64],
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
        """SPEC §8.6 on one block of this board, in place on ``g_raw``/``a_raw``: the
        status bits it sets and which samples saturated (gyro, accel)."""
        sc = scales.as_computed()  # IDENTITY's f32 LSBs (SPEC §8.6)
        rec = comp.record
        n = temp_raw.shape[0]
        status = np.zeros(n, dtype=np.int64)
        temp_ok = temp_raw != INVALID_RAW
        t_meas = temp_raw.astype(np.float64) * sc.temp_lsb
        t_use = np.clip(t_meas, rec.t_min, rec.t_max)
        g_off, g_ok = corrections(comp.gyro, rec.t_ref, t_use)
        a_off, a_ok = corrections(comp.accel, rec.t_ref, t_use)
        g_ok &= temp_ok
        a_ok &= temp_ok
        rg, ra = self._residual
        g_out, g_sat, rg = compensate(g_raw, g_off / sc.gyro_lsb, g_ok, rg)
        a_out, a_sat, ra = compensate(a_raw, a_off / sc.accel_lsb, a_ok, ra)
        self._residual = (rg, ra)
        g_raw[:] = g_out
        a_raw[:] = a_out
        status[g_ok & a_ok] |= int(Status.COMPENSATED)
        # OUT_OF_RANGE: a clamped temperature was used, so only where a sensor was corrected
        status[temp_ok & (t_use != t_meas) & (g_ok | a_ok)] |= int(Status.OUT_OF_RANGE)
        return status, g_sat, a_sat
