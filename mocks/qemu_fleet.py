"""Boards that are the Cortex-M4 firmware itself, in QEMU (``--qemu N``).

Each board is one ``qemu-system-arm -M mps2-an386`` (or ``-M netduinoplus2``, an
STM32F405: ``machine``) running the C core's image for that machine
(firmware/ports/mps2-an386, firmware/ports/netduinoplus2): the first UART (UART0,
USART1) is the station's link, exposed as a pty that the station opens like any
serial port; the second (UART1, USART2) is the sensor feed, on which this fleet
writes the mock physics' readings (firmware/README.md, "Sensor feed format"). The board's NVM is RAM the port never initialises after the first
boot, so it survives the firmware's own reset (ECUReset → SYSRESETREQ): the
station's whole transaction (write, commit, readback, reset, readback,
compensated stream) runs on the emulated MCU.

Time: the board clock runs ``speed`` times real time (the provisioning block's
speed field) and the physics follows the same simulated clock, so a chamber
sweep takes what it takes on the Python fleet; the protocol timers stay real.
The feeder writes each board's current reading every ``FEED_PERIOD_S`` real
seconds; between two, the firmware holds the last one (a sensor keeps its
value). The secret is the published demo secret compiled into the image.

Replay (``--replay FILE``): every board's feed is the recording
(:class:`~mocks.replay.ReplaySource`) instead of the physics, sampled at the same feed
times, so the station calibrates emulated boards on real data as it does Python and C
boards. A replayed stream is only worth as much as its prediction, so the feed then
numbers its readings, and the firmware answers every sensor read on UART1 with the
number of the reading it used (FEED_USED, firmware/README.md);
:meth:`QemuFleet.feed_uses` and :meth:`QemuFleet.fed_reading` give a host the raw LSBs
behind every sample it decoded, whatever the two sides' timing was.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import select
import shutil
import struct
import subprocess
import tempfile
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_protocol.compensation import quantise
from firmware_protocol.framing import Frame, FrameDecoder, encode_frame
from firmware_protocol.messages import Scales

from .cfirmware import cmake_build
from .chamber import Profile, SimClock
from .core import BoardIdentity
from .errors import MockError
from .fleet import BoardInfo
from .physics import BoardPhysics, SampleSource, draw_truth
from .replay import ReplaySource

__all__ = ["APT_HINT", "FEED_LOG", "FEED_PERIOD_S", "MACHINES", "FeedUse", "Machine", "QemuFleet",
           "QemuFleetError", "build_image", "provisioning_block", "read_ptys", "require_tools"]

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"
APT_HINT = ("apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm "
            "(QEMU boards need the ARM toolchain and QEMU)")
#: Real seconds between two readings written to a board's sensor feed.
FEED_PERIOD_S = 0.005
_PTY_LINE = re.compile(rb"char device redirected to (/dev/pts/\d+) \(label ([^)]+)\)")
_FEED_TYPE = 0x10
_FEED_USED = 0x12
_NO_READING = 0xFFFFFFFF
#: Readings and reports kept per board for :meth:`QemuFleet.fed_reading` / ``feed_uses``
#: (the newest; at the feed's 200 readings a real second, about 5 minutes of them).
FEED_LOG = 65536
#: How often QEMU's pty chardev looks for an opener while it has none (1 s in QEMU 7.2), and
#: a margin: until it has seen one it drops what the guest sends, so a request made sooner
#: goes unanswered.
_PTY_NOTICE_S = 1.2
Reading = tuple[int, int, int, int, int, int, int, int]
"""One fed reading: temp, gyro x, y, z, accel x, y, z (LSBs), flags."""


class QemuFleetError(MockError):
    """A QEMU board could not be built, booted or reached."""


@dataclass(frozen=True)
class Machine:
    """A QEMU machine the firmware has a port for, and where that port's image is."""

    target: str
    """The CMake target of firmware/CMakeLists.txt that builds the port."""
    image: str
    """The image, relative to the build directory."""
    prov_addr: int
    """Where the port reads its provisioning block (QEMU's loader device writes it)."""
    label: str


MACHINES: dict[str, Machine] = {
    "mps2-an386": Machine("mps2_an386", "mps2-an386/imucal_mps2.elf", 0x203F0000,
                          "Cortex-M4 mps2-an386"),
    "netduinoplus2": Machine("netduinoplus2", "netduinoplus2/imucal_netduino.elf", 0x2001F000,
                             "STM32F405 netduinoplus2"),
}
DEFAULT_MACHINE = "mps2-an386"


def machine_of(name: str) -> Machine:
    """The port for a QEMU machine name, or QemuFleetError listing the ones there are."""
    try:
        return MACHINES[name]
    except KeyError:
        raise QemuFleetError(f"no firmware port for QEMU machine {name!r} "
                             f"(ports: {', '.join(MACHINES)})") from None


def require_tools() -> tuple[str, str]:
    """(arm-none-eabi-gcc, qemu-system-arm), or QemuFleetError naming what to install."""
    gcc, qemu = shutil.which("arm-none-eabi-gcc"), shutil.which("qemu-system-arm")
    if gcc is None or qemu is None:
        missing = [n for n, p in (("arm-none-eabi-gcc", gcc), ("qemu-system-arm", qemu)) if not p]
        raise QemuFleetError(f"{', '.join(missing)} not found: {APT_HINT}")
    return gcc, qemu


def build_image(build_dir: Path, timeout_s: float = 600.0,
                machine: str = DEFAULT_MACHINE) -> Path:
    """The firmware image for a machine, built by the project's own CMake (its port's target)."""
    require_tools()
    m = machine_of(machine)
    cmake_build(build_dir, m.target, "-DIMUCAL_ARM=ON", timeout_s=timeout_s)
    image = build_dir / m.image
    if not image.exists():
        raise QemuFleetError(f"the build did not produce {image}")
    return image


def provisioning_block(uid: bytes, serial_no: str, node_id: int = 0, speed: int = 1) -> bytes:
    """The 36-byte block the ports read at their provisioning address (speed: the board
    clock's multiple)."""
    if len(uid) != 12 or not 1 <= speed <= 0xFFFF:
        raise QemuFleetError("provisioning: a 12-byte uid and a speed of 1 .. 65535")
    return b"IMUP" + uid + serial_no.encode("ascii").ljust(16, b"\x00") + struct.pack(
        "<HH", node_id, speed)


def read_ptys(proc: subprocess.Popen[bytes], timeout_s: float) -> dict[str, str]:
    """QEMU's ``char device redirected to /dev/pts/N (label serialK)`` lines: label → pty."""
    found: dict[str, str] = {}
    buf = b""
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    fd = proc.stdout.fileno()  # QEMU prints the pty lines on stdout
    while len(found) < 2:
        left = deadline - time.monotonic()
        if left <= 0 or proc.poll() is not None:
            raise QemuFleetError(f"QEMU did not report two ptys (got {found}); output: "
                                 f"{buf[-500:]!r}")
        ready, _, _ = select.select([fd], [], [], min(left, 0.5))
        if ready:
            buf += os.read(fd, 4096)
            for m in _PTY_LINE.finditer(buf):
                found[m.group(2).decode()] = m.group(1).decode()
    return found


def start_qemu(image: Path, prov_file: Path | None, boot_timeout_s: float = 30.0,
               machine: str = DEFAULT_MACHINE) -> tuple[subprocess.Popen[bytes], str, str]:
    """One board: (the process, the link UART's pty, the feed UART's pty)."""
    _, qemu = require_tools()
    m = machine_of(machine)
    cmd = [qemu, "-M", machine, "-display", "none", "-monitor", "none",
           "-serial", "pty", "-serial", "pty", "-kernel", str(image)]
    if prov_file is not None:
        cmd += ["-device", f"loader,file={prov_file},addr={m.prov_addr:#x},force-raw=on"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    try:
        ptys = read_ptys(proc, boot_timeout_s)
    except BaseException:  # any failure, an interrupt too: kill the machine, re-raise
        proc.kill()
        proc.wait(timeout=10)
        raise
    names = sorted(ptys)  # serial0 = the link (UART0 / USART1), serial1 = the feed
    return proc, ptys[names[0]], ptys[names[1]]


def feed_frame(temp: int, gyro: Any, accel: Any, flags: int, number: int | None = None) -> bytes:
    """One SENSOR_READING frame of the UART1 feed; with ``number``, a numbered one (the
    board then reports which reading each read used)."""
    body = bytes([_FEED_TYPE]) + struct.pack(
        "<h3h3hB", int(temp), *(int(v) for v in gyro), *(int(v) for v in accel), int(flags))
    if number is not None:
        body += struct.pack("<I", number & 0xFFFFFFFF)
    return encode_frame(body)


@dataclass(frozen=True)
class FeedUse:
    """One sensor read of a QEMU board, as its FEED_USED report says (firmware/README.md)."""

    reading: int | None
    """The number of the fed reading it used (0 = the first fed), None before the first."""
    seq: int
    """The seq of the stream sample that read it (the sample's §3 ``seq``)."""
    stream: bool
    """True for a stream sample, False for a field window's read."""


def decode_feed_used(payload: bytes) -> FeedUse | None:
    """A FEED_USED payload, or None for anything else."""
    if len(payload) != 8 or payload[0] != _FEED_USED:
        return None
    number, seq, kind = struct.unpack_from("<IHB", payload, 1)
    return FeedUse(None if number == _NO_READING else number, seq, kind == 1)


@dataclass
class _QemuBoard:
    info: BoardInfo
    proc: subprocess.Popen[bytes]
    physics: SampleSource
    feed_fd: int
    keep_fd: int
    """UART0's pty held open (never read): QEMU drops what the guest sends while no one
    has the pty open and notices a new opener only on a 1 s poll, so without it every
    reopen by the station would lose its first requests' answers."""
    report_fd: int | None = None
    """UART1 read side (non-blocking) when the board reports which reading it used."""
    fed: int = 0
    readings: deque[Reading] = field(default_factory=lambda: deque(maxlen=FEED_LOG))
    uses: deque[FeedUse] = field(default_factory=lambda: deque(maxlen=FEED_LOG))
    decoder: FrameDecoder = field(default_factory=FrameDecoder)


class QemuFleet:
    """N emulated boards and their feeder thread. ``start`` boots them, ``stop`` ends them."""

    def __init__(self, n: int, *, seed: int = 1, speed: float = 120.0,
                 profile: str | Path | None = None, build_dir: Path | None = None,
                 image: Path | None = None, scales: Scales | None = None,
                 baud: int | None = None, replay: str | Path | None = None,
                 report_feed: bool | None = None, machine: str = DEFAULT_MACHINE) -> None:
        if n < 1:
            raise QemuFleetError("a QEMU fleet needs at least one board")
        if not 1 <= speed <= 0xFFFF:
            raise QemuFleetError(f"a QEMU board's clock speed is 1 .. 65535, got {speed}")
        self.machine = machine_of(machine)
        self.machine_name = machine
        self.n = n
        self.seed = seed
        self.speed = float(int(speed))  # the port's multiplier is whole: the next one down
        self.profile = Profile.from_file(profile) if profile else Profile.default()
        self.replay = ReplaySource(Path(replay)) if replay is not None else None
        self.sweep_end_s = float(self.replay.duration_s if self.replay is not None
                                 else self.profile.duration_s)
        self.report_feed = self.replay is not None if report_feed is None else report_feed
        self.scales = scales if scales is not None else Scales()
        self.baud = baud
        self._build_dir = build_dir
        self._image = image
        self._tmp = Path(tempfile.mkdtemp(prefix="imucal-qemu-"))
        self.boards: list[BoardInfo] = []
        self._boards: list[_QemuBoard] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.clock = SimClock(self.speed)
        self.feed_errors = 0
        self._lock = threading.Lock()  # the feeder's logs against their readers

    def start(self) -> QemuFleet:
        image = self._image or build_image(self._build_dir or FIRMWARE / "build" / "qemu",
                                           machine=self.machine_name)
        seeds = np.random.SeedSequence(self.seed).spawn(self.n)
        try:
            for i in range(self.n):
                id_ss, truth_ss, phys_ss = seeds[i].spawn(3)
                serial_no = f"IMU-Q{i + 1:04d}"
                identity = BoardIdentity.generate(np.random.default_rng(id_ss), serial_no, 0)
                prov = self._tmp / f"prov{i}.bin"
                prov.write_bytes(provisioning_block(identity.uid, serial_no,
                                                    speed=int(self.speed)))
                proc, link, feed = start_qemu(image, prov, machine=self.machine_name)
                source: SampleSource
                if self.replay is not None:  # the recording has no truth to check against
                    truth, source = None, self.replay
                else:
                    truth = draw_truth(np.random.default_rng(truth_ss))
                    source = BoardPhysics(truth, self.profile, np.random.default_rng(phys_ss))
                fd = os.open(feed, os.O_WRONLY | os.O_NOCTTY)
                keep = os.open(link, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
                tty.setraw(keep)  # no echo of the board's output back into its UART
                report = None
                if self.report_feed:
                    report = os.open(feed, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
                info = BoardInfo(index=i, name=f"qemu{i}", transport="serial", uid=identity.uid,
                                 serial=serial_no, url=link, pty=link, truth=truth,
                                 baud=self.baud, max_rate=1000)
                self._boards.append(_QemuBoard(info, proc, source, fd, keep, report))
                self.boards.append(info)
        except BaseException:  # any failure, an interrupt too: stop the machines started, re-raise
            self.stop()
            raise
        # every link pty is held open (keep_fd): wait until QEMU has noticed the last one, so
        # a station that connects as soon as this returns gets its first answers
        time.sleep(_PTY_NOTICE_S)
        self.clock = SimClock(self.speed)  # the boards' clocks started just now too
        self._thread = threading.Thread(target=self._feed_loop, name="qemu-feed", daemon=True)
        self._thread.start()
        return self

    def _feed_loop(self) -> None:
        sc = self.scales
        # each reading stands for the board time until the next one (the firmware holds it):
        # drawn at that interval, its noise is what a sensor filtered to that rate has, so a
        # window's mean is as noisy as on a board sampled at any rate (physics.noise_scale)
        dt_sim = FEED_PERIOD_S * self.speed
        next_t = time.monotonic()
        while not self._stop.is_set():
            sim_t = self.clock.now()
            for b in self._boards:
                block = b.physics.samples(sim_t, dt_sim, 1)
                t, ts = quantise(block.temp_c, sc.temp_lsb)
                g, gs = quantise(block.gyro_dps, sc.gyro_lsb)
                a, as_ = quantise(block.accel_g, sc.accel_lsb)
                gx, gy, gz = (int(v) for v in g[0])
                ax, ay, az = (int(v) for v in a[0])
                reading: Reading = (int(t[0]), gx, gy, gz, ax, ay, az,
                                    int(ts[0] or gs.any() or as_.any()))
                frame = feed_frame(reading[0], reading[1:4], reading[4:7], reading[7],
                                   b.fed if b.report_fd is not None else None)
                try:
                    os.write(b.feed_fd, frame)
                except OSError:
                    self.feed_errors += 1
                else:
                    with self._lock:
                        b.readings.append(reading)
                        b.fed += 1
                self._read_reports(b)
            next_t += FEED_PERIOD_S
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def _read_reports(self, b: _QemuBoard) -> None:
        """Take the FEED_USED reports the board has sent on UART1 (non-blocking)."""
        if b.report_fd is None:
            return
        while True:
            try:
                chunk = os.read(b.report_fd, 4096)
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK):
                    self.feed_errors += 1
                return
            if not chunk:
                return
            uses = [u for ev in b.decoder.feed(chunk) if isinstance(ev, Frame)
                    if (u := decode_feed_used(ev.payload)) is not None]
            with self._lock:
                b.uses.extend(uses)

    def feed_uses(self, index: int) -> list[FeedUse]:
        """Board ``index``'s FEED_USED reports so far, oldest first (the last FEED_LOG)."""
        b = self._boards[index]
        with self._lock:
            return list(b.uses)

    def fed_reading(self, index: int, number: int) -> Reading | None:
        """The reading with that number fed to board ``index`` (None: not fed, or too old)."""
        b = self._boards[index]
        with self._lock:
            first = b.fed - len(b.readings)
            return b.readings[number - first] if first <= number < b.fed else None

    def status(self) -> dict[str, Any]:
        return {"t_s": self.clock.now(), "boards": self.n,
                "running": sum(b.proc.poll() is None for b in self._boards),
                "readings_fed": sum(b.fed for b in self._boards), "feed_errors": self.feed_errors}

    def stop(self) -> None:
        """End the feeder and every QEMU; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        for b in self._boards:
            for fd in (b.feed_fd, b.keep_fd, b.report_fd):
                if fd is None:
                    continue
                with contextlib.suppress(OSError):
                    os.close(fd)
            b.proc.kill()
            with contextlib.suppress(Exception):
                b.proc.wait(timeout=10)
            if b.proc.stdout is not None:
                b.proc.stdout.close()
        self._boards.clear()
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> QemuFleet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
