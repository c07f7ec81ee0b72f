"""What the board sends: physical values to LSBs (SPEC §3) and the compensated output (§8.6).

Two rules a board must follow to the bit, so they live here, once, for the
simulated board and for the vectors of SPEC §10.5:

- **Quantisation** (§3): ``rint(value / lsb)``, half to even; beyond ±32767 the
  value is clamped and flagged SATURATED (−32768 is the "read failed" marker).
- **Compensation** (§8.6, v1.1): the correction of one sample is
  ``c = slope·(T − t_ref) + intercept`` (§8.5, f64). It is *not* rounded to an LSB
  on its own: that left a fixed bias of up to ½ LSB at a constant temperature
  (0.0038 dps, 3e-5 g), which a host sees when the temperature is clamped. Instead
  every axis carries the part of an LSB it could not send yet, in fixed point with
  16 fractional bits, into the next sample (error feedback)::

      q   = rint(c / lsb · 65536)                      (int64, half to even)
      v   = r + raw · 65536 − q
      out = (v + 32768) >> 16                          (floor: rounds half up)
      r   = v − out · 65536                            (−32768 <= r < 32768)
      |out| > 32767: out = ±32767, r = 0, SATURATED

  ``r`` starts at 0 at boot and at every stream start. The mean of ``n``
  consecutive outputs then differs from the mean of ``raw − c/lsb`` by less than
  ``1/n`` LSB (plus 2⁻¹⁷ LSB for ``q``), whatever the correction. Integer
  arithmetic makes the rule exact, so the loop above and the block form below
  (``A = r + Σ (raw·65536 − q)``, ``out_k = floor_k − floor_{k−1}``) give the
  same bits.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .estimator import SensorFit
from .messages import INVALID_RAW

__all__ = ["FRAC_BITS", "I16_MAX", "compensate", "corrections", "quantise"]

#: Fractional bits of the carried residual.
FRAC_BITS = 16
I16_MAX = 32767  # −32768 is INVALID_RAW, so saturation stops one short of it
_ONE = 1 << FRAC_BITS
_HALF = 1 << (FRAC_BITS - 1)

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def quantise(values: FloatArray, lsb: float) -> tuple[IntArray, BoolArray]:
    """Physical values to i16 LSBs (SPEC §3): ``(raw, saturated)``; NaN becomes INVALID_RAW."""
    with np.errstate(invalid="ignore", divide="ignore"):
        scaled = np.rint(np.asarray(values, dtype=np.float64) / lsb)
    bad = ~np.isfinite(scaled)
    sat = ~bad & (np.abs(scaled) > I16_MAX)
    raw = np.clip(np.where(bad, 0.0, scaled), -I16_MAX, I16_MAX).astype(np.int64)
    raw[bad] = INVALID_RAW
    return raw, sat


def corrections(fit: SensorFit | None, t_ref: float, temp: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Per sample the §8.6 correction ``slope·(T − t_ref) + intercept`` and whether a piece
    was solvable (§8.2 routing, §8.6 fallback); ``temp`` is already clamped to the
    calibrated range. Rows without a solvable piece get 0 and False."""
    t = np.asarray(temp, dtype=np.float64)
    n = t.shape[0]
    out = np.zeros((n, 3))
    if fit is None:
        return out, np.zeros(n, dtype=bool)
    high_first = t >= fit.breakpoint
    lo_ok, hi_ok = fit.low.solvable, fit.high.solvable
    use_high = np.where(high_first, hi_ok, (not lo_ok) and hi_ok)
    use_low = np.where(high_first, (not hi_ok) and lo_ok, lo_ok)
    for piece, mask in ((fit.low, use_low), (fit.high, use_high)):
        if piece.slope is None or piece.intercept_ref is None or not mask.any():
            continue
        x = t[mask] - float(t_ref)
        out[mask] = np.asarray(piece.slope) * x[:, None] + np.asarray(piece.intercept_ref)
    return out, use_high | use_low


def compensate(
    raw: IntArray,
    correction_lsb: FloatArray,
    use: BoolArray,
    residual: IntArray,
) -> tuple[IntArray, BoolArray, IntArray]:
    """Apply §8.6 to one block: ``(out, saturated, residual)``.

    ``raw`` (n, 3) int LSBs as measured; ``correction_lsb`` (n, 3) the correction in
    LSBs (``c / lsb``); ``use`` (n,) which samples are compensated; ``residual`` (3,)
    the carried fractions from the previous block. Rows not used, and axes that read
    INVALID_RAW, pass through unchanged and leave the residual alone.
    """
    raw = np.asarray(raw, dtype=np.int64)
    n = raw.shape[0]
    r0 = np.asarray(residual, dtype=np.int64).copy()
    if n == 0:
        return raw.copy(), np.zeros(0, dtype=bool), r0
    with np.errstate(invalid="ignore"):
        q = np.rint(np.asarray(correction_lsb, dtype=np.float64) * float(_ONE))
    valid = raw != INVALID_RAW
    live = use[:, None] & valid & np.isfinite(q)
    qi = np.where(live, q, 0.0).astype(np.int64)
    delta = np.where(live, raw * _ONE - qi, 0)
    acc = r0[None, :] + np.cumsum(delta, axis=0)
    level = (acc + _HALF) >> FRAC_BITS
    prev = np.vstack([np.zeros((1, 3), dtype=np.int64), level[:-1]])
    out = np.where(live, level - prev, raw)
    if np.any(np.abs(np.where(live, out, 0)) > I16_MAX):
        return _compensate_loop(raw, qi, live, r0)
    r_end = acc[-1] - level[-1] * _ONE
    return out, np.zeros(n, dtype=bool), r_end


def _compensate_loop(raw: IntArray, q: IntArray, live: BoolArray, r: IntArray) -> tuple[IntArray, BoolArray, IntArray]:
    """The sequential form of :func:`compensate`, for a block that saturates (r resets)."""
    out = raw.copy()
    sat = np.zeros(raw.shape[0], dtype=bool)
    res = [int(v) for v in r]
    for k in range(raw.shape[0]):
        for a in range(3):
            if not live[k, a]:
                continue
            v = res[a] + int(raw[k, a]) * _ONE - int(q[k, a])
            o = (v + _HALF) >> FRAC_BITS
            if o > I16_MAX or o < -I16_MAX:
                o = I16_MAX if o > 0 else -I16_MAX
                res[a] = 0
                sat[k] = True
            else:
                res[a] = v - o * _ONE
            out[k, a] = o
    return out, sat, np.asarray(res, dtype=np.int64)
