"""The Chamber interface every driver implements, and the readings it returns.

Why the connection handling lives here and not in each driver: the station's promise is
the same whatever the protocol. Every call has a deadline; a lost connection is reopened
and the (idempotent) request repeated once within that deadline; anything else that goes
wrong is a typed error naming the request; ``available`` says whether the chamber can be
commanded right now, so the station can pause its plan and call :meth:`Chamber.reconnect`
(bounded, never forever) instead of aborting the boards. Drivers only say how to open a
connection and how to carry out one request on it; the connection itself (deadlines, the
lock, the reopen, availability and its counters) is a :class:`~station.chamber.link.ChamberLink`
that every Chamber holds, so this module is the interface and the readings.

Thread-safe: one exchange at a time (the station's planner and a status display may share
one chamber); waiting for another exchange counts against the caller's timeout.
"""

from __future__ import annotations

import abc
import enum
import logging
import socket
import time
from dataclasses import dataclass

from station.chamber_url import ChamberUrl
from station.config_chamber import ChamberSettings
from station.errors_chamber import (
    ChamberError,
    ChamberRefused,
    ChamberTimeout,
    ChamberUnsupported,
)

from .link import AvailabilityListener, ChamberInfo, ChamberLink, ChamberStats, Deadline, LinkLost

__all__ = ["Alarm", "AvailabilityListener", "Capabilities", "Chamber", "ChamberInfo",
           "ChamberStats", "ChamberStatus", "Deadline", "LinkLost", "Phase", "SafeOutcome",
           "derive_phase"]

log = logging.getLogger(__name__)


class Phase(enum.Enum):
    """What the chamber is doing, as the station shows and plans it."""

    STOPPED = "stopped"
    """Conditioning is off (the air drifts towards the room)."""
    HEATING = "heating"
    """Running, air below the setpoint by more than the band."""
    COOLING = "cooling"
    """Running, air above the setpoint by more than the band."""
    HOLDING = "holding"
    """Running, air within the band of the setpoint."""
    ALARM = "alarm"
    """The controller reports an active alarm."""
    WAITING_OPERATOR = "waiting_operator"
    """Manual mode: the operator has been asked to act and has not confirmed yet."""
    UNKNOWN = "unknown"
    """Manual mode before any air temperature is known."""


@dataclass(frozen=True)
class Alarm:
    """One active alarm as the controller reports it."""

    source: str
    """Where it was read: ``alarm1`` (a Modbus alarm register), ``loop1 input`` (SCPI)."""
    code: int | None
    """The controller's raw code, if it has one."""
    text: str


@dataclass(frozen=True)
class Capabilities:
    """What this driver with this configuration can do; the planner asks before it relies."""

    run_stop: bool
    ramp_rate: bool
    alarms: bool
    verified_setpoint: bool
    """A written setpoint is read back from the controller (False: manual mode)."""


@dataclass(frozen=True)
class ChamberStatus:
    """One consistent look at the chamber; ``None`` where this chamber cannot say."""

    air_c: float | None
    """Air temperature; None only in manual mode before the air callback has a value."""
    setpoint_c: float | None
    """The setpoint the loop controls to right now (moves while the controller ramps)."""
    target_c: float | None
    """The final setpoint: the controller's user setpoint, or what the station last sent."""
    running: bool | None
    """Conditioning on; None when the chamber has no run/stop."""
    ramp_rate_c_per_min: float | None
    """The controller's ramp rate; None when it has none (or it is not used)."""
    alarms: tuple[Alarm, ...]
    phase: Phase
    at_s: float
    """time.monotonic() on the station when the reading completed."""
    part_c: float | None = None
    """A cascade controller's part (product) temperature, which its setpoint is for; the
    phase is then judged on it. None: no cascade loop."""


@dataclass(frozen=True)
class SafeOutcome:
    """What :meth:`Chamber.safe` did; it reports instead of raising (it runs on the way out)."""

    ok: bool
    action: str
    """``setpoint`` (sent safe_c), ``stop`` (conditioning off), ``operator`` (asked), ``none``."""
    setpoint_c: float | None
    detail: str


def derive_phase(air_c: float | None, setpoint_c: float | None, running: bool | None,
                 alarms: tuple[Alarm, ...], band_c: float) -> Phase:
    """The phase from the readings: an alarm wins, then stopped, then where the air is."""
    if alarms:
        return Phase.ALARM
    if running is False:
        return Phase.STOPPED
    if air_c is None or setpoint_c is None:
        return Phase.UNKNOWN
    if air_c < setpoint_c - band_c:
        return Phase.HEATING
    if air_c > setpoint_c + band_c:
        return Phase.COOLING
    return Phase.HOLDING


class Chamber(abc.ABC):
    """A thermal chamber the station commands. Open one with :func:`station.chamber.open_chamber`.

    Every method that talks to the chamber takes ``timeout_s`` (None: ``settings.timeout_s``)
    and either completes within it or raises a :class:`ChamberError`. After a
    :class:`ChamberLinkError` (the timeout included) or a :class:`ChamberProtocolError`,
    :attr:`available` is False until a call or :meth:`reconnect` succeeds again.
    """

    driver: str = ""

    def __init__(self, url: ChamberUrl, settings: ChamberSettings,
                 on_available: AvailabilityListener | None = None) -> None:
        self.url = url.text
        self._where = url
        self.settings = settings
        # the lambdas look the driver's methods up at each call (a test may replace one)
        self._link = ChamberLink(self.driver, self.url, settings,
                                 lambda deadline: self._open(deadline),
                                 lambda: self._close_link(), on_available)

    # -- what a driver provides -------------------------------------------------------

    @property
    @abc.abstractmethod
    def capabilities(self) -> Capabilities: ...

    @abc.abstractmethod
    def _open(self, deadline: Deadline) -> str:
        """Open the connection and check the controller; return its identity.

        Raise LinkLost when the connection cannot be made, ChamberTimeout or
        ChamberProtocolError when the controller does not answer sensibly.
        """

    @abc.abstractmethod
    def _close_link(self) -> None:
        """Close the connection (idempotent, never raises)."""

    @abc.abstractmethod
    def _read_status(self, deadline: Deadline) -> ChamberStatus: ...

    @abc.abstractmethod
    def _read_air(self, deadline: Deadline) -> float | None: ...

    @abc.abstractmethod
    def _write_setpoint(self, value_c: float, deadline: Deadline) -> None:
        """Send the setpoint and make sure the controller took it (ChamberRefused if not)."""

    def _write_run(self, on: bool, deadline: Deadline) -> None:
        raise ChamberUnsupported(f"{self.driver}: this chamber has no run/stop")

    def _write_ramp_rate(self, rate_c_per_min: float, deadline: Deadline) -> None:
        raise ChamberUnsupported(f"{self.driver}: this chamber has no ramp rate")

    def _tcp_connect(self, deadline: Deadline) -> socket.socket:
        """A TCP connection to the URL's address within the deadline (network drivers)."""
        try:
            sock = socket.create_connection((self._where.host, self._where.port),
                                            timeout=max(1e-3, deadline.remaining()))
            # a command line followed by its query line must not wait for the first one's
            # delayed ACK (Nagle): 40 ms per exchange otherwise
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            return sock
        except TimeoutError:
            raise ChamberTimeout(f"no connection to {self._where.address} within "
                                 f"{deadline.seconds:g} s", deadline.seconds) from None
        except OSError as exc:
            raise LinkLost(exc.strerror or str(exc)) from None

    # -- state ------------------------------------------------------------------------

    @property
    def available(self) -> bool:
        """True while the chamber can be commanded: connected, and the last exchange made sense."""
        return self._link.available

    @property
    def last_error(self) -> str | None:
        """Why the chamber last became unavailable (None if it never did)."""
        return self._link.last_error

    @property
    def stats(self) -> ChamberStats:
        return self._link.stats

    @property
    def info(self) -> ChamberInfo | None:
        """What answered at the last successful connection."""
        return self._link.info

    def _timeout(self, timeout_s: float | None) -> float:
        return self._link.timeout(timeout_s)

    # -- the interface ---------------------------------------------------------------

    def connect(self, timeout_s: float | None = None) -> ChamberInfo:
        """Open the connection and check the controller (units, a sane first reading)."""
        return self._link.connect(timeout_s)

    def reconnect(self, timeout_s: float | None = None) -> bool:
        """Try to (re)open the connection: at most ``reconnect_attempts`` attempts with backoff,
        never past ``timeout_s`` (None: attempts x connect_timeout_s plus the backoff).

        Returns :attr:`available`; never raises a chamber error, so a station loop can call it
        while its plan is paused. :attr:`last_error` says why it failed.
        """
        return self._link.reconnect(timeout_s)

    def close(self) -> None:
        """Close the connection; the chamber keeps doing what it was last told."""
        self._link.close()

    def __enter__(self) -> Chamber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def status(self, timeout_s: float | None = None) -> ChamberStatus:
        """Air, setpoints, run state, ramp rate, alarms and the phase, read now."""
        return self._link.exchange("status", self._read_status, timeout_s)

    def air_temperature(self, timeout_s: float | None = None) -> float | None:
        """The air temperature alone (None only in manual mode before the callback knows it)."""
        return self._link.exchange("air temperature", self._read_air, timeout_s)

    def set_setpoint(self, value_c: float, timeout_s: float | None = None) -> None:
        """Command a setpoint within the allowed range; the controller's readback is checked."""
        value = self.settings.check_setpoint(value_c)
        self._link.exchange(f"set setpoint {value:g} °C",
                       lambda d: self._write_setpoint(value, d), timeout_s)

    def run(self, timeout_s: float | None = None) -> None:
        """Switch conditioning on (the loop then controls the air to the setpoint)."""
        self._need("run_stop", "run/stop")
        self._link.exchange("run", lambda d: self._write_run(True, d), timeout_s)

    def stop(self, timeout_s: float | None = None) -> None:
        """Switch conditioning off: no heating, no cooling; the air drifts to the room."""
        self._need("run_stop", "run/stop")
        self._link.exchange("stop", lambda d: self._write_run(False, d), timeout_s)

    def set_ramp_rate(self, rate_c_per_min: float, timeout_s: float | None = None) -> None:
        """Let the controller ramp its setpoint at this rate (> 0, within max_rate_c_per_min)."""
        self._need("ramp_rate", "a ramp rate")
        rate = self.settings.check_rate(rate_c_per_min)
        self._link.exchange(f"set ramp rate {rate:g} °C/min",
                       lambda d: self._write_ramp_rate(rate, d), timeout_s)

    def _need(self, capability: str, what: str) -> None:
        if not getattr(self.capabilities, capability):
            raise ChamberUnsupported(f"{self.url}: this chamber (as configured) has no {what}")

    def safe(self, timeout_s: float | None = None) -> SafeOutcome:
        """Put the chamber in its safe state (``settings.safe_mode``); report, never raise.

        setpoint: the ramp rate is limited to max_rate_c_per_min where the controller ramps,
        then safe_c is sent; the run state is left as it is (a stopped chamber is safe too).
        stop: conditioning is switched off; a chamber without run/stop gets safe_c instead.
        The whole sequence shares one deadline (None: 3 x timeout_s).
        """
        deadline = Deadline(self._timeout(3 * self.settings.timeout_s
                                          if timeout_s is None else timeout_s))
        s = self.settings
        notes: list[str] = []
        try:
            if s.safe_mode == "stop" and self.capabilities.run_stop:
                self.stop(timeout_s=max(1e-3, deadline.remaining()))
                return SafeOutcome(True, "stop", None, "conditioning switched off")
            if s.safe_mode == "stop":
                notes.append("no run/stop on this chamber: sent the safe setpoint instead")
            if self.capabilities.ramp_rate:
                try:
                    self.set_ramp_rate(s.max_rate_c_per_min,
                                       timeout_s=max(1e-3, deadline.remaining()))
                    notes.append(f"ramp rate {s.max_rate_c_per_min:g} °C/min")
                except (ChamberRefused, ChamberUnsupported) as exc:
                    notes.append(f"ramp rate not set ({exc})")
            self.set_setpoint(s.safe_c, timeout_s=max(1e-3, deadline.remaining()))
            notes.insert(0, f"setpoint {s.safe_c:g} °C")
            return SafeOutcome(True, "setpoint", s.safe_c, "; ".join(notes))
        except ChamberError as exc:
            log.error("chamber %s: safe state not reached: %s", self.url, exc)
            return SafeOutcome(False, "setpoint" if s.safe_mode == "setpoint" else "stop",
                               s.safe_c if s.safe_mode == "setpoint" else None,
                               "; ".join([*notes, f"failed: {exc}"]))

    def _status(self, *, air_c: float | None, setpoint_c: float | None, target_c: float | None,
                running: bool | None, ramp_rate_c_per_min: float | None,
                alarms: tuple[Alarm, ...], phase: Phase | None = None,
                part_c: float | None = None) -> ChamberStatus:
        """A status with the phase derived from the readings (unless a driver knows better);
        a cascade chamber's phase is its part's, since that is what its setpoint is for."""
        if phase is None:
            phase = derive_phase(air_c if part_c is None else part_c, setpoint_c, running,
                                 alarms, self.settings.band_c)
        return ChamberStatus(air_c, setpoint_c, target_c, running, ramp_rate_c_per_min, alarms,
                             phase, time.monotonic(), part_c)
