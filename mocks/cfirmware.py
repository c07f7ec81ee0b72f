"""The C board firmware (firmware/, host port) driven from Python through ctypes.

The same C core that runs on the Cortex-M4 image is built as a shared library
(``libimucal_host.so``, target ``imucal_host``) whose HAL is in memory: flash
is a byte array, both clocks are arguments of every call, the SecurityAccess
seed source can be injected, sensor readings are a queue the caller fills and
flash faults (a failing program, a power loss at byte k) are armed
explicitly. That makes the C board as deterministic as
:class:`mocks.firmware.PythonCore`, which is what the differential tests
(tests/firmware) compare it with, and what C-backed mock boards build on.

Three views of the library:

- :class:`CBoard`: a whole board (framing, UDS, NVM, compensation, stream);
- :class:`CEstimator`: the estimator functions on one sensor state;
- :class:`CFrameReceiver`: the byte-at-a-time SPEC §1 receiver.

:func:`build_host_library` runs CMake to produce the library; :func:`load`
opens it (``IMUCAL_HOST_LIB`` names a prebuilt one). Every failure is a
:class:`mocks.errors.CFirmwareError` naming the path or the call.
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
import shutil
import subprocess
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from firmware_protocol.field import FieldPolicy
from firmware_protocol.framing import Frame, FrameDecoder, FrameError
from firmware_protocol.messages import PayloadType

from .core import BOOT_TIME_S, BROWNOUT_OFF_S, MAX_BACKLOG, BoardIdentity
from .errors import CFirmwareError

__all__ = [
    "FIRMWARE_DIR",
    "FaultMode",
    "CBoard",
    "CBoardStatus",
    "CEstimator",
    "CFit",
    "CFrameDecoder",
    "CFrameReceiver",
    "CLibrary",
    "CPieceFit",
    "READING_DTYPE",
    "build_host_library",
    "cmake_build",
    "load",
]

log = logging.getLogger(__name__)

FIRMWARE_DIR = Path(__file__).resolve().parents[1] / "firmware"
RECORD_SIZE = 648
STATE_LEN = 35
_LIB_NAME = "libimucal_host.so"

FaultMode = Literal["fail", "power"]
_FAULTS = {"fail": 1, "power": 2}

#: One raw sensor reading as the C HAL takes it (imucal_reading_t).
READING_DTYPE = np.dtype(
    [("temp", "<i2"), ("gyro", "<i2", (3,)), ("accel", "<i2", (3,)), ("flags", "u1")],
    align=True,
)


class _Identity(ctypes.Structure):
    _fields_ = [
        ("uid", ctypes.c_uint8 * 12),
        ("serial", ctypes.c_uint8 * 16),
        ("hw_version", ctypes.c_uint16),
        ("fw_version", ctypes.c_uint8 * 3),
        ("reserved", ctypes.c_uint8),
        ("node_id", ctypes.c_uint16),
        ("max_rate", ctypes.c_uint16),
        ("product_id", ctypes.c_uint16),
        ("model", ctypes.c_uint8 * 16),
        ("gyro_lsb", ctypes.c_double),
        ("accel_lsb", ctypes.c_double),
        ("temp_lsb", ctypes.c_double),
        ("max_backlog", ctypes.c_uint32),
        ("boot_busy_us", ctypes.c_uint32),
        ("power_off_us", ctypes.c_uint32),
    ]


class _Status(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_uint8)
        for name in ("session", "unlocked", "streaming", "active_slot", "staged", "lockout",
                     "has_comp", "reserved")
    ] + [
        (name, ctypes.c_uint32)
        for name in ("attempts", "boots", "sent", "resets", "power_losses", "samples",
                     "samples_dropped")
    ] + [
        (name, ctypes.c_uint16) for name in ("run_rate", "stream_rate", "seq", "reserved2")
    ] + [
        (name, ctypes.c_uint32)
        for name in ("rx_frames", "rx_oversize", "rx_cobs", "rx_short", "rx_crc", "rx_bytes",
                     "unknown_type", "bad_length", "host_samples", "uds_requests", "naks",
                     "field_writes", "commits", "flash_failures")
    ]


class _FieldPolicy(ctypes.Structure):
    _fields_ = [
        ("window_us", ctypes.c_uint64),
        ("min_fill", ctypes.c_double),
        ("gyro_std_max_dps", ctypes.c_double),
        ("accel_std_max_g", ctypes.c_double),
        ("accel_norm_tol_g", ctypes.c_double),
        ("temp_rate_max_c_per_s", ctypes.c_double),
        ("write_points", ctypes.c_uint32),
        ("min_interval_h", ctypes.c_double),
        ("max_interval_h", ctypes.c_double),
        ("host_quiet_us", ctypes.c_uint64),
        ("sample_hz", ctypes.c_double),
    ]

    @classmethod
    def of(cls, p: FieldPolicy, sample_hz: float | None) -> _FieldPolicy:
        return cls(round(p.window_s * 1e6), p.min_fill, p.gyro_std_max_dps, p.accel_std_max_g,
                   p.accel_norm_tol_g, p.temp_rate_max_c_per_s, p.write_points,
                   p.min_interval_h, p.max_interval_h, round(p.host_quiet_s * 1e6),
                   float(sample_hz or 0.0))


class _EstConfig(ctypes.Structure):
    _fields_ = [
        ("breakpoint", ctypes.c_double),
        ("t_ref", ctypes.c_double),
        ("min_dt", ctypes.c_double),
        ("n_cap", ctypes.c_double),
        ("decay", ctypes.c_double),
        ("min_spread", ctypes.c_double),
        ("centred", ctypes.c_uint8),
    ]


class _PieceFit(ctypes.Structure):
    _fields_ = [
        ("n", ctypes.c_double),
        ("spread", ctypes.c_double),
        ("solvable", ctypes.c_uint8),
        ("slope", ctypes.c_double * 3),
        ("intercept0", ctypes.c_double * 3),
        ("intercept_ref", ctypes.c_double * 3),
    ]


class _Fit(ctypes.Structure):
    _fields_ = [
        ("piece", _PieceFit * 2),
        ("breakpoint", ctypes.c_double),
        ("t_ref", ctypes.c_double),
        ("model", ctypes.c_uint8),
    ]


_RX_FIELDS = ("frames", "oversize", "cobs", "short", "crc", "bytes_in")


class _RxStats(ctypes.Structure):
    _fields_ = [(n, ctypes.c_uint32) for n in _RX_FIELDS]


_RANDOM_FN = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint8),
                              ctypes.c_size_t)
_U8P = ctypes.POINTER(ctypes.c_uint8)
_DP = ctypes.POINTER(ctypes.c_double)
_U64 = ctypes.c_uint64


def cmake_build(build_dir: Path, target: str, *options: str,
                source_dir: str | Path = FIRMWARE_DIR, timeout_s: float = 600.0) -> None:
    """Configure ``build_dir`` from firmware/ with ``options`` and build ``target``;
    CFirmwareError with the tail of the output when a step fails."""
    cmake = shutil.which("cmake")
    if cmake is None:
        raise CFirmwareError("cmake not found: apt-get install cmake gcc")
    for cmd in ([cmake, "-S", str(source_dir), "-B", str(build_dir), *options],
                [cmake, "--build", str(build_dir), "--target", target, "-j", "2"]):
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                                  check=False)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise CFirmwareError(f"{' '.join(cmd)}: {exc}") from exc
        if proc.returncode != 0:
            tail = (proc.stdout + proc.stderr)[-2000:]
            raise CFirmwareError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{tail}")


def build_host_library(build_dir: str | Path, *, source_dir: str | Path = FIRMWARE_DIR,
                       timeout_s: float = 600.0) -> Path:
    """Configure and build the ``imucal_host`` target with CMake; return the library path.

    The build directory is the caller's (a test session's temp dir, or
    ``firmware/build``); an up-to-date build costs one quick ``cmake --build``.
    """
    build = Path(build_dir)
    cmake_build(build, "imucal_host", "-DIMUCAL_ARM=OFF", source_dir=source_dir,
                timeout_s=timeout_s)
    lib = build / _LIB_NAME
    if not lib.exists():
        raise CFirmwareError(f"the build did not produce {lib}")
    return lib


class CLibrary:
    """The loaded shared library with every prototype declared once."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            lib = ctypes.CDLL(str(self.path))
        except OSError as exc:
            raise CFirmwareError(f"cannot load {self.path}: {exc}") from exc
        self._lib = lib
        sig: dict[str, tuple[object, list[object]]] = {
            "imucal_host_sizeof": (ctypes.c_size_t, []),
            "imucal_host_sizeof_rx": (ctypes.c_size_t, []),
            "imucal_host_init": (ctypes.c_int, [ctypes.c_void_p, ctypes.POINTER(_Identity),
                                                _U8P, ctypes.c_size_t, _U8P, _U8P,
                                                ctypes.c_uint32, _U64, _U64, _U64]),
            "imucal_host_set_random": (None, [ctypes.c_void_p, _RANDOM_FN, ctypes.c_void_p]),
            "imucal_host_set_link": (None, [ctypes.c_void_p, ctypes.c_uint32]),
            "imucal_host_rx": (None, [ctypes.c_void_p, _U8P, ctypes.c_size_t, _U64, _U64]),
            "imucal_host_request": (None, [ctypes.c_void_p, _U8P, ctypes.c_size_t, _U64,
                                           _U64]),
            "imucal_host_poll": (None, [ctypes.c_void_p, _U64, _U64]),
            "imucal_host_due": (ctypes.c_uint32, [ctypes.c_void_p, _U64,
                                                  ctypes.POINTER(_U64),
                                                  ctypes.POINTER(ctypes.c_uint32)]),
            "imucal_host_sample_time": (_U64, [ctypes.c_void_p, _U64]),
            "imucal_host_run_k": (_U64, [ctypes.c_void_p]),
            "imucal_host_push_readings": (ctypes.c_uint32, [ctypes.c_void_p, ctypes.c_void_p,
                                                            ctypes.c_uint32]),
            "imucal_host_take": (ctypes.c_uint32, [ctypes.c_void_p, _U8P, ctypes.c_uint32]),
            "imucal_host_pending_output": (ctypes.c_uint32, [ctypes.c_void_p]),
            "imucal_host_read_slot": (ctypes.c_int, [ctypes.c_void_p, ctypes.c_uint, _U8P]),
            "imucal_host_write_count": (ctypes.c_uint32, [ctypes.c_void_p]),
            "imucal_host_arm_fault": (None, [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint32,
                                             ctypes.c_uint32]),
            "imucal_host_power_cycle": (None, [ctypes.c_void_p, _U64, _U64]),
            "imucal_host_set_can": (ctypes.c_int, [ctypes.c_void_p, ctypes.c_uint16,
                                                   ctypes.c_uint32]),
            "imucal_host_can_rx": (None, [ctypes.c_void_p, ctypes.c_uint32, _U8P,
                                          ctypes.c_size_t, _U64, _U64]),
            "imucal_host_can_poll": (None, [ctypes.c_void_p, _U64]),
            "imucal_host_can_busy": (ctypes.c_int, [ctypes.c_void_p]),
            "imucal_host_can_refuse": (None, [ctypes.c_void_p, ctypes.c_uint32]),
            "imucal_host_set_field_policy": (None, [ctypes.c_void_p,
                                                    ctypes.POINTER(_FieldPolicy)]),
            "imucal_host_field_due": (ctypes.c_uint32, [ctypes.c_void_p, _U64, _U64,
                                                        ctypes.POINTER(_U64),
                                                        ctypes.POINTER(ctypes.c_double)]),
            "imucal_host_field_run": (ctypes.c_uint32, [ctypes.c_void_p, _U64, _U64,
                                                        ctypes.c_uint32]),
            "imucal_host_encode_sample": (None, [ctypes.c_void_p, ctypes.c_void_p,
                                                 ctypes.c_uint16, ctypes.c_uint32,
                                                 ctypes.c_uint8, _U8P]),
            "imucal_host_status": (None, [ctypes.c_void_p, ctypes.POINTER(_Status)]),
            "imucal_est_add": (ctypes.c_int, [ctypes.POINTER(_EstConfig), _DP,
                                              ctypes.c_double, _DP, ctypes.c_int]),
            "imucal_est_fit": (ctypes.c_int, [ctypes.POINTER(_EstConfig), _DP, ctypes.c_int,
                                              ctypes.POINTER(_Fit)]),
            "imucal_fit_offset": (ctypes.c_int, [ctypes.POINTER(_Fit), ctypes.c_double, _DP]),
            "imucal_fit_correction": (ctypes.c_int, [ctypes.POINTER(_Fit), ctypes.c_double,
                                                     _DP]),
            "imucal_est_config_check": (ctypes.c_int, [ctypes.POINTER(_EstConfig)]),
            "imucal_sqrt": (ctypes.c_double, [ctypes.c_double]),
            "imucal_rint": (ctypes.c_double, [ctypes.c_double]),
            "imucal_rx_init": (None, [ctypes.c_void_p]),
            "imucal_rx_reset": (None, [ctypes.c_void_p]),
            "imucal_rx_byte": (ctypes.c_int, [ctypes.c_void_p, ctypes.c_uint8]),
            "imucal_rx_payload": (_U8P, [ctypes.c_void_p, ctypes.POINTER(ctypes.c_size_t)]),
            "imucal_payload_classify": (ctypes.c_int, [_U8P, ctypes.c_size_t]),
            "imucal_frame_encode": (ctypes.c_int, [_U8P, ctypes.c_size_t, _U8P,
                                                   ctypes.c_size_t]),
        }
        for name, (restype, argtypes) in sig.items():
            try:
                fn = getattr(lib, name)
            except AttributeError as exc:
                raise CFirmwareError(f"{self.path} lacks {name}: rebuild it") from exc
            fn.restype = restype
            fn.argtypes = argtypes
            setattr(self, name, fn)

    def __getattr__(self, name: str) -> Any:  # the prototypes are set in __init__
        raise AttributeError(name)


_loaded: dict[Path, CLibrary] = {}


def load(path: str | Path | None = None) -> CLibrary:
    """Open the host library: ``path``, else ``$IMUCAL_HOST_LIB``, else ``firmware/build``."""
    if path is None:
        env = os.environ.get("IMUCAL_HOST_LIB")
        path = Path(env) if env else FIRMWARE_DIR / "build" / _LIB_NAME
        if not env and not (FIRMWARE_DIR / "build" / _LIB_NAME).exists():
            path = _build_on_demand()
    p = Path(path).resolve()
    if p not in _loaded:
        if not p.exists():
            raise CFirmwareError(
                f"{p} does not exist: build it with cmake -S firmware -B firmware/build "
                "&& cmake --build firmware/build (or set IMUCAL_HOST_LIB)")
        _loaded[p] = CLibrary(p)
    return _loaded[p]


def _build_on_demand() -> Path:
    """Build firmware/build's host library the first time a C board is asked for.

    A checkout has the C sources beside the packages; an installed wheel has not, and then
    the error says how to get the library instead of failing on a missing file.
    """
    build = FIRMWARE_DIR / "build"
    if not (FIRMWARE_DIR / "CMakeLists.txt").exists():
        raise CFirmwareError(
            f"the C firmware's sources are not here ({FIRMWARE_DIR}): --firmware c needs a "
            "checkout of the project (pip install -e .) or IMUCAL_HOST_LIB naming a built "
            f"{_LIB_NAME}")
    if shutil.which("cmake") is None or shutil.which("cc") is None:
        raise CFirmwareError(
            f"{build / _LIB_NAME} does not exist and cannot be built here: apt-get install "
            "cmake gcc, then run the command again (it builds the library itself)")
    log.warning("building the C firmware's host library once: cmake -S %s -B %s",
                FIRMWARE_DIR, build)
    return build_host_library(build)


def _buf(data: bytes) -> ctypes.Array[ctypes.c_uint8]:
    return (ctypes.c_uint8 * max(1, len(data))).from_buffer_copy(data or b"\x00")


def _padded(text: str, size: int) -> bytes:
    raw = text.encode("ascii")
    if len(raw) > size:
        raise CFirmwareError(f"{text!r} is longer than {size} bytes")
    return raw.ljust(size, b"\x00")


@dataclass(frozen=True)
class CBoardStatus:
    """A snapshot of the C board's state (imucal_host_status_t)."""

    session: int
    unlocked: bool
    streaming: bool
    active_slot: int | None
    staged: bool
    lockout: bool
    calibrated: bool
    attempts: int
    boots: int
    sent: int
    resets: int
    power_losses: int
    samples: int
    samples_dropped: int
    run_rate: int
    stream_rate: int
    seq: int
    rx_frames: int
    rx_oversize: int
    rx_cobs: int
    rx_short: int
    rx_crc: int
    unknown_type: int
    bad_length: int
    host_samples: int
    uds_requests: int
    naks: int
    field_writes: int
    commits: int
    flash_failures: int


class CBoard:
    """One C board behind the in-memory HAL.

    ``link="raw"`` hands back UDS responses and 21-byte samples as they are
    produced (what a test wants); ``link="uart"`` hands back the UART byte
    stream (frames), exactly what would go onto a pty; ``link="can"`` puts the
    C CAN link in between (SPEC §4: the C ISO-TP server on 0x600/0x680 +
    ``identity.node_id`` and the A/G/X sample frames): :meth:`can_rx` feeds it
    frames, :meth:`take_can` returns the frames it sent. ``link="can_uds"`` is
    the same for UDS with the samples left raw (:meth:`take_raw`), for a fleet
    that frames every board's samples in one numpy step. Times are
    microseconds: ``now_us`` drives the service timers (S3, lockout, boot),
    ``sample_us`` the board's own clock (sample times, ``t_us``).
    """

    def __init__(
        self,
        identity: BoardIdentity,
        secret: bytes,
        *,
        lib: CLibrary | None = None,
        slots: tuple[bytes | None, bytes | None] = (None, None),
        write_count: int = 0,
        rng_seed: int = 0,
        random: Callable[[int], bytes] | None = None,
        now_us: int = 0,
        sample_us: int = 0,
        boot_busy_us: int = round(BOOT_TIME_S * 1e6),
        power_off_us: int = round(BROWNOUT_OFF_S * 1e6),
        max_backlog: int = MAX_BACKLOG,
        link: Literal["raw", "uart", "can", "can_uds"] = "raw",
        field_policy: FieldPolicy | None = None,
        field_sample_hz: float | None = None,
    ) -> None:
        self.lib = lib if lib is not None else load()
        if len(identity.uid) != 12:
            raise CFirmwareError("uid must be 12 bytes")
        if not 16 <= len(secret) <= 64:
            raise CFirmwareError("the secret must be 16 to 64 bytes")
        for slot in slots:
            if slot is not None and len(slot) != RECORD_SIZE:
                raise CFirmwareError(f"a slot image is {RECORD_SIZE} bytes")
        self.identity = identity
        self._mem = ctypes.create_string_buffer(self.lib.imucal_host_sizeof())
        self._h = ctypes.cast(self._mem, ctypes.c_void_p)
        ident = _Identity()
        ident.uid[:] = list(identity.uid)
        ident.serial[:] = list(_padded(identity.serial, 16))
        ident.hw_version = identity.hw_version
        ident.fw_version[:] = list(identity.fw_version)
        ident.node_id = identity.node_id
        ident.max_rate = identity.max_rate
        ident.product_id = identity.product_id
        ident.model[:] = list(_padded(identity.model, 16))
        ident.gyro_lsb = identity.scales.gyro_lsb
        ident.accel_lsb = identity.scales.accel_lsb
        ident.temp_lsb = identity.scales.temp_lsb
        ident.max_backlog = max_backlog
        ident.boot_busy_us = boot_busy_us
        ident.power_off_us = power_off_us
        a, b = (None if s is None else _buf(s) for s in slots)
        rc = self.lib.imucal_host_init(
            self._h, ctypes.byref(ident), _buf(secret), len(secret),
            ctypes.cast(a, _U8P) if a is not None else None,
            ctypes.cast(b, _U8P) if b is not None else None,
            write_count, rng_seed, now_us, sample_us)
        if rc != 0:
            raise CFirmwareError(f"imucal_host_init returned {rc}")
        self._random_cb: object = None
        if random is not None:
            self.set_random(random)
        self.link = link
        self.lib.imucal_host_set_link(self._h, 1 if link == "raw" else 0)
        self._can_out: list[tuple[int, bytes]] = []
        self._raw_out: list[tuple[int, bytes]] = []
        if link in ("can", "can_uds") and self.lib.imucal_host_set_can(
                self._h, identity.node_id, 1 if link == "can_uds" else 0) != 0:
            raise CFirmwareError(f"CAN node id {identity.node_id} is not in 1..63")
        if field_policy is not None or field_sample_hz is not None:
            pol = _FieldPolicy.of(field_policy or FieldPolicy(), field_sample_hz)
            self.lib.imucal_host_set_field_policy(self._h, ctypes.byref(pol))
        self._decoder = FrameDecoder()

    # -- wiring -------------------------------------------------------------

    def set_random(self, source: Callable[[int], bytes]) -> None:
        """Seeds come from ``source(n)`` (n bytes) instead of the seeded splitmix64."""

        def cb(_ctx: int | None, buf: ctypes._Pointer[ctypes.c_uint8], n: int) -> None:
            data = bytes(source(n))[:n].ljust(n, b"\x00")
            ctypes.memmove(buf, data, n)

        self._random_cb = _RANDOM_FN(cb)  # kept alive as long as the board
        self.lib.imucal_host_set_random(self._h, self._random_cb, None)

    # -- traffic ------------------------------------------------------------

    def request(self, req: bytes, now_us: int, sample_us: int | None = None) -> list[bytes]:
        """One UDS request; every response it produced (pending ones first), in order."""
        if self.link != "raw":
            raise CFirmwareError("request() needs link='raw'; use rx() on a UART board")
        self.lib.imucal_host_request(self._h, _buf(req), len(req), now_us,
                                     now_us if sample_us is None else sample_us)
        uds, _ = self.take_raw()
        return uds

    def rx(self, data: bytes, now_us: int, sample_us: int | None = None) -> None:
        """Bytes from the station's UART (frames, noise, anything)."""
        self.lib.imucal_host_rx(self._h, _buf(data), len(data), now_us,
                                now_us if sample_us is None else sample_us)

    def use_can_uds(self) -> None:
        """Switch a raw board to ``link="can_uds"``: UDS through the C ISO-TP server."""
        if self.lib.imucal_host_set_can(self._h, self.identity.node_id, 1) != 0:
            raise CFirmwareError(f"CAN node id {self.identity.node_id} is not in 1..63")
        self.link = "can_uds"

    def can_rx(self, arb_id: int, data: bytes, now_us: int, sample_us: int | None = None) -> None:
        """One classic frame from the bus (``link="can"``; other ids are ignored)."""
        self.lib.imucal_host_can_rx(self._h, arb_id, _buf(data), len(data), now_us,
                                    now_us if sample_us is None else sample_us)

    def can_poll(self, now_us: int) -> None:
        """The C ISO-TP server's timers, STmin pacing and refused frames."""
        self.lib.imucal_host_can_poll(self._h, now_us)

    def can_busy(self) -> bool:
        """The C ISO-TP server is in a multi-frame message (its timers need polls)."""
        return bool(self.lib.imucal_host_can_busy(self._h))

    def can_refuse(self, frames: int) -> None:
        """The emulated controller refuses the next ``frames`` frames (full mailboxes)."""
        self.lib.imucal_host_can_refuse(self._h, frames)

    def take_can(self) -> list[tuple[int, bytes]]:
        """The frames the board sent since the last call: (identifier, 8 data bytes)."""
        self._drain()
        out, self._can_out = self._can_out, []
        return out

    def _drain(self) -> None:
        """Sort the capture into CAN frames (kind 3) and raw items (UDS 1, samples 2)."""
        data, i = self._take(), 0
        while i + 3 <= len(data):
            kind, n = data[i], int.from_bytes(data[i + 1 : i + 3], "little")
            item = data[i + 3 : i + 3 + n]
            if kind == 3:
                self._can_out.append((int.from_bytes(item[:2], "little"), item[2:]))
            else:
                self._raw_out.append((kind, item))
            i += 3 + n

    def take_output(self) -> bytes:
        """What the board wrote since the last call (UART bytes, or raw items)."""
        return self._take()

    def take_uart(self) -> tuple[list[bytes], list[bytes]]:
        """Decode the UART output: (UDS responses, 21-byte samples)."""
        uds: list[bytes] = []
        samples: list[bytes] = []
        for ev in self._decoder.feed(self._take()):
            if isinstance(ev, Frame):
                p = ev.payload
                if p[0] == PayloadType.UDS:
                    uds.append(p[1:])
                elif p[0] == PayloadType.SAMPLE:
                    samples.append(p[1:])
        return uds, samples

    def take_raw(self) -> tuple[list[bytes], list[bytes]]:
        """The raw capture: (UDS responses, 21-byte samples)."""
        self._drain()
        items, self._raw_out = self._raw_out, []
        return ([d for k, d in items if k == 1], [d for k, d in items if k == 2])

    def _take(self) -> bytes:
        n = self.lib.imucal_host_pending_output(self._h)
        if n == 0:
            return b""
        out = (ctypes.c_uint8 * n)()
        got = self.lib.imucal_host_take(self._h, out, n)
        return bytes(out[:got])

    # -- stream -------------------------------------------------------------

    def due(self, sample_us: int) -> tuple[int, int, int]:
        """(count, time of the first due sample in us, rate Hz) at ``sample_us``."""
        first = _U64()
        rate = ctypes.c_uint32()
        n = self.lib.imucal_host_due(self._h, sample_us, ctypes.byref(first), ctypes.byref(rate))
        return int(n), int(first.value), int(rate.value)

    def sample_time(self, k: int) -> int:
        """Sample-clock time (us) of sample ``k`` of the current stream run."""
        return int(self.lib.imucal_host_sample_time(self._h, k))

    @property
    def run_k(self) -> int:
        return int(self.lib.imucal_host_run_k(self._h))

    def push_readings(self, readings: npt.NDArray[np.void]) -> int:
        """Queue raw readings (``READING_DTYPE``) for the sensor HAL; returns how many fit."""
        arr = np.ascontiguousarray(readings, dtype=READING_DTYPE)
        return int(self.lib.imucal_host_push_readings(self._h, arr.ctypes.data, arr.shape[0]))

    def poll(self, now_us: int, sample_us: int) -> None:
        """Send the samples due at ``sample_us`` (read from the reading queue)."""
        self.lib.imucal_host_poll(self._h, now_us, sample_us)

    def field_due(self, now_us: int, sample_us: int) -> tuple[int, int, float]:
        """Field updates (SPEC §8.7) while idle: (readings due at ``sample_us``, the
        sample-clock time in us of the first, the field sample rate in Hz)."""
        first = _U64()
        rate = ctypes.c_double()
        n = self.lib.imucal_host_field_due(self._h, now_us, sample_us, ctypes.byref(first),
                                           ctypes.byref(rate))
        return int(n), int(first.value), float(rate.value)

    def field_run(self, now_us: int, sample_us: int, max_n: int) -> int:
        """Take at most ``max_n`` due field readings from the queue; returns how many."""
        return int(self.lib.imucal_host_field_run(self._h, now_us, sample_us, max_n))

    def encode_sample(self, reading: npt.NDArray[np.void], seq: int, t_us: int,
                      extra_status: int = 0) -> bytes:
        """Compensate and encode one reading with the active calibration (no side effects)."""
        arr = np.ascontiguousarray(np.asarray(reading, dtype=READING_DTYPE).reshape(1))
        out = (ctypes.c_uint8 * 21)()
        self.lib.imucal_host_encode_sample(self._h, arr.ctypes.data, seq, t_us, extra_status,
                                           out)
        return bytes(out)

    # -- NVM, faults, power ------------------------------------------------

    def read_slot(self, slot: int) -> bytes:
        if slot not in (0, 1):
            raise CFirmwareError(f"slot must be 0 or 1, got {slot!r}")
        out = (ctypes.c_uint8 * RECORD_SIZE)()
        rc = self.lib.imucal_host_read_slot(self._h, slot, out)
        if rc != 0:
            raise CFirmwareError(f"imucal_host_read_slot returned {rc}")
        return bytes(out)

    @property
    def slots(self) -> tuple[bytes, bytes]:
        return self.read_slot(0), self.read_slot(1)

    @property
    def write_count(self) -> int:
        return int(self.lib.imucal_host_write_count(self._h))

    def arm_fault(self, mode: FaultMode, after_bytes: int, count: int = 1) -> None:
        """The next ``count`` commits stop after ``after_bytes`` bytes of the slot:
        ``fail`` answers 0x72, ``power`` loses power (no answer, the board reboots)."""
        if mode not in _FAULTS:
            raise CFirmwareError(f"fault mode must be one of {sorted(_FAULTS)}")
        if not 0 <= after_bytes < RECORD_SIZE:
            raise CFirmwareError(f"after_bytes must be in 0..{RECORD_SIZE - 1}")
        self.lib.imucal_host_arm_fault(self._h, _FAULTS[mode], after_bytes, count)

    def power_cycle(self, now_us: int, sample_us: int) -> None:
        """Power off and on: RAM (the attempt counter, the stream rate) is lost."""
        self.lib.imucal_host_power_cycle(self._h, now_us, sample_us)

    def status(self) -> CBoardStatus:
        s = _Status()
        self.lib.imucal_host_status(self._h, ctypes.byref(s))
        return CBoardStatus(
            session=s.session, unlocked=bool(s.unlocked), streaming=bool(s.streaming),
            active_slot=None if s.active_slot == 0xFF else int(s.active_slot),
            staged=bool(s.staged), lockout=bool(s.lockout), calibrated=bool(s.has_comp),
            attempts=s.attempts, boots=s.boots, sent=s.sent, resets=s.resets,
            power_losses=s.power_losses, samples=s.samples, samples_dropped=s.samples_dropped,
            run_rate=s.run_rate, stream_rate=s.stream_rate, seq=s.seq, rx_frames=s.rx_frames,
            rx_oversize=s.rx_oversize, rx_cobs=s.rx_cobs, rx_short=s.rx_short,
            rx_crc=s.rx_crc, unknown_type=s.unknown_type, bad_length=s.bad_length,
            host_samples=s.host_samples, uds_requests=s.uds_requests, naks=s.naks,
            field_writes=s.field_writes, commits=s.commits, flash_failures=s.flash_failures,
        )


@dataclass(frozen=True)
class CPieceFit:
    n: float
    spread: float
    solvable: bool
    slope: tuple[float, float, float]
    intercept0: tuple[float, float, float]
    intercept_ref: tuple[float, float, float]
    """At x = 0 (T = t_ref when centred), the intercept the §8.6 correction uses."""


@dataclass(frozen=True)
class CFit:
    low: CPieceFit
    high: CPieceFit
    breakpoint: float
    model: int
    t_ref: float


class CEstimator:
    """The C estimator on one sensor state (35 doubles, SPEC §7.2)."""

    def __init__(self, *, breakpoint: float = 25.0, t_ref: float = 25.0, min_dt: float = 1.0,
                 n_cap: float = 3000.0, decay: float = 0.9, min_spread: float = 2.0,
                 centred: bool = True, lib: CLibrary | None = None) -> None:
        self.lib = lib if lib is not None else load()
        self._cfg = _EstConfig(breakpoint, t_ref, min_dt, n_cap, decay, min_spread,
                               1 if centred else 0)
        if self.lib.imucal_est_config_check(ctypes.byref(self._cfg)) != 0:
            raise CFirmwareError("the C estimator refuses these parameters")
        self._state = (ctypes.c_double * STATE_LEN)(*([0.0] * 34 + [math.nan]))

    @property
    def state(self) -> tuple[float, ...]:
        return tuple(self._state)

    @state.setter
    def state(self, values: Sequence[float]) -> None:
        if len(values) != STATE_LEN:
            raise CFirmwareError(f"a state has {STATE_LEN} terms")
        self._state[:] = [float(v) for v in values]

    def add(self, temperature: float, offset: Sequence[float], gate: bool = True) -> int:
        """IMUCAL_EST_ACCEPTED (1) | IMUCAL_EST_DECAYED (2), 0 when gated out."""
        y = (ctypes.c_double * 3)(*offset)
        rc = int(self.lib.imucal_est_add(ctypes.byref(self._cfg), self._state, temperature, y,
                                         1 if gate else 0))
        if rc < 0:
            raise CFirmwareError(f"imucal_est_add refused the point ({rc})")
        return rc

    def fit(self, model: int = 0) -> CFit:
        f = _Fit()
        rc = self.lib.imucal_est_fit(ctypes.byref(self._cfg), self._state, model,
                                     ctypes.byref(f))
        if rc != 0:
            raise CFirmwareError(f"imucal_est_fit returned {rc} for model {model}")

        def piece(p: _PieceFit) -> CPieceFit:
            return CPieceFit(p.n, p.spread, bool(p.solvable), tuple(p.slope),  # type: ignore[arg-type]
                             tuple(p.intercept0), tuple(p.intercept_ref))  # type: ignore[arg-type]

        return CFit(piece(f.piece[0]), piece(f.piece[1]), f.breakpoint, f.model, f.t_ref)

    @staticmethod
    def _c_fit(fit: CFit) -> _Fit:
        f = _Fit()
        for i, p in enumerate((fit.low, fit.high)):
            f.piece[i] = _PieceFit(p.n, p.spread, int(p.solvable), (ctypes.c_double * 3)(*p.slope),
                                   (ctypes.c_double * 3)(*p.intercept0),
                                   (ctypes.c_double * 3)(*p.intercept_ref))
        f.breakpoint = fit.breakpoint
        f.t_ref = fit.t_ref
        f.model = fit.model
        return f

    def _call3(self, fn: Any, fit: CFit, temperature: float) -> tuple[float, float, float] | None:
        f = self._c_fit(fit)
        out = (ctypes.c_double * 3)()
        if not fn(ctypes.byref(f), temperature, out):
            return None
        return (out[0], out[1], out[2])

    def offset(self, fit: CFit, temperature: float) -> tuple[float, float, float] | None:
        """The §8.6 piece choice and ``slope * T + intercept0`` (the offset at T)."""
        return self._call3(self.lib.imucal_fit_offset, fit, temperature)

    def correction(self, fit: CFit, temperature: float) -> tuple[float, float, float] | None:
        """What the board subtracts (SPEC §8.6 v1.1): ``slope·(T − t_ref) + intercept_ref``."""
        return self._call3(self.lib.imucal_fit_correction, fit, temperature)


_RX_EVENTS = {1: "frame", 2: "oversize", 3: "cobs", 4: "short", 5: "crc"}


class CFrameReceiver:
    """The C SPEC §1 receiver, one byte at a time: events as (kind, payload or None)."""

    def __init__(self, lib: CLibrary | None = None) -> None:
        self.lib = lib if lib is not None else load()
        self._mem = ctypes.create_string_buffer(self.lib.imucal_host_sizeof_rx())
        self._rx = ctypes.cast(self._mem, ctypes.c_void_p)
        self.lib.imucal_rx_init(self._rx)

    def feed(self, data: bytes) -> list[tuple[str, bytes | None]]:
        out: list[tuple[str, bytes | None]] = []
        byte = self.lib.imucal_rx_byte
        for b in data:
            ev = byte(self._rx, b)
            if ev == 0:
                continue
            if ev == 1:
                n = ctypes.c_size_t()
                p = self.lib.imucal_rx_payload(self._rx, ctypes.byref(n))
                out.append(("frame", ctypes.string_at(p, n.value)))
            else:
                out.append((_RX_EVENTS[ev], None))
        return out

    @property
    def stats(self) -> dict[str, int]:
        s = _RxStats.from_buffer(self._mem)
        return {n: int(getattr(s, n)) for n in _RX_FIELDS}

    def reset(self) -> None:
        """Forget a partial frame; keep the counters."""
        self.lib.imucal_rx_reset(self._rx)

    def classify(self, payload: bytes) -> str:
        kinds = {0: "uds", 1: "sample", 2: "unknown_type", 3: "bad_length", 4: "link_nak"}
        return kinds[int(self.lib.imucal_payload_classify(_buf(payload), len(payload)))]

    def encode(self, payload: bytes) -> bytes:
        out = (ctypes.c_uint8 * 1100)()
        n = self.lib.imucal_frame_encode(_buf(payload), len(payload), out, len(out))
        if n < 0:
            raise CFirmwareError(f"imucal_frame_encode returned {n}")
        return bytes(out[:n])


class CFrameDecoder(FrameDecoder):
    """:class:`~firmware_protocol.framing.FrameDecoder`'s interface on the C receiver, so a
    link (``mocks.serial_link``) feeds a C board's host bytes to the C framing."""

    def __init__(self, lib: CLibrary | None = None) -> None:
        super().__init__()
        self._c = CFrameReceiver(lib)

    def reset(self) -> None:
        super().reset()
        self._c.reset()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame | FrameError]:
        out: list[Frame | FrameError] = []
        for kind, payload in self._c.feed(bytes(data)):
            out.append(Frame(payload) if payload is not None else FrameError(kind))  # type: ignore[arg-type]
        st = self._c.stats
        s = self.stats
        s.frames, s.oversize, s.cobs = st["frames"], st["oversize"], st["cobs"]
        s.short, s.crc, s.bytes_in = st["short"], st["crc"], st["bytes_in"]
        return out

    def feed_payloads(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        return [e.payload for e in self.feed(data) if isinstance(e, Frame)]
