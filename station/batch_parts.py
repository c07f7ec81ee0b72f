"""What a :class:`~station.batch.Batch` is made of: its simulation and the three parts it drives.

The batch is handed its engine, fleet and store by factories (tests hand it fakes), so
it names them by what it calls, as Protocols: :class:`BatchEngine` (station/run/engine.py
is the real one), :class:`BatchFleet` (station/simulate.py's :class:`SimulatedFleet`, or a
fleet in the test's own process) and :class:`BatchStore` (station/store/). What a
simulated batch asks of its fleet is a :class:`SimSpec`, which is also what the run
records, so a resumed run starts the same boards again.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from station.model import BoardProgress, Point, RunInfo, RunResult, Target
from station.run.engine import BoardView
from station.run.recorder import Recorder
from station.store import RecordSink, RecordSource

__all__ = ["BatchEngine", "BatchFleet", "BatchStore", "FleetBoard", "SimSpec"]


@dataclass(frozen=True)
class SimSpec:
    """A batch's simulated boards: what it asks of the fleet and records in the run.

    ``speed`` and ``can_buses`` are filled in once the link budget has chosen them,
    ``rundir`` once the run has its id; ``chamber`` is ``modbus`` or ``text`` when the
    fleet serves the chamber the station drives.
    """

    serial: int = 0
    can: int = 0
    seed: int = 1
    faults: str = ""
    replay: str = ""
    firmware: str = "python"
    """The boards' protocol side: "python" (the reference) or "c" (the C firmware core)."""
    qemu: int = 0
    """Emulated Cortex-M4 boards (the C firmware image in QEMU), on their own."""
    qemu_machine: str = "mps2-an386"
    """Their QEMU machine: mps2-an386 or netduinoplus2 (the STM32F405 port)."""
    speed: float | None = None
    can_buses: int | None = None
    rundir: str | None = None
    chamber: str = ""

    def to_record(self) -> dict[str, Any]:
        """The run record's ``simulate`` (the keys of the records before this type)."""
        out: dict[str, Any] = {"serial": self.serial, "can": self.can, "seed": self.seed,
                               "faults": self.faults, "replay": self.replay}
        if self.firmware != "python":
            out["firmware"] = self.firmware
        if self.qemu:
            out["qemu"] = self.qemu
            if self.qemu_machine != "mps2-an386":
                out["qemu_machine"] = self.qemu_machine
        for key in ("can_buses", "speed", "rundir"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        if self.chamber:
            out["chamber"] = self.chamber
        return out

    @classmethod
    def from_record(cls, d: Mapping[str, Any]) -> SimSpec:
        """The inverse of :meth:`to_record`, for a resumed run's record."""
        return cls(
            serial=int(d.get("serial") or 0), can=int(d.get("can") or 0),
            seed=int(d.get("seed") or 0), faults=str(d.get("faults") or ""),
            replay=str(d.get("replay") or ""), firmware=str(d.get("firmware") or "python"),
            qemu=int(d.get("qemu") or 0),
            qemu_machine=str(d.get("qemu_machine") or "mps2-an386"),
            speed=None if d.get("speed") is None else float(d["speed"]),
            can_buses=None if d.get("can_buses") is None else int(d["can_buses"]),
            rundir=None if not d.get("rundir") else str(d["rundir"]),
            chamber=str(d.get("chamber") or ""),
        )

    def firmware_args(self) -> tuple[str, ...]:
        """The fleet's options for the boards' firmware: the C core behind the mock
        boards, or the boards emulated in QEMU (``--qemu N``)."""
        args: tuple[str, ...] = ()
        if self.firmware != "python":
            args += ("--firmware", self.firmware)
        if self.qemu:
            args += ("--qemu", str(self.qemu))
            if self.qemu_machine != "mps2-an386":
                args += ("--qemu-machine", self.qemu_machine)
        return args

    def chamber_args(self) -> tuple[str, ...]:
        """A fleet that serves its chamber on loopback for --simulate-chamber."""
        if not self.chamber:
            return ()
        return ("--chamber-modbus" if self.chamber == "modbus" else "--chamber-text", "127.0.0.1:0")


class FleetBoard(Protocol):
    """What the batch reads of one simulated board (its link's rate, for the budget)."""

    @property
    def baud(self) -> int | None: ...

    @property
    def bitrate(self) -> int | None: ...


class BatchFleet(Protocol):
    """A running simulated fleet, as the batch uses it."""

    @property
    def targets(self) -> Sequence[Target]: ...

    @property
    def boards(self) -> Sequence[FleetBoard]: ...

    @property
    def sweep_end_s(self) -> float | None: ...

    def set_speed(self, speed: float) -> bool: ...

    def stop(self) -> None: ...


class BatchEngine(Protocol):
    """The run of the batch's boards (station/run/engine.py), as the batch uses it."""

    info: RunInfo
    store: RecordSink | None
    abort_event: threading.Event
    recorder: Recorder

    def start(self) -> None: ...

    def wait(self, timeout: float | None = None) -> bool: ...

    def abort(self, reason: str = ...) -> None: ...

    def abort_board(self, index: int) -> None: ...

    def retry_board(self, index: int, keep_points: bool | None = None) -> bool: ...

    def snapshot(self) -> list[BoardProgress]: ...

    def points_of(self, index: int) -> list[Point]: ...

    def board_view(self, index: int) -> BoardView | None: ...

    def note_batch(self, key: str, value: Any) -> None: ...

    def close(self) -> None: ...

    def result(self) -> RunResult: ...


class BatchStore(RecordSink, RecordSource, Protocol):
    """The run's record: written by the engine, read back by a resume, closed by the batch."""

    def close(self) -> None: ...
