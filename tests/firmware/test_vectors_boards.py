"""The Python and C boards against the v1.1.1 vectors (issue 23), as a host sees them.

- §1 rules 2, 5 and 7 (``link_nak.json``, kind ``host_to_board``): the bytes a host
  sends, fed one at a time, and all the board answers, complete after exactly
  ``answer_after`` bytes and nothing before; the Python board's UART path
  (``reference_output``, what ``mocks.serial_link`` does) and the C board's.
- §8.6 (``compensation.json`` ``lsb_f32_widened``): a host that read only IDENTITY and
  the record predicts a board's compensated stream bit for bit, dividing by IDENTITY's
  f32 LSB; the same prediction with 1/131 in binary64 does not match.
- §8.7 rule 4 (``field_state.json`` ``widen_*``): the records a board's field updates
  write hold their t_last inside t_max, the f32 rounded outward.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_protocol.calibration import sensor_fit
from firmware_protocol.compensation import compensate, corrections
from firmware_protocol.errors import NvmError
from firmware_protocol.estimator import EstimatorConfig, SensorEstimator
from firmware_protocol.field import FLAG_FIELD, widen_range
from firmware_protocol.nvm import NvmRecord, decode_record, encode_record
from firmware_protocol.services import Identity
from mocks.board import Board
from mocks.cboard import c_board
from mocks.cfirmware import CBoard, CLibrary
from mocks.firmware import BoardIdentity, BoardSpec, python_board
from mocks.flash import Flash
from mocks.physics import SampleBlock, draw_truth

from .test_diff_uart import SECRET, UID, _Rng, _Silent, reference_output

VECTORS = Path(__file__).resolve().parents[2] / "firmware_protocol" / "vectors"


def _vectors(name: str) -> list[dict[str, Any]]:
    doc: dict[str, Any] = json.loads((VECTORS / name).read_text("utf-8"))
    return list(doc["vectors"])


HOST_TO_BOARD = [v for v in _vectors("link_nak.json") if v.get("kind") == "host_to_board"]


def _answers_byte_by_byte(send: Any, stream: bytes) -> list[tuple[int, bytes]]:
    """(bytes of the stream fed so far, output) for every byte that produced output."""
    out = []
    for i in range(len(stream)):
        got = send(stream[i:i + 1])
        if got:
            out.append((i + 1, got))
    return out


def _expected(v: dict[str, Any]) -> list[tuple[int, bytes]]:
    return [(v["answer_after"], bytes.fromhex(v["answer"]))] if v["answer"] else []


@pytest.mark.parametrize("v", HOST_TO_BOARD, ids=lambda v: v["name"])
def test_python_board_answers_host_bytes_as_the_vector_says(v: dict[str, Any]) -> None:
    fw = python_board(BoardSpec(BoardIdentity(uid=UID, serial="SN-V111"), SECRET, _Silent(),  # type: ignore[arg-type]
                       rng=_Rng(1), flash=Flash(), now=0.0, sim_t=0.0))
    dec = fw.frame_decoder()
    got = _answers_byte_by_byte(lambda b: reference_output(fw, dec, b, 0.0),
                                bytes.fromhex(v["stream"]))
    assert got == _expected(v)


@pytest.mark.parametrize("v", HOST_TO_BOARD, ids=lambda v: v["name"])
def test_c_board_answers_host_bytes_as_the_vector_says(host_lib: CLibrary,
                                                       v: dict[str, Any]) -> None:
    c = CBoard(BoardIdentity(uid=UID, serial="SN-V111"), SECRET, lib=host_lib,
               random=_Rng(1).bytes, link="uart")

    def send(b: bytes) -> bytes:
        c.rx(b, 0)
        return c.take_output()

    assert _answers_byte_by_byte(send, bytes.fromhex(v["stream"])) == _expected(v)


# -- §8.6: the stream predicted from IDENTITY's f32 ---------------------------------------

#: gyro offset of every calibration point: the vector's constant 40.0027263 dps correction
OFFSET_DPS = next(v for v in _vectors("compensation.json")
                  if v["name"] == "lsb_f32_widened")["correction"][0]
RAW = (5300, -5180, 5241)  # gyro LSBs the still board reads, so every sample needs the offset


def _record() -> bytes:
    cfg = EstimatorConfig()
    gyro, accel = SensorEstimator(cfg), SensorEstimator(cfg)
    for t in (21.0, 23.0, 27.0, 29.0):
        gyro.add(t, [OFFSET_DPS, -OFFSET_DPS, OFFSET_DPS])
        accel.add(t, [0.0, 0.0, 0.0])
    return encode_record(NvmRecord(
        sequence=1, uid=UID, model=0, flags=1, breakpoint=25.0, t_ref=25.0, min_dt=1.0,
        n_cap=3000.0, decay=0.9, t_min=21.0, t_max=29.0, min_spread=2.0, cal_time=0,
        station_id="ST-V111", gyro_state=tuple(gyro.state), accel_state=tuple(accel.state)))


class _Still:
    """Exactly RAW on the gyro at the sensor's own 1/131 dps, 1 g on z, 26.5 °C."""

    def samples(self, t0_s: float, dt_s: float, n: int) -> SampleBlock:
        t = t0_s + dt_s * np.arange(n, dtype=np.float64)
        return SampleBlock(t_s=t, temp_c=np.full(n, 26.5),
                           gyro_dps=np.tile(np.array(RAW, np.float64) / 131.0, (n, 1)),
                           accel_g=np.tile(np.array([0.0, 0.0, 1.0]), (n, 1)))


def _predict(ident: Identity, rec: NvmRecord, temp_raw: int, n: int, lsb: float) -> list[list[int]]:
    """What a host predicts from IDENTITY and the record alone (SPEC §8.6)."""
    t = min(max(temp_raw * 0.01, rec.t_min), rec.t_max)
    c, ok = corrections(sensor_fit(rec, "gyro"), rec.t_ref, np.full(n, t))
    out, _, _ = compensate(np.tile(np.array(RAW, np.int64), (n, 1)), c / lsb, ok,
                           np.zeros(3, np.int64))
    return [list(map(int, row)) for row in out]


@pytest.mark.parametrize("kind", ["python", "c"])
def test_a_host_predicts_the_stream_from_identitys_f32(host_lib: CLibrary, kind: str) -> None:
    flash = Flash()
    flash.program(0, _record())
    identity = BoardIdentity(uid=UID, serial="SN-V111")
    fw: Board
    if kind == "python":
        fw = python_board(BoardSpec(identity, SECRET, _Still(), rng=_Rng(2), flash=flash,  # type: ignore[arg-type]
                           now=0.0, sim_t=0.0))
    else:
        fw = c_board(BoardSpec(identity, SECRET, _Still(), rng=_Rng(2), flash=flash,  # type: ignore[arg-type]
                            now=0.0, sim_t=0.0), lib=host_lib)
    ident = Identity.decode(fw.handle_request(bytes.fromhex("22f180"), 0.0)[0][1][3:])
    rec = decode_record(flash.read(0), UID)
    assert fw.handle_request(bytes.fromhex("31010200"), 0.0)[0][1] == bytes.fromhex("71010200")
    samples = fw.stream(0.995)  # 100 Hz: 100 samples
    assert len(samples) == 100 and all(s.status & 0x01 for s in samples)
    got = [list(s.gyro) for s in samples]
    assert got == _predict(ident, rec, samples[0].temp, len(samples), ident.gyro_lsb)
    assert got != _predict(ident, rec, samples[0].temp, len(samples), 1 / 131)


# -- §8.7 rule 4: a field write widens t_max outward --------------------------------------


@pytest.mark.parametrize("kind", ["python", "c"])
def test_field_writes_widen_t_max_outward(host_lib: CLibrary, kind: str) -> None:
    """A board warming past its record's t_max writes records whose f32 t_max holds the
    t_last that widened it (§10.7 widen_*); rounding to nearest would not, for some."""
    from tests.mocks.test_field import POLICY, RampSource, record, run
    from tests.mocks.test_field import UID as FIELD_UID

    truth = draw_truth(np.random.default_rng(11))
    flash = Flash()
    flash.program(0, record(truth, NvmRecord.FLAG_CENTRED | FLAG_FIELD))
    args: dict[str, Any] = {"rng": np.random.default_rng(3), "flash": flash,
                            "field_policy": POLICY, "field_sample_hz": 2.0}
    identity = BoardIdentity(uid=FIELD_UID, serial="IMU-F0001")
    fw = (python_board(BoardSpec(identity, SECRET, RampSource(truth), **args)) if kind == "python"
          else c_board(BoardSpec(identity, SECRET, RampSource(truth), **args), lib=host_lib))
    written: dict[int, NvmRecord] = {}
    for until in range(100, 2100, 100):  # a write every ~150 board seconds
        run(fw, float(until))
        for raw in fw.flash.slots:
            with contextlib.suppress(NvmError):
                rec = decode_record(raw, FIELD_UID)
                written[rec.sequence] = rec
    field_writes = [r for s, r in sorted(written.items()) if s > 1]
    assert len(field_writes) >= 8
    nearest_below = 0
    for rec in field_writes:
        t_last = rec.gyro_state[34]
        assert rec.t_max == widen_range(-20.0, 15.0, t_last)[1] >= t_last
        nearest_below += float(np.float32(t_last)) < t_last
    assert nearest_below > 0  # the old rule (nearest) would have failed on these
