"""CAN targets as configuration strings, and the station's side of a udp_multicast bus."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from mocks.can_link import DEFAULT_CAN_CHANNEL
from station.links import UDP_RCVBUF, CanBusHub, CanLink, parse_can_target
from station.simulate import free_udp_port


def test_udp_multicast_bus_socket_gets_a_large_receive_buffer() -> None:
    hub = CanBusHub()
    link = CanLink(hub, "udp_multicast", DEFAULT_CAN_CHANNEL, 1, port=free_udp_port())
    entry = hub.attach(link)
    try:
        sock = entry.bus._multicast._socket
        got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        # Linux doubles what is asked for; without CAP_NET_ADMIN it caps at rmem_max
        want = 2 * UDP_RCVBUF
        if os.geteuid() != 0:
            want = min(want, 2 * int(Path("/proc/sys/net/core/rmem_max").read_text()))
        assert got >= want, (got, want)
    finally:
        hub.detach(link)


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("socketcan:can0:1,2,3", ("socketcan", "can0", [1, 2, 3], 0)),
        ("pcan:PCAN_USBBUS1:1-4", ("pcan", "PCAN_USBBUS1", [1, 2, 3, 4], 0)),
        ("kvaser:0:1,5-7,63", ("kvaser", "0", [1, 5, 6, 7, 63], 0)),
        ("udp_multicast:239.74.163.2:1,2@5000", ("udp_multicast", "239.74.163.2", [1, 2], 5000)),
        ("udp_multicast:ff15:7079:7468:6f6e:6465:6d6f:6d63:6173:3", (
            "udp_multicast", "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", [3], 0)),
        ("virtual:bench", ("virtual", "bench", [], 0)),
    ],
)
def test_can_targets_parse(text: str, want: tuple[str, str, list[int], int]) -> None:
    assert parse_can_target(text) == want


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("pcan:X:4-1", "runs backwards"),
        ("pcan:X:0-3", "out of range"),
        ("pcan:X:60-99999999999", "out of range"),
        ("socketcan:can0:64", "out of range"),
        ("socketcan", "expected INTERFACE:CHANNEL"),
        ("socketcan:can0:1@port", "bad CAN port"),
    ],
)
def test_bad_can_targets_say_what_is_wrong(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_can_target(text)
