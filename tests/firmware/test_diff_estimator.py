"""The C estimator against firmware_protocol's on the same hypothesis-generated points.

Bit for bit: the C core forms its terms in the reference's operation order, so
after every point the 35 doubles must be the same bits (decays included), the
fits of every model the same bits (slope, intercept, intercept at t_ref, spread
over distinct pairs, solvability) and the offsets and §8.6 corrections the same
bits.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.compensation import corrections
from firmware_protocol.estimator import EstimatorConfig, Model, SensorEstimator
from mocks.cfirmware import CEstimator, CLibrary


def bits(x: float) -> bytes:
    return struct.pack("<d", x)


def same(a: float, b: float) -> bool:
    return bits(a) == bits(b) or (math.isnan(a) and math.isnan(b))


temps = st.floats(-45.0, 95.0, allow_nan=False)
offsets = st.tuples(*[st.floats(-5.0, 5.0, allow_nan=False)] * 3)
configs = st.fixed_dictionaries({
    "breakpoint": st.sampled_from([25.0, 10.0, 37.5, 24.999]),
    "t_ref": st.sampled_from([25.0, 0.0, 12.3]),
    "min_dt": st.sampled_from([0.0, 0.5, 1.0, 2.0]),
    "n_cap": st.sampled_from([3.0, 5.0, 17.0, 3000.0, float(np.float32(3000.0))]),
    "decay": st.sampled_from([0.9, float(np.float32(0.9)), 0.5, 1.0, 0.999]),
    "min_spread": st.sampled_from([0.0, 0.5, 2.0, 6.0]),
    "centred": st.booleans(),
})
points = st.lists(st.tuples(temps, offsets), min_size=0, max_size=60)


@settings(max_examples=250, deadline=None)
@given(cfg=configs, pts=points, gate=st.booleans(), probes=st.lists(temps, max_size=6))
def test_states_fits_and_offsets_are_bit_identical(
    host_lib: CLibrary, cfg: dict[str, float], pts: list[tuple[float, tuple[float, float, float]]],
    gate: bool, probes: list[float],
) -> None:
    py = SensorEstimator(EstimatorConfig(**cfg))  # type: ignore[arg-type]
    c = CEstimator(lib=host_lib, **cfg)  # type: ignore[arg-type]
    for t, y in pts:
        accepted = py.add(t, y, gate=gate)
        rc = c.add(t, y, gate=gate)
        assert bool(rc & 1) == accepted
        assert all(same(a, b) for a, b in zip(py.state, c.state, strict=True)), (t, y)
    for model in Model:
        pf = py.fit(model)
        cf = c.fit(int(model))
        for pp, cp in ((pf.low, cf.low), (pf.high, cf.high)):
            assert pp.solvable == cp.solvable
            assert same(pp.n, cp.n) and same(pp.spread, cp.spread)
            if pp.solvable:
                assert pp.slope is not None and pp.intercept is not None
                assert all(same(a, b) for a, b in zip(pp.slope, cp.slope, strict=True))
                assert all(same(a, b) for a, b in zip(pp.intercept, cp.intercept0, strict=True))
                assert pp.intercept_ref is not None
                assert all(same(a, b) for a, b in zip(pp.intercept_ref, cp.intercept_ref,
                                                      strict=True))
            else:
                assert all(math.isnan(v) for v in cp.slope + cp.intercept0 + cp.intercept_ref)
        for t in probes + [cfg["breakpoint"]]:
            po, co = pf.offset(t), c.offset(cf, t)
            assert (po is None) == (co is None)
            if po is not None and co is not None:
                assert all(same(a, b) for a, b in zip(po, co, strict=True))
            # the v1.1 §8.6 correction, as the board subtracts it
            want, ok = corrections(pf, cfg["t_ref"], np.array([t]))
            cc = c.correction(cf, t)
            assert bool(ok[0]) == (cc is not None)
            if cc is not None:
                assert all(same(float(a), b) for a, b in zip(want[0], cc, strict=True))


def test_decay_events_happen_and_agree(host_lib: CLibrary) -> None:
    """A long field life at a small cap: many decays, states still bit-identical."""
    rng = np.random.default_rng(5)
    cfg = dict(breakpoint=25.0, t_ref=25.0, min_dt=1.0, n_cap=50.0, decay=float(np.float32(0.9)),
               min_spread=2.0, centred=True)
    py = SensorEstimator(EstimatorConfig(**cfg))  # type: ignore[arg-type]
    c = CEstimator(lib=host_lib, **cfg)  # type: ignore[arg-type]
    decays = 0
    for _ in range(5000):
        t = float(rng.uniform(-20, 85))
        y = rng.normal(0, 0.5, 3).tolist()
        rc = c.add(t, y)
        assert py.add(t, y) == bool(rc & 1)
        decays += bool(rc & 2)
    assert decays > 100
    assert all(same(a, b) for a, b in zip(py.state, c.state, strict=True))
    # N of both pieces was capped: the cap and decay really ran
    assert 45.0 < c.state[0] < 500.0 and 45.0 < c.state[17] < 500.0
    fit_p, fit_c = py.fit(), c.fit()
    assert fit_p.high.slope is not None
    assert all(same(a, b) for a, b in zip(fit_p.high.slope, fit_c.high.slope, strict=True))


@settings(max_examples=300, deadline=None)
@given(x=st.floats(min_value=0.0, allow_nan=False, allow_infinity=True),
       r=st.floats(-1e17, 1e17, allow_nan=False))
def test_sqrt_and_rint_equal_numpy(host_lib: CLibrary, x: float, r: float) -> None:
    assert same(host_lib.imucal_sqrt(x), float(np.sqrt(x)))
    assert same(host_lib.imucal_rint(r), float(np.rint(r)))
    assert same(host_lib.imucal_rint(r / 7.0 + 0.5), float(np.rint(r / 7.0 + 0.5)))
