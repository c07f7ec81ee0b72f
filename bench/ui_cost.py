"""What the TUI costs the host: CPU of the engine, the UI and the fleet at N boards, CLI vs TUI.

Runs one batch under `station calibrate` and one under `station tui` (in a tmux server of
its own, driven from the keyboard as an operator would), samples every process of the
station's tree from ``/proc/<pid>/stat`` (user + system) once a second, and prints one
table row per front end: wall time, CPU seconds and mean cores of the engine process,
the UI process (the TUI's own; none under the CLI) and the simulated fleet, and the
verdict counts. The UI's cost per board and refresh is what `simulate.ui_board_events_per_s`
(station/config.py) is derived from (BENCHMARKS.md).

    python -m bench.ui_cost [--serial 32] [--can 32] [--seed 41] [--front cli,tui]

Not part of the suite: one run takes minutes and its figures depend on the machine.

Measured 2026-12-24 ~02:06-02:50 UTC on this 2-core machine (AMD EPYC, load 1-4 from other
work), `python -m bench.ui_cost` (32 serial + 32 CAN, seed 41, shipped settings; cores are
CPU seconds over the run's wall time, the TUI's from the moment the batch was confirmed):

| front | UI term | wall s | engine | UI | fleet | all | UI ms a board a refresh | verdicts |
|---|---|---|---|---|---|---|---|---|
| cli | - | 89 | 0.39 | - | 0.20 | 0.59 | - | 64 pass at x55 |
| tui | none (before) | 84 | 0.43 | 0.12 | 0.22 | 0.77 | 0.92 | 64 pass at x55 |
| cli | - | 84 | 0.41 | - | 0.20 | 0.62 | - | 64 pass at x55 |
| tui | 75 a board | 141 | 0.37 | 0.10 | 0.20 | 0.67 | 0.80 | 64 pass at x31 |
| tui | 65 a board (shipped) | 139 | 0.36 | 0.10 | 0.20 | 0.66 | 0.80 | 64 pass at x32 |

(the first TUI row's UI figure also counts the UI's start-up.)
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

TICK = os.sysconf("SC_CLK_TCK")
#: the TUI's refresh (station/tui/app.py's timer)
REFRESH_HZ = 2.0


def _stat(pid: int) -> tuple[int, float] | None:
    """(parent pid, user + system CPU seconds) of a live process."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[1]), (int(fields[11]) + int(fields[12])) / TICK


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@dataclass
class Tree:
    """The last CPU figure seen of every process under a root, by role."""

    root: int
    engine_in_root: bool
    cpu: dict[int, float] = field(default_factory=dict)
    role: dict[int, str] = field(default_factory=dict)
    baseline: dict[int, float] = field(default_factory=dict)

    def sample(self) -> None:
        parents: dict[int, int] = {}
        cpu: dict[int, float] = {}
        for name in os.listdir("/proc"):
            if name.isdigit():
                st = _stat(int(name))
                if st is not None:
                    parents[int(name)], cpu[int(name)] = st
        for pid in cpu:
            p, seen = pid, set()
            while p not in (0, 1) and p not in seen and p != self.root:
                seen.add(p)
                p = parents.get(p, 0)
            if p != self.root:
                continue
            self.cpu[pid] = cpu[pid]
            if pid not in self.role:
                self.role[pid] = self._role_of(pid)

    def _role_of(self, pid: int) -> str:
        cmd = _cmdline(pid)
        if pid == self.root:
            return "engine" if self.engine_in_root else "ui"
        if "mocks" in cmd or "qemu" in cmd:
            return "fleet"
        if "resource_tracker" in cmd:
            return "other"
        return "engine" if "python" in cmd or "station" in cmd else "other"

    def totals(self) -> dict[str, float]:
        out: dict[str, float] = {"engine": 0.0, "ui": 0.0, "fleet": 0.0, "other": 0.0}
        for pid, c in self.cpu.items():
            out[self.role[pid]] += c - self.baseline.get(pid, 0.0)
        return out


def _verdicts(out: Path) -> str:
    """The outcomes of the run the station recorded in `out`, and the speed it picked."""
    from station.store import RecordStore

    db = out / "station.db"
    if not db.exists():
        return "no record"
    with RecordStore(db) as store:
        runs = store.runs()
        if not runs:
            return "no run"
        run = store.load_run(runs[-1].run_id)
    counts: dict[str, int] = {}
    for b in run.boards:
        counts[b.outcome.value] = counts.get(b.outcome.value, 0) + 1
    speed = (run.info.batch.get("plan") or {}).get("speed")
    return " ".join(f"{k} {v}" for k, v in sorted(counts.items())) + f" at x{speed:g}"


def run_cli(exe: list[str], args: list[str], out: Path) -> tuple[float, Tree, str]:
    t0 = time.monotonic()
    # to a file: a pipe nobody reads fills up and blocks the station's progress output
    with (out / "calibrate.log").open("w") as log:
        proc = subprocess.Popen([*exe, "calibrate", *args, "--output-dir", str(out)],
                                stdout=log, stderr=subprocess.STDOUT)
        tree = Tree(proc.pid, engine_in_root=True)
        while proc.poll() is None:
            tree.sample()
            time.sleep(1.0)
    return time.monotonic() - t0, tree, _verdicts(out) + f" (exit {proc.returncode})"


def run_tui(exe: list[str], args: list[str], out: Path, timeout_s: float) -> tuple[float, Tree, str]:
    sock = f"imucal-uicost-{os.getpid()}"

    def tmux(*a: str) -> str:
        return subprocess.run(["tmux", "-L", sock, *a], capture_output=True, text=True,
                              timeout=20).stdout

    cmd = " ".join([*exe, "tui", *args, "--output-dir", str(out), "--operator", "bench",
                    "--lot", "UI"])
    tmux("new-session", "-d", "-s", "ui", "-x", "130", "-y", "45",
         f"cd {out} && XDG_CONFIG_HOME={out / 'xdg'} exec {cmd}")
    try:
        root = int(tmux("display-message", "-p", "-t", "ui", "#{pane_pid}").strip())
        tree = Tree(root, engine_in_root=False)

        def screen() -> str:
            return tmux("capture-pane", "-p", "-t", "ui")

        deadline = time.monotonic() + 60
        while "press s to start" not in screen() and time.monotonic() < deadline:
            time.sleep(0.5)
        tmux("send-keys", "-t", "ui", "s")
        deadline = time.monotonic() + 20
        while "Start a batch" not in screen() and time.monotonic() < deadline:
            time.sleep(0.5)
        tree.sample()
        tree.baseline = dict(tree.cpu)  # the UI's start-up (imports, first screen) is not the run's
        t0 = time.monotonic()
        tmux("send-keys", "-t", "ui", "Enter")
        text = ""
        while time.monotonic() - t0 < timeout_s:
            tree.sample()
            text = screen()
            if "database" in text:
                break
            time.sleep(1.0)
        wall = time.monotonic() - t0
        tree.sample()
        tmux("send-keys", "-t", "ui", "q")
        time.sleep(3)
        return wall, tree, _verdicts(out)
    finally:
        tmux("kill-server")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--serial", type=int, default=32)
    ap.add_argument("--can", type=int, default=32)
    ap.add_argument("--seed", type=int, default=41)
    ap.add_argument("--front", default="cli,tui")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("extra", nargs="*", help="more station arguments (after --)")
    a = ap.parse_args(argv)
    station = shutil.which("station")
    exe = [station] if station else [sys.executable, "-m", "station"]
    args = ["--simulate", str(a.serial), "--simulate-can", str(a.can), "--seed", str(a.seed),
            "--no-plots", *a.extra]
    boards = a.serial + a.can
    print(f"boards {boards}; `station <front> {' '.join(args)}`; {os.cpu_count()} cores")
    print("| front | wall s | engine cores | UI cores | fleet cores | station+UI+fleet | "
          "UI ms CPU per board per refresh | verdicts |")
    print("|---|---|---|---|---|---|---|---|")
    for front in a.front.split(","):
        with tempfile.TemporaryDirectory(prefix=f"uicost-{front}-") as tmp:
            if front == "cli":
                wall, tree, verdicts = run_cli(exe, args, Path(tmp))
            else:
                wall, tree, verdicts = run_tui(exe, args, Path(tmp), a.timeout)
            t = tree.totals()
        per = 1000 * t["ui"] / (wall * REFRESH_HZ * boards) if t["ui"] else 0.0
        print(f"| {front} | {wall:.0f} | {t['engine'] / wall:.2f} | {t['ui'] / wall:.2f} |"
              f" {t['fleet'] / wall:.2f} | {(t['engine'] + t['ui'] + t['fleet']) / wall:.2f} |"
              f" {per:.3f} | {verdicts} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
