"""The station <-> simulated fleet contract (firmware_protocol/fleet_contract.py) round trips.

Both sides use the one module; these tests hold its two ends together: what the
station renders, the fleet's own parser reads back as the same spec; every line the
fleet prints parses back to the dataclass it came from; a newer contract is refused.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from firmware_protocol.errors import FleetContractError
from firmware_protocol.fleet_contract import (
    CONTRACT_VERSION,
    READY,
    BoardLine,
    ErrorLine,
    FleetLine,
    FleetSpec,
    SpeedAnswer,
    SpeedCommand,
    StatusLine,
    parse_command,
    parse_line,
)
from mocks.__main__ import _clock_command, _parser
from mocks.chamber import SimClock
from mocks.fleet import BoardInfo, Fleet, FleetConfig

FULL = FleetSpec(
    serial=3, can=2, seed=9, speed=55.0, can_interface="udp_multicast", can_channel="239.74.163.9",
    can_port=43_001, can_buses=2, can_bitrate=500_000, baud=460_800, json=True,
    exit_on_stdin_eof=True, hold_when_late=True, process_per_board=True, faults="corrupt=0.01",
    profile="profile.toml", replay="rec.csv", rundir="/tmp/fleet-x", protocol="1.0",
    start_speed=1.0, firmware="c", qemu=0, chamber_modbus="127.0.0.1:0", chamber_text="127.0.0.1:0",
)


def _parsed(spec: FleetSpec) -> FleetSpec:
    argv = spec.command(python="python")
    assert argv[:3] == ["python", "-m", "mocks"]
    return FleetSpec.from_options(vars(_parser().parse_args(argv[3:])))


def test_a_spec_the_station_renders_is_the_spec_the_fleet_parses() -> None:
    assert _parsed(FULL) == FULL
    for one in (FleetSpec(serial=1), FleetSpec(can=4, can_buses=2, start_speed=2.5),
                FleetSpec(qemu=2, json=False, exit_on_stdin_eof=False)):
        back = _parsed(one)
        # what the spec set comes back; what it left open is the fleet's default
        for name in ("serial", "can", "seed", "json", "exit_on_stdin_eof", "qemu", "start_speed"):
            assert getattr(back, name) == getattr(one, name), name


def test_a_spec_left_open_takes_the_fleets_defaults() -> None:
    ns = _parser().parse_args(FleetSpec(serial=1).argv())
    assert (ns.speed, ns.baud, ns.can_buses, ns.firmware) == (120.0, 921_600, 1, "python")
    assert ns.json and ns.exit_on_stdin_eof and not ns.hold_when_late


def test_a_board_line_round_trips_through_the_wire_and_back_to_the_board() -> None:
    fleet = Fleet(FleetConfig(n_serial=0, n_can=1, seed=5, can_interface="virtual",
                              clock=SimClock(10.0, manual=True))).start()
    try:
        info = fleet.boards[0]
        line = info.line().to_line()
        assert json.loads(line)["v"] == CONTRACT_VERSION
        parsed = parse_line(line)
        assert isinstance(parsed, BoardLine) and parsed == info.line()
        assert BoardInfo.from_line(parsed) == info and BoardInfo.from_dict(info.to_dict()) == info
        assert parsed.truth is not None and parsed.uid == info.uid.hex()
    finally:
        fleet.stop()


def test_every_line_of_the_fleet_parses_back_to_what_printed_it() -> None:
    doc = {"t_s": 2.0, "sim_t_s": 240.0, "lag_s": 0.01, "max_lag_s": 0.2, "late_ticks": 1,
           "samples": 900, "late_samples": 30, "skipped_samples": 0, "late_drops": 4,
           "cpu_s": 0.3, "held_s": 0.0, "buses": [{"bus": 0}]}
    lines = [
        FleetLine(sweep_end_s=5250.0, speed=120.0, rundir="/tmp/x", baud=921_600,
                  can_bitrate=1_000_000, can_buses=({"bus": 0, "port": 4, "boards": [1]},),
                  notes=("a note",), demo_secret="00", chamber={"modbus": "modbus://127.0.0.1:5"}),
        FleetLine(sweep_end_s=None, speed=1.0),
        StatusLine.of(doc), StatusLine.of(doc, final=True),
        SpeedAnswer(40.0, 812.5), ErrorLine("unknown command 'pause' (speed X)"),
    ]
    for line in lines:
        text = line.to_line()
        assert parse_line(text) == line, text
    status = parse_line(StatusLine.of(doc).to_line())
    assert isinstance(status, StatusLine) and status.raw["buses"] == [{"bus": 0}]
    assert parse_line("ready\n") == READY
    for other in ("serial0  /tmp/x/serial0", "[1]", "{bad", "{}", json.dumps({"status": {"t_s": 1}})):
        assert parse_line(other) is None


def test_a_line_without_a_version_is_version_1_and_a_newer_one_is_refused() -> None:
    old = json.dumps({"status": {"lag_s": 0.0, "max_lag_s": 0.0}})  # the fleet before the contract
    assert isinstance(parse_line(old), StatusLine)
    newer = json.dumps({"v": CONTRACT_VERSION + 1, "status": {"lag_s": 0.0, "max_lag_s": 0.0}})
    with pytest.raises(FleetContractError, match="contract version 2"):
        parse_line(newer)


def test_the_speed_command_round_trips_and_the_fleet_answers_through_the_contract() -> None:
    cmd = SpeedCommand(25.0)
    assert cmd.to_line() == "speed 25\n" and parse_command(cmd.to_line().split()) == cmd
    for words in (["speed"], ["pause"], ["speed", "fast"]):
        with pytest.raises(FleetContractError):
            parse_command(words)
    clock = SimClock(10.0, manual=True)
    answer = parse_line(_clock_command(clock, cmd.to_line().split()) or "")
    assert isinstance(answer, SpeedAnswer) and answer.speed == 25.0 == clock.speed
    refused = parse_line(_clock_command(clock, ["speed", "-1"]) or "")
    assert isinstance(refused, ErrorLine) and clock.speed == 25.0



def test_a_process_fleets_child_is_rendered_by_the_contract_and_parses_back() -> None:
    """--process-per-board: each child's command line is the parent's own options through
    FleetSpec, plus its board, the supervisor's clock and rundir; what the child parses is
    that spec exactly (an epoch and a speed that :g would round come through whole)."""
    from mocks.__main__ import _child_spec
    from mocks.procfleet import ProcessFleet

    parent_argv = ["fleet", "--serial", "3", "--can", "2", "--seed", "7", "--speed", "33.3333333",
                   "--faults", "1:corrupt=0.001", "--profile", "p.toml", "--first-node", "5",
                   "--status-interval", "0.25", "--protocol", "1.0", "--firmware", "c",
                   "--can-interface", "udp_multicast", "--can-port", "43010", "--can-buses", "2",
                   "--process-per-board", "--hold-when-late", "--json", "--exit-on-stdin-eof",
                   "--verbose"]
    parent = _parser().parse_args(parent_argv)
    config = FleetConfig(n_serial=3, n_can=2, seed=7)
    fleet = ProcessFleet(config, _child_spec(parent))
    fleet.rundir = Path("/tmp/fleet-run")
    epoch = 812345.678901234
    spec = fleet.child_spec(1, epoch)
    child = _parsed(spec)
    assert child == spec
    assert (child.only, child.epoch, child.rundir) == (1, epoch, "/tmp/fleet-run")
    assert (child.serial, child.can, child.seed, child.speed) == (3, 2, 7, 33.3333333)
    assert (child.first_node, child.status_interval, child.verbose) == (5, 0.25, True)
    assert (child.faults, child.profile, child.protocol, child.firmware) == (
        "1:corrupt=0.001", "p.toml", "1.0", "c")
    assert child.json and child.exit_on_stdin_eof
    # only the supervisor runs processes; the children, as before, do not hold when late
    assert not child.process_per_board and not child.hold_when_late


def test_a_child_spec_round_trips_and_leaves_the_defaults_off_the_line() -> None:
    spec = FleetSpec(serial=2, only=0, epoch=1.5, first_node=9, status_interval=0.5, verbose=True)
    back = _parsed(spec)
    for name in ("serial", "only", "epoch", "first_node", "status_interval", "verbose"):
        assert getattr(back, name) == getattr(spec, name), name
    argv = FleetSpec(serial=1).argv()  # the single fleet's command line is what it was
    assert "--first-node" not in argv and "--status-interval" not in argv and "--only" not in argv
    assert FleetSpec(serial=1, speed=55.0).argv()[-4:-2] == ["--speed", "55"]
