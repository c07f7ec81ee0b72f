"""The pump: one thread that turns every board's samples into points, all boards at once.

Why one thread for all boards and not one per board: the estimator bank is
vectorised over boards (firmware_protocol.estimator.EstimatorBank), so a pump
that offers the candidates of every board in one call does one numpy update per
round instead of one per point, and the journal gets the round's new points in
one transaction. Each accepted point is journaled before anything else uses it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from firmware_protocol.estimator import EstimatorBank, EstimatorConfig, SensorFit
from station.config import Config
from station.model import MODEL_NAMES, SENSORS, Point
from station.run.binning import Candidate
from station.run.collect import Collector, Mode
from station.run.windows import Window

__all__ = ["Pump", "estimator_config"]

log = logging.getLogger(__name__)

#: real seconds between two rounds of the pump
PUMP_INTERVAL_S = 0.05


def estimator_config(config: Config) -> EstimatorConfig:
    """The estimator the station accumulates for: layout 1, centred on the breakpoint (SPEC §7.2)."""
    e = config.estimator
    return EstimatorConfig(breakpoint=e.breakpoint_c, t_ref=e.breakpoint_c, min_dt=e.min_dt_c,
                           n_cap=e.n_cap, decay=e.decay, min_spread=e.min_spread_c)


class Pump:
    """Owns the estimator bank; feeds it from the collectors (a list the engine may update)."""

    def __init__(
        self,
        config: Config,
        collectors: Sequence[Collector],
        journal: Callable[[list[Point]], None],
        sweep_end_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
        interval_s: float = PUMP_INTERVAL_S,
    ) -> None:
        self.config = config
        self.collectors = collectors
        self.journal = journal
        self.sweep_end_s = sweep_end_s
        self._clock = clock
        self.interval_s = interval_s
        self.est_config = estimator_config(config)
        n = len(collectors)
        self.banks = {s: EstimatorBank(n, self.est_config) for s in SENSORS}
        self.bank_lock = threading.Lock()
        self.gravity = np.asarray(config.fixture.gravity_g, dtype=np.float64)
        self.model = MODEL_NAMES[config.estimator.model]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- life cycle ------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="pump", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.pump_once()
            except Exception:  # noqa: BLE001 - the pump must survive any one bad board
                log.exception("pump")

    # -- one round -------------------------------------------------------------------
    def pump_once(self) -> None:
        now = self._clock()
        cand: list[tuple[Collector, Window]] = []
        for c in list(self.collectors):
            cand += [(c, w) for w in c.feed(now)]
        if cand:
            self._accept(cand)
        for c in list(self.collectors):
            c.check_complete(self.sweep_end_s)

    def _accept(self, cand: list[tuple[Collector, Window]]) -> None:
        offered: list[tuple[Collector, Candidate]] = []
        # a board can close several windows in one round: its later candidates must be gated
        # against its earlier ones, which reach its points only after the bank update below
        offered_t: dict[int, float] = {}
        for c, w in cand:
            t_last = offered_t.get(c.index, c.last_temperature())
            k = c.offer(w, self.gravity, t_last)
            if k is not None:
                offered.append((c, k))
                offered_t[c.index] = k.temperature
        if not offered:
            return
        boards = np.array([c.index for c, _ in offered], dtype=np.intp)
        temps = np.array([k.temperature for _, k in offered])
        gyro_k = np.array([k.gyro for _, k in offered])
        accel_k = np.array([k.accel for _, k in offered])
        with self.bank_lock:
            ok_g = self.banks["gyro"].update(boards, temps, gyro_k)
            ok_a = self.banks["accel"].update(boards, temps, accel_k)
        new: list[Point] = []
        for i, (c, k) in enumerate(offered):
            if not (ok_g[i] or ok_a[i]):
                continue
            p = Point(
                board=c.index, index=c.next_index(), t_us=k.t_end_us, temperature=k.temperature,
                gyro=k.gyro, accel=k.accel,
                gyro_accepted=bool(ok_g[i]), accel_accepted=bool(ok_a[i]), attempt=c.attempt,
            )
            c.accept(p)
            new.append(p)
        if new:
            self.journal(new)

    # -- the bank ----------------------------------------------------------------------
    def restore(self, index: int, points: Sequence[Point]) -> None:
        """Points journaled earlier (a resume, a retry that keeps them) go back into the bank."""
        with self.bank_lock:
            for s in SENSORS:
                self.banks[s].reset(index)
            for p in points:
                self.banks["gyro"].add(index, p.temperature, p.gyro)
                self.banks["accel"].add(index, p.temperature, p.accel)
        self.collectors[index].set_points(list(points))

    def reset(self, index: int) -> None:
        with self.bank_lock:
            for s in SENSORS:
                self.banks[s].reset(index)

    def fit(self, index: int) -> dict[str, tuple[SensorFit, np.ndarray]]:
        """Each sensor's fit and a copy of the state it was solved from, read together."""
        with self.bank_lock:
            return {s: (self.banks[s].fit(index, self.model), self.banks[s].get_state(index).copy())
                    for s in SENSORS}

    def fits(self, index: int) -> dict[str, SensorFit]:
        with self.bank_lock:
            return {s: self.banks[s].fit(index, self.model) for s in SENSORS}

    def collecting(self, index: int) -> bool:
        return self.collectors[index].mode == Mode.COLLECT
