"""A simulated chamber served on loopback, for the chamber driver tests.

One model on a manual clock behind the Modbus TCP or the SCPI server (ports picked by the
OS), with the server's FaultControl at hand, so a test commands the chamber through the
real driver and checks the result on the model and its own clock.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest

from mocks.chamber import AirSpec, ChamberModel, SimClock
from mocks.chamber_servers import FaultControl, ModbusChamberServer, ScpiChamberServer
from station.chamber import ChamberSettings, open_chamber
from station.chamber.base import Chamber

PROTOCOLS = ("modbus", "scpi")

#: 3 °C/min, tau 60 s: the air is linear (exactly) while more than 3 °C from the setpoint.
SPEC = AirSpec(max_rate_c_per_min=3.0, settle_tau_s=60.0, start_c=25.0, ambient_c=23.0)

#: What a temperature read through each protocol can differ from the model by: float32
#: registers, SCPI answers with two decimals.
RESOLUTION = {"modbus": 1e-4, "scpi": 0.006}


@dataclass
class Rig:
    protocol: str
    clock: SimClock
    model: ChamberModel
    server: Any
    faults: FaultControl
    events: list[tuple[bool, str]] = field(default_factory=list)

    @property
    def url(self) -> str:
        return str(self.server.url)

    def open(self, settings: ChamberSettings | None = None, **kw: Any) -> Chamber:
        """The driver under test, connected, recording every availability change."""
        s = settings if settings is not None else ChamberSettings(timeout_s=1.0,
                                                                  connect_timeout_s=1.0)
        return open_chamber(self.url, settings=s,
                            on_available=lambda ok, why: self.events.append((ok, why)), **kw)

    @property
    def availability(self) -> list[bool]:
        return [ok for ok, _ in self.events]


def start_server(protocol: str, model: ChamberModel, faults: FaultControl, **kw: Any) -> Any:
    cls = ModbusChamberServer if protocol == "modbus" else ScpiChamberServer
    return cls(model, faults=faults, **kw).start()


@pytest.fixture(params=PROTOCOLS)
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    clock = SimClock(manual=True)
    model = ChamberModel(clock, SPEC)
    faults = FaultControl(seed=7)
    server = start_server(request.param, model, faults)
    try:
        yield Rig(request.param, clock, model, server, faults)
    finally:
        server.stop()
