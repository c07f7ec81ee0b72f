"""A batch's chamber in the loop: which one, its drive beside the engine, its safe end.

Why apart from :class:`~station.batch.Batch`: the chamber has a life of its own inside the
batch (opened before any board is touched, a drive thread beside the engine, left safe on
every way out, its last view kept for the summary) and its own sources (the simulated
fleet's server, ``--chamber``, ``[chamber] url``, a resumed run's record). The batch holds
one :class:`BatchChamber` and calls it at those points (station/chamber/, docs/chamber.md).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from station.batch_parts import BatchEngine, BatchFleet, SimSpec
from station.chamber.base import Chamber
from station.chamber.drive import ChamberDrive, DriveView
from station.chamber.session import attach_chamber, open_run_chamber
from station.config import Config
from station.errors import StationError
from station.model import BoardProgress, RunInfo, Step

__all__ = ["BatchChamber"]


class BatchChamber:
    """The chamber of one batch; ``event`` records what the chamber's side says."""

    def __init__(self, given_url: str, event: Callable[[str, str], None]) -> None:
        self._given_url = given_url
        self._event = event
        self._opened: Chamber | None = None
        self.drive: ChamberDrive | None = None
        """The chamber plan in the loop (station/chamber/drive.py), when a chamber is driven."""
        self.last: DriveView | None = None
        """The drive's last view once it stopped (its safe-state outcome)."""

    def open(self, config: Config, sim: SimSpec | None, info: RunInfo | None,
             fleet: BatchFleet | None) -> Chamber | None:
        """The chamber to drive: the simulated fleet's, --chamber, `[chamber] url`, or the one
        the resumed run recorded; None for a run without one. Connecting it is part of the
        start: a chamber that does not answer fails the batch before any board is touched."""
        url = ""
        kind = sim.chamber if sim is not None else ""
        if kind and fleet is not None:
            urls: Mapping[str, str] = getattr(fleet, "chamber_urls", {}) or {}  # a test's: none
            url = urls.get(kind, "")
            if not url:
                raise StationError(f"the simulated fleet serves no {kind} chamber")
        url = url or self._given_url or config.chamber.url
        if not url and info is not None:
            url = str((info.batch or {}).get("chamber") or "")
        if not url:
            return None
        self._opened = open_run_chamber(url, config, on_event=self._event)
        return self._opened

    def attach(self, engine: BatchEngine, config: Config, sim: SimSpec | None) -> str:
        """The drive for the opened chamber and the engine's boards; the note that says so."""
        chamber = self._opened
        assert chamber is not None, "attach() follows an open() that found a chamber"
        scale = float(sim.speed or 1.0) if sim is not None and sim.chamber else 1.0
        self.drive = attach_chamber(engine, chamber, config, time_scale=scale,
                                    on_event=self._event)
        return (f"chamber {chamber.url}: adaptive plan, "
                f"{config.chamber.plan_rate_c_per_min or config.chamber.max_rate_c_per_min:g}"
                " °C/min")

    def start(self) -> None:
        if self.drive is not None:
            self.drive.start()

    def stop(self) -> None:
        """Every way out of a batch passes here: the chamber is left safe (once)."""
        drive, self.drive = self.drive, None
        opened, self._opened = self._opened, None
        if drive is None:
            if opened is not None:  # opened, but the batch failed before the plan began
                opened.close()
            return
        drive.stop()
        self.last = drive.view()

    def view(self) -> DriveView | None:
        return self.drive.view() if self.drive is not None else None

    def reading(self, engine: Any, boards: Sequence[BoardProgress]) -> float | None:
        """The chamber temperature a front end shows: the drive's air, else an engine's own
        reading (a test's) if any, else the mean of the boards still running (of all, once
        every board is done)."""
        drive = self.drive
        if drive is not None:
            air = drive.view().air_c
            if air is not None:
                return float(air)
        value = getattr(engine, "chamber_temperature", None)
        if isinstance(value, int | float):
            return float(value)
        temps = [b.temperature for b in boards if b.temperature is not None and b.step != Step.DONE]
        if not temps:
            temps = [b.temperature for b in boards if b.temperature is not None]
        return sum(temps) / len(temps) if temps else None
