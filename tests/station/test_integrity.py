"""A verdict only from data proven whole: integrity figures, holes in the sweep, and what a
hole does to hysteresis and coverage (station/run/integrity.py)."""

from __future__ import annotations

import dataclasses

import pytest

from station.config import CompletionSection, Config, IntegritySection, loads_config
from station.errors import ConfigError
from station.model import Point
from station.run.hysteresis import hysteresis
from station.run.integrity import Integrity, integrity_of, stretches
from station.run.judge import coverage_checks, hysteresis_checks


def _curved_points(temps: list[float]) -> list[Point]:
    """A board with no hysteresis at all and a curved offset (what a straight line
    across a hole gets wrong)."""
    out = []
    for i, t in enumerate(temps):
        off = 1e-4 * (t - 25.0) ** 2
        out.append(Point(0, i, i * 4_000_000, t, (off, off, off), (off, off, off)))
    return out


DOWN = [float(t) for t in range(25, -16, -1)]
UP = [float(t) for t in range(-14, 61)]
BACK = [float(t) for t in range(59, 20, -1)]


def test_stretches_split_at_holes_wider_than_the_limit() -> None:
    assert stretches([], 2.0) == []
    assert stretches([1.0], 2.0) == [(0, 1)]
    assert stretches([0.0, 1.0, 2.0, 9.0, 10.0, 20.0], 2.0) == [(0, 3), (3, 5), (5, 6)]


def test_a_hole_in_one_direction_is_not_read_as_hysteresis() -> None:
    # the heating curve misses 0..30 °C (a link lost during the ramp): a straight line
    # across it lies above the curved truth, which reads as hysteresis where there is none
    holed = [t for t in UP if not 0.0 < t < 30.0]
    points = _curved_points(DOWN + holed + BACK)
    across = hysteresis(points, "accel")
    assert across is not None and max(across.max) > 0.01  # the guess across the hole
    whole = hysteresis(points, "accel", max_gap_c=6.0)
    assert whole is not None and max(whole.max) < 1e-9  # where both curves are whole: none
    assert whole.covered_c < across.high_c - across.low_c
    checks = hysteresis_checks(points, "accel", 0.005, "g", 0.8, max_gap_c=6.0)
    assert all(c.passed for c in checks)
    covered = [c for c in checks if c.name == "hysteresis_covered"]
    assert len(covered) == 1 and covered[0].value == whole.covered_c
    # and without the stretches, the same board would FAIL the default-like limit
    assert not all(c.passed for c in hysteresis_checks(points, "accel", 0.005, "g", 0.8))


def test_coverage_span_counts_only_the_stretches_without_holes() -> None:
    low = [-15.0, -14.0, -13.0, 10.0, 11.0, 12.0, 20.0, 24.0]
    points = _curved_points(low)
    c = CompletionSection(min_points_per_piece=5, min_span_low_c=25.0)
    spans = {ch.piece: ch for ch in coverage_checks(points, 25.0, c) if ch.name == "coverage_span"}
    assert spans["low"].value == 39.0 and spans["low"].passed
    gapped = {ch.piece: ch for ch in coverage_checks(points, 25.0, c, max_gap_c=6.0)
              if ch.name == "coverage_span"}
    assert gapped["low"].value == pytest.approx(2.0 + 2.0 + 0.0 + 4.0)
    assert not gapped["low"].passed


def test_integrity_problems_give_the_figures_and_the_limit() -> None:
    limits = IntegritySection(max_lost_fraction=0.02, max_short_fraction=0.05, max_point_gap_c=6.0)
    ok = Integrity(samples=99_000, lost=1_000, windows=100, short=5, largest_gap_c=6.0)
    assert ok.problems(limits) == []
    bad = Integrity(samples=70_000, lost=30_000, windows=100, short=40, largest_gap_c=20.5,
                    stream_lost=2)
    problems = bad.problems(limits)
    assert problems == [
        "integrity: 30,000 of 100,000 samples lost by the station (30.00 %, limit 2 %)",
        "integrity: 40 of 100 windows cut short (40.0 %, limit 5 %)",
        "integrity: a hole of 20.5 °C in the sweep between two points after the stream was"
        " lost 2 time(s) (limit 6 °C)",
    ]
    # a hole the stream did not cause (a resumed run's interruption) is judged over its
    # stretches, not refused
    resumed = dataclasses.replace(bad, samples=100_000, lost=0, short=0, stream_lost=0)
    assert resumed.problems(limits) == []
    # too few windows to say anything by a fraction (a retry that kept its points)
    few = Integrity(samples=40, lost=0, windows=2, short=1, largest_gap_c=1.0)
    assert few.problems(limits) == []
    assert dataclasses.replace(few, windows=20, short=2).problems(limits) == [
        "integrity: 2 of 20 windows cut short (10.0 %, limit 5 %)"]


def test_a_simulator_that_fell_behind_makes_the_data_unproven_with_its_figure() -> None:
    limits = IntegritySection(max_simulator_lag_s=2.0)
    whole = Integrity(samples=1000, lost=0, windows=50, short=0, largest_gap_c=1.0)
    assert dataclasses.replace(whole, simulator_lag_s=2.0).problems(limits) == []
    late = dataclasses.replace(whole, simulator_lag_s=3.25)
    assert late.problems(limits) == [
        "integrity: the simulator ran up to 3.25 s behind its schedule while the board"
        " collected (limit 2 s)"]
    assert late.to_dict()["simulator_lag_s"] == 3.25
    assert integrity_of(10, 0, 1, 0, [], simulator_lag_s=0.5).simulator_lag_s == 0.5


def test_integrity_of_takes_the_largest_step_between_consecutive_points() -> None:
    points = _curved_points([25.0, 24.0, 23.0, 10.0, 11.0])
    it = integrity_of(1000, 0, 10, 0, list(reversed(points)))  # order by index, not by list
    assert it.largest_gap_c == 13.0
    assert integrity_of(0, 0, 0, 0, []).largest_gap_c == 0.0
    assert integrity_of(0, 0, 0, 0, []).lost_fraction == 0.0


def test_integrity_thresholds_are_configuration() -> None:
    cfg = loads_config("[integrity]\nmax_lost_fraction = 0.001\nmax_point_gap_c = 3.0\n")
    assert cfg.integrity.max_lost_fraction == 0.001 and cfg.integrity.max_point_gap_c == 3.0
    with pytest.raises(ConfigError, match="integrity.max_lost_fraction"):
        loads_config("[integrity]\nmax_lost_fraction = 2.0\n")
    assert loads_config("[integrity]\nretries = 0\n").integrity.retries == 0
    assert Config().integrity.retries == 1  # a board the station's trouble spoilt is run again
    with pytest.raises(ConfigError, match="integrity.retries"):
        loads_config("[integrity]\nretries = -1\n")
    assert dataclasses.replace(Config()).integrity == IntegritySection()
