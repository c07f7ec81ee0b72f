"""--simulate: start the mock fleet in its own process and turn it into targets.

Why a separate process: the boards then reach the station only through real
ptys and a real (udp_multicast) CAN bus, exactly the code paths real hardware
takes, and the fleet's CPU does not share the station's interpreter lock.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import IO, Any

from .config import Config
from .engine import Target
from .errors import StationError


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class SimulatedFleet:
    process: subprocess.Popen[str]
    targets: list[Target]
    boards: list[dict[str, Any]]
    sweep_end_s: float | None
    stderr_lines: list[str] = field(default_factory=list)

    def stop(self) -> None:
        if self.process.stdin is not None:
            try:
                self.process.stdin.close()
            except OSError:
                pass
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5)


def _drain(stream: IO[str], sink: list[str]) -> None:
    for line in stream:
        sink.append(line.rstrip())
        del sink[:-200]


def start_fleet(
    config: Config,
    serial: int,
    can: int,
    seed: int = 1,
    faults: str = "",
    replay: str = "",
    timeout: float = 30.0,
    extra_env: dict[str, str] | None = None,
    extra_args: Sequence[str] = (),
) -> SimulatedFleet:
    """Start `python -m mocks fleet` and read one JSON line per board until 'ready'."""
    port = config.can.port or free_udp_port()
    cmd = [
        sys.executable, "-m", "mocks", "fleet",
        "--serial", str(serial), "--can", str(can), "--seed", str(seed), "--json",
        "--speed", f"{config.simulate.speed:g}",
        "--can-interface", "udp_multicast", "--can-channel", config.can.channel,
        "--can-port", str(port), "--exit-on-stdin-eof",
    ]
    if config.simulate.process_per_board:
        cmd.append("--process-per-board")
    if faults:
        cmd += ["--faults", faults]
    if config.simulate.profile:
        cmd += ["--profile", config.simulate.profile]
    if replay:
        cmd += ["--replay", replay]
    cmd += list(extra_args)  # e.g. ["--protocol", "1.0"]
    env = dict(os.environ)
    env.update(extra_env or {})
    proc = subprocess.Popen(
        # stdin is a pipe only we hold: if this process dies, the fleet sees EOF and stops
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.PIPE,
        text=True, env=env,
    )
    assert proc.stdout is not None and proc.stderr is not None
    err: list[str] = []
    threading.Thread(target=_drain, args=(proc.stderr, err), daemon=True).start()
    boards: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout
    sweep_end: float | None = None
    ready = False
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        line = line.strip()
        if not line:
            continue
        if line == "ready":
            ready = True
            break
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            continue
        if obj.get("ready"):
            sweep_end = obj.get("sweep_end_s", sweep_end)
            ready = True
            break
        if "transport" in obj:
            boards.append(obj)
        elif "sweep_end_s" in obj:
            sweep_end = float(obj["sweep_end_s"])
    if not ready:
        proc.kill()
        raise StationError("simulated fleet did not start: " + " | ".join(err[-5:]))
    threading.Thread(target=_drain, args=(proc.stdout, []), daemon=True).start()
    if sweep_end is None:
        sweep_end = _profile_duration(config)
    targets = []
    for b in boards:
        if b["transport"] == "serial":
            targets.append(Target("serial", url=b["url"], truth=b.get("truth")))
        else:
            targets.append(
                Target(
                    "can", interface=b["interface"], channel=str(b["channel"]),
                    node_id=int(b["node_id"]), port=int(b.get("port") or port),
                    truth=b.get("truth"),
                )
            )
    return SimulatedFleet(proc, targets, boards, sweep_end, err)


def _profile_duration(config: Config) -> float | None:
    try:
        from mocks.chamber import Profile
    except ImportError:  # pragma: no cover
        return None
    p = Profile.from_file(config.simulate.profile) if config.simulate.profile else Profile.default()
    return float(p.duration_s)
