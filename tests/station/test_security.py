"""Security of the NVM write: who may write, with which secret, to which board.

- The product secret comes from IMUCAL_SECRET (hex) or a file named by
  IMUCAL_SECRET_FILE that only its owner can read; never from the command line.
- The secret never appears in the database, the exports or the logs of a run.
- A board that refuses the key (another product's secret) ends ERROR with a clear
  SecurityError, is not hammered (one wrong key per run), and locks out after the
  third wrong key as SPEC §6 says; the other boards are not affected.
- A board claiming another board's UID, or a different board answering on a port
  after a reconnect, is refused; so is a board with a newer protocol major or NVM
  layout. The run goes on for the others.
"""

from __future__ import annotations

import base64
import dataclasses
import logging
import os
import secrets
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from firmware_protocol.demo import DEMO_SECRET
from firmware_protocol.services import PROTOCOL_VERSION, Identity
from mocks.fleet import Fleet, FleetConfig
from station.cli import build_parser, main
from station.config import load_config
from station.errors import DeviceError, SecurityError
from station.model import Outcome, RunResult, Target
from station.run import startup, transaction
from station.run.engine import Engine
from station.secret import load_secret
from station.simulate import free_udp_port
from station.transport.client import BoardClient
from station.transport.serial import SerialLink

PROFILE = str(Path(__file__).resolve().parents[1] / "data" / "short_profile.toml")

# -- where the secret comes from ------------------------------------------------------------


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    monkeypatch.delenv("IMUCAL_SECRET", raising=False)
    monkeypatch.delenv("IMUCAL_SECRET_FILE", raising=False)
    return monkeypatch


def test_secret_from_the_environment(clean_env: pytest.MonkeyPatch) -> None:
    key = secrets.token_bytes(32)
    clean_env.setenv("IMUCAL_SECRET", key.hex())
    assert load_secret() == key
    clean_env.setenv("IMUCAL_SECRET", "not hex at all")
    with pytest.raises(SecurityError, match="must be hex"):
        load_secret()
    clean_env.setenv("IMUCAL_SECRET", "00" * 8)
    with pytest.raises(SecurityError, match="at least 16 bytes"):
        load_secret()


def _key_file(tmp_path: Path, env: pytest.MonkeyPatch, mode: int) -> tuple[bytes, Path]:
    """A fresh product key in a file of this mode, named by IMUCAL_SECRET_FILE."""
    key = secrets.token_bytes(32)
    f = tmp_path / "product.key"
    f.write_text(key.hex() + "\n")
    f.chmod(mode)
    env.setenv("IMUCAL_SECRET_FILE", str(f))
    return key, f


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o666, 0o700 | 0o004])
def test_secret_file_readable_by_others_is_refused(
    tmp_path: Path, clean_env: pytest.MonkeyPatch, mode: int
) -> None:
    key, f = _key_file(tmp_path, clean_env, mode)
    with pytest.raises(SecurityError) as err:
        load_secret()
    msg = str(err.value)
    assert "readable by group or others" in msg and f"mode {mode:o}" in msg and "chmod 600" in msg
    assert key.hex() not in msg


@pytest.mark.parametrize("mode", [0o600, 0o400])
def test_secret_file_private_to_its_owner_is_accepted(
    tmp_path: Path, clean_env: pytest.MonkeyPatch, mode: int
) -> None:
    key, f = _key_file(tmp_path, clean_env, mode)
    assert load_secret() == key


@pytest.mark.timeout(240)
def test_a_simulated_fleet_is_provisioned_with_the_secret_file_of_real_boards(
    tmp_path: Path, clean_env: pytest.MonkeyPatch
) -> None:
    """The README's real-boards setup (IMUCAL_SECRET_FILE) must not break `--simulate`.

    The fleet the station starts is given the secret the station will use, in its
    environment, so the key is accepted; and it never appears on the fleet's command line.
    """
    key, _ = _key_file(tmp_path, clean_env, 0o600)
    assert key != DEMO_SECRET
    cfg = load_config(None)
    cfg = dataclasses.replace(
        cfg,
        station=dataclasses.replace(cfg.station, output_dir=str(tmp_path / "out"), plots=False),
        simulate=dataclasses.replace(cfg.simulate, profile=PROFILE, speed=120.0),
        can=dataclasses.replace(cfg.can, port=free_udp_port()),
        completion=dataclasses.replace(cfg.completion, min_span_high_c=35.0),
    )
    seen: list[list[str]] = []
    real_popen = subprocess.Popen

    def watching(cmd: list[str], *a: Any, **kw: Any) -> Any:
        if list(cmd)[1:4] == ["-m", "mocks", "fleet"]:  # (git describe runs through Popen too)
            seen.append(list(cmd))
            assert key.hex() not in " ".join(cmd)
            assert kw["env"]["IMUCAL_SECRET"] == key.hex() and "IMUCAL_SECRET_FILE" not in kw["env"]
        return real_popen(cmd, *a, **kw)

    clean_env.setattr("station.simulate.subprocess.Popen", watching)
    from station.api import calibrate

    run = calibrate(cfg, simulate=1)
    assert len(seen) == 1
    (b,) = run.boards
    assert b.outcome == Outcome.PASS and b.nvm.verified, b.reasons


def test_no_secret_is_a_clear_error(tmp_path: Path, clean_env: pytest.MonkeyPatch) -> None:
    with pytest.raises(SecurityError, match="IMUCAL_SECRET.*IMUCAL_SECRET_FILE"):
        load_secret()
    clean_env.setenv("IMUCAL_SECRET_FILE", str(tmp_path / "missing.key"))
    with pytest.raises(SecurityError, match="missing.key"):
        load_secret()


def _option_strings(parser: Any) -> Iterator[tuple[str, str]]:
    for action in parser._actions:
        for opt in action.option_strings:
            yield parser.prog, opt
        choices = getattr(action, "choices", None)
        if isinstance(choices, dict):
            for sub in choices.values():
                yield from _option_strings(sub)


def test_no_command_takes_the_secret_on_its_command_line(capsys: pytest.CaptureFixture[str]) -> None:
    opts = list(_option_strings(build_parser()))
    assert any(prog.endswith("calibrate") for prog, _ in opts)  # the walk reached calibrate
    # the one exception: the path of a *public* key, which is meant to be handed around
    public = {("station cert verify", "--pubkey")}
    bad = [(p, o) for p, o in opts if any(w in o.lower() for w in ("secret", "key", "password"))
           and (p, o) not in public]
    assert bad == []
    with pytest.raises(SystemExit) as done:
        main(["calibrate", "--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out.lower()
    assert "--secret" not in text and "--key" not in text
    with pytest.raises(SystemExit) as refused:
        main(["calibrate", "--simulate", "1", "--secret", "00" * 32])
    assert refused.value.code == 2
    assert "unrecognized arguments: --secret" in capsys.readouterr().err


# -- refusals inside the engine (no boards needed) ----------------------------------------------


def _identity(uid: bytes, protocol: int = PROTOCOL_VERSION, layout: int = 1) -> Identity:
    return Identity(uid, "IMU-T0001", 0x0100, (1, 0, 0), protocol, layout, 0, 1 / 131, 1 / 16384,
                    0.01, 1000, 1, "IMU-SIM-6")


class _FakeClient:
    def __init__(self, ident: Identity) -> None:
        self.ident = ident

    def identity(self) -> Identity:
        return self.ident

    def close(self) -> None:
        pass


def _engine(n: int = 2) -> Engine:
    return Engine(load_config(None), [Target("serial", url=f"/nonexistent/{i}") for i in range(n)])


def test_a_uid_is_claimed_by_one_board_only() -> None:
    engine = _engine()
    uid = bytes(range(12))
    engine.claim_uid(0, uid)
    engine.claim_uid(0, uid)  # the same board again (a reconnect) is fine
    with pytest.raises(DeviceError, match="already claimed by board 0: duplicate or spoofed"):
        engine.claim_uid(1, uid)


def test_a_different_board_on_a_reconnected_port_is_refused() -> None:
    engine = _engine()
    r = engine.runners[0]
    r.identity = _identity(b"A" * 12)
    r.client = _FakeClient(_identity(b"B" * 12))  # type: ignore[assignment]
    with pytest.raises(DeviceError, match="a different board answered on this port"):
        startup.identify(r)


def test_no_write_continues_on_a_different_board_after_a_reconnect(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A transaction interrupted by a lost link resumes only on the board it started on."""
    r = _engine().runners[0]
    r.identity = _identity(b"A" * 12)
    r.cfg = dataclasses.replace(r.cfg, timeouts=dataclasses.replace(r.cfg.timeouts, reset_s=0.0))
    r.link.lost.set()

    def reconnect() -> None:
        r.client = _FakeClient(_identity(b"B" * 12))  # type: ignore[assignment]

    monkeypatch.setattr(r, "connect", reconnect)
    with pytest.raises(DeviceError, match="different board answered on this port.*not continued"):
        transaction.recover(r)


@pytest.mark.parametrize(("protocol", "layout", "match"), [
    (((PROTOCOL_VERSION >> 8) + 1) << 8, 1, "protocol 0x0200, newer than ours"),
    (PROTOCOL_VERSION, 2, "NVM layout 2 is newer than ours"),
])
def test_a_newer_board_is_refused(protocol: int, layout: int, match: str) -> None:
    r = _engine().runners[0]
    r.client = _FakeClient(_identity(b"C" * 12, protocol, layout))  # type: ignore[assignment]
    with pytest.raises(DeviceError, match=match):
        startup.identify(r)


def test_a_newer_minor_protocol_is_accepted() -> None:
    r = _engine().runners[0]
    r.client = _FakeClient(_identity(b"D" * 12, PROTOCOL_VERSION + 7))  # type: ignore[assignment]
    startup.identify(r)
    assert r.identity is not None and r.identity.protocol_version == PROTOCOL_VERSION + 7


# -- one batch of hostile boards, end to end ---------------------------------------------------

# Board roles (in-process fleet: 5 serial boards, then 1 CAN board)
HEALTHY, WRONG_KEY, SPOOF, GENUINE, NEWER_PROTOCOL, NEWER_LAYOUT = range(6)
OTHER_PRODUCT = b"another product's secret, 32 B.."


@dataclasses.dataclass
class Batch:
    fleet: Fleet
    run: RunResult
    secret: bytes
    log_text: str
    out: Path


class _Capture(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.lines.append(self.format(record))
        except Exception:  # noqa: BLE001
            self.lines.append(repr(record.msg))


def _tamper(fleet: Fleet) -> None:
    """Give some boards another product's secret, another board's UID, a newer version."""

    def apply() -> None:
        fw = [fleet.firmware(i) for i in range(6)]
        fw[WRONG_KEY].provision(secret=OTHER_PRODUCT)
        fw[SPOOF].provision(identity=dataclasses.replace(fw[SPOOF].identity,
                                                         uid=fw[GENUINE].identity.uid))
        for i, change in ((SPOOF, {}), (NEWER_PROTOCOL, {"protocol_version": 0x0200}),
                          (NEWER_LAYOUT, {"nvm_layout_version": 2})):
            record = dataclasses.replace(fw[i].identity.record(), **change)
            fw[i].provision(identity_record=record.encode())

    fleet.call(apply)


def _targets(fleet: Fleet) -> list[Target]:
    out = []
    for b in fleet.boards:
        if b.transport == "serial":
            out.append(Target("serial", url=b.url))
        else:
            out.append(Target("can", interface=str(b.interface), channel=str(b.channel),
                              node_id=int(b.node_id or 0), port=int(b.port or 0)))
    return out


@pytest.fixture(scope="module")
def batch(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Batch]:
    from station.api import calibrate

    tmp = tmp_path_factory.mktemp("security")
    secret = secrets.token_bytes(32)
    key_file = tmp / "product.key"
    key_file.write_text(secret.hex() + "\n")
    key_file.chmod(0o600)
    cfg = load_config(None)
    cfg = dataclasses.replace(
        cfg,
        station=dataclasses.replace(cfg.station, output_dir=str(tmp / "out"), plots=False),
        can=dataclasses.replace(cfg.can, port=free_udp_port()),
        stream=dataclasses.replace(cfg.stream, rate_hz=5),
        completion=dataclasses.replace(cfg.completion, min_span_high_c=35.0),
    )
    fleet = Fleet(FleetConfig(n_serial=5, n_can=1, seed=41, secret=secret, profile=PROFILE,
                              speed=150.0, can_interface="udp_multicast", can_port=cfg.can.port))
    capture = _Capture()
    capture.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    old_level = root.level
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("IMUCAL_SECRET", raising=False)
        mp.setenv("IMUCAL_SECRET_FILE", str(key_file))  # the station's only source
        fleet.start()
        try:
            _tamper(fleet)
            root.addHandler(capture)
            root.setLevel(logging.DEBUG)
            try:
                run = calibrate(cfg, _targets(fleet))
            finally:
                root.removeHandler(capture)
                root.setLevel(old_level)
            yield Batch(fleet, run, secret, "\n".join(capture.lines), tmp / "out")
        finally:
            fleet.stop()


def test_hostile_boards_are_refused_and_the_others_pass(batch: Batch) -> None:
    b = {x.board: x for x in batch.run.boards}
    assert b[HEALTHY].outcome == Outcome.PASS, b[HEALTHY].reasons
    # another product's board: one clear security error at the pre-flight, before the
    # sweep (no point collected) and with no write
    wrong = b[WRONG_KEY]
    assert wrong.outcome == Outcome.ERROR and wrong.failed_step == "preflight", wrong.reasons
    assert "refused the key" in wrong.reasons[0] and "wrong product secret" in wrong.reasons[0]
    assert not wrong.nvm.written and wrong.points == 0
    # two boards with one UID: exactly one is refused, the other is calibrated
    pair = [b[SPOOF], b[GENUINE]]
    refused = [x for x in pair if x.outcome == Outcome.ERROR]
    assert len(refused) == 1, [(x.board, x.outcome, x.reasons) for x in pair]
    assert "already claimed by board" in refused[0].reasons[0], refused[0].reasons
    assert refused[0].failed_step == "identify" and not refused[0].nvm.written
    assert [x for x in pair if x is not refused[0]][0].outcome == Outcome.PASS
    # boards newer than this station (a serial and a CAN one): refused before anything
    # is read or written
    assert batch.fleet.boards[NEWER_LAYOUT].transport == "can"
    for i, text in ((NEWER_PROTOCOL, "protocol 0x0200, newer than ours"),
                    (NEWER_LAYOUT, "NVM layout 2 is newer than ours")):
        assert b[i].outcome == Outcome.ERROR and b[i].failed_step == "identify", b[i].reasons
        assert text in b[i].reasons[0]
        assert not b[i].nvm.written and b[i].nvm.as_found == {}
    # nothing was written anywhere but to the boards that passed
    for i in range(6):
        wrote = batch.fleet.firmware(i).flash.write_count
        assert wrote == (1 if b[i].outcome == Outcome.PASS else 0), (i, wrote)


def test_wrong_keys_lock_the_board_out(batch: Batch) -> None:
    """The station sent one wrong key; two more and the board locks out (SPEC §6)."""
    info = batch.fleet.boards[WRONG_KEY]
    link = SerialLink(info.url)
    link.open()
    client = BoardClient(link.connection(), request_timeout=1.0)
    try:
        assert batch.fleet.firmware(WRONG_KEY).counters.nrc_sent[0x35] == 1  # one per run
        with pytest.raises(SecurityError, match="invalid_key"):
            client.unlock(batch.secret, info.uid)
        with pytest.raises(SecurityError, match="exceeded_number_of_attempts"):
            client.unlock(batch.secret, info.uid)
        # locked out: even the right key is not tried while the delay runs
        with pytest.raises(SecurityError, match="locked out after wrong keys"):
            client.unlock(OTHER_PRODUCT, info.uid)
    finally:
        client.close()
        link.close()


def _needles(secret: bytes) -> list[bytes]:
    return [secret, secret.hex().encode(), secret.hex().upper().encode(),
            base64.b64encode(secret), base64.b64encode(secret).rstrip(b"=")]


def _leaks(data: bytes, secret: bytes) -> list[bytes]:
    return [n for n in _needles(secret) if n in data]


def test_the_secret_is_in_no_record_export_or_log(batch: Batch) -> None:
    files = [p for p in batch.out.rglob("*") if p.is_file()]
    names = {p.suffix for p in files}
    assert {".db", ".json", ".csv"} <= names, names  # the database (and its WAL) and exports
    for p in files:
        assert _leaks(p.read_bytes(), batch.secret) == [], p
    assert len(batch.log_text) > 10_000  # DEBUG of every library, every UDS payload
    assert _leaks(batch.log_text.encode(), batch.secret) == []


@pytest.mark.timeout(180)
def test_the_cli_keeps_the_secret_out_of_its_output(tmp_path: Path) -> None:
    secret = secrets.token_bytes(32)
    cfg = tmp_path / "station.toml"
    cfg.write_text(
        f'[station]\nplots = false\n[simulate]\nprofile = "{PROFILE}"\nspeed = 150.0\n'
        f"[completion]\nmin_span_high_c = 35.0\n[can]\nport = {free_udp_port()}\n",
        encoding="utf-8",
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("IMUCAL_")}
    env["IMUCAL_SECRET"] = secret.hex()  # the station and the simulated fleet both read it
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "station.cli", "calibrate", "--config", str(cfg), "--simulate", "1",
         "--simulate-can", "1", "--seed", "3", "--output-dir", str(out)],
        capture_output=True, env=env, timeout=170,
    )
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    assert _leaks(proc.stdout + proc.stderr, secret) == []
    files = [p for p in out.rglob("*") if p.is_file()]
    assert len(files) >= 3
    for p in files:
        assert _leaks(p.read_bytes(), secret) == [], p

