"""The ``[chamber]`` section: which chamber, how patient to be with it, and what it may be told.

Why the section lives here and station/config.py only names it: the drivers take these
settings as they are, so the defaults and their documentation exist once. The guard band
(range, rate) is checked here, before anything is sent, so no driver can forget it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .errors import ChamberConfigError, ChamberLimitError
from .registers import RegisterMap
from .url import parse_url

SAFE_MODES = ("setpoint", "stop")


@dataclass(frozen=True)
class ChamberSettings:
    url: str = ""
    """The chamber the station drives: modbus-tcp://HOST[:502][?unit=1],
    scpi-tcp://HOST[:5025][?loop=1&output=1] or manual:// (docs/chamber.md); empty = none."""
    timeout_s: float = 2.0
    """One exchange with the chamber (a read, or a write and its readback), real seconds."""
    connect_timeout_s: float = 3.0
    """Opening the connection and checking the controller (units, a first reading)."""
    reconnect_attempts: int = 3
    """Connection attempts of one reconnect() before it gives up for now; the station pauses
    its plan (the boards go on collecting) and calls it again later."""
    reconnect_backoff_s: float = 0.5
    """Wait after the first failed attempt of a reconnect(), doubled after each further one."""
    safe_mode: str = "setpoint"
    """What safe() does on every way out (end, abort, Ctrl-C, crash): setpoint = drive the
    air to safe_c (ramp limited to max_rate_c_per_min where the controller ramps), stop =
    switch conditioning off (the air drifts to the room)."""
    safe_c: float = 25.0
    """The safe temperature: near the room, so the boards can be taken out without frost or
    burns."""
    min_c: float = -40.0
    """No setpoint below this is ever sent."""
    max_c: float = 85.0
    """No setpoint above this is ever sent."""
    max_rate_c_per_min: float = 3.0
    """The fastest air rate the station may ask for (a controller's ramp rate, or a planned
    step of the setpoint)."""
    band_c: float = 0.5
    """Air within this of the setpoint is 'holding' rather than heating or cooling."""
    plan_rate_c_per_min: float = 0.0
    """The rate the adaptive plan moves the setpoint at (station/chamber/plan.py); 0 =
    max_rate_c_per_min."""
    plan_margin_c: float = 8.0
    """How far beyond the span the completion rules ask for the plan's extremes lie."""
    plan_lead_c: float = 3.0
    """The planned setpoint never leads the air by more than this (a slow chamber is not
    outrun; the air never moves faster than the plan's rate)."""
    soak_rate_c_per_min: float = 0.1
    """A board whose own temperature moves slower than this has settled (soak detection)."""
    soak_window_s: float = 120.0
    """Board seconds over which that rate is fitted."""
    plan_interval_s: float = 5.0
    """Chamber seconds between two plan steps (a simulated chamber's are faster; at
    least 0.1 real seconds)."""
    retry_interval_s: float = 5.0
    """Real seconds between two reconnect() attempts while the chamber is away (the plan is
    paused meanwhile, the boards go on collecting)."""
    modbus: RegisterMap = field(default_factory=RegisterMap)
    """modbus-tcp:// only: where the loop lives in the controller's registers."""

    def problems(self) -> list[tuple[str, str]]:
        """(key, reason) for every setting that cannot work; keys are relative to [chamber]."""
        out: list[tuple[str, str]] = []

        def need(ok: bool, key: str, why: str) -> None:
            if not ok:
                out.append((key, why))

        if self.url:
            try:
                parse_url(self.url)
            except ChamberConfigError as exc:
                out.append(("url", str(exc)))
        for name in ("timeout_s", "connect_timeout_s"):
            value = getattr(self, name)
            need(math.isfinite(value) and value > 0, name, "must be a number of seconds > 0")
        need(self.reconnect_attempts >= 1, "reconnect_attempts", "must be >= 1")
        need(math.isfinite(self.reconnect_backoff_s) and self.reconnect_backoff_s >= 0,
             "reconnect_backoff_s", "must be >= 0")
        need(self.safe_mode in SAFE_MODES, "safe_mode", "setpoint or stop")
        for name in ("safe_c", "min_c", "max_c", "band_c"):
            need(math.isfinite(getattr(self, name)), name, "must be a finite number")
        need(self.min_c < self.max_c, "min_c", f"must be below max_c ({self.max_c:g})")
        need(self.min_c <= self.safe_c <= self.max_c, "safe_c",
             f"must be within min_c..max_c ({self.min_c:g}..{self.max_c:g})")
        need(math.isfinite(self.max_rate_c_per_min) and self.max_rate_c_per_min > 0,
             "max_rate_c_per_min", "must be a number > 0")
        need(self.band_c > 0, "band_c", "must be > 0")
        rate_ok = math.isfinite(self.max_rate_c_per_min) and self.max_rate_c_per_min > 0
        need(math.isfinite(self.plan_rate_c_per_min) and 0 <= self.plan_rate_c_per_min
             and (not rate_ok or self.plan_rate_c_per_min <= self.max_rate_c_per_min),
             "plan_rate_c_per_min", f"must be 0..max_rate_c_per_min ({self.max_rate_c_per_min:g})")
        for name in ("plan_margin_c",):
            need(math.isfinite(getattr(self, name)) and getattr(self, name) >= 0, name,
                 "must be a number >= 0")
        for name in ("plan_lead_c", "soak_rate_c_per_min", "soak_window_s", "plan_interval_s",
                     "retry_interval_s"):
            need(math.isfinite(getattr(self, name)) and getattr(self, name) > 0, name,
                 "must be a number > 0")
        out.extend((f"modbus.{key}", why) for key, why in self.modbus.problems())
        return out

    def check(self) -> None:
        """Raise the first problem as a ChamberConfigError naming ``chamber.<key>``."""
        for key, why in self.problems():
            raise ChamberConfigError(f"chamber.{key}: {why}", key=f"chamber.{key}")

    def check_setpoint(self, value_c: float) -> float:
        """The setpoint as a float if the guard band allows it; ChamberLimitError otherwise."""
        if isinstance(value_c, bool) or not isinstance(value_c, int | float) \
                or not math.isfinite(value_c):
            raise ChamberLimitError(f"setpoint {value_c!r} is not a finite number")
        if not self.min_c <= value_c <= self.max_c:
            raise ChamberLimitError(
                f"setpoint {value_c:g} °C outside the allowed range {self.min_c:g}..{self.max_c:g}"
                " °C (chamber.min_c, chamber.max_c)")
        return float(value_c)

    def check_rate(self, rate_c_per_min: float) -> float:
        """The rate as a float if it is > 0 and within max_rate_c_per_min."""
        if isinstance(rate_c_per_min, bool) or not isinstance(rate_c_per_min, int | float) \
                or not math.isfinite(rate_c_per_min) or rate_c_per_min <= 0:
            raise ChamberLimitError(f"ramp rate {rate_c_per_min!r} must be a number > 0 °C/min")
        if rate_c_per_min > self.max_rate_c_per_min:
            raise ChamberLimitError(
                f"ramp rate {rate_c_per_min:g} °C/min above the allowed "
                f"{self.max_rate_c_per_min:g} °C/min (chamber.max_rate_c_per_min)")
        return float(rate_c_per_min)
