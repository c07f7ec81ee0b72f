"""The C firmware under test: one host-library build per test session.

The library is built with CMake into the session's temp directory (never
into the source tree), so `python -m pytest` alone proves the C side.
"""

from __future__ import annotations

import pytest

from mocks.cfirmware import CLibrary, build_host_library, load


@pytest.fixture(scope="session")
def host_lib(tmp_path_factory: pytest.TempPathFactory) -> CLibrary:
    build = tmp_path_factory.mktemp("imucal-host-build")
    return load(build_host_library(build))
