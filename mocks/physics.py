"""Sensor physics of one simulated IMU board held still in a fixture inside the chamber.

What a board reports is built from a *truth* that tests know exactly:

- a piecewise-linear offset per axis with its knee at the estimator's breakpoint (the
  shape the station fits), optionally with a small curvature so a fit is not trivially
  perfect;
- a die temperature that follows the chamber air with a first-order lag plus
  self-heating, so the station sees hysteresis between cooling and heating just like the
  real recording in ``data/recorded`` shows;
- white noise given as a per-sample standard deviation at 100 Hz and scaled with the
  sample rate as a constant noise density would be, so a window of a given *duration*
  has the same noise on its mean at any rate;
- optional bumps (somebody knocks the fixture) as a Poisson process, so the station's
  stillness test has something to reject; ``SampleBlock.moving`` tells tests where they
  were.

Everything random comes from the ``numpy.random.Generator`` handed in, so a seed
reproduces a board exactly. A simulated board (``mocks.board``) pulls blocks from
any :class:`SampleSource`, quantises them with the board's scales (SPEC §3) and frames them.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from .chamber import ChamberModel, Profile
from .errors import ConfigError, UsageError

__all__ = [
    "NOISE_REFERENCE_HZ",
    "BUMP_GYRO_DPS",
    "BUMP_ACCEL_G",
    "BUMP_FREQ_HZ",
    "Vec3",
    "SensorTruth",
    "BoardTruth",
    "SampleBlock",
    "SampleSource",
    "BoardPhysics",
    "AirTrack",
    "BankBlock",
    "PhysicsBank",
    "draw_truth",
    "noise_scale",
    "check_block_args",
]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Vec3 = tuple[float, float, float]

#: Sample rate at which the noise parameters of :class:`BoardTruth` are stated.
NOISE_REFERENCE_HZ = 100.0
#: Range of the per-axis amplitude of the angular-rate oscillation during a bump, dps.
BUMP_GYRO_DPS = (5.0, 50.0)
#: Range of the per-axis amplitude of the acceleration oscillation during a bump, g.
BUMP_ACCEL_G = (0.05, 0.5)
#: Range of the oscillation frequency of a bump, Hz (a hand-shaken fixture).
BUMP_FREQ_HZ = (0.5, 3.0)

# draw_truth ranges (documented in docs/mocks.md).
_GYRO_SLOPE_DPS_PER_C = (0.005, 0.090)
_GYRO_AT_KNOT_DPS = 1.0
_ACCEL_SLOPE_G_PER_C = (0.0005, 0.002)
_ACCEL_AT_KNOT_G = 0.030
_GYRO_CURVATURE = 2e-4
_ACCEL_CURVATURE = 5e-6
_OUT_OF_LIMITS_SLOPE_DPS_PER_C = 0.3
#: Range of a board's drawn hysteresis (heating minus cooling gap at full rate), per axis.
_HYSTERESIS_GYRO_DPS = (0.002, 0.02)
_HYSTERESIS_ACCEL_G = (0.0001, 0.0005)
#: accel gap per gyro gap when --faults INDEX:hysteresis=VALUE forces a board's.
HYSTERESIS_ACCEL_PER_GYRO = 0.025
#: Normals a board draws ahead at a time (7 per sample: 1,024 samples).
_NOISE_CHUNK = 7 * 1024


def _vec3(value: Sequence[float] | npt.ArrayLike, name: str) -> Vec3:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be three finite numbers, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _nonneg(value: float, name: str) -> None:
    if not (math.isfinite(value) and value >= 0):
        raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")


def noise_scale(dt_s: float) -> float:
    """Factor on the 100 Hz per-sample noise at sample interval ``dt_s``.

    A MEMS sensor's digital filter follows its output data rate, so white noise of constant
    density gives a per-sample standard deviation proportional to sqrt(rate). Scaling this
    way keeps the noise of a window *mean* a function of the window's duration only.
    """
    return math.sqrt((1.0 / dt_s) / NOISE_REFERENCE_HZ)


def _offset(d: FloatArray, at_knot: FloatArray, low: FloatArray, high: FloatArray,
            curvature: FloatArray) -> FloatArray:
    """The offset model at ``d`` °C from the knee; parameters broadcast against ``d``.

    One formula for one board (:meth:`SensorTruth.offset`) and for a fleet's boards at once
    (:class:`PhysicsBank`, parameters gathered per sample), so both give the same numbers.
    """
    slope = np.where(d < 0.0, low, high)
    return np.asarray(at_knot + slope * d + curvature * d * d, dtype=np.float64)


@dataclass(frozen=True)
class SensorTruth:
    """The true offset of one 3-axis sensor as a function of its die temperature.

    offset(T) = at_knot + slope·(T − knot_c) + curvature·(T − knot_c)², with ``slope_low``
    below the knot and ``slope_high`` at and above it (the high piece owns the knot, as in
    SPEC §8.2; the curve is continuous there anyway). Units: dps for a gyro, g for an
    accelerometer; slopes per °C, curvature per °C².
    """

    knot_c: float
    at_knot: Vec3
    slope_low: Vec3
    slope_high: Vec3
    curvature: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not isinstance(self.knot_c, int | float | np.floating) or not math.isfinite(self.knot_c):
            raise ConfigError(f"knot_c must be finite, got {self.knot_c!r}")
        object.__setattr__(self, "knot_c", float(self.knot_c))
        for name in ("at_knot", "slope_low", "slope_high", "curvature"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))

    def offset(self, temp_c: npt.ArrayLike) -> FloatArray:
        """True offset at ``temp_c`` (any shape) as an array of shape ``temp_c.shape + (3,)``."""
        d = np.asarray(temp_c, dtype=np.float64)[..., None] - self.knot_c
        return _offset(d, np.asarray(self.at_knot), np.asarray(self.slope_low),
                       np.asarray(self.slope_high), np.asarray(self.curvature))

    def line(self, piece: Literal["low", "high"]) -> tuple[Vec3, Vec3]:
        """(slope, intercept) of one piece's linear part, intercept being the value at 0 °C.

        That is how the station reports a fit (SPEC §8.5: intercept − slope·t_ref), so tests
        compare like with like. Curvature is not part of the line.
        """
        slope = self.slope_low if piece == "low" else self.slope_high
        intercept = tuple(a - s * self.knot_c for a, s in zip(self.at_knot, slope, strict=True))
        return slope, (intercept[0], intercept[1], intercept[2])

    def to_dict(self, unit: str) -> dict[str, Any]:
        """JSON-friendly form; ``unit`` labels the offsets ("dps" or "g")."""
        out: dict[str, Any] = {
            "unit": unit,
            "knot_c": self.knot_c,
            "at_knot": list(self.at_knot),
            "curvature": list(self.curvature),
        }
        pieces: tuple[Literal["low", "high"], ...] = ("low", "high")
        for piece in pieces:
            slope, intercept = self.line(piece)
            out[piece] = {"slope": list(slope), "intercept": list(intercept)}
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SensorTruth:
        """Inverse of :meth:`to_dict` (the intercepts are redundant and not read)."""
        return cls(
            knot_c=float(d["knot_c"]),
            at_knot=_vec3(d["at_knot"], "at_knot"),
            slope_low=_vec3(d["low"]["slope"], "low.slope"),
            slope_high=_vec3(d["high"]["slope"], "high.slope"),
            curvature=_vec3(d.get("curvature", (0.0, 0.0, 0.0)), "curvature"),
        )


@dataclass(frozen=True)
class BoardTruth:
    """Everything that makes one simulated board what it is; the answer key for tests.

    Noise values are per-sample standard deviations at :data:`NOISE_REFERENCE_HZ` (100 Hz);
    see :func:`noise_scale` for other rates. ``gravity`` is the unit vector (in g) the
    fixture puts on the board; the station must be told the same vector.
    """

    gyro: SensorTruth
    accel: SensorTruth
    gravity: Vec3 = (0.0, 0.0, 1.0)
    gyro_noise_dps: float = 0.05
    accel_noise_g: float = 0.002
    temp_noise_c: float = 0.02
    temp_quant_c: float = 0.01
    thermal_tau_s: float = 120.0
    self_heating_c: float = 1.5
    bump_rate_per_h: float = 0.0
    bump_duration_s: float = 2.0
    hysteresis_gyro_dps: Vec3 = (0.0, 0.0, 0.0)
    """Heating minus cooling gyro offset at equal temperature, per axis, once the die moves
    faster than ``hysteresis_rate_c_per_min`` (a MEMS package's stress lags its
    temperature); offset += gap / 2 x tanh(rate / hysteresis_rate_c_per_min)."""
    hysteresis_accel_g: Vec3 = (0.0, 0.0, 0.0)
    hysteresis_rate_c_per_min: float = 0.5

    def __post_init__(self) -> None:
        for name in ("hysteresis_gyro_dps", "hysteresis_accel_g"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        if not (math.isfinite(self.hysteresis_rate_c_per_min)
                and self.hysteresis_rate_c_per_min > 0):
            raise ConfigError("hysteresis_rate_c_per_min must be > 0")
        if not isinstance(self.gyro, SensorTruth) or not isinstance(self.accel, SensorTruth):
            raise ConfigError("gyro and accel must be SensorTruth objects")
        g = _vec3(self.gravity, "gravity")
        norm = math.sqrt(sum(c * c for c in g))
        if abs(norm - 1.0) > 1e-3:
            raise ConfigError(f"gravity must be a unit vector in g, got {g!r} (|g| = {norm:.4f})")
        object.__setattr__(self, "gravity", g)
        for name in ("gyro_noise_dps", "accel_noise_g", "temp_noise_c", "temp_quant_c",
                     "thermal_tau_s", "bump_rate_per_h", "self_heating_c", "bump_duration_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
                raise ConfigError(f"{name} must be a number, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("gyro_noise_dps", "accel_noise_g", "temp_noise_c", "temp_quant_c",
                     "thermal_tau_s", "bump_rate_per_h"):
            _nonneg(getattr(self, name), name)
        if not math.isfinite(self.self_heating_c):
            raise ConfigError(f"self_heating_c must be finite, got {self.self_heating_c!r}")
        if not (math.isfinite(self.bump_duration_s) and self.bump_duration_s > 0):
            raise ConfigError(f"bump_duration_s must be > 0, got {self.bump_duration_s!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly record of the truth, with per-piece slope/intercept as the station reports."""
        return {
            "gyro": self.gyro.to_dict("dps"),
            "accel": self.accel.to_dict("g"),
            "gravity": list(self.gravity),
            "gyro_noise_dps": self.gyro_noise_dps,
            "accel_noise_g": self.accel_noise_g,
            "temp_noise_c": self.temp_noise_c,
            "temp_quant_c": self.temp_quant_c,
            "thermal_tau_s": self.thermal_tau_s,
            "self_heating_c": self.self_heating_c,
            "bump_rate_per_h": self.bump_rate_per_h,
            "bump_duration_s": self.bump_duration_s,
            "noise_reference_hz": NOISE_REFERENCE_HZ,
            # only a board that has some: a record of a board without is what it always was
            **({"hysteresis_gyro_dps": list(self.hysteresis_gyro_dps),
                "hysteresis_accel_g": list(self.hysteresis_accel_g),
                "hysteresis_rate_c_per_min": self.hysteresis_rate_c_per_min}
               if any(self.hysteresis_gyro_dps) or any(self.hysteresis_accel_g) else {}),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BoardTruth:
        """Inverse of :meth:`to_dict`, so a record can rebuild the board it describes."""
        scalars = {k: float(d[k]) for k in (
            "gyro_noise_dps", "accel_noise_g", "temp_noise_c", "temp_quant_c", "thermal_tau_s",
            "self_heating_c", "bump_rate_per_h", "bump_duration_s") if k in d}
        return cls(
            gyro=SensorTruth.from_dict(d["gyro"]),
            accel=SensorTruth.from_dict(d["accel"]),
            gravity=_vec3(d.get("gravity", (0.0, 0.0, 1.0)), "gravity"),
            hysteresis_gyro_dps=_vec3(d.get("hysteresis_gyro_dps", (0.0, 0.0, 0.0)), "h"),
            hysteresis_accel_g=_vec3(d.get("hysteresis_accel_g", (0.0, 0.0, 0.0)), "h"),
            hysteresis_rate_c_per_min=float(d.get("hysteresis_rate_c_per_min", 0.5)),
            **scalars,
        )

    def with_hysteresis(self, gyro_dps: float) -> BoardTruth:
        """This board with its hysteresis forced to ``gyro_dps`` on every axis (the signs of
        its own), accel in proportion (:data:`HYSTERESIS_ACCEL_PER_GYRO`)."""
        def signs(v: Vec3) -> FloatArray:
            return np.where(np.asarray(v) < 0, -1.0, 1.0)

        g = signs(self.hysteresis_gyro_dps) * gyro_dps
        a = signs(self.hysteresis_accel_g) * gyro_dps * HYSTERESIS_ACCEL_PER_GYRO
        return replace(self, hysteresis_gyro_dps=_vec3(g, "h"), hysteresis_accel_g=_vec3(a, "h"))


def draw_truth(
    rng: np.random.Generator,
    *,
    curved: bool = False,
    gravity: Sequence[float] = (0.0, 0.0, 1.0),
    bump_rate_per_h: float = 0.0,
    out_of_limits: bool = False,
    knot_c: float = 25.0,
    hysteresis: bool = False,
) -> BoardTruth:
    """A plausible board: magnitudes from the design brief, signs and values random.

    Gyro: slope magnitude 5-90 mdps/°C per axis and piece, offset at the knot within
    ±1 dps. Accel: slope 0.5-2 mg/°C, offset at the knot within ±30 mg. The knot sits at
    the estimator's default breakpoint (25 °C) unless ``knot_c`` moves it. ``curved`` adds
    curvature up to ±2e-4 dps/°C² (gyro) and ±5e-6 g/°C² (accel). ``out_of_limits`` makes
    one gyro slope (random axis and piece) ±0.3 dps/°C so a test can build a FAIL board.
    ``hysteresis`` gives the board the hysteresis it draws (0.002-0.02 dps per gyro axis,
    0.1-0.5 mg per accel axis); without it the board has none, as before it existed.

    The same random numbers are drawn whatever the flags, so a seed gives the same board
    with and without curvature or the bad slope: a test can compare the two.
    """
    def signed(lo: float, hi: float, size: int) -> FloatArray:
        mag = rng.uniform(lo, hi, size)
        sign = np.where(rng.random(size) < 0.5, -1.0, 1.0)
        return np.asarray(mag * sign, dtype=np.float64)

    g_at = rng.uniform(-_GYRO_AT_KNOT_DPS, _GYRO_AT_KNOT_DPS, 3)
    g_low = signed(*_GYRO_SLOPE_DPS_PER_C, 3)
    g_high = signed(*_GYRO_SLOPE_DPS_PER_C, 3)
    a_at = rng.uniform(-_ACCEL_AT_KNOT_G, _ACCEL_AT_KNOT_G, 3)
    a_low = signed(*_ACCEL_SLOPE_G_PER_C, 3)
    a_high = signed(*_ACCEL_SLOPE_G_PER_C, 3)
    g_curv = rng.uniform(-_GYRO_CURVATURE, _GYRO_CURVATURE, 3)
    a_curv = rng.uniform(-_ACCEL_CURVATURE, _ACCEL_CURVATURE, 3)
    bad_axis = int(rng.integers(0, 3))
    bad_high = bool(rng.random() < 0.5)
    bad_sign = 1.0 if rng.random() < 0.5 else -1.0

    # drawn last, so a seed's other numbers are what they were before boards had hysteresis
    h_gyro = signed(*_HYSTERESIS_GYRO_DPS, 3)
    h_accel = signed(*_HYSTERESIS_ACCEL_G, 3)

    if out_of_limits:
        (g_high if bad_high else g_low)[bad_axis] = bad_sign * _OUT_OF_LIMITS_SLOPE_DPS_PER_C
    zero = np.zeros(3)
    return BoardTruth(
        gyro=SensorTruth(knot_c, _vec3(g_at, "at_knot"), _vec3(g_low, "slope_low"),
                         _vec3(g_high, "slope_high"), _vec3(g_curv if curved else zero, "c")),
        accel=SensorTruth(knot_c, _vec3(a_at, "at_knot"), _vec3(a_low, "slope_low"),
                          _vec3(a_high, "slope_high"), _vec3(a_curv if curved else zero, "c")),
        gravity=_vec3(gravity, "gravity"),
        bump_rate_per_h=bump_rate_per_h,
        hysteresis_gyro_dps=_vec3(h_gyro if hysteresis else zero, "hysteresis_gyro_dps"),
        hysteresis_accel_g=_vec3(h_accel if hysteresis else zero, "hysteresis_accel_g"),
    )


def _hysteresis_phase(rate_c_per_s: npt.ArrayLike, knee_c_per_min: npt.ArrayLike) -> FloatArray:
    """Half the heating-minus-cooling gap's factor: +1/2 heating fast, -1/2 cooling fast, 0
    at rest. A smooth function of the die's rate, so the offset never jumps."""
    r = np.asarray(rate_c_per_s, dtype=np.float64) * 60.0
    return np.asarray(0.5 * np.tanh(r / np.asarray(knee_c_per_min)), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class SampleBlock:
    """``n`` consecutive samples in physical units; arrays are read-only.

    The arrays handed in are not copied but marked read-only, so a block can be passed
    around threads without anyone changing it under another's feet.

    ``moving`` is the simulation's truth about motion (all False for a replay), for tests
    only: a board does not transmit it.
    """

    t_s: FloatArray
    temp_c: FloatArray
    gyro_dps: FloatArray
    accel_g: FloatArray
    moving: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=np.bool_))

    def __post_init__(self) -> None:
        n = self.t_s.shape[0] if self.t_s.ndim == 1 else -1
        if n < 0 or self.temp_c.shape != (n,) or self.gyro_dps.shape != (n, 3) \
                or self.accel_g.shape != (n, 3):
            raise ConfigError(
                "SampleBlock shapes must be t (n,), temp (n,), gyro (n,3), accel (n,3); got "
                f"{self.t_s.shape}, {self.temp_c.shape}, {self.gyro_dps.shape}, "
                f"{self.accel_g.shape}"
            )
        if self.moving.shape != (n,):
            if self.moving.size == 0:
                object.__setattr__(self, "moving", np.zeros(n, dtype=np.bool_))
            else:
                raise ConfigError(f"moving must have shape ({n},), got {self.moving.shape}")
        for name in ("t_s", "temp_c", "gyro_dps", "accel_g", "moving"):
            arr = getattr(self, name)
            arr.setflags(write=False)

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@runtime_checkable
class SampleSource(Protocol):
    """Anything the firmware emulation can stream from: a simulated board or a replay."""

    def samples(self, t0_s: float, dt_s: float, n: int) -> SampleBlock:
        """``n`` samples at t0_s, t0_s + dt_s, …, in simulated seconds."""
        ...


@dataclass(frozen=True)
class _Bump:
    start_s: float
    end_s: float
    freq_hz: float
    gyro_amp: FloatArray
    gyro_phase: FloatArray
    accel_amp: FloatArray
    accel_phase: FloatArray


def check_block_args(t0_s: float, dt_s: float, n: int) -> None:
    """Refuse block requests no source can serve; shared by every SampleSource."""
    if not math.isfinite(t0_s):
        raise ConfigError(f"t0_s must be finite, got {t0_s!r}")
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ConfigError(f"dt_s must be a finite number > 0, got {dt_s!r}")
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
        raise ConfigError(f"n must be an int >= 0, got {n!r}")



class AirTrack:
    """The air of a commanded :class:`~mocks.chamber.ChamberModel` as its boards see it.

    Why not the closed form of :class:`Profile`: a commanded chamber's future is not known
    (the station sends setpoints while the boards run), so the die temperatures are carried
    forward knot by knot. Between two knots the air is taken as linear, for which the
    first-order lag is exact (:meth:`BoardPhysics._lag`); knots are at least
    :attr:`min_step_s` simulated seconds apart (the air moves at most a few °C a minute,
    so its curvature within a second is far below the boards' noise) and are placed when a
    sample beyond the last one is asked for, up to that step ahead of it: a command within
    that step after a knot acts from the next knot on. Every board of one chamber shares the
    knots, so a fleet computes all their die temperatures in one numpy step, and a board
    gives the same temperatures whatever other boards sit beside it.

    Memory: (boards + 1) x 8 bytes per knot, one knot per simulated second at most.
    """

    def __init__(self, model: ChamberModel, *, min_step_s: float = 1.0) -> None:
        if not (math.isfinite(min_step_s) and min_step_s > 0):
            raise ConfigError(f"min_step_s must be > 0, got {min_step_s!r}")
        self.model = model
        self.min_step_s = float(min_step_s)
        self._lock = threading.Lock()
        t0 = model.start_s
        self._n = 1
        self._t = np.full(64, math.inf)
        self._t[0] = t0
        self._air = np.zeros(64)
        self._air[0] = model.air_c(t0)
        self._tau = np.zeros(0)
        self._heat = np.zeros(0)
        self._tb = np.zeros((0, 64))

    @property
    def start_s(self) -> float:
        return float(self._t[0])

    @property
    def knots(self) -> int:
        return self._n

    def register(self, tau_s: float, heat_c: float, start_board_c: float | None) -> int:
        """A board in this chamber: its row. ``start_board_c`` None: in equilibrium with the
        air at the last knot. Before its registration the board is held at its start value."""
        with self._lock:
            n = self._n
            tb0 = (self._air[n - 1] + heat_c) if start_board_c is None else float(start_board_c)
            self._tau = np.append(self._tau, float(tau_s))
            self._heat = np.append(self._heat, float(heat_c))
            row = np.full((1, self._tb.shape[1]), tb0)
            self._tb = np.vstack([self._tb, row]) if self._tb.size else row
            return int(self._tau.shape[0] - 1)

    def _grow(self, need: int) -> None:
        cap = self._t.shape[0]
        if need <= cap:
            return
        new = max(need, 2 * cap)
        t = np.full(new, math.inf)
        t[:cap] = self._t
        air = np.zeros(new)
        air[:cap] = self._air
        tb = np.zeros((self._tb.shape[0], new))
        tb[:, :cap] = self._tb
        self._t, self._air, self._tb = t, air, tb

    def extend(self, t_s: float) -> None:
        """Knots up to at least ``t_s``."""
        with self._lock:
            n = self._n
            last = float(self._t[n - 1])
            if t_s <= last:
                return
            t_new = max(float(t_s), last + self.min_step_s)
            air_new = float(self.model.air_c(t_new))
            self._grow(n + 1)
            dt = t_new - last
            slope = (air_new - self._air[n - 1]) / dt
            if self._tb.shape[0]:
                self._tb[:, n] = BoardPhysics._lag(self._air[n - 1] + self._heat, slope,
                                                    self._tb[:, n - 1], dt, self._tau)
            self._t[n] = t_new
            self._air[n] = air_new
            self._n = n + 1

    def board_temperature(self, rows: npt.ArrayLike, t_s: npt.ArrayLike) -> FloatArray:
        """Die temperature of board ``rows`` (broadcast against ``t_s``) at ``t_s``."""
        return self.board_thermal(rows, t_s)[0]

    def board_thermal(self, rows: npt.ArrayLike, t_s: npt.ArrayLike
                      ) -> tuple[FloatArray, FloatArray]:
        """(die temperature, its rate in °C/s) of board ``rows`` at ``t_s``."""
        t = np.asarray(t_s, dtype=np.float64)
        if t.size:
            self.extend(float(np.max(t)))
        with self._lock:
            n = self._n
            kt, air, tb = self._t[:n], self._air[:n], self._tb[:, :n]
            tc = np.maximum(t, kt[0])
            j = np.clip(np.searchsorted(kt, tc, side="right") - 1, 0, max(0, n - 2))
            r = np.broadcast_to(np.asarray(rows, dtype=np.int64), tc.shape)
            if n == 1:
                held = np.asarray(np.broadcast_to(tb[r, 0], tc.shape), dtype=np.float64)
                return held, np.zeros(tc.shape)
            slope = (air[j + 1] - air[j]) / (kt[j + 1] - kt[j])
            args = (air[j] + self._heat[r], slope, tb[r, j], tc - kt[j], self._tau[r])
            return (np.asarray(BoardPhysics._lag(*args), dtype=np.float64),
                    np.asarray(BoardPhysics._lag_rate(*args), dtype=np.float64))

    def air_rate(self, t_s: npt.ArrayLike) -> FloatArray:
        """The air's rate (°C/s) between the knots around ``t_s``; for tests and hysteresis."""
        t = np.asarray(t_s, dtype=np.float64)
        with self._lock:
            n = self._n
            if n < 2:
                return np.zeros(t.shape)
            kt, air = self._t[:n], self._air[:n]
            j = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, n - 2)
            return np.asarray((air[j + 1] - air[j]) / (kt[j + 1] - kt[j]), dtype=np.float64)


class BoardPhysics:
    """One simulated board: its truth, the chamber it sits in, and its own randomness.

    The die temperature is computed in closed form (first-order lag of a piecewise-linear
    input is exact per chamber segment), so it does not depend on how callers slice time
    into blocks. Noise and bumps are drawn from two child generators spawned from ``rng``,
    so the bump schedule does not depend on block sizes either.
    """

    def __init__(
        self,
        truth: BoardTruth,
        chamber: Profile | AirTrack,
        rng: np.random.Generator,
        start_board_c: float | None = None,
        *,
        start_s: float = 0.0,
    ) -> None:
        if not math.isfinite(start_s):
            raise ConfigError(f"start_s must be finite, got {start_s!r}")
        if start_board_c is not None and not math.isfinite(start_board_c):
            raise ConfigError(f"start_board_c must be finite, got {start_board_c!r}")
        self.truth = truth
        self.chamber = chamber
        self._noise_rng, self._bump_rng = rng.spawn(2)
        self.track: AirTrack | None = None
        """A commanded chamber's air (None: the fixed profile's closed form)."""
        self.row = -1
        if isinstance(chamber, AirTrack):
            self.track = chamber
            self.row = chamber.register(truth.thermal_tau_s, truth.self_heating_c, start_board_c)
            self._start_s = chamber.start_s
            self._seg_t = np.zeros(0)
        else:
            self._start_s = float(start_s)
            equilibrium = chamber.temperature(self._start_s) + truth.self_heating_c
            self._start_board_c = equilibrium if start_board_c is None else float(start_board_c)
            self._build_thermal()
        self._last_t0 = -math.inf
        self._z = np.zeros(0)
        self._z_pos = 0
        self._bumps: list[_Bump] = []
        self._next_bump_s: float | None = None

    # -- thermal model -------------------------------------------------------------------

    def _build_thermal(self) -> None:
        """Split time after start_s into chamber-linear segments with the lag state at each start."""
        assert isinstance(self.chamber, Profile)
        times, temps = self.chamber.knots
        heat = self.truth.self_heating_c
        # Linear pieces of the chamber over all time: (start, value at start, slope).
        starts: list[float] = [-math.inf]
        values: list[float] = [float(temps[0])]
        slopes: list[float] = [0.0]
        for j in range(len(times) - 1):
            span = float(times[j + 1] - times[j])
            if span > 0:
                starts.append(float(times[j]))
                values.append(float(temps[j]))
                slopes.append(float(temps[j + 1] - temps[j]) / span)
        starts.append(float(times[-1]))
        values.append(float(temps[-1]))
        slopes.append(0.0)

        seg_t: list[float] = []
        seg_u: list[float] = []
        seg_s: list[float] = []
        seg_b: list[float] = []
        tb = self._start_board_c
        tau = self.truth.thermal_tau_s
        for k, (s0, v0, sl) in enumerate(zip(starts, values, slopes, strict=True)):
            s1 = starts[k + 1] if k + 1 < len(starts) else math.inf
            if s1 <= self._start_s:
                continue
            t_begin = max(s0, self._start_s)
            u_begin = v0 + heat + (sl * (t_begin - s0) if sl else 0.0)
            if seg_t:
                tb = self._lag(seg_u[-1], seg_s[-1], seg_b[-1], t_begin - seg_t[-1], tau)
            seg_t.append(t_begin)
            seg_u.append(u_begin)
            seg_s.append(sl)
            seg_b.append(tb)
        self._seg_t = np.asarray(seg_t)
        self._seg_u = np.asarray(seg_u)
        self._seg_s = np.asarray(seg_s)
        self._seg_b = np.asarray(seg_b)

    @staticmethod
    def _lag(u0: Any, s: Any, tb0: Any, dt: Any, tau: Any) -> Any:
        """Board temperature ``dt`` after a segment start (input u0 + s·t, board at tb0).

        ``tau`` may be an array (one per sample, :class:`PhysicsBank`); 0 means no lag.
        """
        u = u0 + s * dt
        if np.ndim(tau) == 0:
            if tau == 0.0:
                return u
            return u - s * tau + (tb0 - u0 + s * tau) * np.exp(-dt / tau)
        lagless = tau == 0.0
        safe = np.where(lagless, 1.0, tau)
        return np.where(lagless, u, u - s * safe + (tb0 - u0 + s * safe) * np.exp(-dt / safe))

    @staticmethod
    def _lag_rate(u0: Any, s: Any, tb0: Any, dt: Any, tau: Any) -> Any:
        """d/dt of :meth:`_lag`: the die's rate (°C/s), same arguments."""
        if np.ndim(tau) == 0:
            if tau == 0.0:
                return s + 0.0 * dt
            return s - (tb0 - u0 + s * tau) / tau * np.exp(-dt / tau)
        lagless = tau == 0.0
        safe = np.where(lagless, 1.0, tau)
        return np.where(lagless, s + 0.0 * dt,
                        s - (tb0 - u0 + s * safe) / safe * np.exp(-dt / safe))

    def board_temperature(self, t_s: npt.ArrayLike) -> FloatArray:
        """Noise-free die temperature at simulated time(s) ``t_s`` (held before ``start_s``).

        Pure: it neither draws random numbers nor moves the sampling state, so tests can
        ask for the truth behind any sample.
        """
        return self.thermal(t_s)[0]

    def thermal(self, t_s: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(die temperature, its rate in °C/s) at ``t_s``: the rate drives the hysteresis."""
        if self.track is not None:
            return self.track.board_thermal(self.row, t_s)
        t = np.maximum(np.asarray(t_s, dtype=np.float64), self._start_s)
        j = np.searchsorted(self._seg_t, t, side="right") - 1
        args = (self._seg_u[j], self._seg_s[j], self._seg_b[j], t - self._seg_t[j],
                self.truth.thermal_tau_s)
        rate = np.where(np.asarray(t_s, dtype=np.float64) < self._start_s, 0.0,
                        self._lag_rate(*args))
        return (np.asarray(self._lag(*args), dtype=np.float64),
                np.asarray(rate, dtype=np.float64))

    # -- bumps ---------------------------------------------------------------------------

    def _extend_bumps(self, t_first: float, t_last: float) -> None:
        rate_per_s = self.truth.bump_rate_per_h / 3600.0
        if rate_per_s <= 0:
            return
        rng = self._bump_rng
        if self._next_bump_s is None:
            self._next_bump_s = t_first + float(rng.exponential(1.0 / rate_per_s))
        while self._next_bump_s <= t_last:
            start = self._next_bump_s
            self._bumps.append(_Bump(
                start_s=start,
                end_s=start + self.truth.bump_duration_s,
                freq_hz=float(rng.uniform(*BUMP_FREQ_HZ)),
                gyro_amp=rng.uniform(*BUMP_GYRO_DPS, 3) * np.where(rng.random(3) < 0.5, -1, 1),
                gyro_phase=rng.uniform(0.0, 2 * math.pi, 3),
                accel_amp=rng.uniform(*BUMP_ACCEL_G, 3) * np.where(rng.random(3) < 0.5, -1, 1),
                accel_phase=rng.uniform(0.0, 2 * math.pi, 3),
            ))
            self._next_bump_s = start + float(rng.exponential(1.0 / rate_per_s))
        self._bumps = [b for b in self._bumps if b.end_s >= t_first]

    def bumps_between(self, t_a: float, t_b: float) -> list[tuple[float, float]]:
        """(start, end) of the scheduled bumps overlapping [t_a, t_b] that are still known.

        Only bumps already scheduled by :meth:`samples` are listed; for tests.
        """
        return [(b.start_s, b.end_s) for b in self._bumps if b.end_s >= t_a and b.start_s <= t_b]

    # -- sampling ------------------------------------------------------------------------

    def samples(self, t0_s: float, dt_s: float, n: int) -> SampleBlock:
        """Draw ``n`` samples starting at simulated ``t0_s``, ``dt_s`` apart.

        ``t0_s`` must not go backwards between calls: noise and the bump schedule are
        drawn forward in time and cannot be replayed.
        """
        check_block_args(t0_s, dt_s, n)
        n = int(n)
        z = self._draw(t0_s, n)
        t = t0_s + dt_s * np.arange(n, dtype=np.float64)
        truth = self.truth
        tb, rate = self.thermal(t)
        k = noise_scale(dt_s)
        h = _hysteresis_phase(rate, truth.hysteresis_rate_c_per_min)[:, None]
        gyro = (truth.gyro.offset(tb) + h * np.asarray(truth.hysteresis_gyro_dps)
                + z[:3 * n].reshape(n, 3) * (truth.gyro_noise_dps * k))
        accel = (np.asarray(truth.gravity) + truth.accel.offset(tb)
                 + h * np.asarray(truth.hysteresis_accel_g)
                 + z[3 * n:6 * n].reshape(n, 3) * (truth.accel_noise_g * k))
        temp = tb + z[6 * n:] * (truth.temp_noise_c * k)
        if truth.temp_quant_c > 0:
            temp = np.round(temp / truth.temp_quant_c) * truth.temp_quant_c
        moving = np.zeros(n, dtype=np.bool_)
        self._add_bumps(t, gyro, accel, moving)
        return SampleBlock(t_s=t, temp_c=temp, gyro_dps=gyro, accel_g=accel, moving=moving)

    def _draw(self, t0_s: float, n: int) -> FloatArray:
        """The block's standard normals: gyro (n x 3), accel (n x 3), temperature (n), in
        that order: the same numbers three draws of those shapes would give.

        They are drawn ahead in chunks of :data:`_NOISE_CHUNK` (a generator gives the same
        sequence whatever the chunks), because a fleet asks for a few at a time.
        """
        if t0_s < self._last_t0:
            raise UsageError(
                f"samples() went back in time: t0 {t0_s!r} < previous t0 {self._last_t0!r}"
            )
        self._last_t0 = float(t0_s)
        k = 7 * n
        z, pos = self._z, self._z_pos
        if pos + k > z.shape[0]:
            z = np.concatenate([z[pos:], self._noise_rng.standard_normal(max(k, _NOISE_CHUNK))])
            pos = 0
            self._z = z
        self._z_pos = pos + k
        return z[pos:pos + k]

    def _add_bumps(self, t: FloatArray, gyro: FloatArray, accel: FloatArray,
                   moving: BoolArray) -> None:
        """Add the motion events that fall inside the block at times ``t`` (in place)."""
        if not t.shape[0] or self.truth.bump_rate_per_h <= 0:
            return
        self._extend_bumps(float(t[0]), float(t[-1]))
        for b in self._bumps:
            lo, hi = np.searchsorted(t, [b.start_s, b.end_s], side="left")
            if hi <= lo:
                continue
            arg = 2 * math.pi * b.freq_hz * (t[lo:hi, None] - b.start_s)
            gyro[lo:hi] += b.gyro_amp * np.sin(arg + b.gyro_phase)
            accel[lo:hi] += b.accel_amp * np.sin(arg + b.accel_phase)
            moving[lo:hi] = True


@dataclass(frozen=True, eq=False)
class BankBlock:
    """One tick's samples of several boards: board ``i`` of the request owns rows
    ``starts[i]:starts[i + 1]`` of ``block``."""

    block: SampleBlock
    starts: npt.NDArray[np.int64]


class PhysicsBank:
    """Many boards sampled in one numpy step: what a fleet does on every tick.

    Generating a few samples costs one board tens of numpy calls whatever their number,
    so a fleet that asked each board in turn spent its time on call overhead (47 µs a
    sample for 32 boards at 5 Hz x 120). The bank gathers every board's parameters into
    arrays once and computes a tick's samples of all boards together; each board still
    draws its noise from its own generator in the order :meth:`BoardPhysics.samples`
    does, and both go through the same formulas (``_offset``, ``BoardPhysics._lag``), so
    a board gives the same samples either way, and the same whatever other boards run
    beside it. Sources that are not :class:`BoardPhysics` of one chamber (a replay) are
    asked one by one.
    """

    def __init__(self, sources: Sequence[SampleSource]) -> None:
        self.sources = list(sources)
        phys = [s for s in self.sources if isinstance(s, BoardPhysics)]
        self._track = phys[0].track if phys else None
        self.vectorised = bool(phys) and len(phys) == len(self.sources) and all(
            p.track is self._track and np.array_equal(p._seg_t, phys[0]._seg_t)
            and p._start_s == phys[0]._start_s for p in phys)
        if not self.vectorised:
            return
        self._phys = phys
        self._start_s = phys[0]._start_s
        if self._track is not None:
            self._rows = np.array([p.row for p in phys], dtype=np.int64)
        else:
            self._seg_t = phys[0]._seg_t
            self._seg_u = np.stack([p._seg_u for p in phys])
            self._seg_s = np.stack([p._seg_s for p in phys])
            self._seg_b = np.stack([p._seg_b for p in phys])
        truths = [p.truth for p in phys]
        self._tau = np.array([t.thermal_tau_s for t in truths])
        self._gravity = np.array([t.gravity for t in truths])
        self._noise = np.array([(t.gyro_noise_dps, t.accel_noise_g, t.temp_noise_c)
                                for t in truths])
        self._quant = np.array([t.temp_quant_c for t in truths])
        self._sensors = {
            name: tuple(np.array([getattr(getattr(t, name), f) for t in truths])
                        for f in ("knot_c", "at_knot", "slope_low", "slope_high", "curvature"))
            for name in ("gyro", "accel")
        }
        self._bumpy = np.array([t.bump_rate_per_h > 0 for t in truths])
        self._h_gyro = np.array([t.hysteresis_gyro_dps for t in truths])
        self._h_accel = np.array([t.hysteresis_accel_g for t in truths])
        self._h_knee = np.array([t.hysteresis_rate_c_per_min for t in truths])

    def samples(self, which: npt.ArrayLike, t0_s: npt.ArrayLike, dt_s: npt.ArrayLike,
                n: npt.ArrayLike) -> BankBlock:
        """``n[i]`` samples of board ``which[i]`` from ``t0_s[i]``, ``dt_s[i]`` apart."""
        idx = np.asarray(which, dtype=np.int64)
        t0 = np.asarray(t0_s, dtype=np.float64)
        dt = np.asarray(dt_s, dtype=np.float64)
        counts = np.asarray(n, dtype=np.int64)
        if not (np.isfinite(t0).all() and (dt > 0).all() and np.isfinite(dt).all()
                and (counts >= 0).all()):
            raise ConfigError("bank samples need finite t0, finite dt > 0 and n >= 0")
        starts = np.zeros(idx.shape[0] + 1, dtype=np.int64)
        np.cumsum(counts, out=starts[1:])
        if not self.vectorised:
            return self._one_by_one(idx, t0, dt, counts, starts)
        total = int(starts[-1])
        row = np.repeat(np.arange(idx.shape[0]), counts)
        board = idx[row]
        local = np.arange(total) - starts[row]
        t = t0[row] + dt[row] * local.astype(np.float64)
        tb, rate = self._die_temperature(board, t)
        h = _hysteresis_phase(rate, self._h_knee[board])[:, None]
        # noise: each board's own normals, laid out as BoardPhysics._draw gives them
        phys = self._phys
        z = np.concatenate([phys[b]._draw(a, k) for b, a, k in zip(
            idx.tolist(), t0.tolist(), counts.tolist(), strict=True)]) \
            if idx.shape[0] else np.zeros(0)
        base = 7 * starts[row]
        gi = (base + 3 * local)[:, None] + np.arange(3)
        ai = gi + 3 * counts[row][:, None]
        ti = base + 6 * counts[row] + local
        k = np.sqrt((1.0 / dt) / NOISE_REFERENCE_HZ)
        scale = self._noise[idx] * k[:, None]  # per request: (gyro, accel, temp) x k
        gyro = (self._sensor("gyro", board, tb) + h * self._h_gyro[board]
                + z[gi] * scale[row, 0:1])
        accel = (self._gravity[board] + self._sensor("accel", board, tb)
                 + h * self._h_accel[board] + z[ai] * scale[row, 1:2])
        temp = tb + z[ti] * scale[row, 2]
        q = self._quant[board]
        quantised = q > 0
        if quantised.all():
            temp = np.round(temp / q) * q
        elif quantised.any():
            qq = np.where(quantised, q, 1.0)
            temp = np.where(quantised, np.round(temp / qq) * qq, temp)
        moving = np.zeros(total, dtype=np.bool_)
        for i in np.flatnonzero(self._bumpy[idx]):
            a, b = int(starts[i]), int(starts[i + 1])
            self._phys[int(idx[i])]._add_bumps(t[a:b], gyro[a:b], accel[a:b], moving[a:b])
        return BankBlock(SampleBlock(t_s=t, temp_c=temp, gyro_dps=gyro, accel_g=accel,
                                     moving=moving), starts)

    def _die_temperature(self, board: npt.NDArray[np.int64], t: FloatArray
                         ) -> tuple[FloatArray, FloatArray]:
        """BoardPhysics.thermal, per sample."""
        if self._track is not None:
            return self._track.board_thermal(self._rows[board], t)
        tc = np.maximum(t, self._start_s)
        seg = np.searchsorted(self._seg_t, tc, side="right") - 1
        args = (self._seg_u[board, seg], self._seg_s[board, seg], self._seg_b[board, seg],
                tc - self._seg_t[seg], self._tau[board])
        rate = np.where(t < self._start_s, 0.0, BoardPhysics._lag_rate(*args))
        return (np.asarray(BoardPhysics._lag(*args), dtype=np.float64),
                np.asarray(rate, dtype=np.float64))

    def _sensor(self, name: str, board: npt.NDArray[np.int64], tb: FloatArray) -> FloatArray:
        knot, at_knot, low, high, curvature = self._sensors[name]
        d = tb[:, None] - knot[board][:, None]
        return _offset(d, at_knot[board], low[board], high[board], curvature[board])

    def _one_by_one(self, idx: npt.NDArray[np.int64], t0: FloatArray, dt: FloatArray,
                    counts: npt.NDArray[np.int64], starts: npt.NDArray[np.int64]) -> BankBlock:
        blocks = [self.sources[int(b)].samples(float(a), float(d), int(k))
                  for b, a, d, k in zip(idx, t0, dt, counts, strict=True)]
        if not blocks:
            empty = np.zeros(0)
            return BankBlock(SampleBlock(empty, empty.copy(), np.zeros((0, 3)),
                                         np.zeros((0, 3))), starts)
        return BankBlock(SampleBlock(
            t_s=np.concatenate([b.t_s for b in blocks]),
            temp_c=np.concatenate([b.temp_c for b in blocks]),
            gyro_dps=np.concatenate([b.gyro_dps for b in blocks]),
            accel_g=np.concatenate([b.accel_g for b in blocks]),
            moving=np.concatenate([b.moving for b in blocks]),
        ), starts)
