"""A board whose link vanished while collecting: found again on its port or on another.

Why its own module: a USB adapter plugged back into another socket comes back under
another name; the board is the same if its UID is, and collection continues with
every point kept. Trying a port is a small transaction of its own (swap the link in,
connect, identify with short timeouts, or put the old link back), kept apart from the
runner's steps. Only a link that can re-enumerate (its capability) is looked for on
other ports.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Protocol

from station.config import Config
from station.errors import StationError
from station.model import Step, Target
from station.run import startup
from station.run.board_status import BoardStatus
from station.run.context import BoardContext
from station.run.startup import StartupHost
from station.transport.base import BoardLink

__all__ = ["Lost", "ReconnectHost", "reconnect"]


class Lost(StationError):
    """The link vanished during a step that can be continued after reconnecting, and the
    board did not come back in time."""


class ReconnectHost(StartupHost, Protocol):
    """What a reconnect asks of its board's runner (station/run/runner.py)."""

    cfg: Config
    ctx: BoardContext
    target: Target
    link: BoardLink
    status: BoardStatus

    def show_step(self, step: Step) -> None: ...

    def connect(self, patient: bool = True) -> None: ...

    def disconnect(self) -> None: ...


def reconnect(host: ReconnectHost) -> None:
    """Try the board's port, then other free ports, for the same UID, until
    `timeouts.reconnect_s`; raises Lost."""
    host.show_step(Step.LOST)
    host.say("link lost; trying to reconnect", logging.WARNING)
    host.disconnect()
    deadline = time.monotonic() + host.cfg.timeouts.reconnect_s
    while time.monotonic() < deadline:
        host.check_abort()
        if _try_target(host, host.target, patient=True):
            host.say("reconnected")
            return
        for url in host.ctx.spare_ports(host.target):
            if _try_target(host, dataclasses.replace(host.target, url=url), patient=False):
                host.say(f"found on another port: {url}")
                return
        time.sleep(1.0)
    raise Lost(f"board did not come back within {host.cfg.timeouts.reconnect_s:g} s")


def _try_target(host: ReconnectHost, target: Target, patient: bool) -> bool:
    old_link, old_target = host.link, host.target
    if target != old_target:
        host.link = host.ctx.open_link(target)
        host.target = target
        host.collector.attach(host.link)
    try:
        host.connect(patient=patient)
        # a port where nobody (or somebody else) answers must not eat the sweep
        host.connected_client().set_timing(0.5, 1, 1.0)
        startup.identify(host)  # refuses another board's UID
        t = host.cfg.timeouts
        host.connected_client().set_timing(t.request_s, host.cfg.retries.service)
    except (StationError, OSError) as exc:
        host.say(f"reconnect via {target.label}: {exc}", logging.DEBUG)
        host.disconnect()
        host.link, host.target = old_link, old_target
        host.collector.attach(host.link)
        return False
    host.show_step(Step.COLLECT)
    host.status.moved_to(target.label)
    return True
