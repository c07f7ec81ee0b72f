"""What a report asks of the records: one filter, the same for a station's file and the factory.

Why one frozen value with its own predicates: the SQLite store filters in Python
and the central store pushes the same filter into SQL, then applies these very
predicates to what comes back, so both answer the same question the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, date, datetime, time, timedelta

from station.errors import InputError
from station.model import BoardResult, RunInfo

__all__ = ["RunQuery", "parse_when"]


def parse_when(text: str, *, end: bool = False, what: str = "date") -> datetime:
    """An ISO date or date-time (UTC when it has no zone); a bare date as ``end`` is its last instant."""
    try:
        if len(text) == 10:
            d = date.fromisoformat(text)
            t = datetime.combine(d, time(0, 0), UTC)
            return t + timedelta(days=1) - timedelta(microseconds=1) if end else t
        value = datetime.fromisoformat(text)
    except ValueError:
        raise InputError(f"{what}: {text!r} is not an ISO date (2026-12-13) or date-time") from None
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def started_at(info: RunInfo) -> datetime | None:
    try:
        value = datetime.fromisoformat(info.started)
    except ValueError:
        return None
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


@dataclass(frozen=True)
class RunQuery:
    """Runs and boards to report; an empty field matches everything."""

    run_id: str | None = None
    serial: str | None = None
    uid: str | None = None
    lot: str | None = None
    station: str | None = None
    operator: str | None = None
    since: datetime | None = None
    until: datetime | None = None

    @property
    def across_runs(self) -> bool:
        """Asks about more than one run (anything but a run id and, within it, a serial)."""
        return any(v is not None for v in (self.uid, self.lot, self.station, self.operator,
                                            self.since, self.until))

    @property
    def filters_boards(self) -> bool:
        return self.serial is not None or self.uid is not None

    def matches_info(self, info: RunInfo) -> bool:
        if self.run_id is not None and info.run_id != self.run_id:
            return False
        for want, have in ((self.lot, info.lot), (self.station, info.station_id),
                           (self.operator, info.operator)):
            if want is not None and want != have:
                return False
        if self.since is not None or self.until is not None:
            at = started_at(info)
            if at is None:
                return False
            if self.since is not None and at < self.since:
                return False
            if self.until is not None and at > self.until:
                return False
        return True

    def matches_board(self, b: BoardResult) -> bool:
        if self.serial is not None and b.serial != self.serial:
            return False
        return not (self.uid is not None and (b.uid or "").lower() != self.uid.lower())
