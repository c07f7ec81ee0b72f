"""The published demo product secret of the simulated boards.

Why published: a third party writing a host or a board from SPEC.md alone must
be able to unlock, write and check a simulated board (SPEC §6). It is in the
source, in SPEC.md and in `python -m mocks fleet --json`, so it protects
nothing: never ship boards with it.
"""

from __future__ import annotations

from typing import Final

__all__ = ["DEMO_SECRET"]

DEMO_SECRET: Final = b"IMUCAL demo secret, not for prod"
"""32 bytes, hex 494d5543414c2064656d6f207365637265742c206e6f7420666f722070726f64."""
assert len(DEMO_SECRET) == 32
