"""A fleet whose serial boards each run in a process of their own, as real boards do.

In one process every simulated board shares one interpreter: a board that
crashes or hangs takes the others with it, and their byte streams are paced by
one GIL. Real boards are independent machines, so ``python -m mocks fleet
--process-per-board`` (and the station's ``simulate.process_per_board``) starts
one child process per serial board, each running the same
:class:`~mocks.fleet.Fleet` code restricted to its board (``FleetConfig.only``),
plus the CAN boards in this process (they share one bus anyway).

It is not the default because it costs CPU: every process ticks its own
firmware loop and carries its own interpreter. On a 2-core machine 32 serial
boards at 10× (bench part 6) took the fleet 267 CPU s instead of 125, and
only 39 of 64 boards passed, against 64 of 64 in one process. All of them read one simulated
chamber: each process's clock starts from the same monotonic epoch, and
identities, truths and faults come from the whole fleet's seed and spec, so a
board is the same board whichever way the fleet is run.

The children inherit stderr, hold this process's pipe on stdin (they stop when
it closes: a supervisor that dies takes its boards with it), and report their
board as one JSON line before ``ready``. After that they print their status
lines (``{"status": …}``, then ``{"summary": …}``), which the supervisor reads
and folds into its own :meth:`ProcessFleet.status`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import shutil
import subprocess
import threading
import time
from pathlib import Path
from typing import Any, TextIO

from firmware_protocol.errors import FleetContractError
from firmware_protocol.fleet_contract import (
    READY,
    BoardLine,
    FleetLine,
    FleetSpec,
    StatusLine,
    parse_line,
)

from .chamber import SimClock
from .errors import FleetError
from .fleet import BoardInfo, Fleet, FleetConfig, open_rundir, write_manifest

log = logging.getLogger(__name__)

#: how long a child may take to start and report its board
START_TIMEOUT_S = 60.0


class ProcessFleet:
    """Serial boards one child process each; CAN boards (if any) in this process."""

    def __init__(self, config: FleetConfig, child: FleetSpec) -> None:
        """``child``: the fleet options the children share (seed, speed, faults, profile, ...);
        each child's board, clock and rundir are added to it by :meth:`child_spec`."""
        if config.n_serial <= 0:
            raise FleetError("a process fleet needs serial boards; run CAN boards with Fleet")
        self.config = config
        self.child = child
        self.children: list[subprocess.Popen[str]] = []
        self.can_fleet: Fleet | None = None
        self.boards: list[BoardInfo] = []
        self.sweep_end_s: float | None = None
        self.rundir: Path | None = None
        self._own_rundir = False
        self.notes: list[str] = config.notes()
        self._child_status: dict[int, dict[str, Any]] = {}
        self._readers: list[threading.Thread] = []
        self._started_at = time.monotonic()

    def start(self) -> ProcessFleet:
        cfg = self.config
        self.rundir, self._own_rundir = open_rundir(cfg.rundir)
        epoch = time.monotonic()
        try:
            for index in range(cfg.n_serial):
                self.children.append(self._spawn(index, epoch))
            infos: list[BoardInfo] = []
            if cfg.n_can:
                clock = SimClock(cfg.speed, start_s=(time.monotonic() - epoch) * cfg.speed)
                can_cfg = FleetConfig(**{**vars(cfg), "only": tuple(range(cfg.n_serial, cfg.n_boards)),
                                         "clock": clock, "rundir": self.rundir})
                self.can_fleet = Fleet(can_cfg).start()
                self.sweep_end_s = self.can_fleet.sweep_end_s
                infos += self.can_fleet.boards
            for index, child in enumerate(self.children):
                info, sweep_end = _read_hello(child, index)
                infos.append(info)
                self.sweep_end_s = sweep_end if self.sweep_end_s is None else self.sweep_end_s
                assert child.stdout is not None
                reader = threading.Thread(target=self._follow, args=(index, child.stdout),
                                          name=f"board-{index}-status", daemon=True)
                reader.start()
                self._readers.append(reader)
        except BaseException:  # any failure, an interrupt too: stop what started, re-raise
            self.stop()
            raise
        self.boards = sorted(infos, key=lambda b: b.index)
        write_manifest(self.rundir, self.boards, self.sweep_end_s)
        return self

    def child_spec(self, index: int, epoch: float) -> FleetSpec:
        """The command line of serial board ``index``'s process, as the contract renders it:
        the whole fleet's counts (so it is the same board), only this one built, on the
        supervisor's clock, in the shared rundir, reporting in JSON and stopping with us."""
        cfg = self.config
        return dataclasses.replace(
            self.child, serial=cfg.n_serial, can=cfg.n_can, only=index, epoch=epoch,
            rundir=None if self.rundir is None else str(self.rundir), json=True,
            exit_on_stdin_eof=True)

    def _spawn(self, index: int, epoch: float) -> subprocess.Popen[str]:
        assert self.rundir is not None
        cmd = self.child_spec(index, epoch).command()
        return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def _follow(self, index: int, stream: TextIO) -> None:
        """Keep a child's latest status (its stdout must be read, or it would block)."""
        for line in stream:
            try:
                parsed = parse_line(line)
            except FleetContractError:
                continue
            if isinstance(parsed, StatusLine):
                self._child_status[index] = parsed.raw

    def status(self) -> dict[str, Any]:
        """The whole fleet's schedule and load: this process and every board process."""
        parts = list(self._child_status.values())
        if self.can_fleet is not None:
            parts.append(self.can_fleet.status())
        out: dict[str, Any] = {
            "t_s": round(time.monotonic() - self._started_at, 3),
            "speed": self.config.effective_speed,
            "processes": len(self.children) + 1,
        }
        for key in ("boards", "streaming", "samples", "ticks", "late_ticks", "late_samples",
                    "skipped_samples", "late_drops", "link_drops", "loop_errors"):
            out[key] = sum(int(p.get(key, 0)) for p in parts)
        for key in ("cpu_s", "tick_cpu_s"):
            out[key] = round(sum(float(p.get(key, 0.0)) for p in parts), 3)
        for key in ("lag_s", "max_lag_s"):
            out[key] = max((float(p.get(key, 0.0)) for p in parts), default=0.0)
        out["sim_t_s"] = max((float(p.get("sim_t_s", 0.0)) for p in parts), default=0.0)
        return out

    @property
    def alive(self) -> list[bool]:
        """Per serial board: is its process still running (a crashed board is a vanished board)."""
        return [c.poll() is None for c in self.children]

    def stop(self, timeout: float = 5.0) -> None:
        """Stop every board: close the children's stdin, wait, then kill; idempotent."""
        for c in self.children:
            with contextlib.suppress(OSError, ValueError):
                if c.stdin is not None:
                    c.stdin.close()
        deadline = time.monotonic() + timeout
        for c in self.children:
            try:
                c.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error("board process %d did not stop; killing it", c.pid)
                c.kill()
                c.wait(2.0)
        for reader in self._readers:  # their last line is the summary
            reader.join(max(0.1, deadline - time.monotonic()))
        self._readers = []
        for c in self.children:
            with contextlib.suppress(OSError, ValueError):
                if c.stdout is not None:
                    c.stdout.close()
        self.children = []
        if self.can_fleet is not None:
            self.can_fleet.stop(timeout)
            self._child_status[-1] = self.can_fleet.status()  # its final figures
            self.can_fleet = None
        if self._own_rundir and self.rundir is not None:
            shutil.rmtree(self.rundir, ignore_errors=True)
            self._own_rundir = False


def _read_hello(child: subprocess.Popen[str], index: int) -> tuple[BoardInfo, float | None]:
    """The child's board line and its sweep line, up to ``ready``."""
    assert child.stdout is not None
    info: BoardInfo | None = None
    sweep_end: float | None = None
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        line = child.stdout.readline()
        if not line:
            break
        parsed = parse_line(line)
        if parsed == READY:
            if info is None:
                break
            return info, sweep_end
        if isinstance(parsed, BoardLine):
            info = BoardInfo.from_line(parsed)
        elif isinstance(parsed, FleetLine):
            sweep_end = parsed.sweep_end_s
    code = child.poll()
    raise FleetError(f"serial board {index}: its process did not start"
                     + (f" (exit code {code})" if code is not None else " in time"))
