"""The configuration the end-to-end tests run a short sweep with.

Why one place: the shipped settings on the short test profile at x150, writing under
the test's own directory, on a CAN port of its own (tests that use udp_multicast pick
their own port), are what several end-to-end tests start from; each then changes only
what it is about.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from station.config import Config, load_config
from station.simulate import free_udp_port

SHORT_PROFILE = str(Path(__file__).resolve().parents[1] / "data" / "short_profile.toml")


def short_sweep_config(tmp_path: Path, *, rate_hz: int | None = None) -> Config:
    """Shipped settings, the short profile at x150, coverage of 35 °C above; `rate_hz`
    replaces the stream rate when given."""
    cfg = load_config(None)
    stream = cfg.stream if rate_hz is None else dataclasses.replace(cfg.stream, rate_hz=rate_hz)
    return dataclasses.replace(
        cfg,
        station=dataclasses.replace(cfg.station, output_dir=str(tmp_path / "out"), plots=False),
        simulate=dataclasses.replace(cfg.simulate, profile=SHORT_PROFILE, speed=150.0),
        can=dataclasses.replace(cfg.can, port=free_udp_port()),
        stream=stream,
        completion=dataclasses.replace(cfg.completion, min_span_high_c=35.0),
    )
