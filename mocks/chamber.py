"""A simulated thermal chamber: a piecewise-linear temperature profile and a simulated clock.

The chamber is the one thing every simulated board shares, so it is pure data: a
:class:`Profile` maps simulated seconds to chamber air temperature and never changes. The
boards' own thermal lag lives in :mod:`mocks.physics`; the pace of simulated time lives in
:class:`SimClock`, so a 90-minute sweep can run in seconds of wall time, or step by step
under a test's control.

Profile file format (TOML)::

    start_c = 25            # chamber temperature at t = 0, °C

    [[segment]]
    ramp = -20              # target, °C
    rate = 3                # °C per minute (or: duration = 900, seconds)

    [[segment]]
    soak = 600              # hold the current temperature this many seconds
"""

from __future__ import annotations

import math
import re
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Literal, overload

import numpy as np
import numpy.typing as npt

from .errors import ConfigError, ProfileError, UsageError

__all__ = ["Segment", "Profile", "SimClock"]

FloatArray = npt.NDArray[np.float64]


def _finite(value: float | None) -> bool:
    return value is not None and math.isfinite(value)


@dataclass(frozen=True)
class Segment:
    """One step of a chamber programme.

    A ``"ramp"`` moves linearly to ``target`` either at ``rate_c_per_min`` or over
    ``duration_s`` (give exactly one; a real chamber is programmed either way). A
    ``"soak"`` holds the temperature reached so far for ``duration_s``; it has no target of
    its own so that a soak can never introduce a jump.
    """

    kind: Literal["ramp", "soak"]
    target: float | None = None
    rate_c_per_min: float | None = None
    duration_s: float | None = None

    def __post_init__(self) -> None:
        rate, duration = self.rate_c_per_min, self.duration_s
        if self.kind == "ramp":
            if not _finite(self.target):
                raise ProfileError("a ramp needs a finite target temperature", key="ramp")
            if (rate is None) == (duration is None):
                raise ProfileError(
                    "a ramp needs exactly one of rate (°C/min) or duration (s)", key="rate"
                )
            if rate is not None and not (math.isfinite(rate) and rate > 0):
                raise ProfileError(
                    f"rate must be a finite number > 0 °C/min, got {rate!r}", key="rate"
                )
            if duration is not None and not (math.isfinite(duration) and duration >= 0):
                raise ProfileError(
                    f"duration must be a finite number >= 0 s, got {duration!r}", key="duration"
                )
        elif self.kind == "soak":
            if self.target is not None or rate is not None:
                raise ProfileError("a soak holds the current temperature: no target or rate")
            if duration is None or not (math.isfinite(duration) and duration >= 0):
                raise ProfileError(
                    f"soak duration must be a finite number >= 0 s, got {duration!r}",
                    key="soak",
                )
        else:
            raise ProfileError(f"unknown segment kind {self.kind!r} (ramp or soak)", key="kind")

    @classmethod
    def ramp(cls, target: float, rate_c_per_min: float) -> Segment:
        """A ramp at a chamber rate, the way chamber controllers are usually programmed."""
        return cls("ramp", float(target), float(rate_c_per_min), None)

    @classmethod
    def soak(cls, duration_s: float) -> Segment:
        """A hold at the temperature reached by the previous segment."""
        return cls("soak", None, None, float(duration_s))

    def length_s(self, from_c: float) -> float:
        """Seconds this segment lasts when it starts at ``from_c`` (a ramp's length depends on it)."""
        if self.duration_s is not None:
            return float(self.duration_s)
        assert self.target is not None and self.rate_c_per_min is not None
        return abs(self.target - from_c) / self.rate_c_per_min * 60.0


@dataclass(frozen=True)
class Profile:
    """Chamber air temperature over simulated time: ``start_c`` then the segments in order.

    Before t = 0 the chamber sits at ``start_c``; after the last segment it holds the last
    temperature, so a board that outlives the programme sees a long soak rather than an
    error.
    """

    start_c: float
    segments: tuple[Segment, ...]

    def __post_init__(self) -> None:
        if not _finite(self.start_c):
            raise ProfileError(f"start temperature must be finite, got {self.start_c!r}",
                               key="start_c")
        for seg in self.segments:
            if not isinstance(seg, Segment):
                raise ProfileError(f"segments must be Segment objects, got {type(seg).__name__}")

    @classmethod
    def default(cls) -> Profile:
        """The station's reference sweep, 87.5 simulated minutes.

        25 °C → -20 °C at 3 °C/min (15 min), soak 10 min, -20 °C → 85 °C at 2 °C/min
        (52.5 min), soak 10 min: the -20 … 85 °C range the design brief names, with a soak
        at each end so the extremes get still, settled points.
        """
        return cls(
            25.0,
            (
                Segment.ramp(-20.0, 3.0),
                Segment.soak(600.0),
                Segment.ramp(85.0, 2.0),
                Segment.soak(600.0),
            ),
        )

    @classmethod
    def from_file(cls, path: str | Path) -> Profile:
        """Read a TOML profile (format in the module docstring); errors name key and line."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ProfileError(f"cannot read profile: {exc.strerror or exc}", source=str(p)) from exc
        return cls.from_toml(text, source=str(p))

    @classmethod
    def from_toml(cls, text: str, source: str = "<profile>") -> Profile:
        """Parse profile text; ``source`` only labels error messages."""
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            m = re.search(r"line (\d+)", str(exc))
            raise ProfileError(f"not valid TOML: {exc}", source=source,
                               line=int(m.group(1)) if m else None) from exc
        return _ProfileReader(text, source).build(doc)

    @cached_property
    def _knots(self) -> tuple[FloatArray, FloatArray]:
        times = [0.0]
        temps = [float(self.start_c)]
        for seg in self.segments:
            dur = seg.length_s(temps[-1])
            end_c = temps[-1] if seg.target is None else float(seg.target)
            times.append(times[-1] + dur)
            temps.append(end_c)
        t = np.asarray(times, dtype=np.float64)
        c = np.asarray(temps, dtype=np.float64)
        t.setflags(write=False)
        c.setflags(write=False)
        return t, c

    @property
    def knots(self) -> tuple[FloatArray, FloatArray]:
        """(times_s, temps_c) of the corners of the piecewise-linear curve, read-only.

        A zero-length segment gives two knots at the same time: a deliberate step.
        """
        return self._knots

    @property
    def duration_s(self) -> float:
        """Simulated seconds until the last segment ends."""
        return float(self._knots[0][-1])

    @property
    def temperature_range(self) -> tuple[float, float]:
        """(lowest, highest) chamber temperature the programme reaches."""
        c = self._knots[1]
        return float(c.min()), float(c.max())

    @overload
    def temperature(self, t_s: float) -> float: ...

    @overload
    def temperature(self, t_s: npt.ArrayLike) -> FloatArray: ...

    def temperature(self, t_s: float | npt.ArrayLike) -> float | FloatArray:
        """Chamber temperature at simulated time(s) ``t_s``; a scalar gives a float.

        At a step (zero-length ramp) the value just after the step is returned.
        """
        times, temps = self._knots
        t = np.asarray(t_s, dtype=np.float64)
        # np.interp takes the leftmost of duplicate x; searching right gives the post-step value.
        idx = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1)
        nxt = np.minimum(idx + 1, len(times) - 1)
        span = times[nxt] - times[idx]
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(span > 0, (t - times[idx]) / np.where(span > 0, span, 1.0), 0.0)
        frac = np.clip(frac, 0.0, 1.0)
        out = temps[idx] + frac * (temps[nxt] - temps[idx])
        if np.ndim(t_s) == 0 and not isinstance(t_s, np.ndarray):
            return float(out)
        return np.asarray(out, dtype=np.float64)


class _ProfileReader:
    """Turns a parsed TOML document into a Profile, pointing errors at the line they concern.

    tomllib keeps no positions, so lines are recovered from the text: each ``[[segment]]``
    header starts a block, and a key's line is its first ``key =`` inside that block.
    """

    _SEGMENT_KEYS = ("ramp", "rate", "duration", "soak")

    def __init__(self, text: str, source: str) -> None:
        self.lines = text.splitlines()
        self.source = source
        self.blocks = [i for i, ln in enumerate(self.lines)
                       if re.match(r"\s*\[\[\s*segment\s*\]\]", ln)]

    def _block(self, index: int | None) -> tuple[int, int]:
        if index is None:
            return 0, self.blocks[0] if self.blocks else len(self.lines)
        if index >= len(self.blocks):
            return len(self.lines), len(self.lines)
        end = self.blocks[index + 1] if index + 1 < len(self.blocks) else len(self.lines)
        return self.blocks[index], end

    def line_of(self, key: str | None, index: int | None = None) -> int | None:
        """1-based line of ``key`` in segment ``index`` (top level when None), else the header."""
        start, end = self._block(index)
        if key is not None:
            for i in range(start, end):
                if re.match(rf"\s*{re.escape(key)}\s*=", self.lines[i]):
                    return i + 1
        if index is not None and index < len(self.blocks):
            return self.blocks[index] + 1
        return None

    def error(self, reason: str, key: str, local: str | None = None,
              index: int | None = None) -> ProfileError:
        return ProfileError(reason, key=key, source=self.source, line=self.line_of(local, index))

    def build(self, doc: dict[str, Any]) -> Profile:
        unknown = sorted(set(doc) - {"start_c", "segment"})
        if unknown:
            raise self.error("unknown top-level key (expected start_c and [[segment]] tables)",
                             unknown[0], unknown[0])
        if "start_c" not in doc:
            raise ProfileError("missing start temperature (start_c = <°C>)", key="start_c",
                               source=self.source, line=1)
        start = doc["start_c"]
        if isinstance(start, bool) or not isinstance(start, int | float) \
                or not math.isfinite(start):
            raise self.error(f"must be a finite number (°C), got {start!r}", "start_c", "start_c")
        raw = doc.get("segment")
        if not isinstance(raw, list) or not raw:
            raise self.error("a profile needs at least one [[segment]] table", "segment")
        segments = [self.segment(table, i) for i, table in enumerate(raw)]
        return Profile(float(start), tuple(segments))

    def segment(self, table: Any, index: int) -> Segment:
        name = f"segment[{index + 1}]"
        if not isinstance(table, dict):
            raise self.error("must be a table", name, None, index)
        unknown = sorted(set(table) - set(self._SEGMENT_KEYS))
        if unknown:
            raise self.error("unknown key (a segment is ramp + rate, ramp + duration, or soak)",
                             f"{name}.{unknown[0]}", unknown[0], index)
        if ("ramp" in table) == ("soak" in table):
            raise self.error("needs exactly one of 'ramp = <°C>' or 'soak = <s>'", name, None,
                             index)

        def number(key: str) -> float:
            v = table[key]
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise self.error(f"must be a finite number, got {v!r}", f"{name}.{key}", key,
                                 index)
            return float(v)

        if "soak" in table:
            for bad in ("rate", "duration"):
                if bad in table:
                    raise self.error("a soak takes no rate or duration (its value is the "
                                     "duration in s)", f"{name}.{bad}", bad, index)
            args: tuple[float | None, float | None, float | None] = (None, None, number("soak"))
            kind: Literal["ramp", "soak"] = "soak"
        else:
            args = (number("ramp"),
                    number("rate") if "rate" in table else None,
                    number("duration") if "duration" in table else None)
            kind = "ramp"
        try:
            return Segment(kind, *args)
        except ProfileError as exc:
            local = exc.key or kind
            raise self.error(exc.reason, f"{name}.{local}", local, index) from None


class SimClock:
    """Simulated seconds for the whole fleet, ``speed`` times faster than a monotonic clock.

    Every board and the chamber read one clock so that a pause or a speed change affects
    them together. In ``manual`` mode time moves only by :meth:`advance`, which makes tests
    independent of how fast the machine running them is. ``real_clock`` is injectable for
    the same reason. Thread-safe: boards run in their own threads.
    """

    def __init__(
        self,
        speed: float = 1.0,
        *,
        manual: bool = False,
        start_s: float = 0.0,
        real_clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"speed must be a finite number > 0, got {speed!r}")
        if not math.isfinite(start_s):
            raise ConfigError(f"start_s must be finite, got {start_s!r}")
        self._lock = threading.Lock()
        self._speed = float(speed)
        self._manual = manual
        self._real = real_clock
        self._base_sim = float(start_s)
        self._base_real = real_clock()
        self._paused = False

    @property
    def manual(self) -> bool:
        """True when only :meth:`advance` moves time."""
        return self._manual

    @property
    def speed(self) -> float:
        """Simulated seconds per real second (ignored in manual mode)."""
        return self._speed

    @property
    def paused(self) -> bool:
        """True between :meth:`pause` and :meth:`resume`."""
        return self._paused

    def _now_locked(self) -> float:
        if self._manual or self._paused:
            return self._base_sim
        return self._base_sim + (self._real() - self._base_real) * self._speed

    def now(self) -> float:
        """Current simulated time in seconds."""
        with self._lock:
            return self._now_locked()

    def advance(self, dt_s: float) -> float:
        """Move a manual clock forward by ``dt_s`` simulated seconds; returns the new time.

        Refused on a real-time clock (time there belongs to the wall clock) and while paused
        (a paused clock that still moved would make pause meaningless).
        """
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ConfigError(f"advance needs a finite dt >= 0, got {dt_s!r}")
        with self._lock:
            if not self._manual:
                raise UsageError("advance() is only for a manual clock")
            if self._paused:
                raise UsageError("advance() on a paused clock")
            self._base_sim += float(dt_s)
            return self._base_sim

    def pause(self) -> None:
        """Freeze simulated time (idempotent)."""
        with self._lock:
            if not self._paused:
                self._base_sim = self._now_locked()
                self._paused = True

    def resume(self) -> None:
        """Let simulated time run again from where it was frozen (idempotent)."""
        with self._lock:
            if self._paused:
                self._paused = False
                self._base_real = self._real()

    def set_speed(self, speed: float) -> None:
        """Change the pace without a jump in simulated time."""
        if not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"speed must be a finite number > 0, got {speed!r}")
        with self._lock:
            self._base_sim = self._now_locked()
            self._base_real = self._real()
            self._speed = float(speed)

    def real_seconds(self, sim_dt_s: float) -> float:
        """Real seconds that ``sim_dt_s`` simulated seconds take; ``inf`` when time cannot move.

        Lets a streaming thread sleep for the right wall time between sample blocks.
        """
        with self._lock:
            if self._manual or self._paused:
                return math.inf
            return max(0.0, sim_dt_s) / self._speed
