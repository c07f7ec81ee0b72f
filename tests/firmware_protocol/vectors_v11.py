"""The v1.1 test vectors of SPEC §10.4-§10.9, built from the reference implementation.

``python tests/firmware_protocol/vectors_v11.py`` (from the repository root) writes them
to ``firmware_protocol/vectors/``; ``test_vectors_v11.py`` checks that regenerating them
changes no byte, and checks the implementations against the files, not against this
code. The format is the one agreed for every vector file: one JSON file per topic,
``{"spec": "§10.n", "description": ..., "vectors": [{"name": ..., ...}]}``; bytes as
lowercase hex without spaces; numbers as JSON numbers (Python writes ``repr``, so an
f64 reads back bit for bit); NaN as the string ``"nan"``.

Every input here is a dyadic rational or an integer where the spec's arithmetic must be
exact, so a C implementation reproduces the expected values bit for bit.
"""

from __future__ import annotations

import json
import math
import struct
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from firmware_protocol import memory, nvm  # noqa: E402
from firmware_protocol.compensation import compensate, corrections  # noqa: E402
from firmware_protocol.estimator import EstimatorConfig, SensorEstimator  # noqa: E402
from firmware_protocol.field import (  # noqa: E402
    FieldFlags,
    FieldPolicy,
    FieldState,
    widen_range,
    window_point,
    write_due,
)
from firmware_protocol.messages import (  # noqa: E402
    CanSeqUnwrapper,
    NakReason,
    Scales,
    link_nak_payload,
)

VECTORS = ROOT / "firmware_protocol" / "vectors"
UID = bytes.fromhex("1f003a000551343833383120")


def num(v: float) -> float | str:
    """A float for JSON: NaN as "nan" (JSON has none), everything else as is."""
    return "nan" if isinstance(v, float) and math.isnan(v) else float(v)


def unnum(v: float | str) -> float:
    return math.nan if v == "nan" else float(v)


def nums(vs: Any) -> list[float | str]:
    return [num(float(v)) for v in vs]


# -- §10.4 estimator ---------------------------------------------------------------------

FOUR_POINTS = [  # the points of §10.2's record: T, gyro offset, accel offset (all dyadic)
    (21.0, (0.5, -0.25, 0.125), (0.0078125, -0.00390625, 0.001953125)),
    (23.0, (0.625, -0.25, 0.0), (0.0087890625, -0.00390625, 0.0009765625)),
    (27.0, (1.0, -0.125, -0.25), (0.009765625, -0.0029296875, 0.0)),
    (29.0, (1.25, 0.0, -0.5), (0.01171875, -0.001953125, -0.0009765625)),
]


#: SPEC §8.4 (v1.1.1): the record's f32 decay 0x3F666666, widened to binary64.
DECAY_F32: float = struct.unpack("<f", struct.pack("<f", 0.9))[0]

ORDER_POINTS = [  # non-dyadic temperatures and offsets: every product rounds (§8.3)
    (21.37, (0.1, -1.0 / 3.0, 0.7), (0.01, -0.003, 0.0007)),
    (23.91, (0.2, 0.3, -0.11), (0.013, 0.0021, -0.0005)),
    (27.13, (-0.35, 0.45, 0.123), (0.017, -0.0011, 0.0009)),
    (29.77, (0.6, -0.15, 1.0 / 7.0), (0.019, 0.0031, -0.0013)),
]


def _config_doc(cfg: EstimatorConfig) -> dict[str, float]:
    return {"breakpoint": cfg.breakpoint, "t_ref": cfg.t_ref, "min_dt": cfg.min_dt,
            "n_cap": cfg.n_cap, "decay": cfg.decay, "min_spread": cfg.min_spread}


def _fit_doc(est: SensorEstimator) -> dict[str, Any]:
    fit = est.fit()
    out: dict[str, Any] = {"state": nums(est.state)}
    for name, p in (("low", fit.low), ("high", fit.high)):
        out[name] = {"n": p.n, "spread": p.spread, "solvable": p.solvable,
                     "slope": None if p.slope is None else list(p.slope),
                     "intercept_ref": None if p.intercept_ref is None else list(p.intercept_ref),
                     "intercept_0c": None if p.intercept is None else list(p.intercept)}
    return out


def _estimator_case(name: str, cfg: EstimatorConfig,
                    points: list[tuple[float, tuple[float, ...], tuple[float, ...]]],
                    note: str) -> dict[str, Any]:
    gyro, accel = SensorEstimator(cfg), SensorEstimator(cfg)
    accepted = []
    for t, g, a in points:
        accepted.append(gyro.add(t, list(g)))
        accel.add(t, list(a))
    return {"name": name, "note": note, "config": _config_doc(cfg),
            "points": [{"t": t, "gyro": list(g), "accel": list(a)} for t, g, a in points],
            "accepted": accepted, "gyro": _fit_doc(gyro), "accel": _fit_doc(accel)}


def estimator_doc() -> dict[str, Any]:
    cfg = EstimatorConfig()
    line = [(t, (0.5 + 0.0625 * (t - 25), 0.0, -0.25), (0.0, 0.0, 0.0))
            for t in (26.0, 30.0, 34.0, 38.0)]
    return {
        "spec": "§10.4",
        "description": (
            "The estimator of SPEC §8 (v1.1): the ΔT gate, the cap and decay, the state, and "
            "per piece N, the spread s = (2·D/(N·(N−1)))^(1/4), whether it is solvable, the "
            "slope, the intercept at x = 0 (T = t_ref) and at T = 0 °C. Each case offers its "
            "points in order to a fresh state per sensor; 'accepted' is the gate's verdict "
            "(the same for both sensors). States are the 35 terms of §7.2."),
        "vectors": [
            _estimator_case("two_points_2c_apart", cfg, [
                (21.0, (0.5, 0.0, 0.0), (0.0, 0.0, 0.0)),
                (23.0, (0.75, 0.0, 0.0), (0.0, 0.0, 0.0))],
                "D = 16, N = 2: s = (2·16/2)^(1/4) = 2 exactly, so min_spread 2.0 solves it "
                "(v1.0's (2D/N²)^(1/4) gave 1.68)"),
            _estimator_case("four_point_record", cfg, FOUR_POINTS,
                            "the points behind §10.2's NVM record: both pieces solvable"),
            _estimator_case("gate_drops_a_close_point", cfg, [
                (30.0, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                (30.5, (9.0, 9.0, 9.0), (0.0, 0.0, 0.0)),
                (32.0, (1.125, 0.0, 0.0), (0.0, 0.0, 0.0))],
                "|30.5 − 30.0| < min_dt = 1: dropped; N = 2, s = 2 exactly"),
            _estimator_case("spread_below_min", cfg, [
                (24.0, (0.5, 0.0, 0.0), (0.0, 0.0, 0.0)),
                (25.0, (0.5, 0.0, 0.0), (0.0, 0.0, 0.0))],
                "one point each side of the breakpoint, 1 °C apart: N = 1 per piece, neither "
                "solvable"),
            _estimator_case("cap_and_decay", EstimatorConfig(n_cap=3.0, decay=0.5), line,
                            "n_cap 3, decay 0.5: the 3rd point brings N to 3, so the high "
                            "piece's 17 terms are halved (N 1.5); the 4th makes N 2.5. The "
                            "line is exact, so slope 0.0625 / 0 / 0 whatever the weights"),
            # v1.1.1 (issue 23, point 7): the decay a board uses is the record's f32
            {**_estimator_case("decay_f32_widened", EstimatorConfig(n_cap=2.0, decay=DECAY_F32),
                               line[:3],
                               "§8.4 (v1.1.1): the decay is the record's f32 (bytes 6666663f) "
                               "widened, 0.89999997615814208984375, not 0.9: n_cap 2, so the "
                               "2nd and 3rd points decay the high piece (N 1.7999999523, "
                               "then 2.6199999..., which f64 0.9 would make 1.8 and 2.62)"),
             "decay_f32": struct.pack("<f", 0.9).hex()},
            # v1.1.1 (issue 23, point 4): non-dyadic inputs, so the state's bits pin down
            # the order x2 = x·x, x3 = x2·x, x4 = x3·x, x2y = x2·y, x3y = x3·y
            _estimator_case("order_of_operations", cfg, ORDER_POINTS,
                            "§8.3 (v1.1.1): T and y are not dyadic, so x⁴ formed as x2·x2, "
                            "x²y as x·(x·y) or x³y as x·(x2·y) give other bits in this state"),
        ],
    }


# -- §10.5 compensation ------------------------------------------------------------------


def _rounding_case(name: str, lsb: float, c: list[float], raw: list[int], note: str,
                   residual: int = 0) -> dict[str, Any]:
    n = len(raw)
    r3 = np.asarray(raw, np.int64)[:, None].repeat(3, 1)
    c3 = (np.asarray(c) / lsb)[:, None].repeat(3, 1)
    out, sat, r = compensate(r3, c3, np.ones(n, bool), np.full(3, residual, np.int64))
    q = [int(np.rint(v / lsb * 65536.0)) for v in c]
    return {"name": name, "kind": "rounding", "note": note, "lsb": lsb, "residual_in": residual,
            "raw": raw, "correction": c, "q": q, "out": out[:, 0].tolist(),
            "saturated": sat.tolist(), "residual_out": int(r[0])}


def _sample_case(name: str, raw_temp: int, raw_gyro: list[int], raw_accel: list[int],
                 t_min: float, t_max: float, note: str) -> dict[str, Any]:
    """One sample through §8.6 with the four-point record's states (residual 0)."""
    cfg = EstimatorConfig()
    gyro, accel = SensorEstimator(cfg), SensorEstimator(cfg)
    for t, g, a in FOUR_POINTS:
        gyro.add(t, list(g))
        accel.add(t, list(a))
    lsb_t, lsb_g, lsb_a = 0.01, 0.0078125, 0.0001220703125  # 1/128 dps, 1/8192 g: dyadic
    t_meas = raw_temp * lsb_t
    t_use = min(max(t_meas, t_min), t_max)
    outs = []
    status = 0
    oks = []
    for est, raw, lsb in ((gyro, raw_gyro, lsb_g), (accel, raw_accel, lsb_a)):
        c, ok = corrections(est.fit(), cfg.t_ref, np.array([t_use]))
        o, _, _ = compensate(np.asarray([raw], np.int64), c / lsb, ok, np.zeros(3, np.int64))
        outs.append(o[0].tolist())
        oks.append(bool(ok[0]))
    if all(oks):
        status |= 0x01
    if t_use != t_meas and any(oks):
        status |= 0x10
    return {"name": name, "kind": "sample", "note": note, "record": "four_point_record",
            "lsb": {"temp": lsb_t, "gyro": lsb_g, "accel": lsb_a}, "t_min": t_min,
            "t_max": t_max, "raw": {"temp": raw_temp, "gyro": raw_gyro, "accel": raw_accel},
            "t_used": t_use, "out": {"gyro": outs[0], "accel": outs[1]}, "status": status}


#: SPEC §8.6 (v1.1.1): the gyro LSB a board with the default 1/131 dps computes with.
LSB_GYRO_F32: float = Scales().as_computed().gyro_lsb


def compensation_doc() -> dict[str, Any]:
    return {
        "spec": "§10.5",
        "description": (
            "The compensated output of SPEC §8.6 (v1.1). 'rounding' cases: one axis, the "
            "correction c of each sample in physical units, q = rint(c / lsb · 65536) (half to "
            "even), v = r + raw·65536 − q, out = (v + 32768) >> 16 (floor), r = v − out·65536; "
            "|out| > 32767 clamps, sets SATURATED and zeroes r. 'sample' cases: one sample "
            "through clamping, piece routing and both sensors, with the states of §10.4's "
            "four_point_record, the residual starting at 0; status bit 0 COMPENSATED, bit 4 "
            "OUT_OF_RANGE."),
        "vectors": [
            _rounding_case("constant_0.4_lsb", 0.0078125, [0.003125] * 10, [100] * 10,
                           "the same 0.4 LSB every sample: out alternates 100/99 so that the "
                           "mean is 99.6 (v1.0 sent 100 ten times: a 0.4 LSB bias)"),
            _rounding_case("varying", 0.0078125, [0.01, -0.02, 0.0625, 0.5, -0.3, 0.0],
                           [10, -5, 0, 200, -200, 7],
                           "mixed signs; an exact half (0.0625/0.0078125 = 8) and zero"),
            _rounding_case("with_residual_in", 1.0, [0.25, 0.25, 0.25, 0.25], [0, 0, 0, 0],
                           "a residual of −16384 (−¼ LSB) carried in: out 0, −1, 0, 0",
                           residual=-16384),
            _rounding_case("saturates", 1.0, [-2.5, -2.5, 0.0], [32766, 32767, 32767],
                           "32766 + 2.5 rounds to 32769: clamped to 32767, SATURATED, r = 0"),
            {**_rounding_case("lsb_f32_widened", LSB_GYRO_F32, [40.0027263] * 12, [5300] * 12,
                              "§8.6 (v1.1.1): a board divides by IDENTITY's f32 gyro_lsb "
                              "widened (f32(1/131) = 0.0076335878111422062), not by 1/131 in "
                              "binary64: 'out_binary64_lsb' is what 1/131 gives, different "
                              "from index 6 on"),
             "out_binary64_lsb": _rounding_case("", 1 / 131, [40.0027263] * 12, [5300] * 12,
                                                "")["out"]},
            _sample_case("low_piece", 2200, [70, -30, 10], [70, -30, 8200], -20.0, 85.0,
                         "22 °C: low piece, no clamp"),
            _sample_case("at_breakpoint", 2500, [100, -20, -40], [80, -20, 8192], -20.0, 85.0,
                         "T == breakpoint belongs to the high piece"),
            _sample_case("clamped_high", 4000, [150, 0, -100], [100, 0, 8192], 21.0, 29.0,
                         "40 °C clamped to t_max 29: OUT_OF_RANGE with COMPENSATED"),
        ],
    }


# -- §10.6 segmented transfers -----------------------------------------------------------


def _four_point_record(seq: int = 7) -> bytes:
    cfg = EstimatorConfig()
    gyro, accel = SensorEstimator(cfg), SensorEstimator(cfg)
    for t, g, a in FOUR_POINTS:
        gyro.add(t, list(g))
        accel.add(t, list(a))
    return nvm.encode_record(nvm.NvmRecord(
        sequence=seq, uid=UID, model=0, flags=1, breakpoint=25.0, t_ref=25.0, min_dt=1.0,
        n_cap=3000.0, decay=0.9, t_min=21.0, t_max=29.0, min_spread=2.0,
        cal_time=1767225600, station_id="ST-01", gyro_state=tuple(gyro.state),
        accel_state=tuple(accel.state)))


def segmented_exchanges() -> list[tuple[str, str, bytes]]:
    """(name, state, request) in order; the answers come from the board (see the doc)."""
    slot = _four_point_record()
    new = _four_point_record(8)
    seg = 64
    ex: list[tuple[str, str, bytes]] = [
        ("read_slot_a_segment_0", "default", memory.read_memory_request(0x1000, seg)),
        ("read_slot_a_last_8", "default", memory.read_memory_request(0x1000 + 640, 8)),
        ("check_slot_a_64", "default", memory.check_memory_request(0x1000, 648, seg)),
        ("check_slot_a_whole", "default", memory.check_memory_request(0x1000, 648, 648)),
        # v1.1.1 (point 1): <segment u16> is big-endian, 0x0100 = 256 (LE would be 1: 0x31)
        ("check_slot_a_segment_256", "default", memory.check_memory_request(0x1000, 648, 256)),
        ("read_active_first_16", "default", memory.read_memory_request(0x3000, 16)),
        ("read_slot_b_erased_4", "default", memory.read_memory_request(0x2000, 4)),
        ("refused_alfid", "default", bytes.fromhex("231410000040")),
        ("refused_past_the_slot", "default", memory.read_memory_request(0x1000 + 600, 49)),
        ("refused_write_in_default", "default", memory.write_memory_request(0x4000, new[:seg])),
        ("refused_write_read_only", "unlocked", memory.write_memory_request(0x1000, new[:seg])),
        ("refused_stage_empty_buffer", "unlocked", memory.stage_request()),
    ]
    for off, n in memory.segments(len(new), seg):
        ex.append((f"write_staging_{off}", "unlocked", memory.write_memory_request(0x4000 + off,
                                                                                   new[off:off + n])))
    ex.append(("stage", "unlocked", memory.stage_request()))
    ex.append(("commit", "unlocked", bytes.fromhex("31010201")))
    ex.append(("read_slot_b_first_12", "unlocked", memory.read_memory_request(0x2000, 12)))
    del slot
    return ex


def segmented_doc(answers: list[bytes]) -> dict[str, Any]:
    ex = segmented_exchanges()
    return {
        "spec": "§10.6",
        "description": (
            "Segmented transfers (SPEC §5.10), request and answer bytes (UDS PDUs, no framing), "
            "in order, on one board: uid 1f003a000551343833383120, slot A holding 'slot_a' "
            "(§10.2's record, sequence 7), slot B erased, booted from A. 'state' is what the "
            "host did first: default (nothing), unlocked (extended session + security access, "
            "once, before the first 'unlocked' exchange). The staging writes carry 'staged' "
            "(sequence 8) in 64-byte segments; STAGE answers its CRC-32; COMMIT programs slot B."),
        "slot_a": _four_point_record().hex(),
        "staged": _four_point_record(8).hex(),
        "uid": UID.hex(),
        "vectors": [{"name": n, "state": st, "request": req.hex(), "response": resp.hex()}
                    for (n, st, req), resp in zip(ex, answers, strict=True)],
    }


# -- §10.7 field state ------------------------------------------------------------------


def field_doc() -> dict[str, Any]:
    rec = nvm.decode_record(_four_point_record(), UID)
    fs = FieldState(FieldFlags.ENABLED | FieldFlags.DIRTY, 0, 7, 12, 5, 2, 0, 0,
                    rec.gyro_state, rec.accel_state)
    empty = FieldState(FieldFlags(0), None, 0, 0, 0, 0, 0, 0,
                       tuple([0.0] * 34 + [math.nan]), tuple([0.0] * 34 + [math.nan]))
    written = FieldState(FieldFlags.ENABLED | FieldFlags.SUSPENDED, 1, 8, 40, 11, 0, 1, 14400,
                         rec.gyro_state, rec.accel_state)
    pol = FieldPolicy()
    due = [(0, 100.0), (7, 5.0), (8, 3.9), (8, 4.0), (1, 23.9), (1, 24.0)]
    return {
        "spec": "§10.7",
        "description": (
            "FIELD_STATE (DID 0xF1A4, memory 0x5000, 588 bytes, SPEC §8.7) field by field and "
            "as bytes; and the write-back rule (rule 4) with the normative policy: write when "
            "unsaved >= 8 and >= 4 board hours since the last write, or unsaved >= 1 and "
            ">= 24 hours."),
        "vectors": [
            {"name": n, "kind": "record", "flags": int(f.flags),
             "source_slot": f.source_slot, "base_sequence": f.base_sequence,
             "windows": f.windows, "points": f.points, "unsaved": f.unsaved,
             "writes": f.writes, "last_write_s": f.last_write_s,
             "gyro_state": nums(f.gyro_state), "accel_state": nums(f.accel_state),
             "bytes": f.encode().hex()}
            for n, f in (("dirty", fs), ("no_record", empty), ("after_a_write", written))
        ] + [
            {"name": f"write_due_{u}_{h}h", "kind": "write_due", "unsaved": u, "hours": h,
             "due": write_due(u, h * 3600.0, pol)} for u, h in due
        ] + [_widen_case(*c) for c in WIDEN_CASES] + [_fill_case(r) for r in FILL_RATES],
    }


#: (name, f32 t_min, f32 t_max, the accepted temperature, what it shows)  (v1.1.1, point 5)
WIDEN_CASES = [
    ("widen_up_where_nearest_is_below", 21.0, 29.0, 30.3,
     "f32 nearest 30.3 is 30.299999237 < 30.3: t_max becomes the next f32 up, 30.300001144"),
    ("widen_down_where_nearest_is_above", -20.0, 29.0, -20.3,
     "f32 nearest -20.3 is -20.299999237 > -20.3: t_min becomes the next f32 down"),
    ("widen_nearest_is_outward", 21.0, 29.0, 29.7,
     "f32 nearest 29.7 is 29.700000763 >= 29.7: kept"),
    ("inside_changes_nothing", 21.0, 29.0, 25.125, "inside the range: unchanged"),
    ("no_point_changes_nothing", 21.0, 29.0, math.nan, "t_last NaN (no point): unchanged"),
]

#: Stream rates for the §8.7 rule 2 fill rule (61 Hz: the CAN fleet's default)  (point 4)
FILL_RATES = [1, 61, 100, 125, 1000]


def _widen_case(name: str, t_min: float, t_max: float, t: float, note: str) -> dict[str, Any]:
    lo, hi = widen_range(t_min, t_max, t)
    return {"name": name, "kind": "widen", "note": note, "t_min": t_min, "t_max": t_max,
            "t": num(t), "t_min_out": lo, "t_max_out": hi,
            "t_min_bytes": struct.pack("<f", lo).hex(), "t_max_bytes": struct.pack("<f", hi).hex()}


def _still_window(n: int) -> Any:
    """n still readings: 25 °C, gyro 0, accel (0, 0, 1 g) at 2⁻¹⁴ g."""
    return (np.full(n, 2500, np.int64), np.zeros((n, 3), np.int64),
            np.tile(np.array([0, 0, 16384], np.int64), (n, 1)), np.zeros(n, bool),
            np.ones(n, bool))


def _fill_case(rate: int) -> dict[str, Any]:
    pol = FieldPolicy()
    need = next(n for n in range(2, 10 * rate + 2)
                if not n < pol.min_fill * (rate * pol.window_s))
    sc = Scales(accel_lsb=2.0 ** -14)
    short = window_point(*_still_window(need - 1), sc, float(rate), pol)
    full = window_point(*_still_window(need), sc, float(rate), pol)
    assert isinstance(short, str) and not isinstance(full, str)
    return {"name": f"window_fill_{rate}hz", "kind": "window_fill", "rate_hz": rate,
            "window_s": pol.window_s, "min_fill": pol.min_fill, "min_samples": need,
            "note": "a still window of min_samples readings gives a point, one fewer none"}


# -- §10.8 CAN seq ------------------------------------------------------------------------


def can_seq_doc() -> dict[str, Any]:
    cases = []
    for name, steps, note in (
        ("gap_2335", [1, 1, 2335, 1], "issue 11: 8-bit step 31 (OVERRUN set on the sample after)"),
        ("gap_3752", [1, 3752, 1], "8-bit step 168"),
        ("gap_256", [1, 256, 1], "8-bit step 0 is a gap of 256, not a duplicate"),
        ("no_gap", [1, 1, 1, 1, 1], "255 → 0 wraps with nothing lost"),
    ):
        idx = np.cumsum([250, *steps])
        t = idx * 10_000 + np.array([0, 120, -80, 40, -150, 0][: idx.size])  # 100 Hz, jitter
        seq8 = (idx & 0xFF).astype(np.int64)
        status = [0] * idx.size
        if name == "gap_2335":
            status[3] = 0x04
        u = CanSeqUnwrapper(100.0)
        out, keep = u.update_array(seq8, t)
        cases.append({"name": name, "note": note, "rate_hz": 100.0, "seq8": seq8.tolist(),
                      "t_us": t.tolist(), "status": status, "index": out.tolist(),
                      "keep": keep.tolist(), "lost": u.stats.lost,
                      "duplicates": u.stats.duplicates})
    for name, seq8, t_us, note in (  # v1.1.1 (point 9): exact ties, rounded to even
        ("tie_half_to_0", [10, 10], [0, 1_280_000],
         "e = 128, d8 = 0: (e − d8)/256 = 0.5 rounds to even, 0: a duplicate, not 256"),
        ("tie_half_with_step", [10, 11], [0, 1_290_000],
         "e = 129, d8 = 1: 0.5 rounds to 0: n = 1, nothing lost"),
        ("tie_one_and_a_half", [10, 10], [0, 3_840_000],
         "e = 384, d8 = 0: 1.5 rounds to even, 2: n = 512, 511 lost"),
    ):
        u = CanSeqUnwrapper(100.0)
        out, keep = u.update_array(np.array(seq8), np.array(t_us))
        cases.append({"name": name, "note": note, "rate_hz": 100.0, "seq8": seq8, "t_us": t_us,
                      "status": [0] * len(seq8), "index": out.tolist(), "keep": keep.tolist(),
                      "lost": u.stats.lost, "duplicates": u.stats.duplicates})
    dup_seq = [10, 11, 11, 12]
    dup_t = [0, 10_000, 10_000, 20_000]
    u = CanSeqUnwrapper(100.0)
    out, keep = u.update_array(np.array(dup_seq), np.array(dup_t))
    cases.append({"name": "duplicate", "note": "the same seq at the same time is dropped",
                  "rate_hz": 100.0, "seq8": dup_seq, "t_us": dup_t, "status": [0] * 4,
                  "index": out.tolist(), "keep": keep.tolist(), "lost": u.stats.lost,
                  "duplicates": u.stats.duplicates})
    return {
        "spec": "§10.8",
        "description": (
            "CAN's 8-bit seq unwrapped with t_us (SPEC §4, v1.1): n = d8 + 256·max(0, "
            "round((Δt·rate/10⁶ − d8)/256)), d8 = (seq8 − previous) mod 256, t_us unwrapped "
            "(§3). The first sample anchors the index at its seq8. 'keep' false: a duplicate."),
        "vectors": cases,
    }


# -- §10.9 LINK_NAK and the second delimiter --------------------------------------------


def link_doc() -> dict[str, Any]:
    from firmware_protocol.framing import encode_frame
    from firmware_protocol.messages import uds_payload

    out = []
    for reason in NakReason:
        p = link_nak_payload(reason)
        out.append({"name": f"nak_{reason.name.lower()}", "payload": p.hex(),
                    "wire": (encode_frame(p) + b"\x00").hex()})
    for name, pdu in (("tester_present_answer", b"\x7e\x00"),
                      ("read_memory_request", memory.read_memory_request(0x1000, 64))):
        out.append({"name": name, "payload": uds_payload(pdu).hex(),
                    "wire": (encode_frame(uds_payload(pdu)) + b"\x00").hex()})
    nak5 = (encode_frame(link_nak_payload(NakReason.PAYLOAD)) + b"\x00").hex()
    sample = bytes.fromhex("02341215cd5b07e9098300fafe0000000000c0004011")  # §10.1 V3
    host = [  # v1.1.1 (points 3, 8): what a host sends, what the board answers ("": nothing)
        ("host_sends_sample", encode_frame(sample), "",
         "a valid 22-byte SAMPLE from the host: a known type of the right length, dropped "
         "without a count or a LINK_NAK (§2)"),
        ("host_sends_link_nak", encode_frame(link_nak_payload(NakReason.CRC)), "",
         "a LINK_NAK from the host: dropped silently, never answered (no NAK loops)"),
        ("host_sends_short_sample", encode_frame(sample[:6]), nak5,
         "a SAMPLE of the wrong length: bad_length, LINK_NAK reason 5"),
        ("host_sends_sample_batch", encode_frame(b"\x03\x00\x00"), nak5,
         "SAMPLE_BATCH is reserved: unknown_type, LINK_NAK reason 5"),
    ]
    for name, wire, answer, note in host:
        out.append({"name": name, "kind": "host_to_board", "note": note, "stream": wire.hex(),
                    "answer": answer, "answer_after": len(wire) if answer else 0})
    overlong = b"\x55" * 1040 + b"\x00"
    out.append({"name": "overlong_run", "kind": "host_to_board", "stream": overlong.hex(),
                "answer": (encode_frame(link_nak_payload(NakReason.OVERSIZE)) + b"\x00").hex(),
                "answer_after": 1032,
                "note": "§1 rules 2 and 7 (v1.1.1): the LINK_NAK goes out when the 1032nd byte "
                        "without a delimiter arrives (MAX_FRAME), not at the delimiter; the rest "
                        "of the run and its delimiter add nothing"})
    return {
        "spec": "§10.9",
        "description": (
            "UART additions of v1.1 (SPEC §1 rule 7, §2): LINK_NAK payloads (04 <reason>) and "
            "what a v1.1 sender puts on the wire for a UDS message or a LINK_NAK: the §1 frame "
            "followed by a second 0x00 (an empty frame, ignored by every receiver). Vectors of "
            "kind 'host_to_board' (v1.1.1): the bytes a host sends ('stream') and all a v1.1 "
            "board answers ('answer', hex, empty: nothing), complete once 'answer_after' bytes "
            "of the stream have arrived and nothing before."),
        "vectors": out,
    }


def board_answers() -> list[bytes]:
    """The answers of a simulated board to :func:`segmented_exchanges` (the reference)."""
    from firmware_protocol.demo import DEMO_SECRET
    from firmware_protocol.services import compute_key
    from mocks.firmware import BoardIdentity, BoardSpec, python_board
    from mocks.flash import Flash

    class _Still:
        def samples(self, t0: float, dt: float, n: int) -> Any:
            raise AssertionError("no samples in these vectors")

    flash = Flash()
    flash.program(0, _four_point_record())
    fw = python_board(BoardSpec(BoardIdentity(uid=UID, serial="VEC-0001"), DEMO_SECRET, _Still(),  # type: ignore[arg-type]
                       rng=np.random.default_rng(0), flash=flash))
    answers = []
    unlocked = False
    for _name, state, req in segmented_exchanges():
        if state == "unlocked" and not unlocked:
            fw.handle_request(bytes.fromhex("1003"), 1.0)
            seed = fw.handle_request(bytes.fromhex("2701"), 1.0)[0][1][2:]
            fw.handle_request(b"\x27\x02" + compute_key(DEMO_SECRET, UID, seed), 1.0)
            unlocked = True
        answers.append(fw.handle_request(req, 1.0)[0][1])
    return answers


def build_all() -> dict[str, dict[str, Any]]:
    return {
        "estimator.json": estimator_doc(),
        "compensation.json": compensation_doc(),
        "segmented.json": segmented_doc(board_answers()),
        "field_state.json": field_doc(),
        "can_seq.json": can_seq_doc(),
        "link_nak.json": link_doc(),
    }


def dumps(doc: dict[str, Any]) -> str:
    return json.dumps(doc, indent=1, ensure_ascii=False, allow_nan=False) + "\n"


if __name__ == "__main__":
    VECTORS.mkdir(exist_ok=True)
    for name, doc in build_all().items():
        (VECTORS / name).write_text(dumps(doc), encoding="utf-8")
        print(f"wrote {VECTORS / name}")
