"""A board's start-up steps: identify, read the NVM as found, prove the product key.

Why a module of its own: these are the request-answer exchanges before any sample is
streamed, each with its own refusal (a newer protocol or NVM layout, another board's
UID, a refused key), and they are run again in part when a lost board is found on a
port (identify refuses a stranger there). They reach the board only through the
runner's client and record only through its context, like :mod:`station.run.transaction`.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any, Protocol

from firmware_protocol import nvm
from firmware_protocol.calibration import Compensation
from firmware_protocol.errors import NvmError
from firmware_protocol.messages import Scales
from firmware_protocol.services import PROTOCOL_VERSION, Identity, Session
from station.config import Config
from station.errors import DeviceError, SecurityError, ServiceError
from station.model import SENSORS, NvmOutcome, ResumeEntry, Target
from station.run.board_status import BoardStatus
from station.run.collect import Collector
from station.run.context import BoardContext
from station.transport.base import BoardLink
from station.transport.client import BoardClient

__all__ = ["StartupHost", "identify", "preflight", "read_as_found"]


class StartupHost(Protocol):
    """What the start-up steps ask of their board's runner (station/run/runner.py)."""

    cfg: Config
    ctx: BoardContext
    target: Target
    link: BoardLink
    collector: Collector
    status: BoardStatus
    identity: Identity | None
    resumed: ResumeEntry | None
    as_found: dict[str, Any]
    slots: tuple[bytes, bytes]
    nvm_out: NvmOutcome

    def say(self, message: str, level: int = logging.INFO) -> None: ...

    def connected_client(self) -> BoardClient: ...

    def check_abort(self) -> None: ...

    def read_nvm(self) -> dict[str, Any]: ...


def identify(host: StartupHost) -> None:
    """Who answers: refuses a newer protocol or NVM layout and, after a reconnect, a board
    with another UID; the first time, takes what an interrupted run left of it."""
    ident = host.connected_client().identity()
    if ident.protocol_version >> 8 > PROTOCOL_VERSION >> 8:
        raise DeviceError(f"board speaks protocol {ident.protocol_version:#06x}, newer than ours")
    if ident.nvm_layout_version > nvm.LAYOUT_VERSION:
        raise DeviceError(f"board NVM layout {ident.nvm_layout_version} is newer than ours")
    if host.identity is not None and ident.uid != host.identity.uid:
        raise DeviceError(f"a different board answered on this port (UID {ident.uid.hex()},"
                          f" expected {host.identity.uid.hex()})")
    host.ctx.claim_uid(ident.uid)
    first = host.identity is None
    host.identity = ident
    if first:
        host.resumed = host.ctx.resume_entry(ident.uid.hex())
        if host.resumed is not None:
            host.say(f"resuming: {len(host.resumed.points)} journaled points,"
                     f" last step {host.resumed.step or '-'}")
    host.status.identified(ident.serial, ident.uid.hex())
    host.ctx.identified(host.target, ident)
    # a short sequence number (CAN's 8 bits, SPEC §4) is unwrapped with t_us at the rate
    short_seq = host.link.capabilities.sequence_bits < 16
    host.collector.configure(Scales(ident.gyro_lsb, ident.accel_lsb, ident.temp_lsb),
                             can_rate_hz=float(host.ctx.stream_rate_hz) if short_seq else None)
    fw = ".".join(str(v) for v in ident.fw_version)
    host.say(f"identified {ident.serial} uid {ident.uid.hex()} fw {fw}")


def read_as_found(host: StartupHost) -> None:
    """The NVM as the board came: recorded, and its active calibration measured through."""
    host.as_found = host.read_nvm()
    # A board that already holds a calibration streams compensated samples (SPEC
    # §8.6); the estimator needs raw offsets, so the collector adds that compensation back.
    comp = _board_compensation(host)
    host.collector.set_compensation(comp)
    if comp is not None:
        host.say("board streams with its active calibration; the station measures through it")
    if host.resumed is not None and host.resumed.as_found:
        # the NVM as found is what the board held before the interrupted run
        host.as_found = dict(host.resumed.as_found)
    host.ctx.nvm(dataclasses.replace(host.nvm_out, as_found=host.as_found))
    host.say(f"NVM as found: active slot {host.as_found['active_slot']},"
             f" seq {host.as_found['slot_seq']}")


def _board_compensation(host: StartupHost) -> Compensation | None:
    active = host.as_found.get("active_slot")
    if active is None or host.identity is None:
        return None
    try:
        comp = Compensation.of(nvm.decode_record(host.slots[active], host.identity.uid))
    except (NvmError, ValueError) as exc:  # the board then runs raw as well
        host.say(f"active record not usable: {exc}", logging.DEBUG)
        return None
    return comp if any(comp.compensates(s) for s in SENSORS) else None


def preflight(host: StartupHost) -> None:
    """Prove now, before the sweep, that this board accepts the product key.

    A wrong or missing secret otherwise costs the whole chamber sweep and is only
    found at the write. A refused key is final (never sent again in this run: the
    board locks out after three) and nothing is written. A link that drops or delays
    the exchange is not a refusal: the pre-flight is tried again, like an NVM
    transaction attempt, up to `retries.transaction` times.
    """
    if host.identity is None:
        raise DeviceError("not identified")
    secret = host.ctx.secret()
    attempts = host.cfg.retries.transaction
    for attempt in range(1, attempts + 1):
        try:
            host.connected_client().unlock(secret, host.identity.uid)
            host.connected_client().session(Session.DEFAULT)
            break
        except SecurityError:
            raise
        except ServiceError as exc:
            if exc.nrc is not None or attempt == attempts:
                raise
            host.say(f"pre-flight attempt {attempt}/{attempts}: {exc}", logging.WARNING)
            host.check_abort()
            time.sleep(min(1.0, host.cfg.timeouts.reset_s))
    host.say("pre-flight: the board accepts the product key")
