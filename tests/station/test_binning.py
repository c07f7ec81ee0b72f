"""GateBinner: the ΔT gate still decides which points exist, but no still window is wasted."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.estimator import EstimatorBank, EstimatorConfig
from station.config import Config
from station.model import Point
from station.run.binning import GateBinner
from station.run.collect import Collector
from station.run.pump import Pump
from station.run.windows import Window

BP = 25.0


def feed(binner: GateBinner, temps: list[float], n: int | list[int] = 40) -> list:
    """Windows at these temperatures, offsets = a known line so means can be checked."""
    ns = [n] * len(temps) if isinstance(n, int) else n
    out = []
    t_last: float | None = None
    for i, (t, k) in enumerate(zip(temps, ns, strict=True)):
        g = (0.01 * t, -0.02 * t, 1.0)
        a = (0.001 * t, 0.0, -0.001 * t)
        c = binner.add(i * 4_000_000, k, t, g, a, t_last)
        if c is not None:
            out.append(c)
            t_last = c.temperature
    return out


def test_ramp_keeps_every_window_and_spaces_points_one_gate_apart() -> None:
    b = GateBinner(1.0, BP)
    temps = list(np.arange(-20.0, 24.0, 0.1))
    cands = feed(b, temps)
    spacing = np.diff([c.temperature for c in cands])
    assert np.all(spacing >= 1.0)
    assert np.all(spacing < 1.2)  # one gate apart, not two: bins do not lag behind
    used = sum(c.windows for c in cands)
    assert used + b.pending == len(temps) and b.stats.dropped == 0
    # the old path (one window per candidate) would keep one window in ten
    assert used > 8 * len(cands)


def test_candidate_is_the_sample_weighted_mean_of_its_windows() -> None:
    b = GateBinner(1.0, BP)
    c0 = b.add(0, 10, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), None)
    assert c0 is not None and c0.windows == 1
    assert b.add(1, 10, 0.5, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), 0.0) is None
    c = b.add(2, 30, 2.0, (5.0, 6.0, 7.0), (0.5, 0.6, 0.7), 0.0)
    assert c is not None and c.windows == 2 and c.samples == 40 and c.t_end_us == 2
    assert np.isclose(c.temperature, (10 * 0.5 + 30 * 2.0) / 40)
    assert np.allclose(c.gyro, [(10 * 1 + 30 * 5) / 40, (10 * 2 + 30 * 6) / 40, (10 * 3 + 30 * 7) / 40])
    assert np.allclose(c.accel, [(10 * 0.1 + 30 * 0.5) / 40, (10 * 0.2 + 30 * 0.6) / 40, (10 * 0.3 + 30 * 0.7) / 40])


def test_a_soak_yields_no_point_until_the_temperature_moves_and_then_one_with_its_data() -> None:
    b = GateBinner(1.0, BP)
    first = b.add(0, 40, -20.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), None)
    assert first is not None
    for i in range(1, 150):
        assert b.add(i, 40, -20.0, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), -20.0) is None
    assert b.pending == 149
    # the ramp resumes at -18 °C: the soak's windows go into the next point's mean
    out = None
    k = 0
    while out is None:
        k += 1
        out = b.add(150 + k, 40, -18.0, (3.0, 0.0, 0.0), (0.0, 0.0, 0.0), -20.0)
    assert out.windows == 149 + k and out.temperature >= -19.0
    assert np.isclose(out.gyro[0], (149 * 1.0 + k * 3.0) / (149 + k))


def test_a_bin_never_spans_the_breakpoint() -> None:
    b = GateBinner(1.0, BP)
    temps = [23.0, 24.5, 24.7, 24.9, 25.0, 25.2, 26.5, 26.9, 24.0]
    cands = feed(b, temps)
    # 24.7 and 24.9 wait (mean 24.8, 0.3 °C from the point at 24.5) and are dropped at 25.0;
    # 25.0, 25.2, 26.5 merge into one point above; 24.0 starts a bin below again
    got = [c.temperature for c in cands]
    assert np.allclose(got, [23.0, 24.5, np.mean([25.0, 25.2, 26.5]), 26.9, 24.0])
    assert [c.windows for c in cands] == [1, 1, 3, 1, 1] and b.stats.dropped == 2
    assert b.stats.dropped + sum(c.windows for c in cands) + b.pending == len(temps)


def test_pending_windows_below_are_dropped_when_the_breakpoint_is_crossed() -> None:
    b = GateBinner(1.0, BP)
    cands = feed(b, [24.0, 24.3, 24.6, 25.1])
    # 24.3 and 24.6 average to 24.45, within 1 °C of 24.0: they are still pending at 25.1
    assert len(cands) == 2 and cands[1].temperature == 25.1 and cands[1].windows == 1
    assert b.stats.dropped == 2


def test_without_merging_every_window_is_a_candidate() -> None:
    b = GateBinner(1.0, BP, merge=False)
    cands = feed(b, [0.0, 0.1, 0.2])
    assert [c.windows for c in cands] == [1, 1, 1]
    assert GateBinner(0.0, BP).merge is False  # no gate, nothing to merge for


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.floats(-40.0, 90.0, allow_nan=False), min_size=1, max_size=200),
    st.floats(0.05, 3.0),
)
def test_every_candidate_passes_the_estimators_gate_and_no_window_is_unaccounted(
    temps: list[float], min_dt: float
) -> None:
    b = GateBinner(min_dt, BP)
    bank = EstimatorBank(1, EstimatorConfig(min_dt=min_dt, breakpoint=BP, t_ref=BP))
    t_last: float | None = None
    used = 0
    for i, t in enumerate(temps):
        c = b.add(i, 40, t, (t, 0.0, 0.0), (0.0, t, 0.0), t_last)
        if c is None:
            continue
        used += c.windows
        assert bank.update(np.array([0]), np.array([c.temperature]), np.array([c.gyro]))[0]
        t_last = c.temperature
    assert used + b.stats.dropped + b.pending == len(temps)


def _window(t_end_us: int, temperature: float) -> Window:
    g = (0.01 * temperature, 0.0, 0.0)
    return Window(t_end_us=t_end_us, n=40, temperature=temperature, temp_rate_c_per_s=0.0,
                  gyro_mean=g, gyro_std=(0.01,) * 3, accel_mean=(0.0, 0.0, 1.0), accel_std=(0.001,) * 3,
                  compensated=False, still=True, reason=None)


def test_pump_gates_a_boards_later_windows_in_one_round_against_its_earlier_ones() -> None:
    """At 120x a pump closes several windows per board; none may be lost between them."""
    cfg = Config()
    c0, c1 = Collector(0, cfg), Collector(1, cfg)
    journal: list[Point] = []
    pump = Pump(cfg, [c0, c1], journal.extend)
    # board 0: three windows 1.5 °C apart in one pump, each is a point on its own
    # board 1: interleaved, a window that must merge with the next one
    pump._accept([(c0, _window(1, 0.0)), (c1, _window(1, 10.0)), (c0, _window(2, 1.5)),
                  (c1, _window(2, 10.4)), (c0, _window(3, 3.0)), (c1, _window(3, 11.8))])
    assert [p.temperature for p in c0.points()] == [0.0, 1.5, 3.0]
    assert [p.index for p in c0.points()] == [0, 1, 2]
    assert [p.temperature for p in c1.points()] == [10.0, pytest.approx(11.1)]
    assert c1.binner.pending == 0 and c0.binner.pending == 0
    assert pump.banks["gyro"].state[0, [0, 17]].sum() == 3  # N: every point reached the state
    # every accepted point is journaled, once
    assert sorted(journal, key=lambda p: (p.board, p.index)) == c0.points() + c1.points()
    assert pump.banks["gyro"].state[1, [0, 17]].sum() == 2
