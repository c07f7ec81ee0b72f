"""Boot the mps2-an386 firmware image in QEMU and talk SPEC frames to it over ptys.

Test helper (stage 2 will grow a fleet launcher from it): build the image,
start `qemu-system-arm -M mps2-an386 -serial pty -serial pty`, read the two
`char device redirected to /dev/pts/N` lines, and offer a tiny UDS client on
UART0 and the sensor feed (firmware/README.md) on UART1. QEMU is killed on
every way out of :func:`qemu_board`.
"""

from __future__ import annotations

import contextlib
import os
import re
import select
import shutil
import struct
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import serial

from firmware_protocol.framing import Frame, FrameDecoder, encode_frame
from firmware_protocol.messages import RawSample, decode_sample

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
APT_HINT = ("apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm "
            "(the QEMU board test needs the ARM toolchain and QEMU)")
_PTY_LINE = re.compile(rb"char device redirected to (/dev/pts/\d+) \(label ([^)]+)\)")


class QemuError(AssertionError):
    """The emulated board could not be built, booted or reached (fails the test)."""


def require_tools() -> tuple[str, str]:
    gcc, qemu = shutil.which("arm-none-eabi-gcc"), shutil.which("qemu-system-arm")
    if gcc is None or qemu is None:
        missing = [n for n, p in (("arm-none-eabi-gcc", gcc), ("qemu-system-arm", qemu)) if not p]
        raise QemuError(f"{', '.join(missing)} not found: {APT_HINT}")
    return gcc, qemu


def build_image(build_dir: Path, timeout_s: float = 600.0) -> Path:
    """The firmware image, built by the project's own CMake (the mps2_an386 target)."""
    require_tools()
    cmake = shutil.which("cmake")
    if cmake is None:
        raise QemuError("cmake not found: apt-get install cmake")
    for cmd in ([cmake, "-S", str(FIRMWARE), "-B", str(build_dir), "-DIMUCAL_ARM=ON"],
                [cmake, "--build", str(build_dir), "--target", "mps2_an386", "-j", "2"]):
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                              check=False)
        if proc.returncode != 0:
            raise QemuError(f"{' '.join(cmd)} failed:\n{(proc.stdout + proc.stderr)[-3000:]}")
    image = build_dir / "mps2-an386" / "imucal_mps2.elf"
    if not image.exists():
        raise QemuError(f"the build did not produce {image}")
    return image


def provisioning_block(uid: bytes, serial_no: str, node_id: int = 0) -> bytes:
    """The 36-byte block main.c reads at 0x203F0000."""
    return b"IMUP" + uid + serial_no.encode("ascii").ljust(16, b"\x00") + struct.pack(
        "<HH", node_id, 0)


@dataclass
class QemuBoard:
    proc: subprocess.Popen[bytes]
    link: serial.Serial
    feed: serial.Serial
    decoder: FrameDecoder = field(default_factory=FrameDecoder)
    samples: list[RawSample] = field(default_factory=list)
    pending_seen: int = 0

    def _pump(self, deadline: float) -> list[bytes]:
        """Read what UART0 has; keep samples, return UDS responses."""
        out: list[bytes] = []
        while not out:
            left = deadline - time.monotonic()
            if left <= 0:
                return out
            self.link.timeout = min(left, 0.2)
            chunk = self.link.read(4096)
            if self.proc.poll() is not None:
                raise QemuError(f"QEMU exited with {self.proc.returncode}")
            for ev in self.decoder.feed(chunk):
                if not isinstance(ev, Frame):
                    continue
                p = ev.payload
                if p[0] == 0x02 and len(p) == 22:
                    self.samples.append(decode_sample(p[1:]))
                elif p[0] == 0x01:
                    out.append(p[1:])
        return out

    def request(self, req: bytes, timeout_s: float = 20.0) -> bytes | None:
        """One UDS request; the final response (after any 0x78), None on silence."""
        self.link.write(encode_frame(b"\x01" + req))
        self.link.flush()
        deadline = time.monotonic() + timeout_s
        while True:
            got = self._pump(deadline)
            if not got:
                return None
            for resp in got:
                if resp[:1] == b"\x7f" and resp[2:3] == b"\x78":
                    self.pending_seen += 1
                    continue
                return resp

    def feed_reading(self, temp: int, gyro: tuple[int, int, int], accel: tuple[int, int, int],
                     flags: int = 0) -> None:
        payload = b"\x10" + struct.pack("<h3h3hB", temp, *gyro, *accel, flags)
        self.feed.write(encode_frame(payload))
        self.feed.flush()

    def stream_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self._pump(deadline)


def _read_ptys(proc: subprocess.Popen[bytes], timeout_s: float) -> dict[str, str]:
    found: dict[str, str] = {}
    buf = b""
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    fd = proc.stdout.fileno()  # QEMU prints the pty lines on stdout
    while len(found) < 2:
        left = deadline - time.monotonic()
        if left <= 0 or proc.poll() is not None:
            raise QemuError(f"QEMU did not report two ptys (got {found}); output: {buf[-500:]!r}")
        ready, _, _ = select.select([fd], [], [], min(left, 0.5))
        if ready:
            data = os.read(fd, 4096)
            buf += data
            for m in _PTY_LINE.finditer(buf):
                found[m.group(2).decode()] = m.group(1).decode()
    return found


@contextlib.contextmanager
def qemu_board(image: Path, prov_file: Path | None = None,
               boot_timeout_s: float = 30.0) -> Iterator[QemuBoard]:
    _, qemu = require_tools()
    cmd = [qemu, "-M", "mps2-an386", "-display", "none", "-monitor", "none",
           "-serial", "pty", "-serial", "pty", "-kernel", str(image)]
    if prov_file is not None:
        cmd += ["-device", f"loader,file={prov_file},addr=0x203F0000,force-raw=on"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    link = feed = None
    try:
        ptys = _read_ptys(proc, boot_timeout_s)
        names = sorted(ptys)  # serial0 = UART0, serial1 = UART1
        link = serial.Serial(ptys[names[0]], 115200, timeout=0.2)
        feed = serial.Serial(ptys[names[1]], 115200, timeout=0.2)
        yield QemuBoard(proc, link, feed)
    finally:
        for port in (link, feed):
            if port is not None:
                with contextlib.suppress(Exception):
                    port.close()
        proc.kill()
        with contextlib.suppress(Exception):
            proc.wait(timeout=10)
        if proc.stdout is not None:
            proc.stdout.close()
