"""From an NVM record to what it means: the estimator it configures and the lines it holds.

Why one function for both sides: the board compensates its samples with the
record it booted (SPEC §8.6), the station reads a record back to show it, to
measure through a board that already carries a calibration, and to predict
what the board will output after the write; each of them must turn the header
into an :class:`EstimatorConfig` and the states into fits the same way, or one
of them silently disagrees with the board (the flags say whether x is centred,
the model byte which line the sums become).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from firmware_protocol.errors import EstimatorError
from firmware_protocol.estimator import EstimatorConfig, Model, SensorEstimator, SensorFit
from firmware_protocol.nvm import NvmRecord
from firmware_protocol.vocabulary import SENSORS

__all__ = ["Compensation", "estimator_config", "sensor_fit", "sensor_fits"]


def estimator_config(rec: NvmRecord) -> EstimatorConfig:
    """The estimator a record's header describes (raises EstimatorError for unusable values)."""
    return EstimatorConfig(
        breakpoint=rec.breakpoint,
        t_ref=rec.t_ref,
        min_dt=rec.min_dt,
        n_cap=rec.n_cap,
        decay=rec.decay,
        min_spread=rec.min_spread,
        centred=rec.centred,
    )


def sensor_fit(rec: NvmRecord, sensor: str) -> SensorFit | None:
    """The fit of one sensor's stored state, None when the board cannot use it.

    A CRC-valid record can still carry parameters the estimator refuses (decay
    0, an unknown model byte, SPEC §5.8): the board then runs that sensor raw
    rather than fail at boot, and every reader of the record must say the same.
    """
    state = rec.gyro_state if sensor == "gyro" else rec.accel_state
    try:
        return SensorEstimator.from_state(np.asarray(state), estimator_config(rec)).fit(
            Model(rec.model)
        )
    except (EstimatorError, ValueError):
        return None


def sensor_fits(rec: NvmRecord) -> dict[str, SensorFit | None]:
    """Both sensors' fits, in SENSORS order."""
    return {s: sensor_fit(rec, s) for s in SENSORS}


@dataclass(frozen=True)
class Compensation:
    """What a board subtracts from its samples with this record active (SPEC §8.6).

    The temperature is clamped to [t_min, t_max] and the piece chosen by §8.2
    with the fallback to the other piece; a sensor whose state cannot be used
    is not compensated (offset zero, ``compensates`` false).
    """

    fits: dict[str, SensorFit | None]
    t_min: float
    t_max: float

    @classmethod
    def of(cls, rec: NvmRecord) -> Compensation:
        return cls(sensor_fits(rec), rec.t_min, rec.t_max)

    def compensates(self, sensor: str) -> bool:
        return self.fits.get(sensor) is not None

    def clamp(self, temperature: float) -> float:
        return min(max(temperature, self.t_min), self.t_max)

    def offset(self, sensor: str, temperature: float) -> npt.NDArray[np.float64]:
        """The offset the board subtracts at this temperature (zeros where it does not)."""
        fit = self.fits.get(sensor)
        if fit is None:
            return np.zeros(3)
        off = fit.offset(self.clamp(temperature))
        return np.zeros(3) if off is None else np.asarray(off, dtype=np.float64)
