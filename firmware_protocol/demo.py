"""The published demo product secret (SPEC §6.1): one constant, quoted in SPEC.md and docs.

Simulated boards (mocks) use it when no ``IMUCAL_SECRET`` is set, and the station falls
back to it for ``--simulate`` runs, so a third party can unlock, write and reset a
simulated board from SPEC.md alone. It is public by construction: a real product's
secret is never this value, and a board that accepts it is a demo board.
"""

from __future__ import annotations

from typing import Final

__all__ = ["DEMO_SECRET", "DEMO_SECRET_HEX"]

#: 32 bytes, the ASCII text ``IMUCAL demo secret, not for prod``.
DEMO_SECRET: Final = b"IMUCAL demo secret, not for prod"
#: The same, as SPEC §6.1 and ``python -m mocks fleet --json`` print it.
DEMO_SECRET_HEX: Final = DEMO_SECRET.hex()

assert len(DEMO_SECRET) == 32
assert DEMO_SECRET_HEX == "494d5543414c2064656d6f207365637265742c206e6f7420666f722070726f64"
