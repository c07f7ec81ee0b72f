"""Names both sides of the contract spell the same way: axes, sensors, units, pieces, models.

Why here and not in the station: the board's record, the mocks, the station's
records and exports all index the same things by these names (SPEC §7.2 orders
the axes and pieces, §7.1 numbers the models); one spelling means a typo is an
ImportError, not a silently empty column.
"""

from __future__ import annotations

from typing import Final

from firmware_protocol.estimator import Model

__all__ = ["AXES", "MODEL_NAMES", "PIECES", "SENSORS", "UNITS", "model_name"]

AXES: Final = ("x", "y", "z")
"""Axis order of every 3-vector (state terms, samples, offsets)."""
SENSORS: Final = ("gyro", "accel")
"""Sensor order of the NVM record (gyro state first, SPEC §7.1)."""
UNITS: Final = {"gyro": "dps", "accel": "g"}
"""Units of offsets and intercepts; slopes are these per °C."""
PIECES: Final = ("low", "high")
"""Below / at-or-above the breakpoint (SPEC §8.2: the high piece owns T == breakpoint)."""
MODEL_NAMES: Final = {"weighted": Model.WEIGHTED, "ols": Model.OLS, "hinge": Model.HINGE}
"""Configuration names of the NVM ``model`` byte (SPEC §7.1)."""


def model_name(model: Model | int) -> str:
    """The configuration name of a model byte; the number itself when it is unknown."""
    for name, value in MODEL_NAMES.items():
        if int(value) == int(model):
            return name
    return str(int(model))
