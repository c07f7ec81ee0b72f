"""Transports: how the station reaches a board, chosen by a configuration string.

`targets_from()` turns the strings a user writes (`/dev/ttyUSB0`,
`socket://host:port`, `pcan:PCAN_USBBUS1:1-4`) into :class:`~station.model.Target`
values, and `open_link()` is the one place a target becomes a live
:class:`BoardLink`, with the configuration applied the same way for the run,
discovery and `station nvm`.

Transports register by name in :data:`TRANSPORTS` (python-can's interface list,
pyserial's ``protocol_<scheme>`` handlers): a new transport is one module, a
:class:`BoardLink` with a ``from_target`` factory, plus one line there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from station.config import Config
from station.errors import ConfigError
from station.model import Target, Transport
from station.transport.base import KIND_DEFAULTS, BoardLink, LinkCapabilities, LinkStats
from station.transport.can import CanBusHub, CanLink, parse_can_target
from station.transport.serial import SerialLink

__all__ = [
    "TRANSPORTS",
    "BoardLink",
    "CanBusHub",
    "LinkFactory",
    "LinkStats",
    "Registration",
    "can_interfaces",
    "open_link",
    "parse_target",
    "targets_from",
    "transport_capabilities",
]

#: Makes a target's link, not yet opened; CAN links share the run's hub.
LinkFactory = Callable[[Target, Config, CanBusHub | None], BoardLink]



@dataclass(frozen=True)
class Registration:
    """One transport: how its links are made, and what they can do before one is opened
    (the link budget plans a batch from its targets alone)."""

    open: LinkFactory
    capabilities: LinkCapabilities


#: The transports, by the name a Target carries: one line per transport.
TRANSPORTS: dict[Transport, Registration] = {
    Transport.SERIAL: Registration(SerialLink.from_target, KIND_DEFAULTS[Transport.SERIAL]),
    Transport.CAN: Registration(CanLink.from_target, KIND_DEFAULTS[Transport.CAN]),
}


def transport_capabilities(transport: Transport) -> LinkCapabilities:
    """What a link of this transport can do, from the registry (its defaults: a link that is
    open may say more, e.g. its bus's own bit rate)."""
    return TRANSPORTS[transport].capabilities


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


def can_interfaces() -> frozenset[str]:
    """Interface names that mark a one-board target string as CAN rather than a serial URL:
    python-can's own list, plus ``config`` (python-can's configuration file names the bus)."""
    import can.interfaces

    return frozenset(can.interfaces.VALID_INTERFACES) | {"config"}


def parse_target(text: str) -> Target:
    """One board named by a string: a serial URL, or IF:CH:NODE[@PORT] (or can:IF:CH:NODE)."""
    if text.startswith(("can:", "CAN:")):
        targets = targets_from(can=[text[4:]])
    elif ":" in text and text.split(":")[0] in can_interfaces():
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
    return TRANSPORTS[target.transport].open(target, config, hub)
