"""A :class:`~mocks.physics.SampleSource` that replays a recording of a real board.

Simulated boards only show what the simulation was told. A recording shows what a real
board does (hysteresis between cooling and heating, a knee near 25 °C, drift that is not
quite linear), so the station's pipeline can be run on real data through the same
firmware emulation and wire protocol as a simulated board.

The default configuration reads the project's reference recording
(``data/recorded/imu_raw_data.csv``, see its SOURCE.md): tab-separated, timestamp
in µs, gyro in rad/s, accel in m/s², temperature in °C. That file is used in place and
never copied into the repository.

Values are converted to the units of :class:`~mocks.physics.SampleBlock` (dps, g, °C,
seconds since the first row) and linearly interpolated at the requested times; no noise
is added (the recording has its own). Accel is returned as recorded, gravity included:
the reference recording reads gravity on −z, so its fixture gravity is (0, 0, −1), which
:attr:`ReplaySource.recommended_gravity` works out from the data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from .errors import ConfigError, ReplayError
from .physics import SampleBlock, Vec3, check_block_args

__all__ = [
    "STANDARD_GRAVITY",
    "GyroUnit",
    "AccelUnit",
    "TimeUnit",
    "ColumnMap",
    "ReplayConfig",
    "ReplaySource",
]

FloatArray = npt.NDArray[np.float64]
GyroUnit = Literal["rad/s", "dps"]
AccelUnit = Literal["m/s2", "g"]
TimeUnit = Literal["us", "ms", "s"]

#: m/s² per g (CGPM 1901), used to convert m/s² to g.
STANDARD_GRAVITY = 9.80665

_GYRO_TO_DPS = {"rad/s": 180.0 / math.pi, "dps": 1.0}
_ACCEL_TO_G = {"m/s2": 1.0 / STANDARD_GRAVITY, "g": 1.0}
_TIME_TO_S = {"us": 1e-6, "ms": 1e-3, "s": 1.0}
#: A still board reads |a| = 1 g; outside this band the accel unit is probably wrong.
_GRAVITY_BAND_G = (0.8, 1.2)


@dataclass(frozen=True)
class ColumnMap:
    """Which column holds what: a header name, or a 0-based index (works without a header).

    Defaults are the reference recording's header.
    """

    time: str | int = "timestamp"
    temperature: str | int = "imu.temperature"
    gx: str | int = "imu.gyro.x"
    gy: str | int = "imu.gyro.y"
    gz: str | int = "imu.gyro.z"
    ax: str | int = "imu.acc.x"
    ay: str | int = "imu.acc.y"
    az: str | int = "imu.acc.z"

    def items(self) -> list[tuple[str, str | int]]:
        """(role, column) in the order time, temperature, gx, gy, gz, ax, ay, az."""
        return [(r, getattr(self, r)) for r in
                ("time", "temperature", "gx", "gy", "gz", "ax", "ay", "az")]


@dataclass(frozen=True)
class ReplayConfig:
    """Where the recording is and how to read it.

    ``delimiter`` None detects tab or comma from the first line. ``loop`` replays the file
    again from the start after its end instead of holding the last row (the values jump at
    the seam: the recording does not end where it began).
    """

    path: Path
    delimiter: str | None = None
    columns: ColumnMap = field(default_factory=ColumnMap)
    gyro_unit: GyroUnit = "rad/s"
    accel_unit: AccelUnit = "m/s2"
    time_unit: TimeUnit = "us"
    has_header: bool = True
    loop: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))
        if self.delimiter is not None and (len(self.delimiter) != 1 or self.delimiter in "\r\n"):
            raise ConfigError(f"delimiter must be one character, got {self.delimiter!r}")
        for name, table in (("gyro_unit", _GYRO_TO_DPS), ("accel_unit", _ACCEL_TO_G),
                            ("time_unit", _TIME_TO_S)):
            if getattr(self, name) not in table:
                raise ConfigError(f"{name} must be one of {sorted(table)}, got "
                                  f"{getattr(self, name)!r}")
        for role, col in self.columns.items():
            if isinstance(col, bool) or not isinstance(col, str | int):
                raise ConfigError(f"column {role} must be a name or an index, got {col!r}")
            if isinstance(col, int) and col < 0:
                raise ConfigError(f"column {role} index must be >= 0, got {col}")
            if isinstance(col, str) and not self.has_header:
                raise ConfigError(f"column {role} is named {col!r} but the file has no header")


class ReplaySource:
    """Replays one recording: random access in time, no state, no randomness.

    Time 0 is the first row. Before it the first row is held; after the last row the last
    is held (or the file repeats with ``loop``).
    """

    def __init__(self, config: ReplayConfig | str | Path) -> None:
        self.config = config if isinstance(config, ReplayConfig) else ReplayConfig(Path(config))
        t, temp, gyro, accel = _load(self.config)
        self._t = t
        self._temp = temp
        self._gyro = gyro
        self._accel = accel
        self.recorded = SampleBlock(t_s=t, temp_c=temp, gyro_dps=gyro, accel_g=accel)
        """Every row of the file at its own time, converted to dps, g, °C and seconds."""

    @property
    def n_rows(self) -> int:
        """Data rows in the file."""
        return len(self.recorded)

    @property
    def duration_s(self) -> float:
        """Seconds from the first row to the last."""
        return float(self._t[-1])

    def finished(self, t_s: float) -> bool:
        """True once ``t_s`` is past the last row (never when looping)."""
        return not self.config.loop and t_s > self.duration_s

    @property
    def mean_accel_g(self) -> Vec3:
        """Mean accel over the file, in g: gravity plus the mean accel offset."""
        m = self._accel.mean(axis=0)
        return float(m[0]), float(m[1]), float(m[2])

    @property
    def recommended_gravity(self) -> Vec3:
        """The fixture gravity to give the station: the signed axis nearest the mean accel.

        A fixture holds the board axis-aligned, so the nearest axis is the nominal vector and
        what remains is offset. Raises ReplayError if |mean| is not about 1 g, which means
        the accel unit is wrong or the board was not still.
        """
        m = np.asarray(self.mean_accel_g)
        norm = float(np.linalg.norm(m))
        if not (_GRAVITY_BAND_G[0] <= norm <= _GRAVITY_BAND_G[1]):
            raise ReplayError(self.config.path, f"mean |accel| is {norm:.3f} g, not about 1 g: "
                              f"check accel_unit ({self.config.accel_unit!r})")
        axis = int(np.argmax(np.abs(m)))
        g = [0.0, 0.0, 0.0]
        g[axis] = 1.0 if m[axis] > 0 else -1.0
        return g[0], g[1], g[2]

    def samples(self, t0_s: float, dt_s: float, n: int) -> SampleBlock:
        """Rows linearly interpolated at t0_s + k·dt_s (seconds since the first row)."""
        check_block_args(t0_s, dt_s, n)
        t = t0_s + dt_s * np.arange(int(n), dtype=np.float64)
        q = t
        if self.config.loop and self.duration_s > 0:
            q = np.mod(t, self.duration_s)
        temp = np.interp(q, self._t, self._temp)
        gyro = np.stack([np.interp(q, self._t, self._gyro[:, i]) for i in range(3)], axis=-1)
        accel = np.stack([np.interp(q, self._t, self._accel[:, i]) for i in range(3)], axis=-1)
        return SampleBlock(t_s=t, temp_c=temp, gyro_dps=gyro.reshape(-1, 3),
                           accel_g=accel.reshape(-1, 3))


def _detect_delimiter(path: Path, line: str, lineno: int) -> str:
    if "\t" in line:
        return "\t"
    if "," in line:
        return ","
    raise ReplayError(path, "cannot detect the delimiter (no tab or comma); set "
                      "ReplayConfig.delimiter", line=lineno)


def _load(cfg: ReplayConfig) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Parse the file strictly: any row that cannot be read is an error, not a skipped row."""
    path = cfg.path
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ReplayError(path, f"cannot read: {exc.strerror or exc}") from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ReplayError(path, "not UTF-8 text", line=raw[: exc.start].count(b"\n") + 1) from exc
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip()]
    if not lines:
        raise ReplayError(path, "empty file")
    first_no, first = lines[0]
    delim = cfg.delimiter or _detect_delimiter(path, first, first_no)
    n_fields = len(first.split(delim))
    roles = cfg.columns.items()
    index: dict[str, int] = {}
    names: dict[str, str | int] = {}
    if cfg.has_header:
        header = [h.strip() for h in first.split(delim)]
        body = lines[1:]
        for role, col in roles:
            if isinstance(col, int):
                if col >= n_fields:
                    raise ReplayError(path, f"column index {col} for {role} but the header has "
                                      f"{n_fields} columns", line=first_no, column=col)
                index[role], names[role] = col, header[col]
            elif col in header:
                index[role], names[role] = header.index(col), col
            else:
                raise ReplayError(path, f"no column named {col!r} (for {role}); header has "
                                  f"{header}", line=first_no, column=col)
    else:
        body = lines
        for role, col in roles:
            assert isinstance(col, int)  # ReplayConfig enforces it without a header
            if col >= n_fields:
                raise ReplayError(path, f"column index {col} for {role} but rows have "
                                  f"{n_fields} fields", line=first_no, column=col)
            index[role], names[role] = col, col
    if not body:
        raise ReplayError(path, "no data rows", line=first_no)

    times: list[int | float] = []
    values = np.empty((len(body), 7), dtype=np.float64)
    value_roles = [r for r, _ in roles[1:]]
    for row, (lineno, ln) in enumerate(body):
        fields = ln.split(delim)
        if len(fields) != n_fields:
            raise ReplayError(path, f"expected {n_fields} fields, got {len(fields)}",
                              line=lineno)
        tv = fields[index["time"]].strip()
        try:
            t: int | float = int(tv)
        except ValueError:
            try:
                t = float(tv)
            except ValueError:
                raise ReplayError(path, f"timestamp is not a number: {tv!r}", line=lineno,
                                  column=names["time"]) from None
        if not math.isfinite(t):
            raise ReplayError(path, f"timestamp is not finite: {tv!r}", line=lineno,
                              column=names["time"])
        if times and not t > times[-1]:
            raise ReplayError(path, f"timestamp {tv} is not after the previous row's "
                              f"({times[-1]})", line=lineno, column=names["time"])
        times.append(t)
        for k, role in enumerate(value_roles):
            v = fields[index[role]].strip()
            try:
                x = float(v)
            except ValueError:
                raise ReplayError(path, f"not a number: {v!r}", line=lineno,
                                  column=names[role]) from None
            if not math.isfinite(x):
                raise ReplayError(path, f"not a finite number: {v!r}", line=lineno,
                                  column=names[role])
            values[row, k] = x

    t0 = times[0]
    # Subtract in Python so large integer µs timestamps lose nothing before the float cast.
    t_s = np.asarray([t - t0 for t in times], dtype=np.float64) * _TIME_TO_S[cfg.time_unit]
    temp = values[:, 0].copy()
    gyro = values[:, 1:4] * _GYRO_TO_DPS[cfg.gyro_unit]
    accel = values[:, 4:7] * _ACCEL_TO_G[cfg.accel_unit]
    return t_s, temp, gyro, accel
