"""The ingest hot path as it was before the benchmark work (frozen copy, for same-process ratios).

These are the pre-optimisation bodies of ``firmware_protocol.messages``
(``decode_sample_block``, ``split_payloads``, ``to_physical`` and the two
``update_array`` methods) at commit 1b45809, copied verbatim apart from names.
``bench.ingest`` runs the station's live path once with these and once with
the current module in the same process, on the same bytes, so the speed-up it
reports does not depend on how busy the shared machine is. Never imported by
the product.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from firmware_protocol.errors import MessageError
from firmware_protocol.messages import (
    INVALID_RAW,
    SAMPLE_DTYPE,
    SAMPLE_PAYLOAD_LEN,
    PayloadBatch,
    PayloadStats,
    PayloadType,
    PhysicalBlock,
    Scales,
    SeqUnwrapper,
    TimeUnwrapper,
    UdsPayload,
    payload_fault,
)

__all__ = ["SeqUnwrapperV0", "TimeUnwrapperV0", "decode_sample_block", "split_payloads", "to_physical"]


def decode_sample_block(payloads: Sequence[bytes]) -> np.ndarray:
    """Many 22-byte SAMPLE payloads to one ``SAMPLE_DTYPE`` array, in order.

    One join and one ``frombuffer``; the type byte is stripped by a strided
    copy rather than by slicing each payload in Python. Raises
    ``MessageError`` if any payload is not a well-formed SAMPLE, because a
    silent misalignment would shift every later field; filter first with
    :func:`split_payloads` when the input is mixed.
    """
    k = len(payloads)
    if k == 0:
        return np.empty(0, dtype=SAMPLE_DTYPE)
    if set(map(len, payloads)) != {SAMPLE_PAYLOAD_LEN}:
        raise MessageError(f"every SAMPLE payload must be {SAMPLE_PAYLOAD_LEN} bytes")
    raw = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(k, SAMPLE_PAYLOAD_LEN)
    if not np.all(raw[:, 0] == PayloadType.SAMPLE):
        raise MessageError("non-SAMPLE payload in sample block")
    body = np.ascontiguousarray(raw[:, 1:])
    return body.view(SAMPLE_DTYPE).reshape(k)


def split_payloads(payloads: Sequence[bytes], stats: PayloadStats | None = None) -> PayloadBatch:
    """Sort the output of ``FrameDecoder.feed_payloads`` into samples and UDS.

    The common case (every payload a sample) costs one comprehension and one
    :func:`decode_sample_block`; faults are counted in ``stats`` and dropped.
    """
    samples = [p for p in payloads if len(p) == SAMPLE_PAYLOAD_LEN and p[0] == 0x02]
    uds: list[UdsPayload] = []
    unknown = bad = 0
    if len(samples) != len(payloads):
        rest = [p for p in payloads if len(p) != SAMPLE_PAYLOAD_LEN or p[0] != 0x02]
        for p in rest:
            fault = payload_fault(p)
            if fault == "unknown_type":
                unknown += 1
            elif fault == "bad_length":
                bad += 1
            elif p[0] == PayloadType.UDS:
                uds.append(UdsPayload(bytes(p[1:])))
    if stats is not None:
        stats.samples += len(samples)
        stats.uds += len(uds)
        stats.unknown_type += unknown
        stats.bad_length += bad
    return PayloadBatch(decode_sample_block(samples), tuple(uds))


def to_physical(block: np.ndarray, scales: Scales = Scales()) -> PhysicalBlock:  # noqa: B008
    """Scale a ``SAMPLE_DTYPE`` array; ``valid`` drops failed reads and non-finite values.

    Non-finite values can only come from bad scales (e.g. a NaN LSB read from
    a corrupt identity), so checking them here keeps NaNs out of the sums
    that end up in NVM.
    """
    if block.dtype != SAMPLE_DTYPE:
        raise MessageError(f"expected SAMPLE_DTYPE, got {block.dtype}")
    temp_raw = block["temp"]
    gyro_raw = block["gyro"]
    accel_raw = block["accel"]
    temp = temp_raw * float(scales.temp_lsb)
    gyro = gyro_raw * float(scales.gyro_lsb)
    accel = accel_raw * float(scales.accel_lsb)
    valid = (
        (temp_raw != INVALID_RAW)
        & np.all(gyro_raw != INVALID_RAW, axis=1)
        & np.all(accel_raw != INVALID_RAW, axis=1)
        & np.isfinite(temp)
        & np.all(np.isfinite(gyro), axis=1)
        & np.all(np.isfinite(accel), axis=1)
    )
    return PhysicalBlock(
        t_us=block["t_us"].astype(np.int64),
        temp_c=temp,
        gyro_dps=gyro,
        accel_g=accel,
        status=block["status"].copy(),
        valid=valid,
    )


class SeqUnwrapperV0(SeqUnwrapper):
    """SeqUnwrapper with the pre-optimisation ``update_array``."""

    def update_array(self, seqs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised :meth:`update`: (index int64, keep mask); same rules, same stats."""
        v = np.asarray(seqs).astype(np.int64, copy=False).reshape(-1)
        if v.size == 0:
            return np.empty(0, np.int64), np.empty(0, bool)
        if np.any((v < 0) | (v > self._mask)):
            raise MessageError(f"seq out of range for {self.BITS} bits")
        if self._raw is None:
            prev = np.concatenate(([v[0]], v[:-1]))
            base = int(v[0])
            first_new = True
        else:
            prev = np.concatenate(([self._raw], v[:-1]))
            base = self._out
            first_new = False
        d = (v - prev) & self._mask
        forward = (d > 0) & (d < self._half)
        backward = d >= self._half
        keep = d != 0
        if first_new:
            keep[0] = True  # the very first value is accepted, not a duplicate
        step = np.where(forward, d, 0) + backward
        out = base + np.cumsum(step)
        stats = self.stats
        stats.accepted += int(np.count_nonzero(keep))
        stats.duplicates += int(np.count_nonzero(~keep))
        stats.backward += int(np.count_nonzero(backward))
        stats.lost += int(np.sum(d[forward] - 1))
        self._raw = int(v[-1])
        self._out = int(out[-1])
        return out, keep


class TimeUnwrapperV0(TimeUnwrapper):
    """TimeUnwrapper with the pre-optimisation ``update_array``."""

    def update_array(self, ts: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`update` (int64 microseconds)."""
        v = np.asarray(ts).astype(np.int64, copy=False).reshape(-1)
        if v.size == 0:
            return np.empty(0, np.int64)
        if np.any((v < 0) | (v > self._mask)):
            raise MessageError(f"t_us out of range for {self.BITS} bits")
        if self._raw is None:
            prev = np.concatenate(([v[0]], v[:-1]))
            base = int(v[0])
        else:
            prev = np.concatenate(([self._raw], v[:-1]))
            base = self._out
        d = (v - prev) & self._mask
        forward = d < self._half
        self.stats.wraps += int(np.count_nonzero(forward & (v < prev)))
        self.stats.backward += int(np.count_nonzero(~forward))
        out = base + np.cumsum(np.where(forward, d, 0))
        self._raw = int(v[-1])
        self._out = int(out[-1])
        return out
