"""The C unit tests (firmware/tests, on the vector files), plain and under ASan/UBSan, via ctest.

Run from pytest so that the suite's one command proves the C side too: the same
`cmake --build` + `ctest` a developer runs by hand (firmware/README.md), into the
session's build directory.
"""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from mocks.cfirmware import CLibrary


@pytest.mark.timeout(900)
def test_the_c_unit_tests_pass_plain_and_under_sanitizers(host_lib: CLibrary) -> None:
    build = host_lib.path.parent
    cmake, ctest = shutil.which("cmake"), shutil.which("ctest")
    assert cmake and ctest, "cmake/ctest missing: apt-get install cmake"
    done = subprocess.run([cmake, "--build", str(build), "-j", "2"], capture_output=True, text=True,
                          timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    run = subprocess.run([ctest, "--test-dir", str(build), "--output-on-failure"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    m = re.search(r"(\d+)% tests passed, (\d+) tests failed out of (\d+)", run.stdout)
    assert m is not None, run.stdout
    assert m.group(2) == "0" and int(m.group(3)) >= 2  # imucal_unit and imucal_unit_sanitized
