"""IMU temperature calibration station: host side.

The Python API mirrors the CLI::

    from station import calibrate, load_config, targets_from
    run = calibrate(load_config("station.toml"), targets_from(ports=["/dev/ttyUSB0"]))
    for board in run.boards:
        print(board.serial, board.outcome, board.reasons)

Names are imported lazily so that `import station` stays cheap for the CLI.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "calibrate": "station.api",
    "targets_from": "station.transport",
    "exit_code": "station.model",
    "ExitCode": "station.model",
    "load_config": "station.config",
    "Config": "station.config",
    "Batch": "station.batch",
    "BatchOptions": "station.batch",
    "Engine": "station.run.engine",
    "Target": "station.model",
    "Transport": "station.model",
    "BoardClient": "station.transport.client",
    "discover": "station.inspect",
    "RecordStore": "station.store",
    "Outcome": "station.model",
    "RunResult": "station.model",
    "BoardResult": "station.model",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'station' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(module), name)
