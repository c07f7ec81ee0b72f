"""The link budget: what every bus and port carries, and what each board is asked for."""

from __future__ import annotations

import dataclasses

import pytest

from station.config import Config
from station.model import Target, Transport
from station.run.budget import (
    CAN_SAMPLE_BITS,
    BudgetError,
    Link,
    fastest_speed,
    links_of,
    min_useful_rate,
    plan,
)


def _can(n: int, bus: str = "239.74.163.2", port: int = 43113) -> list[Target]:
    return [Target(Transport.CAN, interface="udp_multicast", channel=bus, node_id=i + 1, port=port)
            for i in range(n)]


def _cfg(rate: int = 10, share: float = 0.7, bitrate: int = 500_000) -> Config:
    c = Config()
    return dataclasses.replace(c, stream=dataclasses.replace(c.stream, rate_hz=rate, link_share=share),
                               can=dataclasses.replace(c.can, bitrate=bitrate))


def test_a_can_sample_is_three_worst_case_frames() -> None:
    assert CAN_SAMPLE_BITS == 405  # SPEC §4: 3 x (47 + 64 + 24)


def test_the_minimum_useful_rate_fills_one_window() -> None:
    assert min_useful_rate(Config()) == 3  # 10 samples in 4 s: 2.5 Hz, asked in whole Hz


def test_boards_get_what_they_ask_for_when_the_bus_carries_it() -> None:
    cfg = _cfg(rate=10)
    p = plan(cfg, links_of(_can(32), cfg))
    (lp,) = p.links
    assert lp.rate_hz == 10 and lp.load == pytest.approx(32 * 10 * 405 / 500_000)
    assert p.rates() == {i: 10 for i in range(32)}


def test_a_full_bus_lowers_every_board_to_its_share() -> None:
    cfg = _cfg(rate=100, bitrate=1_000_000)
    (lp,) = plan(cfg, links_of(_can(32), cfg)).links
    assert lp.rate_hz == 54  # floor(0.7 * 1e6 / (32 * 405))
    assert lp.load <= 0.7 and lp.load == pytest.approx(32 * 54 * 405 / 1e6)


def test_a_bus_that_cannot_carry_its_boards_is_refused_with_how_many_buses_would() -> None:
    cfg = _cfg(bitrate=50_000)
    with pytest.raises(BudgetError) as err:
        plan(cfg, links_of(_can(63), cfg))
    msg = str(err.value)
    assert msg.startswith("bus udp_multicast:239.74.163.2@43113: 63 boards x 3 Hz x 405 bit")
    assert "70% of 50 kbit/s carries 28 such boards" in msg and "spread them over 3 buses" in msg


def test_boards_on_several_buses_are_planned_bus_by_bus() -> None:
    cfg = _cfg(rate=100)
    targets = _can(20, port=1) + _can(5, port=2)
    p = plan(cfg, links_of(targets, cfg))
    rates = p.rates()
    assert {rates[i] for i in range(20)} == {43}  # floor(350000 / (20 * 405))
    assert {rates[i] for i in range(20, 25)} == {100}
    assert p.describe()[0] == "bus udp_multicast:239.74.163.2@1: 20 boards at 43 Hz = 70% of 500 kbit/s"


def test_a_simulated_fleet_slows_its_clock_instead_of_failing_boards() -> None:
    cfg = _cfg(rate=5)
    links = links_of(_can(8), cfg, can_bitrate={("udp_multicast", "239.74.163.2", 43113): 1_000_000},
                     simulated=frozenset(range(8)))
    with pytest.raises(BudgetError, match="at x120 simulated speed"):
        plan(cfg, links, speed=120.0)
    speed = fastest_speed(cfg, links, 120.0)
    assert speed == 72.0  # floor(0.7e6 / (8 boards x 405 bit x 3 Hz))
    (lp,) = plan(cfg, links, speed=speed).links
    assert lp.rate_hz == 3 and lp.load <= 0.7
    assert lp.describe(speed) == ("bus udp_multicast:239.74.163.2@43113: 8 boards at 3 Hz = 70% of"
                                  " 1,000 kbit/s (board clocks x72)")
    assert fastest_speed(cfg, links, 10.0) == 10.0  # a speed that fits is kept


def test_a_serial_port_carries_its_own_board_at_its_baud() -> None:
    cfg = _cfg(rate=10)
    links = links_of([Target(Transport.SERIAL, url="/dev/ttyUSB0")], cfg)
    assert links[0].capacity_bps == 115_200
    assert plan(cfg, links).rates() == {0: 10}
    assert plan(cfg, links, speed=120.0).rates() == {0: 10}  # a real board's clock is real time
    sim = links_of([Target(Transport.SERIAL, url="/tmp/sim/serial0")], cfg, simulated=frozenset({0}))
    with pytest.raises(BudgetError, match="port /tmp/sim/serial0: .*use a faster baud rate"):
        plan(cfg, sim, speed=120.0)  # 115,200 baud carries 2 Hz of board time at x120
    fast = links_of([Target(Transport.SERIAL, url="/tmp/sim/serial0")], cfg, serial_baud={0: 921_600},
                    simulated=frozenset({0}))
    assert plan(dataclasses.replace(cfg, stream=dataclasses.replace(cfg.stream, rate_hz=5)),
                fast, speed=120.0).rates() == {0: 5}


def test_the_summary_names_every_bus_and_the_ports_in_aggregate() -> None:
    cfg = _cfg(rate=5)
    targets = [Target(Transport.SERIAL, url=f"/dev/ttyUSB{i}") for i in range(3)] + _can(4)
    p = plan(cfg, links_of(targets, cfg))
    assert p.summary() == ("bus udp_multicast:239.74.163.2@43113: 4 boards at 5 Hz = 2% of 500 kbit/s;"
                           " 3 serial ports at 5 Hz, at most 1% each")


def test_a_simulated_chamber_runs_no_faster_than_the_host_can_take_its_frames() -> None:
    """32 UART + 32 CAN boards (4 buses of 8 at 1 Mbit/s): the buses allow x72, the host's
    frame budget less; the speed is the lower of the two and the plan keeps within both."""
    cfg = _cfg(rate=5)
    serial = [Target(Transport.SERIAL, url=f"/tmp/sim/serial{i}") for i in range(32)]
    can = [t for k in range(4) for t in _can(8, port=43113 + k)]
    targets = serial + can
    bitrates = {("udp_multicast", "239.74.163.2", 43113 + k): 1_000_000 for k in range(4)}
    links = links_of(targets, cfg, serial_baud={i: 921_600 for i in range(32)}, can_bitrate=bitrates,
                     simulated=frozenset(range(64)))
    assert fastest_speed(cfg, links, 120.0) == 72.0
    speed = fastest_speed(cfg, links, 120.0, max_events_per_s=25_000)
    p = plan(cfg, links, speed)
    assert speed == 55.0 and p.events_per_s() <= 25_000
    assert {p.rate_of(i) for i in range(32)} == {5} and {p.rate_of(i) for i in range(32, 64)} == {3}
    assert fastest_speed(cfg, links, 20.0, max_events_per_s=25_000) == 20.0


def test_many_boards_leave_the_host_less_room_for_frames() -> None:
    """The shipped host budget: 64 boards keep close to the frame-limited speed, 128 run
    slower than the frames alone would allow, because each board costs the host something
    at any rate (BENCHMARKS.md §6: 128 boards failed at x19, passed at x12)."""
    cfg = _cfg(rate=5)
    s = Config().simulate

    def fleet(n: int) -> list[Link]:  # half UART, half CAN in buses of 8, as --simulate makes it
        serial = [Target(Transport.SERIAL, url=f"/tmp/sim/serial{i}") for i in range(n // 2)]
        buses = n // 2 // 8
        can = [t for k in range(buses) for t in _can(8, port=43113 + k)]
        bitrates = {("udp_multicast", "239.74.163.2", 43113 + k): 1_000_000 for k in range(buses)}
        return links_of(serial + can, cfg, serial_baud={i: 921_600 for i in range(n // 2)},
                        can_bitrate=bitrates, simulated=frozenset(range(n)))

    def speed(n: int, per_board: float) -> float:
        return fastest_speed(cfg, fleet(n), 120.0, s.max_events_per_s, 5, per_board)

    frames_only = speed(64, 0.0), speed(128, 0.0)
    shipped = speed(64, s.board_events_per_s), speed(128, s.board_events_per_s)
    assert shipped[0] < frames_only[0] and shipped[1] < frames_only[1]
    assert shipped[0] >= 50 and shipped[1] <= 12
    for n, sp in zip((64, 128), shipped, strict=True):
        p = plan(cfg, fleet(n), sp, 5)
        assert p.events_per_s() + s.board_events_per_s * n <= s.max_events_per_s


def test_the_summary_groups_buses_with_the_same_plan() -> None:
    cfg = _cfg(rate=5)
    can = [t for k in range(4) for t in _can(8, port=43113 + k)]
    p = plan(cfg, links_of(can, cfg))
    assert p.summary() == "4 CAN buses: 8 boards at 5 Hz = 3% of 500 kbit/s each"


def test_a_tui_costs_the_host_budget_its_share_per_board() -> None:
    """With a TUI attached the station picks a lower speed for the same fleet, and the plan it
    picks keeps frames plus the engine's and the UI's cost per board within the host budget
    (simulate.ui_board_events_per_s, measured by bench/ui_cost.py)."""
    from station.batch_parts import SimSpec
    from station.batch_sim import simulated_links, simulation_speed

    c = Config()
    cfg = dataclasses.replace(c, stream=dataclasses.replace(c.stream, rate_hz=c.simulate.rate_hz))
    s = cfg.simulate
    sim = SimSpec(serial=32, can=32)
    _, cli, _ = simulation_speed(cfg, [], sim)
    _, tui, note = simulation_speed(cfg, [], sim, ui=True)
    assert tui.speed is not None and cli.speed is not None and tui.speed < cli.speed
    assert note is not None and f"{s.ui_board_events_per_s:,.0f} a board for the TUI" in note
    links = simulated_links(cfg, 0, 32, 32, tui.can_buses or 4)
    used = plan(cfg, links, tui.speed, cfg.stream.rate_hz).events_per_s()
    assert used + (s.board_events_per_s + s.ui_board_events_per_s) * 64 <= s.max_events_per_s
    # the CLI's speed would not fit with the UI counted
    over = plan(cfg, links, cli.speed, cfg.stream.rate_hz).events_per_s()
    assert over + (s.board_events_per_s + s.ui_board_events_per_s) * 64 > s.max_events_per_s
