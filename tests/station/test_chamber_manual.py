"""manual://: the operator is told what to set through a callback, the air comes from another.

In stage 2 the air callback is the boards' own temperature; here it is the simulated
chamber's air, which the "operator" (the test) sets as asked.
"""

from __future__ import annotations

import math

import pytest

from mocks.chamber import AirSpec, ChamberModel, SimClock
from station.chamber import (
    ChamberConfigError,
    ChamberLimitError,
    ChamberSettings,
    ChamberUnsupported,
    ManualChamber,
    OperatorError,
    OperatorRequest,
    Phase,
    open_chamber,
)


class Operator:
    """A front end that shows every request and, like a person, sets the chamber as asked."""

    def __init__(self, model: ChamberModel | None = None) -> None:
        self.model = model
        self.requests: list[OperatorRequest] = []

    def __call__(self, request: OperatorRequest) -> None:
        self.requests.append(request)

    def obey(self, chamber: ManualChamber) -> None:
        request = self.requests[-1]
        if self.model is not None:
            if request.action in ("setpoint", "safe") and request.setpoint_c is not None:
                self.model.set_setpoint(request.setpoint_c)
            elif request.action == "run":
                self.model.run()
            elif request.action in ("stop", "safe"):
                self.model.stop()
        assert chamber.acknowledge(request.sequence)


def manual(**kw: object) -> ManualChamber:
    chamber = open_chamber("manual://", **kw)  # type: ignore[arg-type]
    assert isinstance(chamber, ManualChamber)
    return chamber


def test_the_operator_is_asked_and_the_air_comes_from_the_callback() -> None:
    clock = SimClock(manual=True)
    model = ChamberModel(clock, AirSpec(start_c=25.0, max_rate_c_per_min=3.0))
    op = Operator(model)
    c = manual(operator=op, air=model.air_c)
    assert c.available and not c.capabilities.verified_setpoint
    c.set_setpoint(40.0)
    assert [(r.sequence, r.action, r.setpoint_c) for r in op.requests] == [(1, "setpoint", 40.0)]
    assert "40 °C" in op.requests[0].message
    assert c.status().phase is Phase.WAITING_OPERATOR
    op.obey(c)
    c.run()
    assert op.requests[-1].action == "run"
    op.obey(c)
    clock.advance(120.0)
    st = c.status()
    assert (st.setpoint_c, st.running, st.phase) == (40.0, True, Phase.HEATING)
    assert st.air_c == model.air_c() == pytest.approx(31.0)
    clock.advance(3600.0)
    assert c.status().phase is Phase.HOLDING
    assert c.pending is None and not c.acknowledge(99)


def test_safe_asks_for_the_safe_state() -> None:
    for mode, words in (("setpoint", "25 °C"), ("stop", "stop the chamber")):
        op = Operator()
        c = manual(operator=op, settings=ChamberSettings(safe_mode=mode, safe_c=25.0))
        outcome = c.safe()
        assert outcome.ok and outcome.action == "operator"
        assert op.requests[-1].action == "safe" and words in op.requests[-1].message
        if mode == "stop":
            assert c.status().running is False


def test_without_air_the_phase_is_unknown_and_limits_still_hold() -> None:
    op = Operator()
    c = manual(operator=op)
    assert c.air_temperature() is None
    assert c.status().phase is Phase.UNKNOWN
    with pytest.raises(ChamberLimitError):
        c.set_setpoint(200.0)
    with pytest.raises(ChamberUnsupported):
        c.set_ramp_rate(1.0)
    assert op.requests == []                  # nothing was asked of the operator


def test_callback_failures_are_typed() -> None:
    def broken(request: OperatorRequest) -> None:
        raise RuntimeError("display gone")

    c = manual(operator=broken, air=lambda: math.nan)
    with pytest.raises(OperatorError, match="display gone"):
        c.set_setpoint(30.0)
    with pytest.raises(OperatorError, match="not a temperature"):
        c.status()
    outcome = c.safe()
    assert not outcome.ok and "display gone" in outcome.detail

    def no_air() -> float:
        raise OSError("boards not streaming")

    c = manual(operator=Operator(), air=no_air)
    with pytest.raises(OperatorError, match="boards not streaming"):
        c.air_temperature()


def test_manual_needs_an_operator_and_takes_no_address() -> None:
    with pytest.raises(ChamberConfigError, match="operator"):
        open_chamber("manual://")
    with pytest.raises(ChamberConfigError, match="no address"):
        open_chamber("manual://host", operator=Operator())
