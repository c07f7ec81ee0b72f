"""A simulated thermal chamber: a piecewise-linear temperature profile and a simulated clock.

The chamber is the one thing every simulated board shares, so it is pure data: a
:class:`Profile` maps simulated seconds to chamber air temperature and never changes. The
boards' own thermal lag lives in :mod:`mocks.physics`; the pace of simulated time lives in
:class:`SimClock`, so a 90-minute sweep can run in seconds of wall time, or step by step
under a test's control.

:class:`ChamberModel` is the other kind of chamber: one that is commanded (setpoints,
run/stop, a controller ramp) and whose air follows at a limited rate, on the same clock;
:mod:`mocks.chamber_servers` puts it behind Modbus TCP and SCPI for the station's drivers.

Profile file format (TOML)::

    start_c = 25            # chamber temperature at t = 0, °C

    [[segment]]
    ramp = -20              # target, °C
    rate = 3                # °C per minute (or: duration = 900, seconds)

    [[segment]]
    soak = 600              # hold the current temperature this many seconds
"""

from __future__ import annotations

import bisect
import math
import re
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any, Literal, overload

import numpy as np
import numpy.typing as npt

from .errors import ConfigError, ProfileError, UsageError

__all__ = ["Segment", "Profile", "SimClock", "AirSpec", "AirState", "ChamberModel", "ModelAlarm"]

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

    def hold(self, real_s: float) -> None:
        """Let ``real_s`` real seconds pass without simulated time: a simulator that could
        not run for a while (an overloaded machine) holds its chamber rather than skip
        ahead, so its boards never miss what that stretch would have made. No-op on a
        manual or paused clock."""
        if real_s <= 0 or not math.isfinite(real_s):
            return
        with self._lock:
            if not (self._manual or self._paused):
                self._base_real += real_s

    def real_seconds(self, sim_dt_s: float) -> float:
        """Real seconds that ``sim_dt_s`` simulated seconds take; ``inf`` when time cannot move.

        Lets a streaming thread sleep for the right wall time between sample blocks.
        """
        with self._lock:
            if self._manual or self._paused:
                return math.inf
            return max(0.0, sim_dt_s) / self._speed


# -- a chamber that follows setpoints -----------------------------------------------------


@dataclass(frozen=True)
class AirSpec:
    """What a simulated chamber can do: how fast its air moves and how it settles.

    The air follows the controller's active setpoint u(t) as

        dT/dt = clamp((u − T) / settle_tau_s, ±max_rate_c_per_min / 60)

    limited by the heater's and compressor's capacity far from the setpoint and settling
    exponentially near it; with conditioning off (stopped, or an alarm) it drifts to
    ``ambient_c`` with ``idle_tau_s``.
    """

    max_rate_c_per_min: float = 5.0
    """The fastest the air can heat or cool."""
    settle_tau_s: float = 60.0
    """Time constant of the approach near the setpoint (0 < tau)."""
    ambient_c: float = 23.0
    """The room the chamber drifts to when it is not conditioning."""
    idle_tau_s: float = 1800.0
    """Time constant of that drift."""
    min_setpoint_c: float = -70.0
    """The controller's own setpoint range: a setpoint outside is refused."""
    max_setpoint_c: float = 180.0
    start_c: float | None = None
    """Air at the start (None = ambient_c); the setpoint starts there too."""
    running: bool = False
    """Conditioning at the start (a chamber that was just switched on is not)."""
    alarm_at_s: float | None = None
    """Simulated time at which an alarm fires (fault injection); None = never."""
    alarm_code: int = 7
    """Code of that alarm (Watlow's 'alarm high')."""

    def __post_init__(self) -> None:
        for name in ("max_rate_c_per_min", "settle_tau_s", "idle_tau_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {v!r}")
        for name in ("ambient_c", "min_setpoint_c", "max_setpoint_c"):
            if not _finite(getattr(self, name)):
                raise ConfigError(f"{name} must be finite, got {getattr(self, name)!r}")
        if self.min_setpoint_c >= self.max_setpoint_c:
            raise ConfigError("min_setpoint_c must be below max_setpoint_c")
        if self.start_c is not None and not _finite(self.start_c):
            raise ConfigError(f"start_c must be finite, got {self.start_c!r}")
        if self.alarm_at_s is not None and not _finite(self.alarm_at_s):
            raise ConfigError(f"alarm_at_s must be finite, got {self.alarm_at_s!r}")


@dataclass(frozen=True)
class ModelAlarm:
    """An active alarm of the simulated controller."""

    code: int
    text: str


@dataclass(frozen=True)
class AirState:
    """The simulated chamber at one simulated time."""

    t_s: float
    air_c: float
    setpoint_c: float
    """The user setpoint (what was last commanded)."""
    active_setpoint_c: float
    """Where the controller's setpoint is now (ramping towards setpoint_c)."""
    running: bool
    ramp_rate_c_per_min: float | None
    alarms: tuple[ModelAlarm, ...]


@dataclass(frozen=True)
class _Piece:
    """The chamber from ``t_s`` on, until the next command: everything needed to evaluate it."""

    t_s: float
    air_c: float
    active_c: float
    setpoint_c: float
    ramp_c_per_min: float | None
    running: bool
    alarms: tuple[ModelAlarm, ...]


class ChamberModel:
    """A chamber whose air follows commanded setpoints, on the fleet's :class:`SimClock`.

    Why closed form: the air at any time is computed exactly from the last command (a
    rate-limited first-order approach to a setpoint that is constant or ramps at the
    controller's rate), so the result does not depend on how often anyone looks, and
    boards, servers and tests asking at different moments see one consistent chamber.
    Every command starts a new piece; :meth:`air_c` answers for any time since the start
    (after now: what happens if nothing more is commanded). Thread-safe.
    """

    def __init__(self, clock: SimClock, spec: AirSpec | None = None) -> None:
        self.clock = clock
        self.spec = spec if spec is not None else AirSpec()
        start = self.spec.ambient_c if self.spec.start_c is None else float(self.spec.start_c)
        self._lock = threading.Lock()
        self._pieces: list[_Piece] = [
            _Piece(clock.now(), start, start, start, None, self.spec.running, ())]
        self._alarm_pending = self.spec.alarm_at_s is not None

    # -- reading ---------------------------------------------------------------------

    def now(self) -> float:
        return self.clock.now()

    @property
    def start_s(self) -> float:
        """Simulated time at which this chamber started (no air is known before)."""
        return self._pieces[0].t_s

    def state(self, t_s: float | None = None) -> AirState:
        """The chamber at ``t_s`` (None = now)."""
        with self._lock:
            t = self._time(t_s)
            piece = self._piece_at(t)
            air, active = self._evaluate(piece, t)
            return AirState(t, air, piece.setpoint_c, active, piece.running,
                            piece.ramp_c_per_min, piece.alarms)

    def air_c(self, t_s: float | None = None) -> float:
        """Air temperature at ``t_s`` (None = now)."""
        return self.state(t_s).air_c

    @overload
    def temperature(self, t_s: float) -> float: ...

    @overload
    def temperature(self, t_s: npt.ArrayLike) -> FloatArray: ...

    def temperature(self, t_s: float | npt.ArrayLike) -> float | FloatArray:
        """Air at simulated time(s) ``t_s``, with :meth:`Profile.temperature`'s signature.

        Why: what a board sits in is "a chamber temperature over time"; with this a board
        can follow a commanded chamber where it followed a fixed profile.
        """
        if np.ndim(t_s) == 0 and not isinstance(t_s, np.ndarray):
            return self.air_c(float(t_s))  # type: ignore[arg-type]
        t = np.asarray(t_s, dtype=np.float64)
        return np.array([self.air_c(float(x)) for x in t.ravel()],
                        dtype=np.float64).reshape(t.shape)

    def _time(self, t_s: float | None) -> float:
        now = self.clock.now()
        self._fire_alarm(now)
        if t_s is None:
            return now
        if not math.isfinite(t_s) or t_s < self._pieces[0].t_s:
            raise UsageError(f"t_s={t_s!r} is before the chamber started "
                             f"({self._pieces[0].t_s:g})")
        return float(t_s)

    def _piece_at(self, t: float) -> _Piece:
        starts = [p.t_s for p in self._pieces]
        return self._pieces[max(0, bisect.bisect_right(starts, t) - 1)]

    # -- commands --------------------------------------------------------------------

    def set_setpoint(self, value_c: float) -> None:
        """A new user setpoint; outside the controller's range is refused (ConfigError)."""
        s = self.spec
        if not (_finite(value_c) and s.min_setpoint_c <= value_c <= s.max_setpoint_c):
            raise ConfigError(f"setpoint {value_c!r} outside the controller's range "
                              f"{s.min_setpoint_c:g}..{s.max_setpoint_c:g} °C")
        self._command(setpoint_c=float(value_c))

    def set_ramp_rate(self, rate_c_per_min: float | None) -> None:
        """Ramp the active setpoint at this rate (°C/min); None or 0: jump to the setpoint."""
        if rate_c_per_min is not None and not (_finite(rate_c_per_min) and rate_c_per_min >= 0):
            raise ConfigError(f"ramp rate must be a finite number >= 0, got {rate_c_per_min!r}")
        self._command(ramp_c_per_min=None if not rate_c_per_min else float(rate_c_per_min))

    def run(self) -> None:
        """Conditioning on (refused while an alarm is active: clear it first)."""
        with self._lock:
            now = self._time(None)
            if self._piece_at(now).alarms:
                raise UsageError("the chamber has an active alarm: clear it before running")
            self._commit(now, running=True)

    def stop(self) -> None:
        """Conditioning off: the air drifts to the room."""
        self._command(running=False)

    def raise_alarm(self, code: int | None = None, text: str = "alarm high (simulated)") -> None:
        """An alarm now: the controller switches conditioning off (its safe state)."""
        alarm = ModelAlarm(self.spec.alarm_code if code is None else int(code), text)
        with self._lock:
            now = self._time(None)
            self._commit(now, running=False, alarms=(*self._piece_at(now).alarms, alarm))

    def clear_alarms(self) -> None:
        """The operator resets the alarms; conditioning stays off until :meth:`run`."""
        self._command(alarms=())

    def _command(self, **change: Any) -> None:
        with self._lock:
            self._commit(self._time(None), **change)

    def _fire_alarm(self, now: float) -> None:
        at = self.spec.alarm_at_s
        if self._alarm_pending and at is not None and now >= at:
            self._alarm_pending = False
            t = max(at, self._pieces[-1].t_s)
            alarms = (*self._pieces[-1].alarms,
                      ModelAlarm(self.spec.alarm_code, "alarm high (simulated)"))
            self._commit(t, running=False, alarms=alarms)

    def _commit(self, t: float, **change: Any) -> None:
        last = self._pieces[-1]
        if t < last.t_s:
            raise UsageError(f"command at t={t:g} before the last one at {last.t_s:g}")
        air, active = self._evaluate(last, t)
        piece = _Piece(t, air, active, last.setpoint_c, last.ramp_c_per_min, last.running,
                       last.alarms)
        piece = replace(piece, **change)
        if piece.ramp_c_per_min is None:
            piece = replace(piece, active_c=piece.setpoint_c)
        if t == last.t_s:
            self._pieces[-1] = piece
        else:
            self._pieces.append(piece)

    # -- the physics -----------------------------------------------------------------

    def _evaluate(self, p: _Piece, t: float) -> tuple[float, float]:
        """(air, active setpoint) at ``t`` >= the piece's start."""
        s = self.spec
        dt = t - p.t_s
        gap = p.setpoint_c - p.active_c
        if p.ramp_c_per_min is None or gap == 0.0:
            ramp_s, slope = 0.0, 0.0
        else:
            slope = math.copysign(p.ramp_c_per_min / 60.0, gap)
            ramp_s = gap / slope
        active = p.setpoint_c if dt >= ramp_s else p.active_c + slope * dt
        if not p.running:
            drift = s.ambient_c + (p.air_c - s.ambient_c) * math.exp(-dt / s.idle_tau_s)
            return drift, active
        # e = target - air, evolved over the ramping part, then with the target held.
        e = p.active_c - p.air_c
        first = min(dt, ramp_s)
        e = self._error_after(e, slope, first)
        if dt > first:
            e = self._error_after(e, 0.0, dt - first)
        return active - e, active

    def _error_after(self, e: float, a: float, dt: float) -> float:
        """Error (target − air) after ``dt`` s with the target moving at ``a`` °C/s.

        de/dt = a − clamp(e/τ, ±R): linear while saturated (|e| >= Rτ), exponential towards
        aτ inside; each regime is exact, and at most a few switches can happen.
        """
        tau = self.spec.settle_tau_s
        r = self.spec.max_rate_c_per_min / 60.0
        edge = r * tau
        for _ in range(8):
            if dt <= 0:
                return e
            if abs(e) > edge * (1 + 1e-12):
                sign = math.copysign(1.0, e)
                rate = a - r * sign
                if sign * rate >= 0:  # the target runs away at least as fast as the air
                    return e + rate * dt
                t_edge = (abs(e) - edge) / (-sign * rate)
                if t_edge >= dt:
                    return e + rate * dt
                e, dt = sign * edge, dt - t_edge
                continue
            e_inf = a * tau
            if abs(e_inf) < edge:
                return e_inf + (e - e_inf) * math.exp(-dt / tau)
            bound = math.copysign(edge, e_inf)
            ratio = (bound - e_inf) / (e - e_inf)
            t_edge = -tau * math.log(ratio) if 0 < ratio < 1 else 0.0
            if t_edge >= dt:
                return e_inf + (e - e_inf) * math.exp(-dt / tau)
            e, dt = bound * (1 + 2e-12), dt - t_edge
        return e  # pragma: no cover - the regimes above settle in at most three switches
