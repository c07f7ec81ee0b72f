"""The C core in the shell (mocks/cboard.py): the same Protocols as the Python core.

The differential tests compare what the C and Python cores answer; this one pins the
seam itself: a C board is a :class:`~mocks.core.BoardCore` in the same shell, its own
ISO-TP server is what a CAN link gets from it, and it refuses what the C firmware
does not speak.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocks.cboard import CCore, CIsoTp, c_board
from mocks.cfirmware import CLibrary
from mocks.core import BoardCore, BoardSpec, CanUds, LinkedBoard
from mocks.errors import ConfigError
from mocks.firmware import BoardIdentity, python_board
from mocks.flash import Flash

UID = bytes(range(20, 32))
SECRET = b"s" * 16


class _Still:
    truth = None


def _spec(**kw: object) -> BoardSpec:
    return BoardSpec(BoardIdentity(uid=UID, serial="IMU-K0001", node_id=3), SECRET, _Still(),  # type: ignore[arg-type]
                     rng=np.random.default_rng(5), flash=Flash(), **kw)  # type: ignore[arg-type]


def test_the_c_core_sits_in_the_shell_behind_the_protocols(host_lib: CLibrary) -> None:
    board = c_board(_spec(), lib=host_lib)
    assert isinstance(board.core, CCore) and isinstance(board.core, BoardCore)
    assert isinstance(board, LinkedBoard)
    assert board.core.counters is board.counters and board.counters.boots == 1
    # the same requests get the same answers as from the Python core (identity, serial)
    py = python_board(_spec())
    for req in (b"\x22\xf1\x80", b"\x22\xf1\x8c", b"\x10\x03", b"\x3e\x00"):
        assert board.handle_request(req, 1.0) == py.handle_request(req, 1.0), req.hex()
    assert board.session == py.session
    uds = board.attach_can()
    assert isinstance(uds, CIsoTp) and isinstance(uds, CanUds)
    assert python_board(_spec()).attach_can() is None  # can-isotp serves the Python core


def test_the_c_core_speaks_protocol_1_1_only(host_lib: CLibrary) -> None:
    with pytest.raises(ConfigError, match="1.1 only"):
        c_board(_spec(protocol="1.0"), lib=host_lib)
