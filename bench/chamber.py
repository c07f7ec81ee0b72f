"""Part 9: the chamber in the loop — chamber minutes per batch, accuracy, hysteresis.

Simulated boards (``mocks.physics``: drawn truths with their hysteresis, thermal lag,
self-heating, noise; 10 Hz, quantised to the §3 LSBs) run twice per batch size, the same
boards both times:

- **fixed**: the reference sweep (``Profile.default()``, 87.5 min, −20 … 85 °C), the
  chamber time the station spends today whatever the boards need;
- **adaptive**: a ``mocks.chamber.ChamberModel`` (5 °C/min capacity, settle τ 60 s) driven
  by the station's plan (``station/chamber/plan.py``, the defaults: 3 °C/min, extremes from
  ``[completion]``), stepped every 5 s of chamber time; each board's samples go through the
  station's windows and ΔT-gate bins as they arrive, the plan sees each board's points and
  latest temperature, a board stops collecting when the plan says it has what it needs, and
  the chamber time is when the plan is done.

Accuracy on both, per board: the station's fit (the seed estimator from the same points)
against the known truth over the calibrated range (the points' span less 0.5 °C at each
end), RMS over 200 temperatures and the three axes; the median over the boards. The ratio
against OLS per piece on all raw samples the board collected is the same study as
BENCHMARKS §3 (``bench/accuracy.py``), on the adaptive plan's data.

Hysteresis on the replayed real recording (``data/recorded``, ``mocks.replay``): its
samples through the station's windows (10 s: the recording streams at ~2 Hz) and bins, the
points labelled by direction, ``station/run/hysteresis.py`` — against the 0.21 dps that
BENCHMARKS §3 found with 30 s means of the raw samples.

    python -m bench --only chamber [--quick]
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from firmware_protocol.estimator import EstimatorConfig
from mocks.chamber import AirSpec, ChamberModel, Profile, SimClock
from mocks.physics import AirTrack, BoardPhysics, BoardTruth, PhysicsBank, draw_truth
from station.chamber.plan import PlanBoard, PlanConfig, Planner, PlanPhase
from station.config import Config
from station.model import Point
from station.run.binning import GateBinner
from station.run.hysteresis import hysteresis
from station.run.windows import WindowBuilder

from .accuracy import (
    RECORDING,
    SCALES,
    SENSORS,
    _station_points,
    dequantise,
    ols_raw,
    predictor,
    state_fits,
    to_block,
    with_window,
)
from .common import Figure, PartResult, main_part, table

RATE_HZ = 10.0
STEP_S = 5.0
FIXED_MIN = Profile.default().duration_s / 60.0
SIZES = (8, 32, 64)
#: A second adaptive run at the simulated chamber's own capacity.
FAST_RATE = 5.0
#: ... with the setpoint allowed this far ahead of the air (5 °C/min x 60 s settle tau + 3).
FAST_LEAD_C = 8.0


def _nanmedian(xs: list[float]) -> float:
    """Median over the boards that could be fitted (a board without both pieces: NaN)."""
    return float(np.nanmedian(np.asarray(xs, dtype=float))) if xs else float("nan")


def _truths(n: int, master: int) -> list[tuple[BoardTruth, np.random.SeedSequence]]:
    out = []
    for ss in np.random.SeedSequence(master).spawn(n):
        t_ss, p_ss = ss.spawn(2)
        out.append((draw_truth(np.random.default_rng(t_ss), hysteresis=True), p_ss))
    return out


def _accuracy(truth: BoardTruth, pts: np.ndarray, temp: np.ndarray,
              ys: dict[str, np.ndarray], est: EstimatorConfig) -> dict[str, float]:
    """Fit RMS vs truth (station, OLS on raw) over the calibrated range, gyro and accel."""
    if any(((temp >= est.breakpoint) if high else (temp < est.breakpoint)).sum() < 2
           for high in (False, True)) or pts.shape[0] < 4:
        return {f"{m}.{s}": float("nan") for m in ("station", "ols_raw") for s in SENSORS}
    fits = state_fits(pts, est)
    lo, hi = float(pts[:, 0].min()) + 0.5, float(pts[:, 0].max()) - 0.5
    grid = np.linspace(lo, hi, 200)
    out: dict[str, float] = {}
    for s in SENSORS:
        true = getattr(truth, s).offset(grid)
        for name, pred in (("station", predictor(fits["weighted"][s])),
                           ("ols_raw", ols_raw(temp, ys[s], est.breakpoint))):
            r = true - pred(grid)
            out[f"{name}.{s}"] = float(np.sqrt(np.nanmean(r ** 2)))
    return out


def fixed(boards: list[tuple[BoardTruth, np.random.SeedSequence]]) -> dict[str, Any]:
    profile = Profile.default()
    cfg, est = Config(), EstimatorConfig()
    gravity = np.array([0.0, 0.0, 1.0])
    n = int(profile.duration_s * RATE_HZ)
    acc = []
    for truth, ss in boards:
        blk = BoardPhysics(truth, profile, np.random.default_rng(ss)).samples(0.0, 1 / RATE_HZ, n)
        block = to_block(blk.t_s, blk.temp_c, blk.gyro_dps, blk.accel_g)
        temp, gyro, accel = dequantise(block)
        pts, _ = _station_points(block, cfg, gravity, merge=True)
        acc.append(_accuracy(truth, pts, temp, {"gyro": gyro, "accel": accel - gravity}, est))
    return {"minutes": FIXED_MIN, "accuracy": acc}


class _Collect:
    """One board's station path, fed as samples arrive (the pump's Collector, without I/O)."""

    def __init__(self, cfg: Config) -> None:
        self.windows = WindowBuilder(cfg, SCALES)
        est = cfg.estimator
        self.binner = GateBinner(est.min_dt_c, est.breakpoint_c, cfg.window.merge_until_gate)
        self.points: list[tuple[float, ...]] = []
        self.raw: list[np.ndarray] = []
        self.latest: tuple[float, float] | None = None
        self.done = False

    def feed(self, block: np.ndarray, gravity: np.ndarray) -> None:
        self.raw.append(block)
        for w in self.windows.feed(block):
            if not w.still:
                continue
            c = self.binner.add(w.t_end_us, w.n, w.temperature, w.gyro_mean,
                                np.asarray(w.accel_mean) - gravity,
                                self.points[-1][0] if self.points else None)
            if c is not None:
                self.points.append((c.temperature, *c.gyro, *c.accel))
        if self.windows.last_t_us is not None and self.windows.last_temp is not None:
            self.latest = (self.windows.last_t_us / 1e6, float(self.windows.last_temp))


def adaptive(boards: list[tuple[BoardTruth, np.random.SeedSequence]],
             limit_s: float = 4 * 3600.0, rate_c_per_min: float | None = None) -> dict[str, Any]:
    """``rate_c_per_min``: the plan's rate ([chamber] max_rate_c_per_min); None: default."""
    cfg, est = Config(), EstimatorConfig()
    if rate_c_per_min is not None:
        # the lead must cover the chamber's own lag at that rate (rate x settle tau)
        cfg = dataclasses.replace(cfg, chamber=dataclasses.replace(
            cfg.chamber, max_rate_c_per_min=rate_c_per_min, plan_lead_c=FAST_LEAD_C))
    gravity = np.array([0.0, 0.0, 1.0])
    clock = SimClock(manual=True)
    model = ChamberModel(clock, AirSpec(max_rate_c_per_min=5.0, settle_tau_s=60.0,
                                        start_c=23.0, ambient_c=23.0, running=True))
    track = AirTrack(model)
    phys = [BoardPhysics(t, track, np.random.default_rng(ss)) for t, ss in boards]
    bank = PhysicsBank(phys)
    col = [_Collect(cfg) for _ in boards]
    planner = Planner(PlanConfig.from_config(cfg))
    readings: list[list[tuple[float, float]]] = [[] for _ in boards]
    dt = 1.0 / RATE_HZ
    per_step = int(round(STEP_S * RATE_HZ))
    t = 0.0
    k = 0
    setpoints: list[float] = []
    while t < limit_s:
        active = [i for i, c in enumerate(col) if not c.done]
        clock.advance(t + STEP_S - clock.now())
        if active:
            out = bank.samples(active, [k * dt] * len(active), [dt] * len(active),
                               [per_step] * len(active))
            b = out.block
            for j, i in enumerate(active):
                a, e = int(out.starts[j]), int(out.starts[j + 1])
                col[i].feed(to_block(b.t_s[a:e], b.temp_c[a:e], b.gyro_dps[a:e],
                                     b.accel_g[a:e]), gravity)
                latest = col[i].latest
                if latest is not None:
                    readings[i].append(latest)
                    del readings[i][:-200]
        k += per_step
        t += STEP_S
        plan_boards = [PlanBoard(i, not c.done, tuple(p[0] for p in c.points),
                                 tuple(readings[i])) for i, c in enumerate(col)]
        step = planner.step(t, model.air_c(), plan_boards)
        for i in step.done_boards:
            col[i].done = True
        if step.phase == PlanPhase.DONE:
            break
        model.set_setpoint(round(step.setpoint_c, 1))
        setpoints.append(step.setpoint_c)
    acc, hyst = [], []
    for (truth, _), c in zip(boards, col, strict=True):
        block = np.concatenate(c.raw)
        temp, gyro, accel = dequantise(block)
        pts = np.asarray(c.points, dtype=np.float64).reshape(-1, 7)
        acc.append(_accuracy(truth, pts, temp, {"gyro": gyro, "accel": accel - gravity}, est))
        points = [Point(0, i, i, float(p[0]), (p[1], p[2], p[3]), (p[4], p[5], p[6]))
                  for i, p in enumerate(c.points)]
        h = hysteresis(points, "gyro")
        hyst.append((float(np.sqrt(np.mean(np.square(h.rms)))) if h else float("nan"),
                     float(np.sqrt(np.mean(np.square(truth.hysteresis_gyro_dps))))))
    return {"minutes": t / 60.0, "accuracy": acc, "hysteresis": hyst,
            "low_c": min(setpoints), "high_c": max(setpoints), "done": planner.finished}


def recording_hysteresis() -> dict[str, Any] | None:
    """The real recording's hysteresis as the station measures it (its points)."""
    if not RECORDING.exists():
        return None
    from mocks.replay import ReplaySource

    src = ReplaySource(RECORDING)
    dt = 0.5
    blk = src.samples(0.0, dt, int(src.duration_s / dt))
    gravity = np.asarray(src.recommended_gravity)
    cfg = with_window(Config(), 10.0)
    block = to_block(blk.t_s, blk.temp_c, blk.gyro_dps, blk.accel_g)
    pts, _ = _station_points(block, cfg, gravity, merge=True)
    points = [Point(0, i, i, float(p[0]), (p[1], p[2], p[3]), (p[4], p[5], p[6]))
              for i, p in enumerate(pts)]
    out: dict[str, Any] = {"points": len(points)}
    for s in SENSORS:
        h = hysteresis(points, s)
        if h is None:
            return None
        out[s] = {"rms": list(h.rms), "max": list(h.max), "low_c": h.low_c, "high_c": h.high_c,
                  "rms_all_axes": float(np.sqrt(np.mean(np.square(h.rms))))}
    return out


def run(quick: bool = False) -> PartResult:
    t0 = time.perf_counter()
    sizes = (8,) if quick else SIZES
    figures: list[Figure] = []
    data: dict[str, Any] = {"sizes": {}}
    rows = []
    for n in sizes:
        boards = _truths(n, 20261216 + n)
        fx, ad = fixed(boards), adaptive(boards)
        fast = adaptive(boards, rate_c_per_min=FAST_RATE)
        med = {name: {key: _nanmedian([a[key] for a in r["accuracy"]])
                      for key in r["accuracy"][0]}
               for name, r in (("fixed", fx), ("adaptive", ad))}
        ratio_ols = _nanmedian([a["station.gyro"] / a["ols_raw.gyro"] for a in ad["accuracy"]])
        ratio_fixed = med["adaptive"]["station.gyro"] / med["fixed"]["station.gyro"]
        minutes_ratio = ad["minutes"] / fx["minutes"]
        fast_med = _nanmedian([a["station.gyro"] for a in fast["accuracy"]])
        data["sizes"][str(n)] = {"fixed": fx, "adaptive": ad, "median": med,
                                 "ratio_ols_gyro": ratio_ols, "fast": fast,
                                 "fast_gyro_rms": fast_med}
        figures += [
            Figure(f"chamber.{n}.adaptive_minutes", ad["minutes"], "min"),
            Figure(f"chamber.{n}.minutes_vs_fixed", minutes_ratio, "x", 0.5, False,
                   f"fixed profile {fx['minutes']:.1f} min"),
            Figure(f"chamber.{n}.gyro_rms_vs_fixed", ratio_fixed, "x", 1.0, False,
                   "median station-fit RMS vs truth, adaptive / fixed"),
            Figure(f"chamber.{n}.gyro_vs_ols_raw", ratio_ols, "x", 1.10, False,
                   "adaptive plan: station fit / OLS on all raw samples"),
            Figure(f"chamber.{n}.minutes_vs_fixed_at_{FAST_RATE:g}cpm", fast["minutes"] / FIXED_MIN,
                   "x", 0.5, False, f"[chamber] max_rate_c_per_min = {FAST_RATE:g}, "
                   f"plan_lead_c = {FAST_LEAD_C:g}"),
            Figure(f"chamber.{n}.gyro_rms_vs_fixed_at_{FAST_RATE:g}cpm",
                   fast_med / med["fixed"]["station.gyro"], "x", 1.0, False),
        ]
        rows.append((n, fx["minutes"], f"{ad['minutes']:.1f} ({fast['minutes']:.1f})", med["fixed"]["station.gyro"],
                     med["adaptive"]["station.gyro"], med["fixed"]["station.accel"],
                     med["adaptive"]["station.accel"], ratio_ols,
                     _nanmedian([a["station.accel"] / a["ols_raw.accel"]
                                 for a in ad["accuracy"]])))
    rec = recording_hysteresis()
    if rec is not None:
        figures.append(Figure("chamber.recording.hysteresis_gyro_rms", rec["gyro"]["rms_all_axes"],
                              "dps", note="BENCHMARKS §3: 0.21 dps (30 s means of raw samples)"))
        figures.append(Figure("chamber.recording.hysteresis_gyro_max", max(rec["gyro"]["max"]),
                              "dps"))
        data["recording"] = rec
    n0 = str(sizes[0])
    hyst = data["sizes"][n0]["adaptive"]["hysteresis"]
    md = [
        f"Adaptive at the default 3 °C/min (in brackets: at {FAST_RATE:g} °C/min, the mock "
        "chamber's capacity, `[chamber] max_rate_c_per_min = 5`, `plan_lead_c = 8`).",
        "",
        "| boards | fixed min | adaptive min | gyro RMS fixed | gyro RMS adaptive | accel RMS fixed "
        "| accel RMS adaptive | gyro / OLS raw | accel / OLS raw |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    md += [f"| {r[0]} | {r[1]:.1f} | {r[2]} | {r[3]:.2e} | {r[4]:.2e} | {r[5]:.2e} | "
           f"{r[6]:.2e} | {r[7]:.3f} | {r[8]:.3f} |" for r in rows]
    md += ["", f"Mock hysteresis measured on the {n0}-board adaptive run (RMS over axes, "
           "measured / drawn truth): " + ", ".join(f"{m:.3f}/{t:.3f}" for m, t in hyst[:8])
           + " dps.", ""]
    if rec is not None:
        g = rec["gyro"]
        md.append(f"Real recording: {rec['points']} points, gyro hysteresis per axis RMS "
                  + ", ".join(f"{v:.3f}" for v in g["rms"]) + " dps (all axes "
                  f"{g['rms_all_axes']:.3f}), max " + ", ".join(f"{v:.3f}" for v in g["max"])
                  + f" dps over {g['low_c']:.1f} … {g['high_c']:.1f} °C; accel RMS "
                  + ", ".join(f"{v:.4f}" for v in rec["accel"]["rms"]) + " g.")
    md += ["", table(figures)]
    return PartResult("chamber", "9. Chamber in the loop",
                      "python -m bench --only chamber", figures, "\n".join(md), data,
                      elapsed_s=time.perf_counter() - t0, quick=quick)


if __name__ == "__main__":
    main_part(run)
