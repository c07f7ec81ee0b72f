"""One board's share of the pump: its samples turned into windows, bins and points.

Why an object of its own between the runner and the pump: the runner thread
decides *when* a board collects (start the stream, wait, reconnect, stop), the
pump thread decides *what* its samples become (windows on the board clock,
stillness, merged bins, ΔT gate, the estimator bank for all boards at once).
The two meet only here, behind one lock, so neither reaches into the other's
state and front ends read a consistent copy.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import Enum

import numpy as np

from firmware_protocol.calibration import Compensation
from firmware_protocol.messages import Scales
from station.config import Config
from station.model import Point
from station.run.binning import Candidate, GateBinner
from station.run.windows import Window, WindowBuilder, WindowStats
from station.transport.base import BoardLink

__all__ = ["CollectView", "Collector", "Mode"]

#: Windows missing in a row beyond which the stretch is a gap in the data, not stall time.
STALL_GAP_WINDOWS = 2


class Mode(Enum):
    """What the board's stream is for right now."""

    IDLE = "idle"
    COLLECT = "collect"
    """Windows become calibration points."""
    VERIFY = "verify"
    """Windows are kept to check the board's own compensated output after the write."""


@dataclass(frozen=True)
class CollectView:
    """What the operator sees of a board's collection."""

    temperature: float | None = None
    n_low: int = 0
    n_high: int = 0
    span_low: float = 0.0
    span_high: float = 0.0
    coverage: float = 0.0
    rejected: int = 0


class Collector:
    """The stream state of one board. The runner controls it, the pump feeds it."""

    def __init__(self, index: int, config: Config, clock: Callable[[], float] = time.monotonic) -> None:
        self.index = index
        self.config = config
        self._clock = clock
        est = config.estimator
        self.binner = GateBinner(est.min_dt_c, est.breakpoint_c, config.window.merge_until_gate)
        self._lock = threading.Lock()
        self._link: BoardLink | None = None
        self._windows: WindowBuilder | None = None
        self._compensation: Compensation | None = None
        self._mode = Mode.IDLE
        self._points: list[Point] = []
        self.attempt = 1
        """The collection attempt its points are journaled under (the engine sets it: one
        more for a retry from zero, the journal's for a resume)."""
        self._verify: deque[Window] = deque(maxlen=64)
        self._view = CollectView()
        self.done = threading.Event()
        """Set by the pump when collection is complete; `reason` says why."""
        self.reason = ""
        self._last_sample = self._clock()
        self._stall_anchor: tuple[float, int] | None = None
        self._last_window_us: int | None = None
        self._board_t0: int | None = None
        self.until: Callable[[], str] | None = None
        """Set when a chamber plan drives the run (station/chamber/drive.py): it decides
        when collection ends (its reason, '' = go on) instead of the coverage, stall and
        sweep rules; max_collect_s still applies."""
        self.fault = ""
        """Set by a chamber drive that found the chamber faulty (alarm, stall): the board
        ends ERROR with this reason after collection instead of being judged."""
        self.hold: Callable[[], str] | None = None
        """Set by a chamber drive: while it gives a reason (its start condition is not met)
        still windows are held back, counted in stats.held, never offered as points; so is
        the window the last sample drained while it held fell in."""
        self._held_to_us = -1

    # -- runner side ------------------------------------------------------------------
    def attach(self, link: BoardLink) -> None:
        """The link whose samples this board's pump share drains (a reconnect may change it)."""
        with self._lock:
            self._link = link

    def configure(self, scales: Scales, windows: WindowBuilder | None = None,
                  can_rate_hz: float | None = None) -> None:
        """A board identified: windows in its units (kept across reconnects of the same board).

        `can_rate_hz`: a CAN board's stream rate (its 8-bit seq is unwrapped with t_us at
        that rate, SPEC §4). `windows` replaces the builder (a benchmark's variant of it)."""
        with self._lock:
            if windows is not None:
                self._windows = windows
            elif (self._windows is None or self._windows.scales != scales
                  or self._windows.can_rate_hz != can_rate_hz):
                self._windows = WindowBuilder(self.config, scales, can_rate_hz=can_rate_hz)

    def set_compensation(self, compensation: Compensation | None) -> None:
        """The calibration the board streams with: its offsets are added back to each window."""
        with self._lock:
            self._compensation = compensation

    def restart_stream(self) -> None:
        """A new stream is about to start: forget the time base, old samples and partial windows."""
        with self._lock:
            link, windows = self._link, self._windows
            self._last_sample = self._clock()
            self._held_to_us = -1  # a new time base (a rebooted board starts at 0)
        if link is not None:
            link.discard_samples()
            link.reset_stream()
        if windows is not None:
            windows.restart()

    def set_mode(self, mode: Mode) -> None:
        with self._lock:
            self._mode = mode
            if mode == Mode.VERIFY:
                self._verify.clear()

    @property
    def mode(self) -> Mode:
        return self._mode

    def silence_s(self) -> float:
        """Real seconds since the last sample arrived (or since the stream was started)."""
        with self._lock:
            return self._clock() - self._last_sample

    def points(self) -> list[Point]:
        with self._lock:
            return list(self._points)

    def set_points(self, points: list[Point]) -> None:
        """Points already in the bank (resume, or a retry that keeps them)."""
        with self._lock:
            self._points = list(points)
        self.update_coverage()

    def still_verify_windows(self) -> list[Window]:
        with self._lock:
            return [w for w in self._verify if w.still]

    def view(self) -> CollectView:
        with self._lock:
            return self._view

    @property
    def window_stats(self) -> WindowStats | None:
        w = self._windows
        return w.stats if w is not None else None

    # -- pump side -----------------------------------------------------------------
    def feed(self, now: float) -> list[Window]:
        """Drain the link; return the still windows closed while collecting (candidates)."""
        with self._lock:
            link, windows, mode = self._link, self._windows, self._mode
        if link is None:
            return []
        block = link.drain()
        if block.size:
            with self._lock:
                self._last_sample = now
        if windows is None or mode == Mode.IDLE or not block.size:
            return []
        out: list[Window] = []
        held = self.hold is not None and mode == Mode.COLLECT and bool(self.hold())
        for w in windows.feed(block):
            if mode == Mode.VERIFY:
                with self._lock:
                    self._verify.append(w)
                continue
            if not held:
                self._track_stall(w)
            with self._lock:
                self._view = replace(self._view, temperature=w.temperature,
                                     rejected=windows.stats.rejected)
            d = windows.duration_us  # a window that began while held is held
            if w.still and (held or w.t_end_us // d <= self._held_to_us // d):
                windows.stats.held += 1
            elif w.still:
                out.append(w)
        if held and windows.last_t_us is not None:
            self._held_to_us = windows.last_t_us
        if mode == Mode.COLLECT and windows.last_temp is not None:
            with self._lock:
                self._view = replace(self._view, temperature=windows.last_temp)
        return out

    def offer(self, w: Window, gravity: np.ndarray, t_last: float | None) -> Candidate | None:
        """A still window into the open bin; the candidate point when the ΔT gate would take it."""
        gyro = np.asarray(w.gyro_mean)
        accel = np.asarray(w.accel_mean) - gravity
        comp = self._compensation
        if w.compensated and comp is not None:
            # the board subtracted its active calibration (SPEC §8.6): measure through it
            gyro = gyro + comp.offset("gyro", w.temperature)
            accel = accel + comp.offset("accel", w.temperature)
        return self.binner.add(w.t_end_us, w.n, w.temperature, gyro, accel, t_last)

    def last_temperature(self) -> float | None:
        with self._lock:
            return self._points[-1].temperature if self._points else None

    def accept(self, point: Point) -> None:
        with self._lock:
            self._points.append(point)
        self.update_coverage()

    def next_index(self) -> int:
        with self._lock:
            return len(self._points)

    def update_coverage(self) -> None:
        bp = self.config.estimator.breakpoint_c
        c = self.config.completion
        with self._lock:
            temps = [p.temperature for p in self._points]
        lo = [t for t in temps if t < bp]
        hi = [t for t in temps if t >= bp]
        span_lo = (max(lo) - min(lo)) if len(lo) > 1 else 0.0
        span_hi = (max(hi) - min(hi)) if len(hi) > 1 else 0.0
        frac = [
            min(1.0, len(lo) / max(1, c.min_points_per_piece)),
            min(1.0, span_lo / c.min_span_low_c) if c.min_span_low_c > 0 else 1.0,
            min(1.0, len(hi) / max(1, c.min_points_per_piece)),
            min(1.0, span_hi / c.min_span_high_c) if c.min_span_high_c > 0 else 1.0,
        ]
        with self._lock:
            self._view = replace(self._view, n_low=len(lo), n_high=len(hi), span_low=span_lo,
                                 span_high=span_hi, coverage=float(np.mean(frac)))

    def _track_stall(self, w: Window) -> None:
        """The stall clock runs on board time with data only: a stretch without windows (a
        link lost, a reader starved) is the station's gap, not a temperature that stood still,
        so it moves the anchor forward instead of counting towards the stall timeout."""
        if self._board_t0 is None:
            self._board_t0 = w.t_end_us
        anchor = self._stall_anchor
        last = self._last_window_us
        self._last_window_us = w.t_end_us
        if anchor is not None and last is not None:
            gap = w.t_end_us - last - int(STALL_GAP_WINDOWS * self.config.window.duration_s * 1e6)
            if gap > 0:
                anchor = self._stall_anchor = (anchor[0], anchor[1] + gap)
        if anchor is None or abs(w.temperature - anchor[0]) >= self.config.completion.stall_dt_c:
            self._stall_anchor = (w.temperature, w.t_end_us)

    def check_complete(self, sweep_end_s: float | None) -> None:
        """Judged on the board's clock, so a silent board is never mistaken for a finished one."""
        if self._mode != Mode.COLLECT or self.done.is_set():
            return
        c = self.config.completion
        reason = ""
        windows = self._windows
        if self.until is not None:
            reason = self.until() or self._time_limit(c.max_collect_s)
        elif self.view().coverage >= 1.0:
            reason = "coverage reached"
        elif self._stall_anchor is not None and windows is not None and windows.last_t_us is not None:
            t = windows.last_t_us
            # judged at the last closed window: samples after a gap that have not closed one
            # yet must not make the gap look like a stall
            t_stall = self._last_window_us if self._last_window_us is not None else t
            if (t_stall - self._stall_anchor[1]) / 1e6 >= c.stall_timeout_s:
                reason = (f"stall timeout: temperature did not move {c.stall_dt_c:g} °C in"
                          f" {c.stall_timeout_s:g} s")
            elif c.max_collect_s > 0 and self._board_t0 is not None and (t - self._board_t0) / 1e6 >= c.max_collect_s:
                reason = "collection time limit"
            elif sweep_end_s is not None and t / 1e6 >= sweep_end_s:
                reason = "end of the chamber sweep"
        if reason:
            self.reason = reason
            self.done.set()

    def latest(self) -> tuple[float, float] | None:
        """(board time s, temperature) of the latest window, for a chamber plan's soak test."""
        windows = self._windows
        if windows is None or windows.last_t_us is None or windows.last_temp is None:
            return None
        return windows.last_t_us / 1e6, float(windows.last_temp)

    def _time_limit(self, max_collect_s: float) -> str:
        windows = self._windows
        if (max_collect_s > 0 and self._board_t0 is not None and windows is not None
                and windows.last_t_us is not None
                and (windows.last_t_us - self._board_t0) / 1e6 >= max_collect_s):
            return "collection time limit"
        return ""
