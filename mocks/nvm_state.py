"""The Python core's identity and NVM: which slot it runs, and how a record gets written.

The A/B slots live in :class:`~mocks.flash.Flash`; this part holds what the board made
of them at boot (SPEC §7.4: the active slot, its bytes, the calibration it compensates
with) and the two ways a record reaches flash: a COMMIT (SPEC §5.4 step 2, where the
board-level ``brownout`` / ``flashfail`` faults strike) and a field update's own write
(SPEC §8.7 rule 4).
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import dataclass

import numpy as np

from firmware_protocol.calibration import sensor_fit
from firmware_protocol.errors import NvmError
from firmware_protocol.estimator import SensorFit
from firmware_protocol.nvm import (
    RECORD_SIZE,
    NvmRecord,
    check_slot,
    decode_record,
    next_sequence,
    select_boot_slot,
)
from firmware_protocol.services import NRC, PROTOCOL_V1_0, PROTOCOL_V1_1, CommitResult, NvmStatus

from .core import BoardIdentity, FirmwareCounters, ProtocolVersion
from .faults import FaultConfig
from .flash import Flash
from .session import Refuse

__all__ = ["Compensation", "NvmState", "ProgramFailed"]

_PROTOCOLS: dict[str, int] = {"1.0": PROTOCOL_V1_0, "1.1": PROTOCOL_V1_1}


class ProgramFailed(Exception):
    """Internal to the Python core: the ``flashfail`` fault failed a COMMIT's program."""


@dataclass
class Compensation:
    """The active calibration, turned into what the sample loop needs per sample."""

    record: NvmRecord
    gyro: SensorFit | None
    accel: SensorFit | None

    @classmethod
    def of(cls, rec: NvmRecord) -> Compensation:
        return cls(rec, sensor_fit(rec, "gyro"), sensor_fit(rec, "accel"))


class NvmState:
    """Identity, the slots as booted, and the writes into them."""

    def __init__(self, identity: BoardIdentity, protocol: ProtocolVersion, flash: Flash,
                 rng: np.random.Generator, counters: FirmwareCounters) -> None:
        self.identity = identity
        self.identity_bytes = identity.record(_PROTOCOLS[protocol]).encode()
        self.flash = flash
        self._rng = rng
        self._counters = counters
        self.active_slot: int | None = None
        self.active_bytes: bytes | None = None
        self.comp: Compensation | None = None
        self.arm(FaultConfig())

    # -- boot ------------------------------------------------------------------

    def boot(self) -> None:
        """SPEC §7.4: run the newest valid slot, or none (the board streams NO_CAL)."""
        slot_a, slot_b = self.flash.slots
        self.active_slot = select_boot_slot(slot_a, slot_b, self.identity.uid)
        self.active_bytes = None
        self.comp = None
        if self.active_slot is not None:
            raw = self.flash.read(self.active_slot)
            try:
                rec = decode_record(raw, self.identity.uid)
            except NvmError:  # pragma: no cover - select_boot_slot already checked it
                self.active_slot = None
            else:
                self.active_bytes = raw
                self.comp = Compensation.of(rec)

    @property
    def active_record(self) -> NvmRecord | None:
        return None if self.comp is None else self.comp.record

    def status(self, staged: bool) -> NvmStatus:
        uid = self.identity.uid
        checks = [check_slot(self.flash.read(i), uid) for i in (0, 1)]
        return NvmStatus(
            active_slot=self.active_slot,
            slot_valid=(checks[0].valid, checks[1].valid),
            staged=staged,
            slot_seq=(checks[0].sequence or 0, checks[1].sequence or 0),
            write_count=self.flash.write_count,
        )

    def check_stage(self, data: bytes) -> None:
        """SPEC §5.4 step 1 record checks (every §7.3 rule, then the sequence); each
        failure is 0x31 and leaves an earlier staged record staged."""
        uid = self.identity.uid
        check = check_slot(data, uid)
        if not check.valid or check.sequence is None:
            raise Refuse(NRC.REQUEST_OUT_OF_RANGE)
        slot_a, slot_b = self.flash.slots
        if select_boot_slot(slot_a, slot_b, uid) is not None:
            if check.sequence != next_sequence(slot_a, slot_b, uid):
                raise Refuse(NRC.REQUEST_OUT_OF_RANGE)

    # -- faults ----------------------------------------------------------------

    def arm(self, faults: FaultConfig) -> None:
        """A new fault set: its counts apply to the commits from now on."""
        self._faults = faults
        self._used: Counter[str] = Counter()

    def _use_fault(self, name: str) -> bool:
        """Consume one of the counted faults (brownout, flashfail) if any is left."""
        if self._used[name] < int(getattr(self._faults, name)):
            self._used[name] += 1
            return True
        return False

    # -- writes ----------------------------------------------------------------

    def commit_target(self) -> int:
        """The slot not booted from (SPEC §5.4); without a boot slot, the one that is not
        the newest valid one, so a second commit before a reset never overwrites the first."""
        if self.active_slot is not None:
            return 1 - self.active_slot
        slot_a, slot_b = self.flash.slots
        newest = select_boot_slot(slot_a, slot_b, self.identity.uid)
        return 0 if newest is None else 1 - newest

    def commit(self, data: bytes) -> CommitResult | None:
        """Program a staged record; None when the power went (``brownout``). Raises
        :class:`ProgramFailed` for a failed program (``flashfail``: 0x72 to the host)."""
        c = self._counters
        c.commits += 1
        target = self.commit_target()
        if self._use_fault("brownout"):
            c.brownouts += 1
            self.flash.program(target, data, brownout_at=int(self._rng.integers(0, RECORD_SIZE)))
            return None
        if self._use_fault("flashfail"):
            c.flash_failures += 1
            self.flash.program(target, data, brownout_at=int(self._rng.integers(0, RECORD_SIZE)))
            raise ProgramFailed(f"slot {target}")
        self.flash.program(target, data)
        (seq,) = struct.unpack_from("<I", data, 8)
        return CommitResult(slot=target, sequence=seq)

    def field_write(self, record: bytes) -> int | None:
        """A field update's NVM write (SPEC §8.7 rule 4): like a COMMIT, into the slot the
        board does not run, CRC last; the board then runs the record it wrote. A write that
        does not read back valid (the flash failed it) leaves the board on its record: None."""
        target = self.commit_target()
        self._counters.field_writes += 1
        self.flash.program(target, record)
        try:
            rec = decode_record(self.flash.read(target), self.identity.uid)
        except NvmError:
            self._counters.flash_failures += 1
            return None
        self.active_slot = target
        self.active_bytes = self.flash.read(target)
        self.comp = Compensation.of(rec)
        return target
