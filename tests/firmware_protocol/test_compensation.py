"""SPEC §3 quantisation and the §8.6 (v1.1) rounding of the compensated output.

The v1.0 board subtracted a correction already rounded to an LSB, which left a fixed bias
of up to ½ LSB at a constant temperature (issue 11, gap 7). v1.1 carries the fraction
into the next sample; these tests hold the mean to within 1/n LSB and check that the
block form and the sample-by-sample loop of the spec agree bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.compensation import (
    FRAC_BITS,
    I16_MAX,
    compensate,
    corrections,
    quantise,
)
from firmware_protocol.estimator import EstimatorConfig, SensorEstimator
from firmware_protocol.messages import INVALID_RAW


def spec_loop(raw: list[int], c_lsb: list[float], r: int = 0) -> tuple[list[int], int]:
    """SPEC §8.6 written out literally, one axis."""
    out = []
    for x, c in zip(raw, c_lsb, strict=True):
        q = int(np.rint(c * 65536.0))
        v = r + x * 65536 - q
        o = (v + 32768) >> 16
        if o > 32767 or o < -32767:
            o, r = (32767 if o > 0 else -32767), 0
        else:
            r = v - o * 65536
        out.append(o)
    return out, r


def test_quantise_rounds_half_to_even_saturates_and_marks_nan() -> None:
    raw, sat = quantise(np.array([0.5, 1.5, -2.5, 1e9, -1e9, np.nan]), 1.0)
    assert raw.tolist() == [0, 2, -2, I16_MAX, -I16_MAX, INVALID_RAW]
    assert sat.tolist() == [False, False, False, True, True, False]


def test_constant_correction_leaves_no_half_lsb_bias() -> None:
    # the case of the issue: T clamped, so the correction is the same 0.4 LSB every sample
    n = 1000
    raw = np.full((n, 3), 100, dtype=np.int64)
    c = np.full((n, 3), 0.4)
    out, sat, r = compensate(raw, c, np.ones(n, bool), np.zeros(3, np.int64))
    assert not sat.any()
    # v1.0 would have sent 100 - round(0.4) = 100 every time: a bias of 0.4 LSB
    assert abs(out.mean(axis=0) - (100 - 0.4)).max() <= 1.0 / n
    assert sorted(set(out[:, 0].tolist())) == [99, 100]
    assert np.all(np.abs(r) < (1 << (FRAC_BITS - 1)) + 1)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(-32767, 32767), st.floats(-300.0, 300.0)),
                min_size=1, max_size=60), st.integers(-32768, 32767))
def test_block_form_equals_the_spec_loop(samples: list[tuple[int, float]], r0: int) -> None:
    raw = [s[0] for s in samples]
    c = [s[1] for s in samples]
    want, r_want = spec_loop(raw, c, r0)
    n = len(raw)
    out, _sat, r = compensate(np.array(raw, np.int64)[:, None].repeat(3, 1),
                              np.array(c)[:, None].repeat(3, 1), np.ones(n, bool),
                              np.full(3, r0, np.int64))
    assert out[:, 0].tolist() == want
    assert int(r[0]) == r_want


def test_unused_rows_and_failed_reads_pass_through_and_keep_the_residual() -> None:
    raw = np.array([[10, INVALID_RAW, 5], [10, 7, 5], [10, 7, 5]], np.int64)
    c = np.full((3, 3), 0.5)
    use = np.array([True, False, True])
    out, _, r = compensate(raw, c, use, np.zeros(3, np.int64))
    assert out[1].tolist() == [10, 7, 5]  # row not compensated: as measured
    assert out[0, 1] == INVALID_RAW  # a failed read stays the marker
    # axis 1 saw one compensated valid sample (row 2), axis 0 two
    assert spec_loop([10, 10], [0.5, 0.5])[0] == [out[0, 0], out[2, 0]]
    assert spec_loop([7], [0.5])[1] == r[1]


def test_saturation_clamps_and_resets_the_residual() -> None:
    raw = np.array([[32767, 0, 0], [32767, 0, 0]], np.int64)
    c = np.array([[-5.0, 0.0, 0.0], [-5.0, 0.0, 0.0]])
    out, sat, r = compensate(raw, c, np.ones(2, bool), np.zeros(3, np.int64))
    assert out[:, 0].tolist() == [32767, 32767] and sat.tolist() == [True, True]
    assert r[0] == 0


def test_corrections_use_the_intercept_at_t_ref_and_the_spec_routing() -> None:
    cfg = EstimatorConfig()
    est = SensorEstimator(cfg)
    for t in (10.0, 14.0, 18.0, 30.0, 34.0, 38.0):
        est.add(t, [0.01 * (t - 25.0) + (0.5 if t >= 25 else 0.2), 0.0, 0.0])
    fit = est.fit()
    temp = np.array([10.0, 25.0, 38.0])
    off, ok = corrections(fit, cfg.t_ref, temp)
    assert ok.all()
    lo, hi = fit.low, fit.high
    assert lo.slope is not None and lo.intercept_ref is not None
    assert hi.slope is not None and hi.intercept_ref is not None
    assert off[0, 0] == lo.slope[0] * (10.0 - 25.0) + lo.intercept_ref[0]
    assert off[1, 0] == hi.intercept_ref[0]  # T == breakpoint belongs to the high piece
    assert off[2, 0] == pytest.approx(0.01 * 13 + 0.5)
    none, ok_none = corrections(None, 25.0, temp)
    assert not ok_none.any() and not none.any()
