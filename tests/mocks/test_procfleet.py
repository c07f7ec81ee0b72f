"""One process per serial board: the same boards as a one-process fleet, each independent."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from firmware_protocol.fleet_contract import FleetSpec
from mocks.fleet import FleetConfig
from mocks.procfleet import ProcessFleet
from station.config import Config
from station.inspect import probe
from station.model import Target
from station.simulate import free_udp_port
from station.transport.can import CanBusHub

ARGS = ["--seed", "9", "--speed", "60"]
SPEC = FleetSpec(seed=9, speed=60.0)  # ARGS, as the children's shared spec


@pytest.fixture
def fleet(tmp_path: Path) -> Iterator[ProcessFleet]:
    port = free_udp_port()
    cfg = FleetConfig(n_serial=3, n_can=1, seed=9, speed=60.0, rundir=tmp_path / "run",
                      can_interface="udp_multicast", can_port=port)
    pf = ProcessFleet(cfg, dataclasses.replace(SPEC, can_interface="udp_multicast", can_port=port))
    pf.start()
    try:
        yield pf
    finally:
        pf.stop()


def _uid(path: str) -> str | None:
    row = probe(Target("serial", url=path), Config(), CanBusHub(), slots=False, quick=True)
    return row.get("uid")


@pytest.mark.timeout(120)
def test_each_serial_board_is_its_own_process_and_survives_the_others(fleet: ProcessFleet) -> None:
    assert [b.name for b in fleet.boards] == ["serial0", "serial1", "serial2", "can0"]
    pids = {c.pid for c in fleet.children}
    assert len(pids) == 3 and os.getpid() not in pids
    serial = [b for b in fleet.boards if b.transport == "serial"]
    assert [_uid(b.url) for b in serial] == [b.uid.hex() for b in serial]
    manifest = json.loads((Path(fleet.rundir or "") / "fleet.json").read_text())
    assert [b["uid"] for b in manifest["boards"]] == [b.uid.hex() for b in fleet.boards]

    fleet.children[1].kill()  # one board crashes (or loses power)
    fleet.children[1].wait(10)
    assert fleet.alive == [True, False, True]
    assert _uid(serial[0].url) == serial[0].uid.hex()
    assert _uid(serial[2].url) == serial[2].uid.hex()
    assert _uid(serial[1].url) is None


@pytest.mark.timeout(120)
def test_the_boards_are_the_same_whichever_way_the_fleet_runs(tmp_path: Path) -> None:
    def board_lines(*extra: str) -> list[dict[str, object]]:
        cmd = [sys.executable, "-m", "mocks", "fleet", "--serial", "2", "--can", "1", *ARGS,
               "--can-port", str(free_udp_port()), "--faults", "1:corrupt=0.001",
               "--json", "--exit-on-stdin-eof", *extra]
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert proc.stdout is not None and proc.stdin is not None
        out = []
        for line in proc.stdout:
            if line.strip() == "ready":
                break
            obj = json.loads(line)
            if "transport" in obj:
                out.append({k: obj[k] for k in ("index", "name", "uid", "serial", "truth")})
        proc.stdin.close()
        assert proc.wait(20) == 0
        return out

    per_process = board_lines("--process-per-board")
    one_process = board_lines()
    assert len(per_process) == 3
    assert per_process == one_process


def test_a_child_that_cannot_start_is_reported(tmp_path: Path) -> None:
    cfg = FleetConfig(n_serial=1, seed=1, rundir=tmp_path / "run")
    # a profile file that does not exist: the child exits at once with a clear error
    pf = ProcessFleet(cfg, FleetSpec(profile=str(tmp_path / "missing.toml")))
    with pytest.raises(Exception, match="serial board 0: its process did not start"):
        pf.start()
    assert pf.children == []
