"""Part 3: accuracy of the fits, on simulated boards with known truth and on the real recording.

Simulated boards (``mocks.physics``: the fleet's own truth, thermal lag,
self-heating, noise; the reference chamber sweep, 87.5 min, -20 … 85 °C;
the station's 10 Hz stream quantised to the §3 LSBs). For each seed the
same samples go to every method:

(a) ``weighted``  the seed's estimator: the station's windows (4 s, stillness)
                  → merged until the ΔT gate (station/run/binning.py) → the 35-term
                  state → eq. 7/13 (what the board runs);
(b) ``ols_raw``   an ordinary least-squares line per piece on all raw samples;
(c) ``cubic_raw`` one cubic polynomial in temperature on all raw samples
                  (what PX4's and ArduPilot's thermal calibrations fit);
(d) ``hinge``     the continuous hinge fit from the same 35-term state;
(e) ``ols_state`` OLS per piece from the same state (isolates the weighting);
(f) ``weighted_all`` the seed's estimator with the ΔT gate off (every still
                  window a point), isolating what the gate costs;
(g) ``weighted_1w`` the seed's estimator offered one window at a time (no
                  merging: the gate drops the windows in between; the station
                  before station/run/binning.py).

The compensated residual is truth − prediction, evaluated against the known
truth (not against noisy samples) on 200 temperatures evenly spread over the
calibrated range (the accepted points' span less 0.5 °C at each end), per axis; per seed the RMS and the maximum over temperatures and axes;
then the median RMS and the worst maximum over seeds. Truths: piecewise-linear
with the knee at the breakpoint (the model the station fits) and curved (the
same boards plus the mock's curvature, up to 2e-4 dps/°C² and 5e-6 g/°C²).
The floor is the residual RMS an OLS line per piece must show from white noise
alone with these very samples (σ²(1/n + (T − T̄)²/Sxx), averaged over the
grid): no unbiased linear fit of this data can beat it on average.

Real recording (``data/recorded/imu_raw_data.csv``, read in place
through ``mocks.replay``): the two sweeps (cooling 52 → -17.6 °C, then
heating -17.6 → 74 → 34 °C) are split at the coldest sample; each method is
fitted on one and evaluated on the other, both ways, against the held-out
sweep's 30 s window means over the temperatures both sweeps cover. The
recording streams at ~2 Hz, so the station's windows are 10 s there (20
samples; 4 s would hold 8, under ``window.min_samples``).

    python -m bench --only accuracy [--quick]
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from firmware_protocol.estimator import EstimatorBank, EstimatorConfig, Model, SensorFit
from firmware_protocol.messages import SAMPLE_DTYPE, Scales
from mocks.chamber import Profile
from mocks.physics import BoardPhysics, BoardTruth, draw_truth
from station.config import Config
from station.run.binning import GateBinner
from station.run.windows import WindowBuilder

from .common import RECORDING, RESULTS, ROOT, Figure, PartResult, main_part, table

SCALES = Scales()
METHODS = ("weighted", "ols_raw", "cubic_raw", "hinge", "ols_state", "weighted_all", "weighted_1w")
LABELS = {
    "weighted": "(a) seed estimator, 35-term state",
    "ols_raw": "(b) OLS per piece, all raw samples",
    "cubic_raw": "(c) cubic in T, all raw samples",
    "hinge": "(d) hinge, same sums",
    "ols_state": "(e) OLS per piece, same sums",
    "weighted_all": "(f) seed estimator, no ΔT gate",
    "weighted_1w": "(g) seed estimator, one window per point",
}
SENSORS = ("gyro", "accel")
UNITS = {"gyro": "dps", "accel": "g"}
Predict = Callable[[np.ndarray], np.ndarray]


# -- the samples a board sends, quantised as on the wire -----------------------------------


def to_block(t_s: np.ndarray, temp: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    n = t_s.size
    arr = np.zeros(n, dtype=SAMPLE_DTYPE)
    arr["seq"] = np.arange(n) % 65536
    arr["t_us"] = np.round(t_s * 1e6).astype(np.int64) % (1 << 32)
    arr["temp"] = np.clip(np.round(temp / SCALES.temp_lsb), -32767, 32767)
    arr["gyro"] = np.clip(np.round(gyro / SCALES.gyro_lsb), -32767, 32767)
    arr["accel"] = np.clip(np.round(accel / SCALES.accel_lsb), -32767, 32767)
    return arr


def dequantise(block: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (block["temp"] * SCALES.temp_lsb, block["gyro"] * SCALES.gyro_lsb,
            block["accel"] * SCALES.accel_lsb)


# -- the station's path: windows → still points → gate → state ----------------------------


def with_window(cfg: Config, seconds: float) -> Config:
    return dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, duration_s=seconds))


def accepted(points: np.ndarray, est: EstimatorConfig) -> int:
    """How many of these points the ΔT gate lets into the state."""
    return int(EstimatorBank(1, est).update(np.zeros(len(points), np.intp), points[:, 0], points[:, 1:4]).sum())


def station_points(block: np.ndarray, cfg: Config, gravity: np.ndarray, merge: bool = True) -> np.ndarray:
    """(k, 7) candidate points: T, gyro xyz, accel − gravity xyz, as Engine._accept offers them.

    ``merge``: still windows merged until the ΔT gate (GateBinner); False: one window each.
    """
    return _station_points(block, cfg, gravity, merge)[0]


def _station_points(block: np.ndarray, cfg: Config, gravity: np.ndarray, merge: bool) -> tuple[np.ndarray, int]:
    """The points and how many samples went into them."""
    wb = WindowBuilder(cfg, SCALES)
    wins = []
    step = 4096
    for i in range(0, block.size, step):  # the pump feeds blocks; the result does not depend on it
        wins += wb.feed(block[i : i + step])
    est = cfg.estimator
    binner = GateBinner(est.min_dt_c, est.breakpoint_c, merge)
    pts: list[tuple[float, ...]] = []
    used = 0
    for w in wins:
        if not w.still:
            continue
        c = binner.add(w.t_end_us, w.n, w.temperature, w.gyro_mean, np.asarray(w.accel_mean) - gravity,
                       pts[-1][0] if pts else None)
        if c is not None:
            pts.append((c.temperature, *c.gyro, *c.accel))
            used += c.samples
    return np.asarray(pts, dtype=np.float64).reshape(-1, 7), used


def state_fits(points: np.ndarray, est: EstimatorConfig, gate: bool = True) -> dict[str, dict[str, SensorFit]]:
    """Fits of every state model for one board, from its points through EstimatorBank."""
    out: dict[str, dict[str, SensorFit]] = {}
    banks = {s: EstimatorBank(1, est) for s in SENSORS}
    b = np.zeros(points.shape[0], dtype=np.intp)
    banks["gyro"].update(b, points[:, 0], points[:, 1:4], gate=gate)
    banks["accel"].update(b, points[:, 0], points[:, 4:7], gate=gate)
    for name, model in (("weighted", Model.WEIGHTED), ("hinge", Model.HINGE), ("ols_state", Model.OLS)):
        out[name] = {s: banks[s].fit(0, model) for s in SENSORS}
    out["_n"] = {s: banks[s].state[0, [0, 17]].sum() for s in SENSORS}  # type: ignore[dict-item]
    return out


def predictor(fit: SensorFit) -> Predict:
    """SPEC §8.6 without the clamp (evaluation stays inside the calibrated range)."""
    def f(temps: np.ndarray) -> np.ndarray:
        out = np.full((temps.size, 3), np.nan)
        for piece_t in (True, False):
            sel = (temps >= fit.breakpoint) if piece_t else (temps < fit.breakpoint)
            piece = fit.piece_for(fit.breakpoint if piece_t else fit.breakpoint - 1.0)
            if piece is None or piece.slope is None or piece.intercept is None:
                continue
            out[sel] = np.asarray(piece.slope) * temps[sel, None] + np.asarray(piece.intercept)
        return out
    return f


def ols_raw(temp: np.ndarray, y: np.ndarray, bp: float) -> Predict:
    coef = {}
    for hi in (False, True):
        sel = temp >= bp if hi else temp < bp
        coef[hi] = np.polyfit(temp[sel], y[sel], 1)  # (2, 3)

    def f(temps: np.ndarray) -> np.ndarray:
        out = np.empty((temps.size, 3))
        for hi in (False, True):
            sel = temps >= bp if hi else temps < bp
            c = coef[hi]
            out[sel] = c[0] * temps[sel, None] + c[1]
        return out
    return f


def cubic_raw(temp: np.ndarray, y: np.ndarray) -> Predict:
    c = np.polyfit(temp, y, 3)  # (4, 3), polyfit scales internally

    def f(temps: np.ndarray) -> np.ndarray:
        t = temps[:, None]
        return ((c[0] * t + c[1]) * t + c[2]) * t + c[3]
    return f


def ols_floor(temp: np.ndarray, sigma: float, bp: float, grid: np.ndarray) -> float:
    """RMS over the grid of the white-noise error of an OLS line per piece on these samples."""
    var = np.empty(grid.size)
    for hi in (False, True):
        sel = temp >= bp if hi else temp < bp
        g = grid >= bp if hi else grid < bp
        x = temp[sel]
        n = x.size
        sxx = float(np.sum((x - x.mean()) ** 2))
        var[g] = sigma**2 * (1.0 / n + (grid[g] - x.mean()) ** 2 / sxx)
    return float(np.sqrt(var.mean()))


def all_methods(temp: np.ndarray, ys: dict[str, np.ndarray], points: np.ndarray,
                windows: np.ndarray, est: EstimatorConfig) -> dict[str, dict[str, Predict]]:
    """``points``: merged candidates (the station's path); ``windows``: one still window each."""
    fits = state_fits(points, est)
    fits_all = state_fits(windows, est, gate=False)
    fits_1w = state_fits(windows, est)
    out: dict[str, dict[str, Predict]] = {m: {} for m in METHODS}
    for s in SENSORS:
        out["weighted"][s] = predictor(fits["weighted"][s])
        out["hinge"][s] = predictor(fits["hinge"][s])
        out["ols_state"][s] = predictor(fits["ols_state"][s])
        out["weighted_all"][s] = predictor(fits_all["weighted"][s])
        out["weighted_1w"][s] = predictor(fits_1w["weighted"][s])
        out["ols_raw"][s] = ols_raw(temp, ys[s], est.breakpoint)
        out["cubic_raw"][s] = cubic_raw(temp, ys[s])
    return out


# -- simulated boards -------------------------------------------------------------------------


@dataclasses.dataclass
class SimResult:
    rms: dict[str, dict[str, np.ndarray]]  # method -> sensor -> (seeds,)
    mx: dict[str, dict[str, np.ndarray]]
    floor: dict[str, np.ndarray]  # sensor -> (seeds,)
    n_points: np.ndarray
    n_samples: int
    example: dict[str, Any]
    kept: np.ndarray
    """Per seed: the fraction of the samples that went into accepted points."""


def simulate(seeds: int, curved: bool, rate_hz: float = 10.0, master: int = 20260101) -> SimResult:
    profile = Profile.default()
    cfg = Config()
    est = EstimatorConfig()
    gravity = np.array([0.0, 0.0, 1.0])
    dt = 1.0 / rate_hz
    n = int(profile.duration_s * rate_hz)
    rms = {m: {s: np.zeros(seeds) for s in SENSORS} for m in METHODS}
    mx = {m: {s: np.zeros(seeds) for s in SENSORS} for m in METHODS}
    floor = {s: np.zeros(seeds) for s in SENSORS}
    n_points = np.zeros(seeds, dtype=int)
    kept = np.zeros(seeds)
    example: dict[str, Any] = {}
    ss = np.random.SeedSequence(master).spawn(seeds)
    for k in range(seeds):
        truth_ss, phys_ss = ss[k].spawn(2)
        truth: BoardTruth = draw_truth(np.random.default_rng(truth_ss), curved=curved)
        phys = BoardPhysics(truth, profile, np.random.default_rng(phys_ss))
        blk = phys.samples(0.0, dt, n)
        block = to_block(blk.t_s, blk.temp_c, blk.gyro_dps, blk.accel_g)
        temp, gyro, accel = dequantise(block)
        ys = {"gyro": gyro, "accel": accel - gravity}
        pts, used = _station_points(block, cfg, gravity, merge=True)
        preds = all_methods(temp, ys, pts, station_points(block, cfg, gravity, merge=False), est)
        n_points[k] = accepted(pts, est)
        kept[k] = used / block.size
        lo, hi = float(pts[:, 0].min()) + 0.5, float(pts[:, 0].max()) - 0.5
        grid = np.linspace(lo, hi, 200)
        for s in SENSORS:
            true = getattr(truth, s).offset(grid)
            noise = truth.gyro_noise_dps if s == "gyro" else truth.accel_noise_g
            sigma = noise * np.sqrt(rate_hz / 100.0)  # mocks.physics.noise_scale
            floor[s][k] = ols_floor(temp, sigma, est.breakpoint, grid)
            for m in METHODS:
                r = true - preds[m][s](grid)
                rms[m][s][k] = float(np.sqrt(np.mean(r**2)))
                mx[m][s][k] = float(np.max(np.abs(r)))
            if k == 0:
                example[s] = {"grid": grid, "res": {m: true - preds[m][s](grid) for m in METHODS},
                              "raw_t": temp[::25], "raw_res": (ys[s] - getattr(truth, s).offset(temp))[::25]}
    return SimResult(rms, mx, floor, n_points, n, example, kept)


# -- the real recording ----------------------------------------------------------------------


def window_means(t: np.ndarray, temp: np.ndarray, y: np.ndarray, width_s: float) -> tuple[np.ndarray, np.ndarray]:
    idx = np.floor((t - t[0]) / width_s).astype(int)
    counts = np.bincount(idx)
    ok = counts >= max(2, int(0.8 * np.median(counts[counts > 0])))
    tm = np.bincount(idx, temp) / np.maximum(counts, 1)
    ym = np.stack([np.bincount(idx, y[:, j]) / np.maximum(counts, 1) for j in range(3)], axis=1)
    return tm[ok], ym[ok]


def recording() -> dict[str, Any] | None:
    if not RECORDING.exists():
        return None
    from mocks.replay import ReplaySource

    src = ReplaySource(RECORDING)
    dt = 0.5
    n = int(src.duration_s / dt)
    blk = src.samples(0.0, dt, n)
    gravity = np.asarray(src.recommended_gravity)
    cut = int(np.argmin(blk.temp_c))
    top = cut + int(np.argmax(blk.temp_c[cut:]))
    # the two sweeps: cooling to the coldest sample, heating from there to the hottest; the
    # partial cooling tail after it (74 -> 34 °C) belongs to neither
    halves = {"cooling": slice(0, cut + 1), "heating": slice(cut, top + 1)}
    cfg = with_window(Config(), 10.0)
    est = EstimatorConfig()
    out: dict[str, Any] = {"rows": src.n_rows, "n": n, "cut_s": float(blk.t_s[cut]), "top_s": float(blk.t_s[top]),
                           "tail_rows": n - top - 1, "dirs": {}, "gap": {}}
    # Hysteresis: the cooling and the heating curve at the same temperature (30 s means, interpolated).
    # A fit that is a function of T alone, trained on one sweep, is off by this gap on the other.
    means = {}
    for name, sl in halves.items():
        tm, gm = window_means(blk.t_s[sl], blk.temp_c[sl], blk.gyro_dps[sl], 30.0)
        _, am = window_means(blk.t_s[sl], blk.temp_c[sl], blk.accel_g[sl] - gravity, 30.0)
        order = np.argsort(tm)
        means[name] = (tm[order], {"gyro": gm[order], "accel": am[order]})
    lo = max(means["cooling"][0][0], means["heating"][0][0])
    hi = min(means["cooling"][0][-1], means["heating"][0][-1])
    grid = np.linspace(lo, hi, 200)
    for sname in SENSORS:
        gap = np.stack([np.interp(grid, means["heating"][0], means["heating"][1][sname][:, j])
                        - np.interp(grid, means["cooling"][0], means["cooling"][1][sname][:, j]) for j in range(3)], axis=1)
        out["gap"][sname] = float(np.sqrt(np.mean(gap**2)))
    for fit_on, eval_on in (("cooling", "heating"), ("heating", "cooling")):
        a, b = halves[fit_on], halves[eval_on]
        block = to_block(blk.t_s[a], blk.temp_c[a], blk.gyro_dps[a], blk.accel_g[a])
        temp, gyro, accel = dequantise(block)
        ys = {"gyro": gyro, "accel": accel - gravity}
        pts = station_points(block, cfg, gravity)
        if len(pts) < 4:
            out["dirs"][fit_on] = {"error": f"only {len(pts)} still windows"}
            continue
        preds = all_methods(temp, ys, pts, station_points(block, cfg, gravity, merge=False), est)
        lo = max(float(pts[:, 0].min()), float(np.min(blk.temp_c[b])))
        hi = min(float(pts[:, 0].max()), float(np.max(blk.temp_c[b])))
        t_eval, g_eval = window_means(blk.t_s[b], blk.temp_c[b], blk.gyro_dps[b], 30.0)
        _, a_eval = window_means(blk.t_s[b], blk.temp_c[b], blk.accel_g[b] - gravity, 30.0)
        sel = (t_eval >= lo) & (t_eval <= hi)
        d: dict[str, Any] = {"points": accepted(pts, est), "windows": len(pts), "range": (lo, hi), "n_eval": int(sel.sum()), "rms": {}, "max": {},
                             "t_eval": t_eval[sel], "res": {}}
        for s, yv in (("gyro", g_eval[sel]), ("accel", a_eval[sel])):
            d["rms"][s], d["max"][s], d["res"][s] = {}, {}, {}
            for m in METHODS:
                r = yv - preds[m][s](t_eval[sel])
                d["rms"][s][m] = float(np.sqrt(np.mean(r**2)))
                d["max"][s][m] = float(np.max(np.abs(r)))
                d["res"][s][m] = r
        # the noise floor of a 30 s mean: the spread of the held-out raw samples about their window means
        out["dirs"][fit_on] = d
    return out


# -- plots ------------------------------------------------------------------------------------


def plots(pwl: SimResult, cur: SimResult, rec: dict[str, Any] | None, out: Path = RESULTS) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    colors = {"weighted": "C0", "ols_raw": "C1", "cubic_raw": "C2", "hinge": "C3", "ols_state": "C4",
              "weighted_all": "C5", "weighted_1w": "C6"}
    for tag, res in (("pwl", pwl), ("curved", cur)):
        fig, axes = plt.subplots(2, 3, figsize=(16, 8))
        for row, s in enumerate(SENSORS):
            ex = res.example[s]
            for col, group in ((0, ("weighted", "ols_raw", "hinge", "weighted_1w")), (1, ("cubic_raw",))):
                ax = axes[row, col]
                for m in group:
                    ax.plot(ex["grid"], ex["res"][m][:, 0], color=colors[m], label=LABELS[m])
                ax.axvline(25.0, color="0.6", lw=0.8, ls=":")
                ax.axhline(0.0, color="0.3", lw=0.6)
                what = "linear fits" if col == 0 else "cubic (own scale)"
                ax.set_title(f"{s} x, seed 0, {what}: truth − fit", fontsize=9)
                ax.set_xlabel("temperature °C")
                ax.set_ylabel(UNITS[s])
                ax.legend(fontsize=7)
            ax = axes[row, 2]
            data = [res.rms[m][s] for m in METHODS]
            ax.boxplot(data, showfliers=True)
            ax.set_xticks(range(1, len(METHODS) + 1), [m.replace("_", "\n") for m in METHODS], fontsize=7)
            ax.axhline(float(np.median(res.floor[s])), color="k", ls="--", lw=0.8, label="OLS white-noise floor")
            ax.set_yscale("log")
            ax.set_title(f"{s}: residual RMS over {len(res.floor[s])} seeds", fontsize=9)
            ax.set_ylabel(UNITS[s])
            ax.legend(fontsize=7)
        fig.suptitle(f"simulated boards, {'piecewise-linear' if tag == 'pwl' else 'curved'} truth: "
                     "compensated residual on held-out temperatures")
        fig.tight_layout()
        p = out / f"accuracy_{tag}.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        written.append(str(p.relative_to(ROOT)))
    if rec is not None and rec["dirs"]:
        fig, axes = plt.subplots(2, 2, figsize=(12, 8))
        for col, (fit_on, d) in enumerate(rec["dirs"].items()):
            if "error" in d:
                continue
            for row, s in enumerate(SENSORS):
                ax = axes[row, col]
                for m in ("weighted", "ols_raw", "cubic_raw", "hinge"):
                    ax.plot(d["t_eval"], d["res"][s][m][:, 0], ".", ms=3, color=colors[m], label=LABELS[m])
                ax.axvline(25.0, color="0.6", lw=0.8, ls=":")
                ax.axhline(0.0, color="0.3", lw=0.6)
                ax.set_title(f"fit on {fit_on}: {s} x residual on the other sweep", fontsize=9)
                ax.set_xlabel("temperature °C")
                ax.set_ylabel(UNITS[s])
                ax.legend(fontsize=7)
        fig.suptitle("real recording: fit on one sweep, residual on the other (thermal hysteresis included)")
        fig.tight_layout()
        p = out / "accuracy_recording.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        written.append(str(p.relative_to(ROOT)))
    return written


# -- the part ---------------------------------------------------------------------------------


def run(quick: bool = False) -> PartResult:
    t0 = time.perf_counter()
    seeds = 6 if quick else 24
    pwl = simulate(seeds, curved=False)
    cur = simulate(seeds, curved=True)
    rec = recording()
    pngs = plots(pwl, cur, rec, RESULTS / "quick" if quick else RESULTS)

    def med(res: SimResult, m: str, s: str) -> float:
        return float(np.median(res.rms[m][s]))

    figs: list[Figure] = []
    info: list[Figure] = []
    for s in SENSORS:
        a, b = med(pwl, "weighted", s), med(pwl, "ols_raw", s)
        figs.append(Figure(f"accuracy.pwl.{s}.weighted_over_ols_rms", a / b, "x", 1.05, higher_is_better=False,
                           note="(a)/(b), median residual RMS over seeds, piecewise-linear truth"))
        figs.append(Figure(f"accuracy.pwl.{s}.weighted_over_ols_max",
                           float(np.max(pwl.mx["weighted"][s])) / float(np.max(pwl.mx["ols_raw"][s])), "x", 1.05,
                           higher_is_better=False, note="(a)/(b), worst maximum over seeds"))
        info.append(Figure(f"accuracy.pwl.{s}.weighted_rms", a, UNITS[s]))
        info.append(Figure(f"accuracy.pwl.{s}.ols_raw_rms", b, UNITS[s]))
        info.append(Figure(f"accuracy.pwl.{s}.ols_floor_rms", float(np.median(pwl.floor[s])), UNITS[s],
                           note="white-noise floor of an OLS line per piece on all samples"))
        info.append(Figure(f"accuracy.pwl.{s}.weighted_all_over_ols_rms", med(pwl, "weighted_all", s) / b, "x",
                           note="(f)/(b): the seed estimator on every still window (no ΔT gate)"))
        info.append(Figure(f"accuracy.pwl.{s}.weighted_1w_over_ols_rms", med(pwl, "weighted_1w", s) / b, "x",
                           note="(g)/(b): the seed estimator offered one window at a time (no merging)"))
        info.append(Figure(f"accuracy.pwl.{s}.ols_state_over_ols_rms", med(pwl, "ols_state", s) / b, "x",
                           note="(e)/(b): OLS from the same 35-term state"))
        info.append(Figure(f"accuracy.curved.{s}.weighted_over_cubic_rms",
                           med(cur, "weighted", s) / med(cur, "cubic_raw", s), "x",
                           note="(a)/(c) on curved truth"))

    def sim_table(res: SimResult) -> str:
        rows = ["| method | gyro RMS (dps) | gyro max | accel RMS (g) | accel max | gyro RMS / (b) | accel RMS / (b) |",
                "|---|---|---|---|---|---|---|"]
        for m in METHODS:
            g, ac = med(res, m, "gyro"), med(res, m, "accel")
            rows.append(f"| {LABELS[m]} | {g:.2e} | {np.max(res.mx[m]['gyro']):.2e} | {ac:.2e} | "
                        f"{np.max(res.mx[m]['accel']):.2e} | {g / med(res, 'ols_raw', 'gyro'):.2f} | "
                        f"{ac / med(res, 'ols_raw', 'accel'):.2f} |")
        rows.append(f"| white-noise floor (OLS, all samples) | {np.median(res.floor['gyro']):.2e} | | "
                    f"{np.median(res.floor['accel']):.2e} | | {np.median(res.floor['gyro']) / med(res, 'ols_raw', 'gyro'):.2f} | "
                    f"{np.median(res.floor['accel']) / med(res, 'ols_raw', 'accel'):.2f} |")
        return "\n".join(rows) + "\n"

    def wins(res: SimResult, s: str) -> str:
        best = np.argmin(np.stack([res.rms[m][s] for m in METHODS[:4]]), axis=0)
        c = np.bincount(best, minlength=4)
        return ", ".join(f"{METHODS[i]} {int(c[i])}" for i in range(4) if c[i])

    md: list[str] = []
    md.append(f"{seeds} seeds per truth; each board {pwl.n_samples:,} raw samples (10 Hz over the 87.5-min "
              f"reference sweep); the station's path accepted {int(np.median(pwl.n_points))} points per board "
              f"(median; {int(pwl.n_points.min())}–{int(pwl.n_points.max())}). Medians over seeds of the "
              "per-seed residual RMS; *max* = worst over seeds of the per-seed maximum.\n\n")
    md.append(table(figs))
    md.append("\n**Piecewise-linear truth**\n\n" + sim_table(pwl))
    md.append(f"\nLowest RMS per seed among (a)–(d): gyro {wins(pwl, 'gyro')}; accel {wins(pwl, 'accel')}.\n")
    md.append("\n**Curved truth**\n\n" + sim_table(cur))
    md.append(f"\nLowest RMS per seed among (a)–(d): gyro {wins(cur, 'gyro')}; accel {wins(cur, 'accel')}.\n")
    if rec is not None:
        md.append(f"\n**Real recording** ({rec['rows']:,} rows, resampled at 2 Hz by `mocks.replay`): cooling sweep to "
                  f"the coldest sample at {rec['cut_s'] / 60:.1f} min, heating sweep from there to the hottest at "
                  f"{rec['top_s'] / 60:.1f} min; the final partial cooling ({rec['tail_rows']:,} samples) is in neither. "
                  "Residual of the held-out sweep's 30 s means. The thermal hysteresis between the two sweeps — the "
                  "RMS gap between the cooling and the heating curve at equal temperature, which a fit trained on "
                  f"one sweep cannot see — is {rec['gap']['gyro']:.3f} dps (gyro) and {rec['gap']['accel']:.5f} g "
                  "(accel): that, not the choice of fit, is this board's limit.\n\n")
        md.append("| fit on → evaluate on | accepted points | range °C | method | gyro RMS (dps) | gyro max | accel RMS (g) | accel max |\n"
                  "|---|---|---|---|---|---|---|---|\n")
        for fit_on, d in rec["dirs"].items():
            other = "heating" if fit_on == "cooling" else "cooling"
            if "error" in d:
                md.append(f"| {fit_on} → {other} | {d['error']} | | | | | | |\n")
                continue
            for m in METHODS:
                md.append(f"| {fit_on} → {other} | {d['points']} | {d['range'][0]:.1f} … {d['range'][1]:.1f} | {LABELS[m]} | "
                          f"{d['rms']['gyro'][m]:.4f} | {d['max']['gyro'][m]:.4f} | {d['rms']['accel'][m]:.5f} | "
                          f"{d['max']['accel'][m]:.5f} |\n")
            for s in SENSORS:
                info.append(Figure(f"accuracy.recording.{fit_on}.{s}.weighted_rms", d["rms"][s]["weighted"], UNITS[s]))
                info.append(Figure(f"accuracy.recording.{fit_on}.{s}.weighted_over_ols_rms",
                                   d["rms"][s]["weighted"] / d["rms"][s]["ols_raw"], "x"))
                info.append(Figure(f"accuracy.recording.{fit_on}.{s}.weighted_over_cubic_rms",
                                   d["rms"][s]["weighted"] / d["rms"][s]["cubic_raw"], "x"))
    if rec is not None:
        for s in SENSORS:
            info.append(Figure(f"accuracy.recording.{s}.hysteresis_gap_rms", rec["gap"][s], UNITS[s],
                               note="cooling vs heating curve at equal T: the floor for a fit of T alone"))
    md.append("\nFor information:\n\n" + table(info))
    md.append("\nPlots: " + ", ".join(f"`{p}`" for p in pngs) + "\n")
    data = {
        "accepted_points_median": float(np.median(pwl.n_points)),
        "samples_kept_median": float(np.median(pwl.kept)),
        "samples_per_board": pwl.n_samples,
        "samples_per_window": int(Config().window.duration_s * 10),
        "pwl": {m: {s: pwl.rms[m][s].tolist() for s in SENSORS} for m in METHODS},
        "curved": {m: {s: cur.rms[m][s].tolist() for s in SENSORS} for m in METHODS},
        "recording": None if rec is None else {k: {"rms": v.get("rms"), "max": v.get("max")} for k, v in rec["dirs"].items()},
    }
    return PartResult(part="accuracy", title="3. Accuracy study", command="python -m bench --only accuracy" + (" --quick" if quick else ""),
                      figures=figs + info, markdown="".join(md), data=data,
                      elapsed_s=time.perf_counter() - t0, quick=quick)


if __name__ == "__main__":
    main_part(run)
