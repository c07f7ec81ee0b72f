"""Looking at boards: the record-to-fit function and the one link factory, without a board."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from firmware_protocol import nvm
from firmware_protocol.calibration import Compensation, estimator_config, sensor_fit
from firmware_protocol.estimator import EstimatorConfig, Model, SensorEstimator
from station import inspect
from station.config import Config
from station.model import Target, Transport
from station.transport import open_link, parse_target
from station.transport.can import CanLink

UID = bytes(range(12))


def _record(centred: bool, model: Model = Model.WEIGHTED) -> bytes:
    """A record whose states were accumulated with x centred on 25 °C, or in raw °C."""
    cfg = EstimatorConfig(centred=centred)
    est = {s: SensorEstimator(cfg) for s in ("gyro", "accel")}
    for t in np.arange(-20.0, 86.0, 3.0):
        est["gyro"].add(t, (0.3 + 0.01 * (t - 25), -0.1, 0.02 * (t - 25)))
        est["accel"].add(t, (0.01, 0.0004 * (t - 25), -0.002))
    rec = nvm.NvmRecord(
        sequence=1, uid=UID, model=int(model), flags=nvm.NvmRecord.FLAG_CENTRED if centred else 0,
        breakpoint=25.0, t_ref=25.0 if centred else 0.0, min_dt=1.0, n_cap=3000.0, decay=0.9,
        t_min=-20.0, t_max=85.0, min_spread=2.0, cal_time=0, station_id="ST",
        gyro_state=tuple(float(v) for v in est["gyro"].state),
        accel_state=tuple(float(v) for v in est["accel"].state),
    )
    return nvm.encode_record(rec)


@pytest.mark.parametrize("centred", [True, False])
def test_nvm_read_fits_a_record_the_way_its_flags_say(centred: bool) -> None:
    """`station nvm read` once fitted every record as if centred (its own copy of the
    record-to-fit code dropped the flag); the one shared function reads the flags."""
    data = _record(centred)
    out = inspect.decode_active(data, UID)
    assert out["centred"] is centred and out["model"] == "weighted"
    # the same line whichever way the states were accumulated: slope 0.01, 0.3 at 25 °C
    high = out["gyro"]["high"]
    assert high["slope"][0] == pytest.approx(0.01, abs=1e-9)
    # the intercept (offset at 0 °C) is where a misread centring shows: 0.3 - 0.01 * 25
    assert high["intercept"][0] == pytest.approx(0.05, abs=1e-9)
    rec = nvm.decode_record(data, UID)
    fit = sensor_fit(rec, "gyro")
    assert fit is not None and fit.offset(25.0)[0] == pytest.approx(0.3, abs=1e-9)
    assert estimator_config(rec).centred is centred


def test_a_sensor_the_board_cannot_use_is_shown_as_uncompensated() -> None:
    rec = dataclasses.replace(nvm.decode_record(_record(True), UID), decay=0.0)
    data = nvm.encode_record(rec)
    out = inspect.decode_active(data, UID)
    assert out["gyro"] is None and out["accel"] is None
    comp = Compensation.of(nvm.decode_record(data, UID))
    assert not comp.compensates("gyro") and comp.offset("gyro", 30.0).tolist() == [0.0, 0.0, 0.0]


def test_compensation_clamps_to_the_calibrated_range() -> None:
    comp = Compensation.of(nvm.decode_record(_record(True), UID))
    assert comp.offset("gyro", 120.0) == pytest.approx(comp.offset("gyro", 85.0))
    assert comp.offset("gyro", -40.0) == pytest.approx(comp.offset("gyro", -20.0))


@pytest.mark.parametrize("bitrate", [250000, 1000000])
def test_every_command_opens_can_with_the_configured_bitrate(bitrate: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """`station devices` / `nvm` had a link factory of their own that dropped can.bitrate."""
    cfg = dataclasses.replace(Config(), can=dataclasses.replace(Config().can, bitrate=bitrate))
    target = parse_target("pcan:PCAN_USBBUS1:3")
    link = open_link(target, cfg)
    assert isinstance(link, CanLink) and link.bus_kwargs == {"bitrate": bitrate}
    assert open_link(parse_target("virtual:sim:3"), cfg).bus_kwargs == {}  # type: ignore[attr-defined]
    opened: list[tuple[Target, Config]] = []

    def recording(t: Target, c: Config, hub: Any = None) -> Any:
        opened.append((t, c))
        return open_link(t, c, hub)

    monkeypatch.setattr(inspect, "open_link", recording)
    row = inspect.probe(target, cfg, inspect.CanBusHub(), quick=True)
    assert "error" in row  # there is no PCAN adapter here; what matters is how it was opened
    assert opened == [(target, cfg)]


def test_a_one_board_target_string_is_a_serial_url_or_a_can_node() -> None:
    assert parse_target("/dev/ttyUSB0") == Target(Transport.SERIAL, url="/dev/ttyUSB0")
    assert parse_target("socket://localhost:7000").url == "socket://localhost:7000"
    can = parse_target("udp_multicast:239.74.163.2:5@43113")
    assert (can.transport, can.channel, can.node_id, can.port) == (Transport.CAN, "239.74.163.2", 5, 43113)
    assert parse_target("can:socketcan:can0:7").node_id == 7
