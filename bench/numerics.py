"""Stored-state error study: which scalar type and x origin the NVM layout uses (SPEC §11).

The board keeps its 35 running terms for its whole life and refits from them.
What matters is therefore not the solve but the state: how far the slope read
from the stored terms, accumulated in the board's arithmetic, drifts from an
exact fit over the very same points with the very same decay weights. SPEC
asks for <= 1e-4 relative slope error in two scenarios:

factory  one sweep -20 .. 85 °C through the 1 °C ΔT gate, gyro offsets with
         5-90 mdps/°C slopes (dps units), a different slope per piece, noise.
field    the factory state, then a board that keeps updating near one
         temperature (30 ± 3 °C) for >= 20,000 accepted points, so the cap
         (3000) and the 0.9 decay fire dozens of times on the high piece.

Alternatives: float32 / float64 terms, x raw (°C) / centred at the breakpoint.
Each seed is one simulated board; each alternative is one EstimatorBank with a
row per seed, so every alternative runs through the production code path.

Reference per board and piece: the points that board actually accepted (its own
gate, in its own arithmetic), weighted by decay^k where k counts the decays that
board's piece performed at or after the point (with the board's own decay
constant, i.e. float32(0.9) on a float32 board), and solved in np.longdouble
about the weighted mean, where the seed's closed form is well conditioned.

    python -m bench.numerics                 # one line per figure: name value target ratio
    python -m bench.numerics --markdown      # the SPEC §11 table
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import dataclass

import numpy as np

from firmware_protocol.estimator import PIECE_LEN, EstimatorBank, EstimatorConfig

TARGET = 1e-4  # SPEC §11: relative slope error from the stored state

ALTERNATIVES: dict[str, EstimatorConfig] = {
    "f32_raw": EstimatorConfig(dtype=np.float32, centred=False),
    "f32_centred": EstimatorConfig(dtype=np.float32, centred=True, t_ref=25.0),
    "f64_raw": EstimatorConfig(dtype=np.float64, centred=False),
    "f64_centred": EstimatorConfig(dtype=np.float64, centred=True, t_ref=25.0),
}


@dataclass(frozen=True)
class Truth:
    """Per-board gyro offset model: continuous piecewise-linear with a knee at 25 °C."""

    slope_low: np.ndarray  # (B, 3) dps/°C
    slope_high: np.ndarray  # (B, 3)
    bias25: np.ndarray  # (B, 3) dps at 25 °C
    noise: float  # dps, std of a still-window mean

    def offsets(self, temps: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(S, B) temperatures -> (S, B, 3) measured offsets."""
        u = (temps - 25.0)[..., None]
        slope = np.where(u < 0, self.slope_low, self.slope_high)
        return self.bias25 + slope * u + rng.normal(0.0, self.noise, u.shape[:-1] + (3,))


def make_truth(rng: np.random.Generator, n: int) -> Truth:
    mag = rng.uniform(0.005, 0.090, (n, 3))  # 5 .. 90 mdps/°C
    sign = rng.choice([-1.0, 1.0], (n, 3))
    low = mag * sign
    high = low * rng.uniform(0.6, 1.4, (n, 3))
    bias = rng.uniform(-1.0, 1.0, (n, 3))  # zero-rate offset at 25 °C
    return Truth(low, high, bias, noise=0.005)


def factory_temps(rng: np.random.Generator, n: int) -> np.ndarray:
    """(S, B) candidate window temperatures of one upward sweep -20 -> 85 °C.

    A window closes every 0.2-0.4 °C of ramp; the 1 °C gate keeps about one in
    three, i.e. ~105 accepted points split 45 / 60 between the pieces.
    """
    steps = rng.uniform(0.2, 0.4, (400, n))
    t = -20.0 + np.cumsum(steps, axis=0) - steps[0]
    t = t + rng.normal(0.0, 0.03, t.shape)
    keep = int(np.max(np.argmax(t >= 85.0, axis=0))) + 1
    return np.clip(t[:keep], -20.0, 85.0)


def field_temps(rng: np.random.Generator, n: int, steps: int) -> np.ndarray:
    """(S, B) field temperatures swinging 27 .. 33 °C with an irregular phase."""
    phase = np.cumsum(rng.uniform(0.6, 1.6, (steps, n)), axis=0) + rng.uniform(0, 6.3, n)
    return 30.0 + 3.0 * np.sin(phase) + rng.normal(0.0, 0.1, (steps, n))


@dataclass
class Log:
    """What each board did with each candidate: accepted, which piece, and whether it decayed."""

    temps: list[np.ndarray]
    offsets: list[np.ndarray]
    accepted: list[np.ndarray]
    piece: list[np.ndarray]
    decayed: list[np.ndarray]

    @classmethod
    def empty(cls) -> Log:
        return cls([], [], [], [], [])


def run(bank: EstimatorBank, temps: np.ndarray, offsets: np.ndarray, log: Log) -> None:
    """Feed (S, B) candidates to the bank, one step per call (every board once per call)."""
    boards = np.arange(bank.n_boards)
    n_cols = [0, PIECE_LEN]
    bp = bank.config.dtype(bank.config.breakpoint)
    for s in range(temps.shape[0]):
        n_before = bank.state[:, n_cols].copy()
        acc = bank.update(boards, temps[s], offsets[s])
        n_after = bank.state[:, n_cols]
        piece = (temps[s].astype(bank.config.dtype) >= bp).astype(np.intp)
        # A decay is the only way N can go down (N_after = 0.9 * (N_before + 1) < N_before).
        dec = (n_after < n_before)[boards, piece] & acc
        log.temps.append(temps[s])
        log.offsets.append(offsets[s])
        log.accepted.append(acc)
        log.piece.append(piece)
        log.decayed.append(dec)


def reference_slopes(
    log: Log, decay: float, n_boards: int
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """(B, 2, 3) slopes of the exactly weighted seed fit over the accepted points.

    Also returns the (B, 2) weighted counts Σw, which must equal the boards' N:
    that proves the decay bookkeeping of the reference matches the board's.
    """
    T = np.array(log.temps)  # (S, B)
    Y = np.array(log.offsets)  # (S, B, 3)
    A = np.array(log.accepted)
    P = np.array(log.piece)
    K = np.array(log.decayed)
    out = np.full((n_boards, 2, 3), np.nan)
    counts = np.zeros((n_boards, 2))
    stats = {"accepted_min": 10**9, "decays_max_piece_min": 10**9}
    ld = np.longdouble
    for b in range(n_boards):
        stats["accepted_min"] = min(stats["accepted_min"], int(A[:, b].sum()))
        decays_per_piece = []
        for p in (0, 1):
            sel = A[:, b] & (P[:, b] == p)
            if sel.sum() < 2:
                continue
            k = K[sel, b].astype(np.int64)
            # decays at or after each point (the decay fires after the point is added)
            after = np.cumsum(k[::-1])[::-1]
            decays_per_piece.append(int(k.sum()))
            w = np.power(ld(decay), after.astype(ld))
            x = T[sel, b].astype(ld)
            y = Y[sel, b].astype(ld)
            wsum = w.sum()
            counts[b, p] = float(wsum)
            u = x - (w * x).sum() / wsum  # the pairwise forms are shift-invariant in x and y
            v = y - (w[:, None] * y).sum(axis=0) / wsum
            s1, s2, s3, s4 = ((w * u**j).sum() for j in (1, 2, 3, 4))
            wv = w[:, None] * v
            sy = wv.sum(axis=0)
            sxy = (wv * u[:, None]).sum(axis=0)
            sx2y = (wv * (u**2)[:, None]).sum(axis=0)
            sx3y = (wv * (u**3)[:, None]).sum(axis=0)
            d = wsum * s4 - 4 * s1 * s3 + 3 * s2 * s2
            num = wsum * sx3y - 3 * s1 * sx2y + 3 * s2 * sxy - s3 * sy
            out[b, p] = np.asarray(num / d, dtype=np.float64)
        if decays_per_piece:
            stats["decays_max_piece_min"] = min(
                stats["decays_max_piece_min"], max(decays_per_piece)
            )
    return out, counts, stats


def worst_rel_error(bank: EstimatorBank, ref: np.ndarray) -> np.ndarray:
    """(B,) worst relative slope error over pieces and axes; inf where a piece is unsolvable."""
    fit = bank.fit_all()
    got = fit["slope"]
    have_ref = np.isfinite(ref)
    err = np.abs(got - ref) / np.abs(ref)
    err = np.where(have_ref & ~np.isfinite(got), np.inf, err)  # lost a piece the reference has
    err = np.where(have_ref, err, 0.0)
    return np.asarray(err.reshape(err.shape[0], -1).max(axis=1))


def check_counts(name: str, bank: EstimatorBank, counts: np.ndarray) -> None:
    """Refuse to report if the reference weights do not reproduce the boards' N."""
    n = bank.state[:, [0, PIECE_LEN]].astype(np.float64)
    if not np.allclose(n, counts, rtol=1e-5, atol=0.0):
        raise RuntimeError(f"{name}: reference decay weights disagree with the stored N")


Results = dict[str, dict[str, np.ndarray]]
Info = dict[str, dict[str, int]]


def study(seeds: int, field_steps: int, seed: int = 20240611) -> tuple[Results, Info]:
    """Worst relative slope error per seed, per alternative and scenario, plus run statistics."""
    rng = np.random.default_rng(seed)
    truth = make_truth(rng, seeds)
    ft = factory_temps(rng, seeds)
    fy = truth.offsets(ft, rng)
    lt = field_temps(rng, seeds, field_steps)
    ly = truth.offsets(lt, rng)

    results: Results = {}
    info: Info = {}
    for name, cfg in ALTERNATIVES.items():
        bank = EstimatorBank(seeds, cfg)
        log = Log.empty()
        decay = float(cfg.dtype(cfg.decay))
        run(bank, ft, fy, log)
        ref, counts, st_f = reference_slopes(log, decay, seeds)
        check_counts(name, bank, counts)
        factory = worst_rel_error(bank, ref)
        run(bank, lt, ly, log)
        ref, counts, st_l = reference_slopes(log, decay, seeds)
        check_counts(name, bank, counts)
        field = worst_rel_error(bank, ref)
        results[name] = {"factory": factory, "field": field}
        info[name] = {
            "factory_accepted_min": st_f["accepted_min"],
            "field_accepted_min": st_l["accepted_min"] - st_f["accepted_min"],
            "field_decays_min": st_l["decays_max_piece_min"],
        }
    return results, info


def fmt(v: float) -> str:
    return "inf" if not np.isfinite(v) else f"{v:.2e}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=8, help="simulated boards (seeds), default 8")
    ap.add_argument(
        "--field-steps", type=int, default=28000, help="field candidate windows per board"
    )
    ap.add_argument("--seed", type=int, default=20240611, help="master RNG seed")
    ap.add_argument("--markdown", action="store_true", help="print the SPEC §11 table")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    res, info = study(args.seeds, args.field_steps, args.seed)
    elapsed = time.perf_counter() - t0

    rows = []
    for name, sc in res.items():
        for scen in ("factory", "field"):
            e = sc[scen]
            rows.append((f"numerics.{scen}.{name}.median", float(np.median(e))))
            rows.append((f"numerics.{scen}.{name}.max", float(np.max(e))))
    for key, value in rows:
        print(f"{key} {fmt(value)} {TARGET:.0e} {fmt(value / TARGET)}")

    if args.markdown:
        accepted = min(i["field_accepted_min"] for i in info.values())
        decays = min(i["field_decays_min"] for i in info.values())
        fac = min(i["factory_accepted_min"] for i in info.values())
        print()
        print(
            "| layout | factory median | factory max | field median | field max "
            "| max / target | meets 1e-4 |"
        )
        print("|---|---|---|---|---|---|---|")
        for name, sc in res.items():
            worst = max(float(np.max(sc["factory"])), float(np.max(sc["field"])))
            ok = "yes" if worst <= TARGET else "**no**"
            print(
                f"| `{name}` | {fmt(float(np.median(sc['factory'])))} "
                f"| {fmt(float(np.max(sc['factory'])))} "
                f"| {fmt(float(np.median(sc['field'])))} | {fmt(float(np.max(sc['field'])))} "
                f"| {fmt(worst / TARGET)} | {ok} |"
            )
        print()
        print(
            f"{args.seeds} seeds (boards); factory >= {fac} accepted points per board; "
            f"field >= {accepted} further accepted points per board, >= {decays} decays of "
            f"the high piece. Command: `python -m bench.numerics --markdown"
            + (f" --seeds {args.seeds}" if args.seeds != 8 else "")
            + (f" --field-steps {args.field_steps}" if args.field_steps != 28000 else "")
            + (f" --seed {args.seed}" if args.seed != 20240611 else "")
            + "`."
        )
        print(
            f"Machine: nproc {os.cpu_count()}, Python {platform.python_version()}, "
            f"numpy {np.__version__}, {platform.machine()}; run time {elapsed:.1f} s."
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
