"""Whether a board's data is whole enough to be judged, and where its sweep has holes.

Why before the verdict: a FAIL scraps a board, so it must be a statement about the
sensor. Samples the station's sockets dropped, windows a starved reader cut short, a
link lost in the middle of a ramp: each changes the points, and a hysteresis or a
coverage computed across the hole describes the station's trouble, not the board's.
So the station first measures its own data against `[integrity]`; beyond a threshold
the board ends ERROR with the figures (and can be retried), never FAIL. What is judged
afterwards uses only the stretches without holes (:func:`stretches`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from station.config import IntegritySection
from station.model import Point

__all__ = ["Integrity", "integrity_of", "stretches"]


@dataclass(frozen=True)
class Integrity:
    """A board's data as the station received it, in counts (the record keeps them)."""

    samples: int
    """Samples that reached the windows."""
    lost: int
    """Samples missing by the stream's sequence numbers beyond the frames the link damaged
    (bad CRC, broken framing): what the station itself lost (its sockets, a starved reader)."""
    windows: int
    short: int
    """Windows cut short: fewer valid samples than `window.min_samples`."""
    largest_gap_c: float
    """Largest temperature step between two consecutive points (0 with fewer than two)."""
    stream_lost: int = 0
    """Times the stream was lost while collecting (silence, a vanished link)."""
    simulator_lag_s: float = 0.0
    """How far behind its schedule the simulated fleet ran at worst while the board collected
    (real s; 0 for a real board). Known batch-wide (the fleet's status line), checked here
    per board over the stretch that made its data."""

    @property
    def lost_fraction(self) -> float:
        sent = self.samples + self.lost
        return self.lost / sent if sent else 0.0

    @property
    def short_fraction(self) -> float:
        return self.short / self.windows if self.windows else 0.0

    def problems(self, limits: IntegritySection) -> list[str]:
        """Every threshold the data misses, with the figures; [] when it is whole enough."""
        out = []
        if self.lost_fraction > limits.max_lost_fraction:
            out.append(f"integrity: {self.lost:,} of {self.samples + self.lost:,} samples lost by the station"
                       f" ({100 * self.lost_fraction:.2f} %, limit {100 * limits.max_lost_fraction:g} %)")
        if (self.windows >= limits.min_windows_judged
                and self.short_fraction > limits.max_short_fraction):
            out.append(f"integrity: {self.short:,} of {self.windows:,} windows cut short"
                       f" ({100 * self.short_fraction:.1f} %, limit {100 * limits.max_short_fraction:g} %)")
        if self.largest_gap_c > limits.max_point_gap_c and self.stream_lost:
            # a hole the station made (its stream was lost); a hole without one (a resumed
            # run's interruption, windows that were not still) is judged over its stretches
            out.append(f"integrity: a hole of {self.largest_gap_c:.1f} °C in the sweep between two"
                       f" points after the stream was lost {self.stream_lost} time(s)"
                       f" (limit {limits.max_point_gap_c:g} °C)")
        if self.simulator_lag_s > limits.max_simulator_lag_s:
            out.append(f"integrity: the simulator ran up to {self.simulator_lag_s:.2f} s behind its"
                       f" schedule while the board collected (limit {limits.max_simulator_lag_s:g} s)")
        return out

    def to_dict(self) -> dict[str, float | int]:
        return {"samples": self.samples, "lost": self.lost, "windows": self.windows,
                "short": self.short, "largest_gap_c": round(self.largest_gap_c, 3),
                "stream_lost": self.stream_lost, "simulator_lag_s": round(self.simulator_lag_s, 4)}


def integrity_of(samples: int, lost: int, windows: int, short: int, points: Sequence[Point],
                 stream_lost: int = 0, simulator_lag_s: float = 0.0) -> Integrity:
    temps = [p.temperature for p in sorted(points, key=lambda p: p.index)]
    gap = max((abs(b - a) for a, b in zip(temps, temps[1:], strict=False)), default=0.0)
    return Integrity(samples, lost, windows, short, float(gap), stream_lost, simulator_lag_s)


def stretches(temps: Sequence[float], max_gap_c: float) -> list[tuple[int, int]]:
    """[start, end) index ranges of `temps` (sorted) whose neighbours are at most
    `max_gap_c` apart: a curve or a span is taken only within one."""
    out: list[tuple[int, int]] = []
    start = 0
    for k in range(1, len(temps)):
        if temps[k] - temps[k - 1] > max_gap_c:
            out.append((start, k))
            start = k
    if temps:
        out.append((start, len(temps)))
    return out
