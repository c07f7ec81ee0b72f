"""The connection under every chamber driver: deadlines, one exchange at a time, one reopen.

Why apart from the :class:`~station.chamber.base.Chamber` interface: what the station
promises about a chamber connection is the same whatever the protocol, and it is a state
machine of its own (open or not, available or not, why not, how often each thing happened)
that the drivers must not touch. :class:`ChamberLink` keeps that state and runs every
exchange: a deadline for the whole call, the lock (waiting for another exchange counts
against the caller's timeout), one reopen-and-repeat when the connection was lost (every
request is idempotent), and every failure turned into a typed error naming the request.
A driver gives it only how to open the connection and how to close it; the Chamber gives
it the body of each request.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TypeVar

from station.config_chamber import ChamberSettings
from station.errors_chamber import (
    ChamberError,
    ChamberLinkError,
    ChamberProtocolError,
    ChamberRefused,
    ChamberTimeout,
)

__all__ = ["AvailabilityListener", "ChamberInfo", "ChamberLink", "ChamberStats", "Deadline",
           "LinkLost"]

log = logging.getLogger(__name__)

T = TypeVar("T")

#: Called with (available, reason) each time availability changes; it runs in the thread
#: that noticed and must not block.
AvailabilityListener = Callable[[bool, str], None]


@dataclass(frozen=True)
class ChamberInfo:
    """What answered at the URL."""

    driver: str
    url: str
    identity: str
    """The controller's own identification (``*IDN?``), or what the driver knows of it."""


@dataclass(frozen=True)
class ChamberStats:
    """Counters of the connection, for records and for tests that assert on what happened."""

    exchanges: int = 0
    """Requests that completed (an answer that made sense, or a refusal)."""
    connects: int = 0
    """Connections opened and checked, the first one included."""
    disconnects: int = 0
    """Connections given up: lost, timed out, or dropped after nonsense."""
    timeouts: int = 0
    protocol_errors: int = 0
    refusals: int = 0


class LinkLost(Exception):
    """Raised by a driver when the connection broke (reset, closed by the peer, refused).

    Internal to the drivers: :class:`ChamberLink` turns it into a reconnect and, when that
    does not help within the deadline, into :class:`ChamberLinkError`.
    """


class Deadline:
    """An absolute end on the monotonic clock, so nested waits share one timeout."""

    def __init__(self, seconds: float) -> None:
        self.seconds = float(seconds)
        self.end = time.monotonic() + self.seconds

    def remaining(self) -> float:
        return max(0.0, self.end - time.monotonic())

    def expired(self) -> bool:
        return time.monotonic() >= self.end

    def capped(self, seconds: float) -> Deadline:
        """A deadline that ends ``seconds`` from now or at this one's end, whichever is first."""
        inner = Deadline(min(seconds, self.remaining()))
        inner.seconds = min(seconds, self.seconds)
        return inner


class ChamberLink:
    """One chamber connection's state and every exchange on it (thread-safe).

    ``opener`` opens the connection and checks the controller within a deadline and
    returns its identity (raising LinkLost, ChamberTimeout or ChamberProtocolError);
    ``closer`` closes it (idempotent, never raises).
    """

    def __init__(self, driver: str, url: str, settings: ChamberSettings,
                 opener: Callable[[Deadline], str], closer: Callable[[], None],
                 on_available: AvailabilityListener | None = None) -> None:
        self.driver = driver
        self.url = url
        self.settings = settings
        self._opener = opener
        self._closer = closer
        self._on_available = on_available
        self._lock = threading.RLock()
        self._open = False
        self._available = False
        self._last_error: str | None = None
        self._stats = ChamberStats()
        self._info: ChamberInfo | None = None

    # -- state ------------------------------------------------------------------------

    @property
    def available(self) -> bool:
        return self._available

    @property
    def last_error(self) -> str | None:
        return self._last_error

    @property
    def stats(self) -> ChamberStats:
        return self._stats

    @property
    def info(self) -> ChamberInfo | None:
        return self._info

    def _count(self, **inc: int) -> None:
        self._stats = replace(self._stats, **{k: getattr(self._stats, k) + v
                                              for k, v in inc.items()})

    def _set_available(self, available: bool, reason: str) -> None:
        if not available:
            self._last_error = reason
        if available == self._available:
            return
        self._available = available
        log.log(logging.INFO if available else logging.WARNING, "chamber %s %s: %s", self.url,
                "available" if available else "unavailable", reason)
        if self._on_available is not None:
            try:
                self._on_available(available, reason)
            except Exception:  # a listener's bug must not break the chamber
                log.exception("chamber availability listener failed")

    def _drop(self, reason: str) -> None:
        if self._open:
            self._count(disconnects=1)
        self._open = False
        self._closer()
        self._set_available(False, reason)

    # -- the exchange ----------------------------------------------------------------

    def timeout(self, timeout_s: float | None) -> float:
        """``timeout_s`` checked (None: ``settings.timeout_s``); ValueError if it is no timeout."""
        t = self.settings.timeout_s if timeout_s is None else timeout_s
        if not (isinstance(t, int | float) and math.isfinite(t) and t > 0):
            raise ValueError(f"timeout_s must be a number > 0, got {timeout_s!r}")
        return float(t)

    def _acquire(self, what: str, deadline: Deadline) -> None:
        if not self._lock.acquire(timeout=deadline.remaining()):
            raise ChamberTimeout(
                f"{what}: another exchange with {self.url} did not finish within "
                f"{deadline.seconds:g} s", deadline.seconds)

    def _open_link(self, what: str, deadline: Deadline) -> None:
        inner = deadline.capped(self.settings.connect_timeout_s)
        try:
            identity = self._opener(inner)
        except LinkLost as exc:
            self._closer()
            reason = f"{what}: cannot connect to {self.url}: {exc}"
            self._set_available(False, reason)
            raise ChamberLinkError(reason) from None
        except (ChamberTimeout, ChamberProtocolError) as exc:
            self._closer()
            self._count(**({"timeouts": 1} if isinstance(exc, ChamberTimeout)
                           else {"protocol_errors": 1}))
            self._set_available(False, f"{what}: {exc}")
            raise
        except ChamberError:
            self._closer()
            raise
        except Exception as exc:  # a driver bug must not take the station down
            self._closer()
            log.exception("chamber %s: opening failed unexpectedly", self.url)
            reason = f"{what}: opening {self.url}: unexpected {type(exc).__name__}: {exc}"
            self._count(protocol_errors=1)
            self._set_available(False, reason)
            raise ChamberProtocolError(reason) from exc
        except BaseException:  # KeyboardInterrupt and the like: close, and let it through
            self._closer()
            raise
        self._open = True
        self._count(connects=1)
        self._info = ChamberInfo(self.driver, self.url, identity)

    def exchange(self, what: str, body: Callable[[Deadline], T], timeout_s: float | None) -> T:
        """Run one request ``body`` within ``timeout_s``: opened first if need be, repeated
        once on a lost connection, every failure a ChamberError naming ``what``."""
        deadline = Deadline(self.timeout(timeout_s))
        self._acquire(what, deadline)
        try:
            for attempt in (1, 2):
                if not self._open:
                    self._open_link(what, deadline)
                try:
                    result = body(deadline)
                except LinkLost as exc:
                    reason = f"{what}: connection to {self.url} lost: {exc}"
                    self._drop(reason)
                    if attempt == 1 and not deadline.expired():
                        continue  # every request is idempotent: reopen and repeat it once
                    raise ChamberLinkError(reason) from None
                except ChamberTimeout as exc:
                    self._count(timeouts=1)
                    self._drop(f"{what}: {exc}")
                    raise
                except ChamberProtocolError as exc:
                    self._count(protocol_errors=1)
                    self._drop(f"{what}: {exc}")
                    raise
                except ChamberRefused:
                    self._count(exchanges=1, refusals=1)
                    raise
                except ChamberError:
                    raise
                except Exception as exc:  # a driver bug must not take the station down
                    log.exception("chamber %s: %s failed unexpectedly", self.url, what)
                    self._count(protocol_errors=1)
                    reason = f"{what}: unexpected {type(exc).__name__}: {exc}"
                    self._drop(reason)
                    raise ChamberProtocolError(reason) from exc
                self._count(exchanges=1)
                self._set_available(True, f"{what}: answered")
                return result
            raise AssertionError("unreachable")  # pragma: no cover
        finally:
            self._lock.release()

    # -- opening and closing ---------------------------------------------------------

    def connect(self, timeout_s: float | None = None) -> ChamberInfo:
        """Open the connection and check the controller, within ``timeout_s``
        (None: ``settings.connect_timeout_s``)."""
        deadline = Deadline(self.timeout(
            self.settings.connect_timeout_s if timeout_s is None else timeout_s))
        self._acquire("connect", deadline)
        try:
            if not self._open:
                self._open_link("connect", deadline)
            self._set_available(True, "connected")
            assert self._info is not None
            return self._info
        finally:
            self._lock.release()

    def reconnect(self, timeout_s: float | None = None) -> bool:
        """Bounded attempts with backoff (see :meth:`Chamber.reconnect`); never raises a
        chamber error, returns whether the chamber is available."""
        s = self.settings
        if timeout_s is None:
            timeout_s = s.reconnect_attempts * s.connect_timeout_s + s.reconnect_backoff_s * (
                2 ** max(0, s.reconnect_attempts - 1) - 1)
        deadline = Deadline(self.timeout(timeout_s))
        try:
            self._acquire("reconnect", deadline)
        except ChamberTimeout:
            return self._available
        try:
            if self._open and self._available:
                return True
            self._drop(self._last_error or "reconnect requested")
            for attempt in range(s.reconnect_attempts):
                try:
                    self._open_link("reconnect", deadline)
                    self._set_available(True, "reconnected")
                    return True
                except ChamberError as exc:
                    log.info("chamber %s: reconnect attempt %d/%d failed: %s", self.url,
                             attempt + 1, s.reconnect_attempts, exc)
                if attempt + 1 < s.reconnect_attempts:
                    pause = s.reconnect_backoff_s * 2 ** attempt
                    if pause >= deadline.remaining():
                        break
                    time.sleep(pause)
                if deadline.expired():
                    break
            return False
        finally:
            self._lock.release()

    def close(self) -> None:
        """Close the connection (no availability event: the station closed it itself)."""
        with self._lock:
            self._open = False
            self._closer()
            self._available = False
