"""What a board's runner may ask of the run it belongs to: the one seam between them.

Why a Protocol and not the engine itself: a runner that can reach the engine
reaches everything (other boards, the bank, the store) and tests need the
whole engine, ports and threads included, to drive one board through its
steps. Through this narrow interface a test drives a runner with a fake run
and a fake link in milliseconds, and the engine can change without a runner
noticing.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from firmware_protocol.estimator import SensorFit
from firmware_protocol.services import Identity
from station.config import Config
from station.model import BoardResult, NvmOutcome, Point, ResumeEntry, Step, Target
from station.run.collect import Collector
from station.transport.base import BoardLink

__all__ = ["BoardContext"]


class BoardContext(Protocol):
    """The run as one board sees it."""

    @property
    def index(self) -> int:
        """The board's index in the run (the journal's and the record's key)."""

    @property
    def config(self) -> Config: ...

    @property
    def force(self) -> bool:
        """Write boards that failed their limits (`--force`)."""

    @property
    def collector(self) -> Collector:
        """This board's share of the pump."""

    @property
    def stream_rate_hz(self) -> int:
        """The rate this board streams at: its share of its link (station/run/budget.py)."""

    def no_data_s(self) -> float:
        """Real seconds of silence after which a streaming board counts as lost (its own
        patience plus any lag its simulator reports: simulator lag is not a board fault)."""

    def run_aborted(self) -> bool:
        """The operator aborted the whole run (each board stops at its next step)."""

    def abort_reason(self) -> str:
        """Why the run was aborted: the operator, or a stop signal by name (station/run/stop.py)."""

    def simulator_lag_s(self) -> float:
        """How far behind its schedule the simulated fleet runs now (real s; 0 for real
        boards): one of the figures a board's data is checked against (`[integrity]`)."""

    def secret(self) -> bytes:
        """The product secret (raises SecurityError when none is configured)."""

    def open_link(self, target: Target) -> BoardLink:
        """A new, unopened link to a target (the run's CAN buses are shared)."""

    def spare_ports(self, target: Target) -> list[str]:
        """Serial ports where a lost board may have reappeared (no other board holds them)."""

    def claim_uid(self, uid: bytes) -> None:
        """Refuse a UID another board of the run already has (raises DeviceError)."""

    def resume_entry(self, uid_hex: str) -> ResumeEntry | None:
        """What an interrupted run left of this board (matched by UID, taken once)."""

    def restore_points(self) -> list[Point]:
        """Points journaled earlier (resume) or kept by a retry, put back into the bank."""

    def fit(self) -> dict[str, tuple[SensorFit, np.ndarray]]:
        """This board's fit and state per sensor, read from the bank together."""

    def event(self, level: str, message: str) -> None:
        """Append to the run's log."""

    def step(self, step: Step) -> None:
        """Record the board's step (what a resume continues from)."""

    def identified(self, target: Target, identity: Identity) -> None:
        """Record who the board is and where it sits."""

    def nvm(self, outcome: NvmOutcome) -> None:
        """Record the NVM transaction so far (as found, as left)."""

    def finished(self, result: BoardResult) -> None:
        """The board is done: record its result."""
