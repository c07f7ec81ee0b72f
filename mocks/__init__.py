"""Simulated IMU boards, a simulated thermal chamber and fault injection.

The board side of ``firmware_protocol/SPEC.md``: a board is a shell
(:mod:`mocks.board`) holding a core (:mod:`mocks.core`'s Protocol): the Python
protocol logic (:mod:`mocks.firmware`) or the C library (:mod:`mocks.cboard`);
:mod:`mocks.serial_link` and :mod:`mocks.can_link` put it on
a pty or a python-can bus, :mod:`mocks.fleet` runs many boards in one chamber
(``python -m mocks fleet --help``), and :mod:`mocks.net_bridge` serves a board's
pty on a TCP port for ``socket://`` and ``rfc2217://`` URLs (``python -m mocks bridge``).

Nothing is imported here eagerly: ``import mocks.physics`` must not pull in
python-can or open anything.
"""

from __future__ import annotations
