"""Still windows → calibration points, so that the ΔT gate thins points, not data.

The seed's gate ([0041], SPEC §8.2) lets a point into the state only once the
temperature has moved `min_dt` from the last accepted point. Offered one
still window at a time, the gate throws away every window in between: on the
reference sweep (2 °C/min, 4 s windows, 1 °C gate) that is ~90 % of the data,
and the slopes come out ~3.7× noisier than an OLS line on all samples
(bench/BENCHMARKS.md, part 3). Averaging the still windows since the last
accepted point into the next candidate keeps the gate and the state exactly
as the seed defines them (one point per ΔT, N counts points), while each point
now carries the mean of every still sample in its bin.

A candidate is the sample-weighted mean of the pending windows; it is offered
when its mean temperature is `min_dt` from the last accepted point, which in a
steady ramp gives bins one `min_dt` wide and points one `min_dt` apart. A bin
never spans the breakpoint: a window on the other side drops the pending
windows (they sit within `min_dt` of the last point, so the unmerged gate would
have dropped them too) and starts a new bin there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Candidate:
    """A point to offer to the estimator: the merged means of one bin of still windows."""

    t_end_us: int
    temperature: float
    gyro: tuple[float, float, float]
    accel: tuple[float, float, float]
    windows: int
    samples: int


@dataclass
class BinStats:
    windows: int = 0
    """Still windows offered."""
    candidates: int = 0
    """Bins closed into a candidate point."""
    dropped: int = 0
    """Still windows dropped when a bin met the breakpoint before the gate."""


class GateBinner:
    """One per board: merges still windows until the ΔT gate would take their mean.

    With ``merge=False`` every window is its own candidate (the gate then drops
    the ones too close to the last point, as the board's own field update does).
    """

    def __init__(self, min_dt: float, breakpoint: float, merge: bool = True) -> None:
        self.min_dt = min_dt
        self.breakpoint = breakpoint
        self.merge = merge and min_dt > 0
        self.stats = BinStats()
        self._sum = np.zeros(7)  # Σ n·(T, gyro xyz, accel xyz)
        self._n = 0
        self._windows = 0
        self._high: bool | None = None

    @property
    def pending(self) -> int:
        """Still windows waiting in the open bin."""
        return self._windows

    def clear(self) -> None:
        """Forget the open bin (a new collection, or the points were reset)."""
        self._sum[:] = 0.0
        self._n = 0
        self._windows = 0
        self._high = None

    def add(
        self,
        t_end_us: int,
        n: int,
        temperature: float,
        gyro: tuple[float, float, float] | np.ndarray,
        accel: tuple[float, float, float] | np.ndarray,
        t_last: float | None,
    ) -> Candidate | None:
        """Offer one still window; ``t_last`` is the last accepted point's temperature.

        Returns the candidate to offer to the estimator, or None while the bin is open.
        """
        self.stats.windows += 1
        row = np.concatenate(([temperature], np.asarray(gyro, float), np.asarray(accel, float)))
        if not self.merge:
            self.stats.candidates += 1
            return _candidate(t_end_us, row, 1, n)
        high = temperature >= self.breakpoint
        if self._high is not None and high != self._high:
            self.stats.dropped += self._windows
            self.clear()
        self._high = high
        self._sum += n * row
        self._n += n
        self._windows += 1
        mean = self._sum / self._n
        if t_last is not None and abs(float(mean[0]) - t_last) < self.min_dt:
            return None
        out = _candidate(t_end_us, mean, self._windows, self._n)
        self.stats.candidates += 1
        self.clear()
        return out


def _candidate(t_end_us: int, row: np.ndarray, windows: int, samples: int) -> Candidate:
    return Candidate(
        t_end_us=t_end_us,
        temperature=float(row[0]),
        gyro=(float(row[1]), float(row[2]), float(row[3])),
        accel=(float(row[4]), float(row[5]), float(row[6])),
        windows=windows,
        samples=samples,
    )
