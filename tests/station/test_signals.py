"""SIGTERM, SIGHUP and SIGINT end a run the way Ctrl-C does, in the CLI and in the TUI.

Each case runs the real `station` command on a real pty that is its controlling terminal
(SIGHUP is the kernel's: the test closes the pty's master, as a closed terminal window
does). One simulated board answers every request 150 ms late, so its NVM transaction
lasts seconds; the signal is sent once the station's own record shows the board inside
it (step write/commit/readback). What must hold: exit status 4, the run recorded as ended
and aborted, the board's write proven (verified) rather than left half done, the
simulated fleet gone; a second signal is answered with what the station still waits for.
"""

from __future__ import annotations

import fcntl
import os
import signal
import sqlite3
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from station.simulate import free_udp_port
from station.store import RecordStore

#: steps well inside the NVM transaction (after the unlock, before the proof is done)
INSIDE = ("write", "commit", "readback")
PROFILE = """start_c = 10
[[segment]]
ramp = 50
rate = 10
[[segment]]
soak = 900
"""


def _config(tmp_path: Path) -> Path:
    profile = tmp_path / "profile.toml"
    profile.write_text(PROFILE, encoding="utf-8")
    cfg = tmp_path / "station.toml"
    cfg.write_text(
        "[station]\nplots = false\n"
        f"[can]\nport = {free_udp_port()}\n"
        f"[simulate]\nprofile = \"{profile}\"\nspeed = 60.0\n"
        "[completion]\nmin_points_per_piece = 5\nmin_span_low_c = 8.0\nmin_span_high_c = 8.0\n",
        encoding="utf-8")
    return cfg


def _argv(front: str, tmp_path: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "station", front, "--config", str(_config(tmp_path)),
            "--simulate", "1", "--faults", "slow=150", "--operator", "op1", "--lot", "L1",
            "--output-dir", str(out)]


def _start(pty: Pty, tui: bool) -> None:
    """Start the batch: the TUI from its keys (s, Enter); the CLI starts on its own."""
    if tui:
        _wait(lambda: "press s" in pty.text(), 60, "the TUI's first screen", pty)
        pty.send(b"s")
        _wait(lambda: "Start a batch" in pty.text(), 30, "the start dialog", pty)
        time.sleep(0.3)
        pty.send(b"\r")


def _until_inside_the_transaction(pty: Pty, db: Path, tui: bool) -> None:
    """Start the batch and wait for board 0's NVM write."""
    _start(pty, tui)
    _wait(lambda: _step_of(db) in INSIDE, 90, "board 0 inside its NVM transaction", pty)


def _stop(pty: Pty, sig: signal.Signals) -> None:
    """SIGHUP as a closed terminal sends it (the kernel's); any other from outside."""
    if sig == signal.SIGHUP:
        pty.hang_up()
    else:
        pty.proc.send_signal(sig)


def _the_run(db: Path) -> tuple[Any, Any]:
    """The one run the station recorded: its info and its result."""
    with RecordStore(db) as store:
        (info,) = store.runs()
        return info, store.load_run(info.run_id)


class Pty:
    """A command on a pty that is its controlling terminal, its output read in a thread."""

    def __init__(self, argv: list[str], cwd: Path, cols: int = 130, rows: int = 45) -> None:
        master, slave = os.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))

        def controlling_tty() -> None:  # in the child: a session whose terminal is the pty
            os.setsid()
            fcntl.ioctl(0, termios.TIOCSCTTY, 0)

        env = {**os.environ, "TERM": "xterm-256color", "COLUMNS": str(cols), "LINES": str(rows)}
        self.proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, cwd=cwd,
                                     env=env, preexec_fn=controlling_tty)
        os.close(slave)
        self.master: int | None = master
        self.output = bytearray()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while self.master is not None:
            try:
                data = os.read(self.master, 65536)
            except OSError:
                return
            if not data:
                return
            self.output += data

    def send(self, keys: bytes) -> None:
        assert self.master is not None
        os.write(self.master, keys)

    def hang_up(self) -> None:
        """Close the terminal: the kernel sends SIGHUP to its foreground process group."""
        master, self.master = self.master, None
        if master is not None:
            os.close(master)

    def text(self) -> str:
        return self.output.decode("utf-8", "replace")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.hang_up()


def _step_of(db: Path, board: int = 0) -> str | None:
    if not db.exists():
        return None
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=0.2) as con:
            row = con.execute("SELECT step FROM steps WHERE board = ? ORDER BY updated_ns DESC",
                              (board,)).fetchone()
    except sqlite3.Error:
        return None
    return str(row[0]) if row else None


def _run_ended(db: Path) -> bool:
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=0.2) as con:
            row = con.execute("SELECT ended FROM runs").fetchone()
    except sqlite3.Error:
        return False
    return bool(row and row[0])


def _said(db: Path, start: str) -> bool:
    """True when the station's record has a run event starting with `start`."""
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=0.2) as con:
            row = con.execute("SELECT 1 FROM events WHERE board IS NULL AND message LIKE ?",
                              (start + "%",)).fetchone()
    except sqlite3.Error:
        return False
    return row is not None


def _wait(cond: object, timeout: float, what: str, pty: Pty) -> None:
    deadline = time.monotonic() + timeout
    while not cond():  # type: ignore[operator]
        if pty.proc.poll() is not None:
            raise AssertionError(f"{what}: the station exited ({pty.proc.returncode}):\n{pty.text()[-3000:]}")
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout:g} s:\n{pty.text()[-3000:]}")
        time.sleep(0.02)


def _fleet_processes(tmp_path: Path) -> list[int]:
    """Processes whose command line names this test's directory, the station's excepted."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode("utf-8", "replace")
        except OSError:
            continue
        if "mocks" in cmd and str(tmp_path) in cmd:
            out.append(int(entry.name))
    return out


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("front", "sig", "twice"), [
    pytest.param(front, sig, twice, id=f"{front}-{sig.name}" + ("-twice" if twice else ""))
    for front, sig, twice in (
        ("calibrate", signal.SIGTERM, True),
        ("calibrate", signal.SIGHUP, False),
        ("calibrate", signal.SIGINT, False),
        ("tui", signal.SIGTERM, False),
        ("tui", signal.SIGHUP, True),
        ("tui", signal.SIGINT, False),
    )
])
def test_a_signal_aborts_safely_while_a_board_is_inside_its_nvm_transaction(
    tmp_path: Path, front: str, sig: signal.Signals, twice: bool
) -> None:
    out = tmp_path / "out"
    db = out / "station.db"
    argv = _argv(front, tmp_path, out)
    pty = Pty(argv, tmp_path)
    try:
        _until_inside_the_transaction(pty, db, front == "tui")
        _stop(pty, sig)
        if twice:
            # once the first is handled (a second one sent earlier merges with it)
            _wait(lambda: _said(db, f"{sig.name}: aborting"), 30, "the first signal answered", pty)
            assert _step_of(db) not in (None, "done"), "the proof ended before the second signal"
            pty.proc.send_signal(sig)
        rc = pty.proc.wait(90)
    finally:
        pty.close()
    assert rc == 4, pty.text()[-3000:]
    info, run = _the_run(db)
    assert info.ended and run.aborted
    (board,) = run.boards
    # the write the signal found under way was proven, not left half done
    assert board.nvm.written and board.nvm.verified, (board.outcome, board.reasons)
    assert _fleet_processes(tmp_path) == []
    # what the station said is in the run's record (the terminal may be gone), and on the
    # terminal while it is there
    with RecordStore(db) as store:
        said = [message for _, _, message in store.load_events(info.run_id)]
    first = f"{sig.name}: aborting the batch: boards stop at their next step, the records are kept;" \
        " waiting for the NVM transaction of board 0 to finish its proof"
    assert said.count(first) == 1, said
    again = f"{sig.name} again: still stopping safely; waiting for the NVM transaction of board 0" \
        " to finish its proof (the station does not cut it short)"
    assert (again in said) == twice, said
    if front == "calibrate" and sig != signal.SIGHUP:
        assert first in " ".join(pty.text().split()), pty.text()[-3000:]
    if front == "tui":
        log = (out / "tui.log").read_text(encoding="utf-8")
        assert first in log and (again in log) == twice, log[-3000:]



@pytest.mark.timeout(120)
def test_a_tui_killed_outright_leaves_its_engine_to_save_the_batch(tmp_path: Path) -> None:
    """SIGKILL cannot be handled: the engine process sees its app gone, aborts the batch,
    lets the NVM transaction finish its proof, records the run and stops the fleet."""
    out = tmp_path / "out"
    db = out / "station.db"
    argv = _argv("tui", tmp_path, out)
    pty = Pty(argv, tmp_path)
    try:
        _until_inside_the_transaction(pty, db, tui=True)
        pty.proc.kill()
        assert pty.proc.wait(10) == -signal.SIGKILL
    finally:
        pty.close()
    deadline = time.monotonic() + 60
    while (_fleet_processes(tmp_path) or not _run_ended(db)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _fleet_processes(tmp_path) == []
    info, run = _the_run(db)
    assert info.ended and run.aborted
    (board,) = run.boards
    assert board.nvm.written and board.nvm.verified, (board.outcome, board.reasons)


@pytest.mark.timeout(90)
@pytest.mark.parametrize(("front", "sig"), [("calibrate", signal.SIGTERM), ("tui", signal.SIGHUP)],
                         ids=["calibrate-SIGTERM", "tui-SIGHUP"])
def test_a_board_a_signal_stopped_names_the_signal_not_the_operator(
    tmp_path: Path, front: str, sig: signal.Signals
) -> None:
    out = tmp_path / "out"
    db = out / "station.db"
    argv = [a for a in _argv(front, tmp_path, out) if a != "slow=150"]
    argv.remove("--faults")
    pty = Pty(argv, tmp_path)
    try:
        _start(pty, front == "tui")
        _wait(lambda: _step_of(db) == "collect", 60, "board 0 collecting", pty)
        _stop(pty, sig)
        rc = pty.proc.wait(60)
    finally:
        pty.close()
    assert rc == 4, pty.text()[-3000:]
    _, run = _the_run(db)
    (board,) = run.boards
    assert run.aborted and board.outcome.value == "aborted"
    assert board.reasons == (f"aborted: {sig.name} received",), board.reasons
