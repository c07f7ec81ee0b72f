"""IMU temperature calibration station: host side.

The Python API mirrors the CLI: scripts build a `Config`, describe targets and call
`calibrate()`; see README.md.
"""

from __future__ import annotations

__version__ = "0.1.0"
