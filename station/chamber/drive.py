"""The chamber in the run: one thread that reads the chamber and the boards, steps the plan
and sends its setpoints; it pauses (never aborts anything) while the chamber is away, and it
leaves the chamber safe on every way out.

Why a thread of its own and not part of the pump: chamber exchanges take up to
``[chamber] timeout_s`` and a reconnect several seconds; the pump feeds every board's
samples and must never wait for a chamber. The drive reaches the run only through a
``boards`` callable (what each board has collected), and the run reaches the drive only
through :meth:`ChamberDrive.view`, :meth:`ChamberDrive.collect_until` (when a board may
stop collecting), :meth:`ChamberDrive.held_back` (whether its windows count yet) and
:meth:`ChamberDrive.rearm` (whether a board may be retried), so the engine holds no chamber
logic.

Guarded runs (station/chamber/guard.py): a start band held for a soak time before the plan
begins, and until then no board's window counts (what the boards see is the chamber getting
there); a controller alarm that pauses the plan and, when it lasts, makes the chamber safe;
and a stall abort. A fault ends the plan: every board stops collecting and ends ERROR with
the reason (``on_fault``), since a faulty chamber says nothing about the boards. A board
retried after a fault starts clean once the chamber is healthy again (:meth:`rearm`: the
fault is cleared and the guard, start condition included, and the plan begin anew); while it
is still faulted the retry is refused with the fault's reason.

Safety: :meth:`ChamberDrive.stop` (the end of the run, an abort, Ctrl-C, the batch's
``finally``) and a crash of the drive's own thread call :meth:`Chamber.safe` once; the
outcome is kept in the view so the front end can tell the operator to act when it failed.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from station.errors_chamber import (
    ChamberLimitError,
    ChamberLinkError,
    ChamberProtocolError,
    ChamberRefused,
    ChamberUnsupported,
)

from .base import Chamber, ChamberStatus, SafeOutcome
from .guard import Guard, Verdict
from .history import BoardHistory, BoardReading, board_air
from .hooks import DriveHooks
from .plan import PlanBoard, Planner, PlanPhase, PlanStep
from .safety import SafeOnce, still_faulty

__all__ = ["BoardReading", "ChamberDrive", "DriveView"]

log = logging.getLogger(__name__)

#: Manual mode: the operator is asked for a new setpoint only when it moved this far.
MANUAL_STEP_C = 5.0


@dataclass(frozen=True)
class DriveView:
    """The chamber line of a front end, copied out in one go."""

    url: str
    available: bool
    setpoint_c: float | None
    air_c: float | None
    phase: str
    """The plan's phase: ramp, soak, paused, done; or starting."""
    chamber_phase: str
    """The chamber's own phase (heating, cooling, holding, …), '' before the first reading."""
    reason: str
    """Why the station waits (the plan's reason), or what went wrong."""
    remaining_s: float | None
    """Real seconds the plan still expects (chamber seconds / time scale)."""
    leg: int
    steps: int
    safe: SafeOutcome | None = None
    error: str = ""


class ChamberDrive:
    """Drive ``chamber`` through ``planner`` while the run lasts."""

    def __init__(self, chamber: Chamber, planner: Planner,
                 boards: Callable[[], Sequence[BoardReading]], *,
                 time_scale: float = 1.0, interval_s: float | None = None,
                 retry_interval_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 on_event: Callable[[str, str], None] | None = None,
                 on_fault: Callable[[str], None] | None = None) -> None:
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time_scale must be > 0, got {time_scale!r}")
        s = chamber.settings
        self.chamber = chamber
        self.planner = planner
        self._boards = boards
        self.time_scale = float(time_scale)
        # plan_interval_s is chamber time: a simulated chamber at x120 is stepped more often
        self.interval_s = (max(0.1, s.plan_interval_s / self.time_scale) if interval_s is None
                           else float(interval_s))
        self.retry_interval_s = (s.retry_interval_s if retry_interval_s is None
                                 else float(retry_interval_s))
        self._clock = clock
        self._hooks = DriveHooks(on_event, on_fault)
        self._guard = Guard(s)
        self._start_hold = ""  # the start condition's latest reason while it is not met
        self._joining: int | None = None  # a retried board the re-armed plan waits for
        self._fault = ""
        self._t0 = clock()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._history = BoardHistory()
        self._started = False
        self._next_retry = -math.inf
        self._last_sent: float | None = None
        self._last_step: PlanStep | None = None
        self._status: ChamberStatus | None = None
        self._done: frozenset[int] = frozenset()
        self._finished = False
        self._safe = SafeOnce(chamber, self._event)
        self._error = ""
        self._steps = 0

    # -- the run's side ------------------------------------------------------------------

    def collect_until(self, index: int) -> str:
        """Why board ``index`` may stop collecting now ('' = keep collecting)."""
        with self._lock:
            if self._fault:
                return f"chamber fault: {self._fault}"
            if self._finished:
                return "end of the chamber plan"
            if index in self._done:
                return "coverage reached both ways (chamber plan)"
        return ""

    def held_back(self) -> str:
        """Why the boards' windows do not count yet ('' = they count): until the start
        condition is met, what the boards see is the chamber getting to the start band, and
        no point of that may reach the estimator."""
        with self._lock:
            if self._guard.started:
                return ""
            return self._start_hold or "start condition: the chamber was not read yet"

    def rearm(self, index: int, timeout_s: float = 10.0) -> str:
        """Ready the drive for retrying board ``index``: '' when it may go on, else why not.

        A chamber fault is the station's, not a board's, so the retry must not inherit it.
        While the plan runs nothing changes. After a fault the chamber is read once: it must
        answer and show no alarm (a stall cannot be seen standing still: the stall rule
        judges it afresh), and then the fault is cleared and the guard (start condition
        included) and the plan begin anew; otherwise the retry is refused with the fault's
        reason and what the chamber shows now. The new plan waits for that board to be
        collecting (its retry is installed after this returns), so it cannot end at once
        for want of a board."""
        with self._lock:
            fault = self._fault
        if not fault:
            return ""
        if self._stop.is_set():
            return f"chamber fault: {fault}; the chamber drive was stopped"
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
            if thread.is_alive():
                return f"chamber fault: {fault}; the chamber drive is still stopping"
        ch = self.chamber
        still = still_faulty(ch)
        if still:
            return f"chamber fault: {fault}; {still}"
        with self._lock:
            self._guard = Guard(ch.settings)
            self.planner = Planner(self.planner.config)
            self._fault = self._error = self._start_hold = ""
            self._finished = self._started = False
            self._last_step, self._last_sent = None, None
            self._safe.reset()
            self._done = frozenset()
            self._history.clear()
            self._next_retry = -math.inf
            self._joining = index
            restart = thread is not None
            self._thread = None
        self._event("info", f"chamber healthy again after the fault ({fault}): the plan "
                            "begins anew for the retried board")
        if restart:
            self.start()
        return ""

    @property
    def finished(self) -> bool:
        return self._finished

    @property
    def fault(self) -> str:
        """Why the chamber was declared faulty ('' = it was not)."""
        return self._fault

    def view(self) -> DriveView:
        with self._lock:
            st, step = self._status, self._last_step
            return DriveView(
                url=self.chamber.url, available=self.chamber.available,
                setpoint_c=step.setpoint_c if step is not None else None,
                air_c=st.air_c if st is not None else None,
                phase=step.phase.value if step is not None else "starting",
                chamber_phase=st.phase.value if st is not None else "",
                reason=step.reason if step is not None else "connecting to the chamber",
                remaining_s=(step.remaining_s / self.time_scale) if step is not None else None,
                leg=step.leg if step is not None else 0, steps=self._steps, safe=self._safe.outcome,
                error=self._error)

    # -- lifecycle -----------------------------------------------------------------------

    def start(self) -> ChamberDrive:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="chamber-drive", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = 10.0) -> SafeOutcome | None:
        """Stop stepping and leave the chamber safe (once); the outcome, or None if it was
        already made safe by the end of the plan."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        outcome = self.make_safe()
        self.chamber.close()
        return outcome

    def make_safe(self) -> SafeOutcome | None:
        """Leave the chamber safe (once until a re-arm); None if it was already."""
        return self._safe.make_safe()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self.tick()
                if self._finished:
                    break
                self._stop.wait(self.interval_s)
        except Exception as exc:  # a bug here must still leave the chamber safe
            log.exception("chamber drive crashed")
            with self._lock:
                self._error = f"chamber drive crashed: {exc}"
        finally:
            if self._finished or self._error:
                self.make_safe()

    # -- one step --------------------------------------------------------------------------

    def chamber_time_s(self, now: float | None = None) -> float:
        return ((self._clock() if now is None else now) - self._t0) * self.time_scale

    def tick(self, now: float | None = None) -> PlanStep | None:
        """Read, plan, command: one step (the thread calls it; tests call it directly)."""
        if self._finished:  # the plan is over (done, or the chamber declared faulty)
            return self._last_step
        now = self._clock() if now is None else now
        t = self.chamber_time_s(now)
        boards = self._plan_boards()
        ch = self.chamber
        try:
            if not ch.available:
                if now < self._next_retry:
                    return self._pause(t, ch.last_error or "chamber unavailable", boards)
                self._next_retry = now + self.retry_interval_s
                if not ch.reconnect():
                    return self._pause(t, f"chamber unreachable ({ch.last_error}); retrying "
                                          f"every {self.retry_interval_s:g} s", boards)
                self._event("info", "chamber reconnected: the plan continues")
                self._last_sent = None  # make sure the controller has our setpoint
            status = ch.status()
            if self._joining is not None:  # re-armed: the retried board is installed next
                if not any(r.index == self._joining and r.collecting for r in boards):
                    with self._lock:
                        self._status = status
                    return self._pause(t, f"waiting for the retried board {self._joining}",
                                       boards)
                self._joining = None
            if not self._started:
                self._begin(status, boards)
            verdict = self._check(t, status)
            if verdict.fault:
                return self._declare_fault(t, verdict.fault, status, boards)
            if verdict.hold:
                if verdict.setpoint_c is not None:
                    self._send(verdict.setpoint_c)
                with self._lock:
                    self._status = status
                return self._pause(t, verdict.hold, boards)
            air = status.air_c if status.air_c is not None else board_air(boards)
            if air is None:
                return self._pause(t, "no air temperature known yet", boards)
            step = self.planner.step(t, air, boards)
            if step.phase == PlanPhase.DONE:
                with self._lock:
                    self._status, self._last_step = status, step
                    self._done, self._finished = step.done_boards, True
                    self._steps += 1
                self._event("info", "chamber plan complete")
                self.make_safe()
                return step
            self._send(step.setpoint_c)
            with self._lock:
                self._status, self._last_step, self._done = status, step, step.done_boards
                self._steps += 1
            return step
        except (ChamberLinkError, ChamberProtocolError) as exc:
            self._next_retry = now + self.retry_interval_s
            self._event("warning", f"chamber lost, plan paused (boards go on): {exc}")
            return self._pause(t, str(exc), boards)
        except (ChamberRefused, ChamberLimitError, ChamberUnsupported) as exc:
            self._event("warning", f"chamber refused: {exc}")
            with self._lock:
                self._error = str(exc)
            return self._last_step

    def _check(self, t: float, status: ChamberStatus) -> Verdict:
        """The guard's verdict; the start condition's holding and its end are told once."""
        guard = self._guard
        was = guard.started
        verdict = guard.check(t, status)
        with self._lock:
            told, self._start_hold = self._start_hold, "" if guard.started else verdict.hold
        if not was and guard.started:
            self._event("info", "start condition met: the boards' points count from now")
        elif not guard.started and not told and verdict.hold:
            s = self.chamber.settings
            self._event("info", f"start condition: the boards' windows are held back until the "
                                f"chamber holds {s.start_c:g} ± {s.start_band_c:g} °C for "
                                f"{s.start_soak_s:g} s")
        return verdict

    def _declare_fault(self, t: float, reason: str, status: ChamberStatus,
                       boards: Sequence[PlanBoard]) -> PlanStep:
        """The chamber cannot be trusted: boards end ERROR with the reason, chamber safe."""
        self._hooks.fault(reason)
        step = self._pause(t, reason, boards)
        with self._lock:
            self._status, self._fault, self._error = status, reason, reason
            self._finished = True
        self._event("error", f"chamber fault, boards end ERROR: {reason}")
        self.make_safe()
        return step

    def _begin(self, status: ChamberStatus, boards: Sequence[PlanBoard]) -> None:
        """First clean exchange: conditioning on, and skip the legs every board already has
        (a resumed run continues its plan)."""
        ch = self.chamber
        if ch.capabilities.run_stop and status.running is not True:  # off, or unknown
            ch.run()
        self.planner.resume_at(boards)
        self._started = True

    def _send(self, setpoint_c: float) -> None:
        """Send a changed setpoint. An operator (manual mode) is asked only every
        :data:`MANUAL_STEP_C`: a person cannot follow a ramp of tenths."""
        value = round(setpoint_c, 1)
        step = 0.05 if self.chamber.capabilities.verified_setpoint else MANUAL_STEP_C
        if self._last_sent is not None and abs(value - self._last_sent) < step:
            return
        self.chamber.set_setpoint(value)
        self._last_sent = value

    def _pause(self, t: float, reason: str, boards: Sequence[PlanBoard]) -> PlanStep:
        self.planner.pause(t)
        step = self.planner.paused(reason, boards)
        with self._lock:
            self._last_step, self._done = step, step.done_boards
        return step

    def _plan_boards(self) -> list[PlanBoard]:
        return self._history.step(self._boards())

    def _event(self, level: str, message: str) -> None:
        self._hooks.event(level, message)
