"""From a board's fit to its verdict: first the data's integrity, then the limits.

Why apart from the runner: a FAIL scraps a board, so the order of the questions is the
point. Is the data whole (`[integrity]`: samples the station lost, windows cut short,
holes after the stream was lost, a simulator that fell behind)? If not, the board ends
ERROR with the figures and may be retried: the station's own trouble. Only then are
the limits judged; a coverage missed after the stream was lost is still the station's
(or the link's) trouble, not a sensor that did not follow the chamber.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from station.config import Config
from station.model import LimitCheck, Point, SensorResult
from station.run.integrity import Integrity, integrity_of
from station.run.judge import judge
from station.run.windows import WindowStats
from station.transport.base import LinkStats

__all__ = ["Verdict", "data_integrity", "verdict"]


@dataclass(frozen=True)
class Verdict:
    """What the judge step found."""

    host_fault: bool
    """The data is not whole (the station's or the link's doing): ERROR, and retried."""
    reasons: tuple[str, ...]
    """Integrity problems when `host_fault`, else the limits that failed ([] = in limits)."""
    checks: tuple[LimitCheck, ...] = ()
    marginal: bool = False


def data_integrity(window_stats: WindowStats | None, link_stats: LinkStats,
                   points: Sequence[Point], stream_lost: int,
                   simulator_lag_s: float) -> Integrity | None:
    """The figures a board's data is checked against (None before any window)."""
    w = window_stats
    if w is None:
        return None
    # frames the line damaged (bad CRC, broken framing) are the link's loss, random and
    # counted by the link; what the sequence numbers miss beyond them the station lost
    damaged = link_stats.crc + link_stats.frame_errors + link_stats.bad_length
    return integrity_of(w.samples, max(0, w.lost - damaged), w.windows, w.short, points,
                        stream_lost, simulator_lag_s)


def verdict(cfg: Config, integrity: Integrity | None, results: Mapping[str, SensorResult],
            points: Sequence[Point], stream_lost: int) -> Verdict:
    """Integrity first (ERROR, the station's), then the limits (FAIL, the board's)."""
    problems = integrity.problems(cfg.integrity) if integrity is not None else []
    if problems:
        return Verdict(True, tuple(problems))
    checks, reasons, marginal = judge(cfg, dict(results), list(points))
    short = [c.describe() for c in checks if not c.passed and c.name.startswith("coverage")]
    if short and stream_lost:
        why = (f"integrity: coverage not reached after the stream was lost"
               f" {stream_lost} time(s) while collecting: {short[0]}")
        return Verdict(True, (why, *short[1:]), tuple(checks))
    return Verdict(False, tuple(reasons), tuple(checks), marginal)
