"""Transports: how the station reaches a board, chosen by a configuration string.

`targets_from()` turns the strings a user writes (`/dev/ttyUSB0`,
`socket://host:port`, `pcan:PCAN_USBBUS1:1-4`) into :class:`~station.model.Target`
values, and `open_link()` is the one place a target becomes a live
:class:`BoardLink`, with the configuration applied the same way for the run,
discovery and `station nvm`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from station.config import Config
from station.errors import ConfigError
from station.model import Target, Transport
from station.transport.base import BoardLink, LinkStats
from station.transport.can import CanBusHub, CanLink, parse_can_target
from station.transport.serial import SerialLink

__all__ = [
    "BoardLink",
    "CanBusHub",
    "LinkStats",
    "open_link",
    "parse_target",
    "targets_from",
]

#: python-can interfaces whose channel is not a device that takes a bitrate
_NO_BITRATE = ("virtual", "udp_multicast")


def targets_from(ports: Sequence[str] = (), can: Sequence[str] = (), scan: bool = False) -> list[Target]:
    """Targets from configuration strings; with `scan`, a bus without node ids means all 63."""
    out = [Target(Transport.SERIAL, url=p) for p in ports]
    for text in can:
        try:
            interface, channel, nodes, port = parse_can_target(text)
        except ValueError as exc:
            raise ConfigError(f"--can {text}: {exc}") from None
        if not nodes and scan:
            nodes = list(range(1, 64))
        if not nodes:
            raise ConfigError(f"--can {text}: give the node ids, e.g. {text}:1,2,3")
        out += [Target(Transport.CAN, interface=interface, channel=channel, node_id=n, port=port)
                for n in nodes]
    return out


#: interface names that mark a one-board target string as CAN rather than a serial URL
CAN_INTERFACES = ("virtual", "udp_multicast", "socketcan", "pcan", "kvaser", "vector", "slcan",
                  "ixxat", "config", "gs_usb", "neovi", "nican", "cantact", "seeedstudio")


def parse_target(text: str) -> Target:
    """One board named by a string: a serial URL, or IF:CH:NODE[@PORT] (or can:IF:CH:NODE)."""
    if text.startswith(("can:", "CAN:")):
        targets = targets_from(can=[text[4:]])
    elif ":" in text and text.split(":")[0] in CAN_INTERFACES:
        targets = targets_from(can=[text])
    else:
        targets = targets_from(ports=[text])
    if len(targets) != 1:
        raise ConfigError(f"{text}: name exactly one board")
    return targets[0]


def open_link(target: Target, config: Config, hub: CanBusHub | None = None) -> BoardLink:
    """The link to one target, not yet opened; CAN links share `hub` (one per run).

    Without a hub a CAN link gets one of its own, which closes the bus with the link:
    right for a single-board command, wrong for a run (every node would open the bus).
    """
    if target.transport == Transport.SERIAL:
        return SerialLink(target.url)
    kwargs: dict[str, Any] = {}
    if target.interface not in _NO_BITRATE and config.can.bitrate > 0:
        kwargs["bitrate"] = config.can.bitrate
    return CanLink(hub or CanBusHub(), target.interface, target.channel, target.node_id,
                   port=target.port, bus_kwargs=kwargs)
