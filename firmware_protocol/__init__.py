"""The contract between the calibration station and an IMU board (SPEC.md).

No I/O happens in this package: bytes in, events out, so the board side (mocks)
and the host side (station) run the very same code.
"""

from __future__ import annotations

PROTOCOL_VERSION = 0x0101  # SPEC v1.1 (minor: adds segmented NVM transfers, field state)
__all__ = ["PROTOCOL_VERSION"]
